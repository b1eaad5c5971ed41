"""`heatviz inspect`: one picture of a frame's ground truth, for people who would rather look than read.

`inspect_figure(scene, t, out_path)` writes a PNG of INSPECT_SIZE_PX: the top row holds the
raster composite (the logged ego's goal 2 s ahead, the other agents' boxes 2 s ahead, who got a
negative kernel and who was left out as a follower) and the target heatmap of every heatmap
model, M2a to M2d; the bottom row takes M2d apart: positive kernel (with the core disc its
adaptive sigma kept clear of the other agents' boxes), summed negative kernels (one over each
agent's box), road mask, relaxed-hourglass weight map, and the target over the raster, with the
centre patch outlined. Drawn with matplotlib's Agg canvas (no display, no pyplot state) and written through
a temporary file in the same folder, so a failure leaves no half-written file.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon, Rectangle

from planner_core.raster import Raster, RasterConfig, Rasterizer
from planner_core.scene import EgoState, Scene
from planner_core.targets import TARGET_CONFIGS, SigmaRule, Target, TargetBuilder, TargetConfig, road_mask_of

INSPECT_SIZE_PX = (2000, 820)  # (width, height) of the written PNG
ZOOM_HALF_PX = 18  # the positive kernel's panel shows this many pixels around the goal on each side
_DPI = 100
_HEATMAP_CMAP = "magma"
_GOAL_STYLE = dict(marker="o", s=170, facecolors="none", edgecolors="#39ff14", linewidths=1.8)
_PATCH_COLOUR = "#00e5ff"
_CORE_COLOUR = "#ff9f1c"
_BOX_COLOUR = "#ff4d4d"


class InspectError(ValueError):
    """An inspect request that cannot be drawn; the message says what would be valid."""


def inspect_targets(scene: Scene, t: int, raster_config: RasterConfig = RasterConfig()
                    ) -> tuple[Raster, dict[str, Target]]:
    """The raster of step t from the logged ego and the target of every TARGET_CONFIGS entry in
    its frame. Raises TargetError naming the valid frames when t has no 2 s future."""
    builder = TargetBuilder(scene)
    for config in TARGET_CONFIGS.values():
        builder.check_frame(t, config)
    raster = Rasterizer(scene, raster_config).rasterize(t, EgoState.from_log(scene.ego, t, raster_config.history_steps))
    road = None if scene.map.is_empty else road_mask_of(raster)
    return raster, {name: builder.build(t, raster.frame, road, config) for name, config in TARGET_CONFIGS.items()}


def inspect_figure(scene: Scene, t: int, out_path: Path, raster_config: RasterConfig = RasterConfig()) -> Path:
    """Write the inspect picture of step t of `scene` to `out_path` (.png, in an existing folder)
    and return the path. Raises InspectError for a bad path, TargetError for a bad frame."""
    out_path = Path(out_path)
    if out_path.suffix.lower() != ".png":
        raise InspectError(f"the inspect figure is a PNG: give a path ending in .png, got {str(out_path)!r}")
    if not out_path.parent.is_dir():
        raise InspectError(f"folder {str(out_path.parent)!r} does not exist; create it or choose another")
    raster, targets = inspect_targets(scene, t, raster_config)
    figure = draw_inspect(scene, t, raster, targets)
    _write_png_atomically(figure, out_path)
    return out_path


def draw_inspect(scene: Scene, t: int, raster: Raster, targets: dict[str, Target]) -> Figure:
    """The inspect figure (INSPECT_SIZE_PX at 100 dpi) of a raster and its targets by config name."""
    width_px, height_px = INSPECT_SIZE_PX
    fig = Figure(figsize=(width_px / _DPI, height_px / _DPI), dpi=_DPI, facecolor="white")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 5, gridspec_kw=dict(left=0.01, right=0.985, top=0.90, bottom=0.075, wspace=0.14,
                                               hspace=0.2))
    main = targets["M2d"]
    speed = float(scene.ego.speed[t])
    fig.suptitle(f"{scene.id} · frame {t} (t = {t * scene.dt:.1f} s) · ego {speed:.1f} m/s · "
                 f"goal {main.goal_ego_m[0]:.1f} m ahead, {main.goal_ego_m[1]:+.1f} m left in 2 s · "
                 f"{raster.frame.config.pixel_size_m:g} m/px, ego heading right",
                 fontsize=13, fontweight="bold")

    _draw_composite(axes[0, 0], raster, main)
    for ax, name in zip(axes[0, 1:], ("M2a", "M2b", "M2c", "M2d")):
        tg = targets[name]
        _show(fig, ax, tg.heatmap, f"{name} target  ·  σ = {tg.sigma_px:g} px\n{_describe(tg.config)}",
              _HEATMAP_CMAP, 0.0, 1.0)
        _mark_goal(ax, tg)
        if name == "M2d":
            _outline_patch(ax, tg)

    n = len(main.followers)
    followers = f", {n} follower{'s' if n > 1 else ''} left out" if n else ""
    _show(fig, axes[1, 0], main.positive, f"M2d positive kernel at the goal (zoomed), cut at 3σ\n"
          f"{_sigma_note(main)}", "viridis", 0.0, 1.0)
    _outline_boxes(axes[1, 0], main, main.footprint_agents)
    _ring_core(axes[1, 0], main)
    negative_sigma_m = main.config.negative_sigma_px * raster.frame.config.pixel_size_m
    _show(fig, axes[1, 1], main.negative, f"M2d negative kernels (sum): agents' boxes at t + 2 s\n1 on the box, "
          f"σ = {negative_sigma_m:g} m outside; {_boxes_in_view(main)} in view of {len(main.negative_agents)}"
          f"{followers}", "viridis", 0.0, max(1.0, float(main.negative.max())))
    _outline_boxes(axes[1, 1], main, main.negative_agents)
    _show(fig, axes[1, 2], main.road_mask.astype(np.float32), "M2d road mask\n(drivable area, off-road = 0)",
          "gray", 0.0, 1.0, ticks=(0.0, 1.0))
    weight = main.loss_weight.astype(np.float32)
    _show(fig, axes[1, 3], weight, f"M2d loss weight (relaxed hourglass)\n{main.config.relaxed_weight:g} where "
          f"target = 0.5, else 1", "cividis", float(min(main.config.relaxed_weight, weight.min())), 1.0,
          ticks=(main.config.relaxed_weight, 1.0))
    _draw_overlay(fig, axes[1, 4], raster, main)
    for ax in axes[1]:
        _mark_goal(ax, main)
        _outline_patch(ax, main)
    _zoom_on_goal(axes[1, 0], main)
    return fig


def _sigma_note(tg: Target) -> str:
    """What sigma the positive kernel has and, for the adaptive rule, what was tested to get it."""
    if tg.config.sigma_rule is not SigmaRule.ADAPTIVE:
        return f"σ = {tg.sigma_px:g} px (fixed)"
    core = tg.config.core_radius_sigmas
    candidates = ", ".join(f"{c:g}" for c in tg.config.sigma_candidates_px)
    return (f"σ = {tg.sigma_px:g} px: largest of {candidates} whose\n{core:g}σ core (ring) holds no agent's box "
            f"at t + 2 s")


def _core_radius_px(tg: Target) -> float:
    """The radius of the core disc the adaptive rule kept clear (0 for a fixed sigma)."""
    return tg.config.core_radius_sigmas * tg.sigma_px if tg.config.sigma_rule is SigmaRule.ADAPTIVE else 0.0


def _boxes_in_view(tg: Target) -> int:
    """How many of the negative agents' boxes overlap the image."""
    h, w = tg.shape
    boxes = tg.footprints_px[np.isin(tg.footprint_agents, tg.negative_agents)]  # (K, 4, 2)
    low, high = boxes.min(1), boxes.max(1)
    return int(((high >= -0.5) & (low <= np.array([h, w]) - 0.5)).all(1).sum())


