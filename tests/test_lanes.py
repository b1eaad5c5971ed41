"""The one lane network (planner_core.map.lanes): its width rule, the two lane lookups, the
predecessors, and that the expert, the targets and the verdict all read it."""

from __future__ import annotations

import numpy as np
import pytest

from planner_core.bev.targets import TargetBuilder
from planner_core.map.lanes import LaneNetwork, MapError, lane_width
from planner_core.world.scene import Lane, MapData
from tests.handmade import straight_scene


def straight_lane(lane_id: int, y: float, width: float, heading_sign: float = 1.0, successors=(), length=100.0,
                  vertices: int = 2) -> Lane:
    """A straight lane along x at height y; boundaries with only `vertices` points each."""
    x = np.linspace(0.0, length, vertices)[:: int(heading_sign)]
    line = lambda dy: np.stack([x, np.full_like(x, y + dy)], -1)
    left, right = (width / 2.0, -width / 2.0) if heading_sign > 0 else (-width / 2.0, width / 2.0)
    return Lane(lane_id, line(0.0), line(left), line(right), successors=tuple(successors))


def two_lane_map(width: float = 3.0) -> MapData:
    """Lane 1 at y = 0 and lane 2 beside it at y = width, both eastbound and 100 m long, with
    two vertices per line; lane 3 follows lane 1 and lane 4 follows lane 3."""
    lane3 = Lane(3, np.array([[100.0, 0.0], [200.0, 0.0]]), np.array([[100.0, width / 2], [200.0, width / 2]]),
                 np.array([[100.0, -width / 2], [200.0, -width / 2]]), successors=(4,))
    lane4 = Lane(4, np.array([[200.0, 0.0], [300.0, 0.0]]), np.array([[200.0, width / 2], [300.0, width / 2]]),
                 np.array([[200.0, -width / 2], [300.0, -width / 2]]))
    return MapData(lanes=(straight_lane(1, 0.0, width, successors=(3,)), straight_lane(2, width, width), lane3, lane4))


def test_lane_width_is_the_distance_between_the_boundaries_however_sparse_their_vertices():
    # two vertices 100 m apart per boundary: the distance to the nearest *vertex* would be ~50 m
    lane = straight_lane(1, 0.0, 3.2)
    assert lane_width(lane.left_boundary, lane.right_boundary) == pytest.approx(3.2, abs=0.05)
    dense = straight_lane(1, 0.0, 3.2, vertices=41)
    assert lane_width(dense.left_boundary, dense.right_boundary) == pytest.approx(3.2, abs=0.05)


def test_lanes_at_finds_the_lane_within_half_its_width_and_heading():
    network = LaneNetwork(two_lane_map(width=3.0))
    points = np.array([[50.0, 0.2], [50.0, 1.4], [50.0, 2.9], [50.0, -1.6], [50.0, 0.0]])
    yaws = np.array([0.0, 0.0, 0.0, 0.0, np.pi])
    assert network.lanes_at(points, yaws, np.pi / 6) == [1, 1, 2, None, None]


def test_lanes_at_picks_the_closer_lane_where_two_overlap():
    # lanes 3 m apart but 4 m wide: a point 1.9 m off lane 1 lies within both half widths
    lanes = (straight_lane(1, 0.0, 4.0), straight_lane(2, 3.0, 4.0))
    network = LaneNetwork(MapData(lanes=lanes))
    assert network.lanes_at(np.array([[50.0, 1.4], [50.0, 1.6]]), np.zeros(2), np.pi / 6) == [1, 2]


def test_own_lane_ids_walk_the_predecessors():
    network = LaneNetwork(two_lane_map())
    assert network.own_lane_ids(4, 0) == {4}
    assert network.own_lane_ids(4, 1) == {4, 3}
    assert network.own_lane_ids(4, 2) == {4, 3, 1}
    assert network.own_lane_ids(2, 2) == {2}


def test_locate_and_lanes_at_agree_on_a_lane_centre():
    network = LaneNetwork(two_lane_map())
    for x, y, lane in ((20.0, 0.1, 1), (20.0, 3.1, 2), (150.0, -0.3, 3)):
        assert network.locate(x, y, 0.0) == lane
        assert network.lanes_at(np.array([[x, y]]), np.zeros(1), np.pi / 6) == [lane]


def test_a_map_without_lanes_is_a_map_error():
    with pytest.raises(MapError, match="no lanes"):
        LaneNetwork(MapData())


def test_the_targets_read_the_same_lane_network_and_width_as_the_expert():
    scene = straight_scene()
    builder = TargetBuilder(scene)
    assert isinstance(builder.lanes, LaneNetwork)
    lane = scene.map.lanes[0]
    assert builder.lanes.lanes[lane.id].width == pytest.approx(lane_width(lane.left_boundary, lane.right_boundary))
