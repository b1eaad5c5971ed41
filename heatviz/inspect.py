"""`heatviz inspect`: one picture of a step's ground truth and of what planners predict there, for
people who would rather look than read.

`inspect_figure(scene, t, out_path, target="M2d")` writes a PNG of `inspect_size_px()`: the top
row holds the raster composite (the logged ego's goal 2 s ahead, the other agents' boxes 2 s
ahead, who got a negative kernel and who was left out as a follower) and the target heatmap of
the chosen configuration (`target`, a TARGET_CONFIGS key: M2a-M2d or M3; `heatviz inspect
--target`) and of the up to three before it in TARGET_CONFIGS order (M2d: M2a to M2d; M3: M2b to
M3); the bottom row takes the chosen one apart: positive kernel (with the core disc its adaptive
sigma kept clear of the other agents' boxes), summed negative kernels (one over each agent's box;
for M3 also along the way to each goal), road mask, loss weight map, and the target over the
raster, with the loss region outlined. Where the chosen target is 0 beyond a red light's stop line
(M3's stop_at_red), that zone is hatched on its panel and on the overlay and a title counts its
pixels. With planners (`predict_at`), one more row per planner shows its prediction at step t,
after its own closed loop has driven from the scene's start to t (or, open loop, on the logged
state at t): a heatmap planner's heatmap on the region its argmax searched and in full, its goal,
top-k and plan, the target in the same frame (the planner's own configuration when its name is a
TARGET_CONFIGS key, else the chosen one) and the difference; M1's cost map and plan; M0's, the
log's and the expert's plan. Colour maps are the viewers' (heatviz.palette), each with
its colour bar. Drawn with matplotlib's Agg canvas (no display, no pyplot state) and written through
a temporary file in the same folder, so a failure leaves no half-written file.
"""

from __future__ import annotations

import dataclasses
import enum
import os
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon, Rectangle

from heatviz.palette import HEATMAP_COLORMAP, diverging_rgb
from planner_core import simulation as sim
from planner_core.bev.raster import Raster, RasterConfig, Rasterizer
from planner_core.bev.targets import (
    TARGET_CONFIGS,
    Composition,
    LossRegion,
    SigmaRule,
    Target,
    TargetBuilder,
    TargetConfig,
    TargetLoss,
    build_target_from_raster,
    road_mask_of,
)
from planner_core.models.base import Observation, Planner, PlanOutput
from planner_core.models.learned import Rasterizers
from planner_core.models.plan_diagnostics import drawable_heatmap, goal_region
from planner_core.models.zoo import ModelKind
from planner_core.runtime.threads import inference_threads
from planner_core.world.scene import EgoState, Scene

INSPECT_SIZE_PX = (2000, 820)  # (width, height) of the ground-truth rows; each planner adds a row
PLANNER_ROW_HEIGHT_PX = 410
DEFAULT_TARGET = "M2d"  # the shipped heatmap planner's configuration
TOP_ROW_TARGETS = 4  # target panels in the first row: the chosen configuration and those before it
ZOOM_HALF_PX = 18  # the positive kernel's panel shows this many pixels around the goal on each side
_DPI = 100
_TITLE_PX, _BOTTOM_PX = 110, 60
_HEATMAP_CMAP = HEATMAP_COLORMAP  # the viewers' colour map, so a heatmap reads the same everywhere
_DIVERGING_CMAP = ListedColormap(diverging_rgb(np.linspace(-1.0, 1.0, 256)[None])[0] / 255.0, name="heatviz_diverging")
_GOAL_STYLE = dict(marker="o", s=170, facecolors="none", edgecolors="#39ff14", linewidths=1.8)
_PATCH_COLOUR = "#00e5ff"
_CORE_COLOUR = "#ff9f1c"
_BOX_COLOUR = "#ff4d4d"
_RED_ZONE_COLOUR = "#ff2020"
_PLAN_COLOUR = "#ff50c8"  # palette.PLAN_COLOUR
_LOG_FUTURE_COLOUR = "white"
_MODES_COLOUR = "#ffc800"  # palette.BEV_MODES_COLOUR


class LoopMode(enum.Enum):
    CLOSED = "closed"  # each planner drives its own ego from the scene's start to the step
    OPEN = "open"  # each planner plans once, on the logged state at the step


class InspectError(ValueError):
    """An inspect request that cannot be drawn; the message says what would be valid."""


