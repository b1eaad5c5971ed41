"""Recording a replay: a RecordingWriter turns the replay's calls (each step's record, the
events and verdicts, the layout at the end) into the rows of heatviz.rerun_sink and the encoded
recording, in a logging process of its own (heatviz.log_worker) or in the replay's; RerunSink is
the replay's side, which keeps the layout and the failures the blueprint opens on."""

from __future__ import annotations

import functools
import multiprocessing
from collections.abc import Sequence

import numpy as np
import rerun as rr

from heatviz.blueprint import (
    LAYOUT_PROPERTY,
    Layout,
    PlannerKind,
    blueprint,
    layout_at_first_step,
    series_name,
    with_failures,
)
from heatviz.palette import EGO_COLOURS
from heatviz.recording import RecordingSpec
from heatviz.rerun_columns import ColumnBuffer
from heatviz.rerun_sink import (
    BAND_CLASSES,
    COST_MAP_CLASSES,
    DIFFERENCE_CLASSES,
    STEP_TIMELINE,
    SinkConfig,
    log_agents,
    log_bev,
    log_cost_map,
    log_ego,
    log_event,
    log_failures,
    log_heatmap,
    log_heatmap_difference,
    log_lights,
    log_map,
    log_plan_diagnostics,
    log_route,
    log_step_events,
    log_step_scalars,
    log_target,
    log_trajectories,
    time_at,
    verdict_line,
)
from heatviz.step_view import StepView, step_view
from planner_core.simulation.loop import StepRecord
from planner_core.world.scene import Scene


# Rows of this many steps go out as one chunk per entity: a recording goes to a file, and each
# chunk carries its own schema (on an AV2 log's 126 steps, 32-step chunks cost 3.6 KB a step more)
FILE_CHUNK_STEPS = 128


class RecordingWriter:
    """Everything a replay records, into the recording it opens (RecordingSpec): the map, the
    route and the scene's notes at once, every step's rows of one or more planners (batched into
    columns by a ColumnBuffer), the replay's events and verdicts, and at the end the layout and
    the blueprint; `close` returns the encoded recording. It runs in the replay's process or in a
    logging process of its own (heatviz.log_worker), which makes its calls by name."""

    def __init__(self, spec: RecordingSpec, scene: Scene, planners: Sequence[str], config: SinkConfig,
                 heatmap_pair: tuple[str, str] | None) -> None:
        self.rec, self.stream = spec.open()
        self.rows = ColumnBuffer(self.rec, FILE_CHUNK_STEPS, STEP_TIMELINE, series_name)
        self.scene, self.planners, self.config, self.heatmap_pair = scene, tuple(planners), config, heatmap_pair
        self._first_heatmaps: dict[int, np.ndarray] = {}  # frame -> heatmap of heatmap_pair[0]
        self._logged_frames: set[int] = set()
        self._colour_maps_logged: set[str] = set()
        log_map(self.rec, scene.map)
        log_route(self.rec, scene)
        for note in scene.notes:
            self.rec.log("scene/notes", rr.TextLog(note, level=rr.TextLogLevel.WARN), static=True)

    def log_step(self, planner: str, record: StepRecord) -> None:
        rec = self.rows
        time_at(rec, record.t, self.scene.dt)
        if record.agents is not None:  # reactive agents: each planner has its own
            log_agents(rec, f"world/{planner}/agents", self.scene, record.t, record.agents)
        if record.t not in self._logged_frames:  # the log-replayed world is shared by all planners
            if record.agents is None:
                log_agents(rec, "world/agents", self.scene, record.t)
            log_lights(rec, self.scene, record.t)
            self._logged_frames.add(record.t)
        view = step_view(self.scene, record)
        colour = EGO_COLOURS[self.planners.index(planner) % len(EGO_COLOURS)]
        log_ego(rec, planner, self.scene, record, colour)
        log_trajectories(rec, planner, view)
        log_bev(rec, planner, record, self.config.channels)
        if record.target is not None:
            log_target(rec, planner, record.target)
        self._log_colour_maps(planner, view)
        log_heatmap(rec, planner, view)
        log_cost_map(rec, planner, view)
        self._compare_heatmaps(planner, view)
        log_step_scalars(rec, planner, record)
        log_plan_diagnostics(rec, planner, view)
        log_step_events(rec, planner, record.events)
        rec.maybe_flush()

    def log_text(self, planner: str, frame: int, text: str, level: str = rr.TextLogLevel.INFO) -> None:
        time_at(self.rec, frame, self.scene.dt)
        log_event(self.rec, planner, text, level)

    def log_verdict(self, planner: str, frame: int, result) -> None:
        """The scene's verdict (metrics.SceneResult) at the last step: a pass, or each failure
        with its reason and step, so a person can jump there; the closed-loop score as a scalar."""
        time_at(self.rec, frame, self.scene.dt)
        log_event(self.rec, planner, verdict_line(result),
                  rr.TextLogLevel.INFO if result.passed else rr.TextLogLevel.ERROR)
        score = f"{planner}/metrics/score"
        self.rec.log(score, rr.SeriesLines(names=[series_name(score)]), static=True)
        self.rec.log(score, rr.Scalars(result.score))
        log_failures(self.rec, planner, self.scene.dt, result.failures)

    def log_layout(self, layout: Layout) -> None:
        """The blueprint of `layout`, and the layout itself as the recording property `layout`,
        so that `heatviz view --at` can rebuild it."""
        self.rec.send_property(LAYOUT_PROPERTY, layout.as_property())
        self.rec.send_blueprint(blueprint(layout))

    def close(self) -> bytes:
        """Every pending row sent, and the whole recording, encoded as one RRD stream; the
        recording is closed."""
        self.rows.flush()
        data = self.stream.read(flush=True) or b""
        self.rec.disconnect()
        return data

    def _log_colour_maps(self, planner: str, view: StepView) -> None:
        """The colour maps of the layers logged as levels, static, the first time a planner has them."""
        drawn = view.heatmap is not None
        layers = {f"{planner}/bev/heatmap_band": (BAND_CLASSES, drawn),
                  f"{planner}/gt/difference": (DIFFERENCE_CLASSES, drawn and view.record.target is not None),
                  f"{planner}/bev/cost_map": (COST_MAP_CLASSES, view.cost_map is not None)}
        for entity, (classes, present) in layers.items():
            if present and entity not in self._colour_maps_logged:
                self.rows.log(entity, classes, static=True)
                self._colour_maps_logged.add(entity)

    def _compare_heatmaps(self, planner: str, view: StepView) -> None:
        """Planners run one after the other: keep the first's heatmaps by frame, and log the
        difference while the second runs."""
        heatmap, record = view.heatmap, view.record
        if self.heatmap_pair is None or heatmap is None:
            return
        first, second = self.heatmap_pair
        if planner == first:
            self._first_heatmaps[record.t] = heatmap.astype(np.float32, copy=True)
        elif planner == second and record.t in self._first_heatmaps:
            log_heatmap_difference(self.rows, self._first_heatmaps.pop(record.t), heatmap)


