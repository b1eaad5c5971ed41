"""Ctrl-C (SIGINT) and SIGTERM during `heatviz eval` and `heatviz train`, sent to the real
command: eval keeps the scenes it finished and `--resume` completes the run with the results of
an uninterrupted one; train writes a loadable checkpoint of its last step, marked interrupted.
(The replay's interrupts are tested in test_replay_recording.py.)"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from progress_bars import read_until_done

from planner_core import evaluation as E
from planner_core.evaluation import backends
from planner_core.training.checkpoint import load_checkpoint, read_info

HEATVIZ = Path(sys.executable).parent / "heatviz"
# Enough scenes that the run is still going after the second has finished: the interrupt test
# signals then, and under a loaded CI machine five scenes (about 1 s of work left) could finish first.
SCENES = ("follow-0001", "nudge-0002", "lanechange-0003", "intersection-0004", "slowlead-0005",
          "follow-0006", "nudge-0007", "lanechange-0008", "intersection-0009", "slowlead-0010")
STEPS = "30"


def heatviz(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(HEATVIZ), *args], check=False, capture_output=True, text=True, timeout=600)


def eval_args(out: Path) -> list[str]:
    return ["eval", "--models", "log", "expert", "--scenes", *SCENES, "--workers", "1", "--steps", STEPS,
            "--no-ood", "--out", str(out), "--no-progress"]


def wait_for(condition, timeout_s: float = 120.0, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def results_without_times(out: Path) -> list[dict]:
    with open(out / "results.csv") as f:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]


def report_without_times(out: Path) -> str:
    """report.md with its wall-time figures (which differ between any two runs) blanked."""
    text = (out / "report.md").read_text()
    text = re.sub(r"Total wall time [\d.]+ s", "Total wall time _ s", text)
    return re.sub(r"^(\| \w+ \| )[\d.]+( \| \d+ \|)$", r"\1_\2", text, flags=re.MULTILINE)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("whole") / "eval"
    proc = heatviz(*eval_args(out))
    assert proc.returncode == 0, proc.stderr
    return out


def test_an_interrupted_eval_keeps_its_scenes_and_resume_gives_the_uninterrupted_report(uninterrupted, tmp_path):
    out = tmp_path / "eval"
    jobs = out / E.JOBS_DIR
    proc = subprocess.Popen([str(HEATVIZ), *eval_args(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        wait_for(lambda: len(list((jobs / "expert").glob("*.json"))) >= 2 or proc.poll() is not None,
                 what="two finished scenes")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    kept = sorted(p.stem for p in (jobs / "expert").glob("*.json"))  # each scene runs log, then expert
    assert 2 <= len(kept) < len(SCENES), kept  # stopped mid-run, with what was done kept
    assert set(kept) <= {p.stem for p in (jobs / "log").glob("*.json")}
    print(f"\neval interrupted: {len(kept)} of {len(SCENES)} scenes kept")
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"heatviz eval: interrupted after {len(kept)} of {len(SCENES)} scenes") and "--resume" in line
    assert not (out / "report.md").exists() and not list(out.rglob("*.partial"))
    for stem in kept:  # each kept scene's results are whole, for every model
        for model in ("log", "expert"):
            data = json.loads((jobs / model / f"{stem}.json").read_text())
            assert {item["row"]["model"] for item in data["items"]} == {model} and data["settings"]["model"] == model
            assert json.loads((out / "scenes" / model / "nominal" / f"{stem}.json").read_text())["scene_id"] == stem
    stamps = {str(p): p.stat().st_mtime_ns for p in jobs.rglob("*.json")}

    resumed = heatviz(*eval_args(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert {str(p): p.stat().st_mtime_ns for p in jobs.rglob("*.json") if str(p) in stamps} == stamps  # not re-run
    assert len(list(jobs.rglob("*.json"))) == 2 * len(SCENES)
    assert results_without_times(out) == results_without_times(uninterrupted)
    assert report_without_times(out) == report_without_times(uninterrupted)
    for path in sorted((uninterrupted / "scenes").rglob("*.json")):
        assert json.loads((out / path.relative_to(uninterrupted)).read_text()) == json.loads(path.read_text())


def test_resume_reruns_scenes_done_under_other_settings(uninterrupted, tmp_path, capsys):
    out = tmp_path / "eval"
    config = E.EvalConfig(models=("log",), out_dir=out, scene_ids=SCENES[:2], num_steps=20, ood=False, progress=False)
    E.run_evaluation(config)
    jobs = out / E.JOBS_DIR / "log"
    first = {p.name: p.stat().st_mtime_ns for p in jobs.glob("*.json")}
    (jobs / f"{SCENES[1]}.json").write_text('{"settings": ')  # a damaged job file is run again
    E.run_evaluation(dataclasses.replace(config, resume=True, num_steps=25))  # other steps: both run again
    again = {p.name: p.stat().st_mtime_ns for p in jobs.glob("*.json")}
    assert all(again[name] != stamp for name, stamp in first.items())
    assert {r["steps"] for r in results_without_times(out)} == {"25"}
    assert E.main(["--models", "log", "--scenes", SCENES[0], "--resume"]) == 2
    assert "--resume needs the --out folder" in capsys.readouterr().err


def test_resume_with_an_added_model_runs_only_that_model(tmp_path, monkeypatch):
    """A finished folder given one more model: the new model runs on every scene, the results
    already there are kept as they are, and the report holds both models."""
    out = tmp_path / "eval"
    config = E.EvalConfig(models=("log",), out_dir=out, scene_ids=SCENES[:2], num_steps=15, ood=False, progress=False)
    E.run_evaluation(config)
    kept = {p.name: p.stat().st_mtime_ns for p in (out / E.JOBS_DIR / "log").glob("*.json")}
    ran: list[tuple[str, tuple[str, ...]]] = []
    real_evaluate_job = E.evaluate_job

    def recording(job):
        ran.append((job.scene_id, job.models))
        return real_evaluate_job(job)

    monkeypatch.setattr(backends, "evaluate_job", recording)
    E.run_evaluation(dataclasses.replace(config, models=("log", "expert"), resume=True))
    assert ran == [(SCENES[0], ("expert",)), (SCENES[1], ("expert",))]
    assert {p.name: p.stat().st_mtime_ns for p in (out / E.JOBS_DIR / "log").glob("*.json")} == kept
    rows = results_without_times(out)
    assert sorted((r["scene_id"], r["model"]) for r in rows) == sorted((s, m) for s in SCENES[:2] for m in ("log", "expert"))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_training_writes_a_loadable_checkpoint_marked_interrupted(tmp_path, sig):
    out = tmp_path / "M2d.safetensors"  # never planner_core/weights/
    proc = subprocess.Popen([str(HEATVIZ), "train", "M2d", "--train-scenes", "2", "--val-scenes", "1", "--epochs", "50",
                             "--width", "4", "--no-cache", "--workers", "1", "--step-stride", "40", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))  # a 2-core machine shared with others
    try:
        seen = read_until_done(proc, 3, total=50)
        proc.send_signal(sig)
        _, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = seen + rest.decode(errors="replace")
    assert proc.returncode == 130, err
    kept = tmp_path / "M2d.interrupted.safetensors"  # beside a finished checkpoint, never over it
    info = read_info(kept)
    assert info.training.interrupted and 3 <= info.training.steps < 50
    print(f"\ntrain interrupted: checkpoint of step {info.training.steps} of 50 kept")
    assert info.validation is None  # no open-loop figures for a cut run
    line = err.strip().splitlines()[-1]
    assert line == (f"heatviz train: interrupted after {info.training.steps} of 50 steps; wrote {kept} "
                    f"(its sidecar says interrupted, {info.training.steps} steps)")
    network, loaded = load_checkpoint(kept, "M2d")
    assert loaded == info and network.config.encoder.width == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["M2d.interrupted.json", "M2d.interrupted.safetensors"]
    assert not out.exists()  # no .tmp left behind, nothing under the finished name


SIGTERM_PROBE = """
import os, signal, sys, time
from planner_core.runtime.interrupts import EXIT_INTERRUPTED, sigterm_raises_keyboard_interrupt, stop_signals_deferred, \
    stop_signals_ignored
