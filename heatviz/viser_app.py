"""`heatviz explore`: the recorded closed loop of one or more planners as a viser 3D scene with a
GUI to scrub, play and ask the planner "what if".

`record_runs` rolls the planners out (planner_core.simulation.loop, the same loop `heatviz replay` logs) and
keeps their StepRecords. `ExploreApp(recording, planners, ServeConfig(...)).build()` serves them
without blocking (tests query it, then `close()`); `serve_forever()` blocks until Ctrl-C. Every
step change is one `server.atomic()` batch over nodes built once (heatviz.viser_scene); the
probes call the planner again on the recorded step (heatviz.viser_probes).

One clock, as everywhere in heatviz: a step is the log step index t (the slider's value), its
time t x dt on the scene's clock ("step 59 · 5.9 s"). The position in the records (`step_index`)
is internal and never shown.
"""

from __future__ import annotations

import dataclasses
import errno
import ipaddress
import math
import socket
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot

from heatviz.formatting import format_goal, format_number
from heatviz.replay import ModelRun, Recording, run_replay
from heatviz.viser_probes import (
    MAX_HEADING_RAD,
    MAX_LATERAL_M,
    ChannelGroup,
    GoalProbe,
    ProbeError,
    WhatIf,
    WhatIfAnswer,
    ground_point,
    group_channels,
    probe_goal,
    what_if_plan,
)
from heatviz.viser_scene import CameraPreset, Layer, SceneNodes, camera_pose, colour_bar, scene_step
from planner_core import simulation as sim
from planner_core.bev.raster import RasterConfig
from planner_core.bev.targets import TargetConfig
from planner_core.models.base import Planner
from planner_core.models.learned import Rasterizers
from planner_core.runtime.threads import inference_threads
from planner_core.world.geometry import world_to_local
from planner_core.world.scene import EgoState, Scene

PLAYBACK_HZ = 10.0  # the log's rate: 1x plays in real time
EVENT_DOT_Y = 0.96  # where the plot's event dots sit on its 0-1 axis: along the top
SETTLE_S = 0.4  # a step unchanged this long is sent once more (see _resend_when_settled)
_UNIT_SUFFIXES = ("_m", "_s", "_ms", "_mps", "_mps2", "_mps3", "_rps", "_nats")


def _decimals(field: str) -> int:
    """Places shown for a metric: 2 for a measure in units (metres, seconds...), 3 for the
    unitless heatmap values, shares and losses, which live in [0, 1]."""
    return 2 if field.endswith(_UNIT_SUFFIXES) else 3


PLOT_SCALARS = (  # (label, field of StepMetrics or PlanDiagnostics): the plot's few key series
    ("speed m/s", "speed_mps"), ("min agent distance m", "min_agent_distance_m"),
    ("goal error m", "goal_error_m"), ("heatmap max", "heatmap_max"),
)


class ExploreError(ValueError):
    """Settings or requests the explorer cannot serve."""


def step_text(t: int, dt: float) -> str:
    """How a step reads everywhere in the app: "step 59 · 5.9 s" (log step t, time t x dt)."""
    return f"step {t} · {t * dt:.1f} s"


# --- the recorded runs ------------------------------------------------------------------------


@dataclass(frozen=True)
class EventMark:
    """Something to jump to: log step `t` and what happened there, one line."""

    t: int
    text: str


def event_marks(run: ModelRun) -> tuple[EventMark, ...]:
    """The run's events (collisions, off-road, faults, warnings...) and its verdict's failures,
    at the steps it recorded, in step order (a failure after the events of its step)."""
    steps = {r.t for r in run.records}
    marks = [EventMark(e.t, str(e)) for r in run.records for e in r.events]
    marks += [EventMark(f.t, f"[{f.reason.value}] step {f.t}: {f.message} (verdict)") for f in run.verdict.failures]
    return tuple(sorted((m for m in marks if m.t in steps), key=lambda m: m.t))


