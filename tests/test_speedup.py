"""The speed perturbation: the ego's past drawn faster than its log, the label still the logged goal."""

import dataclasses
import json

import numpy as np
import pytest

from planner_core.bev.raster import channel_names
from planner_core.bev.targets import TARGET_CONFIGS
from planner_core.sources.synthetic.families import Family
from planner_core.training.samples import (
    AugmentConfig,
    SampleError,
    SampleSpec,
    SceneRef,
    _spec_json,
    render_scene,
    scene_refs,
)
from planner_core.training.speedup import MAX_ACCEL_MPS2, MAX_DECEL_MPS2, ROLL_IN_SPEED_MPS, feasible_factor, roll_in, speed_up
from planner_core.training.train import augmentation_from_args, build_parser, main

DT = 0.1


def _straight(speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """current, history (10, 3) and future (20, 3) of an ego driving along +x at `speed`."""
    step = speed * DT
    history = np.stack([-step * np.arange(1, 11), np.zeros(10), np.zeros(10)], -1)
    future = np.stack([step * np.arange(1, 21), np.zeros(20), np.zeros(20)], -1)
    return np.zeros(3), history, future


def test_a_faster_past_is_the_same_path_drawn_wider_and_the_goal_stays():
    current, history, future = _straight(10.0)
    new_history, new_future, speed = speed_up(current, history, future, 10.0, 1.3, DT)
    assert speed == pytest.approx(13.0)
    np.testing.assert_allclose(new_history[:, 0], -1.3 * np.arange(1, 11), atol=1e-9)  # beyond the log: straight on
    np.testing.assert_allclose(new_history[:, 1:], 0.0, atol=1e-12)
    np.testing.assert_array_equal(new_future[-1], future[-1])
    # s'(t) = s(t) + 3 t (1 - t / 2): the first waypoint leaves at 12.85 m/s, the pace falls to 7 m/s at the goal
    t = DT * np.arange(1, 21)
    np.testing.assert_allclose(new_future[:, 0], 10.0 * t + 3.0 * t * (1 - t / 2.0), atol=1e-9)
    pace = np.diff(np.concatenate([[0.0], new_future[:, 0]])) / DT
    assert pace[0] == pytest.approx(12.85) and pace[-1] == pytest.approx(7.15)
    assert (pace > 0).all()


def test_a_curved_past_keeps_to_its_logged_arc():
    radius, speed = 30.0, 8.0
    angles = speed * DT * np.arange(-10, 21) / radius  # steps -10 ... 20 on a left-hand circle about (0, 30)
    poses = np.stack([radius * np.sin(angles), radius * (1 - np.cos(angles)), angles], -1)
    current, history, future = poses[10], poses[:10][::-1], poses[11:]
    new_history, _, _ = speed_up(current, history, future, speed, 1.2, DT)
    inside = slice(0, 8)  # 1.2 times the first 8 steps back stays within the logged 10
    np.testing.assert_allclose(np.hypot(new_history[inside, 0], new_history[inside, 1] - radius), radius, atol=0.02)
    np.testing.assert_allclose(new_history[inside, 2], -1.2 * speed * DT * np.arange(1, 9) / radius, atol=2e-3)


def test_the_factor_is_lowered_to_a_feasible_stop_and_a_standing_ego_keeps_its_log():
    # 5 m/s stopping within 5 m: from 1.5 x 5 m/s the stop would need 5.5 m/s2; at most 4 m/s2 allows 1.3
    assert feasible_factor(1.5, 5.0, 5.0, 2.0, MAX_DECEL_MPS2) == pytest.approx(1.3)
    current, history, future = _straight(5.0)
    future[:, 0] = np.minimum(future[:, 0], 5.0)
    _, new_future, speed = speed_up(current, history, future, 5.0, 1.5, DT)
    assert speed == pytest.approx(6.5)
    assert (np.diff(new_future[:, 0]) >= 0).all() and new_future[-1, 0] == 5.0  # never backwards, ends on the goal
    assert speed_up(*_straight(0.05), 0.05, 1.5, DT) is None  # nothing to scale
    current, history, future = _straight(2.0)
    future[:, 0] = np.minimum(future[:, 0], 1.5)  # a stop within 1.5 m at 0.5 m/s2 allows 0.625x: within MIN_CHANGE of 1
    assert speed_up(current, history, future, 2.0, 1.5, DT, max_decel_mps2=0.5) is None


def test_sped_up_samples_keep_label_target_and_scene_and_change_only_the_egos_past():
    ref = SceneRef(Family.FOLLOW, 1000)
    spec = SampleSpec(target=TARGET_CONFIGS["M2d"], step_stride=20, seed=3)
    logged = render_scene(ref, spec)
    faster = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(speedup_prob=1.0)))
    moved = faster["perturbed"]
    assert moved.sum() >= len(moved) - 1  # all but a standing start
    assert (faster["speed"][moved] > 1.04 * logged["speed"][moved]).all()
    np.testing.assert_array_equal(faster["goal_px"], logged["goal_px"])
    np.testing.assert_array_equal(faster["heatmap"], logged["heatmap"])
    np.testing.assert_allclose(faster["waypoints"][:, -1], logged["waypoints"][:, -1], atol=1e-5)
    first_pace = np.hypot(*faster["waypoints"][moved, 0, :2].T) / DT
    assert (first_pace > np.hypot(*logged["waypoints"][moved, 0, :2].T) / DT).all()
    names = channel_names(spec.raster)
    ego_past = [i for i, name in enumerate(names) if name.startswith("ego_t-")]
    others = [i for i in range(len(names)) if i not in ego_past]
    np.testing.assert_array_equal(faster["raster"][:, others], logged["raster"][:, others])
    assert (faster["raster"][moved][:, ego_past] != logged["raster"][moved][:, ego_past]).any()


