"""The ego's step: a learned planner's plan driven by the shared tracker, a reference planner's plan
landed on exactly where a kinematic bicycle can get there, and braking on a plan that cannot be
followed."""

from __future__ import annotations

import math

import numpy as np

from planner_core.models.base import NUM_WAYPOINTS, Planner, PlanOutput
from planner_core.simulation.config import EgoModel, KinematicLimits, SimConfig
from planner_core.simulation.tracker import integrate_arc, track
from planner_core.world.geometry import local_to_world, wrap_angle
from planner_core.world.scene import EgoState


def plan_fault(plan: PlanOutput, heatmap_shape: tuple[int, int] | None = None) -> str | None:
    """Why a plan cannot be followed, or None: non-finite waypoints or speeds, speeds that are not
    one per waypoint, a non-finite goal, or a heatmap that is not finite or not (H, W) =
    `heatmap_shape` (the raster's, where known). A broken heatmap or goal makes the waypoints
    conditioned on it untrustworthy too, so every such plan is a planner fault (the ego brakes)."""
    if not np.isfinite(plan.waypoints).all():
        bad = int((~np.isfinite(plan.waypoints).all(-1)).sum())
        return f"plan has {bad} non-finite waypoints (NaN or inf); the ego brakes"
    if plan.speeds is not None:
        speeds = np.asarray(plan.speeds)
        if speeds.shape != (NUM_WAYPOINTS,):
            return f"plan has speeds of shape {speeds.shape}, expected ({NUM_WAYPOINTS},); the ego brakes"
        if not np.isfinite(speeds).all():
            return "plan has non-finite speeds (NaN or inf); the ego brakes"
    for name in ("goal_m", "goal_px"):
        goal = getattr(plan, name)
        if goal is not None and not (np.shape(goal) == (2,) and np.isfinite(goal).all()):
            return f"plan's {name} is {np.asarray(goal).tolist()!r}, not 2 finite numbers; the ego brakes"
    if plan.heatmap is not None:
        heatmap = np.asarray(plan.heatmap)
        expected = heatmap_shape if heatmap_shape is not None else heatmap.shape[:2]
        if heatmap.ndim != 2 or heatmap.shape != tuple(expected):
            return (f"plan's heatmap has shape {heatmap.shape}, expected {tuple(expected)} (the raster's); "
                    f"the ego brakes")
        finite = np.isfinite(heatmap)
        if not finite.all():
            return f"plan's heatmap has {int((~finite).sum())} non-finite pixels (NaN or inf); the ego brakes"
    return None


def current_curvature(state: EgoState, min_arc_m: float) -> float:
    """The curvature of the ego's last step, from its history; 0 when unknown or too short."""
    if len(state.history) == 0 or not state.history_valid[0]:
        return 0.0
    px, py, pyaw = state.history[0]
    arc = math.hypot(state.x - px, state.y - py)
    if arc < min_arc_m:
        return 0.0
    return float(wrap_angle(state.yaw - pyaw)) / arc


def brake(state: EgoState, dt: float, decel_mps2: float, limits: KinematicLimits | None = None) -> EgoState:
    """Brake at `decel_mps2` keeping the current curvature."""
    kappa = current_curvature(state, (limits or KinematicLimits()).min_arc_m)
    return integrate_arc(state, max(state.speed - decel_mps2 * dt, 0.0), kappa, dt)


