"""The record of one closed-loop run: the ego and the agents it drove among, as arrays over its
steps."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from planner_core.world.geometry import box_corners
from planner_core.world.scene import Scene, Tracks

# the ego's fields of a Rollout indexed by step (the agents slice themselves: Tracks.steps)
PER_STEP_FIELDS = ("t", "x", "y", "yaw", "speed", "goal_world", "goal_valid", "planner_fault")


@dataclass(frozen=True)
class Rollout:
    """A closed-loop run as arrays over its K steps: the ego, and the agents it drove among.

    t (K,) int64 log steps; ego x, y, yaw, speed (K,) float64; ego size in metres. `agents`: the
    other agents as driven in the run (the log, or the reactive simulation), Tracks over the same
    K steps. goal_world (K, 2) where the planner named a goal (goal_valid (K,) bool);
    planner_fault (K,) bool.
    """

    t: np.ndarray
    dt: float
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    length: float
    width: float
    agents: Tracks
    goal_world: np.ndarray
    goal_valid: np.ndarray
    planner_fault: np.ndarray

    def __post_init__(self) -> None:
        k = self.t.shape
        for name in ("x", "y", "yaw", "speed", "goal_valid", "planner_fault"):
            if getattr(self, name).shape != k:
                raise ValueError(f"rollout {name} must be shaped {k}, got {getattr(self, name).shape}")
        if self.agents.num_steps != k[0]:
            raise ValueError(f"rollout agents have {self.agents.num_steps} steps, ego has {k[0]}")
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
        k = len(t)
        return cls(
            t=t, dt=scene.dt, x=np.asarray(x, float), y=np.asarray(y, float), yaw=np.asarray(yaw, float),
            speed=np.asarray(speed, float), length=scene.ego.length, width=scene.ego.width,
            agents=scene.agents.steps(t),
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
        a = self.agents
        return box_corners(a.x, a.y, a.yaw, a.length, a.width)

    def front_bumper(self) -> np.ndarray:
        """(K, 2) the middle of the ego's front edge."""
        h = self.length / 2.0
        return np.stack([self.x + h * np.cos(self.yaw), self.y + h * np.sin(self.yaw)], -1)

    def steps(self, index: slice) -> Rollout:
        """The rollout over steps `index` (a slice of its K steps)."""
        return dataclasses.replace(self, **{name: getattr(self, name)[index] for name in PER_STEP_FIELDS},
                                   agents=self.agents.steps(index))

    def head(self, n: int) -> Rollout:
        """The first n steps."""
        return self.steps(slice(None, n))

    def tail(self, n: int) -> Rollout:
        """The last n steps."""
        return self.steps(slice(max(self.num_steps - n, 0), None))

    def with_agents(self, cols: np.ndarray) -> Rollout:
        """The rollout with only agents `cols`."""
        return dataclasses.replace(self, agents=self.agents.columns(cols))
