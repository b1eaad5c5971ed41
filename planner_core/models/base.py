"""The one interface every planner implements, and what it returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from planner_core.bev.raster import Raster
from planner_core.world.scene import EgoState, Scene

NUM_WAYPOINTS = 20  # 2 s at 10 Hz
HORIZON_S = 2.0


@dataclass(frozen=True)
class Observation:
    """What a planner is given at step t. Learned planners read only `raster` and `ego`;
    reference planners (log, expert) may read the whole scene, which they never modify."""

    scene: Scene
    t: int
    ego: EgoState
    raster: Raster | None = None


@dataclass(frozen=True)
class PlanOutput:
    """A plan. waypoints (20, 3) float64: (x, y, yaw) in the ego frame at t + 0.1 s ... t + 2 s.
    heatmap (H, W) float32 in [0, 1] or None; goals in pixels are (row, col), in metres the ego
    frame; top-k goals (K, 2) with scores (K,). The simulator drives the plan with its tracker
    (planner_core.simulation.tracker); `log` and `expert` plans are followed exactly."""

    waypoints: np.ndarray
    speeds: np.ndarray | None = None  # (20,) m/s where the planner knows them
    heatmap: np.ndarray | None = None
    goal_px: np.ndarray | None = None
    goal_m: np.ndarray | None = None
    topk_goals_px: np.ndarray | None = None
    topk_scores: np.ndarray | None = None
    search_box: tuple[int, int, int, int] | None = None  # (row0, col0, row1, col1), half-open: where the argmax looks
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    inference_s: float = 0.0

    def __post_init__(self) -> None:
        if self.waypoints.shape != (NUM_WAYPOINTS, 3):
            raise ValueError(f"waypoints must be ({NUM_WAYPOINTS}, 3), got {self.waypoints.shape}")


class Planner(Protocol):
    """Anything that maps an observation to a plan."""

    name: str

    def reset(self, scene: Scene) -> None:
        """Forget any state from a previous run; called once before a rollout of `scene`."""
        ...

    def plan(self, obs: Observation) -> PlanOutput: ...
