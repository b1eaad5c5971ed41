"""Hard cases of a scene at step t: interaction frames, overtakes and red lights (issue 17, the
training mix).

All are pure functions of the logged scene at step t (the ego's logged track, the agents'
tracks, and for red lights the map's stop lines and the logged light states; no raster, no
augmentation), so a training sample carries the flags of the logged situation it was rendered
from, whatever pose perturbation it got.

- The ego's path: its logged positions over the 2 s horizon (t .. t+20), then straight on along
  its last logged heading; the part of it from the ego's front bumper to PATH_AHEAD_M beyond.
- A slow agent: valid at t, moving at less than SLOW_SPEED_MPS or less than SLOW_SPEED_FRACTION
  of the ego's speed (a static agent is a slow one). At half the ego's speed the gap closes at
  half the ego's speed or more, so the ego has to react within seconds; the slow leaders of
  the slowlead family (2-4 m/s) are slow against the ego's 6-14 m/s.
- An interaction agent: a slow agent whose box comes within CORRIDOR_HALF_WIDTH_M of that path
  (half a 3.5 m lane: the box reaches into the lane-wide corridor the ego drives through).
  The parked car of a nudge scene before the ego passes it is one; so is a car stopped ahead,
  a pedestrian on a crosswalk the ego is about to cross.
- An overtaken agent: a slow, moving agent heading the ego's way (within SAME_DIRECTION_RAD)
  whose centre is ahead of the ego's centre at t and behind it (in the ego's frame of that
  step) at some step of the horizon, less than PASS_LATERAL_M to the side: the ego's logged
  drive gets past slower traffic within 2 s. The default expert leaves its lane within the
  first second of a slowlead scene, so its frames show the leader beside the path; training
  scenes are driven by experts that pull out later (planner_core.sources.synthetic.world), so
  theirs also show the leader in the path (interaction frames) before the pass.
- A red-light stop: a signalised stop line (scene.map.stop_lines, light_id not None) whose light
  is red or yellow at t and that the ego's path crosses in its lane's direction (the path's
  segment that crosses it within 90 degrees of the lane's heading near the line, the direction
  test of planner_core.metrics.red_light_violations). A stop line the front bumper has passed is
  behind the path, so the frames are those of the approach, including those standing at the line
  (the path runs on straight past a logged stop). Why: M2d runs red lights in closed loop, and
  the frames approaching a red or yellow light are the ones that teach the braking. An unknown
  light state (LightState.UNKNOWN) is not one to brake for.
A frame is an interaction frame when it has an interaction agent, an overtake frame when it has
an overtaken agent, a red-light frame when it has a red-light stop.
"""

from __future__ import annotations

import numpy as np

from planner_core.models.base import NUM_WAYPOINTS
from planner_core.world.geometry import heading_near, interpolate_polyline, segments_cross, world_to_local, wrap_angle
from planner_core.world.scene import LightState, Scene

PATH_AHEAD_M = 30.0
PATH_SPACING_M = 0.5  # path points this far apart: a box (>= 0.5 m long) cannot slip between two
CORRIDOR_HALF_WIDTH_M = 1.75
SLOW_SPEED_MPS = 2.0
SLOW_SPEED_FRACTION = 0.5
MOVING_SPEED_MPS = 0.5  # an overtaken agent moves; passing a standing one is a nudge (interaction)
SAME_DIRECTION_RAD = np.pi / 4
STOP_LIGHT_STATES = (LightState.RED, LightState.YELLOW)  # the lights a red-light frame brakes for
PASS_LATERAL_M = 5.25  # one and a half lanes of 3.5 m: traffic in the same or the next lane


def ego_path(scene: Scene, t: int, ahead_m: float = PATH_AHEAD_M, spacing_m: float = PATH_SPACING_M) -> np.ndarray:
    """(P, 2) world points every `spacing_m` along the ego's path (see the module docstring) from
    its front bumper (half its length along the path from its centre) to `ahead_m` beyond it."""
    ego = scene.ego
    end = min(t + NUM_WAYPOINTS, scene.num_steps - 1)
    logged = np.stack([ego.x[t:end + 1], ego.y[t:end + 1]], -1)
    moves = np.concatenate([[True], np.linalg.norm(np.diff(logged, axis=0), axis=-1) > 1e-6])
    logged = logged[moves]  # a standing ego logs one point
    start_m = ego.length / 2.0
    travelled = float(np.linalg.norm(np.diff(logged, axis=0), axis=-1).sum())
    beyond = max(start_m + ahead_m - travelled, 0.0) + spacing_m
    heading = np.array([np.cos(ego.yaw[end]), np.sin(ego.yaw[end])])
    polyline = np.concatenate([logged, logged[-1:] + beyond * heading])
    points, _ = interpolate_polyline(polyline, np.arange(start_m, start_m + ahead_m + 1e-9, spacing_m))
    return points


