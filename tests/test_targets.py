"""Ground-truth heatmaps against hand-computed pixels, and their invariants over random scenes.

Default grid: 128 x 128 px at 0.5 m/px, ego at column 32, row 64 heading along +col, its left
(+y) up (-row): the ego-frame point (x, y) is pixel (64 - 2 y, 32 + 2 x). The hand-made road
(tests/handmade.py) runs east along y in [-1.75, 5.25] m: lane 1 at y = 0, lane 2 at y = 3.5.
The ego drives lane 1 at `ego_speed` from x = 0, so at step t its goal (t + 20) lies 2 s *
ego_speed metres ahead on row 64.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from handmade import straight_lane, straight_scene
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner_core.bev.frame import BevConfig
from planner_core.bev.raster import Rasterizer
from planner_core.bev.targets import (
    TARGET_CONFIGS,
    Composition,
    LossRegion,
    PatchConfig,
    SigmaRule,
    TargetBuilder,
    TargetConfig,
    TargetError,
    TargetLoss,
    adaptive_sigma,
    box_kernels,
    build_target,
    build_target_from_raster,
    footprint_clearance_px,
    kernel_radius_px,
    splat_kernels,
    target_config,
)
from planner_core.world.geometry import box_corners, points_in_polygon
from planner_core.world.scene import EgoState, MapData, Route

BEV = BevConfig()
ROAD_ROWS = (54, 68)  # rows whose pixels lie wholly on the hand-made road: y from 5.0 down to -1.5 m
ALL = tuple(TARGET_CONFIGS.values())
ROAD_CONFIGS = (TARGET_CONFIGS["M2c"], TARGET_CONFIGS["M2d"])
GOAL_CONFIGS = (TARGET_CONFIGS["M2a"], TARGET_CONFIGS["M2b"])


def road_mask() -> np.ndarray:
    mask = np.zeros(BEV.shape, bool)
    mask[ROAD_ROWS[0]:ROAD_ROWS[1]] = True
    return mask


def px(x: float, y: float) -> tuple[int, int]:
    """The pixel of an ego-frame point on the default grid (exact for multiples of 0.5 m)."""
    return int(round(64 - 2 * y)), int(round(32 + 2 * x))


def target(scene, t: int, config: TargetConfig, road: np.ndarray | None = None, rotation: float = 0.0):
    frame = BEV.frame(scene.ego.pose(t), rotation)
    return build_target(scene, t, frame, road_mask() if road is None else road, config)


def with_sizes(scene, sizes: list[tuple[float, float]]):
    """The scene with agent i's box sized sizes[i] = (length, width) m at every step."""
    tracks = scene.agents
    length = np.broadcast_to(np.array([s[0] for s in sizes]), tracks.length.shape).copy()
    width = np.broadcast_to(np.array([s[1] for s in sizes]), tracks.width.shape).copy()
    return scene.replace(agents=dataclasses.replace(tracks, length=length, width=width))


# --- hand-computed pixels -----------------------------------------------------------------------


@pytest.mark.parametrize("config", ALL, ids=lambda c: c.name)
def test_goal_pixel_is_one(config):
    scene = straight_scene(ego_speed=10.0)  # goal 20 m ahead at t + 20
    tg = target(scene, 10, config)
    assert tg.goal_pixel == px(20.0, 0.0) == (64, 72)
    np.testing.assert_allclose(tg.goal_px, [64.0, 72.0], atol=1e-9)
    np.testing.assert_allclose(tg.goal_ego_m, [20.0, 0.0], atol=1e-9)
    assert tg.heatmap[64, 72] == 1.0 and tg.positive[64, 72] == 1.0
    assert tg.heatmap.max() == 1.0 and tg.heatmap.dtype == np.float32


def test_kernel_values_follow_the_gaussian_with_a_square_3_sigma_cut():
    k = splat_kernels(np.array([[20, 30]]), 2.0, (64, 64))
    assert kernel_radius_px(2.0) == 6
    assert k[20, 30] == 1.0
    assert k[20, 33] == pytest.approx(np.exp(-9 / 8))
    assert k[23, 34] == pytest.approx(np.exp(-25 / 8))
    assert k[26, 36] == pytest.approx(np.exp(-72 / 8))  # the square's corner is kept
    assert k[27, 30] == 0.0 and k[20, 37] == 0.0 and k[13, 30] == 0.0  # 7 px away: cut
    assert np.count_nonzero(k) == 13 * 13


def test_goal_pixel_rounds_the_sub_pixel_goal_half_up():
    scene = straight_scene(ego_speed=10.1)  # goal 20.2 m ahead: col 72.4
    tg = target(scene, 10, TARGET_CONFIGS["M2d"])
    assert tg.goal_px[1] == pytest.approx(72.4) and tg.goal_pixel == (64, 72)
    scene = straight_scene(ego_speed=10.125)  # 20.25 m: col 72.5 rounds up
    assert target(scene, 10, TARGET_CONFIGS["M2d"]).goal_pixel == (64, 73)


