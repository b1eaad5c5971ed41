"""The record of one closed-loop run: the ego and the agents it drove among, as arrays over its steps."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from planner_core.world.geometry import box_corners
from planner_core.world.scene import Scene

# the fields of a Rollout indexed by step first (the others: dt, the ego's size, agent_kind, agent_ids)
PER_STEP_FIELDS = ("t", "x", "y", "yaw", "speed", "agent_x", "agent_y", "agent_yaw", "agent_vx", "agent_vy",
                   "agent_length", "agent_width", "agent_valid", "goal_world", "goal_valid", "planner_fault")


@dataclass(frozen=True)
class Rollout:
    """A closed-loop run as arrays over its K steps.

    t (K,) int64 log steps; ego x, y, yaw, speed (K,) float64; ego size in metres. Agents as
    driven in the run (the log, or the reactive simulation): (K, N) float64 x, y, yaw, vx, vy,
    length, width, (K, N) bool valid; agent_kind (N,) int8; agent_ids (N,) int64. goal_world
    (K, 2) where the planner named a goal (goal_valid (K,) bool); planner_fault (K,) bool.
    """

    t: np.ndarray
    dt: float
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    length: float
    width: float
    agent_x: np.ndarray
    agent_y: np.ndarray
    agent_yaw: np.ndarray
    agent_vx: np.ndarray
    agent_vy: np.ndarray
    agent_length: np.ndarray
    agent_width: np.ndarray
    agent_valid: np.ndarray
    agent_kind: np.ndarray
    agent_ids: np.ndarray
    goal_world: np.ndarray
    goal_valid: np.ndarray
    planner_fault: np.ndarray

    def __post_init__(self) -> None:
        k = self.t.shape
        for name in ("x", "y", "yaw", "speed", "goal_valid", "planner_fault"):
            if getattr(self, name).shape != k:
                raise ValueError(f"rollout {name} must be shaped {k}, got {getattr(self, name).shape}")
        shape = self.agent_valid.shape
        if shape[0] != k[0]:
            raise ValueError(f"rollout agents have {shape[0]} steps, ego has {k[0]}")
        for name in ("agent_x", "agent_y", "agent_yaw", "agent_vx", "agent_vy", "agent_length", "agent_width"):
            if getattr(self, name).shape != shape:
                raise ValueError(f"rollout {name} must be shaped {shape}, got {getattr(self, name).shape}")
        if self.goal_world.shape != k + (2,):
            raise ValueError(f"rollout goal_world must be shaped {k + (2,)}, got {self.goal_world.shape}")

    @property
    def num_steps(self) -> int:
        return int(self.t.shape[0])

    @classmethod
    def from_log_agents(cls, scene: Scene, t: np.ndarray, x, y, yaw, speed, goal_world=None, goal_valid=None,
                        planner_fault=None) -> Rollout:
        """A rollout whose agents are the scene's logged ones at steps t."""
        t = np.asarray(t, dtype=np.int64)
        a = scene.agents
        k = len(t)
        return cls(
            t=t, dt=scene.dt, x=np.asarray(x, float), y=np.asarray(y, float), yaw=np.asarray(yaw, float),
            speed=np.asarray(speed, float), length=scene.ego.length, width=scene.ego.width,
            agent_x=a.x[t], agent_y=a.y[t], agent_yaw=a.yaw[t], agent_vx=a.vx[t], agent_vy=a.vy[t],
            agent_length=a.length[t], agent_width=a.width[t], agent_valid=a.valid[t], agent_kind=a.kind,
            agent_ids=a.track_ids,
            goal_world=np.zeros((k, 2)) if goal_world is None else np.asarray(goal_world, float),
            goal_valid=np.zeros(k, bool) if goal_valid is None else np.asarray(goal_valid, bool),
            planner_fault=np.zeros(k, bool) if planner_fault is None else np.asarray(planner_fault, bool),
        )

    @classmethod
    def of_log(cls, scene: Scene, t: np.ndarray) -> Rollout:
        """The logged ego itself at steps t, as a rollout."""
        t = np.asarray(t, dtype=np.int64)
        e = scene.ego
        return cls.from_log_agents(scene, t, e.x[t], e.y[t], e.yaw[t], e.speed[t])

    def ego_corners(self) -> np.ndarray:
        """(K, 4, 2) FL, RL, RR, FR."""
        return box_corners(self.x, self.y, self.yaw, self.length, self.width)

    def agent_corners(self) -> np.ndarray:
        """(K, N, 4, 2)."""
        return box_corners(self.agent_x, self.agent_y, self.agent_yaw, self.agent_length, self.agent_width)

    def front_bumper(self) -> np.ndarray:
        """(K, 2) the middle of the ego's front edge."""
        h = self.length / 2.0
        return np.stack([self.x + h * np.cos(self.yaw), self.y + h * np.sin(self.yaw)], -1)

    def head(self, n: int) -> Rollout:
        """The first n steps."""
        return dataclasses.replace(self, **{name: getattr(self, name)[:n] for name in PER_STEP_FIELDS})

    def tail(self, n: int) -> Rollout:
        """The last n steps."""
        first = max(self.num_steps - n, 0)
        return dataclasses.replace(self, **{name: getattr(self, name)[first:] for name in PER_STEP_FIELDS})

    def agent_columns(self, cols: np.ndarray) -> Rollout:
        """The rollout with only agents `cols`."""
        per_agent = {name: getattr(self, name)[:, cols] for name in PER_STEP_FIELDS if name.startswith("agent_")}
        return dataclasses.replace(self, **per_agent, agent_kind=self.agent_kind[cols], agent_ids=self.agent_ids[cols])
