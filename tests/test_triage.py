"""Triage of an evaluation: `heatviz eval --record`, report.md's failure table, `heatviz triage`.

A tiny run: two hand-made scenes with a car stopped in the ego's lane (30 m and 50 m ahead),
`log` (which drives through it) and `expert` (which stops behind it), 40 steps, no OOD. By hand
(checked against sim.run_scene): log collides at step 26 and at step 46 (score 0), the expert
passes the 50 m scene and fails the 30 m one for insufficient progress at its last step, 49
(score 0.70): three failures, one pass.
"""

from __future__ import annotations

import contextlib
import io
import re
import shutil

import numpy as np
import pytest
from handmade import straight_scene
from rrd_query import read_contents

from heatviz import triage as T
from heatviz.cli import check_recording, main
from planner_core import evaluation as E

SCENES = {"handmade-block30": 30.0, "handmade-block50": 50.0}
FAILURES = {("handmade-block30", "log"): ("at_fault_collision", 26), ("handmade-block50", "log"): ("at_fault_collision", 46),
            ("handmade-block30", "expert"): ("insufficient_progress", 49)}
EVAL_ARGS = ["--models", "log", "expert", "--scenes", *SCENES, "--steps", "40", "--no-ood", "--workers", "1",
             "--no-progress"]


@pytest.fixture(scope="module")
def blocked_scenes():
    """load_scene knows the two hand-made ids (evaluate and triage load scenes through it)."""
    import planner_core.sources as sources

    real = sources.load_scene
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sources, "load_scene", lambda scene_id, *args, **kwargs: straight_scene(
            agents=[(SCENES[scene_id], 0.0, 0.0, 0.0)]).replace(id=scene_id) if scene_id in SCENES
            else real(scene_id, *args, **kwargs))
        yield


PRINTED: dict[str, str] = {}  # what `heatviz eval --record failed` printed: stdout, stderr


@pytest.fixture(scope="module")
def recorded(blocked_scenes, tmp_path_factory):
    """`heatviz eval ... --record failed`."""
    out = tmp_path_factory.mktemp("triage") / "run"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        assert main(["eval", *EVAL_ARGS, "--out", str(out), "--record", "failed"]) == 0
    PRINTED.update(stdout=stdout.getvalue(), stderr=stderr.getvalue())
    return out


@pytest.fixture(scope="module")
def unrecorded(blocked_scenes, recorded, tmp_path_factory):
    """The same run without recordings (a copy of its results, the recordings left out)."""
    out = tmp_path_factory.mktemp("triage") / "plain"
    shutil.copytree(recorded, out, ignore=shutil.ignore_patterns(E.RECORDINGS_DIR, T.TRIAGE_PAGE, T.TRIAGE_PICTURES_DIR))
    E.refresh_failure_table(out)
    return out


def test_record_failed_writes_exactly_the_failed_runs_as_readable_recordings(recorded):
    names = sorted(p.name for p in (recorded / E.RECORDINGS_DIR).iterdir())
    assert names == ["handmade-block30-expert.rrd", "handmade-block30-log.rrd", "handmade-block50-log.rrd"]
    for name in names:
        path = recorded / E.RECORDINGS_DIR / name
        check_recording(path)  # complete, readable
        planner = name.removesuffix(".rrd").rsplit("-", 1)[1]
        contents = read_contents(path)
        assert f"/{planner}/bev/raster" in contents.entities and "step" in contents.timelines
        assert f"/{'expert' if planner == 'log' else 'log'}/bev/raster" not in contents.entities


