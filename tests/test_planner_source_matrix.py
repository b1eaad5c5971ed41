"""Every planner id on one scene of every source (issue 16, item 3): a replay either records and
prints its verdict, or refuses in one line on stderr with exit 1 or 2 and leaves no file; never
a traceback, never a Rerun warning."""

from __future__ import annotations

import gc
import os
import subprocess
import sys
from pathlib import Path

import pytest
from real_data import real_data

from heatviz import cli
from heatviz.replay import record_to_file
from planner_core.models.registry import PLANNERS
from planner_core.sources import load_scene

LYFT = "lyft/single_scene.zarr"
SENSOR = "av2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SCENARIO = "av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SOURCES = {"built-in": None, "lyft": f"lyft:{LYFT}#0", "av2 sensor": f"av2:{SENSOR}",
           "av2 forecasting": f"av2:{SCENARIO}"}
STEPS = "3"


def scene_id_of(source: str) -> str:
    """The source's scene id, real logs resolved under the shared data folder."""
    if SOURCES[source] is None:
        return "follow-0003"
    prefix, relative = SOURCES[source].split(":", 1)
    path, _, index = relative.partition("#")
    return f"{prefix}:{real_data(path)}" + (f"#{index}" if index else "")


def assert_recorded_or_refused_in_one_line(code: int, out: str, err: str, planner: str, rrd: Path) -> None:
    lines = err.strip().splitlines()
    assert "Traceback" not in err and "WARN" not in err, err
    if code == 0:
        assert all(line.startswith("note: ") for line in lines), lines  # what the log lacks, nothing else
        assert any(line.startswith(f"{planner}: PASS ") or line.startswith(f"{planner}: FAIL ")
                   for line in out.splitlines()), out
        assert rrd.is_file()
    else:
        assert code in (1, 2) and len(lines) == 1 and lines[0].startswith("heatviz replay: error: "), (code, lines)
        assert not rrd.exists()
    assert not rrd.with_name(rrd.name + ".partial").exists()


@pytest.mark.parametrize("source", list(SOURCES))
def test_every_planner_records_or_refuses_in_one_line(source, tmp_path, monkeypatch, capfd):
    scene_id = scene_id_of(source)
    monkeypatch.chdir(tmp_path)
    outcomes = {}
    for planner in PLANNERS:
        rrd = tmp_path / f"{planner}.rrd"
        code = cli.main(["replay", scene_id, "--planner", planner, "--steps", STEPS, "--save", str(rrd),
                         "--viewer", "none", "--no-progress"])
        gc.collect()  # a recording stream left with unread data warns as it is dropped
        out, err = capfd.readouterr()
        assert_recorded_or_refused_in_one_line(code, out, err, planner, rrd)
        outcomes[planner] = code
    # every planner drives every source, except the expert on a Lyft store (no lane map): its
    # refusal, not a crash
    refusals = {"expert": 2} if source == "lyft" else {}
    assert outcomes == {planner: refusals.get(planner, 0) for planner in PLANNERS}


def test_the_expert_on_a_log_without_a_map_refuses_in_one_line(tmp_path):
    """The issue's command, as a user types it (saving, where Rerun warned of dropped data at
    exit): the refusal names what is missing and the planners that drive the scene, and nothing
    else reaches stderr."""
    heatviz = Path(sys.executable).parent / "heatviz"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "RUST_LOG")}
    proc = subprocess.run([str(heatviz), "replay", scene_id_of("lyft"), "--planner", "expert", "--viewer", "none",
                           "--save", str(tmp_path / "expert.rrd")], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1, proc.stderr
    assert "the expert needs a lane map, and this scene has none; planners that drive it: log, M0," in proc.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [["replay", "{lyft}", "--compare", "log", "expert", "--save", "{tmp}/both.rrd"],
                                  ["explore", "{lyft}", "--models", "M2d", "expert", "--port", "{port}"]],
                         ids=["compare", "explore"])
def test_a_refusal_among_several_planners_stops_before_any_step(argv, tmp_path, capsys):
    from heatviz.viser_app import choose_port

    values = {"lyft": scene_id_of("lyft"), "tmp": tmp_path, "port": choose_port("127.0.0.1", 8600, 50)}
    code = cli.main([a.format(**values) for a in argv] + ["--steps", STEPS, "--no-progress"])
    out, err = capsys.readouterr()
    assert code == 2 and err.count("\n") == 1 and "the expert needs a lane map" in err, err
    assert out == "" and list(tmp_path.iterdir()) == []


class RefusesInReset:
    name = "refuses"

    def reset(self, scene):
        raise RuntimeError("this planner refuses every scene")

    def plan(self, obs):  # pragma: no cover - never reached
        raise AssertionError


def test_a_replay_that_fails_leaves_no_file_and_no_rerun_warning(tmp_path, capfd):
    scene = load_scene("follow-0003")
    path = tmp_path / "r.rrd"
    with pytest.raises(RuntimeError, match="refuses every scene"):
        record_to_file(scene, [RefusesInReset()], path, progress=False)
    gc.collect()
    assert "Dropping data" not in capfd.readouterr().err
    assert list(tmp_path.iterdir()) == []
