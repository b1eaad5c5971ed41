"""How a closed-loop run is set up: the ego model, the other agents' mode, the kinematic limits, and
the steps a scene allows."""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field

from planner_core.models.base import NUM_WAYPOINTS
from planner_core.simulation.tracker import TrackerLimits
from planner_core.world.scene import Scene


class SimConfigError(ValueError):
    """Replay settings that do not fit the scene."""


class EgoModel(enum.Enum):
    TRACKER = "tracker"  # the shared controller drives the plan (reference planners land on theirs, as in WAYPOINT)
    TRACKER_HEADING = "tracker-heading"  # the same, its speed from the plan's progress along its headings (an option)
    WAYPOINT = "waypoint"  # the ego lands on the plan's first pose when a kinematic bicycle can get there within its limits
    IDEAL = "ideal"  # the ego lands on the plan's first pose, whatever it is


class AgentsMode(enum.Enum):
    LOG = "log"  # other agents replay their logs (non-reactive, as in the paper)
    REACTIVE = "reactive"  # vehicles follow IDM along their logged paths, reacting to the ego


@dataclass(frozen=True)
class KinematicLimits:
    """What the ego can do in one step. Curvature is 1/m; its rate is per second (the steering
    rate); `heading_slip_rad` is how far the end heading may differ from the arc's (a planner's
    yaw is never exactly its path's); `fault_brake_mps2` is the braking on a faulty plan."""

    max_accel_mps2: float = 4.0
    max_brake_mps2: float = 8.0
    max_curvature_per_m: float = 0.3
    max_curvature_rate_per_m_s: float = 1.5
    heading_slip_rad: float = 0.08
    fault_brake_mps2: float = 4.0
    # below this step length, curvature is not measurable: 1 mm of lateral noise (real localisation)
    # makes 2 * 1 mm / d^2 of curvature, 0.8 /m at d = 5 cm but 0.05 /m at 20 cm
    min_arc_m: float = 0.2

    def __post_init__(self) -> None:
        values = (self.max_accel_mps2, self.max_brake_mps2, self.max_curvature_per_m, self.max_curvature_rate_per_m_s,
                  self.heading_slip_rad, self.fault_brake_mps2, self.min_arc_m)
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise SimConfigError(f"kinematic limits must be positive and finite, got {self}")


@dataclass(frozen=True)
class SimConfig:
    """start_step: the log step the closed loop starts at (leaves room for raster history);
    num_steps: closed-loop steps, None for as many as the log allows with a 2 s future;
    catch_planner_errors: a planner that raises is recorded as a planner fault (the ego brakes)
    rather than ending the run."""

    start_step: int = 10
    num_steps: int | None = None
    history_steps: int = 10
    ego_model: EgoModel = EgoModel.TRACKER
    limits: KinematicLimits = field(default_factory=KinematicLimits)
    tracker: TrackerLimits = field(default_factory=TrackerLimits)
    agents: AgentsMode = AgentsMode.LOG
    catch_planner_errors: bool = True
    with_metrics: bool = True

    def __post_init__(self) -> None:
        if self.start_step < 0:
            raise SimConfigError(f"start step must be >= 0, got {self.start_step}")
        if self.num_steps is not None and self.num_steps < 1:
            raise SimConfigError(f"steps must be a positive number, got {self.num_steps}")
        if self.history_steps < 0:
            raise SimConfigError(f"history steps must be >= 0, got {self.history_steps}")
        if not isinstance(self.ego_model, EgoModel):
            raise SimConfigError(f"ego_model must be one of {', '.join(m.value for m in EgoModel)}, got {self.ego_model!r}")
        if not isinstance(self.agents, AgentsMode):
            raise SimConfigError(f"agents must be one of {', '.join(m.value for m in AgentsMode)}, got {self.agents!r}")
        if not isinstance(self.limits, KinematicLimits):
            raise SimConfigError(f"limits must be KinematicLimits, got {type(self.limits).__name__}")
        if not isinstance(self.tracker, TrackerLimits):
            raise SimConfigError(f"tracker must be TrackerLimits, got {type(self.tracker).__name__}")


@dataclass(frozen=True)
class PlannerDrive:
    """How one planner of a side-by-side run drives where it differs from the run's SimConfig: its
    own ego model and its own tracker limits (None: the run's). `heatviz replay --models M3
    M3:tracker-heading M3:lookahead_s=1.0` puts one network under three controllers."""

    ego_model: EgoModel | None = None
    tracker: TrackerLimits | None = None

    def applied_to(self, config: SimConfig) -> SimConfig:
        changes = {"ego_model": self.ego_model, "tracker": self.tracker}
        return dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})


def max_closed_loop_steps(scene: Scene, start_step: int) -> int:
    """Steps from `start_step` for which the log still reaches 2 s ahead."""
    return scene.num_steps - NUM_WAYPOINTS - start_step


def resolve_num_steps(scene: Scene, config: SimConfig) -> int:
    available = max_closed_loop_steps(scene, config.start_step)
    if available < 1:
        raise SimConfigError(
            f"scene {scene.id} has {scene.num_steps} log steps: too short to start at step "
            f"{config.start_step} with a 2 s future"
        )
    if config.num_steps is None:
        return available
    if config.num_steps > available:
        raise SimConfigError(
            f"steps must be in 1..{available} for scene {scene.id} "
            f"({scene.num_steps} log steps, starting at {config.start_step}), got {config.num_steps}"
        )
    return config.num_steps
