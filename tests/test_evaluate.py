"""`heatviz eval` machinery on a few scenes: report files, determinism across workers, bad input."""

import csv
import dataclasses
import json
import sys

import numpy as np
import pytest
from matplotlib import pyplot as plt

from planner_core import evaluation as E
from planner_core import simulation as sim
from planner_core.evaluation.figures import first_failure_counts
from planner_core.simulation import perturb as P
from planner_core.sources import load_scene

SCENES = ("follow-0001", "nudge-0002")


def small_config(out_dir, workers=1, **kw):
    return E.EvalConfig(models=("log", "expert"), out_dir=out_dir, scene_ids=SCENES, workers=workers, num_steps=30,
                        progress=False, **kw)


def rows_without_times(path):
    with open(path / "results.csv") as f:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    return E.run_evaluation(small_config(tmp_path_factory.mktemp("eval1")))


def test_a_small_evaluation_writes_every_report_file(one_worker):
    out = one_worker
    assert json.loads((out / "config.json").read_text())["models"] == ["log", "expert"]
    rows = rows_without_times(out)
    assert len(rows) == len(SCENES) * 2 * 2  # scenes x models x (nominal, ood)
    assert {(r["model"], r["variant"]) for r in rows} == {(m, v) for m in ("log", "expert") for v in ("nominal", "ood")}
    nominal = [r for r in rows if r["variant"] == "nominal"]
    assert all(r["passed"] == "True" and r["steps"] == "30" for r in nominal)
    for model in ("log", "expert"):
        for sid in SCENES:
            detail = json.loads((out / "scenes" / model / "nominal" / f"{sid}.json").read_text())
            assert detail["scene_id"] == sid and detail["passed"] is True and detail["failures"] == []
    report = (out / "report.md").read_text()
    for heading in ("## Table I", "## Table II", "## Table III", "## Wall time per scene", "## Failures by reason"):
        assert heading in report
    assert "Scenes: 2 named with --scenes, 2 of them in paper-50. Agents: log." in report
    assert "| log | not run | not run | 0/2 |" in report  # Table I: collision-1000 not in this run
    assert "| expert | 1/1 | — | — | 1/1 |" in report  # Table II: one LF and one FLEX scene


def test_the_report_shows_its_figures_and_they_are_pictures(one_worker):
    report = (one_worker / "report.md").read_text()
    for name in (E.FAILURES_PNG, E.WALL_TIMES_PNG):
        assert f"]({name})" in report
        image = plt.imread(one_worker / name)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200
        assert image[..., :3].std() > 0.05  # drawn on, not blank
    assert not list(one_worker.glob("*.partial*"))


def test_failures_count_each_scene_once_by_its_first_failure():
    def row(model, variant, passed, reasons, evaluated=True):
        return E.Row(scene_id="s", suites="paper-50", category="", model=model, variant=variant, evaluated=evaluated,
                     filtered_reason="", passed=passed, fail_reasons=reasons, first_fail_step=-1, collisions=0,
                     at_fault_collisions=0, rear_collisions=0, red_lights=0, planner_faults=0, progress_ratio=0.0,
                     min_ttc_s=0.0, comfortable=True, score=0.0, steps=1, wall_s=1.0)

    rows = [row("M0", "nominal", False, "off_road;off_route"), row("M0", "nominal", False, "off_route;off_road"),
            row("M0", "nominal", False, "off_road"), row("M0", "nominal", True, ""),
            row("M0", "ood", False, "collision"), row("M1", "nominal", False, "collision"),
            row("M0", "nominal", False, "", evaluated=False)]
    assert first_failure_counts(rows, "M0", "nominal") == {"off_road": 2, "off_route": 1}
    assert first_failure_counts(rows, "M0", "ood") == {"collision": 1}
    assert first_failure_counts(rows, "M1", "ood") == {}


def test_results_do_not_depend_on_the_number_of_workers(one_worker, tmp_path):
    two = E.run_evaluation(small_config(tmp_path, workers=2))
    assert rows_without_times(two) == rows_without_times(one_worker)
    for path in sorted((one_worker / "scenes").rglob("*.json")):
        assert json.loads(path.read_text()) == json.loads((two / path.relative_to(one_worker)).read_text())