@dataclass(frozen=True)
class Prediction:
    """One planner at the inspected step: what it saw (`raster`, from its `ego`), what it planned,
    the target it is compared with in the same frame (`target_config_for`; None where the log has
    no 2 s future) and the region its argmax searched on the road (None without a heatmap)."""

    planner: str
    kind: ModelKind | None  # None: a reference planner (log, expert)
    plan: PlanOutput
    raster: Raster
    ego: EgoState
    target: Target | None
    region: np.ndarray | None  # (H, W) bool


@dataclass(frozen=True)
class InspectView:
    """How the predictions were made: `mode` (None: ground truth only) and the closed loop's
    first step."""

    mode: LoopMode | None = None
    start_step: int = sim.SimConfig().start_step

    def describe(self) -> str:
        if self.mode is LoopMode.CLOSED:
            return f"closed loop from step {self.start_step}"
        if self.mode is LoopMode.OPEN:
            return "open loop on the log"
        return "ground truth on the log"


def inspect_size_px(planner_rows: int = 0) -> tuple[int, int]:
    """(width, height) of the written PNG with `planner_rows` prediction rows."""
    width, height = INSPECT_SIZE_PX
    return width, height + PLANNER_ROW_HEIGHT_PX * planner_rows


def valid_steps(scene: Scene, mode: LoopMode | None, sim_config: sim.SimConfig = sim.SimConfig()) -> range:
    """The steps inspect can show: those with a 2 s future in the log, and in closed loop those
    the loop reaches (from its start step)."""
    last = scene.num_steps - 1 - TARGET_CONFIGS["M2d"].horizon_steps(scene.dt)
    first = sim_config.start_step if mode is LoopMode.CLOSED else 0
    return range(first, last + 1)


def check_step(scene: Scene, t: int, mode: LoopMode | None, sim_config: sim.SimConfig = sim.SimConfig()) -> None:
    """InspectError naming the valid steps unless step t can be shown."""
    steps = valid_steps(scene, mode, sim_config)
    if isinstance(t, (int, np.integer)) and not isinstance(t, bool) and t in steps:
        return
    valid = f"valid steps are {steps.start}..{steps.stop - 1}" if len(steps) else "no step can be shown"
    why = f" (the closed loop starts at step {sim_config.start_step}; --open-loop takes 0..{steps.stop - 1})" \
        if mode is LoopMode.CLOSED and len(steps) else ""
    raise InspectError(f"step {t!r} is outside scene {scene.id} ({scene.num_steps} log steps, each needing a "
                       f"2 s future): {valid}{why}")


def check_target(target: str) -> TargetConfig:
    """The TargetConfig named `target`; InspectError naming the valid ones otherwise."""
    if target not in TARGET_CONFIGS:
        raise InspectError(f"no target configuration {target!r}; valid: {', '.join(TARGET_CONFIGS)}")
    return TARGET_CONFIGS[target]


def top_row_targets(target: str) -> list[str]:
    """The configurations the first row shows: `target` and the up to three before it in
    TARGET_CONFIGS order (M2d: M2a M2b M2c M2d; M3: M2b M2c M2d M3)."""
    names = list(TARGET_CONFIGS)
    end = names.index(check_target(target).name) + 1
    return names[max(0, end - TOP_ROW_TARGETS):end]


def model_id_of(planner) -> str:
    """The model a planner is: a learned one's model id (a candidate checkpoint is named by its
    file, but an M3 is an M3), else its name."""
    return getattr(planner, "model_id", planner.name)


def target_config_for(model_id: str, target: str) -> TargetConfig:
    """The configuration a planner's prediction is compared with: its own when its model id
    (model_id_of) is a TARGET_CONFIGS key (an M3 planner with the M3 target), else `target`'s."""
    return TARGET_CONFIGS.get(model_id) or check_target(target)


def inspect_targets(scene: Scene, t: int, raster_config: RasterConfig = RasterConfig()
                    ) -> tuple[Raster, dict[str, Target]]:
    """The raster of step t from the logged ego and the target of every TARGET_CONFIGS entry in
    its frame. Raises InspectError naming the valid steps when t has no 2 s future."""
    check_step(scene, t, None)
    builder = TargetBuilder(scene)
    raster = Rasterizer(scene, raster_config).rasterize(t, EgoState.from_log(scene.ego, t, raster_config.history_steps))
    road = None if scene.map.is_empty else road_mask_of(raster)
    return raster, {name: builder.build(t, raster.frame, road, config) for name, config in TARGET_CONFIGS.items()}


