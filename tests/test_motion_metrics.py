"""The ego's motion metrics (yaw rate, lateral acceleration, jerk) and the progress ratio, on
hand-made profiles whose values are worked out by hand in the comments."""

import numpy as np
import pytest

from planner_core import metrics as M
from planner_core.world.geometry import wrap_angle
from tests.handmade import straight_scene

SCENE = straight_scene(agents=[])
K = 20  # steps of the hand-made rollouts, at the scene's dt = 0.1 s


def rollout(yaw, speed):
    t = np.arange(10, 10 + K)
    x = np.arange(K, dtype=float)
    return M.Rollout.from_log_agents(SCENE, t, x, np.zeros(K), yaw, speed)


def test_yaw_rate_and_lateral_acceleration_turn_steadily_across_the_pi_seam():
    # 0.05 rad a step from 3.0 rad: the yaw wraps from +pi to -pi at step 3, the turn does not
    yaw = wrap_angle(3.0 + 0.05 * np.arange(K))
    assert yaw[2] > 3.0 and yaw[3] < -3.0
    r = rollout(yaw, np.full(K, 8.0))
    rate = M.compute_metric("yaw_rate_rps", SCENE, r)
    np.testing.assert_array_equal(rate.valid, [False] + [True] * (K - 1))
    np.testing.assert_allclose(rate.values[1:], 0.5)  # 0.05 rad / 0.1 s
    lateral = M.compute_metric("lat_accel_mps2", SCENE, r)
    np.testing.assert_array_equal(lateral.valid, rate.valid)
    np.testing.assert_allclose(lateral.values[1:], 4.0)  # 0.5 rad/s * 8 m/s


def test_jerk_is_the_second_difference_of_speed_and_invalid_for_the_first_two_steps():
    # 10 m/s, then 1 m/s^2 from step 6 on: acceleration 0 up to step 5, 1 after; jerk 10 m/s^3 at step 6
    speed = 10.0 + 0.1 * np.maximum(np.arange(K) - 5, 0)
    r = rollout(np.zeros(K), speed)
    accel = M.compute_metric("accel_mps2", SCENE, r)
    np.testing.assert_allclose(accel.values[1:], np.where(np.arange(1, K) >= 6, 1.0, 0.0), atol=1e-9)
    jerk = M.compute_metric("jerk_mps3", SCENE, r)
    # step 1's second difference would use step 0's acceleration, which does not exist
    np.testing.assert_array_equal(jerk.valid, [False, False] + [True] * (K - 2))
    expected = np.zeros(K)
    expected[6] = 10.0
    np.testing.assert_allclose(jerk.values[jerk.valid], expected[2:], atol=1e-9)


def test_a_rollout_that_starts_moving_has_no_valid_jerk_at_its_first_step():
    # from a standstill to 2 m/s in the first step: acceleration 20 m/s^2 at step 1, then 0
    speed = np.full(K, 2.0)
    speed[0] = 0.0
    jerk = M.compute_metric("jerk_mps3", SCENE, rollout(np.zeros(K), speed))
    assert not jerk.valid[:2].any()
    np.testing.assert_allclose(jerk.values[2], -200.0)  # (0 - 20) / 0.1: the step after the start is real
    np.testing.assert_allclose(jerk.values[3:], 0.0)


@pytest.mark.parametrize(("ego_m", "log_m", "ratio"), [
    (5.0, 10.0, 0.5),
    (12.0, 10.0, 1.0),
    (-3.0, 10.0, 0.0),
    (0.5, 1.0, 0.5),  # from 1 m of log progress on, the ratio itself
    (0.45, 0.9, 1.0),  # a log that moves under 1 m asks only not to fall 1 m behind it
    (0.0, 0.5, 1.0),
    (-0.4, 0.5, 1.0),
    (-0.6, 0.5, 0.0),
])
def test_progress_ratio(ego_m, log_m, ratio):
    assert M.progress_ratio(ego_m, log_m) == pytest.approx(ratio)