@pytest.mark.parametrize("config", ALL, ids=lambda c: c.name)
def test_road_pixel_beyond_3_sigma_of_every_kernel_is_base_or_zero(config):
    agent = (40.0, 3.5, 0.0, 5.0)  # lane 2, ahead: its kernel is 40 m ahead of the goal at t + 20
    scene = straight_scene(ego_speed=10.0, agents=[agent])
    tg = target(scene, 0, config)
    row, col = px(-10.0, 3.5)  # lane 2, behind the ego
    assert tg.road_mask[row, col] or config.composition is Composition.GOAL_ONLY
    expected = 0.5 if config.composition is Composition.ROAD_AND_AGENTS else 0.0
    assert tg.heatmap[row, col] == expected
    assert tg.positive[row, col] == 0.0 and tg.negative[row, col] == 0.0


@pytest.mark.parametrize("config", ROAD_CONFIGS, ids=lambda c: c.name)
def test_off_road_pixel_is_zero_even_under_the_goal_kernel(config):
    tg = target(straight_scene(ego_speed=10.0), 10, config)
    row, col = px(20.0, -2.5)  # the road ends at y = -1.75; 1.5 px of kernel is 5 px below the goal
    assert not tg.road_mask[row, col] and tg.positive[row, col] > 0.5 * np.exp(-25 / (2 * tg.sigma_px**2))
    assert tg.heatmap[row, col] == 0.0
    assert (tg.heatmap[~tg.road_mask] == 0).all()


@pytest.mark.parametrize("config", ROAD_CONFIGS, ids=lambda c: c.name)
def test_negative_kernel_is_one_on_the_box_and_falls_off_with_the_distance_from_it(config):
    """A 4 x 2 m car in lane 2 at x = 40 m at t + 20: its box spans x 38..42, y 2.5..4.5 (rows 55..59,
    cols 108..116); outside it the kernel is exp(-d^2 / 8) with d the distance in px (sigma 2 px)."""
    scene = straight_scene(ego_speed=10.0, agents=[(30.0, 3.5, 0.0, 5.0)])
    tg = target(scene, 0, config)
    assert config.negative_sigma_px == 2.0
    assert list(tg.negative_agents) == [0] and tuple(tg.negative_px[0]) == px(40.0, 3.5) == (57, 112)
    assert (tg.negative[56:59, 109:116] == 1.0).all() and (tg.heatmap[56:59, 109:116] == 0.0).all()
    assert tg.negative[px(43.0, 3.5)] == pytest.approx(np.exp(-4 / 8))  # 1 m = 2 px ahead of the front
    assert tg.negative[px(44.5, 3.5)] == pytest.approx(np.exp(-25 / 8))  # 5 px: inside the 3-sigma cut
    assert tg.negative[px(45.5, 3.5)] == 0.0 and tg.heatmap[px(45.5, 3.5)] == 0.5  # 7 px: cut
    assert tg.negative[px(40.0, 6.0)] == pytest.approx(np.exp(-9 / 8))  # 3 px beside it
    assert tg.negative[px(43.0, 5.5)] == pytest.approx(np.exp(-8 / 8))  # 2 px ahead and 2 px beside the corner
    assert tg.heatmap[px(43.0, 3.5)] == pytest.approx(0.5 - 0.5 * np.exp(-4 / 8))


def test_negative_kernels_are_sized_by_the_footprint():
    """A 4 x 2 m car at x = 10.25 m, y = 3.6 m and a 10 x 2.5 m truck at x = 35.25 m, y = 3.5 m, both
    standing: pixel centres inside the car's box (x 8.25..12.25, y 2.6..4.6) are 8 cols x 4 rows,
    inside the truck's (x 30.25..40.25, y 2.25..4.75) 20 cols x 5 rows, and all of them are 1."""
    scene = with_sizes(straight_scene(ego_speed=10.0, agents=[(10.25, 3.6, 0.0, 0.0), (35.25, 3.5, 0.0, 0.0)]),
                       [(4.0, 2.0), (10.0, 2.5)])
    tg = target(scene, 0, TARGET_CONFIGS["M2d"])
    car, truck = tg.negative[:, :px(20.0, 0.0)[1]], tg.negative[:, px(20.0, 0.0)[1]:]  # 15 m apart
    assert (car == 1.0).sum() == 8 * 4 and (truck == 1.0).sum() == 20 * 5
    assert tg.negative[px(30.5, 3.5)] == 1.0 and tg.negative[px(40.0, 3.5)] == 1.0  # both ends of the truck
    assert tg.negative[px(41.5, 3.5)] == pytest.approx(np.exp(-2.5**2 / 8))  # 1.25 m past its front
    assert truck.sum() > 2.0 * car.sum()
    # the kernel before, a Gaussian of sigma 3 px on the truck's centre pixel (57, 103), left its
    # ends 10 and 9 px away at 0 and exp(-81 / 18) = 0.011
    before = splat_kernels(np.array([[57, 103]]), 3.0, BEV.shape)
    assert before[px(30.5, 3.5)] == 0.0 and before[px(40.0, 3.5)] == pytest.approx(np.exp(-81 / 18))