def prediction_kind(planner: Planner, plan: PlanOutput) -> ModelKind | None:
    """What a planner shows of its reasoning: a heatmap, a cost map, only regressed waypoints
    (learned, M0), or nothing but its plan (the log, the expert: None)."""
    if plan.heatmap is not None:
        return ModelKind.HEATMAP
    if "cost_map" in plan.extras:
        return ModelKind.COST_MAP
    return ModelKind.REGRESSION if getattr(planner, "info", None) is not None else None


def predict_at(scene: Scene, t: int, planners: Sequence[Planner], mode: LoopMode,
               sim_config: sim.SimConfig = sim.SimConfig(), raster_config: RasterConfig = RasterConfig(),
               target: str = DEFAULT_TARGET) -> list[Prediction]:
    """Each planner's Prediction at step t: in closed loop after driving its own ego from
    `sim_config.start_step` to t (other agents as `sim_config.agents` says), in open loop on the
    logged ego at t; compared with the target of `target_config_for(model_id_of(planner), target)`.
    Raises InspectError naming the valid steps or configurations."""
    check_step(scene, t, mode, sim_config)
    check_target(target)
    rasterizers = Rasterizers(scene, raster_config)
    with inference_threads():
        return [_predict(scene, t, planner, rasterizers.for_planner(planner), mode, sim_config,
                         target_config_for(model_id_of(planner), target)) for planner in planners]


def _predict(scene: Scene, t: int, planner: Planner, rasterizer: Rasterizer, mode: LoopMode,
             sim_config: sim.SimConfig, target_config: TargetConfig) -> Prediction:
    if mode is LoopMode.CLOSED:
        config = dataclasses.replace(sim_config, num_steps=t - sim_config.start_step + 1, with_metrics=False)
        *_, record = sim.run(scene, planner, rasterizer, config)
        ego, raster, plan = record.ego, record.raster, record.plan
    else:
        planner.reset(scene)
        ego = EgoState.from_log(scene.ego, t, rasterizer.config.history_steps, scene.dt)
        raster = rasterizer.rasterize(t, ego)
        plan = planner.plan(Observation(scene=scene, t=t, ego=ego, raster=raster))
    target = build_target_from_raster(scene, t, raster, target_config)
    return Prediction(planner.name, prediction_kind(planner, plan), plan, raster, ego, target,
                      goal_region(plan, raster))


def inspect_figure(scene: Scene, t: int, out_path: Path, raster_config: RasterConfig = RasterConfig(),
                   planners: Sequence[Planner] = (), mode: LoopMode = LoopMode.CLOSED,
                   sim_config: sim.SimConfig = sim.SimConfig(), target: str = DEFAULT_TARGET) -> Path:
    """Write the inspect picture of step t of `scene` to `out_path` (.png, in an existing folder),
    taking the `target` configuration apart, with a row per planner in `planners` (predicted as
    `mode` says), and return the path. Raises InspectError for a bad path, step or target."""
    out_path = Path(out_path)
    if out_path.suffix.lower() != ".png":
        raise InspectError(f"the inspect figure is a PNG: give a path ending in .png, got {str(out_path)!r}")
    if not out_path.parent.is_dir():
        raise InspectError(f"folder {str(out_path.parent)!r} does not exist; create it or choose another")
    check_target(target)
    view = InspectView(mode if planners else None, sim_config.start_step)
    check_step(scene, t, view.mode, sim_config)
    raster, targets = inspect_targets(scene, t, raster_config)
    predictions = predict_at(scene, t, planners, mode, sim_config, raster_config, target) if planners else []
    figure = draw_inspect(scene, t, raster, targets, predictions, view, target)
    _write_png_atomically(figure, out_path)
    return out_path


def inspect_title(scene: Scene, t: int, view: InspectView) -> str:
    """"<scene> · step 59 · 5.9 s · <how the predictions were made>": the log step t and t x dt."""
    return f"{scene.id} · step {t} · {t * scene.dt:.1f} s · {view.describe()}"


