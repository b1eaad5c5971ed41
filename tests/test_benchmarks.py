"""The benchmark harness runs (quick mode) and reports well-formed figures; no timing asserted."""

import json
import re
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.__main__ import main, table, verdict
from benchmarks.inference_bench import shipped_models
from benchmarks.lyft_bench import MissingDataError, av2_scene_ids, lyft_scene_id
from benchmarks.memory_bench import ChildError, run_child
from benchmarks.train_bench import shipped_width
from planner_core.models.registry import WEIGHTS_DIR


def _weights_state() -> dict:
    return {p.name: p.stat().st_mtime_ns for p in WEIGHTS_DIR.iterdir()}


def test_quick_benchmark_writes_json_and_table(tmp_path, capsys):
    out = tmp_path / "quick.json"
    weights_before = _weights_state()
    assert main(["--quick", "--out", str(out)]) == 0
    assert _weights_state() == weights_before  # training wrote its checkpoint elsewhere
    results = json.loads(out.read_text())
    assert results["quick"] is True
    assert len(results["load_average"]["start"]) == 3 and len(results["load_average"]["end"]) == 3

    lyft, av2 = lyft_scene_id(), av2_scene_ids()
    assert [r["scene"] for r in results["raster"]][2:] == ([lyft] if lyft else [])
    assert (results["notes"] == []) == (lyft is not None and bool(av2))
    for r in results["raster"]:
        assert r["frames"] == 20 and r["median_ms"] > 0 and r["p90_ms"] >= r["median_ms"]
        assert r["naive_median_ms"] > 0 and r["ratio_to_naive"] > 0 and r["agents_per_frame"] > 0
    if lyft:
        # the real log is the crowded one, even with the agents L5Kit's label filter drops left out
        assert results["raster"][2]["agents_per_frame"] > max(r["agents_per_frame"] for r in results["raster"][:2])
    assert all(r["map_polygons"] > 0 for r in results["raster"][:2])
    assert [r["scene"] for r in results["targets"]] == [r["scene"] for r in results["raster"][:2]]
    assert all(r["median_ms"] > 0 for r in results["targets"])

    assert [r["model"] for r in results["inference"]] == list(shipped_models())
    for r in results["inference"]:
        assert r["parameters"] > 0
        assert r["replay_threads"]["threads"] == max(1, (os.cpu_count() or 2) - 1)
        assert r["default_threads"]["threads"] == torch.get_num_threads()
        assert all(r[k]["median_ms"] > 0 for k in ("replay_threads", "default_threads"))

    nms = results["nms"]
    assert nms["same_goals"] is True and nms["median_ms"] > 0 and nms["max_pool_median_ms"] > 0
    assert nms["speedup"] == pytest.approx(nms["max_pool_median_ms"] / nms["median_ms"])

    for r in results["replay"]:
        assert r["steps"] == 10 and r["rrd_bytes"] > 0 and r["logging_overhead_ratio"] > 0
    assert [r["planner"] for r in results["replay"]] == ["M2d", "log"]
    real = results["real_log_recording_sizes"]
    assert [r["scene"] for r in real] == av2
    assert all(r["steps"] == 10 and r["rrd_bytes_per_step"] == r["rrd_bytes"] / 10 > 0 for r in real)

    memory = results["peak_memory"]
    assert [r["process"] for r in memory] == ["replay, no sink", "eval worker"]
    assert all(50e6 < r["max_rss_bytes"] < 1e12 and r["wall_s"] > 0 for r in memory)

    training = results["training"]
    assert training["width"] == shipped_width("M2d") and training["steps"] == 1
    assert training["samples"] >= training["batch_size"] and training["samples_per_s_median"] > 0
    evaluation = results["evaluation"]
    assert evaluation["scenes"] == 2 and evaluation["workers"] == 2 and evaluation["scenes_per_min"] > 0

    assert [r["family"] for r in results["scene_generation"]] == ["follow", "lanechange", "intersection", "nudge",
                                                                  "slowlead"]
    assert all(r["median_ms"] > 0 and r["scenes"] == 1 for r in results["scene_generation"])

    printed = capsys.readouterr().out
    for words in ("raster ms/frame", "goal search", "recording size", "target ms/sample", "inference ms", "peak RSS",
                  "samples/s", "scenes/min", "load average"):
        assert words in printed
    lines = table(results).splitlines()
    assert lines[0].startswith("`python -m benchmarks --quick`")
    header = next(line for line in lines if line.startswith("figure"))
    assert [cell.strip() for cell in header.split("|")] == ["figure", "measured", "budget", "verdict",
                                                             "baseline / notes"]
    raster_rows = [line for line in lines if line.startswith("raster ms/frame")]
    assert all(line.split("|")[3].strip() in ("ok", "over budget") for line in raster_rows)


