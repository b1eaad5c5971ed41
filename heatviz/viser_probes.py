"""What-if probes: ask the planner again about a recorded step, with one thing changed.

- `probe_goal`: the second stage's waypoints for a goal the user picks on the ground, and the
  heatmap's value there (heatmap models only, LearnedPlanner.plan_for_goal).
- `ablate`: the raster with some channels zeroed (a channel, or a group: agents, ego, map,
  lights, route), a copy; the recorded raster is never touched.
- `perturbed_ego`: the ego moved sideways and turned, to re-rasterize the step from there.
`what_if_plan` combines the last two. Pure functions over records and planners; no viewer here.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from heatviz.formatting import format_number
from planner_core.bev.raster import Raster, Rasterizer
from planner_core.models.base import Observation, Planner, PlanOutput
from planner_core.models.learned import LearnedPlanner
from planner_core.simulation.loop import StepRecord
from planner_core.simulation.perturb import shift_ego
from planner_core.world.geometry import local_to_world
from planner_core.world.scene import EgoState, Scene

MAX_LATERAL_M = 5.0
MAX_HEADING_RAD = math.radians(45.0)


class ProbeError(ValueError):
    """A what-if request the recorded step or the planner cannot answer."""


class ChannelGroup(enum.Enum):
    """Raster channels that are dropped together."""

    AGENTS = "agents"
    EGO = "ego"
    MAP = "map"
    LIGHTS = "lights"
    ROUTE = "route"


_MAP_LAYERS = ("drivable_area", "lane_boundaries", "lane_centrelines", "crosswalks")
_LIGHT_LAYERS = ("light_red", "light_yellow", "light_green")


def group_channels(group: ChannelGroup, channel_names: tuple[str, ...]) -> tuple[str, ...]:
    """The channels of `channel_names` that belong to `group`, in raster order."""
    member = {
        ChannelGroup.AGENTS: lambda n: n.startswith("agents_t"),
        ChannelGroup.EGO: lambda n: n.startswith("ego_t"),
        ChannelGroup.MAP: lambda n: n in _MAP_LAYERS,
        ChannelGroup.LIGHTS: lambda n: n in _LIGHT_LAYERS,
        ChannelGroup.ROUTE: lambda n: n == "route",
    }[group]
    return tuple(n for n in channel_names if member(n))


def ablate(raster: Raster, channels: Iterable[str]) -> Raster:
    """A copy of `raster` with `channels` zeroed; `raster` itself is unchanged."""
    names = tuple(channels)
    unknown = [n for n in names if n not in raster.channel_names]
    if unknown:
        raise ProbeError(f"no raster channel {unknown[0]!r} to drop; valid channels: {', '.join(raster.channel_names)}")
    data = raster.data.copy()
    data[[raster.channel_names.index(n) for n in names]] = 0
    return Raster(data, raster.channel_names, raster.frame)


def perturbed_ego(ego: EgoState, lateral_m: float, heading_rad: float) -> EgoState:
    """`ego` shifted by `lateral_m` to its left (negative: right) and turned by `heading_rad`
    (counter-clockwise), its past moved with it: the evaluation's out-of-distribution start
    (planner_core.simulation.perturb.shift_ego), within the what-if's ranges."""
    if not (math.isfinite(lateral_m) and abs(lateral_m) <= MAX_LATERAL_M):
        raise ProbeError(f"lateral offset must lie in [-{MAX_LATERAL_M:g}, {MAX_LATERAL_M:g}] m, got {lateral_m}")
    if not (math.isfinite(heading_rad) and abs(heading_rad) <= MAX_HEADING_RAD):
        raise ProbeError(f"heading offset must lie in [-{math.degrees(MAX_HEADING_RAD):g}, "
                         f"{math.degrees(MAX_HEADING_RAD):g}] degrees, got {math.degrees(heading_rad):g}")
    return shift_ego(ego, lateral_m, heading_rad)


def ground_point(ray_origin: np.ndarray, ray_direction: np.ndarray, ground_z: float = 0.0) -> np.ndarray | None:
    """Where a ray (3,) + s (3,), s >= 0, meets the plane z = ground_z: (2,) x, y, or None when
    it points away from the plane or runs parallel to it."""
    origin, direction = np.asarray(ray_origin, float), np.asarray(ray_direction, float)
    if abs(direction[2]) < 1e-9:
        return None
    s = (ground_z - origin[2]) / direction[2]
    return None if s < 0 else (origin + s * direction)[:2]


