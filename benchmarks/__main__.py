"""`python -m benchmarks [--quick]`: speed and size figures on this machine, as a table and JSON.

Every figure is a median over repeated runs after a warm-up, next to its budget and, where one
exists, a baseline measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from benchmarks.eval_bench import measure_evaluation
from benchmarks.inference_bench import measure_inference, shipped_models
from benchmarks.lyft_bench import MissingDataError, av2_scene_ids, lyft_scene_id, missing_note
from benchmarks.memory_bench import measure_eval_worker_memory, measure_replay_memory
from benchmarks.nms_bench import measure_nms
from benchmarks.raster_bench import measure_raster
from benchmarks.replay_bench import measure_real_log_sizes, measure_recording_sizes, measure_replay
from benchmarks.scenes_bench import measure_scene_generation
from benchmarks.targets_bench import measure_targets
from benchmarks.train_bench import measure_training
from benchmarks.viser_bench import measure_viser
from planner_core.sources import load_scene
from planner_core.sources.synthetic.families import Family
from planner_core.sources.synthetic.suites import suite_ids

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def first_of_family(suite: str, family: str) -> str:
    return next(i for i in suite_ids(suite) if i.startswith(family + "-"))


def agents_per_frame(scene, start: int, frames: int) -> float:
    """Mean count of valid agents over the measured steps."""
    return float(scene.agents.valid[start:start + frames].sum(1).mean())


def run(quick: bool) -> dict:
    load_start = os.getloadavg()
    repeats = 1 if quick else 5
    frames = 20 if quick else None
    replay_steps = 10 if quick else None
    raster_scenes = [first_of_family("paper-50", "follow"), first_of_family("paper-50", "intersection")]
    notes = []
    lyft = lyft_scene_id()
    if lyft is None:
        notes.append(missing_note())
        print(notes[-1], file=sys.stderr)
    raster = []
    for scene_id in raster_scenes + ([lyft] if lyft else []):
        scene = load_scene(scene_id)
        result = measure_raster(scene, start=10, steps=frames or scene.num_steps, repeats=repeats)
        raster.append({**result, "agents_per_frame": agents_per_frame(scene, 10, result["frames"]),
                       "map_polygons": len(scene.map.lanes) + len(scene.map.drivable_areas) + len(scene.map.crosswalks)})
    targets = [measure_targets(load_scene(scene_id), start=10, steps=frames or 151, repeats=repeats)
               for scene_id in raster_scenes]
    replay_scene = load_scene(suite_ids("paper-50")[0])
    inference = [measure_inference(model, replay_scene, frames=1 if quick else 20, repeats=1 if quick else 3)
                 for model in shipped_models()]
    nms = measure_nms(repeats=20 if quick else 200)
    replay = [measure_replay(replay_scene, planner, repeats=repeats, num_steps=replay_steps)
              for planner in ("M2d", "log")]
    sizes = measure_recording_sizes(replay_scene, "M2d", num_steps=replay_steps)
    av2 = av2_scene_ids()
    if not av2:
        notes.append("real-log recording sizes skipped: no Argoverse 2 log under the data folder")
    real_sizes = measure_real_log_sizes(av2, "M2d", num_steps=replay_steps)
    memory = measure_replay_memory(replay_scene.id, "M2d", num_steps=5 if quick else None, logged=not quick)
    worker_scenes = [replay_scene.id] if quick else [first_of_family("paper-50", f.value) for f in Family]
    memory.append(measure_eval_worker_memory(worker_scenes, "M2d", num_steps=5 if quick else None, ood=not quick))
    training = measure_training("M2d", train_scenes=1 if quick else 8, max_steps=1 if quick else 30,
                                repeats=1 if quick else 3, step_stride=4 if quick else 5)  # quick: 38 samples
    evaluation = measure_evaluation("paper-50", "M2d", workers=2, scene_ids=raster_scenes if quick else None,
                                    num_steps=2 if quick else None)
    viser = [measure_viser(load_scene(raster_scenes[1]), "M2d", repeats=1 if quick else 3,
                           num_steps=10 if quick else None, with_browser=not quick)]
    generation = measure_scene_generation(range(1000, 1001 if quick else 1010))
    return {
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "processor": platform.processor(), "cpus": os.cpu_count()},
        "when": time.strftime("%Y-%m-%d %H:%M:%S"),
        "quick": quick,
        "command": "python -m benchmarks" + (" --quick" if quick else ""),
        "load_average": {"start": list(load_start), "end": list(os.getloadavg())},
        "notes": notes,
        "raster": raster,
        "targets": targets,
        "inference": inference,
        "nms": nms,
        "replay": replay,
        "recording_sizes": sizes,
        "real_log_recording_sizes": real_sizes,
        "peak_memory": memory,
        "training": training,
        "evaluation": evaluation,
        "scene_generation": generation,
        "viser": viser,
    }


JUDGED_PLANNER = "M2d"  # replay budgets are for one model; the others are reported beside it
INFERENCE_BUDGET_MS = {"M2d": 20.0}
MEMORY_BUDGET_BYTES = 2e9
REPLAY_STEPS_PER_S = 40  # follow-0000 with M2d, logging at the defaults
LOGGING_RATIO = 1.2  # the replay's wall time over the same loop's without a sink
RECORDING_KB_PER_STEP = 100  # per planner, at the defaults, on built-in scenes and on real logs


def verdict(value: float, limit: float, at_least: bool = False) -> str:
    """"ok" when `value` keeps within `limit` (at most it, or at least it), else "over budget"."""
    return "ok" if (value >= limit if at_least else value <= limit) else "over budget"


def _shown(scene_id: str) -> str:
    """A scene id for the table: a real log's store path cut to its file name."""
    source, sep, rest = scene_id.partition(":")
    return f"{source}:{Path(rest).name}" if sep and "/" in rest else scene_id