def test_ego_length_negatives_grow_each_box_by_the_egos_half_length_along_its_heading():
    """A standing 4 x 2 m car in the ego's lane at x = 30.25 m (box x 28.25..32.25, y -1..1) and a
    4.8 m ego: a goal centre at x = 27 m puts the ego's front 1.15 m into the car. The paper's
    kernel leaves that goal at 0.5 - 0.5 exp(-2.5^2 / 8) (1.25 m = 2.5 px from the box); grown by
    2.4 m along the ego's heading, the box reaches back to x = 25.85 m and the goal is 0. Beside
    the car nothing changes: the kernel's fall-off there stays the ego's half width."""
    scene = straight_scene(ego_speed=5.0, agents=[(30.25, 0.0, 0.0, 0.0)])
    assert scene.ego.length == 4.8
    paper = target(scene, 0, TARGET_CONFIGS["M2d"])
    grown = target(scene, 0, dataclasses.replace(TARGET_CONFIGS["M2d"], ego_length_negatives=True))
    inside = px(27.0, 0.0)
    assert paper.negative[inside] == pytest.approx(np.exp(-2.5**2 / 8))
    assert paper.heatmap[inside] == pytest.approx(0.5 - 0.5 * np.exp(-2.5**2 / 8), abs=1e-6)
    assert grown.negative[inside] == 1.0 and grown.heatmap[inside] == 0.0
    assert grown.negative[px(25.0, 0.0)] == pytest.approx(np.exp(-1.7**2 / 8))  # 0.85 m behind the grown box
    assert grown.negative[px(35.0, 0.0)] == pytest.approx(np.exp(-0.7**2 / 8))  # and 0.35 m beyond its front
    for beside in (px(30.0, 2.0), px(30.0, 3.5)):  # 1 m beside the box, and the next lane's centre
        assert grown.negative[beside] == pytest.approx(paper.negative[beside])
    assert (grown.negative == 1.0).sum() == 18 * 5  # centres x 26..34.5, y -1..1 (edges included): 18 x 5
    assert grown.heatmap[px(10.0, 0.0)] == paper.heatmap[px(10.0, 0.0)] == 1.0  # the logged goal, 16 m back
    with pytest.raises(TargetError, match="ego_length_negatives need the road_and_agents composition"):
        dataclasses.replace(TARGET_CONFIGS["M2b"], ego_length_negatives=True)
    assert not any(c.ego_length_negatives for c in TARGET_CONFIGS.values())  # an option; off in every model


def test_box_kernel_of_a_turned_box_measures_the_distance_to_its_edges():
    # a 4 x 4 px square standing on a corner, centre (10, 24): FL, RL, RR, FR in (row, col)
    square = np.array([[[6.0, 24.0], [10.0, 20.0], [14.0, 24.0], [10.0, 28.0]]])
    k = box_kernels(square, 2.0, (32, 48))
    assert k[10, 24] == 1.0 and k[8, 22] == 1.0  # the centre and a point of an edge
    assert k[10, 30] == pytest.approx(np.exp(-4 / 8))  # 2 px beyond the corner at (10, 28)
    assert k[6, 20] == pytest.approx(np.exp(-8 / 8))  # sqrt(8) px off the edge from (10, 20) to (6, 24)
    assert k[10, 33] == pytest.approx(np.exp(-25 / 8)) and k[10, 35] == 0.0  # 5 px kept, 7 px cut
    assert (box_kernels(np.zeros((0, 4, 2)), 2.0, (32, 48)) == 0).all()


def test_box_kernels_at_the_border_are_the_same_kernel_cut():
    box = np.array([[[-3.0, 3.0], [-3.0, -3.0], [2.0, -3.0], [2.0, 3.0]]])  # around the corner pixel (0, 0)
    cut = box_kernels(box, 2.0, (20, 20))
    whole = box_kernels(box + 10.0, 2.0, (30, 30))
    np.testing.assert_array_equal(cut, whole[10:, 10:])
    assert cut[0, 0] == 1.0 and np.count_nonzero(cut) == np.count_nonzero(whole[10:, 10:]) > 0
    assert (box_kernels(box - 10.0, 2.0, (20, 20)) == 0).all()  # 7 px outside the image: nothing reaches in


def test_overlapping_kernels_stay_in_0_1():
    agents = [(20.0, 0.5, 0.0, 10.0), (20.5, -0.5, 0.0, 10.0), (19.0, 0.0, 0.0, 10.0), (21.0, 1.0, 0.0, 10.0)]
    scene = straight_scene(ego_speed=10.0, agents=agents)
    for config in ALL:
        tg = target(scene, 0, config)
        assert tg.negative.max() > 1.0 or config.composition is Composition.GOAL_ONLY  # the sum overlaps
        assert tg.heatmap.min() >= 0.0 and tg.heatmap.max() <= 1.0
        assert tg.positive.min() >= 0.0 and tg.positive.max() <= 1.0


def test_heatmap_is_the_documented_composition():
    scene = straight_scene(ego_speed=10.0, agents=[(12.0, 3.5, 0.0, 10.0), (25.0, 0.0, 0.0, 4.0)])
    road = road_mask()
    for config in ALL:
        tg = target(scene, 0, config, road)
        if config.composition is Composition.ROAD_AND_AGENTS:
            expected = np.clip(0.5 + 0.5 * tg.positive - 0.5 * tg.negative, 0, 1) * road
        else:
            expected = tg.positive
            assert (tg.negative == 0).all() and tg.road_mask.all() and len(tg.negative_agents) == 0
        np.testing.assert_allclose(tg.heatmap, expected, atol=1e-6)


