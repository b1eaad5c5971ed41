"""The shared controller (planner_core.simulation.tracker) and how the simulator uses it."""

import math

import numpy as np
import pytest

from planner_core import simulation as sim
from planner_core.models.base import PlanOutput
from planner_core.models.expert import ExpertPlanner
from planner_core.models.log import LogPlanner
from planner_core.simulation.tracker import (TrackerConfigError, TrackerLimits, plan_path, plan_progress,
                                             plan_progress_along_heading, pursuit_curvature, terminal_curvature, track)
from planner_core.world.scene import EgoState
from tests.handmade import straight_scene

DT = 0.1


def _ego(speed: float, accel: float = 0.0) -> EgoState:
    return EgoState(0.0, 0.0, 0.0, speed, np.zeros((2, 3)), np.zeros(2, bool), accel)


def _circle_plan(radius: float, speed: float) -> PlanOutput:
    """20 poses on a circle through the origin, tangent to +x, turning left, at constant speed."""
    s = speed * DT * np.arange(1, 21)
    phi = s / radius
    return PlanOutput(np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi)), phi], -1))


def test_pursuit_on_a_circle_steers_its_curvature_and_keeps_the_speed():
    # a 20 m circle at the ego's own 10 m/s: the lookahead point (10 m along) lies on the circle,
    # and the arc from the ego through it is the circle itself (2 y / d^2 = 1 / R)
    nxt = track(_ego(10.0), _circle_plan(20.0, 10.0), DT, TrackerLimits(), curvature_now=0.0)
    assert nxt.speed == pytest.approx(10.0, abs=1e-3)
    # 1 m along a 20 m circle: x = R sin(1/R), y = R (1 - cos(1/R)), yaw 1/R
    assert nxt.x == pytest.approx(20 * math.sin(0.05), abs=1e-3)
    assert nxt.y == pytest.approx(20 * (1 - math.cos(0.05)), abs=1e-4)
    assert nxt.yaw == pytest.approx(0.05, abs=1e-4)


def _line_plan(angle: float, speed: float) -> PlanOutput:
    """20 poses on the straight line from the ego at `angle` to its heading, at constant speed."""
    s = speed * DT * np.arange(1, 21)
    return PlanOutput(np.stack([s * math.cos(angle), s * math.sin(angle), np.full(20, angle)], -1))


@pytest.mark.parametrize("speed, aim_m", [(10.0, 6.0), (20.0, 12.0), (2.0, 3.0)])
def test_pursuit_aims_0_6_s_of_the_speed_along_the_plan_and_3_m_at_least(speed, aim_m):
    # a plan that leaves at 0.1 rad: the aim point aim_m along it is (aim cos a, aim sin a), and the
    # arc through it has curvature 2 y / d^2 = 2 sin(a) / aim (10 m ahead, the first lookahead of
    # 1 s, steered 0.6 times as hard at 10 m/s: a perturbed start turned back too late)
    angle = 0.1
    nxt = track(_ego(speed), _line_plan(angle, speed), DT, TrackerLimits(), curvature_now=0.0)
    ds = 0.5 * (speed + nxt.speed) * DT
    assert nxt.yaw / ds == pytest.approx(2.0 * math.sin(angle) / aim_m, rel=1e-6)
    assert TrackerLimits().lookahead_s == 0.6 and TrackerLimits().min_lookahead_m == 3.0


@pytest.mark.parametrize("speed", [0.2, 0.5, 1.0])
def test_a_creeping_plan_shorter_than_the_lookahead_is_steered_at_its_own_curvature(speed):
    # at 0.5 m/s the plan is 1 m long and the lookahead 3 m: the path goes on along the plan's
    # circle, so pursuit steers 1 / R (going on straight gave 0.55 / R)
    radius = 8.0
    nxt = track(_ego(speed), _circle_plan(radius, speed), DT, TrackerLimits(), curvature_now=1.0 / radius)
    ds = 0.5 * (speed + nxt.speed) * DT
    assert nxt.yaw / ds == pytest.approx(1.0 / radius, rel=1e-3)


