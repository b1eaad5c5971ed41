"""Driving metrics, events and verdicts on hand-built scenes with outcomes a person can check."""

import dataclasses

import numpy as np
import pytest

from planner_core import metrics as M
from planner_core import simulation as sim
from planner_core.models.log import LogPlanner
from planner_core.world.scene import LightState
from tests.handmade import straight_scene

START, END = 10, 160  # the closed loop's log steps on a 181-step scene


def log_run(scene):
    return sim.run_scene(scene, LogPlanner(), sim.SimConfig())


def kinds(events):
    return [e.kind for e in events]


def hand_rollout(scene, x, y, yaw=None, speed=None, **kw):
    t = np.arange(START, END + 1)
    yaw = np.zeros_like(x) if yaw is None else yaw
    speed = np.full_like(x, 10.0) if speed is None else speed
    return M.Rollout.from_log_agents(scene, t, x, y, yaw, speed, **kw)


def test_driving_into_a_stopped_car_is_a_front_at_fault_collision_at_the_expected_step():
    # ego front x + 2.4 (x = t m) meets the car's rear 50 - 2 first at t = 46
    scene = straight_scene(agents=[(50.0, 0.0, 0.0, 0.0)])
    run = log_run(scene)
    (c,) = run.result.collisions
    assert (c.t, c.type, c.at_fault, c.agent_id) == (46, M.CollisionType.FRONT, True, 0)
    collision_events = [e for e in run.events if e.kind is M.EventKind.COLLISION]
    assert [(e.t, e.agent_id, e.level) for e in collision_events] == [(46, 0, M.EventLevel.ERROR)]  # once per agent
    assert not run.result.passed
    assert run.result.failures[0].reason is M.FailReason.AT_FAULT_COLLISION and run.result.failures[0].t == 46
    assert run.result.score == 0.0


def test_a_car_hitting_the_ego_from_behind_is_rear_and_not_at_fault():
    # follower front -18 + 1.5 t reaches the ego's rear t - 2.4 first at t = 32
    scene = straight_scene(agents=[(-20.0, 0.0, 0.0, 15.0)])
    run = log_run(scene)
    (c,) = run.result.collisions
    assert (c.t, c.type, c.at_fault) == (32, M.CollisionType.REAR, False)
    assert run.result.passed and run.result.num_rear_collisions == 1


def test_a_side_swipe_is_a_side_collision():
    # a car alongside in lane 2 drifting right at 0.5 m/s into the ego's left side
    scene = straight_scene(agents=[(0.0, 4.0, -0.05, 10.0)])
    run = log_run(scene)
    (c,) = run.result.collisions
    assert c.type is M.CollisionType.SIDE and c.at_fault
    assert 38 <= c.t <= 44


def test_a_stopped_ego_is_not_at_fault():
    scene = straight_scene(agents=[(40.0, 0.0, np.pi, 10.0)])  # oncoming car in the ego's lane
    x = np.full(END - START + 1, 20.0)
    r = hand_rollout(scene, x, np.zeros_like(x), speed=np.zeros_like(x))
    (c,) = M.collisions(r)
    assert c.type is M.CollisionType.FRONT and not c.at_fault


def test_leaving_the_road_is_off_road_at_the_expected_step():
    # drivable strip y >= -1.75; right corners at y - 0.95; y = -0.06 (t - 10): 0.34 m out at t = 29, 0.28 at 28
    scene = straight_scene()
    t = np.arange(START, END + 1)
    r = hand_rollout(scene, t.astype(float), -0.06 * (t - START))
    off = M.compute_metric("off_road_m", scene, r)
    assert off.values[18] == pytest.approx(0.28) and off.values[19] == pytest.approx(0.34)
    events = [e for e in M.rollout_events(scene, r) if e.kind is M.EventKind.OFF_ROAD]
    assert [e.t for e in events] == [29]
    result = M.evaluate_rollout(scene, r)
    assert (M.FailReason.OFF_ROAD, 29) in [(f.reason, f.t) for f in result.failures]
    assert not result.drivable_compliant and result.score == 0.0


def test_drifting_far_from_the_route_is_off_route_unless_in_the_lane_beside_it():
    scene = straight_scene()  # the route is lane 1 (y = 0); lane 2 beside it, its way, spans y 1.75..5.25
    t = np.arange(START, END + 1)

    def off_route_steps(y: np.ndarray) -> tuple[list[int], list[int]]:
        r = hand_rollout(scene, t.astype(float), y)
        events = [e.t for e in M.rollout_events(scene, r) if e.kind is M.EventKind.OFF_ROUTE]
        return events, [f.t for f in M.evaluate_rollout(scene, r).failures if f.reason is M.FailReason.OFF_ROUTE]

    assert off_route_steps(-0.045 * (t - START)) == ([99], [99])  # to the right: 4.005 m off at t = 99
    # to the left the ego is in lane 2 until it crosses its far line at 5.25 m (5.265 m at t = 127)
    assert off_route_steps(0.045 * (t - START)) == ([127], [127])
    np.testing.assert_array_equal(M.off_route(scene, hand_rollout(scene, t.astype(float), np.full(len(t), 4.5))), False)