# --- adaptive sigma -----------------------------------------------------------------------------


@pytest.mark.parametrize("config", [TARGET_CONFIGS["M2b"], TARGET_CONFIGS["M2d"]], ids=lambda c: c.name)
def test_adaptive_sigma_is_5_with_nothing_nearby(config):
    assert target(straight_scene(ego_speed=10.0), 10, config).sigma_px == 5.0
    far = straight_scene(ego_speed=10.0, agents=[(60.0, 3.5, 0.0, 10.0)])
    assert target(far, 0, config).sigma_px == 5.0


@pytest.mark.parametrize("agent_y, sigma", [(3.4, 4.0), (3.6, 5.0), (2.9, 3.0), (2.4, 2.0), (1.9, 1.0)])
def test_adaptive_sigma_keeps_the_1_sigma_core_clear_of_a_footprint_next_to_the_goal(agent_y, sigma):
    """An agent alongside the goal (64, 72) at t + 20, its 2 m wide box from y - 1 to y + 1: the
    nearest footprint pixel is the first row whose centre has y >= agent_y - 1, k = ceil(2 (y - 1))
    rows above the goal; the largest sigma in 1..5 whose 1-sigma disc misses it (sigma < k) wins.
    y = 3.4 (a car in the next lane): k = 5, 4 px; y = 3.6: k = 6, 5 px; y = 2.9: k = 4, 3 px;
    y = 2.4: k = 3, 2 px; y = 1.9: k = 2, 1 px. The 3-sigma square gave 1 px for every one of them."""
    scene = straight_scene(ego_speed=10.0, agents=[(0.0, agent_y, 0.0, 10.0)])
    for name in ("M2b", "M2d"):
        assert target(scene, 0, TARGET_CONFIGS[name]).sigma_px == sigma
    assert target(scene, 0, TARGET_CONFIGS["M2c"]).sigma_px == TARGET_CONFIGS["M2c"].fixed_sigma_px


def test_adaptive_sigma_measures_the_core_from_the_sub_pixel_goal():
    """The goal 20.2 m ahead is at col 72.4 (its kernel on col 72); a standing car's box x 14.2..18.2
    in lane 1 holds the pixel centre at col 68 (x = 18 m), 4.4 px from the goal: sigma 4 (the
    goal pixel, 4 px away, would allow only 3)."""
    scene = straight_scene(ego_speed=10.1, agents=[(16.2, 0.0, 0.0, 0.0)])
    tg = target(scene, 0, TARGET_CONFIGS["M2d"])
    assert tg.goal_pixel == (64, 72) and tg.goal_px[1] == pytest.approx(72.4)
    assert tg.sigma_px == 4.0


def test_adaptive_sigma_core_is_a_disc_not_a_square():
    """A standing car, box x 21.4..25.4, y 1.4..3.4: its pixel centre nearest the goal (64, 72) is
    (61, 75) (x 21.5, y 1.5), 3 px up and 3 across: sqrt(18) = 4.24 px, so sigma 4 (a square core
    of half side 3 would allow 2). A core of 2 sigma allows 2 (4 < 4.24 < 6)."""
    scene = straight_scene(ego_speed=10.0, agents=[(23.4, 2.4, 0.0, 0.0)])
    assert target(scene, 0, TARGET_CONFIGS["M2d"]).sigma_px == 4.0
    wide_core = dataclasses.replace(TARGET_CONFIGS["M2d"], core_radius_sigmas=2.0)
    assert target(scene, 0, wide_core).sigma_px == 2.0
    fewer = dataclasses.replace(TARGET_CONFIGS["M2d"], sigma_candidates_px=(1.5, 3.0, 6.0))
    assert target(scene, 0, fewer).sigma_px == 3.0


def test_adaptive_sigma_rule_on_clearances():
    candidates = (1.0, 2.0, 3.0, 4.0, 5.0)
    assert adaptive_sigma(4.4, candidates) == 4.0
    assert adaptive_sigma(5.0, candidates) == 4.0  # a pixel on the rim of the 5 px disc is inside it
    assert adaptive_sigma(float("inf"), candidates) == 5.0
    assert adaptive_sigma(0.0, candidates) == 1.0 and adaptive_sigma(0.9, candidates) == 1.0  # the fallback
    assert adaptive_sigma(4.4, candidates, core_radius_sigmas=2.0) == 2.0
    window = np.zeros((5, 5), bool)
    window[0, 4] = True  # offset (-2, +2) from the goal pixel (10, 10): pixel (8, 12)
    assert footprint_clearance_px(np.array([10.2, 9.9]), np.array([10, 10]), window) == pytest.approx(
        np.hypot(2.2, 2.1))
    assert footprint_clearance_px(np.array([10.0, 10.0]), np.array([10, 10]), np.zeros((5, 5), bool)) == np.inf


