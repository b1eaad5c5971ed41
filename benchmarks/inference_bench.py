"""Batch-1 CPU inference of each shipped learned model, as the closed loop calls it.

`measure_inference(model_id, scene, start, frames, repeats)` rasterizes the logged ego states of
steps [start, start + frames) once (not timed), then times `planner.plan(observation)` on each:
the raster's conversion to a tensor, the network and the plan's decoding (goal, top-k,
waypoints), i.e. what one closed-loop step pays for the model. It does so twice: with the thread
count replay uses (`planner_core.runtime.threads.inference_threads()`, all cores but one) and with torch's
default (one thread per core). Importing this module runs nothing.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from planner_core.bev.raster import Rasterizer
from planner_core.models.base import Observation
from planner_core.models.registry import TRAINED_IDS, build_planner, shipped_weights
from planner_core.runtime.threads import inference_threads
from planner_core.world.scene import EgoState, Scene


def shipped_models() -> tuple[str, ...]:
    """The learned models that have a checkpoint in planner_core/weights/ now, in registry order."""
    return tuple(m for m in TRAINED_IDS if shipped_weights(m).is_file())


def _time_plans(planner, observations: list[Observation], repeats: int) -> np.ndarray:
    """Milliseconds per plan (repeats * len(observations),) after one warm-up pass."""
    for obs in observations:
        planner.plan(obs)
    times = []
    for _ in range(repeats):
        for obs in observations:
            started = time.perf_counter()
            planner.plan(obs)
            times.append(1e3 * (time.perf_counter() - started))
    return np.array(times)


def _summary(ms: np.ndarray, threads: int) -> dict:
    return {"threads": threads, "median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "min_ms": float(ms.min())}


def measure_inference(model_id: str, scene: Scene, start: int = 10, frames: int = 20, repeats: int = 5) -> dict:
    """Per-plan times (ms) of `model_id` on `frames` logged rasters of `scene` (drawn with the
    raster configuration it was trained on), under replay's thread policy and under torch's
    default thread count, and the model's parameter count."""
    stop = min(start + frames, scene.num_steps)
    if not 0 <= start < stop:
        raise ValueError(f"start must lie in [0, {scene.num_steps}) with frames >= 1, got start={start}, frames={frames}")
    planner = build_planner(model_id)
    raster_config = planner.info.raster_config
    rasterizer = Rasterizer(scene, raster_config)
    observations = []
    for t in range(start, stop):
        ego = EgoState.from_log(scene.ego, t, raster_config.history_steps)
        observations.append(Observation(scene=scene, t=t, ego=ego, raster=rasterizer.rasterize(t, ego)))
    with inference_threads():
        replay_threads = torch.get_num_threads()
        replay_policy = _time_plans(planner, observations, repeats)
    default = _time_plans(planner, observations, repeats)
    return {
        "model": model_id,
        "scene": scene.id,
        "frames": len(observations),
        "repeats": repeats,
        "parameters": sum(p.numel() for p in planner.network.parameters()),
        "replay_threads": _summary(replay_policy, replay_threads),
        "default_threads": _summary(default, torch.get_num_threads()),
    }