def test_crossing_a_red_stop_line_is_a_violation_and_a_green_one_is_not():
    # stop line at x = 200; the front bumper 1.5 t + 2.4 passes it between t = 131 and 132
    red = straight_scene(ego_speed=15.0, with_light=True)
    run = log_run(red)
    assert [(e.kind, e.t) for e in run.events] == [(M.EventKind.RED_LIGHT, 132)]
    assert [(f.reason, f.t) for f in run.result.failures] == [(M.FailReason.RED_LIGHT, 132)]
    green = red.replace(light_states=np.full_like(red.light_states, LightState.GREEN))
    run = log_run(green)
    assert run.events == () and run.result.passed


def test_stuck_after_five_seconds_while_the_log_moves():
    scene = straight_scene()
    t = np.arange(START, END + 1)
    x = np.minimum(t, 30).astype(float)  # stops at x = 30 at t = 30
    speed = np.where(t < 30, 10.0, 0.0)
    r = hand_rollout(scene, x, np.zeros_like(x), speed=speed)
    stuck = [e for e in M.rollout_events(scene, r) if e.kind is M.EventKind.STUCK]
    assert [e.t for e in stuck] == [30 + 50]  # the 51st step under 0.5 m/s: 5.1 s > 5 s


def test_goal_jump_event_when_the_goal_moves_more_than_four_metres():
    scene = straight_scene()
    t = np.arange(START, END + 1)
    goal = np.stack([t + 20.0, np.zeros(len(t))], -1)
    goal[60 - START:, 1] = 4.5  # jumps sideways at t = 60
    r = hand_rollout(scene, t.astype(float), np.zeros(len(t)), goal_world=goal, goal_valid=np.ones(len(t), bool))
    assert [(e.kind, e.t) for e in M.rollout_events(scene, r)] == [(M.EventKind.GOAL_JUMP, 60)]


def test_closed_loop_score_equals_the_hand_computed_value():
    # half the log's progress at a constant 5 m/s, no agents, no discomfort:
    # multipliers 1 (ratio 0.5 >= 0.2); (5 * 0.5 + 5 * 1 + 2 * 1) / 12
    scene = straight_scene()
    t = np.arange(START, END + 1)
    r = hand_rollout(scene, START + 0.5 * (t - START), np.zeros(len(t)), speed=np.full(len(t), 5.0))
    result = M.evaluate_rollout(scene, r)
    assert result.progress_ratio == pytest.approx(0.5)
    assert result.comfortable and result.min_ttc_s == M.TTC_HORIZON_S
    assert result.score == pytest.approx(9.5 / 12)
    assert [f.reason for f in result.failures] == [M.FailReason.INSUFFICIENT_PROGRESS]  # lane following needs 80%
    assert M.closed_loop_score(True, True, 1.0, 5.0, True) == 0.0
    assert M.closed_loop_score(False, True, 0.1, 5.0, True) == 0.0  # not making progress
    assert M.closed_loop_score(False, True, 1.0, 0.5, False) == pytest.approx(5 / 12)


def test_time_to_collision_at_constant_velocity():
    # the ego (front bumper at 2.4) at 10 m/s, a stopped car with its rear at 20.4: gap 18 m -> TTC 1.8 s
    scene = straight_scene(agents=[(1000.0, 0.0, 0.0, 0.0)])
    r = hand_rollout(scene, np.full(151, 0.0), np.zeros(151))
    r = dataclasses.replace(r, agents=dataclasses.replace(r.agents, x=np.full((151, 1), 22.4)))
    ttc = M.time_to_collision(scene, r)
    assert ttc.values[0] == pytest.approx(1.8) and ttc.valid.all()