def test_adaptive_sigma_falls_back_to_the_smallest_when_a_footprint_covers_the_goal():
    scene = straight_scene(ego_speed=10.0, agents=[(0.0, 0.5, 0.0, 10.0)])  # on the goal at t + 20
    tg = target(scene, 0, TARGET_CONFIGS["M2d"])
    assert tg.sigma_px == 1.0 and tg.heatmap[tg.goal_pixel] < 1.0  # the agent's negative kernel sits there


def test_adaptive_sigma_sees_boxes_smaller_than_a_pixel():
    scene = with_sizes(straight_scene(ego_speed=10.0, agents=[(20.25, 1.75, np.pi / 4, 0.0)]), [(0.3, 0.3)])
    # a 0.3 m square turned 45 degrees between four pixel centres: no pixel centre lies in the box,
    # but the pixel its centre falls in, (61, 73), is sqrt(10) = 3.16 px from the goal (64, 72)
    assert target(scene, 0, TARGET_CONFIGS["M2d"]).sigma_px == 3.0


# --- followers ----------------------------------------------------------------------------------


def test_follower_behind_in_the_same_lane_gets_no_negative_kernel_but_the_next_lane_does():
    follower, beside = (-10.0, 0.0, 0.0, 10.0), (-5.0, 3.5, 0.0, 10.0)  # at t = 10: 10 and 5 m behind
    scene = straight_scene(ego_speed=10.0, agents=[follower, beside])
    for config in ROAD_CONFIGS:
        tg = target(scene, 10, config)
        assert list(tg.followers) == [0] and list(tg.negative_agents) == [1]
        assert tg.negative[px(10.0, 0.0)] == 0.0  # where the follower will be at t + 20
        assert tg.negative[px(15.0, 3.5)] == 1.0
        assert list(tg.footprint_agents) == [0, 1]  # both still count for the adaptive sigma


def test_agents_ahead_or_oncoming_are_not_followers():
    agents = [(15.0, 0.0, 0.0, 5.0), (-10.0, 0.0, np.pi, 1.0)]  # leader; wrong-way agent behind in lane 1
    scene = straight_scene(ego_speed=10.0, agents=agents)
    tg = target(scene, 0, TARGET_CONFIGS["M2d"])
    assert len(tg.followers) == 0 and list(tg.negative_agents) == [0, 1]


def test_follower_on_the_lane_before_the_ego_lane_counts_as_own_lane():
    """Lane 1 split at x = 15 m into lanes 10 (before) and 11 (after); the ego at x = 20 m on
    lane 11, a follower at x = 8 m on lane 10, another at x = 8 m beside it on lane 2."""
    base = straight_scene(ego_speed=10.0, agents=[(-12.0, 0.0, 0.0, 10.0), (-12.0, 3.5, 0.0, 10.0)])
    lane10 = straight_lane(10, 0.0, x0=-50.0, x1=15.0, successors=(11,), left_neighbour=2)
    lane11 = straight_lane(11, 0.0, x0=15.0, x1=250.0, left_neighbour=2)
    lane2 = dataclasses.replace(base.map.lanes[1], right_neighbour=None)
    split = MapData(lanes=(lane10, lane11, lane2), drivable_areas=base.map.drivable_areas)
    scene = base.replace(map=split, route=Route(lane_ids=(10, 11), polyline=lane11.centreline))
    tg = target(scene, 20, TARGET_CONFIGS["M2d"])
    assert list(tg.followers) == [0] and list(tg.negative_agents) == [1]


def test_followers_without_a_lane_map_use_the_lateral_rule():
    agents = [(-10.0, 1.0, 0.0, 10.0), (-10.0, 2.0, 0.0, 10.0), (-10.0, 0.0, 0.6, 0.0)]
    scene = straight_scene(ego_speed=10.0, agents=agents)
    scene = scene.replace(map=MapData(drivable_areas=scene.map.drivable_areas), route=None)
    tg = target(scene, 10, TARGET_CONFIGS["M2d"])
    # 1.0 m to the side: own lane; 2.0 m: beyond 1.75; heading 0.6 rad: beyond 30 degrees
    assert list(tg.followers) == [0] and list(tg.negative_agents) == [1, 2]


# --- borders, patch, weights --------------------------------------------------------------------


def test_kernels_at_the_raster_border_are_clipped_never_wrapped():
    scene = straight_scene(ego_speed=23.75)  # goal 47.5 m ahead: col 127, the last column
    tg = target(scene, 10, TARGET_CONFIGS["M2a"])
    assert tg.goal_pixel == (64, 127) and tg.positive[64, 127] == 1.0
    r = kernel_radius_px(tg.sigma_px)
    assert tg.positive[64 + r, 127 - r] > 0.0
    assert (tg.positive[:, :127 - r] == 0).all()  # a wrapped tail would land in the first columns
    assert np.count_nonzero(tg.positive) == (2 * r + 1) * (r + 1)

    beyond = target(straight_scene(ego_speed=30.0), 10, TARGET_CONFIGS["M2d"])  # goal 60 m ahead: col 152
    assert beyond.goal_pixel == (64, 152) and (beyond.positive == 0).all()
    assert set(np.unique(beyond.heatmap)) <= {0.0, 0.5}

    corner = splat_kernels(np.array([[0, 0], [127, 127], [-3, 130]]), 2.0, (128, 128))
    assert corner[0, 0] == 1.0 and corner[127, 127] == 1.0
    assert np.count_nonzero(corner) == 2 * 7 * 7 + 4 * 4  # (-3, 130) reaches rows 0..3, cols 124..127
    assert corner[0, 124] == pytest.approx(np.exp(-(9 + 36) / 8))