def draw_inspect(scene: Scene, t: int, raster: Raster, targets: dict[str, Target],
                 predictions: Sequence[Prediction] = (), view: InspectView = InspectView(),
                 target: str = DEFAULT_TARGET) -> Figure:
    """The inspect figure (inspect_size_px(len(predictions)) at 100 dpi) of a raster, its targets
    by config name (the `target` one taken apart) and a row per planner's prediction."""
    width_px, height_px = inspect_size_px(len(predictions))
    fig = Figure(figsize=(width_px / _DPI, height_px / _DPI), dpi=_DPI, facecolor="white")
    FigureCanvasAgg(fig)
    rows = 2 + len(predictions)
    top = 1.0 - _TITLE_PX / height_px  # the title and the bottom margin keep their height in pixels
    bottom = _BOTTOM_PX / height_px
    axes = fig.subplots(rows, 5, squeeze=False, gridspec_kw=dict(left=0.01, right=0.985, top=top, bottom=bottom,
                                                                 wspace=0.14, hspace=0.2 + 0.05 * len(predictions)))
    main = targets[check_target(target).name]
    speed = float(scene.ego.speed[t])
    fig.suptitle(f"{inspect_title(scene, t, view)}\nlogged ego {speed:.1f} m/s · "
                 f"goal {main.goal_ego_m[0]:.1f} m ahead, {main.goal_ego_m[1]:+.1f} m left in 2 s · "
                 f"{raster.frame.config.pixel_size_m:g} m/px, ego heading right",
                 fontsize=13, fontweight="bold")
    _draw_ground_truth(fig, axes[:2], raster, targets, main)
    for row, prediction in zip(axes[2:], predictions):
        _draw_prediction(fig, row, scene, t, prediction, view)
    return fig


def _draw_ground_truth(fig: Figure, axes, raster: Raster, targets: dict[str, Target], main: Target) -> None:
    """The first row: the composite and the target of `main`'s configuration and of those before
    it; the second: `main` taken apart."""
    _draw_composite(axes[0, 0], raster, main)
    shown = top_row_targets(main.config.name)
    for ax, name in zip(axes[0, 1:], shown):
        tg = targets[name]
        _show(fig, ax, tg.heatmap, f"{name} target  ·  σ = {tg.sigma_px:g} px\n{_describe(tg.config)}"
              f"{_red_zone_line(tg)}", _HEATMAP_CMAP, 0.0, 1.0)
        _hatch_red_zone(ax, tg)
        _mark_goal(ax, tg)
        if tg is main:
            _outline_patch(ax, tg)
    for ax in axes[0, 1 + len(shown):]:
        ax.set_axis_off()

    name = main.config.name
    _show(fig, axes[1, 0], main.positive, f"{name} positive kernel at the goal (zoomed), cut at 3σ\n"
          f"{_sigma_note(main)}", _HEATMAP_CMAP, 0.0, 1.0)
    _outline_boxes(axes[1, 0], main, main.footprint_agents)
    _ring_core(axes[1, 0], main)
    _show(fig, axes[1, 1], main.negative, _negative_title(main, raster), _HEATMAP_CMAP, 0.0,
          max(1.0, float(main.negative.max())))
    _outline_boxes(axes[1, 1], main, main.negative_agents)
    _show(fig, axes[1, 2], main.road_mask.astype(np.float32), _road_mask_title(main.config),
          _HEATMAP_CMAP, 0.0, 1.0, ticks=(0.0, 1.0))
    weight = main.loss_weight.astype(np.float32)
    low = float(min(main.config.relaxed_weight, weight.min()))
    _show(fig, axes[1, 3], weight, _loss_weight_title(main.config), _HEATMAP_CMAP, low, 1.0,
          ticks=(low, 1.0))
    _draw_overlay(fig, axes[1, 4], raster, main)
    for ax in axes[1]:
        _mark_goal(ax, main)
        _outline_patch(ax, main)
    _zoom_on_goal(axes[1, 0], main)


def _negative_title(tg: Target, raster: Raster) -> str:
    name = tg.config.name
    if tg.config.composition is Composition.GOAL_ONLY:
        return f"{name} negative kernels: none\n(goal only: the positive kernel on zeros)"
    n = len(tg.followers)
    followers = f", {n} follower{'s' if n > 1 else ''} left out" if n else ""
    way = "\nand, in the loss region, along the way to each goal" if tg.config.swept_negatives else ""
    sigma_m = tg.config.negative_sigma_px * raster.frame.config.pixel_size_m
    return (f"{name} negative kernels (sum): agents' boxes at t + 2 s{way}\n1 on the box, σ = {sigma_m:g} m "
            f"outside; {_boxes_in_view(tg)} in view of {len(tg.negative_agents)}{followers}")


def _road_mask_title(config: TargetConfig) -> str:
    if config.composition is Composition.GOAL_ONLY:
        return f"{config.name} road mask\n(none: goal only, every pixel counts)"
    return f"{config.name} road mask\n(drivable area, off-road = 0)"