def _load(values: list[float]) -> str:
    return " ".join(f"{v:.2f}" for v in values)


def table(results: dict) -> str:
    rows = [("figure", "measured", "budget", "verdict", "baseline / notes")]
    for r in results["raster"]:
        no_map = "" if r["map_polygons"] else ", no map"
        rows.append(((f"raster ms/frame, {_shown(r['scene'])} ({r['agents_per_frame']:.0f} agents a frame{no_map}, "
                     f"{r['frames']} frames)"),
                     f"median {r['median_ms']:.2f}, p90 {r['p90_ms']:.2f}", "median <= 2 ms",
                     verdict(r["median_ms"], 2.0),
                     (f"naive {r['naive_median_ms']:.2f} ms, ratio {r['ratio_to_naive']:.2f}; "
                     f"best of {r['repeats']} per frame: median {r['best_median_ms']:.2f}")))
    for r in results["targets"]:
        rows.append((f"M2d target ms/sample, {r['scene']} ({r['samples']} samples)",
                     f"median {r['median_ms']:.2f}, p90 {r['p90_ms']:.2f}", "median <= 2 ms",
                     verdict(r["median_ms"], 2.0), ""))
    for r in results["inference"]:
        budget = INFERENCE_BUDGET_MS.get(r["model"])
        for key, policy in (("replay_threads", "replay's inference_threads()"), ("default_threads", "torch default")):
            t = r[key]
            rows.append((f"inference ms, {r['model']} batch 1, {t['threads']} thread(s) ({policy})",
                         f"median {t['median_ms']:.1f}, p90 {t['p90_ms']:.1f}",
                         f"median <= {budget:.0f} ms" if budget else "report",
                         verdict(t["median_ms"], budget) if budget else "",
                         f"{r['parameters'] / 1e6:.2f} M parameters, {r['frames']} frames of {r['scene']}"))
    n = results["nms"]
    rows.append((f"goal search (NMS top-{n['k']}, radius {n['radius_px']} px) ms, {n['shape'][0]}x{n['shape'][1]} heatmap",
                 f"median {n['median_ms']:.2f}", "report", "",
                 (f"square max_pool2d {n['max_pool_median_ms']:.2f} ms, {n['speedup']:.1f}x; same goals: "
                  f"{'yes' if n['same_goals'] else 'NO'}; {n['threads']} thread(s)")))
    for r in results["replay"]:
        judged = r["planner"] == JUDGED_PLANNER
        fast = r["replay_steps_per_s"] >= REPLAY_STEPS_PER_S
        light = r["logging_overhead_ratio"] <= LOGGING_RATIO
        missed = [name for name, ok in (("steps/s", fast), ("ratio", light)) if not ok]
        rows.append((f"replay {r['scene']} · {r['planner']} ({r['steps']} steps, {r['sink']}; {r['repeats']} turns)",
                     f"{r['replay_wall_s_median']:.2f} s, {r['replay_steps_per_s']:.0f} steps/s",
                     f">= {REPLAY_STEPS_PER_S} steps/s; ratio <= {LOGGING_RATIO}",
                     ("ok" if not missed else "over budget: " + ", ".join(missed)) if judged
                     else f"not judged ({JUDGED_PLANNER} is)",
                     (f"no sink {r['no_sink_wall_s_median']:.2f} s ({r['no_sink_steps_per_s']:.0f} steps/s), "
                      f"ratio {r['logging_overhead_ratio']:.2f}")))
        rows.append((f"recording size {r['scene']} · {r['planner']}",
                     f"{r['rrd_bytes'] / 1e6:.2f} MB, {r['rrd_bytes_per_step'] / 1e3:.1f} KB/step",
                     f"<= {RECORDING_KB_PER_STEP} KB/step", verdict(r["rrd_bytes_per_step"], RECORDING_KB_PER_STEP * 1e3),
                     ""))
    sizes = results["recording_sizes"]
    by_mode = sizes["rrd_bytes_per_step_by_channels"]
    rows.append((f"recording KB/step by --channels, {sizes['scene']} · {sizes['planner']}",
                 ", ".join(f"{mode} {size / 1e3:.0f}" for mode, size in by_mode.items()),
                 f"<= {RECORDING_KB_PER_STEP} KB at the default (all)",
                 verdict(by_mode["all"], RECORDING_KB_PER_STEP * 1e3), ""))
    for r in results["real_log_recording_sizes"]:
        rows.append((f"recording size {_shown(r['scene'])} · {r['planner']} ({r['steps']} steps)",
                     f"{r['rrd_bytes'] / 1e6:.2f} MB, {r['rrd_bytes_per_step'] / 1e3:.1f} KB/step",
                     f"<= {RECORDING_KB_PER_STEP} KB/step", verdict(r["rrd_bytes_per_step"], RECORDING_KB_PER_STEP * 1e3),
                     ""))
    for r in results["peak_memory"]:
        what = f"{r['scene']} · {r['planner']}" if "scene" in r else f"{r['scenes']} scene(s) · {r['model']}"
        rows.append((f"peak RSS, {r['process']} ({what}, steps {r['steps']})", f"{r['max_rss_bytes'] / 1e6:.0f} MB",
                     "<= 2 GB", verdict(r["max_rss_bytes"], MEMORY_BUDGET_BYTES), r["command"]))
    t = results["training"]
    rows.append((f"training {t['model']} width {t['width']}, batch {t['batch_size']} ({t['steps']} steps x {t['repeats']})",
                 (f"median {t['samples_per_s_median']:.1f} samples/s (min {t['samples_per_s_min']:.1f}, "
                 f"max {t['samples_per_s_max']:.1f})"), "report", "",
                 f"peak RSS {t['max_rss_bytes'] / 1e6:.0f} MB; {t['command']}"))
    e = results["evaluation"]
    rows.append((f"evaluation {e['suite']} · {e['model']}, {e['workers']} workers ({e['scenes']} scenes, steps {e['steps']})",
                 f"{e['scenes_per_min']:.1f} scenes/min ({e['wall_s']:.0f} s)", "report", "",
                 (f"scene median {e['scene_s_median']:.1f} s, p90 {e['scene_s_p90']:.1f} s; peak RSS "
                 f"{e['max_rss_bytes_any_process'] / 1e6:.0f} MB; {e['command']}")))
    for r in results["scene_generation"]:
        rows.append((f"scene generation ms, {r['family']} ({r['scenes']} seeds)",
                     f"median {r['median_ms']:.0f}, max {r['max_ms']:.0f}", "report", "", ""))
    for r in results["viser"]:
        browser = (f"with a headless browser: median {r['browser_step_ms_median']:.1f}"
                   if "browser_step_ms_median" in r else "no browser measured")
        rows.append((f"viser slider step ms, {r['scene']} · {r['planner']} ({r['steps']} steps)",
                     f"median {r['step_ms_median']:.1f}, p90 {r['step_ms_p90']:.1f}", "<= 100 ms",
                     verdict(r["step_ms_median"], 100.0), browser))
        rows.append((f"viser served scene memory, {r['steps']} steps", f"+{r['rss_added_bytes'] / 1e6:.0f} MB RSS",
                     "report", "", f"record arrays {r['records_array_bytes'] / 1e6:.0f} MB"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = [" | ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    load, cpus = results["load_average"], results["machine"]["cpus"]
    header = (f"`{results['command']}` on {results['when']}, {cpus} CPUs; load average (1, 5, 15 min) "
              f"{_load(load['start'])} at the start, {_load(load['end'])} at the end")
    return "\n".join([header, *results["notes"], "", *lines])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few iterations only (the CI smoke run)")
    parser.add_argument("--out", type=Path, default=None,
                        help="JSON output (default: benchmarks/results/latest.json, or quick.json with --quick)")
    args = parser.parse_args(argv)
    try:
        results = run(args.quick)
    except MissingDataError as err:
        print(f"python -m benchmarks: error: {err}", file=sys.stderr)
        return 2
    out = args.out or RESULTS_DIR / ("quick.json" if args.quick else "latest.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(table(results))
    print(f"\nwritten to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
