"""Hand-built scenes for tests: small, explicit, with values a person can check by hand."""

from __future__ import annotations

import numpy as np

from planner_core.world.geometry import offset_polyline
from planner_core.world.scene import (
    AgentKind,
    Category,
    EgoTrack,
    Lane,
    LightState,
    MapData,
    Route,
    Scene,
    StopLine,
    Tracks,
)


def straight_lane(lane_id: int, y: float, x0: float = -50.0, x1: float = 250.0, width: float = 3.5,
                  **kwargs) -> Lane:
    centre = np.stack([np.linspace(x0, x1, 61), np.full(61, y)], -1)
    return Lane(id=lane_id, centreline=centre, left_boundary=offset_polyline(centre, width / 2),
                right_boundary=offset_polyline(centre, -width / 2), **kwargs)


def two_lane_map(light_on_lane_1: bool = False) -> MapData:
    """Two eastbound lanes (ids 1 at y=0, 2 at y=3.5) from x=-50 to 250 m on one drivable strip."""
    lane1 = straight_lane(1, 0.0, left_neighbour=2, light_id=0 if light_on_lane_1 else None)
    lane2 = straight_lane(2, 3.5, right_neighbour=1)
    drivable = np.array([[-50.0, -1.75], [250.0, -1.75], [250.0, 5.25], [-50.0, 5.25]])
    stops = (StopLine(np.array([[200.0, -1.75], [200.0, 1.75]]), lane_id=1, light_id=0),) if light_on_lane_1 else ()
    return MapData(lanes=(lane1, lane2), drivable_areas=(drivable,), stop_lines=stops)


def constant_velocity_tracks(num_steps: int, dt: float, starts: list[tuple[float, float, float, float]],
                             size: tuple[float, float] = (4.0, 2.0)) -> Tracks:
    """Agents moving straight at constant speed: starts are (x, y, yaw, speed)."""
    n = len(starts)
    t = np.arange(num_steps)[:, None] * dt
    x0, y0, yaw, v = (np.array([s[i] for s in starts], dtype=np.float64) for i in range(4))
    x = x0 + np.cos(yaw) * v * t
    y = y0 + np.sin(yaw) * v * t
    full = np.ones((num_steps, n))
    return Tracks(x=x, y=y, yaw=yaw * full, vx=np.cos(yaw) * v * full, vy=np.sin(yaw) * v * full,
                  length=size[0] * full, width=size[1] * full, valid=np.ones((num_steps, n), bool),
                  kind=np.full(n, AgentKind.VEHICLE, np.int8), track_ids=np.arange(n, dtype=np.int64))


def straight_scene(num_steps: int = 181, ego_speed: float = 10.0, agents=None, with_light: bool = False) -> Scene:
    """The ego drives lane 1 eastwards at constant speed from x = 0."""
    dt = 0.1
    t = np.arange(num_steps) * dt
    ego = EgoTrack(x=ego_speed * t, y=np.zeros(num_steps), yaw=np.zeros(num_steps),
                   speed=np.full(num_steps, ego_speed))
    tracks = constant_velocity_tracks(num_steps, dt, agents) if agents else Tracks.empty(num_steps)
    lights = np.full((num_steps, 1 if with_light else 0), LightState.RED, np.int8)
    map_data = two_lane_map(light_on_lane_1=with_light)
    route = Route(lane_ids=(1,), polyline=map_data.lanes[0].centreline)
    return Scene(id="handmade-straight", source="test", category=Category.LANE_FOLLOWING, dt=dt, map=map_data,
                 agents=tracks, ego=ego, route=route, light_states=lights)


class StopPlanner:
    """Brakes to a standstill where it is (a planner that will not drive): in closed loop its ego
    falls behind the log's."""

    name = "stop"

    def reset(self, scene):
        pass

    def plan(self, obs):
        from planner_core.models.base import NUM_WAYPOINTS, PlanOutput

        return PlanOutput(waypoints=np.zeros((NUM_WAYPOINTS, 3)), speeds=np.zeros(NUM_WAYPOINTS))


class DriftingStop:
    """A learned-style stop plan whose poses drift 0.3 m sideways with 5 cm of forward jitter."""

    def __init__(self, name):
        self.name = name

    def reset(self, scene):
        pass

    def plan(self, obs):
        from planner_core.models.base import PlanOutput

        x = np.tile([0.05, -0.05], 10)
        x[9] = 0.0
        return PlanOutput(np.stack([x, np.linspace(0.03, 0.3, 20), np.zeros(20)], -1))