def test_default_patch_is_the_reachable_region_ahead():
    cfg = PatchConfig()
    assert cfg.pixel_box(BEV) == (32, 24, 97, 113)  # rows 64 -+ 32, cols 32 - 8 .. 32 + 80
    tg = target(straight_scene(), 10, TARGET_CONFIGS["M2d"])
    assert tg.patch == (32, 24, 97, 113)
    assert tg.patch_mask.sum() == 65 * 89 and tg.patch_mask[32:97, 24:113].all()
    for name in ("M2a", "M2b", "M2c"):
        other = target(straight_scene(), 10, TARGET_CONFIGS[name])
        assert other.patch == (0, 0, 128, 128) and other.patch_mask.all()
    assert PatchConfig(behind_m=100.0, ahead_m=100.0, half_width_m=100.0).pixel_box(BEV) == (0, 0, 128, 128)


def test_hourglass_weight_is_0_6_exactly_where_the_target_is_0_5():
    scene = straight_scene(ego_speed=10.0, agents=[(12.0, 3.5, 0.0, 10.0), (25.0, 0.0, 0.0, 4.0)])
    for config in ROAD_CONFIGS:
        tg = target(scene, 0, config)
        relaxed = tg.heatmap == 0.5
        assert relaxed.sum() > 1000
        assert (tg.loss_weight[relaxed] == np.float32(0.6)).all() and (tg.loss_weight[~relaxed] == 1.0).all()
    for config in GOAL_CONFIGS:
        assert (target(scene, 0, config).loss_weight == 1.0).all()


# --- frames, rasters, configs -------------------------------------------------------------------


@pytest.mark.parametrize("t", [-1, 161, 181, 1000])
def test_frames_without_a_2_s_future_name_the_valid_frames(t):
    scene = straight_scene(num_steps=181)
    with pytest.raises(TargetError, match=r"valid steps are 0\.\.160"):
        build_target(scene, t, BEV.frame(scene.ego.pose(0)), None, TARGET_CONFIGS["M2d"])
    assert target(straight_scene(num_steps=181), 160, TARGET_CONFIGS["M2d"]).t == 160


def test_a_scene_too_short_for_any_target_says_so():
    scene = straight_scene(num_steps=15)
    with pytest.raises(TargetError, match="no step has one"):
        build_target(scene, 0, BEV.frame(scene.ego.pose(0)), None, TARGET_CONFIGS["M2a"])


def test_road_mask_from_the_raster_matches_the_hand_computed_road():
    scene = straight_scene(ego_speed=10.0)
    raster = Rasterizer(scene).rasterize(10, EgoState.from_log(scene.ego, 10, 10))
    tg = build_target_from_raster(scene, 10, raster, TARGET_CONFIGS["M2d"])
    np.testing.assert_array_equal(tg.road_mask, road_mask())
    assert tg.heatmap[64, 72] == 1.0


def test_a_scene_without_a_map_counts_every_pixel_as_road():
    scene = straight_scene(ego_speed=10.0).replace(map=MapData(), route=None)
    raster = Rasterizer(scene).rasterize(10, EgoState.from_log(scene.ego, 10, 10))
    tg = build_target_from_raster(scene, 10, raster, TARGET_CONFIGS["M2d"])
    assert tg.road_mask.all() and tg.heatmap[0, 0] == 0.5


def test_rotated_frame_moves_the_goal_with_the_map():
    scene = straight_scene(ego_speed=10.0)
    tg = target(scene, 10, TARGET_CONFIGS["M2d"], road=np.ones(BEV.shape, bool), rotation=np.pi / 2)
    # the frame's +col axis points 90 degrees left of the ego: the goal 20 m ahead is 40 px below
    assert tg.goal_pixel == (104, 32) and tg.heatmap[104, 32] == 1.0
    np.testing.assert_allclose(tg.goal_ego_m, [20.0, 0.0], atol=1e-9)