def adjacent_event(marks: Sequence[EventMark], t: int, forward: bool) -> int | None:
    """The first step with a mark after `t` (forward) or the last before it; None: there is none."""
    later = [m.t for m in marks if (m.t > t if forward else m.t < t)]
    return (min(later) if forward else max(later)) if later else None


def record_runs(scene: Scene, planners: Sequence[Planner], sim_config: sim.SimConfig | None = None,
                target_config: TargetConfig | None = None, raster_config: RasterConfig | None = None,
                progress: bool = False, drives: Mapping[str, sim.PlannerDrive] | None = None,
                start: EgoState | None = None) -> Recording:
    """Roll every planner out on `scene` and keep what each step recorded (default settings:
    those of `heatviz replay`, without ground truth unless `target_config`): heatviz.replay's
    driver, logging nothing; `start` as run_replay's."""
    if not planners:
        raise ExploreError("explore needs at least one planner")
    return run_replay(scene, planners, None, sim_config or sim.SimConfig(),
                      raster_config=raster_config or RasterConfig(), progress=progress, target_config=target_config,
                      keep_records=True, drives=drives, start=start).recording


def scaled_series(values: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(T,) values -> the same mapped onto [0, 1] by their finite range (lo, hi), and lo, hi (NaN
    when none is finite): one plot axis then holds series of different units."""
    finite = values[np.isfinite(values)]
    if not len(finite):
        return np.full(len(values), np.nan), np.nan, np.nan
    lo, hi = float(finite.min()), float(finite.max())
    return (values - lo) / (hi - lo if hi > lo else 1.0), lo, hi


# --- where it is served -----------------------------------------------------------------------


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class ServeConfig:
    """Where to serve: `host` must be a loopback address unless `allow_remote` (the user named
    another host explicitly); the first free port of port .. port + port_tries - 1 is taken."""

    host: str = "127.0.0.1"
    port: int = 8080
    port_tries: int = 10
    allow_remote: bool = False

    def __post_init__(self) -> None:
        if not 1 <= self.port <= 65535:
            raise ExploreError(f"port must be 1-65535, got {self.port}")
        if not 1 <= self.port_tries <= 1000:
            raise ExploreError(f"port_tries must be 1-1000, got {self.port_tries}")
        if not self.host:
            raise ExploreError("host must be an address or name, got an empty string")
        if not is_loopback(self.host) and not self.allow_remote:
            raise ExploreError(f"refusing to serve on {self.host}, which is not a loopback address; "
                               f"pass --host {self.host} explicitly to serve to other machines")


def choose_port(host: str, port: int, tries: int) -> int:
    """The first port of port .. port + tries - 1 that `host` can bind."""
    last = min(port + tries - 1, 65535)
    for candidate in range(port, last + 1):
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as sock:
            try:
                sock.bind((host, candidate))
                return candidate
            except socket.gaierror as exc:
                raise ExploreError(f"cannot serve on host {host!r}: {exc.strerror}") from None
            except OSError as exc:
                if exc.errno != errno.EADDRINUSE:
                    raise ExploreError(f"cannot serve on {host}:{candidate}: {exc.strerror}") from None
    raise ExploreError(f"ports {port}-{last} on {host} are all in use; pass a free one with --port (1-65535)")


# --- the app ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class GuiHandles:
    """The GUI, grouped as its folders are."""

    step: viser.GuiSliderHandle  # its value is the log step t
    play: viser.GuiButtonHandle
    speed: viser.GuiSliderHandle
    previous: viser.GuiButtonHandle
    next: viser.GuiButtonHandle
    previous_event: viser.GuiButtonHandle
    next_event: viser.GuiButtonHandle
    event: viser.GuiMarkdownHandle  # which event the last jump reached
    model: viser.GuiDropdownHandle | None
    camera: viser.GuiDropdownHandle
    full_heatmap: viser.GuiCheckboxHandle
    legend_bar: viser.GuiImageHandle
    legend: viser.GuiMarkdownHandle
    layers: dict[Layer, viser.GuiCheckboxHandle]
    heat_height: viser.GuiSliderHandle
    metrics: viser.GuiMarkdownHandle
    plot: viser.GuiUplotHandle
    probe: viser.GuiMarkdownHandle
    drop_groups: dict[ChannelGroup, viser.GuiCheckboxHandle]
    drop_channel: viser.GuiDropdownHandle
    lateral: viser.GuiSliderHandle
    heading: viser.GuiSliderHandle
    reset: viser.GuiButtonHandle


NO_CHANNEL = "(none)"


class ExploreApp:
    """The viser server, scene and GUI over a Recording. `build()` starts serving (not
    blocking); `show_step(t)` moves to log step t (`show(index)` to a position in the records);
    `jump_to_event` to the previous or next event; `probe_click` and `what_if` are the probes;
    `close()` stops the server and the playback thread."""

    def __init__(self, recording: Recording, planners: Sequence[Planner], serve: ServeConfig = ServeConfig(),
                 heat_height_m: float = 4.0) -> None:
        names = [r.name for r in recording.runs]
        if [p.name for p in planners] != names:
            raise ExploreError(f"planners {[p.name for p in planners]} do not match the recorded runs {names}")
        self.recording, self.planners, self.serve = recording, tuple(planners), serve
        self.scene = recording.scene
        self.heat_height_m = heat_height_m
        self.server: viser.ViserServer | None = None
        self.nodes: SceneNodes | None = None
        self.gui: GuiHandles | None = None
        self.model_index = 0
        self.step_index = 0
        self.last_probe: GoalProbe | None = None
        self.last_what_if: WhatIfAnswer | None = None
        self._what_if_label = ""
        self._rasterizers = Rasterizers(self.scene, recording.raster_config)
        first = recording.runs[0].records[0].ego
        self.origin = np.array([first.x, first.y])
        self._lock = threading.RLock()
        self._playing = threading.Event()
        self._stopping = threading.Event()
        self._player: threading.Thread | None = None
        self._shown_at: float | None = None  # when the step last changed, until it is sent again settled
        self._series = {run.name: [scaled_series(run.series(key)) for _, key in PLOT_SCALARS] for run in recording.runs}
        self._marks = {run.name: event_marks(run) for run in recording.runs}
        self._index_of_step = {t: k for k, t in enumerate(recording.steps)}

    # lifecycle ------------------------------------------------------------------------------

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = f"[{self.serve.host}]" if ":" in self.serve.host else self.serve.host
        return f"http://{host}:{self.port}"

    def build(self) -> ExploreApp:
        port = choose_port(self.serve.host, self.serve.port, self.serve.port_tries)
        self.server = viser.ViserServer(host=self.serve.host, port=port, label=f"heatviz · {self.scene.id}",
                                        verbose=False)
        try:
            self.server.scene.set_up_direction("+z")
            # no shadows and no environment map: they cost software renderers (headless browsers) seconds a frame
            self.server.scene.configure_default_lights(cast_shadow=False)
            self.server.scene.configure_environment_map(None)
            with self.server.atomic():
                self.nodes = SceneNodes(self.server.scene, self.scene, self.origin,
                                        self.recording.raster_config.bev, self.heat_height_m,
                                        tuple(r.name for r in self.recording.runs))
                self.gui = self._build_gui()
            self.server.scene.on_click()(self._on_scene_click)
            self.server.on_client_connect(lambda client: self._move_camera([client]))
            self.show(0)
            self._player = threading.Thread(target=self._play_loop, name="heatviz-explore-player", daemon=True)
            self._player.start()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop playback and the server; afterwards nothing listens on the port."""
        self._stopping.set()
        if self._player is not None:
            self._player.join(timeout=2.0)
            self._player = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> ExploreApp:  # noqa: PYI034
        return self.build() if self.server is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    def serve_forever(self) -> None:
        """Block until Ctrl-C (KeyboardInterrupt), then close."""
        try:
            while not self._stopping.wait(0.5):
                pass
        finally:
            self.close()

    # the shown step ---------------------------------------------------------------------------

    @property
    def run(self) -> ModelRun:
        return self.recording.runs[self.model_index]

    @property
    def record(self) -> sim.StepRecord:
        return self.run.records[self.step_index]

    @property
    def planner(self) -> Planner:
        return self.planners[self.model_index]

    @property
    def step(self) -> int:
        """The log step t shown."""
        return self.record.t

    @property
    def events(self) -> tuple[EventMark, ...]:
        """The current model's events and failures, in step order."""
        return self._marks[self.run.name]

    def show_step(self, t: int, model: str | None = None) -> None:
        """Show log step `t` of `model` (default: the current one)."""
        if t not in self._index_of_step:
            steps = self.recording.steps
            raise ExploreError(f"step must be {steps[0]}-{steps[-1]} (the recorded log steps), got {t}")
        self.show(self._index_of_step[t], model)

    def show(self, index: int, model: str | None = None, move_slider: bool = True) -> None:
        """Show the record at position `index` (0-based, into the records) of `model` (default:
        the current one); `move_slider` False when the slider itself asked (it already shows the
        step)."""
        if not 0 <= index < self.recording.num_steps:
            raise ExploreError(f"record index must be 0-{self.recording.num_steps - 1}, got {index}")
        with self._lock:
            if model is not None:
                names = [r.name for r in self.recording.runs]
                if model not in names:
                    raise ExploreError(f"no recorded run of {model!r}; recorded: {', '.join(names)}")
                self.model_index = names.index(model)
            self._shown_at = time.monotonic() if index != self.step_index else self._shown_at
            self.step_index = index
            view = scene_step(self.scene, self.record, self.origin, self.recording.raster_config.bev)
            with self.server.atomic():
                self.nodes.show(view)
                self.nodes.show_egos(self.model_index, self._ego_poses(index))
                self.nodes.show_probe(None, None, None)
                self.last_probe = None
                self._show_panel()
                self._show_legend()
                self._show_plot(model_changed=model is not None)
                self._move_camera(self.server.get_clients().values())
                self.gui.probe.content = self._probe_help()
                if model is not None:
                    self.gui.event.content = self._event_summary()
            if move_slider and self.gui.step.value != self.record.t:
                self.gui.step.value = self.record.t  # its callback finds the step shown and returns
        if not self.current_what_if().is_identity:
            self.what_if()

    def _ego_poses(self, index: int) -> list[tuple[float, float, float] | None]:
        """Every run's ego at record `index`, display coordinates; None past a run's end."""
        poses = []
        for run in self.recording.runs:
            ego = run.records[index].ego if index < len(run.records) else None
            poses.append(None if ego is None else (ego.x - self.origin[0], ego.y - self.origin[1], ego.yaw))
        return poses

    def _on_step(self, _event) -> None:
        with self._lock:  # a fast drag queues many updates: each shows the slider's latest value
            index = self._index_of_step.get(int(self.gui.step.value))
            if index is not None and index != self.step_index:
                self.show(index, move_slider=False)

    def jump_to_event(self, forward: bool) -> EventMark | None:
        """Move to the next (forward) or previous step with an event of the current model; the
        event label says what happened there. Returns the first mark at that step, or None (the
        label then says there is none that way, and the step stays)."""
        with self._lock:
            t = adjacent_event(self.events, self.step, forward)
            if t is None:
                way = "after" if forward else "before"
                self.gui.event.content = f"no event of {self.run.name} {way} {step_text(self.step, self.scene.dt)}"
                return None
            self.show_step(t)
            here = [m for m in self.events if m.t == t]
            self.gui.event.content = (f"**{step_text(t, self.scene.dt)}** ({self._event_position(t)})\n\n"
                                      + "\n".join(f"- {m.text}" for m in here))
            return here[0]

    def _event_position(self, t: int) -> str:
        steps = sorted({m.t for m in self.events})
        return f"{steps.index(t) + 1} of {len(steps)} steps with events"

    def _event_summary(self) -> str:
        steps = sorted({m.t for m in self.events})
        if not steps:
            return f"{self.run.name} has no events in this run"
        shown = ", ".join(str(t) for t in steps[:12]) + (", ..." if len(steps) > 12 else "")
        return f"{self.run.name}: events at step {shown}"

    # GUI ------------------------------------------------------------------------------------

    def _build_gui(self) -> GuiHandles:
        gui, n = self.server.gui, self.recording.num_steps
        steps, dt = self.recording.steps, self.scene.dt
        with gui.add_folder("Playback"):
            step = gui.add_slider("step", steps[0], steps[-1], 1, steps[0],
                                  hint=f"log step t; its time is t x {dt:g} s on the scene's clock")
            play = gui.add_button("play", icon=viser.Icon.PLAYER_PLAY)
            previous, following = gui.add_button("< step"), gui.add_button("step >")
            previous_event = gui.add_button("previous event", icon=viser.Icon.PLAYER_TRACK_PREV)
            next_event = gui.add_button("next event", icon=viser.Icon.PLAYER_TRACK_NEXT)
            event = gui.add_markdown(self._event_summary())
            speed = gui.add_slider("speed x", 0.25, 4.0, 0.25, 1.0)
            names = [r.name for r in self.recording.runs]
            model = gui.add_dropdown("model", names, initial_value=names[0]) if len(names) > 1 else None
            camera = gui.add_dropdown("camera", [c.value for c in CameraPreset],
                                      initial_value=CameraPreset.TOP.value)
        with gui.add_folder("Over time"):
            plot = gui.add_uplot(self._plot_data(), self._plot_series(),
                                 title="key scalars over their ranges; line: now, dots: events",
                                 scales={"x": {"time": False}, "y": {"auto": False, "range": (0.0, 1.0)}},
                                 aspect=1.6)
        with gui.add_folder("Heatmap"):
            full_heatmap = gui.add_checkbox("full heatmap", False,
                                            hint="also outside its goal region, where it was never supervised")
            legend_bar = gui.add_image(colour_bar(), label="heatmap value (viridis)", format="png")
            legend = gui.add_markdown("")
        with gui.add_folder("Step"):
            metrics = gui.add_markdown("")
        with gui.add_folder("Layers", expand_by_default=False):
            layers = {layer: gui.add_checkbox(layer.value, layer in self.nodes.layers_on) for layer in Layer}
            heat_height = gui.add_slider("heat height m", 0.0, 10.0, 0.5, self.heat_height_m)
        with gui.add_folder("What if"):
            probe = gui.add_markdown(self._probe_help())
            drop_groups = {g: gui.add_checkbox(f"drop {g.value}", False) for g in ChannelGroup}
            channels = self.recording.runs[0].records[0].raster
            drop_channel = gui.add_dropdown("drop channel", [NO_CHANNEL, *(channels.channel_names if channels else ())],
                                            initial_value=NO_CHANNEL)
            lateral = gui.add_slider("ego lateral m", -MAX_LATERAL_M, MAX_LATERAL_M, 0.25, 0.0)
            degrees = math.degrees(MAX_HEADING_RAD)
            heading = gui.add_slider("ego heading deg", -degrees, degrees, 1.0, 0.0)
            reset = gui.add_button("reset what-if")
        handles = GuiHandles(
            step=step, play=play, speed=speed, previous=previous, next=following, previous_event=previous_event,
            next_event=next_event, event=event, model=model, camera=camera, full_heatmap=full_heatmap,
            legend_bar=legend_bar, legend=legend, layers=layers, heat_height=heat_height, metrics=metrics, plot=plot,
            probe=probe, drop_groups=drop_groups, drop_channel=drop_channel, lateral=lateral, heading=heading,
            reset=reset)
        step.on_update(self._on_step)
        play.on_click(lambda _: self.set_playing(not self._playing.is_set()))
        previous.on_click(lambda _: self.show(max(self.step_index - 1, 0)))
        following.on_click(lambda _: self.show(min(self.step_index + 1, n - 1)))
        previous_event.on_click(lambda _: self.jump_to_event(forward=False))
        next_event.on_click(lambda _: self.jump_to_event(forward=True))
        full_heatmap.on_update(lambda _: self._set_full_heatmap(full_heatmap.value))
        if model is not None:
            model.on_update(lambda _: self.show(self.step_index, model.value))
        camera.on_update(lambda _: self._move_camera(self.server.get_clients().values()))
        for layer, box in layers.items():
            box.on_update(lambda _, layer=layer, box=box: self._toggle(layer, box.value))
        heat_height.on_update(lambda _: self._set_heat_height(heat_height.value))
        for control in (*drop_groups.values(), drop_channel, lateral, heading):
            control.on_update(lambda _: self.what_if())
        reset.on_click(lambda _: self.reset_what_if())
        return handles

    def _toggle(self, layer: Layer, visible: bool) -> None:
        with self._lock, self.server.atomic():
            self.nodes.toggle(layer, visible)

    def _set_full_heatmap(self, full: bool) -> None:
        with self._lock, self.server.atomic():
            self.nodes.set_full_heatmap(full)
            self._show_legend()

    def _show_legend(self) -> None:
        """The value range of each colour-mapped layer at this step, under the colour bar."""
        view = self.nodes.view
        lines = []
        if view is not None and view.heatmap is not None:
            shown = self.gui.full_heatmap.value or view.goal_region is None
            values = view.heatmap if shown else view.heatmap[view.goal_region]
            where = ("everywhere (full heatmap)" if shown
                     else "on its goal region (the road in the box the argmax searched)")
            lines.append(f"**predicted** {where}: {format_number(float(values.min()), 3)} to "
                         f"{format_number(float(values.max()), 3)}")
        else:
            lines.append(f"**predicted**: {self.run.name} has no heatmap")
        if view is not None and view.truth is not None:
            lines.append(f"**ground truth** (its layer): {format_number(float(view.truth.min()), 3)} to "
                         f"{format_number(float(view.truth.max()), 3)}")
        lines.append("colour 0 to 1, clear below 0.02, faint up to 0.5; height the value x heat height")
        self.gui.legend.content = "\n\n".join(lines)

    def _set_heat_height(self, height_m: float) -> None:
        with self._lock, self.server.atomic():
            self.nodes.set_heat_height(height_m)
            if self.last_what_if is not None:
                self._draw_what_if(self.last_what_if)

    def _show_panel(self) -> None:
        record, diag, run = self.record, self.run.diagnostics[self.step_index], self.run
        title = f"**{run.name}** · {step_text(record.t, self.scene.dt)}"
        lines = [title, "", "| metric | value |", "| --- | --- |"]
        values = {**(dataclasses.asdict(record.metrics) if record.metrics is not None else {}),
                  **dataclasses.asdict(diag)}
        lines += [f"| {name} | {format_number(value, _decimals(name))} |" for name, value in values.items()
                  if value is not None and np.isfinite(value)]
        lines += ["", "**events**"] + ([f"- {event}" for event in record.events] or ["- none this step"])
        verdict = run.verdict
        head = "PASS" if verdict.passed else "FAIL"
        lines += ["", f"**verdict** {head}, score {format_number(verdict.score)}"]
        lines += [f"- {f.reason.value} at step {f.t}: {f.message}" for f in verdict.failures]
        self.gui.metrics.content = "\n".join(lines)

    def _plot_series(self) -> tuple[viser.uplot.Series, ...]:
        colours = ("#4e9af1", "#f1a24e", "#e0507a", "#55c27a")
        series = [viser.uplot.Series(label="time s")]
        for (label, _), (_, lo, hi), colour in zip(PLOT_SCALARS, self._series[self.run.name], colours):
            span = f"{format_number(lo)} to {format_number(hi)}" if np.isfinite(lo) else "none"
            series.append(viser.uplot.Series(label=f"{label} ({span})", stroke=colour, width=1.5, scale="y"))
        series.append(viser.uplot.Series(label="now", stroke="#222222", width=2, scale="y"))
        series.append(viser.uplot.Series(label="events", stroke="#d62728", width=0, scale="y",
                                         points={"show": True, "size": 8, "fill": "#d62728"}))
        return tuple(series)

    def _plot_data(self) -> tuple[np.ndarray, ...]:
        """The scaled series over time (t x dt, the scene's clock) with the current step's time
        repeated once: the repeated pair carries the `now` series from 0 to 1, a vertical line;
        the `events` series is a dot at the top at each step with an event; NaN draws nothing."""
        k = self.step_index
        steps = np.array([r.t for r in self.run.records])
        index = np.insert(np.arange(len(steps)), k + 1, k)
        now = np.full(len(index), np.nan)
        now[k], now[k + 1] = 0.0, 1.0
        events = np.where(np.isin(steps[index], [m.t for m in self.events]), EVENT_DOT_Y, np.nan)
        events[k + 1] = np.nan  # the repeated step's dot once
        return (steps[index] * self.scene.dt, *(values[index] for values, _, _ in self._series[self.run.name]), now,
                events)

    def _show_plot(self, model_changed: bool = False) -> None:
        if model_changed:
            self.gui.plot.series = self._plot_series()
        self.gui.plot.data = self._plot_data()

    def _move_camera(self, clients) -> None:
        if self.gui is None or self.nodes is None or self.nodes.view is None:
            return
        pose = camera_pose(CameraPreset(self.gui.camera.value), self.nodes.view.ego)
        if pose is None:
            return
        for client in clients:
            with client.atomic():
                client.camera.up_direction = pose.up
                client.camera.position = pose.position
                client.camera.look_at = pose.look_at

    # playback -------------------------------------------------------------------------------

    def set_playing(self, playing: bool) -> None:
        if playing:
            if self.step_index == self.recording.num_steps - 1:
                self.show(0)
            self._playing.set()
        else:
            self._playing.clear()
        self.gui.play.label = "pause" if playing else "play"
        self.gui.play.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY

    def _play_loop(self) -> None:
        while not self._stopping.is_set():
            if not self._playing.wait(0.1):
                self._resend_when_settled()
                continue
            started = time.perf_counter()
            if self.step_index >= self.recording.num_steps - 1:
                self.set_playing(False)
                continue
            self.show(self.step_index + 1)
            period = 1.0 / (PLAYBACK_HZ * float(self.gui.speed.value))
            self._stopping.wait(max(period - (time.perf_counter() - started), 0.0))

    def _resend_when_settled(self) -> None:
        """After a fast drag a browser may finish decoding an older step's texture and mesh last
        and keep showing them: once the step has stood still for SETTLE_S, send it once more."""
        with self._lock:
            if self._shown_at is None or time.monotonic() - self._shown_at < SETTLE_S:
                return
            self._shown_at = None
            view = scene_step(self.scene, self.record, self.origin, self.recording.raster_config.bev)
            with self.server.atomic():
                self.nodes.show(view)

    # probes ---------------------------------------------------------------------------------

    def _probe_help(self) -> str:
        if self.planner_answers_goals:
            return "Click the ground inside the raster to ask for the waypoints to that goal."
        return f"{self.planner.name} has no goal-conditioned second stage: clicking a goal needs M2a-M2d or M3."

    @property
    def planner_answers_goals(self) -> bool:
        return getattr(self.planner, "has_heatmap", False)

    def _on_scene_click(self, event) -> None:
        point = ground_point(np.array(event.ray_origin), np.array(event.ray_direction))
        if point is None:
            self.gui.probe.content = "That click does not meet the ground; click the ground inside the raster."
            return
        self.probe_click(point + self.origin)

    def probe_click(self, world_xy: np.ndarray) -> GoalProbe | None:
        """Ask the current step's planner for the waypoints to the goal at world point
        `world_xy` (2,) on the recorded raster; draws and returns the answer, or writes why not
        into the GUI and returns None."""
        with self._lock:
            record = self.record
            try:
                with inference_threads():  # as the recorded steps ran: equal inputs give equal answers
                    probe = probe_goal(self.planner, record.raster, record.ego, np.asarray(world_xy, float))
            except ProbeError as exc:
                self.gui.probe.content = f"**cannot probe:** {exc}"
                return None
            with self.server.atomic():
                self.nodes.show_probe(probe.goal_world, probe.waypoints_world, np.array([record.ego.x, record.ego.y]))
                last = probe.waypoints_world[-1]
                goal_m = world_to_local(record.ego.pose, probe.goal_world)
                self.gui.probe.content = (
                    f"**goal** {format_goal(goal_m, probe.goal_px)}: heatmap value "
                    f"**{format_number(probe.heatmap_value, 3)}** (max {format_number(record.plan.heatmap.max(), 3)}); "
                    f"the last waypoint ends {format_number(np.hypot(*(last - probe.goal_world)))} m from it")
            self.last_probe = probe
            return probe

    def current_what_if(self) -> WhatIf:
        """The what-if the GUI asks for."""
        gui = self.gui
        names = self.record.raster.channel_names if self.record.raster is not None else ()
        dropped = [n for g, box in gui.drop_groups.items() if box.value for n in group_channels(g, names)]
        if gui.drop_channel.value != NO_CHANNEL and gui.drop_channel.value not in dropped:
            dropped.append(gui.drop_channel.value)
        return WhatIf(tuple(dropped), float(gui.lateral.value), math.radians(float(gui.heading.value)))

    def what_if(self, what_if: WhatIf | None = None) -> WhatIfAnswer | None:
        """Plan the current step again under `what_if` (default: the GUI's) and draw the answer
        beside the BEV; the identity hides it. Returns the answer, or None."""
        with self._lock:
            what_if = what_if or self.current_what_if()
            if what_if.is_identity:
                self.last_what_if = None
                with self.server.atomic():
                    self.nodes.show_what_if(None, None, "")
                return None
            try:
                with inference_threads():
                    rasterizer = self._rasterizers.for_planner(self.planner)
                    answer = what_if_plan(self.planner, self.scene, rasterizer, self.record, what_if)
            except ProbeError as exc:
                self.gui.probe.content = f"**cannot ask what if:** {exc}"
                return None
            self.last_what_if = answer
            self._what_if_label = what_if.describe()
            with self.server.atomic():
                self._draw_what_if(answer)
            return answer

    def _draw_what_if(self, answer: WhatIfAnswer) -> None:
        self.nodes.show_what_if(answer.raster, answer.plan, self._what_if_label)
        goal = answer.plan.goal_m
        base = self.record.plan.goal_m
        if goal is not None and base is not None:
            self.gui.probe.content = (f"**what if** {self._what_if_label}: goal at "
                                      f"{format_goal(goal, answer.plan.goal_px)}; recorded "
                                      f"{format_goal(base, self.record.plan.goal_px)}")

    def reset_what_if(self) -> None:
        gui = self.gui
        for box in gui.drop_groups.values():
            box.value = False
        gui.drop_channel.value = NO_CHANNEL
        gui.lateral.value = 0.0
        gui.heading.value = 0.0
        self.what_if()


def explore(recording: Recording, planners: Sequence[Planner], serve: ServeConfig) -> ExploreApp:
    """Serve the recorded runs (not blocking): the app, built. `planners` answer the what-if probes."""
    return ExploreApp(recording, planners, serve).build()