def test_caches_without_the_speed_perturbation_keep_their_key():
    refs = scene_refs(1000, 2)
    spec_json = json.loads(_spec_json(SampleSpec(), refs))
    assert "speedup_prob" not in spec_json["spec"]["augment"]
    sped = json.loads(_spec_json(SampleSpec(augment=AugmentConfig(speedup_prob=0.3)), refs))
    assert sped["spec"]["augment"]["speedup_prob"] == 0.3 and sped["spec"]["augment"]["speedup_max"] == 1.5


def test_the_speedup_flags_reach_the_recipe_and_bad_values_are_one_line_errors(capsys):
    augment = augmentation_from_args(build_parser().parse_args(["M2d", "--speedup", "0.3", "--speedup-max", "1.4"]))
    assert (augment.speedup_prob, augment.speedup_max) == (0.3, 1.4)
    assert augment.rotation_max_rad > 0 and augment.turn_balance  # the rest is M2d's recipe
    for argv, message in ((["--speedup", "2"], "speedup_prob must lie in [0, 1], got 2.0"),
                          (["--speedup-max", "1"], "speedup_max must lie in (1, 3], got 1.0")):
        assert main(["M2d", *argv, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"heatviz train: error: {message}"]
    with pytest.raises(SampleError, match="speedup_max"):
        AugmentConfig(speedup_max=3.5)


def _standing_track(steps: int = 40) -> np.ndarray:
    """An ego that drove along +x at 5 m/s and has stood at the origin for the last 15 steps."""
    x = np.minimum(0.5 * (np.arange(steps) - (steps - 16)), 0.0)
    return np.stack([x, np.zeros(steps), np.zeros(steps)], -1)


def test_a_standing_ego_rolls_in_along_its_track_and_brakes_onto_its_logged_pose():
    future = np.zeros((20, 3))
    current, history, new_future = roll_in(_standing_track(), future, 10, 2.0, 2.0, DT)
    np.testing.assert_allclose(current, [-1.0, 0.0, 0.0], atol=1e-9)  # v^2 / 2a = 1 m back
    np.testing.assert_allclose(history[:, 0], -1.0 - 0.2 * np.arange(1, 11), atol=1e-9)  # 2 m/s behind it
    travel = new_future[:, 0] + 1.0
    np.testing.assert_allclose(travel[0], 2.0 * DT - 0.5 * 2.0 * DT**2, atol=1e-9)
    assert (np.diff(new_future[:, 0]) >= -1e-12).all()
    np.testing.assert_allclose(new_future[9:], future[9:], atol=1e-9)  # stopped after 1 s, on the logged pose
    # a log that creeps on after the stop: braking onto the pose, the log's own travel added
    creep = np.stack([0.8 * np.arange(1, 21) ** 2 / 400, np.zeros(20), np.zeros(20)], -1)
    _, _, new_future = roll_in(_standing_track(), creep, 10, 2.0, 2.0, DT)
    np.testing.assert_allclose(new_future[-1], creep[-1])
    assert (np.diff(new_future[:, 0]) > 0).all()


def test_roll_in_keeps_a_moving_ego_and_a_stop_beyond_the_horizon():
    _, history, future = _straight(5.0)
    track = np.concatenate([history[::-1], np.zeros((1, 3))])
    assert roll_in(track, future, 10, 2.0, 2.0, DT) is None
    pulling_away = np.stack([0.1 * np.arange(1, 21) ** 2 / 4, np.zeros(20), np.zeros(20)], -1)  # at green
    assert roll_in(_standing_track(), pulling_away, 10, 2.0, 2.0, DT) is None
    assert roll_in(_standing_track(), np.zeros((20, 3)), 10, 3.0, 1.0, DT) is None  # 3 s to stop
    # standing since the log began: straight back along its heading
    still = np.tile([5.0, 1.0, np.pi / 2], (3, 1))
    current, history, _ = roll_in(still, np.tile(still[0], (20, 1)), 10, 1.0, 1.0, DT)
    np.testing.assert_allclose(current, [5.0, 0.5, np.pi / 2], atol=1e-9)
    np.testing.assert_allclose(history[-1, :2], [5.0, 0.5 - 1.0], atol=1e-9)


def test_rolled_in_samples_keep_the_logged_goal_in_the_world():
    ref = SceneRef(Family.INTERSECTION, 1002)  # stands at a red light
    spec = SampleSpec(target=TARGET_CONFIGS["M2d"], step_stride=10, seed=3)
    logged = render_scene(ref, spec)
    rolled = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(roll_in_prob=1.0)))
    moved = rolled["perturbed"]
    assert moved.any() and (logged["speed"][moved] < 1.0).all()
    assert (np.hypot(*logged["waypoints"][moved, -1, :2].T) < 1.0).all()  # it stands over its horizon
    low, high = ROLL_IN_SPEED_MPS
    assert ((rolled["speed"][moved] >= low) & (rolled["speed"][moved] <= high)).all()
    # the goal is the logged one, now further ahead of the moved-back ego
    ahead = np.hypot(*rolled["waypoints"][moved, -1, :2].T)
    assert (ahead > np.hypot(*logged["waypoints"][moved, -1, :2].T) + 0.05).all()
    assert (rolled["goal_px"][moved] != logged["goal_px"][moved]).any(-1).all()
    for name in ("raster", "heatmap", "waypoints", "goal_px", "speed"):
        np.testing.assert_array_equal(rolled[name][~moved], logged[name][~moved])