def test_terminal_curvature_follows_the_plans_end_and_ignores_a_stop():
    _, arc = plan_path(_circle_plan(10.0, 5.0))
    assert terminal_curvature(_circle_plan(10.0, 5.0), arc, 0.3) == pytest.approx(0.1, rel=1e-3)  # chords
    assert terminal_curvature(_circle_plan(2.0, 5.0), arc, 0.3) == pytest.approx(0.3)  # clipped to the limit
    # a turn that ends straight: the second second has no heading change, so neither has the way on
    s = 0.5 * np.arange(1, 21)
    yaw = np.where(np.arange(20) < 10, 0.02 * np.arange(1, 21), 0.2)
    exit_turn = PlanOutput(np.stack([s, np.zeros(20), yaw], -1))
    assert terminal_curvature(exit_turn, plan_path(exit_turn)[1], 0.3) == pytest.approx(0.0, abs=1e-12)
    stop = PlanOutput(np.stack([np.full(20, 0.1), np.zeros(20), np.full(20, 0.5)], -1))  # 0.1 m, turned
    assert terminal_curvature(stop, plan_path(stop)[1], 0.3) == 0.0


def test_pursuit_curvature_by_hand():
    assert pursuit_curvature(np.array([4.0, 2.0])) == pytest.approx(2 * 2.0 / 20.0)
    assert pursuit_curvature(np.array([5.0, -1.0])) == pytest.approx(-2.0 / 26.0)
    assert pursuit_curvature(np.array([-1.0, 2.0])) > 0.3  # behind and left: the tightest left turn
    assert pursuit_curvature(np.zeros(2)) == 0.0


def test_a_faster_plan_accelerates_within_the_jerk_limit():
    # the plan runs at 12 m/s, the ego at 10: reaching the plan's 1 s point asks 4 m/s2, the jerk
    # limit allows 10 m/s3 * 0.1 s = 1 m/s2 from rest, so the ego gains 0.1 m/s
    straight = PlanOutput(np.stack([12.0 * DT * np.arange(1, 21), np.zeros(20), np.zeros(20)], -1))
    assert plan_progress(straight, DT, 1.0) == pytest.approx(12.0)
    nxt = track(_ego(10.0), straight, DT, TrackerLimits(), curvature_now=0.0)
    assert nxt.speed == pytest.approx(10.1)
    assert nxt.accel == pytest.approx(1.0)
    assert nxt.x == pytest.approx(0.5 * (10.0 + 10.1) * DT)
    # already accelerating at 1.5 m/s2: capped at the 2 m/s2 limit
    assert track(_ego(10.0, 1.5), straight, DT, TrackerLimits(), 0.0).accel == pytest.approx(2.0)


def _drifting_stop_plan() -> PlanOutput:
    """A stop plan as the heatmap models make them: the poses drift 0.3 m sideways over 2 s with
    5 cm of forward jitter, heading straight on, and end 2 cm ahead at 1 s."""
    x = np.tile([0.05, -0.05], 10)
    x[9] = 0.02
    return PlanOutput(np.stack([x, np.linspace(0.03, 0.3, 20), np.zeros(20)], -1))


def test_progress_along_heading_ignores_sideways_drift_and_jitter():
    drift = _drifting_stop_plan()
    assert plan_progress(drift, DT, 1.0) > 0.6  # the arc: drift and jitter summed
    assert plan_progress_along_heading(drift, DT, 1.0) == pytest.approx(0.02)  # the jitter cancels
    # on a circle, the sum of the chords, 2 R sin(ds / 2R) a step
    assert plan_progress_along_heading(_circle_plan(10.0, 8.0), DT, 1.0) == pytest.approx(10 * 20.0 * math.sin(0.04))
    straight = PlanOutput(np.stack([12.0 * DT * np.arange(1, 21), np.zeros(20), np.zeros(20)], -1))
    assert plan_progress_along_heading(straight, DT, 1.0) == pytest.approx(12.0)
    # sideways at the ego's speed is no progress: it brakes as for a stop (jerk-limited from 0)
    sideways = PlanOutput(np.stack([np.zeros(20), 0.5 * DT * np.arange(1, 21), np.zeros(20)], -1))
    assert track(_ego(0.6), sideways, DT, TrackerLimits(), 0.0, along_heading=True).accel == pytest.approx(-1.0)