def step(state: EgoState, plan: PlanOutput, dt: float, limits: KinematicLimits | None = None) -> EgoState:
    """The ego one step later. `limits` None: it lands on the plan's first waypoint (ideal
    tracking). Otherwise a kinematic bicycle: the ego lands on the waypoint when the step's
    acceleration, curvature (of the arc through the waypoint), steering rate and heading are
    within `limits`; else it drives the arc the limits allow towards it. A non-finite plan
    brakes. Pure: neither `state` nor `plan` is changed."""
    if plan_fault(plan) is not None:
        return brake(state, dt, (limits or KinematicLimits()).fault_brake_mps2, limits)
    wx, wy, wyaw = (float(v) for v in plan.waypoints[0])
    dist = math.hypot(wx, wy)
    speed_next = float(plan.speeds[0]) if plan.speeds is not None else dist / dt
    if limits is None:
        x, y = local_to_world(state.pose, plan.waypoints[0, :2])
        return state.advanced(float(x), float(y), float(wrap_angle(state.yaw + wyaw)), speed_next,
                              (speed_next - state.speed) / dt)

    v = state.speed
    lo, hi = max(v - limits.max_brake_mps2 * dt, 0.0), v + limits.max_accel_mps2 * dt
    kappa_prev = current_curvature(state, limits.min_arc_m)
    kappa = 2.0 * wy / (dist * dist) if dist >= limits.min_arc_m else kappa_prev  # the arc through the waypoint
    tol = 1e-6
    speeds_ok = lo - tol <= speed_next <= hi + tol and lo - tol <= dist / dt <= hi + tol
    if dist >= limits.min_arc_m:
        path_ok = (wx > 0.0 and abs(kappa) <= limits.max_curvature_per_m + tol
                   and abs(kappa - kappa_prev) <= limits.max_curvature_rate_per_m_s * dt + tol
                   and abs(float(wrap_angle(wyaw - kappa * dist))) <= limits.heading_slip_rad)
    else:
        path_ok = wx > -limits.min_arc_m and abs(wyaw) <= limits.max_curvature_per_m * limits.min_arc_m + limits.heading_slip_rad
    if speeds_ok and path_ok:
        x, y = local_to_world(state.pose, plan.waypoints[0, :2])
        return state.advanced(float(x), float(y), float(wrap_angle(state.yaw + wyaw)), speed_next,
                              (speed_next - state.speed) / dt)

    target_speed = speed_next if wx > 0.0 else 0.0  # no reversing: a waypoint behind means stop
    speed_next = min(max(target_speed, lo), hi)
    rate = limits.max_curvature_rate_per_m_s * dt
    kappa = min(max(kappa, kappa_prev - rate, -limits.max_curvature_per_m), kappa_prev + rate, limits.max_curvature_per_m)
    return integrate_arc(state, speed_next, kappa, dt)


def follows_plan_exactly(planner: Planner) -> bool:
    """Whether the simulator lands the ego on this planner's plans rather than tracking them:
    the reference planners say so (`follows_plan_exactly = True`), so that the log retraces
    itself and the expert stays the reference it is."""
    return bool(getattr(planner, "follows_plan_exactly", False))


def ego_step(state: EgoState, plan: PlanOutput, dt: float, config: SimConfig, exact: bool) -> EgoState:
    """The ego one step later under `config.ego_model`: the shared tracker drives the plan, or
    (WAYPOINT, and reference planners under either tracker) `step` lands on its first pose within the
    kinematic limits, or (IDEAL) it lands there whatever it is. A faulty plan brakes."""
    if plan_fault(plan) is not None:
        return brake(state, dt, config.limits.fault_brake_mps2, config.limits)
    if config.ego_model is EgoModel.IDEAL:
        return step(state, plan, dt, None)
    if config.ego_model is EgoModel.WAYPOINT or exact:
        return step(state, plan, dt, config.limits)
    return track(state, plan, dt, config.tracker, current_curvature(state, config.limits.min_arc_m),
                 along_heading=config.ego_model is EgoModel.TRACKER_HEADING)


def braking_plan(state: EgoState, dt: float, decel_mps2: float) -> PlanOutput:
    """A plan that brakes straight ahead: what the simulator records for a planner that raised."""
    v = state.speed - decel_mps2 * dt * np.arange(1, NUM_WAYPOINTS + 1)
    v = np.maximum(v, 0.0)
    s = np.cumsum(0.5 * (np.concatenate([[state.speed], v[:-1]]) + v) * dt)
    return PlanOutput(waypoints=np.stack([s, np.zeros_like(s), np.zeros_like(s)], -1), speeds=v)