def test_roll_in_is_a_flag_and_old_caches_keep_their_key(capsys):
    refs = scene_refs(1000, 2)
    assert "roll_in_prob" not in json.loads(_spec_json(SampleSpec(), refs))["spec"]["augment"]
    rolled = json.loads(_spec_json(SampleSpec(augment=AugmentConfig(roll_in_prob=0.5)), refs))
    assert rolled["spec"]["augment"]["roll_in_prob"] == 0.5
    augment = augmentation_from_args(build_parser().parse_args(["M2d", "--roll-in", "0.5"]))
    assert augment.roll_in_prob == 0.5 and augment.turn_balance
    assert main(["M2d", "--roll-in", "-0.1", "--no-progress"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "heatviz train: error: roll_in_prob must lie in [0, 1], got -0.1"]


def test_a_slower_past_speeds_up_onto_the_same_goal_within_the_acceleration_limit():
    current, history, future = _straight(10.0)
    new_history, new_future, speed = speed_up(current, history, future, 10.0, 0.85, DT)
    assert speed == pytest.approx(8.5)
    np.testing.assert_allclose(new_history[:, 0], -0.85 * np.arange(1, 11), atol=1e-9)
    np.testing.assert_allclose(new_future[-1], future[-1])
    pace = np.diff(np.concatenate([[0.0], new_future[:, 0]])) / DT
    assert pace[0] < 10.0 and (np.diff(pace) > -1e-9).all()  # leaves slower, gains speed all the way
    # 20 m in 2 s from 5 m/s would need 5 m/s2; the tracker's 2 m/s2 allows 0.8 of 10 m/s at most
    assert feasible_factor(0.5, 10.0, 20.0, 2.0, MAX_DECEL_MPS2, MAX_ACCEL_MPS2) == pytest.approx(0.8)
    assert speed_up(current, history, future, 10.0, 0.5, DT)[2] == pytest.approx(8.0)
    assert feasible_factor(0.7, 1.0, 1.0, 2.0, MAX_DECEL_MPS2) == pytest.approx(0.7)  # a slow ego: any factor
    assert speed_up(current, history, future, 10.0, 0.97, DT) is None  # within MIN_CHANGE of 1


def test_slowed_down_samples_share_the_draw_with_sped_up_ones(capsys):
    ref = SceneRef(Family.FOLLOW, 1000)
    spec = SampleSpec(target=TARGET_CONFIGS["M2d"], step_stride=20, seed=3)
    logged = render_scene(ref, spec)
    slower = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(slowdown_prob=1.0)))
    moved = slower["perturbed"]
    assert moved.sum() >= len(moved) - 1
    assert (slower["speed"][moved] < 0.96 * logged["speed"][moved]).all()
    np.testing.assert_allclose(slower["waypoints"][:, -1], logged["waypoints"][:, -1], atol=1e-5)
    both = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(speedup_prob=0.5, slowdown_prob=0.5)))
    ratio = both["speed"][moved] / logged["speed"][moved]
    assert (ratio > 1.04).any() and (ratio < 0.96).any()
    only_faster = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(speedup_prob=0.5)))
    assert ((only_faster["speed"] >= logged["speed"] - 1e-6)).all()
    refs = scene_refs(1000, 2)
    assert "slowdown_prob" not in json.loads(_spec_json(SampleSpec(), refs))["spec"]["augment"]
    augment = augmentation_from_args(build_parser().parse_args(["M2d", "--slowdown", "0.2", "--slowdown-min", "0.7"]))
    assert (augment.slowdown_prob, augment.slowdown_min, augment.speedup_prob) == (0.2, 0.7, 0.0)
    for argv, message in ((["--speedup", "0.6", "--slowdown", "0.6"], "slowdown_prob must lie in [0, 1 - speedup_prob], got 0.6"),
                          (["--slowdown-min", "1"], "slowdown_min must lie in [0.3, 1), got 1.0")):
        assert main(["M2d", *argv, "--no-progress"]) == 2
        assert capsys.readouterr().err.strip().splitlines() == [f"heatviz train: error: {message}"]