def test_a_drifting_stop_plan_creeps_under_the_arc_and_stops_along_heading():
    def settle(along_heading: bool) -> float:
        ego = _ego(0.65)
        for _ in range(30):
            ego = track(ego, _drifting_stop_plan(), DT, TrackerLimits(), 0.0, along_heading=along_heading)
        return ego.speed

    assert settle(True) == pytest.approx(0.02, abs=0.01)  # the plan's own 2 cm in its first second
    assert settle(False) == pytest.approx(plan_progress(_drifting_stop_plan(), DT, 1.0), abs=0.05)  # v = s_plan(1 s)


def test_a_stop_plan_brakes_up_to_the_limit_and_never_reverses():
    stop = PlanOutput(np.zeros((20, 3)))
    ego = _ego(3.0)
    speeds, accels = [], []
    for _ in range(30):
        ego = track(ego, stop, DT, TrackerLimits(), 0.0)
        speeds.append(ego.speed)
        accels.append(ego.accel)
    assert min(accels) >= -6.0 - 1e-9
    assert accels[0] == pytest.approx(-1.0)  # the brake builds up at 10 m/s3
    assert speeds[-1] == 0.0 and min(speeds) >= 0.0
    assert all(b <= a for a, b in zip(speeds, speeds[1:]))


def test_random_plans_never_break_the_limits():
    rng = np.random.default_rng(0)
    limits = TrackerLimits()
    ego = _ego(8.0)
    kappa = 0.0
    for _ in range(300):
        waypoints = np.cumsum(rng.normal([1.0, 0.0, 0.0], [1.5, 1.5, 0.3], (20, 3)), 0)  # wild plans
        nxt = track(ego, PlanOutput(waypoints), DT, limits, kappa)
        accel = (nxt.speed - ego.speed) / DT
        assert accel == pytest.approx(nxt.accel)
        assert -limits.max_brake_mps2 - 1e-9 <= accel <= limits.max_accel_mps2 + 1e-9
        assert abs(accel - ego.accel) <= limits.max_jerk_mps3 * DT + 1e-9 or nxt.speed == 0.0
        ds = 0.5 * (ego.speed + nxt.speed) * DT
        if ds > 1e-6:
            new_kappa = math.remainder(nxt.yaw - ego.yaw, 2 * math.pi) / ds
            assert abs(new_kappa) <= limits.max_curvature_per_m + 1e-9
            assert abs(new_kappa - kappa) <= limits.max_curvature_rate_per_m_s * DT + 1e-9
            kappa = new_kappa
        ego = nxt


def _polyline_plan(segments: list[tuple[float, float]]) -> PlanOutput:
    """20 poses 1 m apart (10 m/s) along straight segments of (length m, heading rad) from the ego."""
    points, heading = [np.zeros(2)], []
    for length, angle in segments:
        for _ in range(int(length)):
            points.append(points[-1] + np.array([math.cos(angle), math.sin(angle)]))
            heading.append(angle)
    xy = np.array(points[1:21])
    return PlanOutput(np.concatenate([xy, np.array(heading[:20])[:, None]], -1))


def _steered(plan: PlanOutput, limits: TrackerLimits) -> float:
    nxt = track(_ego(10.0), plan, DT, limits, curvature_now=0.0)
    return nxt.yaw / (0.5 * (10.0 + nxt.speed) * DT)


