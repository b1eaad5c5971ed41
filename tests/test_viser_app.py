"""The viser explorer: its scene and GUI built headless, scrubbing, the what-if probes with the
shipped M2d, serving and stopping (nothing left listening), and a real headless browser."""

from __future__ import annotations

import io
import math
import re
import shutil
import signal
import socket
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
from heatviz.viser_app import ExploreApp, ExploreError, ServeConfig, choose_port, record_runs
from heatviz.viser_probes import ChannelGroup, ProbeError, WhatIf, ground_point, perturbed_ego
from heatviz.viser_scene import (
    HEAT_OPACITY,
    CameraPreset,
    Layer,
    bev_local_xy,
    camera_pose,
    heat_rgba,
    height_field_faces,
    height_field_glb,
)
from planner_core import sim
from planner_core.geometry import wrap_angle
from planner_core.models.registry import build_planner
from planner_core.scene import EgoState
from planner_core.sources import load_scene
from planner_core.targets import target_config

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
    assert (gui.step.min, gui.step.max, gui.step.value) == (0, STEPS - 1, 0)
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
    assert len(gui.plot.data) == 2 + 4 and all(len(column) == STEPS + 1 for column in gui.plot.data)


def test_moving_the_slider_changes_the_shown_step(app, recording):
    records = recording.runs[0].records
    ego_at_start = app.nodes.handles["/ego"].position.copy()
    app.gui.step.value = 7
    assert app.step_index == 7 and app.record is records[7]
    shown = app.nodes.handles["/ego"].position
    expected = np.array([records[7].ego.x, records[7].ego.y]) - app.origin
    np.testing.assert_allclose(shown[:2], expected, atol=1e-6)
    assert np.hypot(*(shown[:2] - ego_at_start[:2])) > 1.0  # the ego drove on
    assert "step 8 of 20" in app.gui.metrics.content
    times, now = app.gui.plot.data[0], app.gui.plot.data[-1]
    line = np.flatnonzero(np.isfinite(now))
    np.testing.assert_allclose(times[line], records[7].sim_time_s)  # the plot's cursor sits at this step
    # a layer toggle hides its node and survives the next step
    app.gui.layers[Layer.AGENTS].value = False
    app.gui.step.value = 8
    assert not app.nodes.handles["/agents"].visible and not app.nodes.handles["/ego"].visible


def test_model_selector_shows_the_other_run(app, recording):
    app.gui.step.value = 5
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
    from planner_core.bev import BevConfig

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


# --- probes ------------------------------------------------------------------------------


def test_click_probe_reaches_the_clicked_goal_with_the_shipped_m2d(app):
    app.gui.step.value = 10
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
    app.gui.step.value = 11  # a new step clears the answer
    assert not app.nodes.handles["/probe"].visible and app.last_probe is None


def test_click_outside_the_raster_is_a_message_not_a_crash(app):
    app.gui.step.value = 3
    assert app.probe_click(ahead_of(app.record.ego, 500.0)) is None
    assert "outside the raster" in app.gui.probe.content and app.step_index == 3

    class Click:  # what viser hands the scene's click callback
        ray_origin, ray_direction = (0.0, 0.0, 10.0), (0.0, 0.3, 1.0)  # towards the sky

    app._on_scene_click(Click())
    assert "does not meet the ground" in app.gui.probe.content
    np.testing.assert_allclose(ground_point(np.array([1.0, 2.0, 10.0]), np.array([0.0, 1.0, -1.0])), [1.0, 12.0])


def test_dropping_the_lights_at_a_red_light_moves_the_goal_and_keeps_the_raster(app):
    app.gui.step.value = 10
    record = app.record
    raster_before = record.raster.data.copy()
    assert record.raster.channel("light_red").any() and not record.raster.channel("light_yellow").any()
    app.gui.drop_groups[ChannelGroup.LIGHTS].value = True
    answer = app.last_what_if
    assert answer is not None and app.nodes.handles["/what_if"].visible
    for name in ("light_red", "light_yellow", "light_green"):
        assert not answer.raster.channel(name).any()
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
    app.gui.step.value = 4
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
    assert moved.speed == 7.0 and moved.history is ego.history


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


def test_headless_chromium_loads_the_page_scrubs_and_renders(app, tmp_path):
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
                                               or slider.get_attribute("aria-valuenow") != str(app.step_index)):
            time.sleep(0.1)
        assert app.step_index > 0, "dragging the slider in the browser did not change the shown step"
        assert slider.get_attribute("aria-valuenow") == str(app.step_index)
        shot = tmp_path / "viser_explore.png"
        browser.save_screenshot(str(shot))  # the first capture waits for the software renderer to catch up
        time.sleep(2.5)  # textures and meshes decode asynchronously in the page
        browser.save_screenshot(str(shot))
    finally:
        browser.quit()
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[0] > 400
    scene_part = image[:, : image.shape[1] * 2 // 3]  # left of the GUI panel
    colours, counts = np.unique(scene_part.reshape(-1, 3), axis=0, return_counts=True)
    assert len(colours) > 200 and counts.max() / counts.sum() < 0.8, "the 3D view looks blank"
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy(shot, ARTIFACTS / shot.name)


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
