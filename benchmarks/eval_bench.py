"""Evaluation throughput: scenes per minute of `heatviz eval` over a suite with N workers.

`measure_evaluation(suite, model_id, workers, scene_ids, num_steps)` runs `heatviz eval` in a
child process (no perturbed starts, results to a temporary folder) and divides the scenes by its
wall time, start-up and worker spawning included: what a user waits for. The per-scene closed-loop
times it wrote (results.csv) give the spread. Importing this module runs nothing.
"""

from __future__ import annotations

import csv
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.memory_bench import HEATVIZ, run_child


def measure_evaluation(suite: str = "paper-50", model_id: str = "M2d", workers: int = 2,
                       scene_ids: list[str] | None = None, num_steps: int | None = None) -> dict:
    """Scenes per minute of one `heatviz eval` run, and the peak RSS of its largest process."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval"
        flags = ["--suite", suite, "--models", model_id, "--workers", str(workers), "--no-ood", "--no-progress"]
        if scene_ids:
            flags += ["--scenes", *scene_ids]
        if num_steps is not None:
            flags += ["--steps", str(num_steps)]
        run = run_child([*HEATVIZ, "eval", *flags, "--out", str(out)], timeout_s=3600.0)
        with open(out / "results.csv", newline="") as f:
            rows = list(csv.DictReader(f))
    scene_s = np.array([float(r["wall_s"]) for r in rows])
    steps = sum(int(r["steps"]) for r in rows)
    return {
        "suite": suite,
        "model": model_id,
        "workers": workers,
        "scenes": len(rows),
        "steps": num_steps or "all",
        "command": " ".join(["heatviz eval", *flags]),
        "wall_s": run.wall_s,
        "scenes_per_min": 60.0 * len(rows) / run.wall_s,
        "scene_s_median": float(np.median(scene_s)),
        "scene_s_p90": float(np.percentile(scene_s, 90)),
        "closed_loop_steps_per_s_per_worker": steps / float(scene_s.sum()),
        "max_rss_bytes_any_process": run.max_rss_bytes,
    }
