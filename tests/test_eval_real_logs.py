"""`heatviz eval` on real logs (issue 16, item 4): `--scenes-from FOLDER` finds every AV2 log or
scenario folder and every scene of every .zarr under it, and the "Real logs" table gives, per log
and planner, the verdict, the failures with their steps, the score and the unavailable checks."""

from __future__ import annotations

import csv
import os

import pytest
from real_data import real_data

from planner_core import evaluation as E
from planner_core import simulation as sim
from planner_core.sources import load_scene
from planner_core.sources.discover import real_log_ids

LYFT = "lyft/single_scene.zarr"
SENSOR = "av2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SCENARIO = "av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
LYFT_UNAVAILABLE = "off-road (no map), route and progress (no route), red lights (no lights)"


@pytest.fixture()
def logs_folder(tmp_path):
    """A folder of links to the shared logs, nested at several depths, beside things that are no
    log: an empty folder, a hidden folder holding a log, and a link back up the tree."""
    root = tmp_path / "logs"
    (root / "city" / "day1").mkdir(parents=True)
    (root / "empty").mkdir()
    (root / ".cache").mkdir()
    os.symlink(real_data(LYFT), root / "city" / "store.zarr")
    os.symlink(real_data(SENSOR), root / "city" / "day1" / "sensor-log")
    os.symlink(real_data(SCENARIO), root / "scenario")
    os.symlink(real_data(SCENARIO), root / ".cache" / "hidden-scenario")
    os.symlink(root, root / "city" / "loop")
    return root


def test_scenes_from_finds_every_log_and_every_scene_of_a_store_once(logs_folder):
    assert real_log_ids(logs_folder) == (f"av2:{logs_folder}/city/day1/sensor-log",
                                         f"lyft:{logs_folder}/city/store.zarr#0",
                                         f"av2:{logs_folder}/scenario")
    assert real_log_ids(logs_folder / "scenario") == (f"av2:{logs_folder}/scenario",)  # a log folder itself


def run_eval(argv, capsys) -> tuple[int, str, list[str]]:
    code = E.main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def folder_without_usable_logs(tmp_path, kind: str):
    if kind == "a file":
        (tmp_path / "a.txt").write_text("x")
        return tmp_path / "a.txt"
    if kind == "no logs":
        (tmp_path / "no" / "logs").mkdir(parents=True)
        return tmp_path / "no"
    if kind == "a broken store":
        (tmp_path / "broken.zarr").mkdir()
        return tmp_path
    return tmp_path / "missing"


@pytest.mark.parametrize("kind, code, excerpt", [
    ("missing", 2, "missing does not exist; expected a folder holding Argoverse 2 log folders"),
    ("a file", 2, "a.txt is not a folder"),
    ("no logs", 2, "no real logs under {tmp}/no; expected Argoverse 2 log folders (annotations.feather) or scenario "
                   "folders (scenario_*.parquet), or L5Kit .zarr stores in it or its subfolders"),
    ("a broken store", 1, "broken.zarr: cannot read a zarr v2 group"),
])
def test_a_folder_without_usable_logs_is_one_line_and_writes_nothing(kind, code, excerpt, tmp_path, capsys):
    folder = folder_without_usable_logs(tmp_path, kind)
    out = tmp_path / "eval"
    got, printed, err = run_eval(["--models", "log", "--scenes-from", str(folder), "--no-progress", "--out", str(out)],
                                 capsys)
    assert got == code and len(err) == 1 and excerpt.format(tmp=tmp_path) in err[0], (got, err)
    assert err[0].startswith("heatviz eval: error: ") and printed == ""
    assert not out.exists()


def test_the_real_logs_table_gives_each_logs_verdict_failures_score_and_missing_checks(logs_folder, tmp_path, capsys):
    out = tmp_path / "eval"
    code, printed, err = run_eval(["--models", "log", "expert", "--scenes-from", str(logs_folder), "--steps", "10",
                                   "--no-ood", "--workers", "1", "--no-progress", "--out", str(out)], capsys)
    assert code == 0, err
    report = (out / "report.md").read_text()
    section = report.split("## Real logs", 1)[1].split("\n## ", 1)[0]  # not the failed-scenes table below
    table = [line for line in section.splitlines() if line.startswith("| lyft:") or line.startswith("| av2:")]
    assert "## Real logs" in printed and all(line in printed.splitlines() for line in table)
    assert printed.index("## Table III") < printed.index("## Real logs") < printed.index("results in ")
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(table) == len(rows) == 3 * 2
    for row in rows:  # each CSV row is one line of the table, with the same verdict, failures and score
        line = next(cell for cell in table if cell.startswith(f"| {row['scene_id']} | {row['model']} | nominal | "))
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        assert cells[3] == ("PASS" if row["passed"] == "True" else "FAIL")
        steps = [item.rpartition("@")[2] for item in row["failure_steps"].split(";") if item]
        assert all(f"step {s}" in cells[4] or f", {s}" in cells[4] for s in steps) and (cells[4] == "—") == (not steps)
        assert cells[5] == f"{float(row['score']):.2f}"
    start = sim.SimConfig().start_step
    lyft = f"lyft:{logs_folder}/city/store.zarr#0"
    assert f"| {lyft} | expert | nominal | FAIL | planner_cannot_drive (step {start}) | 0.00 | {LYFT_UNAVAILABLE} |" in table
    assert any(line.startswith(f"| {lyft} | log | nominal | PASS | — |") and line.endswith(f"| {LYFT_UNAVAILABLE} |")
               for line in table)
    for av2 in (f"av2:{logs_folder}/city/day1/sensor-log", f"av2:{logs_folder}/scenario"):  # a map, no lights
        assert [line for line in table if line.startswith(f"| {av2} | log |")][0].endswith("| red lights (no lights) |")


def test_a_run_without_real_logs_has_no_real_logs_table(tmp_path):
    rows = [E.Row(scene_id="follow-0001", suites="paper-50", category="lane_following", model="log",
                  variant="nominal", evaluated=True, filtered_reason="", passed=True, fail_reasons="",
                  first_fail_step=-1, collisions=0, at_fault_collisions=0, rear_collisions=0, red_lights=0,
                  planner_faults=0, progress_ratio=1.0, min_ttc_s=5.0, comfortable=True, score=1.0, steps=10,
                  wall_s=0.1)]
    config = E.EvalConfig(models=("log",), out_dir=tmp_path, scene_ids=("follow-0001",))
    assert "## Real logs" not in E.report(config, rows, 1.0)
    assert E.real_logs_section(config, rows) == []


def test_failures_are_grouped_by_reason_with_their_steps():
    assert E.failures_cell("at_fault_collision@12;off_road@20;at_fault_collision@30") == \
        "at_fault_collision (steps 12, 30), off_road (step 20)"
    assert E.failures_cell("") == "—"


def test_unavailable_checks_follow_what_the_scene_holds():
    assert E.unavailable_checks(load_scene("intersection-0001")) == ()  # lanes, drivable area, route, lights
    assert E.unavailable_checks(load_scene("follow-0001")) == (E.Unavailable.RED_LIGHT,)  # no signal on the road
    assert E.unavailable_checks(load_scene(f"lyft:{real_data(LYFT)}#0")) == tuple(E.Unavailable)
    assert E.unavailable_checks(load_scene(f"av2:{real_data(SENSOR)}")) == (E.Unavailable.RED_LIGHT,)