def _describe(config: TargetConfig) -> str:
    parts = {"goal_only": "goal only", "road_and_agents": "road + agents"}[config.composition.value]
    loss = {"l2": "L2", "relaxed_hourglass": "hourglass"}[config.loss.value]
    region = {"whole_image": "whole image", "centre_patch": "centre patch"}[config.loss_region.value]
    return f"{parts}, {config.sigma_rule.value} σ, {loss}, {region}"


def _show(fig: Figure, ax, image: np.ndarray, title: str, cmap: str, vmin: float, vmax: float,
          ticks: tuple[float, ...] | None = None) -> None:
    im = ax.imshow(image, cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    bar.ax.tick_params(labelsize=8)
    if ticks is not None:
        bar.set_ticks(list(ticks))
    _style(ax, title)


def _style(ax, title: str) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])


def _mark_goal(ax, tg: Target) -> None:
    ax.scatter([tg.goal_px[1]], [tg.goal_px[0]], **_GOAL_STYLE)
    _keep_view(ax, tg)


def _ring_core(ax, tg: Target) -> None:
    if _core_radius_px(tg) > 0:
        ax.add_patch(Circle((tg.goal_px[1], tg.goal_px[0]), _core_radius_px(tg), fill=False, edgecolor=_CORE_COLOUR,
                            linewidth=1.4))


