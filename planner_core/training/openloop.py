"""Open-loop figures of a learned planner on held-out samples (ISSUE 4, item 7): goal error
(the model's goal to the logged goal), ADE and FDE of the waypoints against the log, and for the
heatmap planners the distance from the last waypoint to the goal it was given (the argmax), and
whether their heatmap has a goal peak at all: its value at the logged goal against its maximum."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from planner_core.bev.targets import ROAD_COVERAGE_THRESHOLD
from planner_core.models.costmap import CostMapPlanner
from planner_core.models.heatmap import GoalHeatmapModel, PixelGrid
from planner_core.models.zoo import Network
from planner_core.runtime.threads import inference_threads, spare_core_threads
from planner_core.training.batches import make_batch
from planner_core.training.checkpoint import OpenLoopFigures
from planner_core.training.samples import SampleSet


@torch.no_grad()
def predict(network: Network, raster: torch.Tensor, speed: torch.Tensor,
            rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Waypoints (B, 20, 3) and goal (B, 2), raster metres, of a network at inference."""
    if isinstance(network, GoalHeatmapModel):
        out = network.infer(raster, speed=speed)
        return out.waypoints, out.goal_m
    if isinstance(network, CostMapPlanner):
        out = network.infer(raster, speed, rotation)
        return out.waypoints, out.waypoints[:, -1, :2]
    waypoints = network.infer(raster, speed)
    return waypoints, waypoints[:, -1, :2]


@torch.no_grad()
def openloop_figures(network: Network, samples: SampleSet, batch_size: int = 32,
                     device: torch.device | str = "cpu") -> OpenLoopFigures:
    """The figures over every sample of `samples` (the network is left in eval mode)."""

    network.eval()
    grid = PixelGrid.of(samples.spec.raster.bev)
    goal_err, ade, fde, last_to_goal = [], [], [], []
    for start in range(0, len(samples), batch_size):
        idx = np.arange(start, min(start + batch_size, len(samples)))
        batch = make_batch(samples, idx, torch.device(device))
        waypoints, goal = predict(network, batch.raster, batch.speed, batch.rotation)
        log = batch.waypoints
        logged_goal = grid.to_metres(torch.from_numpy(np.ascontiguousarray(samples.goal_px[idx])).to(goal))
        dist = (waypoints[..., :2] - log[..., :2]).norm(dim=-1)  # (B, 20)
        goal_err.append((goal - logged_goal).norm(dim=-1))
        ade.append(dist.mean(-1))
        fde.append(dist[:, -1])
        last_to_goal.append((waypoints[:, -1, :2] - goal).norm(dim=-1))
    goal_err, ade, fde, last = (torch.cat(v).cpu().numpy() for v in (goal_err, ade, fde, last_to_goal))
    return OpenLoopFigures(
        num_samples=len(samples), goal_error_median_m=float(np.median(goal_err)),
        goal_error_mean_m=float(goal_err.mean()), ade_m=float(ade.mean()), fde_m=float(fde.mean()),
        last_to_goal_median_m=float(np.median(last)) if isinstance(network, GoalHeatmapModel) else None,
    )


@dataclass(frozen=True)
class PeakFigures:
    """Medians over samples of a heatmap planner's heatmap: at the logged goal's pixel, its
    maximum inside the goal search box, and its median over the drivable area (the target's 0.5
    plateau). A heatmap with a goal peak has at_goal and maximum well above on_road; one that
    learned only the road has all three near 0.5, and its argmax lands anywhere on the road."""

    at_goal: float
    maximum: float
    on_road: float


@torch.no_grad()
def peak_figures(network: GoalHeatmapModel, samples: SampleSet, batch_size: int = 32) -> PeakFigures:

    network.eval()
    at_goal, maximum, on_road = [], [], []
    r0, c0, r1, c1 = network.config.goal_search_box
    road_channel = samples.channel_names.index("drivable_area")
    for start in range(0, len(samples), batch_size):
        idx = np.arange(start, min(start + batch_size, len(samples)))
        batch = make_batch(samples, idx, torch.device("cpu"))
        heatmap = network.infer(batch.raster, speed=batch.speed).heatmap.numpy()  # (B, H, W)
        h, w = heatmap.shape[1:]
        rows, cols = np.clip(np.rint(samples.goal_px[idx]).astype(int), 0, [h - 1, w - 1]).T
        at_goal.append(heatmap[np.arange(len(idx)), rows, cols])
        maximum.append(heatmap[:, r0:r1, c0:c1].reshape(len(idx), -1).max(-1))
        road = samples.raster[idx, road_channel] >= ROAD_COVERAGE_THRESHOLD
        on_road.extend(float(np.median(m[r])) if r.any() else np.nan for m, r in zip(heatmap, road))
    return PeakFigures(float(np.median(np.concatenate(at_goal))), float(np.median(np.concatenate(maximum))),
                       float(np.nanmedian(on_road)))