def test_history_dropout_blanks_only_the_egos_past():
    ref = SceneRef(Family.FOLLOW, 1000)
    spec = SampleSpec(target=TARGET_CONFIGS["M2d"], step_stride=20, seed=3)
    logged = render_scene(ref, spec)
    dropped = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(history_dropout_prob=1.0)))
    names = channel_names(spec.raster)
    ego_past = [i for i, name in enumerate(names) if name.startswith("ego_t-")]
    others = [i for i in range(len(names)) if i not in ego_past]
    assert ego_past and (logged["raster"][:, ego_past] > 0).any()
    assert not dropped["raster"][:, ego_past].any()
    np.testing.assert_array_equal(dropped["raster"][:, others], logged["raster"][:, others])
    for name in ("heatmap", "waypoints", "goal_px", "speed"):
        np.testing.assert_array_equal(dropped[name], logged[name])
    assert not dropped["perturbed"].any()  # neither the pose nor the speed moved
    refs = scene_refs(1000, 2)
    assert "history_dropout_prob" not in json.loads(_spec_json(SampleSpec(), refs))["spec"]["augment"]
    augment = augmentation_from_args(build_parser().parse_args(["M2d", "--history-dropout", "0.5"]))
    assert augment.history_dropout_prob == 0.5 and augment.turn_balance
    with pytest.raises(SampleError, match=r"history_dropout_prob must lie in \[0, 1\], got 1.5"):
        AugmentConfig(history_dropout_prob=1.5)


def test_a_roll_in_that_would_put_the_ego_into_an_agent_keeps_the_log():
    import copy

    from planner_core.sources import load_scene
    from planner_core.training.samples import _rolled_in
    from planner_core.world.scene import EgoState

    scene = copy.deepcopy(load_scene("intersection-1002"))  # stands at a red light
    for t in range(10, scene.num_steps - 21):  # the first step it stands at, clear of every agent
        ego = EgoState.from_log(scene.ego, t, 10)
        future = np.stack([scene.ego.x[t + 1:t + 21], scene.ego.y[t + 1:t + 21], scene.ego.yaw[t + 1:t + 21]], -1)
        rolled = _rolled_in(scene, t, future, ego, 3.0, 1.5)
        if rolled is not None:
            break
    assert rolled is not None and rolled[0].speed == 3.0
    start = rolled[0]
    assert np.hypot(start.x - ego.x, start.y - ego.y) == pytest.approx(3.0, abs=0.05)  # 3^2 / (2 * 1.5) back
    a = scene.agents
    a.x[t, 0], a.y[t, 0], a.yaw[t, 0], a.valid[t, 0] = start.x, start.y, start.yaw, True  # a car where it would be
    assert _rolled_in(scene, t, future, ego, 3.0, 1.5) is None
