"""`python -m benchmarks [--quick]`: speed and size figures on this machine, as a table and JSON.

Every figure is a median over repeated runs after a warm-up, next to its budget and, where one
exists, a baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from benchmarks.raster_bench import measure_raster
from benchmarks.replay_bench import measure_recording_sizes, measure_replay
from benchmarks.scenes_bench import measure_scene_generation
from benchmarks.targets_bench import measure_targets
from benchmarks.viser_bench import measure_viser
from planner_core.sources import load_scene
from planner_core.sources.synthetic.suites import suite_ids

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def first_of_family(suite: str, family: str) -> str:
    return next(i for i in suite_ids(suite) if i.startswith(family + "-"))


def run(quick: bool) -> dict:
    repeats = 1 if quick else 5
    frames = 20 if quick else None
    raster_scenes = [first_of_family("paper-50", "follow"), first_of_family("paper-50", "intersection")]
    raster = []
    for scene_id in raster_scenes:
        scene = load_scene(scene_id)
        raster.append(measure_raster(scene, start=10, steps=frames or 151, repeats=repeats))
    targets = [measure_targets(load_scene(scene_id), start=10, steps=frames or 151, repeats=repeats)
               for scene_id in raster_scenes]
    replay_scene = load_scene(suite_ids("paper-50")[0])
    replay = [measure_replay(replay_scene, planner, repeats=max(repeats // 2, 1), num_steps=20 if quick else None)
              for planner in ("M2d", "log")]
    sizes = measure_recording_sizes(replay_scene, "M2d", num_steps=20 if quick else None)
    viser = [measure_viser(load_scene(raster_scenes[1]), "M2d", repeats=1 if quick else 3, num_steps=frames,
                           with_browser=not quick)]
    generation = measure_scene_generation(range(1000, 1002 if quick else 1010))
    return {
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "processor": platform.processor()},
        "when": time.strftime("%Y-%m-%d %H:%M:%S"),
        "quick": quick,
        "raster": raster,
        "targets": targets,
        "replay": replay,
        "recording_sizes": sizes,
        "scene_generation": generation,
        "viser": viser,
    }


def table(results: dict) -> str:
    rows = [("figure", "measured", "budget", "baseline / ratio")]
    for r in results["raster"]:
        rows.append((f"raster ms/frame, {r['scene']} ({r['agents']} agents, {r['frames']} frames)",
                     f"median {r['median_ms']:.2f}, p90 {r['p90_ms']:.2f}", "median <= 2 ms",
                     f"naive {r['naive_median_ms']:.2f} ms, ratio {r['ratio_to_naive']:.2f}"))
    for r in results["targets"]:
        rows.append((f"M2d target ms/sample, {r['scene']} ({r['samples']} samples)",
                     f"median {r['median_ms']:.2f}, p90 {r['p90_ms']:.2f}", "median <= 2 ms", ""))
    for r in results["replay"]:
        rows.append((f"replay {r['scene']} · {r['planner']} ({r['steps']} steps, {r['sink']})",
                     f"{r['replay_wall_s_median']:.2f} s, {r['replay_steps_per_s']:.0f} steps/s",
                     ">= 15 steps/s",
                     f"no sink {r['no_sink_wall_s_median']:.2f} s, ratio {r['logging_overhead_ratio']:.2f} (<= 1.3)"))
        rows.append((f"recording size {r['scene']} · {r['planner']}",
                     f"{r['rrd_bytes'] / 1e6:.2f} MB, {r['rrd_bytes_per_step'] / 1e3:.1f} KB/step",
                     "<= 150 KB/step", ""))
    sizes = results["recording_sizes"]
    rows.append((f"recording KB/step by --channels, {sizes['scene']} · {sizes['planner']}",
                 ", ".join(f"{mode} {size / 1e3:.0f}" for mode, size in sizes["rrd_bytes_per_step_by_channels"].items()),
                 "<= 150 KB at the default (all)", ""))
    for r in results["scene_generation"]:
        rows.append((f"scene generation ms, {r['family']} ({r['scenes']} seeds)",
                     f"median {r['median_ms']:.0f}, max {r['max_ms']:.0f}", "report", ""))
    for r in results["viser"]:
        browser = (f"with a headless browser: median {r['browser_step_ms_median']:.1f}"
                   if "browser_step_ms_median" in r else "no browser measured")
        rows.append((f"viser slider step ms, {r['scene']} · {r['planner']} ({r['steps']} steps)",
                     f"median {r['step_ms_median']:.1f}, p90 {r['step_ms_p90']:.1f}", "<= 100 ms", browser))
        rows.append((f"viser served scene memory, {r['steps']} steps", f"+{r['rss_added_bytes'] / 1e6:.0f} MB RSS",
                     "report", f"record arrays {r['records_array_bytes'] / 1e6:.0f} MB"))
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    lines = [" | ".join(cell.ljust(w) for cell, w in zip(row, widths)) for row in rows]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few iterations only (the CI smoke run)")
    parser.add_argument("--out", type=Path, default=None,
                        help="JSON output (default: benchmarks/results/latest.json, or quick.json with --quick)")
    args = parser.parse_args(argv)
    results = run(args.quick)
    out = args.out or RESULTS_DIR / ("quick.json" if args.quick else "latest.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(table(results))
    print(f"\nwritten to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
