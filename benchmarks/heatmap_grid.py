"""Does a heatmap planner's goal sit on the pixel grid's phase rather than on the log? An open-loop
probe on fresh procedural scenes (seeds 9000-9999, in no suite and no training set), each sample
on its logged state, rendered as the checkpoint's training was:

- the 2x2 pattern: every heatmap pixel minus the mean of its four neighbours, averaged per
  position in a 2x2 block (row parity, column parity). A smooth heatmap gives about 0 at each;
  a decoder whose last doubling gives each pixel of a block weights of its own (PixelShuffle)
  leaves a fixed pattern, reported as the spread of the four means;
- the argmax's parity: the share of goals on even rows and on even columns, against the
  logged goals' own share;
- the goal's error against the logged goal 2 s ahead (median distance) and its signed lateral
  bias (median, + to the ego's left) where the log drives straight through an intersection
  approach (turn class "straight" of the intersection family).

    python -m benchmarks.heatmap_grid --models M2d M3 --weights /tmp/new/M2d.safetensors

`--weights` adds checkpoints by path (named by their file), to compare one before shipping it;
`--picture PNG` draws, for each model, its heatmap around the logged goal of one intersection
sample and that crop's pixel-minus-neighbours map, where a 2x2 pattern shows as a checkerboard.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FAMILIES = ("follow", "lanechange", "intersection", "nudge", "slowlead")


@dataclass(frozen=True)
class GridFigures:
    name: str
    samples: int
    phase_means: np.ndarray  # (2, 2) pixel minus its neighbours' mean, by (row, col) parity
    argmax_even_rows: float
    argmax_even_cols: float
    logged_even_rows: float
    logged_even_cols: float
    goal_error_m: float
    intersection_lateral_bias_m: float

    @property
    def phase_spread(self) -> float:
        return float(self.phase_means.max() - self.phase_means.min())


def minus_neighbours(heatmaps: np.ndarray) -> np.ndarray:
    """(..., H, W): each pixel minus the mean of its 4 neighbours (wrapping at the edges)."""
    return heatmaps - (np.roll(heatmaps, 1, -2) + np.roll(heatmaps, -1, -2) + np.roll(heatmaps, 1, -1)
                       + np.roll(heatmaps, -1, -1)) / 4.0


def phase_means(heatmaps: np.ndarray, border: int = 8) -> np.ndarray:
    """(2, 2): `minus_neighbours` of (B, H, W), averaged over the pixels of each (row parity,
    column parity), `border` pixels from the edges left out."""
    d = minus_neighbours(heatmaps)[:, border:-border, border:-border]
    return np.array([[d[:, r::2, c::2].mean() for c in (0, 1)] for r in (0, 1)])


def measure(name: str, weights: Path, seeds: range, step_stride: int = 4) -> GridFigures:
    import torch

    from planner_core.bev.targets import TARGET_CONFIGS, goal_pixel_of
    from planner_core.models.heatmap import GoalHeatmapModel, PixelGrid
    from planner_core.sources.synthetic.families import Family
    from planner_core.training.batches import make_batch
    from planner_core.training.checkpoint import load_checkpoint
    from planner_core.training.samples import SampleSpec, SceneRef, TurnClass, build_samples

    network, info = load_checkpoint(weights)
    if not isinstance(network, GoalHeatmapModel):
        raise SystemExit(f"{name}: not a heatmap planner ({info.model_id}); only M2a-M2d and M3 have a heatmap")
    network.eval()
    spec = SampleSpec(raster=info.raster_config, target=TARGET_CONFIGS["M2d"], step_stride=step_stride)
    grid = PixelGrid.of(spec.raster.bev)
    goal_px, logged_px, errors, lateral = [], [], [], []
    phases, count = np.zeros((2, 2)), 0
    for family in FAMILIES:
        samples = build_samples(tuple(SceneRef(Family(family), s) for s in seeds), spec, progress=False)
        for start in range(0, len(samples), 32):
            idx = np.arange(start, min(start + 32, len(samples)))
            batch = make_batch(samples, idx, torch.device("cpu"))
            with torch.no_grad():
                out = network.infer(batch.raster, speed=batch.speed)
            logged = torch.from_numpy(np.ascontiguousarray(samples.goal_px[idx]))
            error = (out.goal_m - grid.to_metres(logged)).numpy()  # raster metres: x ahead, y left
            goal_px.append(out.goal_px.numpy())
            logged_px.append(goal_pixel_of(samples.goal_px[idx]))
            errors.append(np.hypot(error[:, 0], error[:, 1]))
            if family == "intersection":
                lateral.append(error[samples.turn[idx] == TurnClass.STRAIGHT, 1])
            phases += phase_means(out.heatmap.numpy()) * len(idx)
            count += len(idx)
    goal_px, logged_px = np.concatenate(goal_px), np.concatenate(logged_px)
    return GridFigures(
        name=name, samples=count, phase_means=phases / count,
        argmax_even_rows=float(np.mean(goal_px[:, 0] % 2 == 0)), argmax_even_cols=float(np.mean(goal_px[:, 1] % 2 == 0)),
        logged_even_rows=float(np.mean(logged_px[:, 0] % 2 == 0)), logged_even_cols=float(np.mean(logged_px[:, 1] % 2 == 0)),
        goal_error_m=float(np.median(np.concatenate(errors))),
        intersection_lateral_bias_m=float(np.median(np.concatenate(lateral))),
    )


PICTURE_SCENE, PICTURE_STEP, CROP_PX = "intersection-9000", 40, 12
RESIDUAL_LIMIT = 0.03


def draw_picture(named: list[tuple[str, Path]], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from planner_core.bev.raster import Rasterizer
    from planner_core.bev.targets import goal_pixel_of
    from planner_core.models.learned import raster_tensor
    from planner_core.sources import load_scene
    from planner_core.training.checkpoint import load_checkpoint
    from planner_core.training.samples import log_future_world
    from planner_core.world.scene import EgoState

    scene = load_scene(PICTURE_SCENE)
    panels = []
    for name, path in named:
        network, info = load_checkpoint(path)
        network.eval()
        ego = EgoState.from_log(scene.ego, PICTURE_STEP, info.raster_config.history_steps)
        raster = Rasterizer(scene, info.raster_config).rasterize(PICTURE_STEP, ego, 0.0)
        with torch.no_grad():
            out = network.infer(raster_tensor(raster), speed=torch.tensor([float(ego.speed)]))
        heatmap = out.heatmap[0].numpy()
        r, c = goal_pixel_of(raster.frame.world_to_pixel(log_future_world(scene, PICTURE_STEP)[0][-1, :2]))
        window = (slice(r - CROP_PX, r + CROP_PX + 1), slice(c - CROP_PX, c + CROP_PX + 1))
        residual = minus_neighbours(heatmap)
        head = info.architecture.output_upsampling.value.replace("_", " ")
        panels.append((f"{Path(name).stem}, {head} head", heatmap[window], residual[window],
                       out.goal_px[0].numpy() - np.array([r - CROP_PX, c - CROP_PX])))
    limit = RESIDUAL_LIMIT  # the peak's scale: the road's edge saturates
    fig, axes = plt.subplots(2, len(panels), figsize=(3.8 * len(panels), 6.6), squeeze=False)
    for k, (label, crop, residual, goal) in enumerate(panels):
        for row, (image, title, cmap, scale) in enumerate([
                (crop, "heatmap", "viridis", {}),
                (residual, "pixel minus neighbours", "RdBu_r", {"vmin": -limit, "vmax": limit})]):
            ax = axes[row, k]
            shown = ax.imshow(image, cmap=cmap, **scale)
            ax.plot(CROP_PX, CROP_PX, "w+", ms=12, mew=2, label="logged goal")
            ax.plot(goal[1], goal[0], "rx", ms=10, mew=2, label="argmax")
            ax.set_title(f"{label}:\n{title}", fontsize=9)
            ax.set_xticks([]), ax.set_yticks([])
            fig.colorbar(shown, ax=ax, fraction=0.046)
        axes[0, k].legend(loc="lower left", fontsize=7)
    fig.suptitle(f"{PICTURE_SCENE} step {PICTURE_STEP}: {2 * CROP_PX + 1} px around the logged goal (ahead is right)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def table(figures: list[GridFigures]) -> str:
    rows = ["| model | samples | 2x2 pattern spread (x1000) | argmax on even rows / cols (logged goals) "
            "| goal error median m | intersection straight: lateral bias m |",
            "| --- | --- | --- | --- | --- | --- |"]
    for f in figures:
        rows.append(f"| {f.name} | {f.samples} | {1000 * f.phase_spread:.1f} | {f.argmax_even_rows:.0%} / "
                    f"{f.argmax_even_cols:.0%} ({f.logged_even_rows:.0%} / {f.logged_even_cols:.0%}) "
                    f"| {f.goal_error_m:.2f} | {f.intersection_lateral_bias_m:+.2f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    from planner_core.models.registry import shipped_weights

    p = argparse.ArgumentParser(prog="python -m benchmarks.heatmap_grid", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="*", default=["M2d"], help="shipped heatmap models (M2a-M2d, M3, M2d-prev)")
    p.add_argument("--weights", nargs="*", default=[], type=Path, help="more checkpoints, by path")
    p.add_argument("--seeds", nargs=2, type=int, default=(9000, 9002), metavar=("FIRST", "LAST"),
                   help="fresh seeds of every family (9000-9999)")
    p.add_argument("--picture", type=Path, default=None, metavar="PNG", help="draw the 2x2 pattern of each model")
    args = p.parse_args(argv)
    first, last = args.seeds
    if not 9000 <= first <= last <= 9999:
        p.error(f"--seeds must lie within 9000-9999 (fresh scenes), first <= last; got {first} {last}")
    for path in args.weights:
        if not path.is_file():
            p.error(f"--weights {path}: no such file")
    seeds = range(first, last + 1)
    named = [(m, shipped_weights(m)) for m in args.models] + [(str(w), w) for w in args.weights]
    if args.picture is not None:
        draw_picture(named, args.picture)
        print(f"wrote {args.picture}")
    figures = [measure(name, path, seeds) for name, path in named]
    print(table(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