# --- the open-loop table of the shipped models: python -m planner_core.training.openloop ----------

HELD_OUT_FIRST_SEED = 9000  # training draws from 1000 on (500 scenes + 30 validation by default)


@torch.no_grad()
def inference_ms(network: Network, samples: SampleSet, repeats: int = 30) -> float:
    """Median batch-1 CPU time of one inference, after a warm-up, on all cores but one (as
    `heatviz replay` runs them: a pool over every core stalls against any other busy thread)."""

    batch = make_batch(samples, np.array([0]), torch.device("cpu"))
    times = []
    with inference_threads():
        for i in range(repeats + 3):
            started = time.perf_counter()
            predict(network, batch.raster, batch.speed, batch.rotation)
            if i >= 3:
                times.append(1e3 * (time.perf_counter() - started))
    return float(np.median(times))


def openloop_table(model_ids: Sequence[str], scenes: int, step_stride: int, first_seed: int = HELD_OUT_FIRST_SEED,
                   progress: bool = True) -> str:
    """A Markdown table of every model's parameters, batch-1 inference time and open-loop figures on
    the same held-out samples (procedural scenes from `first_seed`, one sample every `step_stride`),
    each rendered in the raster its checkpoint was trained on."""
    from planner_core.bev.targets import TARGET_CONFIGS
    from planner_core.models.registry import shipped_weights
    from planner_core.training.checkpoint import load_checkpoint
    from planner_core.training.samples import SampleSpec, build_samples, scene_refs

    sample_sets: dict = {}  # raster config -> the samples drawn in it

    def samples_for(raster):
        if raster not in sample_sets:
            spec = SampleSpec(raster=raster, target=TARGET_CONFIGS["M2d"], step_stride=step_stride)
            sample_sets[raster] = build_samples(scene_refs(first_seed, scenes), spec, progress=progress)
        return sample_sets[raster]

    rows = [("| model | parameters | inference ms (batch 1) | goal error median / mean m | ADE m | FDE m "
             "| last waypoint to goal m | heatmap at goal / max / on road |"),
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for model_id in model_ids:
        network, info = load_checkpoint(shipped_weights(model_id), model_id)
        samples = samples_for(info.raster_config)
        figures = openloop_figures(network, samples)
        last = "—" if figures.last_to_goal_median_m is None else f"{figures.last_to_goal_median_m:.2f}"
        params = sum(p.numel() for p in network.parameters())
        peaks = "—"
        if isinstance(network, GoalHeatmapModel):
            p = peak_figures(network, samples)
            peaks = f"{p.at_goal:.2f} / {p.maximum:.2f} / {p.on_road:.2f}"
        rows.append(f"| {model_id} | {params / 1e6:.2f} M | {inference_ms(network, samples):.1f} "
                    f"| {figures.goal_error_median_m:.2f} / {figures.goal_error_mean_m:.2f} | {figures.ade_m:.2f} "
                    f"| {figures.fde_m:.2f} | {last} | {peaks} |")
    return (f"Inference on {spare_core_threads()} thread(s). Open loop on {len(samples)} held-out samples (scenes {first_seed}-{first_seed + scenes - 1}, "
            f"every {step_stride} steps):\n\n" + "\n".join(rows))


def main(argv: list[str] | None = None) -> int:
    from planner_core.models.registry import shipped_weights
    from planner_core.models.zoo import MODEL_IDS
    from planner_core.runtime.command_line import OneLineArgumentParser

    parser = OneLineArgumentParser(prog="python -m planner_core.training.openloop",
                                   description="open-loop figures of the shipped models on held-out scenes")
    parser.add_argument("--models", nargs="+", choices=MODEL_IDS, default=None,
                        help="default: every model with shipped weights")
    parser.add_argument("--scenes", type=int, default=30, help="held-out procedural scenes (default 30)")
    parser.add_argument("--step-stride", type=int, default=5, help="one sample every N steps (default 5)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    models = args.models or [m for m in MODEL_IDS if shipped_weights(m).is_file()]
    if not models:
        parser.error("no shipped weights in planner_core/weights; train one with `heatviz train MODEL_ID`")
    print(openloop_table(models, args.scenes, args.step_stride, progress=not args.no_progress))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