@dataclass(frozen=True)
class GoalProbe:
    """The planner's answer for a goal at `goal_world` (2,): that goal's pixel (row, col), the
    heatmap's value there, and the plan whose second stage ran on it (waypoints in the ego frame;
    `waypoints_world` (20, 2) the same in the world)."""

    goal_world: np.ndarray
    goal_px: np.ndarray
    heatmap_value: float
    plan: PlanOutput
    waypoints_world: np.ndarray


def probe_goal(planner: Planner, raster: Raster, ego: EgoState, goal_world: np.ndarray) -> GoalProbe:
    """Run `planner`'s second stage on the goal at world point `goal_world` (2,) of `raster`."""
    if not (isinstance(planner, LearnedPlanner) and planner.has_heatmap):
        raise ProbeError(f"{planner.name} has no goal-conditioned second stage; "
                         "only the heatmap models M2a-M2d and M3 answer a clicked goal")
    goal = np.asarray(goal_world, np.float64)
    px = raster.frame.world_to_pixel(goal)
    h, w = raster.shape
    row, col = round(float(px[0])), round(float(px[1]))
    if not (0 <= row < h and 0 <= col < w):
        raise ProbeError(f"the point ({goal[0]:.1f}, {goal[1]:.1f}) lies outside the raster "
                         f"(pixel row {row}, col {col}; the raster is {h}x{w}): click inside it")
    plan = planner.plan_for_goal(raster, px, ego.speed)
    return GoalProbe(goal, px, float(plan.heatmap[row, col]), plan, local_to_world(ego.pose, plan.waypoints[:, :2]))


@dataclass(frozen=True)
class WhatIf:
    """What to change at a step: channels to zero, and the ego moved by `lateral_m` (left) and
    turned by `heading_rad`."""

    dropped: tuple[str, ...] = ()
    lateral_m: float = 0.0
    heading_rad: float = 0.0

    def __post_init__(self) -> None:
        if len(set(self.dropped)) != len(self.dropped):
            raise ProbeError(f"a channel is dropped twice: {', '.join(self.dropped)}")
        perturbed_ego(_ORIGIN_EGO, self.lateral_m, self.heading_rad)  # checks the ranges

    @property
    def moves_ego(self) -> bool:
        return self.lateral_m != 0.0 or self.heading_rad != 0.0

    @property
    def is_identity(self) -> bool:
        return not self.dropped and not self.moves_ego

    def describe(self) -> str:
        parts = []
        if self.moves_ego:
            parts.append(f"ego {format_number(self.lateral_m, 1, sign=True)} m, "
                         f"{format_number(math.degrees(self.heading_rad), 0, sign=True)} deg")
        if self.dropped:
            parts.append(f"without {', '.join(self.dropped)}")
        return "; ".join(parts) or "as recorded"


_ORIGIN_EGO = EgoState(0.0, 0.0, 0.0, 0.0, np.zeros((0, 3)), np.zeros(0, bool))


@dataclass(frozen=True)
class WhatIfAnswer:
    """The raster the planner saw under a WhatIf, the ego it saw it from, and its plan."""

    raster: Raster
    ego: EgoState
    plan: PlanOutput


def what_if_plan(planner: Planner, scene: Scene, rasterizer: Rasterizer, record: StepRecord,
                 what_if: WhatIf) -> WhatIfAnswer:
    """Plan again at `record`'s step: re-rasterized from the moved ego when `what_if` moves it
    (agents as the log has them), then with its dropped channels zeroed."""
    if not isinstance(record.raster, Raster):
        raise ProbeError(f"{planner.name} was recorded without a raster; nothing to change")
    ego, raster = record.ego, record.raster
    if what_if.moves_ego:
        ego = perturbed_ego(record.ego, what_if.lateral_m, what_if.heading_rad)
        raster = rasterizer.rasterize(record.t, ego)
    if what_if.dropped:
        raster = ablate(raster, what_if.dropped)
    plan = planner.plan(Observation(scene=scene, t=record.t, ego=ego, raster=raster))
    return WhatIfAnswer(raster, ego, plan)