def test_bad_inputs_raise_clear_errors():
    scene = straight_scene()
    with pytest.raises(TargetError, match="road_mask must be shaped"):
        target(scene, 10, TARGET_CONFIGS["M2d"], road=np.ones((64, 64), bool))
    with pytest.raises(TargetError, match=r"drive must be \(21, 3\) poses from step t on, got \(20, 3\)"):
        TargetBuilder(scene).build(10, BevConfig().frame(scene.ego.pose(10)), None, TARGET_CONFIGS["M3"],
                                   np.zeros((20, 3)))
    with pytest.raises(TargetError, match="valid: M2a, M2b, M2c, M2d, M3"):
        target_config("M4")
    assert target_config("M2c") is TARGET_CONFIGS["M2c"]
    with pytest.raises(TargetError, match="sigma_rule must be a SigmaRule"):
        TargetConfig("x", Composition.GOAL_ONLY, "adaptive", TargetLoss.L2, LossRegion.WHOLE_IMAGE)
    with pytest.raises(TargetError, match="sigma_candidates_px must be increasing"):
        dataclasses.replace(TARGET_CONFIGS["M2d"], sigma_candidates_px=(3.0, 2.0))
    with pytest.raises(TargetError, match="fixed_sigma_px"):
        dataclasses.replace(TARGET_CONFIGS["M2a"], fixed_sigma_px=0.0)
    with pytest.raises(TargetError, match=r"core_radius_sigmas must lie in \(0, 3\]"):
        dataclasses.replace(TARGET_CONFIGS["M2d"], core_radius_sigmas=0.0)
    with pytest.raises(TargetError, match="whole number of steps"):
        TargetBuilder(scene).build(10, BEV.frame(scene.ego.pose(10)), None,
                                   dataclasses.replace(TARGET_CONFIGS["M2a"], horizon_s=2.05))
    with pytest.raises(TargetError, match="patch ahead_m"):
        PatchConfig(ahead_m=-1.0)


def test_configs_are_the_papers_variants():
    a, b, c, d = (TARGET_CONFIGS[k] for k in ("M2a", "M2b", "M2c", "M2d"))
    assert (a.composition, a.sigma_rule, a.loss, a.loss_region) == (
        Composition.GOAL_ONLY, SigmaRule.FIXED, TargetLoss.L2, LossRegion.WHOLE_IMAGE)
    assert (b.composition, b.sigma_rule, b.loss, b.loss_region) == (
        Composition.GOAL_ONLY, SigmaRule.ADAPTIVE, TargetLoss.L2, LossRegion.WHOLE_IMAGE)
    assert (c.composition, c.sigma_rule, c.loss, c.loss_region) == (
        Composition.ROAD_AND_AGENTS, SigmaRule.FIXED, TargetLoss.RELAXED_HOURGLASS, LossRegion.WHOLE_IMAGE)
    assert (d.composition, d.sigma_rule, d.loss, d.loss_region) == (
        Composition.ROAD_AND_AGENTS, SigmaRule.ADAPTIVE, TargetLoss.RELAXED_HOURGLASS, LossRegion.CENTRE_PATCH)
    assert d.sigma_candidates_px == (1.0, 2.0, 3.0, 4.0, 5.0) and d.relaxed_weight == 0.6
    assert d.core_radius_sigmas == 1.0 and d.negative_sigma_px == 2.0


# --- invariants over random scenes --------------------------------------------------------------

agent_strategy = st.tuples(st.floats(-30.0, 50.0), st.floats(-10.0, 10.0), st.floats(-np.pi, np.pi),
                           st.floats(0.0, 15.0))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ego_speed=st.floats(0.0, 25.0), agents=st.lists(agent_strategy, max_size=6), t=st.integers(0, 20),
       rotation=st.floats(-np.pi / 6, np.pi / 6), name=st.sampled_from(sorted(TARGET_CONFIGS)))
def test_invariants_over_random_scenes(ego_speed, agents, t, rotation, name):
    config = TARGET_CONFIGS[name]
    scene = straight_scene(num_steps=41, ego_speed=ego_speed, agents=agents or None)
    frame = BEV.frame(scene.ego.pose(t), rotation)
    tg = build_target(scene, t, frame, road_mask(), config)
    h, w = BEV.shape
    for arr in (tg.heatmap, tg.positive, tg.negative, tg.loss_weight):
        assert arr.shape == (h, w) and arr.dtype == np.float32
    assert 0.0 <= tg.heatmap.min() and tg.heatmap.max() <= 1.0
    assert 0.0 <= tg.positive.min() and tg.positive.max() <= 1.0 and tg.negative.min() >= 0.0
    row, col = tg.goal_pixel
    if 0 <= row < h and 0 <= col < w:
        assert tg.positive[row, col] == 1.0
        if config.composition is Composition.GOAL_ONLY or (tg.road_mask[row, col] and tg.negative[row, col] == 0):
            assert tg.heatmap[row, col] == 1.0
    else:
        assert tg.positive.max() < 1.0

    valid_future = np.flatnonzero(scene.agents.valid[t + 20])
    np.testing.assert_array_equal(tg.footprint_agents, valid_future)
    if config.composition is Composition.ROAD_AND_AGENTS:
        assert (tg.heatmap[~tg.road_mask] == 0).all()
        support = (tg.positive > 0) | (tg.negative > 0)
        assert (tg.heatmap[tg.road_mask & ~support] == 0.5).all()
        np.testing.assert_array_equal(np.union1d(tg.negative_agents, tg.followers), valid_future)
        assert len(np.intersect1d(tg.negative_agents, tg.followers)) == 0
        ego_x = scene.ego.x[t]
        assert (scene.agents.x[t, tg.followers] < ego_x).all()  # followers are behind
        relaxed = tg.heatmap == 0.5
        assert (tg.loss_weight[relaxed] == np.float32(0.6)).all() and (tg.loss_weight[~relaxed] == 1).all()
    else:
        assert (tg.heatmap == tg.positive).all() and (tg.heatmap[~support_of(tg)] == 0).all()

        for i in tg.negative_agents:  # the kernel is 1 on every pixel centre of the agent's box
            on_box = points_in_polygon(pixel_centres_world(frame), agent_box(scene, t + 20, i, -1e-6))
            assert (tg.negative.ravel()[on_box] >= 1.0).all()

    if config.sigma_rule is SigmaRule.ADAPTIVE:
        candidates = config.sigma_candidates_px
        assert tg.sigma_px in candidates
        k = candidates.index(tg.sigma_px)
        # boxes shrunk / grown by 1 um leave out the pixel centres that sit exactly on an edge
        assert k == 0 or not core_hits_footprint(tg, scene, t, frame, candidates[k], -1e-6)
        assert all(core_hits_footprint(tg, scene, t, frame, s, 1e-6) for s in candidates[k + 1:])