def test_unknown_suite_or_model_lists_the_valid_ones(tmp_path, capsys):
    with pytest.raises(E.EvalError, match="unknown model 'M9'; valid models: log, expert, M0"):
        E.EvalConfig(models=("log", "M9"), out_dir=tmp_path)
    with pytest.raises(E.EvalError, match="unknown suite 'paper-51'; valid suites: paper-50, collision-1000"):
        E.EvalConfig(models=("log",), out_dir=tmp_path, suites=("paper-51",))
    assert E.main(["--models", "nope", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().out.strip().count("\n") == 0


def test_ray_backend_without_ray_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(E.EvalError, match=r"needs Ray.*pip install 'heatviz\[ray\]'"):
        E.run_evaluation(dataclasses.replace(small_config(tmp_path), backend=E.Backend.RAY))


def test_ray_backend_gives_the_results_of_the_process_backend_on_a_local_ray_instance(tmp_path, one_worker):
    import ray

    try:
        out = E.run_evaluation(dataclasses.replace(small_config(tmp_path), backend=E.Backend.RAY))
    finally:
        ray.shutdown()
    assert rows_without_times(out) == rows_without_times(one_worker)
    assert len(rows_without_times(out)) >= len(SCENES) * 2


def test_perturbation_is_within_the_ranges_deterministic_and_filters_unrealistic_starts():
    scene = load_scene("follow-0001")
    a = P.perturb(scene, 10, 10, seed=3)
    b = P.perturb(scene, 10, 10, seed=3)
    assert 1.0 <= abs(a.lateral_m) <= 3.0 and 0.2 <= abs(a.heading_rad) <= 0.6
    assert (a.start.x, a.start.y, a.start.yaw, a.lateral_m) == (b.start.x, b.start.y, b.start.yaw, b.lateral_m)
    np.testing.assert_array_equal(a.scene.agents.x, b.scene.agents.x)
    moved = np.hypot(a.start.x - scene.ego.x[10], a.start.y - scene.ego.y[10])
    assert moved == pytest.approx(abs(a.lateral_m))
    assert not np.array_equal(a.scene.agents.x, scene.agents.x)  # agents perturbed
    np.testing.assert_array_equal(a.scene.ego.x, scene.ego.x)  # the ego's log stays the reference
    # an ego started on top of an agent is filtered out
    a0 = scene.agents
    j = int(np.flatnonzero(a0.valid[10])[0])
    onto = P.shift_ego(a.start, 0.0, 0.0)
    onto = dataclasses.replace(onto, x=float(a0.x[10, j]), y=float(a0.y[10, j]))
    assert P._rejection(scene, onto, 10, P.PerturbConfig()) in (P.Unrealistic.START_OVERLAP, P.Unrealistic.START_OFF_ROAD)
    with pytest.raises(P.PerturbError, match="ego_lateral_m must be a range"):
        P.PerturbConfig(ego_lateral_m=(3.0, 1.0))


def test_a_start_that_leaves_its_route_before_it_could_steer_is_filtered_out():
    from planner_core.world.scene import EgoState
    from tests.handmade import straight_scene

    scene = straight_scene(ego_speed=12.0)  # the route is lane 1, along y = 0
    wide = np.array([[-50.0, -20.0], [250.0, -20.0], [250.0, 20.0], [-50.0, 20.0]])
    scene = scene.replace(map=dataclasses.replace(scene.map, drivable_areas=(wide,)))  # no road edge in the way

    def start(y: float, yaw: float) -> EgoState:
        return EgoState(scene.ego.x[10], y, yaw, 12.0, np.zeros((10, 3)), np.ones(10, bool))

    # 3 m right of the route (no lane there), turned 0.5 rad further away: braking straight covers
    # 3.2 m in 0.3 s, 1.5 m of it sideways, so the ego is 4.5 m from the route (> 4) before any
    # steering acts
    assert P._rejection(scene, start(-3.0, -0.5), 10, P.PerturbConfig()) is P.Unrealistic.UNAVOIDABLE_OFF_ROUTE
    assert P._rejection(scene, start(-4.5, 0.0), 10, P.PerturbConfig()) is P.Unrealistic.UNAVOIDABLE_OFF_ROUTE
    assert P._rejection(scene, start(-3.0, 0.5), 10, P.PerturbConfig()) is None  # turned back towards it
    assert P._rejection(scene, start(-3.0, -0.2), 10, P.PerturbConfig()) is None  # 3.6 m after 0.3 s
    # to the left lies lane 2, beside the route and driving its way: not off the route
    assert P._rejection(scene, start(3.0, 0.5), 10, P.PerturbConfig()) is None


def test_one_ego_shift_moves_the_past_rigidly_or_fades_it_into_the_log():
    from planner_core.world.scene import EgoState

    past = np.stack([-np.arange(1.0, 13.0), np.zeros(12), np.zeros(12)], -1)  # driving along +x, 12 poses back
    ego = EgoState(0.0, 0.0, 0.0, 8.0, past, np.ones(12, bool), accel=-1.5)
    rigid = P.shift_ego(ego, 2.0, 0.1)
    assert (rigid.x, rigid.y, rigid.yaw, rigid.speed, rigid.accel) == pytest.approx((0.0, 2.0, 0.1, 8.0, -1.5))
    np.testing.assert_allclose(rigid.history[:, 1:], np.tile([2.0, 0.1], (12, 1)))  # the ego has been driving there
    faded = P.shift_ego(ego, 2.0, 0.1, P.HistoryRule.FADE)
    weight = np.clip(1.0 - np.arange(1, 13) / P.FADE_STEPS, 0.0, None)  # 0.9, 0.8, ..., 0 from 10 steps ago
    np.testing.assert_allclose(faded.history[:, 1], 2.0 * weight)
    np.testing.assert_allclose(faded.history[P.FADE_STEPS - 1:], past[P.FADE_STEPS - 1:])  # it joins the log
    np.testing.assert_array_equal(ego.history, past)  # the state itself is left as it was


def test_a_scene_result_with_collisions_and_events_is_plain_json():
    from planner_core.models.log import LogPlanner
    from tests.handmade import straight_scene

    run = sim.run_scene(straight_scene(agents=[(50.0, 0.0, 0.0, 0.0)]), LogPlanner())
    detail = E.result_json(run.result)
    detail["events"] = [E.result_json(e) for e in run.events]
    back = json.loads(json.dumps(detail))
    assert back["collisions"][0] == {"k": 36, "t": 46, "agent_id": 0, "type": "front", "at_fault": True}
    assert back["failures"][0]["reason"] == "at_fault_collision" and back["events"][0]["kind"] == "collision"


def test_a_job_runs_the_other_agents_it_names(monkeypatch):
    from tests.handmade import straight_scene

    # a car 20 m behind at 15 m/s, the ego at 10 m/s: replayed, it drives into the ego at t = 32;
    # following IDM, it brakes behind it
    scene = straight_scene(agents=[(-20.0, 0.0, 0.0, 15.0)])
    monkeypatch.setattr("planner_core.sources.load_scene", lambda *args, **kwargs: scene)
    rear = {}
    for agents in sim.AgentsMode:
        job = E.Job(scene_id=scene.id, suites=("handmade",), models=("log",), ood=False, ood_seed=0, agents=agents,
                    num_steps=40)
        ((row, _),) = E.evaluate_job(job)
        rear[agents] = (row.collisions, row.rear_collisions)
    assert rear == {sim.AgentsMode.LOG: (1, 1), sim.AgentsMode.REACTIVE: (0, 0)}


def test_a_planner_that_cannot_drive_a_scene_fails_it_and_the_run_goes_on(tmp_path):
    from real_data import real_data

    scene_id = f"lyft:{real_data('lyft/single_scene.zarr')}#0"  # no lane map: the expert refuses it
    out = E.run_evaluation(E.EvalConfig(models=("expert", "log"), out_dir=tmp_path, scene_ids=(scene_id,),
                                        num_steps=10, ood=False, progress=False))
    rows = {r["model"]: r for r in rows_without_times(out)}
    assert rows["expert"]["passed"] == "False" and rows["expert"]["fail_reasons"] == E.PLANNER_CANNOT_DRIVE
    assert rows["log"]["passed"] == "True"
    assert "planner_cannot_drive" in (out / "report.md").read_text()


def test_the_command_prints_the_tables_and_where_the_results_are(tmp_path, capsys):
    out = tmp_path / "eval"
    assert E.main(["--models", "log", "--scenes", "follow-0001", "--steps", "10", "--no-ood", "--workers", "1",
                   "--no-progress", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.index("## Table I") < printed.index("## Table II") < printed.index("## Table III")
    assert "| log | not run | not run | 0/1 |" in printed and "## Wall time" not in printed
    assert "| log | not run | — | — | — |" in printed  # Table III under --no-ood: no 0/0 rate
    assert printed.strip().splitlines()[-1].startswith(f"results in {out} ")


def test_the_agent_threshold_reaches_each_scene_and_a_lyft_scenes_resume_settings(tmp_path, monkeypatch):
    from tests.handmade import straight_scene

    config = E.EvalConfig(models=("log",), out_dir=tmp_path, scene_ids=("follow-0001", "lyft:/x.zarr#0"), ood=False,
                          progress=False, agent_threshold=-1.0)
    follow, lyft = E.jobs_of(config)
    assert (follow.agent_threshold, lyft.agent_threshold) == (-1.0, -1.0)
    assert E.job_settings(lyft, "log", {})["agent_threshold"] == -1.0
    assert "agent_threshold" not in E.job_settings(follow, "log", {})  # procedural results do not depend on it
    loaded = []
    monkeypatch.setattr("planner_core.sources.load_scene",
                        lambda scene_id, threshold: loaded.append((scene_id, threshold)) or straight_scene())
    E.evaluate_job(dataclasses.replace(lyft, num_steps=5))
    assert loaded == [("lyft:/x.zarr#0", -1.0)]
    args = E.build_parser().parse_args(["--models", "log", "--agent-threshold", "0.25"])
    assert E.config_from_args(args).agent_threshold == 0.25
    assert E.config_from_args(E.build_parser().parse_args(["--models", "log"])).agent_threshold == 0.5
    with pytest.raises(E.EvalError, match=r"agent threshold must be a number in \[-1, 1\] .*got 2.0"):
        E.EvalConfig(models=("log",), out_dir=tmp_path, agent_threshold=2.0)


def test_a_run_folders_results_and_settings_read_back_as_written(one_worker):
    assert E.load_config(one_worker) == small_config(one_worker)
    rows = E.read_rows(one_worker)
    with open(one_worker / "results.csv") as f:
        assert [{k: str(v) for k, v in dataclasses.asdict(r).items()} for r in rows] == list(csv.DictReader(f))
    row = rows[0]
    assert (type(row.passed), type(row.steps), type(row.score), row.steps) == (bool, int, float, 30)


def test_a_folder_without_results_is_a_results_error(tmp_path):
    with pytest.raises(E.ResultsError, match=r"holds no evaluation results \(no results.csv\); run heatviz eval --out "):
        E.read_rows(tmp_path)
    with pytest.raises(E.ResultsError, match=r"holds no evaluation \(no config.json\)"):
        E.load_config(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(E.ResultsError, match="cannot read .*config.json"):
        E.load_config(tmp_path)


def test_the_replay_command_of_a_failure_drives_it_as_the_run_did(tmp_path):
    from planner_core.models.goal_selection import GoalSelection

    config = E.EvalConfig(models=("log", "M2d"), out_dir=tmp_path, scene_ids=("nudge-0007",), num_steps=40,
                          agents=sim.AgentsMode.REACTIVE, ego_model=sim.EgoModel.IDEAL, agent_threshold=-1.0,
                          goal_selection=GoalSelection(blur_sigma_px=1.5, hysteresis=0.2))
    assert E.replay_flags(config, "log") == ["--steps", "40", "--agents", "reactive", "--ego-model", "ideal",
                                             "--agent-threshold", "-1"]
    assert E.replay_flags(config, "M2d") == ["--steps", "40", "--agents", "reactive", "--ego-model", "ideal",
                                             "--goal-blur", "1.5", "--goal-hysteresis", "0.2", "--agent-threshold", "-1"]
    assert E.replay_flags(E.EvalConfig(models=("M2d",), out_dir=tmp_path), "M2d") == []
    failure = E.Failure("nudge-0007", "M2d", "nominal", "off_road", 59, 0.25, "off_road;stuck")
    assert E.open_command(config, failure) == ("heatviz replay nudge-0007 --models M2d --steps 40 --agents reactive "
                                               "--ego-model ideal --goal-blur 1.5 --goal-hysteresis 0.2 "
                                               "--agent-threshold -1")
    recording = tmp_path / E.RECORDINGS_DIR / "nudge-0007-M2d.rrd"
    recording.parent.mkdir()
    recording.write_bytes(b"")
    assert E.open_command(config, failure) == f"heatviz view {recording} --at 59"
    ood = dataclasses.replace(failure, variant="ood")  # a perturbed start: the recording is not its run
    assert E.open_command(config, ood).startswith("heatviz replay nudge-0007 --models M2d ")
    assert E.open_command(config, ood).endswith(" --agent-threshold -1 --perturbed 0")  # the run's start again
    assert E.open_command(dataclasses.replace(config, ood_seed=7), ood).endswith(" --perturbed 7")
    assert E.recording_name("lyft:/data/a.zarr#3", "M0") == "lyft_data_a.zarr#3-M0.rrd"


def test_the_failure_table_lists_each_failure_once_with_its_first_reason(tmp_path):
    def row(scene, model, passed, reasons="", step=-1, score=1.0, evaluated=True):
        return E.Row(scene_id=scene, suites="", category="", model=model, variant="nominal", evaluated=evaluated,
                     filtered_reason="", passed=passed, fail_reasons=reasons, first_fail_step=step, collisions=0,
                     at_fault_collisions=0, rear_collisions=0, red_lights=0, planner_faults=0, progress_ratio=0.0,
                     min_ttc_s=0.0, comfortable=True, score=score, steps=10, wall_s=0.1)

    config = E.EvalConfig(models=("M0",), out_dir=tmp_path, scene_ids=("follow-0001", "nudge-0002"))
    rows = [row("follow-0001", "M0", True), row("nudge-0002", "M0", False, "off_road;stuck", 33, 0.4567),
            row("nudge-0003", "M0", False, evaluated=False)]
    assert E.failures_of(rows) == [E.Failure("nudge-0002", "M0", "nominal", "off_road", 33, 0.4567, "off_road;stuck")]
    lines = E.failure_section(config, rows)
    assert lines[1] == E.FAILED_SCENES_HEADING
    assert lines[-1] == "| nudge-0002 | M0 | nominal | off_road | 33 | 0.46 | `heatviz replay nudge-0002 --models M0` |"
    assert E.failure_section(config, rows[:1]) == []  # nothing failed: no table


def test_a_jobs_resume_settings_hold_its_tracker_limits_so_other_limits_are_not_reused(tmp_path):
    from planner_core.simulation.tracker import TrackerLimits

    config = E.EvalConfig(models=("log",), out_dir=tmp_path, scene_ids=("follow-0001",), ood=False, progress=False)
    (job,) = E.jobs_of(config)
    assert job.tracker == TrackerLimits()  # `heatviz eval` drives the shared tracker
    settings = E.job_settings(job, "log", {})
    assert settings["tracker"] == dataclasses.asdict(TrackerLimits()) and settings["tracker"]["lookahead_s"] == 0.6
    other = E.job_settings(dataclasses.replace(job, tracker=TrackerLimits(lookahead_s=1.0)), "log", {})
    assert other != settings and other["tracker"]["lookahead_s"] == 1.0
    json.dumps(settings)  # the job file is JSON