def test_anticipation_steers_the_farther_arc_where_it_turns_the_same_way_harder():
    # straight for 4 m, then 0.3 rad to the left: at 10 m/s the arcs aim 6 m and 10 m along, at
    # (4 + 2 cos a, 2 sin a) and (4 + 6 cos a, 6 sin a); the farther one turns harder
    a = 0.3
    plan = _polyline_plan([(4, 0.0), (16, a)])
    near, far = (pursuit_curvature(np.array([4 + d * math.cos(a), d * math.sin(a)])) for d in (2.0, 6.0))
    assert 0 < near < far
    assert _steered(plan, TrackerLimits()) == pytest.approx(near, rel=1e-6)
    assert _steered(plan, TrackerLimits(anticipation_s=1.0)) == pytest.approx(far, rel=1e-6)


@pytest.mark.parametrize("segments", [
    [(3, -0.3), (17, 0.0)],  # turning back early, then straight: the nearer arc is the harder one
    [(6, 0.1), (14, -0.4)],  # left, then right: the two arcs turn opposite ways
])
def test_anticipation_keeps_the_nearer_arc_where_it_is_harder_or_the_other_turns_away(segments):
    plan = _polyline_plan(segments)
    plain = _steered(plan, TrackerLimits())
    assert plain != 0.0
    assert _steered(plan, TrackerLimits(anticipation_s=1.0)) == pytest.approx(plain, rel=1e-12)


@pytest.mark.parametrize("field, value", [("max_accel_mps2", 0.0), ("lookahead_s", float("nan")),
                                          ("max_jerk_mps3", -1.0), ("speed_horizon_s", 3.0),
                                          ("anticipation_s", 0.5)])
def test_bad_limits_are_refused_with_their_name(field, value):
    with pytest.raises(TrackerConfigError, match=field):
        TrackerLimits(**{field: value})


def test_reference_planners_are_landed_on_and_learned_ones_tracked():
    assert sim.follows_plan_exactly(LogPlanner()) and sim.follows_plan_exactly(ExpertPlanner())
    assert sim.SimConfig().ego_model is sim.EgoModel.TRACKER

    class Straight:
        name = "straight"

        def reset(self, scene):
            pass

        def plan(self, obs):  # 15 m/s from an ego logged at 10 m/s: a jump the tracker smooths
            return PlanOutput(np.stack([1.5 * np.arange(1, 21), np.zeros(20), np.zeros(20)], -1))

    assert not sim.follows_plan_exactly(Straight())
    scene = straight_scene()
    tracked = [r.ego.speed for r in sim.run(scene, Straight(), None, sim.SimConfig(num_steps=12))]
    landed = [r.ego.speed for r in sim.run(scene, Straight(), None,
                                           sim.SimConfig(num_steps=12, ego_model=sim.EgoModel.WAYPOINT))]
    assert landed[1] == pytest.approx(min(15.0, 10.0 + 0.4))  # the waypoint model's 4 m/s2
    assert np.diff(tracked).max() <= 0.2 + 1e-9  # the tracker's 2 m/s2
    assert tracked[-1] > tracked[0]
    # the heading option drives the same straight plan the same way, and still lands the log
    heading = sim.SimConfig(num_steps=12, ego_model=sim.EgoModel.TRACKER_HEADING)
    assert [r.ego.speed for r in sim.run(scene, Straight(), None, heading)] == pytest.approx(tracked)
    logged = [(r.ego.x, r.ego.y) for r in sim.run(scene, LogPlanner(), None, heading)]
    assert np.allclose(logged, np.stack([scene.ego.x, scene.ego.y], -1)[10:10 + len(logged)])


def test_a_replay_state_carries_the_logged_acceleration():
    scene = straight_scene()
    speed = scene.ego.speed.copy()
    speed[10] = speed[9] + 0.3
    scene = scene.replace(ego=scene.ego.__class__(scene.ego.x, scene.ego.y, scene.ego.yaw, speed))
    assert sim.initial_state(scene, sim.SimConfig()).accel == pytest.approx(3.0)
