"""How long building one ground-truth target takes.

`measure_targets(scene, start, steps, repeats, config)` rasterizes the logged ego states of steps
[start, start + steps) once (not timed), then times `TargetBuilder.build` on each, with the road
mask from the raster's drivable_area channel, as the closed loop and training call it. The
builder is made once per scene like the rasterizer; its first build, which indexes the map's
lanes, is timed apart. Importing this module runs nothing.
"""

from __future__ import annotations

import time

import numpy as np

from planner_core.bev.raster import RasterConfig, Rasterizer
from planner_core.bev.targets import TARGET_CONFIGS, TargetBuilder, TargetConfig, road_mask_of
from planner_core.world.scene import EgoState, Scene


def measure_targets(scene: Scene, start: int = 10, steps: int = 151, repeats: int = 5,
                    config: TargetConfig = TARGET_CONFIGS["M2d"],
                    raster_config: RasterConfig = RasterConfig()) -> dict:
    """Per-sample target times (ms) over steps [start, start + steps) that have a 2 s future.

    median/p90 are over all timed samples; `best_median_ms` first takes each sample's fastest of
    the repeats, which filters out time slices lost to other processes on a shared machine."""
    horizon = config.horizon_steps(scene.dt)
    stop = min(start + steps, scene.num_steps - horizon)
    if not 0 <= start < stop:
        raise ValueError(f"start must lie in [0, {scene.num_steps - horizon}) with steps >= 1, "
                         f"got start={start}, steps={steps}")
    rasterizer = Rasterizer(scene, raster_config)
    samples = []
    for t in range(start, stop):
        raster = rasterizer.rasterize(t, EgoState.from_log(scene.ego, t, raster_config.history_steps))
        samples.append((t, raster.frame, road_mask_of(raster)))
    builder = TargetBuilder(scene)
    t0 = time.perf_counter()
    builder.build(*samples[0], config)
    first_ms = 1e3 * (time.perf_counter() - t0)
    times = np.empty((repeats, len(samples)))
    for r in range(repeats):
        for i, (t, frame, road) in enumerate(samples):
            t0 = time.perf_counter()
            builder.build(t, frame, road, config)
            times[r, i] = time.perf_counter() - t0
    ms = 1e3 * times
    return {
        "scene": scene.id,
        "config": config.name,
        "samples": len(samples),
        "repeats": repeats,
        "agents": scene.agents.num_agents,
        "first_build_ms": first_ms,
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
        "best_median_ms": float(np.median(ms.min(0))),
    }


def ego_length_cost(scene_ids: list[str], start: int = 10, steps: int = 40, repeats: int = 3) -> list[dict]:
    """Per scene, M3's target and M3's with `ego_length_negatives` (the ego's front along the way):
    best-of-repeats median ms of each and their ratio, measured in the same run."""
    import dataclasses

    from planner_core.sources import load_scene

    m3 = TARGET_CONFIGS["M3"]
    with_length = dataclasses.replace(m3, ego_length_negatives=True)
    rows = []
    for scene_id in scene_ids:
        scene = load_scene(scene_id)
        base = measure_targets(scene, start, steps, repeats, m3)["best_median_ms"]
        grown = measure_targets(scene, start, steps, repeats, with_length)["best_median_ms"]
        rows.append({"scene": scene_id, "m3_ms": base, "ego_length_ms": grown, "ratio": grown / base})
    return rows


def main(argv: list[str] | None = None) -> int:
    """`python -m benchmarks.targets_bench [SCENE ...]`: the ego-length option's target cost."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m benchmarks.targets_bench", description=main.__doc__)
    parser.add_argument("scenes", nargs="*", default=[f"{f}-9100" for f in
                                                      ("follow", "lanechange", "intersection", "nudge", "slowlead")])
    parser.add_argument("--start", type=int, default=10)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    rows = ego_length_cost(args.scenes, args.start, args.steps, args.repeats)
    print("| scene | M3 ms | with ego length ms | ratio |\n| --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['scene']} | {r['m3_ms']:.2f} | {r['ego_length_ms']:.2f} | {r['ratio']:.2f} |")
    print(f"median ratio {np.median([r['ratio'] for r in rows]):.2f} (best of {args.repeats} repeats per sample)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