class _InProcess:
    """A RecordingWriter in this process, called as a LoggingProcess calls its child's."""

    def __init__(self, writer: RecordingWriter) -> None:
        self.writer = writer
        self._data: bytes | None = None

    def call(self, method: str, *args) -> None:
        getattr(self.writer, method)(*args)

    def close(self) -> bytes:
        if self._data is None:
            self._data = self.writer.close()
        return self._data

    def discard(self) -> None:
        if self._data is None:
            self._data = b""
            self.writer.stream.read(flush=False)  # left in the stream, Rerun would warn as it drops it
            self.writer.rec.disconnect()


class RerunSink:
    """Feeds StepRecords of one or more planners on one scene into a recording (RecordingSpec),
    which a RecordingWriter builds in a logging process of its own where the system can fork
    (SinkConfig.process), else in this one; this side keeps the layout and the failures, which the
    blueprint opens on. `close` returns the encoded recording."""

    def __init__(self, spec: RecordingSpec, scene: Scene, planners: Sequence[str],
                 config: SinkConfig = SinkConfig(), heatmap_planners: Sequence[str] = (),
                 cost_map_planners: Sequence[str] = ()) -> None:
        """`heatmap_planners`: those of `planners` that predict heatmaps; with two or more, the
        first two are compared (compare/heatmap_difference). `cost_map_planners`: those that
        predict a cost map (M1). Their kinds choose the tabs of their columns in the blueprint."""
        self.scene, self.planners, self.config = scene, tuple(planners), config
        pair = [p for p in self.planners if p in set(heatmap_planners)][:2]
        self.heatmap_pair: tuple[str, str] | None = (pair[0], pair[1]) if len(pair) == 2 else None
        kinds = {p: PlannerKind.COST_MAP for p in cost_map_planners}
        kinds |= {p: PlannerKind.HEATMAP for p in heatmap_planners}
        self.layout = Layout(self.planners, {p: kinds.get(p, PlannerKind.PLAN) for p in self.planners},
                             heatmap_pair=self.heatmap_pair)
        self._failure_steps: dict[str, tuple[int, ...]] = {}
        self._first_step_seen = False  # the first step fixes the BEV size, channels and start pose
        make_writer = functools.partial(RecordingWriter, spec, scene, self.planners, config, self.heatmap_pair)
        if config.process and "fork" in multiprocessing.get_all_start_methods():
            from heatviz.log_worker import LoggingProcess

            self.writer = LoggingProcess(make_writer)
        else:
            self.writer = _InProcess(make_writer())

    def log_step(self, planner: str, record: StepRecord) -> None:
        if not self._first_step_seen:
            self.layout = layout_at_first_step(self.layout, record)
            self._first_step_seen = True
        self.writer.call("log_step", planner, record)

    def log_verdict(self, planner: str, frame: int, result) -> None:
        """The scene's verdict (metrics.SceneResult) at its last step (RecordingWriter.log_verdict)."""
        self.writer.call("log_verdict", planner, frame, result)
        self._failure_steps[planner] = tuple(f.t for f in result.failures)

    def log_text(self, planner: str, frame: int, text: str, level: str = rr.TextLogLevel.INFO) -> None:
        self.writer.call("log_text", planner, frame, text, level)

    def finish(self) -> None:
        """The blueprint, sent once at the end, when the first failure is known (the recording
        opens there)."""
        self.writer.call("log_layout", with_failures(self.layout, self._failure_steps))

    def close(self) -> bytes:
        """The whole recording, encoded as one RRD stream, once every step's rows are in it."""
        return self.writer.close()

    def discard(self) -> None:
        """Drop what was not recorded yet and stop the logging process (the replay failed)."""
        self.writer.discard()