def test_verdict_marks_figures_against_their_budget():
    assert verdict(1.9, 2.0) == "ok" and verdict(2.0, 2.0) == "ok" and verdict(2.1, 2.0) == "over budget"
    assert verdict(15.0, 15.0, at_least=True) == "ok" and verdict(14.0, 15.0, at_least=True) == "over budget"


def test_child_peak_memory_is_the_childs_own(tmp_path):
    ballast = np.ones(64_000_000)  # 512 MB in this process: a child forked from it must not report it
    small = run_child([sys.executable, "-c", "pass"])
    large = run_child([sys.executable, "-c", "import numpy as np; a = np.ones(32_000_000); a.sum()"])
    assert small.max_rss_bytes < ballast.nbytes / 4
    assert large.max_rss_bytes >= 256e6 > small.max_rss_bytes
    assert small.wall_s > 0


def test_child_failures_are_one_line_errors():
    with pytest.raises(ChildError, match="exited with 3: no such scene"):
        run_child([sys.executable, "-c", "import sys; print('no such scene', file=sys.stderr); sys.exit(3)"])
    with pytest.raises(ChildError, match="ran past 1 s"):
        run_child([sys.executable, "-c", "import time; time.sleep(30)"], timeout_s=1)


def test_benchmarks_refuse_to_run_without_required_data(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HEATVIZ_SHARED_DATA", str(tmp_path))
    monkeypatch.setenv("HEATVIZ_REQUIRE_DATA", "1")
    assert main(["--quick", "--out", str(tmp_path / "quick.json")]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("python -m benchmarks: error: real data") and "\n" not in error
    assert not (tmp_path / "quick.json").exists()


def test_missing_lyft_store_is_a_note_or_an_error_when_data_is_required(tmp_path, monkeypatch):
    monkeypatch.setenv("HEATVIZ_SHARED_DATA", str(tmp_path))
    monkeypatch.delenv("HEATVIZ_REQUIRE_DATA", raising=False)
    assert lyft_scene_id() is None
    for yes in ("1", "true", "YES", " on "):  # spelled as the tests accept it
        monkeypatch.setenv("HEATVIZ_REQUIRE_DATA", yes)
        with pytest.raises(MissingDataError, match="single_scene.zarr not found and HEATVIZ_REQUIRE_DATA asks"):
            lyft_scene_id()
    for no in ("0", "false", "No", ""):
        monkeypatch.setenv("HEATVIZ_REQUIRE_DATA", no)
        assert lyft_scene_id() is None
    monkeypatch.setenv("HEATVIZ_REQUIRE_DATA", "maybe")
    with pytest.raises(MissingDataError, match=r"HEATVIZ_REQUIRE_DATA='maybe' is neither yes \(1, true, yes, on\)"):
        lyft_scene_id()
    monkeypatch.setenv("HEATVIZ_REQUIRE_DATA", "1")
    (tmp_path / "lyft" / "single_scene.zarr").mkdir(parents=True)
    assert lyft_scene_id() == f"lyft:{tmp_path.resolve() / 'lyft' / 'single_scene.zarr'}#0"


def test_drive_profile_figures_are_the_steps_differences():
    from benchmarks.drive_profiles import Drive

    t = np.arange(5) * 0.1
    goal = np.array([[10.0, 0.0], [10.5, 0.0], [np.nan, np.nan], [20.0, 0.0], [30.0, 0.0]])
    d = Drive("x", t, np.array([5.0, 5.2, 5.2, 5.0, 5.0]), np.zeros((5, 2)),
              np.array([0.0, 0.1, 0.1, 3.1, -3.1]), goal, True)
    np.testing.assert_allclose(d.accel, [2.0, 0.0, -2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(d.yaw_rate, [1.0, 0.0, 30.0, 2 * np.pi * 10 - 62.0], atol=1e-9)  # wrapped
    assert d.goal_jumps == 1  # 10 -> 10.5 is no jump, the step across NaN is not counted, 20 -> 30 is


def test_drive_profiles_prints_each_run_beside_the_log_and_draws_one_scene(tmp_path, capsys):
    from benchmarks.drive_profiles import main as profiles_main

    out = tmp_path / "drive.png"
    shipped = Path(__file__).resolve().parents[1] / "planner_core" / "weights" / "M2d.safetensors"
    # a checkpoint file run by name (here the shipped M2d's)
    assert profiles_main(["--scenes", "nudge-0001", "--runs", "copy:tracker", "--plot", "nudge-0001",
                          "--checkpoint", f"copy={shipped}", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "1 scenes"
    assert lines[1].split()[0] == "log" and lines[2].split()[:2] == ["copy", "(tracker)"]
    assert "passed 1/1" in lines[1] and "median |accel|" in lines[2]
    with pytest.raises(SystemExit):
        profiles_main(["--runs", "cand", "--checkpoint", "cand=missing.safetensors"])
    assert "--checkpoint 'cand=missing.safetensors': give NAME=PATH" in capsys.readouterr().err
    from matplotlib import pyplot as plt

    image = plt.imread(out)
    assert image.ndim == 3 and image.shape[0] > 300


def test_recovery_probe_scores_steering_back():
    from benchmarks.recovery import Probe, summary_lines

    assert Probe(1.0, -0.6, -1.0).recovers and not Probe(1.0, -0.4, -1.0).recovers  # half the shift back
    assert Probe(-1.0, 0.5, 1.0).recovers and not Probe(0.0, 0.0, 0.0).recovers
    probes = [Probe(s, -s, -s) for s in (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)]
    lines = summary_lines("M2d", probes)
    assert lines[0] == "M2d: 1 steps" and lines[-1] == "  recovers over all shifts: 100%"
    assert lines[2].split("|")[1].strip() == "+1.50"  # shift -1.5: the plan aims 1.5 m left, like the log


def test_recovery_probe_refuses_seeds_outside_the_fresh_range(capsys):
    from benchmarks.recovery import main as recovery_main

    with pytest.raises(SystemExit):
        recovery_main(["--seeds", "1000", "1005"])
    assert "--seeds must be fresh seeds within 9000-9999" in capsys.readouterr().err


def test_road_edge_pixels_are_road_pixels_beside_off_road_and_the_image_border_is_none():
    from benchmarks.goal_edges import edge_pixels

    road = np.zeros((6, 5), bool)
    road[1:5] = True  # rows 1-4 are road across the whole width
    edges = edge_pixels(road)
    assert edges[1].all() and edges[4].all()  # beside the off-road rows 0 and 5
    assert not edges[2:4].any() and not edges[[0, 5]].any()  # the interior, and off-road itself
    assert not edge_pixels(np.ones((4, 4), bool)).any()  # beyond the image is unknown, not off-road


def test_goal_edge_summary_reports_the_lateral_bias_and_the_edge_shares():
    from benchmarks.goal_edges import GoalProbe, summary_line

    probes = [GoalProbe("intersection", (0.5, -1.5), True, False), GoalProbe("intersection", (0.0, -0.5), False, False),
              GoalProbe("intersection", (0.0, 0.0), False, True), GoalProbe("intersection", (0.0, 0.0), False, False)]
    line = summary_line("M2d argmax intersection", probes)
    assert line.startswith("M2d argmax intersection: 4 steps, lateral -0.50 m (mean), |lateral| 0.50 m, > 1 m 25%")
    assert "on the road's edge 25% (logged goals 25%)" in line


def test_goal_edge_probe_refuses_seeds_outside_the_fresh_range_and_a_bad_step(capsys):
    from benchmarks.goal_edges import main as edges_main

    with pytest.raises(SystemExit):
        edges_main(["--seeds", "1000", "1005"])
    assert "--seeds must be fresh seeds within 9000-9999" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        edges_main(["--profile", "intersection-9028", "thirty"])
    assert "--profile STEP must be a log step (an integer), got 'thirty'" in capsys.readouterr().err


def test_plan_speed_bands_report_each_measures_median_excess_over_the_log():
    from benchmarks.plan_speed import band_lines

    # (logged speed, log's progress, plan's arc, plan's progress along heading) over 1 s
    rows = np.array([[0.0, 0.01, 0.70, -0.10], [0.2, 0.03, 0.60, 0.00], [0.1, 0.02, 0.65, -0.20],
                     [8.0, 8.00, 7.90, 7.85]])
    lines = band_lines("M3", rows)
    assert lines[0] == ("M3 logged 0-0.5 m/s: 3 states, log covers 0.02 m; plan's arc +0.630 m over it, "
                        "along heading -0.110 m")
    assert lines[1].startswith("M3 logged 5-10 m/s: 1 states") and lines[1].endswith("arc -0.100 m over it, along heading -0.150 m")
    assert len(lines) == 2  # empty bands are left out
    # with the two stages told apart: the plan to the log's own goal, and the chosen goal's shortfall
    staged = np.array([[1.0, 1.10, 1.00, 0.95, 1.12, -0.50], [1.5, 1.20, 1.10, 1.05, 1.20, -0.30]])
    (line,) = band_lines("M3", staged)
    assert line.endswith("along heading -0.150 m; to the log's goal +0.010 m; its goal -0.40 m beyond the log's")
    one_stage = np.column_stack([staged[:, :4], np.full((2, 2), np.nan)])  # M0, M1: no goal to give
    assert band_lines("M0", one_stage)[0].endswith("along heading -0.150 m")


def test_plan_speed_probe_refuses_seeds_outside_the_fresh_range(capsys):
    from benchmarks.plan_speed import main as speed_main

    with pytest.raises(SystemExit):
        speed_main(["--seeds", "8990", "9001"])
    assert "--seeds must be fresh seeds within 9000-9999" in capsys.readouterr().err


def test_open_loop_probes_plan_with_the_ego_on_its_log_at_every_nth_step():
    from benchmarks.logged_states import plans_on_the_log
    from planner_core.bev.raster import RasterConfig
    from planner_core.models.registry import build_planner

    states = list(plans_on_the_log(build_planner("log"), ["follow"], range(9500, 9501), 50, 20))
    scene = states[0][0]
    history = RasterConfig().history_steps  # the first step with a full past
    assert [t for _, t, _, _ in states] == list(range(history, scene.num_steps - 20, 50))
    for _, t, raster, plan in states:
        log = scene.ego
        np.testing.assert_allclose(raster.frame.ego_pose[:2], [log.x[t], log.y[t]])  # the ego sits on its log
        # the log planner's plan is the log itself: its 2 s pose as far away as the log's
        assert np.hypot(*plan.waypoints[19, :2]) == pytest.approx(np.hypot(log.x[t + 20] - log.x[t],
                                                                           log.y[t + 20] - log.y[t]))


def test_goal_reach_bands_split_by_the_logs_speed_change_and_speed():
    from benchmarks.goal_reach import MIN_STATES, band_lines

    # (logged speed, its change over 2 s, goal less the log's distance, the log's distance, desired speed)
    speeding_up = np.array([[6.0, 2.0, -1.0 - 0.1 * k, 17.0, 10.0 + k] for k in range(MIN_STATES)])
    steady = np.array([[12.0, 0.0, 0.2, 24.0, 12.0]] * MIN_STATES)
    too_few = np.array([[1.0, -3.0, 0.5, 1.0, 9.0]] * (MIN_STATES - 1))  # braking below 2 m/s: left out
    lines = band_lines("M3", np.concatenate([speeding_up, steady, too_few]))
    assert lines[0] == "M3 steady at 9-40 m/s: 5 states, log goes 24.0 m; goal +0.20 m beyond it (+0.8%)"
    assert lines[1] == "M3 speeds up at 5-9 m/s: 5 states, log goes 17.0 m; goal -1.20 m beyond it (-7.1%)"
    # the faster the scene's desired speed, the shorter the goal here: a correlation of -1
    assert lines[2] == "M3 speeding up: shortfall against the scene's desired speed, correlation -1.00 over 5 states"
    assert len(lines) == 3
    assert band_lines("M3", steady) == [lines[0]]  # no state speeds up: no correlation line


def test_goal_reach_refuses_seeds_outside_the_fresh_range_and_models_without_a_goal(capsys):
    from benchmarks.goal_reach import main as reach_main

    with pytest.raises(SystemExit):
        reach_main(["--seeds", "8990", "9001"])
    assert "--seeds must be fresh seeds within 9000-9999" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        reach_main(["--models", "M3", "M1", "--seeds", "9500", "9501"])
    assert "--models: M1 picks no goal; give heatmap models (M2a, M2b, M2c, M2d, M3" in capsys.readouterr().err


def test_the_target_centre_is_zero_on_a_round_kernel_and_behind_the_goal_on_a_cut_one():
    from benchmarks.target_centre import kernel_centre

    rows, cols = np.mgrid[0:128, 0:128]
    kernel = np.exp(-((rows - 64) ** 2 + (cols - 80) ** 2) / (2 * 5.0**2))
    assert kernel_centre(kernel, np.array([64.2, 79.8]), 0.5) == pytest.approx((1.0, 0.0), abs=1e-9)
    cut = np.where(cols > 82, 0.0, kernel)  # the far side of the kernel darkened, 1 m beyond the goal on
    value, ahead = kernel_centre(cut, np.array([64.0, 80.0]), 0.5)
    assert value == 1.0 and -1.0 < ahead < -0.3
    assert np.isnan(kernel_centre(kernel, np.array([64.0, 130.0]), 0.5)[0])  # a goal off the raster


def test_the_target_centre_probe_runs_on_training_seeds_only(capsys):
    from benchmarks.target_centre import main as centre_main

    with pytest.raises(SystemExit):
        centre_main(["--seeds", "8999", "9001"])
    assert "--seeds must be training seeds within 1000-8999 with FIRST < STOP, got 8999 9001" in capsys.readouterr().err
    assert centre_main(["--families", "follow", "--seeds", "1000", "1001"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines and all(line.startswith("M3 ") and "target at the goal 1.00" in line for line in lines)


def test_the_grid_probe_finds_a_2x2_pattern_and_none_on_a_smooth_heatmap():
    from benchmarks.heatmap_grid import phase_means

    rows, cols = np.mgrid[0:40, 0:40]
    smooth = np.exp(-((rows - 20.3) ** 2 + (cols - 17.8) ** 2) / (2 * 6.0**2))[None]
    assert np.ptp(phase_means(smooth)) < 1e-4  # a Gaussian's curvature, the same at every phase
    pattern = smooth + 0.02 * ((rows % 2 == 0) & (cols % 2 == 0))  # one pixel of each block raised
    means = phase_means(pattern) - phase_means(smooth)
    assert means[0, 0] == pytest.approx(0.02)  # its neighbours are all of other phases
    np.testing.assert_allclose(means[[0, 1, 1], [1, 0, 1]], [-0.01, -0.01, 0.0], atol=1e-9)


def test_the_grid_probe_refuses_seeds_outside_the_fresh_range_and_missing_weights(capsys, tmp_path):
    from benchmarks.heatmap_grid import main as grid_main

    with pytest.raises(SystemExit):
        grid_main(["--seeds", "1000", "1002"])
    assert "--seeds must lie within 9000-9999" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        grid_main(["--weights", str(tmp_path / "none.safetensors")])
    assert "none.safetensors: no such file" in capsys.readouterr().err


def test_recording_parts_are_what_dropping_their_entities_saves(tmp_path):
    from pathlib import Path

    from benchmarks.replay_bench import TARGETS, measure_recording_parts
    from heatviz.replay import record_to_file
    from planner_core import simulation as sim
    from planner_core.models.registry import build_planner
    from planner_core.sources import load_scene

    path = Path(tmp_path) / "parts.rrd"
    record_to_file(load_scene("follow-0001"), [build_planner("M2d")], path, sim.SimConfig(num_steps=6),
                   progress=False, target_config=TARGETS)
    parts = {"composite": ("bev/raster",), "channels": ("bev/channels/",), "nothing": ("no/such/entity",)}
    result = measure_recording_parts(path, "M2d", 6, parts)
    sizes = result["kb_per_step"]
    assert sizes["nothing"] == 0.0
    assert sizes["channels"] > sizes["composite"] > 0.0  # 30 images against one
    assert sum(sizes.values()) * 6 * 1000 < path.stat().st_size
    assert result["blueprint_bytes"] > 10_000  # the layout of one heatmap planner, views and all


def test_red_light_gaps_are_the_bumpers_distance_short_of_the_line_along_its_lane():
    from benchmarks.red_lights import gap_to_line, goal_gap

    # a line across a lane heading +y through (10, 20); egos 4 m long heading +y and +x
    gaps = gap_to_line(np.array([[10.0, 10.0], [12.0, 19.0], [10.0, 25.0]]), np.full(3, np.pi / 2), 2.0,
                       np.array([10.0, 20.0]), np.pi / 2)
    np.testing.assert_allclose(gaps, [8.0, -1.0, -7.0], atol=1e-9)
    # sideways to the lane, the bumper is no nearer the line than the centre
    assert gap_to_line(np.array([[10.0, 10.0]]), np.array([0.0]), 2.0, np.array([10.0, 20.0]), np.pi / 2)[0] == \
        pytest.approx(10.0)
    # an ego whose bumper is 10 m short: a goal 7 m ahead leaves it 3 m short, 11 m ahead 1 m past
    assert goal_gap(np.array([10.0, 8.0]), np.pi / 2, np.array([7.0, 0.0]), 2.0, np.array([10.0, 20.0]),
                    np.pi / 2) == pytest.approx(3.0)
    assert goal_gap(np.array([10.0, 8.0]), np.pi / 2, np.array([11.0, 0.0]), 2.0, np.array([10.0, 20.0]),
                    np.pi / 2) == pytest.approx(-1.0)


def test_the_logs_speed_at_a_gap_is_read_off_its_approach_only():
    from benchmarks.red_lights import speed_at_gap

    gaps = np.array([20.0, 15.0, 10.0, 5.0, 5.0, 5.0, -1.0, -8.0, 12.0])  # waits at 5 m, crosses, a later line
    speeds = np.array([10.0, 8.0, 6.0, 0.0, 0.0, 0.0, 3.0, 5.0, 9.0])
    assert speed_at_gap(gaps, speeds, 12.5) == pytest.approx(7.0)
    assert speed_at_gap(gaps, speeds, 5.0) == pytest.approx(0.0)
    assert speed_at_gap(gaps, speeds, 2.0) == pytest.approx(1.5)  # half way from 5 m (0 m/s) to -1 m (3 m/s)
    assert np.isnan(speed_at_gap(gaps, speeds, 25.0))  # the log never was that far short


def test_red_light_summaries_count_binding_steps_and_bin_the_speed_excess():
    from benchmarks.red_lights import LineStep, closed_loop_line, open_loop_line

    opened = [LineStep(3.0, False, 2.0, 2.0, True, True), LineStep(8.0, True, 9.0, 9.0, True, True),
              LineStep(4.0, True, 10.0, 10.0, False, False)]
    assert open_loop_line("M3", opened) == ("M3 open loop: binds: 2 steps, goal past the line 50%; "
                                            "free: 1 steps, goal past the line 100%")
    closed = [LineStep(6.0, False, 5.0, 3.5, False, True), LineStep(7.0, True, 5.0, 4.0, False, True),
              LineStep(22.0, False, 8.0, 8.0, False, True), LineStep(1.0, False, 1.0, float("nan"), False, True)]
    line = closed_loop_line("M3", closed, 36, 2)
    assert line.startswith("M3 closed loop: 2 of 36 runs cross a red line; 4 steps approaching a red line, "
                           "goal past it 25%; speed minus the log's at the same gap +1.00 m/s (median; ")
    assert "0-5 m -, 5-10 m +1.2, 10-15 m -, 15-20 m -, 20-25 m +0.0, 25-30 m -)" in line


def test_red_light_probe_on_the_log_finds_binding_steps_and_refuses_bad_seeds(capsys, tmp_path):
    from benchmarks.red_lights import APPROACH_M, main as red_main, open_loop
    from planner_core.models.registry import build_planner
    from planner_core.sources import load_scene

    steps = open_loop(build_planner("M3"), load_scene("intersection-9014"))  # the log brakes for a long red
    assert any(s.binds for s in steps) and all(0.0 <= s.gap_m <= APPROACH_M for s in steps)
    assert all(s.speed == s.log_speed for s in steps)  # open loop: the ego is its log
    with pytest.raises(SystemExit):
        red_main(["--seeds", "1000", "1005"])
    assert "--seeds must be fresh seeds within 9000-9999" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        red_main(["--weights", str(tmp_path / "none.safetensors")])
    assert "none.safetensors: no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        red_main(["--models", "M1", "--seeds", "9000", "9001"])
    assert "M1 has no heatmap" in capsys.readouterr().err


def test_pull_away_lags_compare_the_egos_clearing_of_the_line_with_the_logs_after_each_green():
    from benchmarks.red_lights import clearing_step, green_starts, pull_away_line

    log_gaps = np.array([40.0, 25.0, 10.0, 2.0, 2.0, 2.0, -1.0, -4.0, -20.0])
    lights = np.array([1, 1, 1, 1, 1, 3, 3, 3, 3])  # red, then green at step 5
    assert green_starts(lights, log_gaps) == [5]
    assert green_starts(np.array([1, 3, 3, 3, 1, 1, 1, 3, 3]), log_gaps) == [1]  # the log was 4 m past at step 7
    assert clearing_step(log_gaps, 5) == 7 and clearing_step(log_gaps, 0) == 7
    assert clearing_step(np.array([3.0, -2.9]), 0) is None
    line = pull_away_line("M3", [0.4, 1.5, None, -0.2])
    assert line == "M3 after a green: 4 starts; 3 m past the line +0.4 s after the log (median), 1 more than 1 s late, " \
        "1 not within the run"


def test_the_approach_picture_draws_each_drive_against_the_red_line(tmp_path):
    from benchmarks.red_lights import draw_approach
    from planner_core.models.registry import build_planner

    out = tmp_path / "approach.png"
    said = draw_approach([("M3", build_planner("M3"))], "intersection-9014", str(out))
    assert out.stat().st_size > 10_000 and said.startswith(f"wrote {out}: ")
    assert "log " in said and "m short at" in said  # the log waits for its green short of the line
    with pytest.raises(SystemExit, match="follow-9000: its log comes up to no red light"):
        draw_approach([("M3", build_planner("M3"))], "follow-9000", str(tmp_path / "none.png"))
    assert not (tmp_path / "none.png").exists()


def test_ood_turn_back_measures_outward_drift_and_the_time_back_on_its_path():
    from benchmarks.ood_turn_back import TurnBack, distance_from_path, summary_line

    path = np.stack([np.arange(0.0, 50.0), np.zeros(50)], -1)
    np.testing.assert_allclose(distance_from_path(path, np.array([[10.5, 1.5], [20.0, -2.0]])), [1.5, 2.0])
    # 1.5 m off, out to 2.3 m, back within 0.5 m at step 12 (1.2 s); the other never back in the window
    out_and_back = TurnBack("a", np.array([1.5, 1.9, 2.3] + list(np.linspace(2.2, 0.6, 9)) + [0.4] * 19), False)
    stays_out = TurnBack("b", np.array([2.0, 2.5, 4.1] + [4.5] * 28), True)
    assert out_and_back.drift_m == pytest.approx(0.8) and out_and_back.back_s == pytest.approx(1.2)
    assert stays_out.back_s == pytest.approx(3.0)
    assert summary_line("M3", 0.6, [out_and_back, stays_out]) == (
        "M3 lookahead 0.6 s: 2 starts, outward drift median 1.65 m, back within 0.5 m after 2.1 s (median), "
        "off the road or route within 3 s: 1")


def test_ood_turn_back_refuses_a_lookahead_not_above_zero(capsys):
    from benchmarks.ood_turn_back import main as turn_main

    with pytest.raises(SystemExit):
        turn_main(["--lookahead-s", "0.6", "0"])
    assert "--lookahead-s must be seconds > 0, got 0.6 0" in capsys.readouterr().err


@pytest.mark.parametrize("module, draw", [("ood_turn_back", ["--plot", "lanechange-9000"]),
                                          ("drive_profiles", ["--scenes", "nudge-9000", "--plot", "nudge-9000"]),
                                          ("red_lights", ["--plot", "intersection-9000"]),
                                          ("goal_edges", ["--profile", "intersection-9028", "30"]),
                                          ("tracker_variants", ["--plot", "intersection-9310"])])
def test_a_probes_picture_path_is_checked_before_it_drives(module, draw, tmp_path, capsys, monkeypatch):
    import importlib

    main = importlib.import_module(f"benchmarks.{module}").main
    monkeypatch.setattr("planner_core.models.registry.build_planner",
                        lambda *a, **k: pytest.fail("the probe loaded a planner before checking its picture path"))
    monkeypatch.setattr("planner_core.sources.load_scene",
                        lambda *a, **k: pytest.fail("the probe loaded a scene before checking its picture path"))
    for out, excerpt in ((tmp_path / "p.jpg", "the picture is a PNG, give a path ending in .png"),
                         (tmp_path / "missing" / "p.png", f"folder {str(tmp_path / 'missing')!r} does not exist")):
        with pytest.raises(SystemExit) as stop:
            main([*draw, "--out", str(out)])
        assert stop.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[0].startswith("usage:") and f"error: --out {out}: {excerpt}" in err[-1]
    assert list(tmp_path.iterdir()) == []


def test_a_lookahead_switched_to_the_one_it_had_drives_as_the_run_throughout():
    from benchmarks.lookahead_switch import switched_drive
    from planner_core import simulation as sim
    from planner_core.models.learned import Rasterizers
    from planner_core.models.registry import build_planner
    from planner_core.sources import load_scene
    from planner_core.world.geometry import project_to_polyline

    scene, planner = load_scene("intersection-9036"), build_planner("M2d")
    whole = sim.run_scene(scene, planner, sim.SimConfig(), Rasterizers(scene).for_planner(planner))
    kept = switched_drive(scene, planner, 0.6, 0.6, 60)
    lateral = project_to_polyline(np.stack([whole.rollout.x, whole.rollout.y], -1),
                                  np.stack([scene.ego.x, scene.ego.y], -1))[1]
    np.testing.assert_allclose(kept.lateral_m, lateral[whole.rollout.t >= 60], atol=1e-9)
    switched = switched_drive(scene, planner, 0.6, 1.0, 60)
    assert switched.lateral_m[0] == kept.lateral_m[0] and not np.allclose(switched.lateral_m, kept.lateral_m)
    assert switched.worst_m == switched.lateral_m[np.argmax(np.abs(switched.lateral_m))]


def test_the_lookahead_switch_refuses_a_case_without_a_step_or_outside_the_loop(capsys):
    from benchmarks.lookahead_switch import main as switch_main

    with pytest.raises(SystemExit):
        switch_main(["--scenes", "intersection-9036"])
    assert "expected SCENE:STEP with STEP a log step, e.g. intersection-0003:70, got 'intersection-9036'" in \
        capsys.readouterr().err
    with pytest.raises(SystemExit):
        switch_main(["--scenes", "intersection-9036:5"])
    assert "switch step 5 is outside the closed loop of intersection-9036 (steps 11..160)" in capsys.readouterr().err


def test_the_turn_probe_reads_the_logs_own_plan_as_the_log_and_only_turning_states():
    from benchmarks.lookahead_switch import turn_curvatures
    from planner_core.models.registry import build_planner

    k = turn_curvatures(build_planner("log"), range(9036, 9038))
    assert k.shape == (22, 4)
    np.testing.assert_array_equal(k[:, :2], k[:, 2:])  # the log's plan is the log: the pursuit reads the same
    assert (np.median(k, axis=0) > 0.01).all()  # signed towards the turn: the kept states turn


def test_tracker_variants_parse_fields_over_the_shared_tracker_and_refuse_bad_ones():
    import argparse

    from benchmarks.tracker_variants import parse_tracker
    from planner_core.simulation.tracker import TrackerLimits, tracker_label

    assert parse_tracker("") == TrackerLimits() and tracker_label(parse_tracker("")) == "shared tracker"
    limits = parse_tracker("lookahead_s=1.0, min_lookahead_m=5")
    shared = TrackerLimits()
    assert (limits.lookahead_s, limits.min_lookahead_m, limits.max_accel_mps2) == (1.0, 5.0, shared.max_accel_mps2)
    assert tracker_label(limits) == "lookahead_s=1,min_lookahead_m=5"
    assert parse_tracker("anticipation_s=1.0").anticipation_s == 1.0
    for text, message in [("lookahead=1", "expected NAME=VALUE with NAME one of lookahead_s, "),
                          ("lookahead_s=fast", "lookahead_s must be a number (or none), got 'fast'"),
                          ("anticipation_s=0.5",
                           "anticipation_s must be longer than lookahead_s (0.6 s) or None, got 0.5"),
                          ("max_accel_mps2=0", "tracker limit max_accel_mps2 must be positive and finite, got 0.0")]:
        with pytest.raises(argparse.ArgumentTypeError, match=re.escape(message)):
            parse_tracker(text)


def test_tracker_variants_count_passes_per_family_and_variant():
    from benchmarks.tracker_variants import tally, tally_line
    from planner_core.evaluation.jobs import Row

    def row(scene_id, variant, passed, at_fault=0, evaluated=True, model="M3"):
        return Row(scene_id=scene_id, suites="", category="", model=model, variant=variant, unavailable="",
                   evaluated=evaluated, filtered_reason="", passed=passed, fail_reasons="", first_fail_step=-1,
                   collisions=at_fault, at_fault_collisions=at_fault, rear_collisions=0, red_lights=0,
                   planner_faults=0, progress_ratio=1.0, min_ttc_s=0.0, comfortable=True, score=1.0, steps=1,
                   wall_s=0.0)

    rows = [row("follow-9400", "nominal", True), row("intersection-9400", "nominal", False, at_fault=1),
            row("intersection-9401", "nominal", True), row("follow-9400", "ood", True),
            row("nudge-9400", "ood", False, evaluated=False), row("follow-9401", "nominal", True, model="M2d")]
    t = tally(rows, "M3")
    assert (t.nominal, t.nominal_runs, t.perturbed, t.perturbed_runs) == ((1, 0, 1, 0, 0), 3, (1, 0, 0, 0, 0), 1)
    assert (t.passes, t.at_fault_runs) == (3, 1)
    assert tally_line("M3", "shared tracker", t) == (
        "M3 [shared tracker]: logged start 2/3 (LF 1, LC 0, INT 1, NUDGE 0, SL 0); perturbed 1/1 "
        "(LF 1, LC 0, INT 0, NUDGE 0, SL 0); 3 passes; at-fault collision runs 1")


def test_tracker_variants_drive_the_evaluations_runs_under_each_tracker(capsys):
    import dataclasses

    from benchmarks.tracker_variants import main as variants_main, run_variant
    from planner_core import simulation as sim
    from planner_core.evaluation.jobs import Job, evaluate_job
    from planner_core.simulation.tracker import TrackerLimits

    rows = run_variant(("M3",), ["lanechange-9400"], TrackerLimits(), 1, 4, False)
    shared = [r for r, _ in evaluate_job(Job("lanechange-9400", (), ("M3",), True, 0, sim.AgentsMode.LOG, 4))]
    untimed = lambda rs: [dataclasses.replace(r, wall_s=0.0) for r in rs]  # noqa: E731
    assert untimed(rows) == untimed(shared) and len(rows) == 2  # the logged and the perturbed start
    assert variants_main(["--models", "M3", "--seeds", "9400", "9401", "--steps", "3", "--workers", "1",
                          "--no-progress", "--trackers", "", "lookahead_s=1.0"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == ["M3 [shared tracker]", "M3 [lookahead_s=1]"]
    counts = r": logged start [0-5]/5 \(LF [01], LC [01], INT [01], NUDGE [01], SL [01]\); perturbed [0-5]/[0-5] "
    assert all(re.search(counts, line) for line in lines)
    for argv, message in [(["--seeds", "100", "200"], "--seeds must be fresh seeds within 9000-9999"),
                          (["--models", "M9"], "unknown model 'M9'"),
                          (["--trackers", "speed=1"], "expected NAME=VALUE")]:
        with pytest.raises(SystemExit):
            variants_main(argv + ["--no-progress"])
        assert message in capsys.readouterr().err


def test_a_tracker_variants_trace_is_the_evaluations_drive_and_the_plot_draws_each(tmp_path):
    from benchmarks.tracker_variants import drive_trace, main as variants_main
    from planner_core import simulation as sim
    from planner_core.evaluation.jobs import Job, evaluate_job
    from planner_core.models.registry import build_planner
    from planner_core.simulation.tracker import TrackerLimits
    from planner_core.sources import load_scene

    scene = load_scene("nudge-9400")
    trace = drive_trace(scene, build_planner("M2d"), TrackerLimits())
    assert trace.t[0] == sim.SimConfig().start_step
    assert len(trace.t) == len(trace.lateral_m) == len(trace.speed_over_log_mps)
    assert abs(trace.lateral_m[0]) < 1e-9 and abs(trace.speed_over_log_mps[0]) < 1e-9  # it starts on its log
    (nominal,) = [r for r, _ in evaluate_job(Job("nudge-9400", (), ("M2d",), False, 0, sim.AgentsMode.LOG, None))]
    assert (trace.first_fail_step is None) == nominal.passed
    assert trace.first_fail_step == (None if nominal.passed else nominal.first_fail_step)
    out = tmp_path / "p.png"
    assert variants_main(["--models", "M2d", "--trackers", "", "lookahead_s=1.0", "--plot", "nudge-9400",
                          "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
