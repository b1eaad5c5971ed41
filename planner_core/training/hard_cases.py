"""Hard cases of a scene at step t: interaction frames, overtakes and red lights (issue 17, the
training mix).

All are pure functions of the logged scene at step t (the ego's logged track, the agents'
tracks, and for red lights the map's stop lines and the logged light states; no raster, no
augmentation), so a training sample carries the flags of the logged situation it was rendered
from, whatever pose perturbation it got.

- The ego's path and a red-light stop: as planner_core.world.logged_path defines them (the
  logged path over the 2 s horizon and straight on beyond; a signalised stop line at red or
  yellow that the path crosses in its lane's direction).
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
- Red-light frames: M2d runs red lights in closed loop, and the frames approaching a red or
  yellow light (standing at the line included) are the ones that teach the braking.
A frame is an interaction frame when it has an interaction agent, an overtake frame when it has
an overtaken agent, a red-light frame when it has a red-light stop.

- Pull-away samples (`pull_away`), the one flag read off a sample's own label rather than the
  log, so that it holds after a speed perturbation too: the ego slower than PULL_AWAY_SPEED_MPS
  and its 2 s goal at least PULL_AWAY_GAIN_M beyond where its speed would take it, an average
  acceleration of 1 m/s2 or more. Most are starts at a green light or behind a queue that moves
  off. In closed loop M2d pulls away from a red light at half the log's pace or less and fails
  to leave the junction in time, its goal 2 s of its own speed ahead.
"""

from __future__ import annotations

import numpy as np

from planner_core.models.base import NUM_WAYPOINTS
from planner_core.world.geometry import world_to_local, wrap_angle
from planner_core.world.logged_path import ego_path, red_light_stops
from planner_core.world.scene import Scene

CORRIDOR_HALF_WIDTH_M = 1.75
SLOW_SPEED_MPS = 2.0
SLOW_SPEED_FRACTION = 0.5
MOVING_SPEED_MPS = 0.5  # an overtaken agent moves; passing a standing one is a nudge (interaction)
SAME_DIRECTION_RAD = np.pi / 4
PASS_LATERAL_M = 5.25  # one and a half lanes of 3.5 m: traffic in the same or the next lane
PULL_AWAY_SPEED_MPS = 3.0
PULL_AWAY_GAIN_M = 2.0  # 1 m/s2 held over the 2 s horizon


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


def is_interaction(scene: Scene, t: int) -> bool:
    return bool(interaction_agents(scene, t).any())


def is_overtake(scene: Scene, t: int) -> bool:
    return bool(overtaken_agents(scene, t).any())


def is_red_light(scene: Scene, t: int) -> bool:
    return bool(red_light_stops(scene, t).any())


def pull_away(speed: np.ndarray, waypoints: np.ndarray, horizon_s: float = 2.0) -> np.ndarray:
    """(N,) bool: samples whose ego, slower than PULL_AWAY_SPEED_MPS (speed (N,) m/s), has its
    label's last waypoint (waypoints (N, 20, 3+), ego frame, metres) at least PULL_AWAY_GAIN_M
    beyond speed * horizon_s."""
    speed = np.asarray(speed, np.float64)
    reach = np.hypot(waypoints[:, -1, 0], waypoints[:, -1, 1])
    return (speed < PULL_AWAY_SPEED_MPS) & (reach >= speed * horizon_s + PULL_AWAY_GAIN_M)