def _loss_weight_title(config: TargetConfig) -> str:
    if config.loss is TargetLoss.L2:
        return f"{config.name} loss weight (L2)\n1 everywhere"
    return f"{config.name} loss weight (relaxed hourglass)\n{config.relaxed_weight:g} where target = 0.5, else 1"


def _red_zone_line(tg: Target) -> str:
    """A title's last line saying why a junction is dark: the pixels zeroed beyond a red light's
    stop line the log stops at ("" when there are none)."""
    n = int(tg.red_zone.sum())
    return f"\n0 beyond the red light's stop line ({n} px)" if n else ""


def _hatch_red_zone(ax, tg: Target) -> None:
    """Outline and hatch the red-light zone (the view stays the image)."""
    if not tg.red_zone.any():
        return
    zone = tg.red_zone.astype(np.float32)
    hatch = ax.contourf(zone, levels=[0.5, 1.5], colors="none", hatches=["//"])
    hatch.set_edgecolor(_RED_ZONE_COLOUR)
    hatch.set_linewidth(0.0)
    ax.contour(zone, levels=[0.5], colors=_RED_ZONE_COLOUR, linewidths=1.4)
    _keep_view(ax, tg)


def _draw_prediction(fig: Figure, axes, scene: Scene, t: int, p: Prediction, view: InspectView) -> None:
    """One planner's row: its raster with plan, goal, top-k and the log's 2 s future, then what
    its kind has (heatmap: on the goal region, in full, the target it is compared with in its
    frame, the difference; cost map); the rest of the row stays empty."""
    how = "open loop: logged ego" if view.mode is LoopMode.OPEN else "closed loop: its own ego"
    _draw_plan(axes[0], scene, t, p, f"{p.planner} plan · {how}, {p.ego.speed:.1f} m/s\n"
                                     "goal, top-k, log's 2 s future (dashed)")
    used = 1
    heatmap = drawable_heatmap(p.plan, p.raster.shape)
    if p.kind is ModelKind.HEATMAP and heatmap is not None:
        region = p.region
        inside = heatmap[region]
        _show(fig, axes[1], np.ma.masked_where(~region, heatmap),
              f"{p.planner} heatmap on its goal region\n(searched box on the road): {inside.min():.2f}–"
              f"{inside.max():.2f}", _HEATMAP_CMAP, 0.0, 1.0)
        _draw_goals(axes[1], p)
        _show(fig, axes[2], heatmap, f"{p.planner} heatmap, full image\n(outside the box: never searched)",
              _HEATMAP_CMAP, 0.0, 1.0)
        _outline_box(axes[2], p.plan.search_box)
        used = 3
        if p.target is not None:
            name = p.target.config.name
            _show(fig, axes[3], p.target.heatmap, f"{name} target in {p.planner}'s frame\n(its ego at step {t})"
                  f"{_red_zone_line(p.target)}", _HEATMAP_CMAP, 0.0, 1.0)
            _hatch_red_zone(axes[3], p.target)
            _mark_goal(axes[3], p.target)
            difference = np.ma.masked_where(~region, heatmap - p.target.heatmap)
            _show(fig, axes[4], difference, f"{p.planner} heatmap − {name} target on the goal region\n"
                  "red above, blue below", _DIVERGING_CMAP, -1.0, 1.0)
            used = 5
    elif p.kind is ModelKind.COST_MAP:
        cost = np.asarray(p.plan.extras["cost_map"], np.float32)
        _show(fig, axes[1], cost, f"{p.planner} cost map (low = preferred), {cost.min():.2f}–{cost.max():.2f}\n"
              "candidates (white), the chosen one (yellow), plan (pink)",
              _HEATMAP_CMAP, float(cost.min()), float(max(cost.max(), cost.min() + 1e-6)))
        _draw_candidates(axes[1], p)
        _draw_waypoints(axes[1], p)
        used = 2
    for ax in axes[used:]:
        ax.set_axis_off()


def _draw_plan(ax, scene: Scene, t: int, p: Prediction, title: str) -> None:
    ax.imshow(p.raster.composite(), interpolation="nearest")
    future = np.stack([scene.ego.x[t + 1:t + 21], scene.ego.y[t + 1:t + 21]], -1)
    rc = p.raster.frame.world_to_pixel(future)
    ax.plot(rc[:, 1], rc[:, 0], color=_LOG_FUTURE_COLOUR, linewidth=1.2, linestyle="--")
    _draw_waypoints(ax, p)
    _draw_goals(ax, p)
    _style(ax, title)
    h, w = p.raster.shape
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)