def _outline_boxes(ax, tg: Target, agents: np.ndarray) -> None:
    """The boxes at t + 2 s of `agents` (indices among tg.footprint_agents)."""
    for corners in tg.footprints_px[np.isin(tg.footprint_agents, agents)]:
        ax.add_patch(Polygon(corners[:, ::-1], closed=True, fill=False, edgecolor=_BOX_COLOUR, linewidth=0.9))


def _zoom_on_goal(ax, tg: Target) -> None:
    """Show the ZOOM_HALF_PX pixels around a goal in the image on each side (its kernel reaches
    3 sigma, 15 px at most); the whole image when the goal lies outside it."""
    row, col = tg.goal_pixel
    h, w = tg.shape
    if 0 <= row < h and 0 <= col < w:
        ax.set_xlim(col - ZOOM_HALF_PX - 0.5, col + ZOOM_HALF_PX + 0.5)
        ax.set_ylim(row + ZOOM_HALF_PX + 0.5, row - ZOOM_HALF_PX - 0.5)


def _outline_patch(ax, tg: Target) -> None:
    row0, col0, row1, col1 = tg.patch
    ax.add_patch(Rectangle((col0 - 0.5, row0 - 0.5), col1 - col0, row1 - row0, fill=False, edgecolor=_PATCH_COLOUR,
                           linewidth=1.4, linestyle="--"))


def _keep_view(ax, tg: Target) -> None:
    h, w = tg.shape
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)


def _draw_composite(ax, raster: Raster, tg: Target) -> None:
    """The raster composite, the agents' boxes 2 s ahead (red: negative kernel, white: follower),
    the goal and the core disc of its kernel."""
    ax.imshow(raster.composite(), interpolation="nearest")
    negative = set(tg.negative_agents.tolist())
    for agent, corners in zip(tg.footprint_agents.tolist(), tg.footprints_px):
        colour = _BOX_COLOUR if agent in negative else "white"
        ax.add_patch(Polygon(corners[:, ::-1], closed=True, fill=False, edgecolor=colour, linewidth=1.5,
                             linestyle=":" if agent not in negative else "-"))
    ax.scatter([tg.goal_px[1]], [tg.goal_px[0]], label="goal: logged ego in 2 s", **_GOAL_STYLE)
    _ring_core(ax, tg)
    ax.plot([], [], color=_CORE_COLOUR, linewidth=1.1, label=f"goal kernel's {tg.config.core_radius_sigmas:g}σ core")
    ax.plot([], [], color=_BOX_COLOUR, linewidth=1.1, label="agents in 2 s (negative kernel)")
    ax.plot([], [], color="white", linewidth=1.1, linestyle=":", label="followers in 2 s (no kernel)")
    ax.legend(loc="lower left", fontsize=7.5, framealpha=0.75, facecolor="#222", labelcolor="white",
              edgecolor="none", borderaxespad=0.3)
    _style(ax, "raster composite (history fades)\nagents blue, ego orange, route tinted")
    _keep_view(ax, tg)


def _draw_overlay(fig: Figure, ax, raster: Raster, tg: Target) -> None:
    """The raster composite with the M2d target blended over it where it departs from 0.5
    on the road: red towards 1 (the goal), blue towards 0 (other agents)."""
    ax.imshow(raster.composite(), interpolation="nearest")
    shown = np.ma.masked_where(~tg.road_mask | (np.abs(tg.heatmap - 0.5) < 0.02), tg.heatmap)
    im = ax.imshow(shown, cmap="coolwarm", vmin=0.0, vmax=1.0, alpha=0.85, interpolation="nearest")
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    bar.ax.tick_params(labelsize=8)
    _style(ax, "M2d target over the raster (on-road, ≠ 0.5)\nred: goal, blue: agents; loss inside the patch")


def _write_png_atomically(fig: Figure, out_path: Path) -> None:
    """Through a temporary file beside `out_path`, opened as `open` would: its mode, and so the
    PNG's, is 0666 less the umask (tempfile.mkstemp's 0600 would stick to the PNG)."""
    tmp = out_path.with_name(f".{out_path.name}.{uuid.uuid4().hex}.tmp")
    try:
        fig.savefig(tmp, format="png", dpi=_DPI)
        os.replace(tmp, out_path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
