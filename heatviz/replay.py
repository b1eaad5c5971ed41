"""Drive closed-loop runs of one or more planners on a scene: the one loop behind `heatviz replay`,
`replay --viser` and `heatviz explore`. `run_replay` feeds each step to a Rerun recording and,
when asked, keeps the records (a `Recording`) for the viser scene, so the loop runs once."""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from heatviz.recording import RecordingSpec
from heatviz.recorder import RerunSink
from heatviz.rerun_sink import SinkConfig
from planner_core import simulation as sim
from planner_core.bev.raster import RasterConfig
from planner_core.bev.targets import TargetConfig
from planner_core.metrics import SceneResult
from planner_core.models.base import Planner
from planner_core.models.learned import Rasterizers
from planner_core.models.plan_diagnostics import PlanDiagnostics, diagnose
from planner_core.runtime.progress import progress_bar
from planner_core.runtime.threads import inference_threads
from planner_core.world.scene import EgoState, Scene


@dataclass(frozen=True)
class ModelRun:
    """One planner's closed loop: its records, their diagnostics (one per record) and verdict."""

    name: str
    records: tuple[sim.StepRecord, ...]
    diagnostics: tuple[PlanDiagnostics, ...]
    verdict: SceneResult

    def series(self, name: str) -> np.ndarray:
        """(T,) float64 of a StepMetrics or PlanDiagnostics field, NaN where undefined."""
        values = []
        for record, diag in zip(self.records, self.diagnostics):
            source = diag if hasattr(diag, name) else record.metrics
            value = getattr(source, name, None) if source is not None else None
            values.append(np.nan if value is None else float(value))
        return np.array(values)


@dataclass(frozen=True)
class Recording:
    """Every planner's run on one scene, kept in memory (what the viser scene shows)."""

    scene: Scene
    runs: tuple[ModelRun, ...]
    raster_config: RasterConfig

    @property
    def num_steps(self) -> int:
        return len(self.runs[0].records)

    @property
    def steps(self) -> tuple[int, ...]:
        """The log steps t recorded, in order (the first run's; every run drives the same steps)."""
        return tuple(r.t for r in self.runs[0].records)


@dataclass(frozen=True)
class Replayed:
    """What `run_replay` drove: the steps per planner, the verdicts by planner name, and the
    records when they were kept."""

    steps: int
    verdicts: dict[str, SceneResult]
    recording: Recording | None = None


@dataclass(frozen=True)
class ReplayStats:
    steps: int
    wall_s: float
    path: Path | None
    size_bytes: int
    verdicts: dict[str, SceneResult]
    recording: Recording | None = None


class RecordingWriteError(OSError):
    """The recording could not be written to its file (the disk filled up, a file-size limit, the
    folder went away); no partial file is left under the recording's path."""


class ReplayInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during a replay after `steps` steps (all planners together); from
    record_to_file, `stats` describes the recording, which is valid up to the interrupted step."""

    def __init__(self, steps: int, stats: ReplayStats | None = None) -> None:
        super().__init__(f"interrupted after {steps} steps")
        self.steps, self.stats = steps, stats


def recording_id(scene: Scene, planner_names: Sequence[str]) -> str:
    """Deterministic: the same scene and planners give the same recording id."""
    return f"{scene.id}|{'+'.join(planner_names)}"


def default_recording_path(folder: Path, scene_id: str, planner_names: Sequence[str], now: float) -> Path:
    slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", scene_id).strip("_")
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    return folder / f"{slug}-{'+'.join(planner_names)}-{stamp}.rrd"


def checkpoint_description(planner: Planner) -> str:
    """The weights a planner runs: file digest and training steps (and an ensemble's member count)
    and, for a heatmap model, the goal rule it drove with; 'none' for rule-based ones."""
    info = getattr(planner, "info", None)
    if info is None:
        return "none"
    members = f"{len(info.training.members)} members, " if info.training.members else ""
    rule = getattr(planner, "goal_selection", None) if getattr(planner, "has_heatmap", False) else None
    return (f"{info.model_id} sha256:{info.weights_sha256[:16]} ({members}{info.training.steps} steps, "
            f"{info.code_version})" + (f", goals: {rule.describe()}" if rule is not None else ""))


def recording_spec(scene: Scene, planners: Sequence[Planner], flags: Mapping[str, str] | None = None) -> RecordingSpec:
    """The recording of one replay: its id and name, and what produced it as recording
    properties: scene, planners, their checkpoints, the replay's flags and the code version."""
    from planner_core.training.checkpoint import code_version

    names = [p.name for p in planners]
    flag_text = " ".join(f"--{k} {v}" for k, v in sorted((flags or {}).items()))
    properties = [("heatviz", {"scene_id": scene.id, "planners": names,
                               "checkpoints": [checkpoint_description(p) for p in planners],
                               "flags": flag_text, "code_version": code_version()})]
    if scene.agent_filter is not None:  # a real log's agents kept and dropped (Lyft's label filter)
        properties.append(("agent_filter", dataclasses.asdict(scene.agent_filter)))
    return RecordingSpec(recording_id(scene, names), f"{scene.id} · {', '.join(names)}", tuple(properties))


def replay_sink(spec: RecordingSpec, scene: Scene, planners: Sequence[Planner],
                sink_config: SinkConfig = SinkConfig()) -> RerunSink:
    """The sink that records `planners` on `scene` into the recording `spec`: the heatmap
    planners get heatmap tabs (the first two compared), M1 its cost map."""
    heatmap_planners = [p.name for p in planners if getattr(p, "has_heatmap", False)]
    return RerunSink(spec, scene, [p.name for p in planners], sink_config, heatmap_planners,
                     cost_map_planners(planners))


def run_replay(
    scene: Scene,
    planners: Sequence[Planner],
    sink: RerunSink | None,
    sim_config: sim.SimConfig = sim.SimConfig(),
    raster_config: RasterConfig = RasterConfig(),
    progress: bool = True,
    target_config: TargetConfig | None = None,
    keep_records: bool = False,
    drives: Mapping[str, sim.PlannerDrive] | None = None,
    start: EgoState | None = None,
) -> Replayed:
    """Roll every planner out on `scene`, feeding each step and, at the end, each planner's
    verdict and the layout to `sink` (None: record nothing; the caller closes it); with
    `keep_records`, keep every step's record and its diagnostics as well (the `Recording` the
    viser scene serves). `drives` drives the planners it names (by name) under their own ego
    model or tracker limits instead of `sim_config`'s: one planner under two controllers, side by
    side. `start` replaces the ego's logged start state (an out-of-distribution start,
    planner_core.simulation.perturb, with `scene` its perturbed scene)."""
    num_steps = sim.resolve_num_steps(scene, sim_config)
    rasterizers = Rasterizers(scene, raster_config)  # each checkpoint sees the raster it was trained on
    verdicts: dict[str, SceneResult] = {}
    runs: list[ModelRun] = []
    done = 0
    with inference_threads():
        for planner in planners:
            if sink is not None:
                sink.log_text(planner.name, sim_config.start_step,
                              f"replay of {scene.id} with planner {planner.name}: {num_steps} steps")
            own = (drives or {}).get(planner.name)
            config = sim_config if own is None else own.applied_to(sim_config)
            judged = sim.JudgedRun(scene, planner, rasterizers.for_planner(planner), config, target_config, start)
            bar = progress_bar(judged, total=num_steps, desc=f"{scene.id} · {planner.name}", unit="step",
                               disable=not progress, leave=False)
            last = None
            kept: list[sim.StepRecord] = []
            try:
                for record in bar:
                    if sink is not None:
                        sink.log_step(planner.name, record)
                    if keep_records:
                        kept.append(record)
                    last = record
                    done += 1
            except KeyboardInterrupt:
                if sink is not None and last is not None:
                    sink.log_text(planner.name, last.t, f"interrupted after step {last.t}: the recording ends here",
                                  rr.TextLogLevel.WARN)
                if sink is not None:
                    sink.finish()
                raise ReplayInterrupted(done) from None
            except BaseException:
                if sink is not None:
                    sink.discard()
                raise
            verdicts[planner.name] = judged.result
            if keep_records:
                diagnostics = tuple(diagnose(r.plan, r.raster, r.target) for r in kept)
                runs.append(ModelRun(planner.name, tuple(kept), diagnostics, judged.result))
            if sink is not None and last is not None:
                sink.log_verdict(planner.name, last.t, judged.result)
    if sink is not None:
        sink.finish()
    return Replayed(num_steps, verdicts, Recording(scene, tuple(runs), raster_config) if keep_records else None)


def cost_map_planners(planners: Sequence[Planner]) -> list[str]:
    """The names of the planners that choose among candidates on a learned cost map (M1)."""
    from planner_core.models.costmap import CostMapPlanner

    return [p.name for p in planners if isinstance(getattr(p, "network", None), CostMapPlanner)]


def _write_file(data: bytes, partial: Path, path: Path) -> None:
    """`data` written to `partial`; RecordingWriteError naming why a write failed, and no file."""
    try:
        with open(partial, "wb") as file:
            file.write(data)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        free = shutil.disk_usage(path.parent).free if path.parent.is_dir() else 0
        why = f"the disk is full ({free} bytes free)" if free < (1 << 20) else exc.strerror or str(exc)
        raise RecordingWriteError(f"cannot write the recording {path}: {why}; nothing was saved") from None


def record_to_file(
    scene: Scene,
    planners: Sequence[Planner],
    path: Path,
    sim_config: sim.SimConfig = sim.SimConfig(),
    sink_config: SinkConfig = SinkConfig(),
    raster_config: RasterConfig = RasterConfig(),
    progress: bool = True,
    target_config: TargetConfig | None = None,
    flags: Mapping[str, str] | None = None,
    keep_records: bool = False,
    drives: Mapping[str, sim.PlannerDrive] | None = None,
    start: EgoState | None = None,
) -> ReplayStats:
    """Replay into an .rrd at `path`, written to a temporary file beside it and moved into place
    only when complete, so a failed run leaves no partial file under `path`. An interrupt
    (KeyboardInterrupt) keeps what was recorded: the file is written and moved into place, and
    ReplayInterrupted carries its stats.

    The recording is written by us rather than by Rerun's FileSink: that sink writes on a thread of
    its own, stops at its first failed write, and a flush can then wait on it for ever (one replay
    in forty under a file-size limit). Memory holds the encoded recording, as large as its file,
    until it is written.
    """
    partial = path.with_name(path.name + ".partial")
    started = time.perf_counter()
    sink = replay_sink(recording_spec(scene, planners, flags), scene, planners, sink_config)
    finished: Replayed | None = None
    try:
        finished = run_replay(scene, planners, sink, sim_config, raster_config, progress, target_config, keep_records,
                              drives, start)
        _write_file(sink.close(), partial, path)
        os.replace(partial, path)
    except KeyboardInterrupt as exc:
        _write_file(sink.close(), partial, path)
        os.replace(partial, path)
        if isinstance(exc, ReplayInterrupted):
            steps = exc.steps
        else:  # while encoding or writing: every step was logged
            steps = finished.steps * len(planners) if finished is not None else 0
        raise ReplayInterrupted(steps, ReplayStats(steps=steps, wall_s=time.perf_counter() - started, path=path,
                                                   size_bytes=path.stat().st_size, verdicts={})) from None
    except BaseException:
        sink.discard()
        partial.unlink(missing_ok=True)
        raise
    return ReplayStats(steps=finished.steps, wall_s=time.perf_counter() - started, path=path,
                       size_bytes=path.stat().st_size, verdicts=finished.verdicts, recording=finished.recording)
