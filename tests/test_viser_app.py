"""The viser explorer: its scene and GUI built headless, scrubbing on the log-step clock, the
masked heatmap and its legend, jumping between events, the compared egos' labels, the what-if
probes with the shipped M2d, serving and stopping (nothing left listening), and a real headless
browser."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

import heatviz.cli
from heatviz.cli import main
from heatviz.palette import viridis_rgb
from heatviz.rerun_sink import AGENT_HEIGHTS_M
from heatviz.viser_app import (
    EventMark,
    ExploreApp,
    ExploreError,
    Recording,
    ServeConfig,
    adjacent_event,
    choose_port,
    event_marks,
    record_runs,
    step_text,
)
from heatviz.viser_probes import ChannelGroup, ProbeError, WhatIf, ground_point, perturbed_ego
from heatviz.viser_scene import (
    HEAT_OPACITY,
    HEAT_Z,
    ROAD_GREY,
    CameraPreset,
    Layer,
    bev_local_xy,
    camera_pose,
    colour_bar,
    heat_rgba,
    height_field_faces,
    height_field_glb,
)
from planner_core import simulation as sim
from planner_core.bev.targets import target_config
from planner_core.metrics import Event, EventKind, EventLevel, FailReason, Failure
from planner_core.models.plan_diagnostics import goal_region
from planner_core.models.registry import build_planner
from planner_core.sources import load_scene
from planner_core.world.geometry import wrap_angle
from planner_core.world.scene import EgoState

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
SCENE_ID = "intersection-0003"  # the ego approaches a red light: its lights channel matters
STEPS = 20


@pytest.fixture(scope="module")
def planners():
    return [build_planner("M2d"), build_planner("log")]


@pytest.fixture(scope="module")
def recording(planners):
    scene = load_scene(SCENE_ID)
    return record_runs(scene, planners, sim.SimConfig(num_steps=STEPS), target_config("M2d"))


def wait_for(condition, timeout_s: float) -> bool:
    """Whether `condition()` came true, polled until it does; `timeout_s` only stops a test that
    would otherwise hang, it is no claim about speed."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def listening(port: int) -> bool:
    """True when the viser page is served at `port` (a real request: a bare connect makes the
    websocket server log a failed handshake)."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5) as response:
            return response.status == 200
    except OSError:
        return False


@pytest.fixture
def app(recording, planners):
    with ExploreApp(recording, planners, ServeConfig(port=free_port())) as explorer:
        yield explorer


def slide(app: ExploreApp, index: int) -> None:
    """Move the step slider as a browser does, to the `index`-th recorded step (its log step t)."""
    app.gui.step.value = app.recording.steps[index]


def ahead_of(ego, ahead_m: float, left_m: float = 0.0) -> np.ndarray:
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    return np.array([ego.x + ahead_m * c - left_m * s, ego.y + ahead_m * s + left_m * c])


# --- the scene and the GUI, headless ---------------------------------------------------------


def test_app_builds_the_expected_nodes_and_gui_handles(app, recording):
    expected = ["/map/lane_boundaries", "/map/lane_centrelines", "/map/route", "/map/stop_lines", "/agents", "/ego",
                "/bev", "/bev/raster", "/bev/heatmap", "/bev/ground_truth", "/plan", "/log_future", "/goals/topk",
                "/goals/chosen", "/what_if", "/what_if/heatmap", "/probe/plan", "/probe/goal"]
    for name in expected:
        assert app.server.scene.get_handle_by_name(name) is not None, name
    gui = app.gui
    steps = tuple(r.t for r in recording.runs[0].records)
    assert steps == tuple(range(steps[0], steps[0] + STEPS)) and steps[0] > 0  # log steps: the loop starts at t > 0
    assert (gui.step.min, gui.step.max, gui.step.value) == (steps[0], steps[-1], steps[0])  # the slider is t
    assert gui.model is not None and list(gui.model.options) == ["M2d", "log"]  # two runs: a selector
    assert set(gui.layers) == set(Layer) and set(gui.drop_groups) == set(ChannelGroup)
    assert gui.camera.value == CameraPreset.TOP.value
    assert "light_red" in gui.drop_channel.options
    # the ground truth starts hidden, the predicted heatmap shown; the what-if panel waits for a question
    nodes = app.nodes.handles
    assert nodes["/bev/heatmap"].visible and not nodes["/bev/ground_truth"].visible and not nodes["/what_if"].visible
    assert "M2d" in gui.metrics.content and "verdict" in gui.metrics.content
    # numbers at fixed places (heatviz.formatting): no float noise such as 6.81e-16, no -0.00
    assert not re.search(r"\de[-+]\d|-0\.0+\b", gui.metrics.content), gui.metrics.content
    assert re.search(r"\| route_distance_m \| \d+\.\d\d \|", gui.metrics.content), gui.metrics.content
    assert len(gui.plot.data) == 3 + 4 and all(len(column) == STEPS + 1 for column in gui.plot.data)
    assert np.isnan(gui.plot.data[-1]).all()  # the event dots: this run has none


def test_moving_the_slider_changes_the_shown_step(app, recording):
    records = recording.runs[0].records
    ego_at_start = app.nodes.handles["/ego"].position.copy()
    slide(app, 7)
    assert app.step_index == 7 and app.record is records[7]
    shown = app.nodes.handles["/ego"].position
    expected = np.array([records[7].ego.x, records[7].ego.y]) - app.origin
    np.testing.assert_allclose(shown[:2], expected, atol=1e-6)
    assert np.hypot(*(shown[:2] - ego_at_start[:2])) > 1.0  # the ego drove on
    t = records[7].t
    assert app.step == t and app.gui.step.value == t
    assert app.gui.metrics.content.splitlines()[0] == f"**M2d** · step {t} · {t / 10:.1f} s"  # t x dt, dt = 0.1 s
    assert " of 20" not in app.gui.metrics.content and "log step" not in app.gui.metrics.content
    times, now = app.gui.plot.data[0], app.gui.plot.data[-2]
    line = np.flatnonzero(np.isfinite(now))
    np.testing.assert_allclose(times[line], t * 0.1)  # the plot's cursor sits at this step's time
    app.show_step(t + 2)
    assert app.step_index == 9 and app.gui.step.value == t + 2
    with pytest.raises(ExploreError, match=rf"step must be {records[0].t}-{records[-1].t} \(the recorded log steps\), "
                                           r"got 0"):
        app.show_step(0)
    # a layer toggle hides its node and survives the next step
    app.gui.layers[Layer.AGENTS].value = False
    slide(app, 8)
    assert not app.nodes.handles["/agents"].visible and not app.nodes.handles["/ego"].visible


def test_model_selector_shows_the_other_run(app, recording):
    slide(app, 5)
    app.gui.model.value = "log"
    assert app.run.name == "log" and app.step_index == 5
    assert app.record is recording.runs[1].records[5]
    assert not app.nodes.handles["/bev/heatmap"].visible  # the log planner has no heatmap
    assert app.probe_click(ahead_of(app.record.ego, 10.0)) is None
    assert "no goal-conditioned second stage" in app.gui.probe.content


def test_camera_presets_follow_the_ego():
    top = camera_pose(CameraPreset.TOP, (10.0, 5.0, math.pi / 2))
    assert top.position[2] > 50 and np.allclose(top.position[:2], top.look_at[:2])
    np.testing.assert_allclose(top.up, [0.0, 1.0, 0.0], atol=1e-12)  # heading up the screen
    chase = camera_pose(CameraPreset.CHASE, (10.0, 5.0, 0.0))
    assert chase.position[0] < 10.0 < chase.look_at[0] and chase.position[2] > 0
    assert camera_pose(CameraPreset.FREE, (0.0, 0.0, 0.0)) is None


def test_height_field_glb_holds_the_heights_and_colours():
    from planner_core.bev.frame import BevConfig

    bev = BevConfig(height_px=8, width_px=12)
    values = np.random.default_rng(0).random(bev.shape).astype(np.float32)
    local = bev_local_xy(bev)
    glb = height_field_glb(local, 2.0 * values, heat_rgba(values), height_field_faces(*bev.shape))
    mesh = trimesh.load(io.BytesIO(glb), file_type="glb", force="mesh", process=False)
    assert len(mesh.vertices) == 8 * 12 and len(mesh.faces) == 2 * 7 * 11
    np.testing.assert_allclose(mesh.vertices[:, 2], 2.0 * values.ravel(), atol=1e-6)
    np.testing.assert_allclose(mesh.vertices[:, :2], local.reshape(-1, 2), atol=1e-6)
    # pixel (row 0, col 0) is behind and to the left of the ego: -x, +y
    assert mesh.vertices[0, 0] < 0 < mesh.vertices[0, 1]
    corners = mesh.vertices[mesh.faces]  # (F, 3, 3)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    assert (normals[:, 2] > 0).all()  # every triangle faces up
    alpha = heat_rgba(np.array([[0.0, 0.3, 0.5, 1.0]]))[0, :, 3] / 65535
    assert alpha[0] == 0 and 0 < alpha[1] == alpha[2] < alpha[3] == pytest.approx(HEAT_OPACITY, abs=1e-4)


def glb_vertices(glb: bytes) -> tuple[np.ndarray, np.ndarray]:
    """The (N, 3) positions and (N, 4) RGBA in [0, 1] of a height field's glTF (its first two
    accessors, as height_field_glb writes them), read back from the bytes themselves."""
    (json_length,) = struct.unpack_from("<I", glb, 12)
    doc = json.loads(glb[20:20 + json_length])
    binary = glb[20 + json_length + 8:]
    views = doc["bufferViews"]
    positions = np.frombuffer(binary, np.float32, offset=views[0]["byteOffset"], count=views[0]["byteLength"] // 4)
    colours = np.frombuffer(binary, np.uint16, offset=views[1]["byteOffset"], count=views[1]["byteLength"] // 2)
    return positions.reshape(-1, 3), colours.reshape(-1, 4) / 65535


def test_heatmap_is_shown_on_its_goal_region_unless_full_is_ticked(app):
    slide(app, 5)
    record, shape = app.record, app.record.raster.shape
    region = goal_region(record.plan, record.raster, shape)
    np.testing.assert_array_equal(app.nodes.view.goal_region, region)
    assert 0 < region.sum() < 0.5 * region.size and (~region & (record.plan.heatmap > 0.1)).any()  # a band it hides
    heat = np.clip(record.plan.heatmap, 0, 1).ravel()
    positions, colours = glb_vertices(app.nodes.handles["/bev/heatmap"].glb_data)
    inside, outside = region.ravel(), ~region.ravel()
    assert (colours[outside, 3] == 0).all()  # clear ...
    np.testing.assert_allclose(positions[outside, 2], HEAT_Z, atol=1e-6)  # ... and flat outside the goal region
    np.testing.assert_allclose(positions[inside, 2], HEAT_Z + app.heat_height_m * heat[inside], atol=1e-5)
    np.testing.assert_allclose(colours[inside], heat_rgba(heat[inside][None])[0] / 65535, atol=1e-6)
    assert app.gui.legend.content.startswith(f"**predicted** on its goal region (the road in the box the argmax "
                                             f"searched): {heat[inside].min():.3f} to {heat[inside].max():.3f}")
    app.gui.full_heatmap.value = True  # what the checkbox "full heatmap" does in a browser
    positions, colours = glb_vertices(app.nodes.handles["/bev/heatmap"].glb_data)
    np.testing.assert_allclose(positions[:, 2], HEAT_Z + app.heat_height_m * heat, atol=1e-5)
    np.testing.assert_allclose(colours, heat_rgba(heat[None])[0] / 65535, atol=1e-6)
    assert (colours[outside, 3] > 0).any()
    assert app.gui.legend.content.startswith(f"**predicted** everywhere (full heatmap): {heat.min():.3f} to "
                                             f"{heat.max():.3f}")
    slide(app, 6)  # the choice stays with the next step
    positions, _ = glb_vertices(app.nodes.handles["/bev/heatmap"].glb_data)
    heat = np.clip(app.record.plan.heatmap, 0, 1).ravel()
    np.testing.assert_allclose(positions[:, 2], HEAT_Z + app.heat_height_m * heat, atol=1e-5)


def test_colour_bar_is_the_viewers_viridis_over_the_road():
    bar = colour_bar(width=300, height=18)
    assert bar.shape == (34, 300, 3)
    np.testing.assert_array_equal(bar[0, 0], ROAD_GREY)  # value 0 is clear: the road shows
    top = viridis_rgb(np.ones((1, 1)))[0, 0]
    np.testing.assert_allclose(bar[9, -1], HEAT_OPACITY * top + (1 - HEAT_OPACITY) * np.array(ROAD_GREY), atol=1)
    quarter = viridis_rgb(np.full((1, 1), 0.25))[0, 0]  # faint (HEAT_FLOOR_OPACITY) below 0.5
    np.testing.assert_allclose(bar[9, round(0.25 * 299)], 0.2 * quarter + 0.8 * np.array(ROAD_GREY), atol=2)
    assert (bar[18:] < 128).any() and (bar[18:] == 255).mean() > 0.7  # black ticks and numbers on white below


def test_step_text_is_the_log_step_and_its_time():
    assert step_text(59, 0.1) == "step 59 · 5.9 s"
    assert step_text(10, 0.1) == "step 10 · 1.0 s" and step_text(7, 0.5) == "step 7 · 3.5 s"


def events_at(recording: Recording, events: dict[int, list[str]], failure_at: int) -> Recording:
    """`recording` with its first run's records carrying made-up events at record indices
    `events` (each a list of messages) and its verdict one failure at record index `failure_at`."""
    first = recording.runs[0]
    records = list(first.records)
    for index, messages in events.items():
        t = records[index].t
        records[index] = dataclasses.replace(records[index], events=tuple(
            Event(EventKind.COLLISION if k == 0 else EventKind.OFF_ROAD, t, EventLevel.ERROR, message)
            for k, message in enumerate(messages)))
    t_fail = records[failure_at].t
    verdict = dataclasses.replace(first.verdict, passed=False, failures=(
        Failure(FailReason.RED_LIGHT, t_fail, "ran the red light"),))
    runs = (dataclasses.replace(first, records=tuple(records), verdict=verdict), *recording.runs[1:])
    return dataclasses.replace(recording, runs=runs)


@pytest.fixture
def event_app(recording, planners):
    with ExploreApp(events_at(recording, {3: ["hit agent 4"], 12: ["hit agent 7", "left the road"]}, 15),
                    planners, ServeConfig(port=free_port())) as explorer:
        yield explorer


def test_event_marks_and_adjacent_steps(recording):
    run = events_at(recording, {3: ["hit agent 4"], 12: ["hit agent 7", "left the road"]}, 15).runs[0]
    t0 = run.records[0].t
    marks = event_marks(run)
    assert [m.t for m in marks] == [t0 + 3, t0 + 12, t0 + 12, t0 + 15]
    assert marks[0].text == f"[collision] step {t0 + 3}: hit agent 4"
    assert marks[-1].text == f"[red_light] step {t0 + 15}: ran the red light (verdict)"
    assert adjacent_event(marks, t0, forward=True) == t0 + 3 and adjacent_event(marks, t0 + 3, forward=True) == t0 + 12
    assert adjacent_event(marks, t0 + 12, forward=False) == t0 + 3
    assert adjacent_event(marks, t0 + 3, forward=False) is None
    assert adjacent_event(marks, t0 + 15, forward=True) is None
    assert adjacent_event((EventMark(4, "x"),), 9, forward=False) == 4


def test_next_and_previous_event_move_the_slider_to_the_event_steps(event_app):
    app = event_app
    steps = app.recording.steps
    assert app.gui.event.content == f"M2d: events at step {steps[3]}, {steps[12]}, {steps[15]}"
    times, dots = app.gui.plot.data[0], app.gui.plot.data[-1]  # the plot marks them with dots
    np.testing.assert_allclose(times[np.isfinite(dots)], [steps[3] / 10, steps[12] / 10, steps[15] / 10])
    visited = []
    for _ in range(3):
        mark = app.jump_to_event(forward=True)
        visited.append((app.gui.step.value, app.step, mark.t))
    assert visited == [(t, t, t) for t in (steps[3], steps[12], steps[15])]
    last = f"**step {steps[15]} · {steps[15] / 10:.1f} s**"
    assert app.gui.event.content.startswith(f"{last} (3 of 3 steps with events)")
    assert "ran the red light (verdict)" in app.gui.event.content
    assert app.jump_to_event(forward=True) is None and app.step == steps[15]  # none later: it stays
    assert app.gui.event.content == f"no event of M2d after step {steps[15]} · {steps[15] / 10:.1f} s"
    app.jump_to_event(forward=False)
    assert app.gui.step.value == steps[12]
    assert f"[collision] step {steps[12]}: hit agent 7" in app.gui.event.content
    assert f"[off_road] step {steps[12]}: left the road" in app.gui.event.content  # both events of that step
    slide(app, 8)  # from anywhere: the nearest event that way
    app.jump_to_event(forward=False)
    assert app.step == steps[3] and "(1 of 3 steps with events)" in app.gui.event.content
    app.gui.model.value = "log"  # the log's run has none
    assert app.gui.event.content == "log has no events in this run"
    assert app.jump_to_event(forward=True) is None and app.step == steps[3]


def label_world_position(app: ExploreApp, name: str) -> np.ndarray:
    """Where the label node `name` (a child of an ego box) sits in display coordinates."""
    label = app.nodes.handles[name]
    parent = app.nodes.handles[name.rsplit("/", 1)[0]]
    w, _, _, z = parent.wxyz
    yaw = 2 * math.atan2(z, w)
    c, s = math.cos(yaw), math.sin(yaw)
    x, y, up = label.position
    return np.asarray(parent.position) + np.array([c * x - s * y, s * x + c * y, up])


def test_compared_egos_labels_do_not_coincide_and_the_goal_label_floats_above_the_cars(app):
    handles = app.nodes.handles
    np.testing.assert_allclose(handles["/ego"].position, handles["/compared/1"].position, atol=1e-9)  # same start
    assert handles["/ego/label"].text == "M2d" and handles["/compared/1/label"].text == "log"
    assert handles["/compared/1"].visible and not handles["/compared/0"].visible  # the shown model is the solid /ego
    apart = label_world_position(app, "/ego/label") - label_world_position(app, "/compared/1/label")
    assert np.hypot(*apart[:2]) >= 3.0 and abs(apart[2]) >= 1.0  # apart seen from above and from behind
    slide(app, 12)
    app.gui.model.value = "log"
    assert handles["/ego/label"].text == "log" and handles["/compared/0"].visible and not handles["/compared/1"].visible
    np.testing.assert_allclose(handles["/compared/0"].position[:2],
                               np.array([app.recording.runs[0].records[12].ego.x,
                                         app.recording.runs[0].records[12].ego.y]) - app.origin, atol=1e-6)
    assert np.linalg.norm(label_world_position(app, "/ego/label")
                          - label_world_position(app, "/compared/0/label")) >= 3.0
    app.gui.model.value = "M2d"
    record = app.record
    row, col = np.round(record.plan.goal_px).astype(int)
    assert handles["/goals/chosen/label"].text == f"goal {record.plan.heatmap[row, col]:.2f}"
    label_z = handles["/goals/chosen"].position[2] + handles["/goals/chosen/label"].position[2]
    assert label_z > max(AGENT_HEIGHTS_M.values()) + 0.5  # above every agent's roof


# --- probes ------------------------------------------------------------------------------


def test_click_probe_reaches_the_clicked_goal_with_the_shipped_m2d(app):
    slide(app, 10)
    record = app.record
    plan_before = record.plan.waypoints.copy()
    for ahead, left in ((12.0, 0.0), (15.0, 1.5), (9.0, -2.0)):
        goal = ahead_of(record.ego, ahead, left)
        probe = app.probe_click(goal)
        assert probe is not None, app.gui.probe.content
        assert np.hypot(*(probe.waypoints_world[-1] - goal)) < 0.5  # the second stage goes where it is told
        row, col = np.round(probe.goal_px).astype(int)
        assert probe.heatmap_value == pytest.approx(float(probe.plan.heatmap[row, col]))
        assert f"{probe.heatmap_value:.3f}" in app.gui.probe.content
        # the goal in the ego frame's metres (x ahead, y left), beside its pixel
        assert f"({ahead:.1f}, {left:.1f}) m ahead/left, pixel ({row}, {col})" in app.gui.probe.content
    assert app.nodes.handles["/probe"].visible
    np.testing.assert_array_equal(record.plan.waypoints, plan_before)
    slide(app, 11)  # a new step clears the answer
    assert not app.nodes.handles["/probe"].visible and app.last_probe is None


def test_click_outside_the_raster_is_a_message_not_a_crash(app):
    slide(app, 3)
    assert app.probe_click(ahead_of(app.record.ego, 500.0)) is None
    assert "outside the raster" in app.gui.probe.content and app.step_index == 3

    class Click:  # what viser hands the scene's click callback
        ray_origin, ray_direction = (0.0, 0.0, 10.0), (0.0, 0.3, 1.0)  # towards the sky

    app._on_scene_click(Click())
    assert "does not meet the ground" in app.gui.probe.content
    np.testing.assert_allclose(ground_point(np.array([1.0, 2.0, 10.0]), np.array([0.0, 1.0, -1.0])), [1.0, 12.0])


def test_dropping_the_lights_at_a_red_light_moves_the_goal_and_keeps_the_raster(app):
    slide(app, 10)
    record = app.record
    raster_before = record.raster.data.copy()
    assert record.raster.channel("light_red").any() and not record.raster.channel("light_yellow").any()
    app.gui.drop_groups[ChannelGroup.LIGHTS].value = True
    answer = app.last_what_if
    assert answer is not None and app.nodes.handles["/what_if"].visible
    for name in ("light_red", "light_yellow", "light_green"):
        assert not answer.raster.channel(name).any()
    outside = ~goal_region(answer.plan, answer.raster, answer.raster.shape).ravel()  # the what-if's own region
    positions, colours = glb_vertices(app.nodes.handles["/what_if/heatmap"].glb_data)
    assert outside.any() and (colours[outside, 3] == 0).all()
    np.testing.assert_allclose(positions[outside, 2], HEAT_Z, atol=1e-6)
    assert np.abs(answer.plan.heatmap - record.plan.heatmap).max() > 0.05
    assert answer.plan.goal_m[0] > record.plan.goal_m[0] + 1.0  # without the red light it aims further on
    np.testing.assert_array_equal(record.raster.data, raster_before)  # the recorded raster is untouched
    assert "light_red" in app.gui.probe.content
    goal_row, goal_col = np.round(answer.plan.goal_px).astype(int)
    assert f"m ahead/left, pixel ({goal_row}, {goal_col}); recorded (" in app.gui.probe.content
    # an empty channel changes nothing; reset hides the panel again
    app.reset_what_if()
    assert app.last_what_if is None and not app.nodes.handles["/what_if"].visible
    same = app.what_if(WhatIf(dropped=("light_yellow",)))
    np.testing.assert_array_equal(same.plan.heatmap, record.plan.heatmap)


def test_moving_the_ego_rerasterizes_from_the_moved_pose(app):
    slide(app, 4)
    record = app.record
    app.gui.lateral.value = 2.0  # 4 px to the left at 0.5 m/px
    answer = app.last_what_if
    moved = np.array([answer.ego.x - record.ego.x, answer.ego.y - record.ego.y])
    np.testing.assert_allclose(moved, 2.0 * np.array([-math.sin(record.ego.yaw), math.cos(record.ego.yaw)]))
    # the map slides 4 rows down under the moved ego (bilinear warp at the same sub-pixel phase)
    before = record.raster.channel("lane_boundaries").astype(int)
    after = answer.raster.channel("lane_boundaries").astype(int)
    assert np.abs(after[14:-10, 10:-10] - before[10:-14, 10:-10]).max() <= 2
    assert np.abs(after - before).max() > 100
    app.gui.heading.value = 10.0  # degrees, counter-clockwise; the 2 m shift stays
    turned = app.last_what_if
    assert turned.ego.yaw == pytest.approx(float(wrap_angle(record.ego.yaw + math.radians(10.0))))
    assert (turned.ego.x, turned.ego.y) == (answer.ego.x, answer.ego.y) and turned.plan.heatmap is not None
    with pytest.raises(ProbeError, match=r"lateral offset must lie in \[-5, 5\] m, got 9"):
        perturbed_ego(record.ego, 9.0, 0.0)


def test_perturbed_ego_shifts_left_and_turns_counter_clockwise_across_the_pi_seam():
    ego = EgoState(10.0, 5.0, 3.0, 7.0, np.zeros((2, 3)), np.ones(2, bool))
    moved = perturbed_ego(ego, 1.0, 0.25)  # left of a heading of 3 rad is (-sin 3, cos 3)
    assert (moved.x, moved.y) == pytest.approx((10.0 - math.sin(3.0), 5.0 + math.cos(3.0)))
    assert moved.yaw == pytest.approx(3.25 - 2.0 * math.pi)  # wrapped to (-pi, pi]
    assert perturbed_ego(ego, -1.0, -0.25).yaw == pytest.approx(2.75)  # right, clockwise
    assert moved.speed == 7.0 and moved.accel == ego.accel
    # the past moves with the ego, as at the evaluation's out-of-distribution starts
    np.testing.assert_allclose(moved.history[:, :2], ego.history[:, :2] + [moved.x - ego.x, moved.y - ego.y])
    np.testing.assert_allclose(moved.history[:, 2], 0.25)


# --- serving --------------------------------------------------------------------------------


def test_serve_config_and_ports():
    with pytest.raises(ExploreError, match="not a loopback address; pass --host 0.0.0.0 explicitly"):
        ServeConfig(host="0.0.0.0")
    assert ServeConfig(host="0.0.0.0", allow_remote=True).host == "0.0.0.0"
    port = free_port()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", port))
        busy.listen()
        assert choose_port("127.0.0.1", port, 3) != port
        with pytest.raises(ExploreError, match=f"ports {port}-{port} on 127.0.0.1 are all in use; pass a free one"):
            choose_port("127.0.0.1", port, 1)


def test_cli_refuses_busy_ports_before_replaying(capsys, monkeypatch):
    def replay_begins(*args):
        raise AssertionError("the planners were built or the scene loaded before the ports were checked")

    monkeypatch.setattr(heatviz.cli, "_build_planners", replay_begins)  # what a replay does first
    monkeypatch.setattr(heatviz.cli, "_load_scene", replay_begins)
    port = free_port()
    sockets = []
    try:
        for p in range(port, port + 10):
            sock = socket.socket()
            sock.bind(("127.0.0.1", p))
            sockets.append(sock)
        assert main(["explore", SCENE_ID, "--port", str(port)]) == 2
    except OSError:
        pytest.fail("could not occupy ten consecutive test ports")
    finally:
        for sock in sockets:
            sock.close()
    err = capsys.readouterr().err.strip().splitlines()
    expected = (f"heatviz explore: error: ports {port}-{port + 9} on 127.0.0.1 are all in use; "
                "pass a free one with --port (1-65535)")
    assert err == [expected]


def test_cli_warns_for_another_host(capsys):
    assert main(["explore", "nosuchfamily-0001", "--host", "0.0.0.0", "--port", str(free_port())]) == 2
    err = capsys.readouterr().err
    assert "heatviz explore: warning: serving on 0.0.0.0: anyone who can reach this machine can open the scene" in err
    assert "heatviz explore: error:" in err  # then the bad scene id


def test_app_close_leaves_nothing_listening(recording, planners):
    app = ExploreApp(recording, planners, ServeConfig(port=free_port())).build()
    port = app.port
    assert listening(port)
    app.set_playing(True)
    assert wait_for(lambda: app.step_index > 0, 60.0), "playing did not advance the step slider"
    app.close()
    assert not listening(port)


@pytest.mark.parametrize("command", [["explore", "--port"], ["replay", "--no-save", "--viser", "--viser-port"]])
def test_cli_explore_serves_until_interrupted_then_stops_listening(command, sessions):
    port = free_port()
    process = sessions.popen([sys.executable, "-m", "heatviz.cli", command[0], "follow-0003", "--steps", "3",
                              *command[1:], str(port), "--no-progress"], cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = process.stdout.readline()
            lines.append(line)
            if line.startswith("serving follow-0003"):
                break
        assert lines[-1] == f"serving follow-0003 (M2d, 3 steps) at http://127.0.0.1:{port} (Ctrl-C to stop)\n", lines
        assert listening(port)
        process.send_signal(signal.SIGINT)
        out, _ = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0, out
    assert "stopped the viser server" in out
    assert not listening(port)


# --- a real browser -------------------------------------------------------------------------


def screenshot(browser, path: Path, tries: int = 3) -> None:
    """Save a screenshot; a software renderer on a busy machine may miss chromedriver's 10 s
    deadline for one frame, so a timed-out capture is tried again."""
    from selenium.common.exceptions import TimeoutException

    for attempt in range(tries):
        try:
            browser.save_screenshot(str(path))
            return
        except TimeoutException:
            if attempt == tries - 1:
                raise


def test_headless_chromium_loads_the_page_scrubs_jumps_to_an_event_and_renders(event_app, tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    chromium, driver_path = shutil.which("chromium") or "/usr/bin/chromium", shutil.which("chromedriver")
    assert Path(chromium).exists() and driver_path, "install Debian's chromium and chromium-driver"
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1000,750",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"):
        options.add_argument(flag)
    browser = webdriver.Chrome(service=Service(driver_path), options=options)
    app = event_app
    try:
        browser.get(app.url)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (browser.find_elements(By.TAG_NAME, "canvas")
                                                   and browser.find_elements(By.CSS_SELECTOR, "[role=slider]")):
            time.sleep(0.2)
        assert browser.find_elements(By.TAG_NAME, "canvas"), "no 3D canvas"
        assert f"heatviz · {SCENE_ID}" in browser.page_source  # the GUI panel's label
        slider = browser.find_elements(By.CSS_SELECTOR, "[role=slider]")[0]  # Playback's step slider first
        ActionChains(browser).click_and_hold(slider).move_by_offset(40, 0).release().perform()  # drag it right
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and (app.step_index == 0
                                               or slider.get_attribute("aria-valuenow") != str(app.step)):
            time.sleep(0.1)
        assert app.step_index > 0, "dragging the slider in the browser did not change the shown step"
        assert slider.get_attribute("aria-valuenow") == str(app.step)  # the slider reads the log step t
        expected = adjacent_event(app.events, app.step, forward=True)
        assert expected is not None, f"the drag went past the last event (step {app.step})"
        browser.find_element(By.XPATH, "//button[contains(., 'next event')]").click()
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and slider.get_attribute("aria-valuenow") != str(expected):
            time.sleep(0.1)
        assert app.step == expected and slider.get_attribute("aria-valuenow") == str(expected)
        assert f"step {expected} · {expected / 10:.1f} s" in browser.page_source  # the event label says where
        shot = tmp_path / "viser_explore.png"
        screenshot(browser, shot)  # the first capture waits for the software renderer to catch up
        time.sleep(2.5)  # textures and meshes decode asynchronously in the page
        screenshot(browser, shot)
        legend = browser.find_element(By.XPATH, "//*[contains(text(), 'on its goal region')]")
        browser.execute_script("arguments[0].scrollIntoView({block: 'center'});", legend)
        time.sleep(0.5)
        legend_shot = tmp_path / "viser_masked_heatmap_legend.png"
        screenshot(browser, legend_shot)
        plot_title = browser.find_element(By.XPATH, "//*[contains(text(), 'dots: events')]")
        browser.execute_script("arguments[0].scrollIntoView({block: 'start'});", plot_title)
        time.sleep(0.5)
        plot_shot = tmp_path / "viser_plot_events.png"
        screenshot(browser, plot_shot)
        label = browser.find_element(By.XPATH, "//label[normalize-space()='full heatmap']")
        browser.execute_script("arguments[0].click();", browser.find_element(By.ID, label.get_attribute("for")))
        assert wait_for(lambda: app.nodes.full_heatmap, 15.0), "ticking 'full heatmap' in the browser did nothing"
        assert wait_for(lambda: "everywhere (full heatmap)" in browser.page_source, 15.0)
        time.sleep(2.5)
        full_shot = tmp_path / "viser_full_heatmap.png"
        screenshot(browser, full_shot)
    finally:
        browser.quit()
    panel = cv2.imread(str(legend_shot))[:, :, ::-1]  # RGB
    panel = panel[:, panel.shape[1] * 2 // 3:]  # the GUI panel, right of the 3D view
    hot_end = np.round(HEAT_OPACITY * viridis_rgb(np.ones((1, 1)))[0, 0] + (1 - HEAT_OPACITY) * np.array(ROAD_GREY))
    assert (np.abs(panel.astype(int) - hot_end).sum(-1) <= 12).sum() > 20, "no colour bar's yellow end in the panel"
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[0] > 400
    scene_part = image[:, : image.shape[1] * 2 // 3]  # left of the GUI panel
    colours, counts = np.unique(scene_part.reshape(-1, 3), axis=0, return_counts=True)
    assert len(colours) > 200 and counts.max() / counts.sum() < 0.8, "the 3D view looks blank"
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy(shot, ARTIFACTS / shot.name)
    shutil.copy(legend_shot, ARTIFACTS / legend_shot.name)
    shutil.copy(full_shot, ARTIFACTS / full_shot.name)
    plot = cv2.imread(str(plot_shot))[:, :, ::-1]
    plot = plot[:, plot.shape[1] * 2 // 3:]
    assert (np.abs(plot.astype(int) - (214, 39, 40)).sum(-1) <= 30).sum() > 30, "no event dots on the plot"
    shutil.copy(plot_shot, ARTIFACTS / plot_shot.name)


# --- real driving logs ----------------------------------------------------------------------


@pytest.mark.parametrize("relative", ["lyft/single_scene.zarr", "av2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76",
                                      "av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"])
def test_real_logs_explore_like_built_in_scenes(relative):
    from real_data import real_data

    path = real_data(relative)
    scene_id = f"lyft:{path}" if relative.startswith("lyft") else f"av2:{path}"
    planners = [build_planner("M2d"), build_planner("log")]
    recording = record_runs(load_scene(scene_id), planners, sim.SimConfig(num_steps=6), target_config("M2d"))
    with ExploreApp(recording, planners, ServeConfig(port=free_port())) as app:
        app.show(5)
        assert app.record.t == recording.runs[0].records[5].t
        app.show(2, "log")
        assert app.run.name == "log" and app.step_index == 2


@pytest.mark.parametrize("save", ["--no-save", "--save"])
def test_replay_viser_serves_the_loop_it_replayed_without_running_it_again(tmp_path, monkeypatch, save):
    """`heatviz replay --viser` drives each planner once: the viser scene gets the records of the
    replay itself, whether it was saved to a file or not."""
    import heatviz.viser_app as viser_app
    from heatviz import cli
    from planner_core.simulation import loop

    runs = []
    real_run = loop.run

    def counted(scene, planner, *args, **kwargs):
        runs.append(planner.name)
        return real_run(scene, planner, *args, **kwargs)

    served = []

    class FakeApp:
        url = "http://127.0.0.1:0"

        def serve_forever(self):
            raise KeyboardInterrupt

        def close(self):
            pass

    monkeypatch.setattr(loop, "run", counted)
    monkeypatch.setattr(viser_app, "explore", lambda recording, planners, serve: served.append(recording) or FakeApp())
    flags = ["--no-save"] if save == "--no-save" else ["--save", str(tmp_path / "r.rrd")]
    assert cli.main(["replay", "follow-0001", "--models", "log", "expert", "--steps", "6", "--viser", "--viewer",
                     "none", "--no-progress", *flags]) == 0
    assert runs == ["log", "expert"]
    (recording,) = served
    assert [run.name for run in recording.runs] == ["log", "expert"]
    assert recording.steps == tuple(range(10, 16)) and all(len(run.diagnostics) == 6 for run in recording.runs)


def test_explore_runs_one_planner_under_two_ego_models():
    from handmade import DriftingStop, straight_scene

    recording = record_runs(straight_scene(), [DriftingStop("arc"), DriftingStop("heading")],
                            sim.SimConfig(num_steps=60),
                            drives={"heading": sim.PlannerDrive(ego_model=sim.EgoModel.TRACKER_HEADING)})
    end = {run.name: run.records[-1].ego.speed for run in recording.runs}
    assert end["heading"] == 0.0 and end["arc"] > 0.5


def test_explore_from_a_perturbed_start_drives_from_that_start(monkeypatch):
    # `explore --perturbed` hands the evaluation's perturbed scene and start to the replay: the
    # first recorded step is the shifted ego, not the log's
    from planner_core.simulation.perturb import PerturbConfig, perturb
    from planner_core.sources import load_scene

    handed = {}
    monkeypatch.setattr(heatviz.cli, "_serve_viser", lambda recording, planners, serve: handed.setdefault("r", recording) and 0)
    assert main(["explore", "lanechange-9000", "--models", "log", "--steps", "4", "--perturbed", "--no-progress"]) == 0
    first = handed["r"].runs[0].records[0].ego
    case = perturb(load_scene("lanechange-9000"), 10, 10, PerturbConfig(), 0)
    assert (first.x, first.y, first.yaw) == pytest.approx((case.start.x, case.start.y, case.start.yaw))
    logged = load_scene("lanechange-9000").ego
    assert math.hypot(first.x - logged.x[10], first.y - logged.y[10]) > 1.0