sigterm_raises_keyboard_interrupt()
try:
    with stop_signals_deferred():  # held until the optimiser step is done
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)
        print("step done", flush=True)
except KeyboardInterrupt:
    print("then stopped", flush=True)
with stop_signals_ignored():  # ignored while the last files are written
    os.kill(os.getpid(), signal.SIGTERM)
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.2)
print("saved", flush=True)
try:
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(5)
except KeyboardInterrupt:
    sys.exit(EXIT_INTERRUPTED)
"""


def test_sigterm_stops_train_and_eval_as_ctrl_c_does_except_while_saving():
    """The handler `heatviz train` and `heatviz eval` install (SIGINT is Python's own), a signal
    held until an optimiser step is done, and signals ignored while a checkpoint is written."""
    done = subprocess.run([sys.executable, "-c", SIGTERM_PROBE], check=False, capture_output=True, text=True,
                          timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 130 and done.stdout == "step done\nthen stopped\nsaved\n", done.stderr


def test_results_serve_a_later_run_over_more_suites(tmp_path, monkeypatch):
    """A scene's results do not depend on the suites it is counted in: a collision-1000 run's
    scenes are not run again by a run over paper-50 and collision-1000, and take its suites."""
    out = tmp_path / "eval"
    config = E.EvalConfig(models=("log",), out_dir=out, suites=("collision-1000",), scene_ids=SCENES[:2], num_steps=15,
                          ood=False, progress=False)
    E.run_evaluation(config)
    assert {r["suites"] for r in results_without_times(out)} == {"collision-1000"}
    ran = []
    monkeypatch.setattr(backends, "evaluate_job", lambda job: ran.append(job) or [])
    E.run_evaluation(dataclasses.replace(config, suites=("paper-50", "collision-1000"), resume=True))
    assert ran == []
    assert {r["suites"] for r in results_without_times(out)} == {"paper-50+collision-1000"}
