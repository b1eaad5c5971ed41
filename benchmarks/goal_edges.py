"""Where on the road does a heatmap model put its goal? An open-loop probe on fresh procedural
scenes (seeds 9000-9999, in no suite and no training set): at every fifth logged step the ego
sits on its log, the model plans, and its goal is compared with the log's pose 2 s ahead, in the
ego's frame, for each goal selection given.

    python -m benchmarks.goal_edges --models M2d --seeds 9040 9046 --blur 0 1 2
    python -m benchmarks.goal_edges --models M2d --profile intersection-9028 30 --out profile.png

The target's goal kernel (sigma 5 px over a lane 7 px wide) is nearly flat across the lane: its
value 1.5 m to the side is 0.92 of its peak, and a kernel beside the road's edge is cut off there
(off-road is 0). On such a flat top the heatmap's pixel-level ripples (the 2x2 pattern of the
PixelShuffle head, and a rise towards the cut) decide where the argmax lands, 1-1.5 m to the side
of the lane's centre, and in closed loop the ego follows it there. A Gaussian blur of the heatmap
before the argmax (`--goal-blur`) averages the ripples out. Printed per family and selection: the
mean lateral error (left +), its mean size, the share above 1 m, the median goal error, and the
share of goals on a road-edge pixel (a road pixel with an off-road neighbour) beside the share of
the logged goals that are. `--profile SCENE STEP` draws the heatmap and the target along the
line across the road through the logged goal.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.figure_path import checked_figure_path
from benchmarks.fresh_seeds import add_seeds_argument, fresh_seeds

FAMILIES = ("follow", "intersection", "nudge", "slowlead", "lanechange")
STEP_EVERY = 5
SIDE_ERROR_M = 1.0  # a goal this far to the side of the log's is a lane's half width off
PROFILE_BLUR_PX = 1.0  # the blur the profile draws beside the heatmap (M3's own goal rule)


def edge_pixels(road: np.ndarray) -> np.ndarray:
    """(H, W) bool: road pixels with an off-road 4-neighbour. The image's border is not an edge
    (what lies beyond it is unknown), so the mask is padded by replication."""
    road = np.asarray(road, bool)
    padded = np.pad(road, 1, mode="edge")
    neighbours_on_road = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return road & ~neighbours_on_road


@dataclass(frozen=True)
class GoalProbe:
    """One step: the goal's error against the log's 2 s pose (ego frame, metres), and whether the
    chosen and the logged goal pixels are road-edge pixels."""

    family: str
    error_m: tuple[float, float]
    on_edge: bool
    log_on_edge: bool


def summary_line(label: str, probes: list[GoalProbe]) -> str:
    err = np.array([p.error_m for p in probes], float).reshape(-1, 2)
    lateral = err[:, 1]
    return (f"{label}: {len(probes)} steps, lateral {lateral.mean():+.2f} m (mean), |lateral| {np.abs(lateral).mean():.2f} m, "
            f"> {SIDE_ERROR_M:g} m {np.mean(np.abs(lateral) > SIDE_ERROR_M):.0%}, goal error {np.median(np.hypot(*err.T)):.2f} m "
            f"(median), on the road's edge {np.mean([p.on_edge for p in probes]):.0%} "
            f"(logged goals {np.mean([p.log_on_edge for p in probes]):.0%})")


def _pixel(px: np.ndarray, shape: tuple[int, int]) -> tuple[int, int]:
    r, c = (int(round(float(v))) for v in px)
    return min(max(r, 0), shape[0] - 1), min(max(c, 0), shape[1] - 1)


def probe(model_id: str, blurs: list[float], seeds: range) -> dict[float, list[GoalProbe]]:
    from planner_core.bev.targets import road_mask_of
    from planner_core.models.base import Observation
    from planner_core.models.goal_selection import GoalSelection
    from planner_core.models.learned import Rasterizers
    from planner_core.models.registry import build_planner
    from planner_core.sources import load_scene
    from planner_core.world.scene import EgoState

    planners = {blur: build_planner(model_id, GoalSelection(blur_sigma_px=blur)) for blur in blurs}
    first = planners[blurs[0]]
    if not getattr(first, "has_heatmap", False):
        raise SystemExit(f"{model_id} has no heatmap; give a heatmap model (M2a-M2d, M3)")
    out: dict[float, list[GoalProbe]] = {blur: [] for blur in blurs}
    for family in FAMILIES:
        for seed in seeds:
            scene = load_scene(f"{family}-{seed:04d}")
            rasterizer = Rasterizers(scene).for_planner(first)
            history = rasterizer.config.history_steps
            for t in range(history, scene.num_steps - 20, STEP_EVERY):
                ego = EgoState.from_log(scene.ego, t, history, scene.dt)
                raster = rasterizer.rasterize(t, ego)
                edges = edge_pixels(road_mask_of(raster))
                log_world = np.array([scene.ego.x[t + 20], scene.ego.y[t + 20]])
                log_px = raster.frame.world_to_pixel(log_world)
                cos, sin = np.cos(ego.yaw), np.sin(ego.yaw)
                dx, dy = log_world - (ego.x, ego.y)
                log_m = np.array([cos * dx + sin * dy, -sin * dx + cos * dy])
                for blur, planner in planners.items():
                    planner.reset(scene)
                    plan = planner.plan(Observation(scene, t, ego, raster))
                    error = plan.goal_m - log_m
                    out[blur].append(GoalProbe(family, (float(error[0]), float(error[1])),
                                               bool(edges[_pixel(plan.goal_px, edges.shape)]),
                                               bool(edges[_pixel(log_px, edges.shape)])))
    return out


def draw_profile(model_id: str, scene_id: str, step: int, out_path: str | Path) -> str:
    """The heatmap and the M2d target along the raster's row axis (across the road) through the
    logged goal's column; returns what was drawn, in words."""
    import matplotlib
    import torch

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from planner_core.bev.targets import build_target_from_raster, target_config
    from planner_core.models.base import Observation
    from planner_core.models.goal_selection import gaussian_blur
    from planner_core.models.learned import Rasterizers
    from planner_core.models.registry import build_planner
    from planner_core.sources import load_scene
    from planner_core.world.scene import EgoState

    planner = build_planner(model_id)
    scene = load_scene(scene_id)
    rasterizer = Rasterizers(scene).for_planner(planner)
    ego = EgoState.from_log(scene.ego, step, rasterizer.config.history_steps, scene.dt)
    raster = rasterizer.rasterize(step, ego)
    plan = planner.plan(Observation(scene, step, ego, raster))
    target = build_target_from_raster(scene, step, raster, target_config(model_id if model_id in ("M2a", "M2b", "M2c", "M3") else "M2d"))
    row, col = _pixel(target.goal_px, target.heatmap.shape)
    rows = np.arange(max(row - 12, 0), min(row + 13, target.heatmap.shape[0]))
    config = raster.frame.config
    lateral = (config.ego_row - rows) * config.pixel_size_m  # left +, as the raster frame's y
    heat = plan.heatmap[rows, col]
    blurred = gaussian_blur(torch.as_tensor(plan.heatmap)[None], PROFILE_BLUR_PX)[0].numpy()[rows, col]
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=120)
    ax.plot(lateral, target.heatmap[rows, col], "o-", color="tab:green", label=f"{model_id} target")
    ax.plot(lateral, heat, "s-", color="tab:orange", label=f"{model_id} heatmap")
    ax.plot(lateral, blurred, "^-", color="tab:purple", ms=4, lw=1, label=f"the heatmap blurred by {PROFILE_BLUR_PX:g} px")
    best = rows[int(np.argmax(heat))]
    best_blurred = rows[int(np.argmax(blurred))]
    ax.axvline(lateral[rows == row][0], color="tab:green", ls="--", lw=1, label="logged goal")
    ax.axvline(lateral[rows == best][0], color="tab:orange", ls=":", lw=1.5, label="heatmap's best pixel on this line")
    ax.axvline(lateral[rows == best_blurred][0], color="tab:purple", ls=":", lw=1.5, label="blurred heatmap's best")
    ax.set_xlabel("lateral position in the raster, m (left +)")
    ax.set_ylabel("value")
    ax.set_ylim(-0.02, 1.05)
    ax.invert_xaxis()  # the ego's right on the right, as seen from behind
    ax.set_title(f"{scene_id}, step {step}: across the road through the logged goal (column {col})", fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(out_path)
    plt.close(fig)
    return (f"wrote {out_path}: target peak {target.heatmap[row, col]:.2f} at {lateral[rows == row][0]:+.1f} m, "
            f"heatmap's best {heat.max():.2f} at {lateral[rows == best][0]:+.1f} m on that line, blurred by "
            f"{PROFILE_BLUR_PX:g} px at {lateral[rows == best_blurred][0]:+.1f} m")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.goal_edges", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["M2d"])
    add_seeds_argument(p, (9040, 9046))
    p.add_argument("--blur", nargs="+", type=float, default=[0.0, 1.0, 2.0],
                   help="goal blurs to compare, in pixels (0: the argmax; see --goal-blur)")
    p.add_argument("--profile", nargs=2, metavar=("SCENE", "STEP"), help="draw one step's profile instead")
    p.add_argument("--out", default="goal-profile.png", help="where --profile writes its PNG")
    args = p.parse_args(argv)
    if args.profile:
        scene_id, step = args.profile
        if not step.isdigit():
            p.error(f"--profile STEP must be a log step (an integer), got {step!r}")
        args.out = checked_figure_path(p, "--out", args.out)
        for model_id in args.models:
            print(draw_profile(model_id, scene_id, int(step), args.out))
        return 0
    seeds = fresh_seeds(p, args.seeds)
    if any(not 0.0 <= b <= 10.0 for b in args.blur):
        p.error(f"--blur values must lie in 0..10 pixels, got {args.blur}")
    for model_id in args.models:
        by_blur = probe(model_id, args.blur, seeds)
        for blur, probes in by_blur.items():
            selection = "argmax" if blur == 0 else f"blur {blur:g} px"
            for family in FAMILIES:
                print(summary_line(f"{model_id} {selection} {family}", [q for q in probes if q.family == family]))
            print(summary_line(f"{model_id} {selection} all", probes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
