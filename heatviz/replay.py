"""Drive closed-loop runs of one or more planners on a scene and feed them to a Rerun recording."""

from __future__ import annotations

import os
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import rerun as rr
from tqdm import tqdm

from heatviz.rerun_sink import RerunSink, SinkConfig
from planner_core.models.base import Planner
from planner_core.raster import RasterConfig, Rasterizer
from planner_core import sim
from planner_core.metrics import SceneResult
from planner_core.scene import Scene
from planner_core.targets import TargetConfig


@dataclass(frozen=True)
class ReplayStats:
    steps: int
    wall_s: float
    path: Path | None
    size_bytes: int
    verdicts: dict[str, SceneResult]


def recording_id(scene: Scene, planner_names: Sequence[str]) -> str:
    """Deterministic: the same scene and planners give the same recording id."""
    return f"{scene.id}|{'+'.join(planner_names)}"


def default_recording_path(folder: Path, scene_id: str, planner_names: Sequence[str], now: float) -> Path:
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", scene_id).strip("_")
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    return folder / f"{slug}-{'+'.join(planner_names)}-{stamp}.rrd"


def new_recording(scene: Scene, planner_names: Sequence[str]) -> rr.RecordingStream:
    """A recording stream for one replay."""
    rec = rr.RecordingStream("heatviz", recording_id=recording_id(scene, planner_names), send_properties=False)
    # Wall-clock timelines would make two replays of the same inputs differ.
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    rec.send_recording_name(f"{scene.id} · {', '.join(planner_names)}")
    return rec


def run_replay(
    scene: Scene,
    planners: Sequence[Planner],
    rec: rr.RecordingStream | None,
    sim_config: sim.SimConfig = sim.SimConfig(),
    sink_config: SinkConfig = SinkConfig(),
    raster_config: RasterConfig = RasterConfig(),
    progress: bool = True,
    target_config: TargetConfig | None = None,
) -> tuple[int, dict[str, SceneResult]]:
    """Roll every planner out on `scene`, logging each step and, at the end, each planner's
    verdict to `rec` (None: log nothing). Returns the steps per planner and the verdicts by
    planner name."""
    names = [p.name for p in planners]
    num_steps = sim.resolve_num_steps(scene, sim_config)
    sink = RerunSink(rec, scene, names, sink_config) if rec is not None else None
    rasterizer = Rasterizer(scene, raster_config)
    verdicts: dict[str, SceneResult] = {}
    for planner in planners:
        if sink is not None:
            sink.log_text(planner.name, sim_config.start_step, 0.0,
                          f"replay of {scene.id} with planner {planner.name}: {num_steps} steps")
        judged = sim.JudgedRun(scene, planner, rasterizer, sim_config, target_config)
        bar = tqdm(judged, total=num_steps, desc=f"{scene.id} · {planner.name}", unit="step",
                   disable=not progress, leave=False)
        last = None
        for record in bar:
            if sink is not None:
                sink.log_step(planner.name, record)
            last = record
        verdicts[planner.name] = judged.result
        if sink is not None and last is not None:
            sink.log_verdict(planner.name, last.t, last.sim_time_s, judged.result)
    return num_steps, verdicts


def record_to_file(
    scene: Scene,
    planners: Sequence[Planner],
    path: Path,
    sim_config: sim.SimConfig = sim.SimConfig(),
    sink_config: SinkConfig = SinkConfig(),
    raster_config: RasterConfig = RasterConfig(),
    progress: bool = True,
    target_config: TargetConfig | None = None,
) -> ReplayStats:
    """Replay into an .rrd at `path`, written to a temporary file beside it and moved into place
    only when complete, so a failed run leaves no partial file under `path`."""
    partial = path.with_name(path.name + ".partial")
    started = time.perf_counter()
    rec = new_recording(scene, [p.name for p in planners])
    try:
        rec.set_sinks(rr.FileSink(str(partial)))
        steps, verdicts = run_replay(scene, planners, rec, sim_config, sink_config, raster_config, progress,
                                     target_config)
        rec.flush()
        rec.disconnect()
        os.replace(partial, path)
    except BaseException:
        rec.disconnect()
        partial.unlink(missing_ok=True)
        raise
    return ReplayStats(steps=steps, wall_s=time.perf_counter() - started, path=path,
                       size_bytes=path.stat().st_size, verdicts=verdicts)
