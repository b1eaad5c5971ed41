"""End-to-end runs of the `heatviz` console script, as a user runs it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.rrd_query import read_contents, static_rows_of

BIN = Path(sys.executable).parent
HEATVIZ = BIN / "heatviz"
RERUN = BIN / "rerun"  # the console script; fine for one-shot commands


def heatviz(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    assert HEATVIZ.exists(), f"console script not installed at {HEATVIZ}: pip install -e '.[dev]'"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.run([str(HEATVIZ), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def replay_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("replay")


@pytest.fixture(scope="module")
def log_recording(replay_dir) -> Path:
    out = replay_dir / "follow.rrd"
    proc = heatviz("replay", "follow-0001", "--planner", "log", "--steps", "30", "--save", str(out),
                   "--no-progress", cwd=replay_dir)
    assert proc.returncode == 0, proc.stderr
    # headless: says how to open the file, with a display and without one
    assert f"open it with: rerun {out} (needs a display)\nor in a browser: heatviz view {out} --viewer web\n" in proc.stdout
    assert "PASS follow-0001" in proc.stdout  # the verdict
    return out


def test_replay_recording_verifies(log_recording):
    proc = subprocess.run([str(RERUN), "rrd", "verify", str(log_recording)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert not Path(str(log_recording) + ".partial").exists()


def test_replay_recording_entities_and_timelines(log_recording):
    from planner_core.bev.raster import RasterConfig, channel_names

    contents = read_contents(log_recording)
    assert {"step", "time"} <= contents.timelines
    for name in channel_names(RasterConfig()):
        assert f"/log/bev/channels/{name}" in contents.entities
    for entity in ("/log/bev/raster", "/log/bev/log_future", "/world/agents", "/world/log/ego",
                   "/world/map/lane_centrelines", "/world/map/drivable_area", "/log/events"):
        assert entity in contents.entities
    for part in ("heatmap", "positive", "negative", "road_mask", "loss_weight", "patch", "goal", "sigma_px"):
        assert f"/log/gt/{part}" in contents.entities
        named = part == "sigma_px"  # a plotted series: one static row names it
        assert contents.rows_per_entity[f"/log/gt/{part}"] == 30 + named
    assert "/world/map/lane_centrelines" in contents.static_entities
    assert "/world/agents" not in contents.static_entities
    assert contents.rows_per_entity["/log/bev/raster"] == 30
    assert contents.rows_per_entity["/world/agents"] == 30


def test_a_native_viewer_without_a_display_is_an_error_that_names_the_web_viewer(log_recording, tmp_path):
    proc = heatviz("view", str(log_recording), "--viewer", "native", cwd=tmp_path)  # no DISPLAY: it dies at once
    assert proc.returncode == 1 and "opened" not in proc.stdout, proc.stdout
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("heatviz view: error: the Rerun viewer exited with code 1 (")
    assert line.endswith(f"open it in a browser: heatviz view {log_recording} --viewer web")
    proc = heatviz("replay", "follow-0001", "--planner", "log", "--steps", "3", "--no-save", "--viewer", "native",
                   "--channels", "none", "--no-progress", cwd=tmp_path)
    assert proc.returncode == 1
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("heatviz replay: error: the Rerun viewer exited with code 1 (")
    assert "replay with --viewer web" in line


def test_default_save_goes_to_recordings_folder(tmp_path):
    proc = heatviz("replay", "slowlead-0002", "--steps", "5", "--channels", "composite", "--no-progress",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    saved = list((tmp_path / "recordings").glob("slowlead-0002-M2d-*.rrd"))
    assert len(saved) == 1
    contents = read_contents(saved[0])
    assert "/M2d/bev/raster" in contents.entities and "/M2d/bev/heatmap" in contents.entities  # the default planner
    assert not any(e.startswith("/M2d/bev/channels/") for e in contents.entities)


def test_expert_replay_runs(tmp_path):
    out = tmp_path / "expert.rrd"
    proc = heatviz("replay", "nudge-0003", "--planner", "expert", "--steps", "20", "--save", str(out),
                   "--channels", "none", "--targets", "none", "--no-progress", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    contents = read_contents(out)
    assert "/world/expert/ego" in contents.entities and "/world/expert/plan" in contents.entities
    assert not any(e.startswith("/expert/gt/") or e.startswith("/expert/bev/channels") for e in contents.entities)


def test_inspect_writes_png_and_rejects_frames_without_future(tmp_path):
    import cv2

    out = tmp_path / "fig.png"
    proc = heatviz("inspect", "intersection-0003", "--frame", "90", "--out", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 500 and image.shape[1] > 1500
    bad = heatviz("inspect", "intersection-0003", "--frame", "175", "--out", str(tmp_path / "bad.png"), cwd=tmp_path)
    assert bad.returncode == 2 and "valid steps are 0..160" in bad.stderr
    assert not (tmp_path / "bad.png").exists()


def test_list_names_families_and_suites(tmp_path):
    proc = heatviz("list", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    for word in ("follow", "lanechange", "intersection", "nudge", "slowlead", "paper-50", "collision-1000",
                 "lane_following", "flexibility"):
        assert word in proc.stdout
    suite = heatviz("list", "--suite", "paper-50", cwd=tmp_path)
    assert suite.returncode == 0 and len(suite.stdout.split()) == 50


@pytest.mark.parametrize("scene_id, expected", [
    ("bogus-0001", "'bogus-0001'"),
    ("follow-12", "'follow-12'"),
    ("follow", "'follow'"),
    ("nope:thing", "unknown source prefix 'nope'"),
])
def test_bad_scene_ids_exit_2_with_one_line(tmp_path, scene_id, expected):
    proc = heatviz("replay", scene_id, "--no-save", cwd=tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0]
    if ":" not in scene_id:
        assert "heatviz list" in lines[0] and "follow" in lines[0]
        assert "paper-50" not in lines[0]  # a suite is no valid scene id (test_messages.py)
    assert not (tmp_path / "recordings").exists() or not any((tmp_path / "recordings").iterdir())


@pytest.mark.parametrize("args, expected", [
    (["--steps", "0"], "expected a positive whole number"),
    (["--steps", "-3"], "expected a positive whole number"),
    (["--steps", "100000"], "steps must be in 1..151"),
    (["--planner", "M9"], "unknown planner 'M9'"),
    (["--save", "/proc/heatviz-test.rrd"], "not writable"),
    (["--save", "/nonexistent-dir/x.rrd"], "does not exist"),
    (["--save", "out.txt"], "must end in .rrd"),
])
def test_bad_flags_exit_2_and_leave_nothing(tmp_path, args, expected):
    proc = heatviz("replay", "follow-0001", *args, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert expected in proc.stderr
    assert list(tmp_path.iterdir()) == [] or list(tmp_path.rglob("*.rrd*")) == []


def test_web_viewer_serves_on_loopback_and_stops_on_ctrl_c(tmp_path, sessions):
    import signal
    import socket
    import time
    import urllib.request

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = sessions.popen([str(HEATVIZ), "replay", "follow-0002", "--steps", "5", "--viewer", "web",
                           "--web-port", str(port), "--no-progress", "--save", str(tmp_path / "w.rrd")],
                          cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = ""
        deadline = time.monotonic() + 120
        while "serving the Rerun web viewer" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
        assert f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in line
        status = None
        while status is None and time.monotonic() < deadline:
            try:
                status = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2).status
            except OSError:
                time.sleep(0.3)
        assert status == 200
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    assert proc.returncode == 0
    with socket.socket() as sock:  # nothing listens after the command exits
        assert sock.connect_ex(("127.0.0.1", port)) != 0


def test_web_viewer_port_in_use_is_a_clear_error(tmp_path):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = heatviz("replay", "follow-0002", "--steps", "3", "--viewer", "web", "--web-port", str(port),
                       "--no-progress", "--save", str(tmp_path / "w.rrd"), cwd=tmp_path)
    assert proc.returncode == 2 and f"port {port} on 127.0.0.1 is in use" in proc.stderr
    assert not (tmp_path / "w.rrd").exists()  # refused before replaying


def test_train_command_passes_through_help_and_rejects_unknown_models(tmp_path):
    helped = heatviz("train", "--help", cwd=tmp_path)
    assert helped.returncode == 0 and "--train-scenes" in helped.stdout and "M2d" in helped.stdout
    bad = heatviz("train", "M9", cwd=tmp_path)
    assert bad.returncode == 2 and "M2d" in bad.stderr


def test_eval_command_writes_report_and_rejects_unknown_models(tmp_path):
    out = tmp_path / "ev"
    proc = heatviz("eval", "--models", "log", "--scenes", "follow-0000", "--no-ood", "--workers", "1",
                   "--steps", "30", "--out", str(out), "--no-progress", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert {"report.md", "results.csv", "config.json", "scenes"} <= {p.name for p in out.iterdir()}
    assert "Table II" in (out / "report.md").read_text()
    bad = heatviz("eval", "--models", "M9", "--scenes", "follow-0000", cwd=tmp_path)
    assert bad.returncode == 2 and "unknown model 'M9'" in bad.stderr


def test_sink_tolerates_a_faulty_plan_and_logs_its_event(tmp_path):
    import numpy as np

    from heatviz.replay import record_to_file
    from heatviz.rerun_sink import verdict_line
    from planner_core import simulation as sim
    from planner_core.models.base import PlanOutput
    from planner_core.models.log import LogPlanner
    from planner_core.sources import load_scene

    class NanFromStep15(LogPlanner):
        name = "nan"

        def plan(self, obs):
            plan = super().plan(obs)
            return plan if obs.t < 15 else PlanOutput(waypoints=np.full((20, 3), np.nan))

    scene = load_scene("follow-0001")
    path = tmp_path / "nan.rrd"
    stats = record_to_file(scene, [NanFromStep15()], path, sim.SimConfig(num_steps=12), progress=False)
    verdict = stats.verdicts["nan"]
    assert not verdict.passed and "planner_fault" in verdict_line(verdict) and "step 15" in verdict_line(verdict)
    contents = read_contents(path)
    assert contents.rows_per_entity["/nan/events"] >= 3  # start, the fault, the verdict
    assert "/nan/metrics/score" in contents.entities
    assert contents.rows_per_entity["/nan/bev/raster"] == 12


def test_replay_without_saving_runs_and_prints_the_verdict(tmp_path):
    proc = heatviz("replay", "nudge-0003", "--steps", "20", "--no-save", "--viewer", "none", "--no-progress",
                   cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "nothing saved" in proc.stdout and "PASS nudge-0003" in proc.stdout
    assert list(tmp_path.iterdir()) == []


def test_missing_or_damaged_checkpoint_is_one_line_exit_1(tmp_path, monkeypatch, capsys):
    from heatviz import cli
    from planner_core.models import registry

    monkeypatch.setattr(registry, "WEIGHTS_DIR", tmp_path)
    assert cli.main(["replay", "follow-0001", "--planner", "M2d", "--no-save", "--viewer", "none"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "M2d.safetensors: not found" in err[0] and "heatviz train M2d" in err[0]
    (tmp_path / "M0.safetensors").write_bytes(b"not a checkpoint")
    assert cli.main(["replay", "follow-0001", "--planner", "M0", "--no-save", "--viewer", "none"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checkpoint" in err[0] and "/M0." in err[0]


def test_reactive_replay_logs_the_planners_own_agents(tmp_path):
    out = tmp_path / "reactive.rrd"
    proc = heatviz("replay", "follow-0003", "--planner", "log", "--agents", "reactive", "--steps", "10", "--channels", "none",
                   "--targets", "none", "--save", str(out), "--no-progress", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    contents = read_contents(out)
    assert contents.rows_per_entity["/world/log/agents"] == 10 and "/world/agents" not in contents.entities


def test_heatmap_planner_diagnostics_are_logged(tmp_path):
    import numpy as np

    from heatviz.replay import record_to_file
    from planner_core import simulation as sim
    from planner_core.bev.targets import target_config
    from planner_core.models.base import PlanOutput
    from planner_core.models.log import LogPlanner
    from planner_core.sources import load_scene

    class BlobPlanner(LogPlanner):
        name = "blob"

        def plan(self, obs):
            rows, cols = np.mgrid[:128, :128]
            heatmap = np.exp(-((rows - 64) ** 2 + (cols - 70) ** 2) / 8.0).astype(np.float32)
            log = super().plan(obs)
            return PlanOutput(waypoints=log.waypoints, heatmap=heatmap, goal_px=np.array([64.0, 70.0]),
                              goal_m=np.array([19.0, 0.0]), topk_goals_px=np.array([[64.0, 70.0], [40.0, 90.0]]),
                              topk_scores=np.array([1.0, 0.4]), inference_s=0.002)

    path = tmp_path / "blob.rrd"
    record_to_file(load_scene("follow-0001"), [BlobPlanner()], path, sim.SimConfig(num_steps=5), progress=False,
                   target_config=target_config("M2d"))
    contents = read_contents(path)
    for name in ("heatmap_max", "heatmap_entropy_nats", "heatmap_modes", "heatmap_at_logged_goal", "goal_error_m",
                 "target_loss", "mass_off_road", "mass_on_agents", "last_waypoint_to_goal_m", "inference_ms"):
        assert contents.rows_per_entity[f"/blob/metrics/{name}"] == 5 + 1, name  # and the static row naming it
    for entity in ("/blob/bev/heatmap", "/blob/bev/heatmap/goal", "/blob/bev/heatmap/modes"):
        assert contents.rows_per_entity[entity] == 5, entity
    # the band and the difference are logged as levels: one static row holds each one's colour
    # table, then one row a step
    for entity in ("/blob/bev/heatmap_band", "/blob/gt/difference"):
        assert contents.rows_per_entity[entity] == 5 + 1, entity
        assert len(static_rows_of(path, entity, "AnnotationContext:context")) == 1, entity


def test_compare_puts_each_planner_in_its_own_subtree(tmp_path):
    out = tmp_path / "compare.rrd"
    proc = heatviz("replay", "nudge-0003", "--compare", "log", "expert", "--steps", "8", "--channels", "composite",
                   "--save", str(out), "--no-progress", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "log: PASS nudge-0003" in proc.stdout and "expert: PASS nudge-0003" in proc.stdout
    contents = read_contents(out)
    for planner in ("log", "expert"):
        for entity in (f"/{planner}/bev/raster", f"/{planner}/gt/heatmap", f"/world/{planner}/ego",
                       f"/{planner}/events"):
            assert contents.rows_per_entity[entity] >= 8 or entity.endswith("events"), entity
    assert contents.rows_per_entity["/world/agents"] == 8  # the log-replayed world is logged once per frame
    twice = heatviz("replay", "nudge-0003", "--compare", "log", "log", "--no-save", cwd=tmp_path)
    assert twice.returncode == 2 and "names a planner twice" in twice.stderr


# --- issue 20: failures one command away (view --at), remote web viewing (--grpc-port, --host) ---

@pytest.fixture(scope="module")
def crash_recording(tmp_path_factory) -> Path:
    """A log replay into a stopped car: one at-fault collision, at step 46 (steps 10-54)."""
    from heatviz.replay import record_to_file
    from planner_core.models.registry import build_planner
    from planner_core.simulation.config import SimConfig
    from tests.handmade import straight_scene

    path = tmp_path_factory.mktemp("crash") / "crash.rrd"
    stats = record_to_file(straight_scene(agents=[(50.0, 0.0, 0.0, 0.0)]), [build_planner("log")], path,
                           SimConfig(num_steps=45), progress=False)
    assert [f.t for f in stats.verdicts["log"].failures] == [46]
    return path


def run_main(capsys, *argv: str) -> tuple[int, str, str]:
    from heatviz.cli import main

    code = main([*argv])
    out, err = capsys.readouterr()
    return code, out, err


def busy_port():
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    return sock


@pytest.fixture
def served(monkeypatch):
    """Stands in for the Rerun web viewer process: records its command line and the blueprint
    file it was given (read while it exists), and returns as after Ctrl-C."""
    import heatviz.cli as cli

    seen: dict = {}

    def fake_run(command):
        seen["command"] = command
        blueprints = [Path(a) for a in command if a.endswith(".rbl")]
        seen["blueprint"] = blueprint_time_panel(blueprints[0]) if blueprints else None
        return None

    monkeypatch.setattr(cli, "_run_until_interrupted", fake_run)
    return seen


def blueprint_time_panel(path: Path) -> dict:
    """The time panel components of the (last) blueprint in an .rbl or .rrd file."""
    import rerun.chunk as rrc

    reader = rrc.RrdReader(path)
    panel = {}
    for chunk in reader.stream(store=reader.blueprints()[-1]):
        if str(chunk.entity_path) == "/time_panel":
            batch = chunk.to_record_batch()
            panel |= {n.split(":")[1]: batch.column(n).to_pylist()[-1][0] for n in batch.schema.names
                      if n.startswith("TimePanelBlueprint:")}
    return panel


def test_replay_prints_the_command_that_opens_each_failure_at_its_step(tmp_path, monkeypatch, capsys):
    import heatviz.cli as cli
    from tests.handmade import straight_scene

    monkeypatch.setattr(cli, "_load_scene", lambda *args: straight_scene(agents=[(50.0, 0.0, 0.0, 0.0)]))
    out_path = tmp_path / "crash.rrd"
    code, out, err = run_main(capsys, "replay", "handmade-straight", "--models", "log", "--steps", "45", "--save",
                              str(out_path), "--viewer", "none", "--no-progress")
    assert code == 0, err
    assert f"  at_fault_collision at step 46: open it: heatviz view {out_path} --at 46\n" in out
    # and the recording itself opens there: its time panel selects step 46 on the step timeline
    panel = blueprint_time_panel(out_path)
    assert panel["timeline"] == "step" and panel["time_selection"] == {"min": 46, "max": 47}
    assert f"heatviz view {out_path} --at 46 --viewer web" in out


def test_one_planner_under_two_ego_models_side_by_side(tmp_path, monkeypatch, capsys):
    import heatviz.cli as cli
    from tests.handmade import straight_scene
    from tests.rrd_query import read_contents

    monkeypatch.setattr(cli, "_load_scene", lambda *args: straight_scene())
    out_path = tmp_path / "pair.rrd"
    code, out, err = run_main(capsys, "replay", "handmade-straight", "--models", "log", "log:tracker-heading",
                              "--steps", "5", "--save", str(out_path), "--viewer", "none", "--no-progress")
    assert code == 0, err
    assert "log: PASS handmade-straight" in out and "log-tracker-heading: PASS handmade-straight" in out
    entities = read_contents(out_path).entities
    assert any(e.startswith("/log/") for e in entities) and any(e.startswith("/log-tracker-heading/") for e in entities)


def test_a_replay_recording_names_the_ego_model_it_drove_with(tmp_path, monkeypatch, capsys):
    import heatviz.cli as cli
    from tests.handmade import straight_scene
    from tests.rrd_query import rows_of

    monkeypatch.setattr(cli, "_load_scene", lambda *args: straight_scene())
    out_path = tmp_path / "heading.rrd"
    code, _, err = run_main(capsys, "replay", "handmade-straight", "--models", "log", "--steps", "5", "--save",
                            str(out_path), "--viewer", "none", "--no-progress", "--ego-model", "tracker-heading")
    assert code == 0, err
    ((_, (flags,)),) = rows_of(out_path, "/__properties/heatviz", "flags")
    assert " --ego-model tracker-heading " in f" {flags} "
    assert " --models log " in f" {flags} " and "--perturbed" not in flags  # from the logged start


def test_the_failure_marker_is_logged_at_the_failure_step(crash_recording):
    from tests.rrd_query import rows_of

    entity = "/log/events/failures"
    assert rows_of(crash_recording, entity, "Scalars:scalars") == [(46, [0.0])]
    assert rows_of(crash_recording, entity, "TextLog:level") == [(46, ["ERROR"])]
    ((step, (text,)),) = rows_of(crash_recording, entity, "TextLog:text")
    assert step == 46 and text.startswith("at_fault_collision at step 46 (4.6 s): ")
    ((static, colours),) = rows_of(crash_recording, entity, "SeriesPoints:colors")
    assert static == -1 and colours[0] >> 24 == 230  # red, 0xRRGGBBAA


def test_view_at_a_step_sends_a_blueprint_there_and_the_cursor_with_it(crash_recording, served, capsys):
    code, out, err = run_main(capsys, "view", str(crash_recording), "--at", "30", "--viewer", "web",
                              "--web-port", "9391", "--grpc-port", "9392")
    assert code == 0, err
    command = served["command"]
    assert command[command.index("--port") + 1] == "9392" and command[command.index("--web-viewer-port") + 1] == "9391"
    assert command[-2] == str(crash_recording) and command[-1].endswith(".rbl")
    assert served["blueprint"]["timeline"] == "step"
    assert served["blueprint"]["time_selection"] == {"min": 30, "max": 31}
    assert "http://127.0.0.1:9391/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9392%2Fproxy (Ctrl-C to stop)" in out
    assert "ssh -L 9391:127.0.0.1:9391 -L 9392:127.0.0.1:9392 " in out
    assert not Path(command[-1]).exists()  # the blueprint file was temporary


def test_view_without_at_opens_a_failing_recording_with_its_own_blueprint(crash_recording, served, capsys):
    code, out, err = run_main(capsys, "view", str(crash_recording), "--viewer", "web", "--web-port", "9393",
                              "--grpc-port", "9394")
    assert code == 0, err
    assert served["command"][-1] == str(crash_recording)  # no second blueprint: its own holds step 46
    assert blueprint_time_panel(crash_recording)["time_selection"] == {"min": 46, "max": 47}


@pytest.mark.parametrize("step", ["5", "55", "999"])
def test_view_at_a_step_outside_the_recording_is_one_line_naming_the_range(crash_recording, capsys, step):
    code, out, err = run_main(capsys, "view", str(crash_recording), "--at", step, "--viewer", "none")
    assert code == 2 and out == ""
    assert err == f"heatviz view: error: --at {step} is outside the recording's steps 10-54\n"


def test_a_busy_grpc_port_is_one_line_before_anything_runs(crash_recording, tmp_path, capsys):
    with busy_port() as sock:
        port = sock.getsockname()[1]
        code, out, err = run_main(capsys, "view", str(crash_recording), "--viewer", "web", "--grpc-port", str(port),
                                  "--web-port", "9395")
        assert code == 2
        assert err == (f"heatviz view: error: port {port} on 127.0.0.1 is in use; pass a free one with --grpc-port "
                       "(1-65535)\n")
        code, out, err = run_main(capsys, "replay", "follow-0002", "--steps", "3", "--viewer", "web", "--grpc-port",
                                  str(port), "--no-progress", "--save", str(tmp_path / "w.rrd"))
        assert code == 2 and "--grpc-port" in err and err.count("\n") == 1
        assert not (tmp_path / "w.rrd").exists()  # refused before replaying
    code, out, err = run_main(capsys, "view", str(crash_recording), "--viewer", "web", "--grpc-port", "9396",
                              "--web-port", "9396")
    assert code == 2 and "give two different ports" in err


def test_web_viewer_off_loopback_warns_and_binds_there(crash_recording, served, capsys):
    code, out, err = run_main(capsys, "view", str(crash_recording), "--viewer", "web", "--host", "0.0.0.0",
                              "--web-port", "9397", "--grpc-port", "9398")
    assert code == 0
    assert err == ("heatviz view: warning: serving on 0.0.0.0: anyone who can reach this machine can open the "
                   "recording\n")
    command = served["command"]
    assert command[command.index("--bind") + 1] == "0.0.0.0"


def test_the_tunnel_line_forwards_both_ports():
    from heatviz.cli import WebServe

    line = WebServe(web_port=9090, grpc_port=9876).tunnel_line()
    assert "ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 " in line
    assert WebServe().grpc_port == 9876  # a fixed default, so the same tunnel keeps working


def test_the_recording_keeps_its_failures_in_its_layout(crash_recording):
    from heatviz.blueprint import PlannerKind, read_layout

    recorded = read_layout(crash_recording)
    assert recorded.layout.failure_steps == {"log": (46,)} and recorded.layout.first_failure == 46
    assert recorded.layout.kinds == {"log": PlannerKind.PLAN} and recorded.steps == (10, 54)


def test_replay_compares_a_checkpoint_file_with_the_shipped_model_it_is_named_by_its_stem(tmp_path, capsys):
    import shutil

    from rrd_query import rows_of

    from heatviz import cli
    from planner_core.models.registry import shipped_weights

    candidate = tmp_path / "M3-candidate.safetensors"
    for suffix in (".safetensors", ".json"):
        shutil.copy(shipped_weights("M3").with_suffix(suffix), candidate.with_suffix(suffix))
    out = tmp_path / "both.rrd"
    assert cli.main(["replay", "nudge-0003", "--models", "M3", str(candidate), "--steps", "4", "--save", str(out),
                     "--viewer", "none", "--no-progress"]) == 0
    (planners,) = rows_of(out, "/__properties/heatviz", "planners")
    assert planners[1] == ["M3", "M3-candidate"]
    (checkpoints,) = rows_of(out, "/__properties/heatviz", "checkpoints")
    assert checkpoints[1][0] == checkpoints[1][1] and checkpoints[1][1].startswith("M3 sha256:")  # the same weights
    capsys.readouterr()
    renamed = tmp_path / "other" / "M3.safetensors"
    renamed.parent.mkdir()
    shutil.copy(candidate, renamed)
    shutil.copy(candidate.with_suffix(".json"), renamed.with_suffix(".json"))
    for argv, code, message in (
            ([str(renamed)], 2, "--models names two planners M3: a checkpoint file is named by its stem"),
            ([str(tmp_path / "none.safetensors")], 1, "none.safetensors: weights file not found"),
            ([str(tmp_path / "M3 new.safetensors")], 2, "name the checkpoint file with letters, digits")):
        assert cli.main(["replay", "nudge-0003", "--models", "M3", *argv, "--no-save", "--viewer", "none"]) == code
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err


def test_the_report_replays_an_out_of_distribution_failure_from_its_perturbed_start(tmp_path, capsys):
    # eval, then the report's command for its OOD row: the replay starts where the evaluation's
    # perturbed start did and fails the same way at the same step (off the route, M3 under the
    # shared tracker, a fresh scene in no suite)
    import csv
    import shlex

    out = tmp_path / "run"
    code, _, err = run_main(capsys, "eval", "--scenes", "lanechange-9012", "--models", "M3", "--steps", "40",
                            "--workers", "1", "--no-progress", "--out", str(out))
    assert code == 0, err
    (ood,) = [r for r in csv.DictReader(open(out / "results.csv")) if r["variant"] == "ood"]
    assert ood["passed"] == "False" and ood["fail_reasons"].split(";")[0] == "off_route"
    (command,) = [line.split("`")[1] for line in (out / "report.md").read_text().splitlines()
                  if "| ood |" in line and "heatviz replay" in line]
    argv = shlex.split(command)
    assert argv[:2] == ["heatviz", "replay"] and argv[-2:] == ["--perturbed", "0"]
    code, text, err = run_main(capsys, *argv[1:], "--no-save", "--viewer", "none", "--no-progress")
    assert code == 0, err
    assert "M3: FAIL lanechange-9012, score" in text and f"off_route at step {ood['first_fail_step']} " in text
    assert "perturbed start (seed 0): the ego" in err
    # from the logged start the same replay drives another run
    code, text, _ = run_main(capsys, *argv[1:-2], "--no-save", "--viewer", "none", "--no-progress")
    assert code == 0 and f"off_route at step {ood['first_fail_step']} " not in text


def test_a_perturbed_replay_names_its_seed_in_the_recording_and_refuses_a_filtered_start(tmp_path, capsys):
    from tests.rrd_query import rows_of

    out_path = tmp_path / "ood.rrd"
    code, _, err = run_main(capsys, "replay", "lanechange-9000", "--models", "log", "--steps", "5", "--perturbed",
                            "--save", str(out_path), "--viewer", "none", "--no-progress")
    assert code == 0, err
    ((_, (flags,)),) = rows_of(out_path, "/__properties/heatviz", "flags")
    assert " --perturbed 0 " in f" {flags} "
    # follow-9007's perturbed start (seed 0) puts two agents on top of each other: the evaluation
    # filters it out, and so does the replay, before anything is written
    filtered = tmp_path / "filtered.rrd"
    code, _, err = run_main(capsys, "replay", "follow-9007", "--models", "log", "--perturbed", "--save", str(filtered),
                            "--viewer", "none", "--no-progress")
    lines = err.strip().splitlines()
    assert code == 1 and not filtered.exists()
    assert lines[-1] == ("heatviz replay: error: the perturbed start of follow-9007 with seed 0 is one the evaluation "
                         "filters out (agents_overlap); try another seed, e.g. --perturbed 1")


def test_one_network_under_two_tracker_lookaheads_side_by_side(tmp_path, capsys):
    from tests.rrd_query import read_contents, rows_of

    out_path = tmp_path / "lookahead.rrd"
    code, out, err = run_main(capsys, "replay", "intersection-9310", "--models", "M2d", "M2d:lookahead_s=1.0",
                              "--steps", "30", "--save", str(out_path), "--viewer", "none", "--no-progress")
    assert code == 0, err
    assert "M2d: PASS intersection-9310" in out and "M2d-lookahead_s-1: PASS intersection-9310" in out
    contents = read_contents(out_path)
    assert {e.split("/")[1] for e in contents.entities} >= {"M2d", "M2d-lookahead_s-1"}
    ((_, (flags,)),) = rows_of(out_path, "/__properties/heatviz", "flags")
    assert " --models M2d M2d:lookahead_s=1.0 " in f" {flags} "  # as typed, so that it replays


def test_a_planner_drive_replaces_only_what_it_names():
    from planner_core import simulation as sim
    from planner_core.simulation.tracker import TrackerLimits

    base = sim.SimConfig(num_steps=7, ego_model=sim.EgoModel.TRACKER)
    far = sim.PlannerDrive(tracker=TrackerLimits(lookahead_s=1.0)).applied_to(base)
    assert (far.tracker.lookahead_s, far.ego_model, far.num_steps) == (1.0, sim.EgoModel.TRACKER, 7)
    heading = sim.PlannerDrive(ego_model=sim.EgoModel.TRACKER_HEADING).applied_to(base)
    assert heading.tracker == base.tracker and heading.ego_model is sim.EgoModel.TRACKER_HEADING
    assert sim.PlannerDrive().applied_to(base) == base
