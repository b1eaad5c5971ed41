"""Closed-loop replay: the ego follows a planner while the other agents replay their logs.

`run` yields one StepRecord per 0.1 s step. The scene is never modified; the ego's state is
the only thing that evolves, by a pure `step(state, plan)`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from planner_core.geometry import local_to_world, wrap_angle
from planner_core.models.base import NUM_WAYPOINTS, Observation, Planner, PlanOutput
from planner_core.scene import EgoState, Scene
from planner_core.targets import TargetBuilder, TargetConfig, road_mask_of


class SimConfigError(ValueError):
    """Replay settings that do not fit the scene."""


@dataclass(frozen=True)
class SimConfig:
    """start_step: the log step the closed loop starts at (leaves room for raster history);
    num_steps: closed-loop steps, None for as many as the log allows with a 2 s future."""

    start_step: int = 10
    num_steps: int | None = None
    history_steps: int = 10

    def __post_init__(self) -> None:
        if self.start_step < 0:
            raise SimConfigError(f"start step must be >= 0, got {self.start_step}")
        if self.num_steps is not None and self.num_steps < 1:
            raise SimConfigError(f"steps must be a positive number, got {self.num_steps}")
        if self.history_steps < 0:
            raise SimConfigError(f"history steps must be >= 0, got {self.history_steps}")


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


@dataclass(frozen=True)
class StepRecord:
    """Everything about one closed-loop step. `t` indexes the scene's log."""

    t: int
    sim_time_s: float
    ego: EgoState
    raster: "object | None"  # planner_core.raster.Raster
    plan: PlanOutput
    target: "object | None" = None  # planner_core.targets.Target, where the log reaches 2 s ahead
    metrics: "object | None" = None
    events: tuple[str, ...] = ()


def step(state: EgoState, plan: PlanOutput, dt: float) -> EgoState:
    """The ego one step later: it moves to the plan's first waypoint."""
    x, y = local_to_world(state.pose, plan.waypoints[0, :2])
    yaw = float(wrap_angle(state.yaw + plan.waypoints[0, 2]))
    if plan.speeds is not None:
        speed = float(plan.speeds[0])
    else:
        speed = float(np.hypot(*plan.waypoints[0, :2]) / dt)
    return state.advanced(float(x), float(y), yaw, speed)


def run(
    scene: Scene,
    planner: Planner,
    rasterizer: "object | None" = None,
    config: SimConfig = SimConfig(),
    target_config: TargetConfig | None = None,
) -> Iterator[StepRecord]:
    """Roll `planner` out on `scene`; yields a StepRecord per step. `rasterizer` (a
    planner_core.raster.Rasterizer for this scene) renders what the planner sees; with a
    `target_config` each step also carries the ground truth in that raster's frame."""
    num_steps = resolve_num_steps(scene, config)
    planner.reset(scene)
    targets = TargetBuilder(scene) if target_config is not None and rasterizer is not None else None
    ego = EgoState.from_log(scene.ego, config.start_step, config.history_steps)
    for k in range(num_steps):
        t = config.start_step + k
        raster = rasterizer.rasterize(t, ego) if rasterizer is not None else None
        target = None
        if targets is not None:
            road = None if scene.map.is_empty else road_mask_of(raster)
            target = targets.build(t, raster.frame, road, target_config)
        plan = planner.plan(Observation(scene=scene, t=t, ego=ego, raster=raster))
        yield StepRecord(t=t, sim_time_s=k * scene.dt, ego=ego, raster=raster, plan=plan, target=target)
        ego = step(ego, plan, scene.dt)
