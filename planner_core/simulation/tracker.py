"""The controller every learned planner drives through.

A plan is 20 poses over 2 s; a real vehicle does not jump onto the first of them. The tracker
turns the plan into one step of a kinematic bicycle, as a car's own controller would:

- steering by pure pursuit: the arc through the plan's point `lookahead_s` of the ego's current
  speed ahead (at least `min_lookahead_m`) along the plan's path. The first lookahead, 1 s,
  turned an ego started off its lane back too late: at 10 m/s it aimed 10 m along a plan that
  turned 0.37 rad within its first second and steered 0.06 /m, so the ego drifted 0.8 m further
  out before it turned back (lanechange-9000 from its perturbed start); 0.6 s passed 9 more of
  335 fresh scenes with M3 and 3 more with M2d (README, "Why M2d failed", cause 10). A slow plan
  is shorter than the lookahead: beyond its end the path goes on along the plan's own terminal
  curvature. Going on straight, as a first version did, steered a 1 m plan on a 10 m circle at
  55% of its curvature (36% at 0.6 m), so a car creeping through a turn drifted to its outside.
  As an option (`anticipation_s`, off in the shared tracker) it also takes the arc through the
  point that many seconds of the speed ahead and steers the harder of the two where they turn the
  same way: a test of whether the longer lookahead wins junction turns by turning in earlier
  (it did not: README, cause 10);
- speed from the plan's timing: the constant acceleration that puts the ego where the plan is
  at `speed_horizon_s`, i.e. a = 2 (s_plan(T) - v T) / T^2, s_plan the plan's arc length (or,
  as an option, its progress along its own headings: `plan_progress_along_heading`);
- limits, all documented in TrackerLimits: acceleration in [-max_brake, +max_accel], its change
  by at most max_jerk per second, curvature at most max_curvature, its change by at most
  max_curvature_rate per second.

It sees only the plan and the ego's own state: no agents, no map, no safety filter, so that what
the ego does is what the model planned, executed as a car can. `track` is pure.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from planner_core.models.base import PlanOutput
from planner_core.world.geometry import wrap_angle
from planner_core.world.scene import EgoState

STOP_SPEED_MPS = 0.1


class TrackerConfigError(ValueError):
    """Tracker limits that are not positive and finite."""


@dataclass(frozen=True)
class TrackerLimits:
    """lookahead_s: pure pursuit aims this many seconds of the current speed ahead along the plan
    (min_lookahead_m at least, so that a slow ego still steers smoothly; 0.6 s, shortened from
    1 s, see the module's docstring); speed_horizon_s: the plan's time whose position sets the
    acceleration. The limits are a comfortable passenger
    car's: 2 m/s2 forward, 6 m/s2 braking (a firm stop; the kinematic limit is 8), jerk 10 m/s3
    (braking builds up to 6 m/s2 within 0.6 s), curvature 0.3 /m (a 3.3 m radius) changing by at
    most 1.5 /m a second. anticipation_s: None, or a second lookahead (more than lookahead_s)
    whose arc is steered where it turns the same way as the first and harder."""

    lookahead_s: float = 0.6
    min_lookahead_m: float = 3.0
    anticipation_s: float | None = None
    speed_horizon_s: float = 1.0
    max_accel_mps2: float = 2.0
    max_brake_mps2: float = 6.0
    max_jerk_mps3: float = 10.0
    max_curvature_per_m: float = 0.3
    max_curvature_rate_per_m_s: float = 1.5

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if name == "anticipation_s" and value is None:
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise TrackerConfigError(f"tracker limit {name} must be positive and finite, got {value!r}")
        if self.speed_horizon_s > 2.0:
            raise TrackerConfigError(f"speed_horizon_s must be within the plan's 2 s, got {self.speed_horizon_s}")
        if self.anticipation_s is not None and self.anticipation_s <= self.lookahead_s:
            raise TrackerConfigError(f"anticipation_s must be longer than lookahead_s ({self.lookahead_s:g} s) "
                                     f"or None, got {self.anticipation_s:g}")


def tracker_from_fields(text: str) -> TrackerLimits:
    """`NAME=VALUE,...` (e.g. 'lookahead_s=1.0,min_lookahead_m=5') as the shared TrackerLimits with
    those fields replaced; '' is the shared tracker. TrackerConfigError, one line, for an unknown
    field, a value that is not a number ('none' for anticipation_s), or limits the tracker refuses."""
    names = [f.name for f in dataclasses.fields(TrackerLimits)]
    changes: dict[str, float | None] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, sep, value = item.partition("=")
        if not sep or name not in names:
            raise TrackerConfigError(f"expected NAME=VALUE with NAME one of {', '.join(names)}, got {item!r}")
        try:
            changes[name] = None if value.lower() == "none" else float(value)
        except ValueError:
            raise TrackerConfigError(f"{name} must be a number (or none), got {value!r}") from None
    return dataclasses.replace(TrackerLimits(), **changes)


def tracker_label(limits: TrackerLimits) -> str:
    """The fields where `limits` differs from the shared tracker ('lookahead_s=1'), or 'shared tracker'."""
    shared = TrackerLimits()
    changed = [f"{f.name}={'none' if getattr(limits, f.name) is None else format(getattr(limits, f.name), 'g')}"
               for f in dataclasses.fields(limits) if getattr(limits, f.name) != getattr(shared, f.name)]
    return ",".join(changed) or "shared tracker"


def plan_path(plan: PlanOutput) -> tuple[np.ndarray, np.ndarray]:
    """The plan's path from the ego: points (21, 2) starting at the origin, and their arc lengths (21,)."""
    points = np.concatenate([np.zeros((1, 2)), np.asarray(plan.waypoints, np.float64)[:, :2]])
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    return points, arc


MIN_TERMINAL_ARC_M = 0.25


def terminal_curvature(plan: PlanOutput, arc: np.ndarray, limit: float) -> float:
    """The plan's curvature over its second second, the heading it turns through per metre, or
    over the whole plan where the second second covers less than MIN_TERMINAL_ARC_M; clipped to
    +-limit. 0 where the whole plan is that short (a stop): its headings say nothing of a path."""
    yaw = np.concatenate([[0.0], np.asarray(plan.waypoints, np.float64)[:, 2]])  # the ego heads along +x
    mid = len(yaw) // 2
    for start in (mid, 0):
        span = arc[-1] - arc[start]
        if span >= MIN_TERMINAL_ARC_M:
            return float(np.clip(wrap_angle(yaw[-1] - yaw[start]) / span, -limit, limit))
    return 0.0


def point_at_arc(points: np.ndarray, arc: np.ndarray, s: float, end_yaw: float, end_curvature: float = 0.0) -> np.ndarray:
    """The point at arc length s along the path; beyond its end, on along the circle of
    `end_curvature` from its last point and heading `end_yaw` (a plan that slows down is shorter
    than the lookahead)."""
    if s >= arc[-1]:
        extra = s - arc[-1]
        turn = end_curvature * extra
        if abs(turn) < 1e-9:
            return points[-1] + extra * np.array([math.cos(end_yaw), math.sin(end_yaw)])
        r = 1.0 / end_curvature
        return points[-1] + r * np.array([math.sin(end_yaw + turn) - math.sin(end_yaw),
                                          math.cos(end_yaw) - math.cos(end_yaw + turn)])
    i = int(np.searchsorted(arc, s, side="right")) - 1
    u = (s - arc[i]) / max(arc[i + 1] - arc[i], 1e-12)
    return points[i] + u * (points[i + 1] - points[i])


def pursuit_curvature(target: np.ndarray) -> float:
    """The curvature of the arc from the ego (at the origin, heading +x) through `target`:
    2 y / d^2. A target behind the ego gives the tightest turn towards its side (handled by the
    caller's clamp) through the same formula's sign."""
    x, y = float(target[0]), float(target[1])
    d2 = x * x + y * y
    if d2 < 1e-9:
        return 0.0
    if x <= 0.0:
        return math.copysign(1e3, y) if abs(y) > 1e-9 else 0.0
    return 2.0 * y / d2


def plan_progress(plan: PlanOutput, dt: float, horizon_s: float) -> float:
    """How far along its path the plan is at horizon_s (linear between waypoints)."""
    _, arc = plan_path(plan)
    times = dt * np.arange(len(arc))
    return float(np.interp(horizon_s, times, arc))


def plan_progress_along_heading(plan: PlanOutput, dt: float, horizon_s: float) -> float:
    """How far forward the plan has gone at horizon_s (linear between waypoints): each step's
    displacement along the plan's own heading over it (the mean of its end yaws), summed with its
    sign, the distance a car's wheels would cover. The path's arc length also counts sideways drift
    and jitter: a stop plan whose poses drift 0.3 m sideways with centimetres of jitter has an arc
    of 0.6 m in its first second, so the arc tracker drives it at a 0.6 m/s creep. On a circle each
    step's chord points along its mean heading, so there the two agree to the chord's length.
    The shared tracker keeps the arc (`--ego-model tracker`); this drives `tracker-heading`, an
    option the README measures."""
    points, _ = plan_path(plan)
    yaw = np.concatenate([[0.0], np.asarray(plan.waypoints, np.float64)[:, 2]])
    heading = yaw[:-1] + 0.5 * wrap_angle(np.diff(yaw))
    step = np.diff(points, axis=0)
    forward = np.concatenate([[0.0], np.cumsum(step[:, 0] * np.cos(heading) + step[:, 1] * np.sin(heading))])
    times = dt * np.arange(len(forward))
    return float(np.interp(horizon_s, times, forward))


def integrate_arc(state: EgoState, speed_next: float, curvature: float, dt: float) -> EgoState:
    """The kinematic bicycle over one step, exactly, at constant curvature and acceleration;
    the step's acceleration becomes the state's."""
    ds = 0.5 * (state.speed + speed_next) * dt
    dyaw = curvature * ds
    chord = ds * (math.sin(dyaw / 2.0) / (dyaw / 2.0) if abs(dyaw) > 1e-9 else 1.0)
    heading = state.yaw + dyaw / 2.0
    return state.advanced(state.x + chord * math.cos(heading), state.y + chord * math.sin(heading),
                          float(wrap_angle(state.yaw + dyaw)), speed_next, (speed_next - state.speed) / dt)


def track(state: EgoState, plan: PlanOutput, dt: float, limits: TrackerLimits, curvature_now: float,
          along_heading: bool = False) -> EgoState:
    """The ego one step later, following `plan` (finite, checked by the caller) within `limits`.
    `curvature_now` is the ego's current curvature (the steering's state); `along_heading`: the
    plan's progress by `plan_progress_along_heading` instead of its arc length."""
    v = state.speed
    points, arc = plan_path(plan)
    end_yaw = float(plan.waypoints[-1, 2])
    lookahead = max(limits.min_lookahead_m, v * limits.lookahead_s)
    end_curvature = terminal_curvature(plan, arc, limits.max_curvature_per_m)
    kappa = pursuit_curvature(point_at_arc(points, arc, lookahead, end_yaw, end_curvature))
    if limits.anticipation_s is not None:
        far = max(limits.min_lookahead_m, v * limits.anticipation_s)
        kappa_far = pursuit_curvature(point_at_arc(points, arc, far, end_yaw, end_curvature))
        if kappa_far * kappa > 0.0 and abs(kappa_far) > abs(kappa):
            kappa = kappa_far
    rate = limits.max_curvature_rate_per_m_s * dt
    kappa = min(max(kappa, curvature_now - rate, -limits.max_curvature_per_m),
                curvature_now + rate, limits.max_curvature_per_m)

    horizon = limits.speed_horizon_s
    progress = plan_progress_along_heading if along_heading else plan_progress
    accel = 2.0 * (progress(plan, dt, horizon) - v * horizon) / (horizon * horizon)
    jerk = limits.max_jerk_mps3 * dt
    accel = min(max(accel, state.accel - jerk, -limits.max_brake_mps2), state.accel + jerk, limits.max_accel_mps2)
    speed_next = max(v + accel * dt, 0.0)
    if accel < 0.0 and speed_next < STOP_SPEED_MPS and v <= limits.max_brake_mps2 * dt:
        speed_next = 0.0  # braking to a plan that stands still: stop rather than creep towards 0 for ever
    return integrate_arc(state, speed_next, kappa, dt)