def brute_force_ttc(r):
    """time_to_collision's definition, every pair of boxes at every look-ahead step tested."""
    from planner_core.world.geometry import box_corners, boxes_overlap

    taus = np.arange(1, round(M.TTC_HORIZON_S / r.dt) + 1) * r.dt
    out = np.full(r.num_steps, M.TTC_HORIZON_S)
    for k in range(r.num_steps):
        now = boxes_overlap(box_corners(r.x[k], r.y[k], r.yaw[k], r.length, r.width)[None],
                            box_corners(r.agents.x[k], r.agents.y[k], r.agents.yaw[k], r.agents.length[k], r.agents.width[k]))
        for tau in taus:
            ex, ey = r.x[k] + np.cos(r.yaw[k]) * r.speed[k] * tau, r.y[k] + np.sin(r.yaw[k]) * r.speed[k] * tau
            ax, ay = r.agents.x[k] + r.agents.vx[k] * tau, r.agents.y[k] + r.agents.vy[k] * tau
            ahead = np.cos(r.yaw[k]) * (ax - ex) + np.sin(r.yaw[k]) * (ay - ey) > 0
            hit = boxes_overlap(box_corners(ex, ey, r.yaw[k], r.length, r.width)[None],
                                box_corners(ax, ay, r.agents.yaw[k], r.agents.length[k], r.agents.width[k]))
            if (hit & r.agents.valid[k] & ~now & ahead).any():
                out[k] = tau
                break
    return out


@pytest.mark.parametrize("scene_id", ["follow-0003", "nudge-0001", "intersection-0002", "slowlead-0004"])
def test_time_to_collision_equals_the_brute_force_test_of_every_pair(scene_id):
    """The circle pre-filter skips only pairs that cannot overlap: the same TTC as testing every
    pair, on logged drives moved sideways and sped up so that agents come close."""
    from planner_core.sources import load_scene

    scene = load_scene(scene_id)
    base = log_run(scene).rollout
    for lateral, speedup in ((0.0, 1.0), (1.5, 1.6), (-2.5, 2.5)):
        r = dataclasses.replace(base, x=base.x - lateral * np.sin(base.yaw), y=base.y + lateral * np.cos(base.yaw),
                                speed=base.speed * speedup)
        np.testing.assert_array_equal(M.time_to_collision(scene, r).values, brute_force_ttc(r))


def test_per_step_metrics_are_finite_where_valid_and_named():
    scene = straight_scene(agents=[(60.0, 3.5, 0.0, 10.0)])
    run = sim.run(scene, LogPlanner(), None, sim.SimConfig(num_steps=5))
    records = list(run)
    m = records[-1].metrics
    assert isinstance(m, M.StepMetrics)
    assert m.speed_mps == pytest.approx(10.0) and m.accel_mps2 == pytest.approx(0.0)
    assert m.progress_m == pytest.approx(4.0) and m.route_distance_m == pytest.approx(0.0)
    assert m.min_agent_distance_m == pytest.approx(np.hypot(60.0, 3.5))
    assert np.isnan(records[0].metrics.accel_mps2)  # no previous step
    assert set(M.StepMetrics.__dataclass_fields__) <= set(M.STEP_METRICS)
    with pytest.raises(M.UnknownMetricError, match="unknown metric 'nope'; valid metrics: speed_mps"):
        M.compute_metric("nope", scene, M.Rollout.of_log(scene, np.arange(10, 20)))


def test_event_messages_are_one_line():
    with pytest.raises(ValueError, match="one line"):
        M.Event(M.EventKind.STUCK, 3, M.EventLevel.WARN, "two\nlines")
    e = M.Event(M.EventKind.COLLISION, 46, M.EventLevel.ERROR, "front collision with agent 0", 0)
    assert str(e) == "[collision] step 46: front collision with agent 0"


@pytest.mark.parametrize("scene_id, reasons", [
    ("follow-0000", [M.FailReason.INSUFFICIENT_PROGRESS]),
    ("lanechange-0000", [M.FailReason.NOT_IN_TARGET_LANE]),
    ("intersection-0000", [M.FailReason.NO_JUNCTION_EXIT]),
    ("nudge-0000", [M.FailReason.STUCK, M.FailReason.NOT_PAST_OBSTACLE]),
])
def test_an_ego_that_never_moves_fails_each_category_for_its_own_reason(scene_id, reasons):
    from planner_core.sources import load_scene

    scene = load_scene(scene_id)
    t = np.arange(START, END + 1)
    n = len(t)
    e = scene.ego
    r = M.Rollout.from_log_agents(scene, t, np.full(n, e.x[START]), np.full(n, e.y[START]), np.full(n, e.yaw[START]),
                                  np.zeros(n))
    result = M.evaluate_rollout(scene, r)
    assert [f.reason for f in result.failures] == reasons
    assert result.failures[-1].t == END  # end-of-scene rules report the last step
    if M.FailReason.STUCK in reasons:
        assert result.failures[0].t == START + 50  # 5.1 s under 0.5 m/s
