"""Training throughput: optimiser samples per second of a short `heatviz train` run.

`measure_training(model_id, train_scenes, max_steps, repeats)` runs `heatviz train` in a child
process at the width of the shipped checkpoint, on `train_scenes` procedural scenes rendered into
memory (`--no-cache`, no validation scenes, one sample every `step_stride` steps), for `max_steps` optimiser steps of the default batch,
writing the checkpoint to a temporary folder (never planner_core/weights/). The figure is the one
train records in the checkpoint: samples through the optimiser per second of the training loop
(sample rendering before the loop is not in it; its first step is). Importing this module runs nothing.
"""

from __future__ import annotations

import statistics
import tempfile
from pathlib import Path

from benchmarks.memory_bench import HEATVIZ, run_child
from planner_core.models.registry import shipped_weights
from planner_core.training.checkpoint import read_info


def shipped_width(model_id: str) -> int:
    """The encoder width of the shipped checkpoint of `model_id`."""
    return read_info(shipped_weights(model_id)).architecture.encoder.width


def measure_training(model_id: str = "M2d", train_scenes: int = 8, max_steps: int = 30, repeats: int = 3,
                     step_stride: int = 5) -> dict:
    """Median samples/s of `repeats` short training runs (each a fresh process), with the spread."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    width = shipped_width(model_id)
    rates, walls, rss, batch = [], [], [], None
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"{model_id}.safetensors"
        flags = [model_id, "--width", str(width), "--train-scenes", str(train_scenes), "--val-scenes", "0",
                 "--step-stride", str(step_stride), "--max-steps", str(max_steps), "--no-cache", "--no-progress"]
        for _ in range(repeats):
            run = run_child([*HEATVIZ, "train", *flags, "--out", str(out)])
            record = read_info(out).training
            rates.append(record.samples_per_s)
            walls.append(run.wall_s)
            rss.append(run.max_rss_bytes)
            batch, steps, samples = record.batch_size, record.steps, record.num_train_samples
    return {
        "model": model_id,
        "width": width,
        "train_scenes": train_scenes,
        "samples": samples,
        "steps": steps,
        "batch_size": batch,
        "repeats": repeats,
        "command": " ".join(["heatviz train", *flags, "--out <tmp>"]),
        "samples_per_s_median": statistics.median(rates),
        "samples_per_s_min": min(rates),
        "samples_per_s_max": max(rates),
        "process_wall_s_median": statistics.median(walls),
        "max_rss_bytes": max(rss),
    }