def support_of(tg) -> np.ndarray:
    return tg.positive > 0


def pixel_centres_world(frame) -> np.ndarray:
    """(H * W, 2) the world position of every pixel centre, row-major."""
    rows, cols = np.meshgrid(np.arange(BEV.shape[0]), np.arange(BEV.shape[1]), indexing="ij")
    return frame.pixel_to_world(np.stack([rows.ravel(), cols.ravel()], -1).astype(float))


def agent_box(scene, f: int, i: int, grow_m: float) -> np.ndarray:
    a = scene.agents
    return box_corners(a.x[f, i], a.y[f, i], a.yaw[f, i], a.length[f, i] + 2 * grow_m, a.width[f, i] + 2 * grow_m)


def core_hits_footprint(tg, scene, t: int, frame, sigma: float, grow_m: float) -> bool:
    """Whether a pixel centre within 1 sigma of the sub-pixel goal lies in another agent's box
    at t + 20 grown by `grow_m` on each side, or is the pixel a box centre lies in: an
    independent check with geometry.points_in_polygon."""
    r = int(np.ceil(sigma)) + 1
    offsets = np.arange(-r, r + 1)
    rows, cols = np.meshgrid(tg.goal_pixel[0] + offsets, tg.goal_pixel[1] + offsets, indexing="ij")
    pixels = np.stack([rows.ravel(), cols.ravel()], -1).astype(float)
    pixels = pixels[np.hypot(*(pixels - tg.goal_px).T) <= sigma]  # the closed 1-sigma disc
    centres = frame.pixel_to_world(pixels)
    a, f = scene.agents, t + 20
    for i in np.flatnonzero(a.valid[f]):
        if points_in_polygon(centres, agent_box(scene, f, i, grow_m)).any():
            return True
        centre_px = np.floor(frame.world_to_pixel(np.array([a.x[f, i], a.y[f, i]])) + 0.5)
        if (np.abs(pixels - centre_px) < 0.5).all(1).any():
            return True
    return False


def test_targets_benchmark_reports_per_sample_times():
    from benchmarks.targets_bench import measure_targets

    result = measure_targets(straight_scene(num_steps=41), start=5, steps=4, repeats=2)
    assert result["samples"] == 4 and result["config"] == "M2d"
    assert 0.0 < result["best_median_ms"] <= result["p90_ms"] and result["median_ms"] <= result["p90_ms"]
    with pytest.raises(ValueError, match=r"start must lie in \[0, 21\)"):
        measure_targets(straight_scene(num_steps=41), start=21, steps=4)


def test_targets_benchmark_prints_the_ego_length_options_cost_beside_m3s(capsys):
    from benchmarks.targets_bench import main

    assert main(["slowlead-9100", "--steps", "2", "--repeats", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    row = out[2].split(" | ")
    assert out[0].startswith("| scene | M3 ms") and row[0] == "| slowlead-9100" and len(out) == 4
    assert float(row[3].rstrip(" |")) == pytest.approx(float(row[2]) / float(row[1]), abs=0.02)
    assert out[3].startswith("median ratio ")


def test_sigma_benchmark_compares_with_the_rule_it_replaced():
    from benchmarks.targets_sigma import Tally, square_support_sigma, tally_scene

    # a car in the next lane beside the goal at every step: its box's nearest pixel centre is 5 rows
    # above the goal, which the 3-sigma square of every sigma but 1 (floor(3 sigma) >= 5) reaches
    scene = straight_scene(ego_speed=10.0, agents=[(0.0, 3.4, 0.0, 10.0)])
    a = scene.agents
    corners = box_corners(a.x[20], a.y[20], a.yaw[20], a.length[20], a.width[20])
    tg = target(scene, 0, TARGET_CONFIGS["M2d"])
    assert square_support_sigma(BEV.frame(scene.ego.pose(0)), np.array(tg.goal_pixel), corners,
                                (1.0, 2.0, 3.0, 4.0, 5.0)) == 1.0
    tally = Tally()
    tally_scene(tally, scene, "straight", 10, TARGET_CONFIGS["M2d"])  # states 0, 10, ..., 160
    assert tally.sigmas["straight", "before"] == {1.0: 17} and tally.sigmas["straight", "after"] == {4.0: 17}
    assert len(tally.masses["car in the scenes"]) == 17
