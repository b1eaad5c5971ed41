"""Is the heatmap target centred on the logged goal where the log speeds up? On training scenes
(a target needs no model): at every third logged step, the target's value at the logged goal and
the centroid of its kernel (the target above 0.5 in a 25-px square around the goal) along the
ego's heading, per band of the log's speed change over the next 2 s and of its speed.

    python -m benchmarks.target_centre --targets M3 --families intersection slowlead --seeds 1000 1012
    python -m benchmarks.target_centre --targets M3 --no-swept-negatives ...

A kernel cut on its far side (by M3's swept negatives, say) would teach a goal that falls short as
the ego speeds up, which the closed loop shows (README, "M3"); a centroid near 0 says the target
is not what pulls the goal back.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from benchmarks.fresh_seeds import FIRST_FRESH
from benchmarks.goal_reach import FAMILIES, GOAL_STEPS, STEP_EVERY, bands

HALF_WINDOW_PX = 12
KERNEL_FLOOR = 0.5
FIRST_TRAIN = 1000  # training scenes are 1000-8999; the fresh ones from FIRST_FRESH on are for checks


def kernel_centre(heatmap: np.ndarray, goal_px: np.ndarray, pixel_size_m: float) -> tuple[float, float]:
    """The target's value at the goal pixel (row, col) and the centroid of (target - KERNEL_FLOOR)
    above 0 in the (2 HALF_WINDOW_PX + 1)-px square around it, metres ahead of the goal along +col
    (the ego's heading in an unturned raster). nan for a goal outside the raster, and for a
    centroid where no target in the square lies above the floor."""
    h, w = heatmap.shape
    r, c = np.round(goal_px).astype(int)
    if not (0 <= r < h and 0 <= c < w):
        return float("nan"), float("nan")
    rows = slice(max(r - HALF_WINDOW_PX, 0), min(r + HALF_WINDOW_PX + 1, h))
    cols = np.arange(max(c - HALF_WINDOW_PX, 0), min(c + HALF_WINDOW_PX + 1, w))
    weight = np.clip(heatmap[rows, cols[0]:cols[-1] + 1] - KERNEL_FLOOR, 0.0, None)
    total = float(weight.sum())
    ahead = float(((cols - c)[None, :] * weight).sum() / total) * pixel_size_m if total > 0 else float("nan")
    return float(heatmap[r, c]), ahead


def probe(target_name: str, swept: bool, families: list[str], seeds: range) -> np.ndarray:
    """Rows (logged speed m/s, its change over the next 2 s, target at the goal, centroid ahead m)."""
    from planner_core.bev.targets import TARGET_CONFIGS
    from planner_core.sources import load_scene
    from planner_core.sources.synthetic.families import Family
    from planner_core.training.samples import SampleSpec, SceneRef, render_scene

    config = TARGET_CONFIGS[target_name]
    if not swept:
        config = dataclasses.replace(config, swept_negatives=False)
    spec = SampleSpec(target=config, step_stride=STEP_EVERY, seed=0)
    rows = []
    for family in families:
        for seed in seeds:
            ref = SceneRef(Family(family), seed)
            scene = load_scene(ref.id)
            samples = render_scene(ref, spec, scene)
            speed = scene.ego.speed
            for heatmap, goal_px, t in zip(samples["heatmap"], samples["goal_px"], samples["t"].astype(int)):
                if t + GOAL_STEPS >= len(speed):
                    continue
                value, ahead = kernel_centre(heatmap, goal_px, spec.raster.bev.pixel_size_m)
                if np.isfinite(ahead):
                    rows.append((float(speed[t]), float(speed[t + GOAL_STEPS] - speed[t]), value, ahead))
    return np.array(rows).reshape(-1, 4)


def band_lines(label: str, rows: np.ndarray) -> list[str]:
    """One line per band of speed change and speed with at least goal_reach.MIN_STATES states."""
    return [f"{label} {name} at {lo:g}-{hi:g} m/s: {len(band)} states, target at the goal {np.median(band[:, 2]):.2f} "
            f"(median), kernel centroid {np.mean(band[:, 3]):+.2f} m ahead of it (mean)"
            for name, lo, hi, band in bands(rows)]


def main(argv: list[str] | None = None) -> int:
    from planner_core.bev.targets import TARGET_CONFIGS

    p = argparse.ArgumentParser(prog="python -m benchmarks.target_centre", description=__doc__.split("\n\n")[0])
    p.add_argument("--targets", nargs="+", default=["M3"], choices=sorted(TARGET_CONFIGS))
    p.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    p.add_argument("--seeds", nargs=2, type=int, default=(1000, 1012), metavar=("FIRST", "STOP"),
                   help="training scene seeds FIRST .. STOP-1")
    p.add_argument("--no-swept-negatives", action="store_true", help="the targets without their swept negatives")
    args = p.parse_args(argv)
    first, stop = args.seeds
    if not (FIRST_TRAIN <= first < stop <= FIRST_FRESH):
        p.error(f"--seeds must be training seeds within {FIRST_TRAIN}-{FIRST_FRESH - 1} with FIRST < STOP, "
                f"got {first} {stop}")
    for name in args.targets:
        label = f"{name}{' without swept negatives' if args.no_swept_negatives else ''}"
        for line in band_lines(label, probe(name, not args.no_swept_negatives, args.families, range(first, stop))):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