def _draw_waypoints(ax, p: Prediction) -> None:
    if np.isfinite(p.plan.waypoints[:, :2]).all():
        rc = p.raster.frame.ego_to_pixel(p.plan.waypoints[:, :2])
        ax.plot(rc[:, 1], rc[:, 0], color=_PLAN_COLOUR, linewidth=1.8, marker=".", markersize=3)


def _draw_candidates(ax, p: Prediction) -> None:
    """M1's candidate trajectories (extras candidates_px (K, 20, 2), row and col), the chosen one
    bold with its cost."""
    candidates = p.plan.extras.get("candidates_px")
    if candidates is None:
        return
    costs = p.plan.extras.get("candidate_costs")
    chosen = p.plan.extras.get("chosen_candidate")
    for path in np.asarray(candidates):
        ax.plot(path[:, 1], path[:, 0], color="white", linewidth=0.5, alpha=0.45)
    if chosen is not None:
        k = int(np.asarray(chosen).reshape(-1)[0])
        path = np.asarray(candidates)[k]
        ax.plot(path[:, 1], path[:, 0], color=_MODES_COLOUR, linewidth=2.0)
        if costs is not None:
            ax.annotate(f"cost {float(np.asarray(costs)[k]):.2f}", (path[-1, 1], path[-1, 0]), xytext=(4, 4),
                        textcoords="offset points", fontsize=7, color=_MODES_COLOUR)


def _draw_goals(ax, p: Prediction) -> None:
    """The chosen goal (ring) and the top-k alternatives with their scores."""
    plan = p.plan
    if plan.topk_goals_px is not None and plan.topk_scores is not None:
        for (row, col), score in zip(np.asarray(plan.topk_goals_px)[1:], np.asarray(plan.topk_scores)[1:]):
            ax.scatter([col], [row], marker="x", s=40, color=_MODES_COLOUR, linewidths=1.4)
            ax.annotate(f"{score:.2f}", (col, row), xytext=(4, -4), textcoords="offset points", fontsize=7,
                        color=_MODES_COLOUR)
    if plan.goal_px is not None and np.isfinite(plan.goal_px).all():
        ax.scatter([plan.goal_px[1]], [plan.goal_px[0]], **_GOAL_STYLE)


def _outline_box(ax, box: tuple[int, int, int, int] | None) -> None:
    if box is not None:
        row0, col0, row1, col1 = box
        ax.add_patch(Rectangle((col0 - 0.5, row0 - 0.5), col1 - col0, row1 - row0, fill=False,
                               edgecolor=_PATCH_COLOUR, linewidth=1.4, linestyle="--"))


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
    bar.set_ticks(list(ticks) if ticks is not None else list(np.linspace(vmin, vmax, 5)))  # ends = the range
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
    no_kernel = "followers in 2 s (no kernel)" if tg.config.composition is Composition.ROAD_AND_AGENTS \
        else "agents in 2 s (goal only: no kernel)"
    ax.plot([], [], color="white", linewidth=1.1, linestyle=":", label=no_kernel)
    ax.legend(loc="lower left", fontsize=7.5, framealpha=0.75, facecolor="#222", labelcolor="white",
              edgecolor="none", borderaxespad=0.3)
    _style(ax, "raster composite (history fades)\nagents blue, ego orange, route tinted")
    _keep_view(ax, tg)


def _draw_overlay(fig: Figure, ax, raster: Raster, tg: Target) -> None:
    """The raster composite with the target blended over it where it departs from 0.5 on the
    road: red towards 1 (the goal), blue towards 0 (other agents, a red light's zone, hatched)."""
    ax.imshow(raster.composite(), interpolation="nearest")
    shown = np.ma.masked_where(~tg.road_mask | (np.abs(tg.heatmap - 0.5) < 0.02), tg.heatmap)
    im = ax.imshow(shown, cmap=_DIVERGING_CMAP, vmin=0.0, vmax=1.0, alpha=0.85, interpolation="nearest")
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    bar.ax.tick_params(labelsize=8)
    _hatch_red_zone(ax, tg)
    region = "inside the patch" if tg.config.loss_region is LossRegion.CENTRE_PATCH else "on the whole image"
    _style(ax, f"{tg.config.name} target over the raster (on-road, ≠ 0.5)\nred: goal, blue: agents; "
               f"loss {region}{_red_zone_line(tg)}")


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