def box_distances(points: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray,
                  width: np.ndarray) -> np.ndarray:
    """(N, P) distance from each of N oriented boxes (centre x, y, heading yaw, length, width;
    each (N,)) to each of P points (P, 2); 0 inside a box."""
    d = points[None, :, :] - np.stack([x, y], -1)[:, None, :]  # (N, P, 2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    along = np.abs(c * d[..., 0] + s * d[..., 1]) - length[:, None] / 2.0
    across = np.abs(-s * d[..., 0] + c * d[..., 1]) - width[:, None] / 2.0
    return np.hypot(np.maximum(along, 0.0), np.maximum(across, 0.0))


def agent_speeds(scene: Scene, t: int) -> np.ndarray:
    """(N,) the agents' speeds at step t."""
    return np.hypot(scene.agents.vx[t], scene.agents.vy[t])


def slow_agents(scene: Scene, t: int) -> np.ndarray:
    """(N,) bool: valid at t and slower than SLOW_SPEED_MPS or SLOW_SPEED_FRACTION of the ego."""
    limit = max(SLOW_SPEED_MPS, SLOW_SPEED_FRACTION * float(scene.ego.speed[t]))
    return scene.agents.valid[t] & (agent_speeds(scene, t) < limit)


def interaction_agents(scene: Scene, t: int) -> np.ndarray:
    """(N,) bool: slow agents whose box at t comes within CORRIDOR_HALF_WIDTH_M of the ego's path."""
    slow = slow_agents(scene, t)
    if not slow.any():
        return slow
    a = scene.agents
    near = box_distances(ego_path(scene, t), a.x[t], a.y[t], a.yaw[t], a.length[t], a.width[t]).min(-1)
    return slow & (near <= CORRIDOR_HALF_WIDTH_M)


def overtaken_agents(scene: Scene, t: int) -> np.ndarray:
    """(N,) bool: slow, moving agents heading the ego's way, ahead of the ego at t, that its logged
    drive gets past within the horizon (behind its centre, less than PASS_LATERAL_M aside)."""
    a, ego = scene.agents, scene.ego
    heading_gap = np.abs(wrap_angle(a.yaw[t] - ego.yaw[t]))
    candidates = slow_agents(scene, t) & (agent_speeds(scene, t) >= MOVING_SPEED_MPS) & \
        (heading_gap < SAME_DIRECTION_RAD)
    candidates &= world_to_local(ego.pose(t), np.stack([a.x[t], a.y[t]], -1))[:, 0] > 0.0
    passed = np.zeros_like(candidates)
    for k in range(t + 1, min(t + NUM_WAYPOINTS, scene.num_steps - 1) + 1):
        if not candidates.any():
            break
        local = world_to_local(ego.pose(k), np.stack([a.x[k], a.y[k]], -1))
        passed |= candidates & a.valid[k] & (local[:, 0] < 0.0) & (np.abs(local[:, 1]) < PASS_LATERAL_M)
    return passed


def red_light_stops(scene: Scene, t: int) -> np.ndarray:
    """(S,) bool, one per scene.map.stop_lines: signalised, its light red or yellow at t, and
    crossed by the ego's path in its lane's direction (see the module docstring)."""
    stops = scene.map.stop_lines
    out = np.zeros(len(stops), bool)
    lit = [i for i, stop in enumerate(stops) if stop.light_id is not None
           and int(scene.light_states[t, stop.light_id]) in STOP_LIGHT_STATES]
    if not lit:
        return out
    path = ego_path(scene, t)
    p0, p1 = path[:-1], path[1:]
    lanes = scene.map.lanes_by_id
    for i in lit:
        stop = stops[i]
        crossing = np.flatnonzero(segments_cross(p0, p1, stop.points[0], stop.points[1]))
        if not len(crossing):
            continue
        _, lane_heading = heading_near(lanes[stop.lane_id].centreline, stop.points.mean(0))
        d = p1[crossing] - p0[crossing]
        out[i] = bool((np.cos(np.arctan2(d[:, 1], d[:, 0]) - lane_heading) > 0.0).any())
    return out


def is_interaction(scene: Scene, t: int) -> bool:
    return bool(interaction_agents(scene, t).any())


def is_overtake(scene: Scene, t: int) -> bool:
    return bool(overtaken_agents(scene, t).any())


def is_red_light(scene: Scene, t: int) -> bool:
    return bool(red_light_stops(scene, t).any())
