"""M3's target (issue 18): 0 beyond a stop line the log stops at for a red light, and negative
values along the way to a goal, on hand-built scenes whose values can be checked by hand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from planner_core.bev.frame import BevConfig
from planner_core.bev.red_light_zone import binding_stop_lines
from planner_core.bev.swept_negatives import swept_distances_m
from planner_core.bev.targets import TARGET_CONFIGS, Composition, TargetBuilder, TargetError, loss_region_of
from planner_core.world.scene import LightState
from tests.handmade import straight_scene

M2D, M3 = TARGET_CONFIGS["M2d"], TARGET_CONFIGS["M3"]
BEV = BevConfig()


def targets_at(scene, t, *configs):
    builder = TargetBuilder(scene)
    frame = BEV.frame(scene.ego.pose(t))
    return frame, [builder.build(t, frame, None, c) for c in configs]


def pixel_x(frame) -> np.ndarray:
    rows, cols = np.indices(BEV.shape)
    return frame.pixel_to_world(np.stack([rows, cols], -1).astype(np.float64))[..., 0]


# --- red lights -----------------------------------------------------------------------------------
# straight_scene(with_light=True): lane 1 eastwards, its stop line across it at x = 200 m under
# light 0, red throughout; the ego (4.8 m long, 10 m/s from x = 0) is at x = t m at step t.


def test_beyond_a_red_line_the_log_stops_at_the_target_is_zero_and_unchanged_before_it():
    scene = straight_scene(num_steps=241, with_light=True)
    t = 170  # bumper at 172.4 m, the line 27.6 m on; at t + 2 s the bumper is at 192.4 m, short of it
    assert binding_stop_lines(scene, t, 20).tolist() == [True]
    frame, (m2d, m3) = targets_at(scene, t, M2D, M3)
    beyond = pixel_x(frame) > 200.0 - 2.4  # a goal there puts the front bumper past the line
    np.testing.assert_array_equal(m3.red_zone, beyond)
    assert beyond.sum() > 1000 and (~beyond).sum() > 1000
    assert (m3.heatmap[beyond] == 0).all() and (m2d.heatmap[beyond] > 0).all()
    np.testing.assert_array_equal(m3.heatmap[~beyond], m2d.heatmap[~beyond])
    assert (m3.loss_weight[beyond] == 1).all()  # no longer the relaxed 0.5 plateau
    assert not m2d.red_zone.any()


def test_a_green_light_or_a_log_that_crosses_leaves_the_target_as_m2d_has_it():
    scene = straight_scene(num_steps=241, with_light=True)
    lights = scene.light_states.copy()
    lights[:, 0] = LightState.GREEN
    cases = {
        "green": (scene.replace(light_states=lights), 170),
        "the log's bumper is past the line at t + 2 s (200.4 m)": (scene, 178),
        "the line is beyond the 30 m path": (scene, 160),
    }
    for name, (s, t) in cases.items():
        _, (m2d, m3) = targets_at(s, t, M2D, M3)
        assert not m3.red_zone.any(), name
        np.testing.assert_array_equal(m3.heatmap, m2d.heatmap, err_msg=name)


# --- swept negatives ------------------------------------------------------------------------------


def test_a_slow_leader_marks_the_way_through_it_but_a_leader_at_the_egos_speed_does_not():
    t = 10  # the ego at x = 10 m, its logged goal 20 m on at x = 30 m
    slow = straight_scene(agents=[(22.0 - 3.0 * 1.0, 0.0, 0.0, 3.0)])  # 12 m ahead at t, 3 m/s
    frame, (m2d, m3) = targets_at(slow, t, M2D, M3)
    goal_beyond = tuple(int(v) for v in np.round(frame.world_to_pixel(np.array([36.0, 0.0]))))
    # at t + 2 s the leader's box ends at 28 + 2 = 30 m: the goal 36 m on is 6 m clear of it (M2d), but
    # driving there in a straight line the ego reaches 22.6 m after 0.6 s, where the leader is then
    assert m2d.negative[goal_beyond] == 0 and m2d.heatmap[goal_beyond] == 0.5
    assert m3.negative[goal_beyond] == pytest.approx(1.0) and m3.heatmap[goal_beyond] == 0.0
    same_speed = straight_scene(agents=[(18.0 - 10.0 * 1.0, 0.0, 0.0, 10.0)])  # 8 m ahead at t, 10 m/s
    frame, (m2d, m3) = targets_at(same_speed, t, M2D, M3)
    # a goal short of the leader's rear at t + 2 s (36 m) is reached without catching it up; one
    # beyond it needs more speed than the leader's, and the way there runs through it
    short = pixel_x(frame) < 36.0
    np.testing.assert_array_equal(m3.negative[short], m2d.negative[short])
    far = tuple(int(v) for v in np.round(frame.world_to_pixel(np.array([48.0, 0.0]))))  # 8 m past its front
    assert m2d.negative[far] == 0 and m3.negative[far] == pytest.approx(1.0)


def test_a_crossing_car_marks_the_goals_whose_way_it_crosses():
    t = 10
    # a car crossing the lane northwards at 10 m/s, at (20, 0) 1 s after t: where the ego heading for
    # its logged goal (30, 0) is at that moment; 2 s after t it is 10 m to the left, at (20, 10)
    crossing = straight_scene(agents=[(20.0, -20.0, np.pi / 2, 10.0)])
    frame, (m2d, m3) = targets_at(crossing, t, M2D, M3)
    goal = m3.goal_pixel
    assert m2d.negative[goal] == 0 and m3.negative[goal] == pytest.approx(1.0)
    near_goal = tuple(int(v) for v in np.round(frame.world_to_pixel(np.array([15.0, 0.0]))))
    assert m3.negative[near_goal] == 0  # the ego would be at 12.5 m when the car crosses at 20 m
    (r0, c0, r1, c1), patch = loss_region_of(M3, BEV)
    np.testing.assert_array_equal(m3.negative[~patch], m2d.negative[~patch])  # only the loss region changes
    assert m3.heatmap[goal] < m2d.heatmap[goal]


def test_with_the_egos_length_the_way_behind_a_queued_car_is_marked_where_the_egos_front_would_reach_it():
    """intersection-0008's collision (README, "M3"): the ego creeps towards a car queued at a red
    light with its goal about a metre ahead. The goal is the ego's centre, so M3's target leaves a
    goal that puts the ego's front into the car's rear 2 m from the box, beyond the swept cut
    (1 m), under only the end-point kernel; with the ego's length the box reaches back 2.4 m along
    the ego's heading and that goal gets the whole kernel, the logged one stays high and the next
    lane is as before."""
    t = 10  # the ego (4.8 m) stands at x = 0; a standing 4 x 2 m car centred at x = 6 m: its rear 1.6 m ahead
    queue = straight_scene(ego_speed=0.0, agents=[(6.0, 0.0, 0.0, 0.0)])
    with_length = dataclasses.replace(M3, ego_length_negatives=True)
    frame, (m3, grown) = targets_at(queue, t, M3, with_length)
    creep = tuple(int(v) for v in np.round(frame.world_to_pixel(np.array([2.0, 0.0]))))
    x = frame.pixel_to_world(np.array(creep, np.float64))[0]
    assert x + 2.4 > 4.0 and 4.0 - x > M3.conflict_m  # the ego's front inside the car, its centre beyond the cut
    assert m3.negative[creep] == pytest.approx(np.exp(-(4.0 - x) ** 2 / 2.0), rel=1e-5)  # end point, sigma 1 m
    assert m3.heatmap[creep] > 0.4
    assert grown.negative[creep] == 1.0  # the whole kernel: the heatmap there is the logged goal's positive alone
    assert grown.heatmap[creep] == pytest.approx(0.5 * grown.positive[creep], abs=1e-6)
    assert grown.heatmap[creep] < m3.heatmap[creep] - 0.3
    logged = grown.goal_pixel  # the ego's own position: 1.6 m short of the grown box
    assert grown.heatmap[logged] > 0.8 and m3.heatmap[logged] > 0.8
    rows, cols = np.indices(BEV.shape)
    world = frame.pixel_to_world(np.stack([rows, cols], -1).astype(np.float64))
    beside = (np.abs(world[..., 1] - 3.5) < 0.3) & (np.abs(world[..., 0] - 5.5) < 1.1)  # the next lane, beside the car
    assert beside.sum() == 5
    np.testing.assert_allclose(grown.negative[beside], m3.negative[beside])
    assert (grown.negative >= m3.negative - 1e-6).all()  # the body holds the centre: never less marked


def test_swept_distance_by_hand():
    scene = straight_scene(agents=[(40.0, 5.0, 0.0, 0.0)])  # a parked 4 x 2 m box at (40, 5)
    t = 10
    frame = BEV.frame(scene.ego.pose(t))
    row, col = (int(v) for v in np.round(frame.world_to_pixel(np.array([50.0, 10.0]))))  # the goal (50, 10)
    box = (row, col, row + 1, col + 1)
    corners = TargetBuilder(scene)._corners[t:t + 21]
    end, along = swept_distances_m(frame, box, corners, scene.agents.valid[t:t + 21], 20)
    # the goal (50, 10): the box spans x 38..42, y 4..6; from (10, 0) the ego is at (10 + 2k, 0.5k)
    # at step t + k, so at the sampled k = 14 at (38, 7), 1 m above the box (k = 12: (34, 6), 4 m
    # short of it; k = 16: (42, 8), 2 m above); the end point is 8 m right of the box, 4 m above
    assert end[0, 0, 0] == pytest.approx(np.hypot(8.0, 4.0))
    assert along[0, 0, 0] == pytest.approx(1.0)


def test_the_points_ahead_are_measured_only_where_they_can_come_within_the_bound():
    """exact_within_m skips the ego's points ahead where its centre is too far for them to matter:
    over the whole loss region, with agents ahead, beside and crossing, every distance up to the
    bound equals the unbounded one, every larger one is still larger than the bound and no nearer
    than the truth, and the bound does skip work (some centre distances are reported)."""
    scene = straight_scene(agents=[(14.0, 0.0, 3.0, 0.0), (25.0, 3.5, 0.0, 0.0), (30.0, -6.0, 0.0, 4.0)])
    t, reach, bound = 10, 2.4, 3.0
    frame = BEV.frame(scene.ego.pose(t))
    box = loss_region_of(M3, BEV)[0]
    corners, valid = TargetBuilder(scene)._corners[t:t + 21], scene.agents.valid[t:t + 21]
    truth = swept_distances_m(frame, box, corners, valid, 20, reach)
    centre = swept_distances_m(frame, box, corners, valid, 20)
    bounded = swept_distances_m(frame, box, corners, valid, 20, reach, exact_within_m=bound)
    for exact, fast, only_centre in zip(truth, bounded, centre):
        close = exact <= bound
        assert close.any() and (~close).any()
        np.testing.assert_allclose(fast[close], exact[close])
        assert (fast[~close] > bound).all() and (fast[~close] >= exact[~close] - 1e-9).all()
        assert ((fast > exact + 1e-6) & (fast == only_centre)).any()


def test_the_m3_options_need_a_road_to_lower():
    with pytest.raises(TargetError, match="stop_at_red, swept_negatives and ego_length_negatives need the road_and_agents composition"):
        dataclasses.replace(TARGET_CONFIGS["M2a"], stop_at_red=True)
    with pytest.raises(TargetError, match="conflict_m must lie in"):
        dataclasses.replace(M3, conflict_m=0.0)
    assert M3.composition is Composition.ROAD_AND_AGENTS and not (M2D.stop_at_red or M2D.swept_negatives)
