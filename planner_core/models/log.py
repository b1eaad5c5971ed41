"""The log planner: the ego replays its logged trajectory, seen from wherever it is now."""

from __future__ import annotations

import numpy as np

from planner_core.models.base import NUM_WAYPOINTS, Observation, PlanOutput
from planner_core.world.geometry import world_to_local, wrap_angle
from planner_core.world.scene import Scene


def log_future_world(scene: Scene, t: int, num: int = NUM_WAYPOINTS) -> tuple[np.ndarray, np.ndarray]:
    """The logged ego poses (num, 3) and speeds (num,) at t+1 .. t+num, held at the log's end."""
    idx = np.clip(np.arange(t + 1, t + 1 + num), 0, scene.num_steps - 1)
    ego = scene.ego
    return np.stack([ego.x[idx], ego.y[idx], ego.yaw[idx]], -1), ego.speed[idx]


def world_poses_to_ego(pose: tuple[float, float, float], poses_world: np.ndarray) -> np.ndarray:
    """World poses (K, 3) expressed in the frame of `pose`: (x forward, y left, relative yaw)."""
    xy = world_to_local(pose, poses_world[:, :2])
    return np.concatenate([xy, wrap_angle(poses_world[:, 2] - pose[2])[:, None]], -1)


class LogPlanner:
    """Follows the log exactly: its plan is the logged 2 s future in the current ego frame."""

    name = "log"
    follows_plan_exactly = True  # the simulator lands on the plan: the log retraces itself

    def reset(self, scene: Scene) -> None:
        pass

    def plan(self, obs: Observation) -> PlanOutput:
        poses, speeds = log_future_world(obs.scene, obs.t)
        return PlanOutput(waypoints=world_poses_to_ego(obs.ego.pose, poses), speeds=speeds)