def test_eval_says_what_it_recorded_and_where(recorded):
    folder = recorded / E.RECORDINGS_DIR
    lines = PRINTED["stderr"].splitlines()
    written = [line for line in lines if line.startswith("recorded handmade")]
    assert [line.split(", ")[0] for line in written] == [
        "recorded handmade-block30 · expert: 40 steps", "recorded handmade-block30 · log: 40 steps",
        "recorded handmade-block50 · log: 40 steps"]  # scene by scene, each scene loaded once
    assert written[1].endswith(f" MB, {folder / 'handmade-block30-log.rrd'}")
    assert lines[-1] == f"recorded 3 failed runs (nominal) into {folder}; `heatviz triage {recorded}` lists them"
    assert PRINTED["stdout"].strip().splitlines()[-1] == (
        f"results in {recorded} (report.md with wall times and failures, results.csv, scenes/, failures.png, "
        f"{E.RECORDINGS_DIR}/ and {T.TRIAGE_PAGE})")


def test_the_report_has_a_failure_table_that_opens_each_recording_at_its_step(recorded):
    report = (recorded / "report.md").read_text()
    table = report.split(f"{E.FAILED_SCENES_HEADING}\n")[1]
    rows = [line for line in table.splitlines() if line.startswith("| handmade")]
    expected = []
    for (scene, planner), (reason, step) in sorted(FAILURES.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        score = "0.70" if planner == "expert" else "0.00"
        rrd = recorded / E.RECORDINGS_DIR / f"{scene}-{planner}.rrd"
        expected.append(f"| {scene} | {planner} | nominal | {reason} | {step} | {score} | "
                        f"`heatviz view {rrd} --at {step}` |")
    assert rows == expected
    assert "| scene | planner | variant | first failure | step | score | open it |" in table
    assert report.index("## Table I") < report.index(E.FAILED_SCENES_HEADING)  # the rest of the report is kept


def test_without_recordings_the_table_replays_each_run_as_the_evaluation_drove_it(unrecorded):
    rows = T.triage_rows(unrecorded)
    assert [r.command for r in rows] == [
        "heatviz replay handmade-block30 --models log --steps 40",
        "heatviz replay handmade-block50 --models log --steps 40",
        "heatviz replay handmade-block30 --models expert --steps 40"]
    assert all(r.recording is None for r in rows)
    assert "`heatviz replay handmade-block30 --models expert --steps 40` |" in (unrecorded / "report.md").read_text()


def test_triage_prints_the_table_sorted_and_filtered(recorded, capsys):
    assert main(["triage", str(recorded)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["#", "scene", "planner", "variant", "first", "failure", "step", "score", "open", "it"]
    assert [line.split()[:7] for line in lines[1:4]] == [
        ["1", "handmade-block30", "log", "nominal", "at_fault_collision", "26", "0.00"],
        ["2", "handmade-block50", "log", "nominal", "at_fault_collision", "46", "0.00"],
        ["3", "handmade-block30", "expert", "nominal", "insufficient_progress", "49", "0.70"]]
    assert lines[1].endswith(f"heatviz view {recorded / E.RECORDINGS_DIR / 'handmade-block30-log.rrd'} --at 26")
    assert lines[4] == f"3 failures in {recorded}; --open N opens row N at its step"

    def table(*flags):
        return [(r.failure.scene_id, r.failure.model) for r in T.triage_rows(recorded, T.TriageFilter(*flags))]

    assert table((), (), (), T.SortKey.SCENE) == [("handmade-block30", "expert"), ("handmade-block30", "log"),
                                                  ("handmade-block50", "log")]
    assert table((), (), (), T.SortKey.SCORE) == [("handmade-block30", "log"), ("handmade-block50", "log"),
                                                  ("handmade-block30", "expert")]
    assert table(("expert",)) == [("handmade-block30", "expert")]
    assert table((), ("at_fault_collision",)) == [("handmade-block30", "log"), ("handmade-block50", "log")]
    assert table((), (), ("ood",)) == []
    assert main(["triage", str(recorded), "--planner", "log", "--sort", "scene", "--reason", "at_fault_collision"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[1] for line in lines[1:-1]] == ["handmade-block30", "handmade-block50"]


def test_open_runs_the_rows_view_command_at_its_step(recorded, capsys):
    rrd = recorded / E.RECORDINGS_DIR / "handmade-block50-log.rrd"
    assert main(["triage", str(recorded), "--open", "2", "--print-only"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"row 2: handmade-block50 · log · at_fault_collision at step 46: heatviz view {rrd} --at 46"]
    rows = T.triage_rows(recorded)
    assert T.open_argv(rows[1], "web") == ["view", str(rrd), "--at", "46", "--viewer", "web"]
    assert main(["triage", str(recorded), "--open", "2", "--viewer", "none"]) == 0  # runs heatviz view: no viewer
    out = capsys.readouterr().out
    assert out.startswith(f"row 2: handmade-block50 · log · at_fault_collision at step 46: heatviz view {rrd} --at 46 "
                          "--viewer none\n")
    assert str(rrd) in out.splitlines()[1]  # what heatviz view printed: how to open the file


def test_triage_record_writes_the_recordings_of_a_run_made_without_them(unrecorded, capsys):
    assert main(["triage", str(unrecorded), "--record", "failed", "--no-progress", "--open", "3", "--print-only"]) == 0
    captured = capsys.readouterr()
    rrd = unrecorded / E.RECORDINGS_DIR / "handmade-block30-expert.rrd"
    assert captured.out.splitlines() == [
        f"row 3: handmade-block30 · expert · insufficient_progress at step 49: heatviz view {rrd} --at 49"]
    assert captured.err.splitlines()[-1] == (f"recorded 3 failed runs (nominal) into {unrecorded / E.RECORDINGS_DIR}; "
                                             f"`heatviz triage {unrecorded}` lists them")
    assert "warning" not in captured.err  # each replay's verdict is the evaluation's
    assert f"`heatviz view {rrd} --at 49` |" in (unrecorded / "report.md").read_text()


def test_which_runs_each_record_mode_writes():
    def row(scene, model, passed, variant="nominal", reasons="", evaluated=True):
        return E.Row(scene_id=scene, suites="", category="", model=model, variant=variant, evaluated=evaluated,
                     filtered_reason="", passed=passed, fail_reasons=reasons, first_fail_step=-1 if passed else 20,
                     collisions=0, at_fault_collisions=0, rear_collisions=0, red_lights=0, planner_faults=0,
                     progress_ratio=0.0, min_ttc_s=0.0, comfortable=True, score=1.0, steps=10, wall_s=0.1)

    rows = [row("a", "log", True), row("b", "log", False, reasons="off_road"),
            row("b", "log", False, variant="ood", reasons="off_road"),  # a perturbed start: not replayable
            row("c", "expert", False, reasons=E.PLANNER_CANNOT_DRIVE),  # no run to record
            row("d", "log", False, variant="ood", evaluated=False)]
    names = lambda mode: [(r.scene_id, r.variant) for r in T.rows_to_record(rows, mode)]
    assert names(T.RecordMode.FAILED) == [("b", "nominal")]
    assert names(T.RecordMode.ALL) == [("a", "nominal"), ("b", "nominal")]
    assert names(T.RecordMode.NONE) == []


def test_bad_run_folders_filters_and_rows_are_one_line_errors(recorded, tmp_path, capsys):
    def error(*argv):
        assert main(["triage", *argv]) == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1, err
        return err[0]

    missing = tmp_path / "nope"
    assert error(str(missing)) == (f"heatviz triage: error: run folder {str(missing)!r} does not exist; give the --out "
                                   "folder of a heatviz eval run")
    assert error(str(tmp_path)) == (f"heatviz triage: error: {str(tmp_path)!r} holds no evaluation (no config.json); "
                                    f"run heatviz eval --out {tmp_path} first")
    assert error(str(recorded), "--open", "4") == "heatviz triage: error: --open 4: the table has 3 rows (valid: 1..3)"
    assert error(str(recorded), "--planner", "M2d") == ("heatviz triage: error: no planner 'M2d' in this run; "
                                                        "planners: log, expert")
    assert error(str(recorded), "--reason", "at_fault_colision") == (
        "heatviz triage: error: no reason 'at_fault_colision' in this run; failure reasons in this run: "
        "at_fault_collision, insufficient_progress; did you mean 'at_fault_collision'?")
    assert error(str(recorded), "--variant", "ood", "--open", "1") == (
        "heatviz triage: error: --open 1: the table has 0 rows (valid: none: no failure passes the filters)")


def test_eval_help_names_the_record_flag(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["eval", "--help"])
    assert stop.value.code == 0
    assert "--record {none,failed,all}" in capsys.readouterr().out


def test_the_triage_page_shows_each_recorded_failure_at_its_step(recorded):
    import cv2

    page = (recorded / T.TRIAGE_PAGE).read_text()
    pictures = re.findall(r'<img src="([^"]+)"', page)
    assert pictures == [f"{T.TRIAGE_PICTURES_DIR}/handmade-block30-log-step26.png",
                        f"{T.TRIAGE_PICTURES_DIR}/handmade-block50-log-step46.png",
                        f"{T.TRIAGE_PICTURES_DIR}/handmade-block30-expert-step49.png"]  # earliest failure first
    assert page.count("<tr>") == 4 and f"heatviz view {recorded / E.RECORDINGS_DIR / 'handmade-block30-log.rrd'} " \
                                      "--at 26" in page
    for name in pictures:
        image = cv2.imread(str(recorded / name))
        assert image is not None and image.shape[0] > 256 and image.shape[1] >= 256
        assert image.std() > 10  # a drawn BEV, not a blank tile
    first, second = (cv2.imread(str(recorded / name)) for name in pictures[:2])
    assert not np.array_equal(first, second)
    assert f"[{T.TRIAGE_PAGE}]({T.TRIAGE_PAGE})" in (recorded / "report.md").read_text()


def test_an_interrupted_recording_is_removed_and_the_rest_can_be_recorded_later(unrecorded, tmp_path, monkeypatch,
                                                                                 capsys):
    import heatviz.replay as replay

    out = tmp_path / "cut"
    shutil.copytree(unrecorded, out, ignore=shutil.ignore_patterns(E.RECORDINGS_DIR, T.TRIAGE_PAGE,
                                                                  T.TRIAGE_PICTURES_DIR))
    real = replay.record_to_file
    calls = []

    def interrupted_on_the_second(scene, planners, path, *args, **kwargs):
        calls.append(path.name)
        if len(calls) == 2:  # Ctrl-C half way: record_to_file keeps a valid but shortened file
            path.write_bytes(b"the steps done")
            raise replay.ReplayInterrupted(12)
        return real(scene, planners, path, *args, **kwargs)

    monkeypatch.setattr(replay, "record_to_file", interrupted_on_the_second)
    with pytest.raises(SystemExit) as stop:
        T.record_and_report(out, T.RecordMode.FAILED, progress=False, command="eval")
    assert stop.value.code == 130
    assert calls == ["handmade-block30-expert.rrd", "handmade-block30-log.rrd"]
    assert sorted(p.name for p in (out / E.RECORDINGS_DIR).iterdir()) == ["handmade-block30-expert.rrd"]
    assert capsys.readouterr().err.splitlines()[-1] == (
        f"heatviz eval: interrupted while recording: 1 of 3 recordings written to {out / E.RECORDINGS_DIR}; record "
        f"them all with: heatviz triage {out} --record failed")
    commands = {(r.failure.scene_id, r.failure.model): r.command for r in T.triage_rows(out)}
    assert commands[("handmade-block30", "expert")].startswith("heatviz view ")  # the table points at what exists
    assert commands[("handmade-block30", "log")] == "heatviz replay handmade-block30 --models log --steps 40"



def test_recording_a_folder_without_results_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "config.json").write_text("{}")
    assert main(["triage", str(tmp_path), "--record", "failed"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        f"heatviz triage: error: cannot read {str(tmp_path / 'config.json')!r}: it has no 'models' setting (not "
        "written by heatviz eval?)"]
