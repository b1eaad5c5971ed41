"""The ego's route as lanes: the route's own lanes, and the same-direction lanes beside them,
which the route channel holds at half value and an overtaking ego may drive in."""

from __future__ import annotations

import numpy as np

from planner_core.world.geometry import points_in_polygon
from planner_core.world.scene import Scene


def route_lane_ids(scene: Scene) -> tuple[int, ...]:
    return () if scene.route is None else tuple(scene.route.lane_ids)


def route_neighbour_lane_ids(scene: Scene) -> tuple[int, ...]:
    """The same-direction lanes directly beside a route lane that are not on the route."""
    route = route_lane_ids(scene)
    lanes = scene.map.lanes_by_id
    beside = {n for lane_id in route if lane_id in lanes
              for n in (lanes[lane_id].left_neighbour, lanes[lane_id].right_neighbour) if n is not None}
    return tuple(sorted(beside - set(route)))


def in_route_neighbour_lane(scene: Scene, points: np.ndarray) -> np.ndarray:
    """(N,) bool: which of the points (N, 2) lie inside a lane beside the route (between its
    boundaries)."""
    points = np.atleast_2d(np.asarray(points, np.float64))
    inside = np.zeros(len(points), bool)
    lanes = scene.map.lanes_by_id
    for lane_id in route_neighbour_lane_ids(scene):
        lane = lanes[lane_id]
        inside |= points_in_polygon(points, np.concatenate([lane.left_boundary, lane.right_boundary[::-1]]))
    return inside
