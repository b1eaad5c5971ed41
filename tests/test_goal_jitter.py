"""Jittered goals with re-timed paths: the second stage's off-log training targets."""

import numpy as np
import pytest

from planner_core.training.goal_jitter import GoalJitter, GoalJitterError, jitter_goals, retime_to_goal

DT = 0.1


def _straight(speed: float) -> np.ndarray:
    x = speed * DT * np.arange(1, 21)
    return np.stack([x, np.zeros(20), np.zeros(20)], -1)


def _speeds(waypoints: np.ndarray) -> np.ndarray:
    return np.hypot(*np.diff(np.concatenate([np.zeros((1, 2)), waypoints[:, :2]]), axis=0).T) / DT


def test_no_offset_keeps_the_logged_path():
    wps = _straight(10.0)
    np.testing.assert_allclose(retime_to_goal(wps, np.zeros(2)), wps, atol=1e-9)


def test_a_farther_goal_is_reached_by_constant_extra_acceleration_from_the_current_speed():
    # 2 m farther in 2 s: s'(t) = s(t) + 2 (t / 2)^2, i.e. 1 m/s2 more from the same speed
    out = retime_to_goal(_straight(10.0), np.array([2.0, 0.0]))
    np.testing.assert_allclose(out[-1, :2], [22.0, 0.0], atol=1e-9)
    t = DT * np.arange(1, 21)
    np.testing.assert_allclose(out[:, 0], 10.0 * t + 2.0 * (t / 2.0) ** 2, atol=1e-9)
    speeds = _speeds(out)
    assert speeds[0] == pytest.approx(10.05, abs=1e-6)  # the logged 10 m/s, plus a step of 1 m/s2
    np.testing.assert_allclose(np.diff(speeds) / DT, 1.0, atol=1e-6)


def test_a_nearer_goal_slows_down_and_never_goes_back():
    out = retime_to_goal(_straight(2.0), np.array([-2.5, 0.0]))  # 4 m logged, the goal 1.5 m ahead
    np.testing.assert_allclose(out[-1, :2], [1.5, 0.0], atol=1e-9)
    assert (np.diff(np.concatenate([[0.0], out[:, 0]])) >= -1e-12).all()


def test_a_sideways_goal_leaves_with_the_logged_heading_and_arrives_parallel():
    out = retime_to_goal(_straight(10.0), np.array([0.0, 2.0]))
    np.testing.assert_allclose(out[-1, :2], [20.0, 2.0], atol=1e-9)
    assert abs(out[0, 1]) < 0.02 and abs(out[0, 2]) < 0.05  # 1 m along, the path has barely moved sideways
    assert abs(out[-1, 2]) < 0.02 and out[10, 2] > 0.1  # parallel at the end, turned halfway
    np.testing.assert_allclose(_speeds(out)[0], 10.0, atol=0.05)


def test_a_batch_moves_its_share_of_the_goals_within_the_bound():
    rng = np.random.default_rng(0)
    batch = np.stack([_straight(8.0)] * 200 + [np.zeros((20, 3))])  # the last one stands still
    goals, out = jitter_goals(batch, GoalJitter(prob=0.5, max_offset_m=2.0), rng)
    offsets = goals - batch[:, -1, :2]
    moved = np.abs(offsets).max(1) > 1e-9
    assert 70 < moved[:200].sum() < 130 and not moved[200]
    assert np.abs(offsets).max() <= 2.0 + 1e-9
    np.testing.assert_allclose(out[:, -1, :2], goals)
    np.testing.assert_array_equal(out[~moved], batch[~moved])
    _, none = jitter_goals(batch, GoalJitter(prob=0.0), rng)
    np.testing.assert_array_equal(none, batch)


@pytest.mark.parametrize("kwargs, word", [({"prob": 1.5}, "prob"), ({"max_offset_m": 0.0}, "max_offset_m"),
                                          ({"min_travel_m": -1.0}, "min_travel_m")])
def test_bad_settings_are_refused(kwargs, word):
    with pytest.raises(GoalJitterError, match=word):
        GoalJitter(**kwargs)
