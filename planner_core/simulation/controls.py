"""The rules of motion the expert and the procedural traffic share: car following (IDM), when to
stop for a light, the lateral controller, and the boxes a driver keeps clear of."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner_core.world.geometry import box_corners
from planner_core.world.scene import AgentKind, AgentStates, LightState


@dataclass(frozen=True)
class IdmParams:
    """Intelligent Driver Model parameters (Treiber et al.)."""

    time_headway_s: float = 1.4
    min_gap_m: float = 2.5
    max_accel_mps2: float = 1.5
    comfort_decel_mps2: float = 2.5
    exponent: float = 4.0

    def __post_init__(self) -> None:
        if min(self.time_headway_s, self.max_accel_mps2, self.comfort_decel_mps2, self.exponent) <= 0:
            raise ValueError(f"IDM parameters must be positive, got {self}")
        if self.min_gap_m < 0:
            raise ValueError(f"IDM min gap must be >= 0, got {self.min_gap_m}")


def idm_free_accel(speed, desired_speed, p: IdmParams):
    """The free-road term: approach the desired speed; above it, slow down within about 1 s."""
    speed = np.asarray(speed, dtype=np.float64)
    v0 = np.maximum(np.asarray(desired_speed, dtype=np.float64), 0.1)
    below = p.max_accel_mps2 * (1.0 - (speed / v0) ** p.exponent)
    above = np.maximum(-(speed - v0) / 1.0, -3.0)
    return np.where(speed <= v0, below, above)


def idm_interaction(speed, gap_m, lead_speed, min_gap_m, p: IdmParams):
    """The braking term IDM subtracts for a leader `gap_m` ahead (bumper to bumper)."""
    speed = np.asarray(speed, dtype=np.float64)
    dv = speed - np.asarray(lead_speed, dtype=np.float64)
    s_star = min_gap_m + np.maximum(0.0, speed * p.time_headway_s
                                    + speed * dv / (2.0 * math.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2)))
    return p.max_accel_mps2 * (s_star / np.maximum(gap_m, 0.1)) ** 2


def idm_accel(speed, desired_speed, gap_m, lead_speed, p: IdmParams, min_gap_m: float | None = None):
    """IDM acceleration for a follower; gap may be inf (free road). All arguments broadcast."""
    gap = np.asarray(gap_m, dtype=np.float64)
    s0 = p.min_gap_m if min_gap_m is None else min_gap_m
    inter = np.where(np.isfinite(gap), idm_interaction(speed, np.where(np.isfinite(gap), gap, 1.0), lead_speed, s0, p), 0.0)
    return idm_free_accel(speed, desired_speed, p) - inter


STOP_SHORT_M = 0.5  # drivers aim to stop this far before a stop line, then keep IDM's 0.5 m


def must_stop(light_state: int, speed: float, gap_m: float, comfort_decel_mps2: float) -> bool:
    """Whether a driver whose front bumper is `gap_m` before a stop line stops for it: always
    at red, at yellow only if braking at `comfort_decel_mps2` or less suffices; never once
    past the line (gap below -0.2 m)."""
    if gap_m < -0.2:
        return False
    if light_state == LightState.RED:
        return True
    if light_state == LightState.YELLOW:
        return speed * speed / (2.0 * max(gap_m - STOP_SHORT_M, 0.05)) <= comfort_decel_mps2
    return False


@dataclass(frozen=True)
class LateralParams:
    """Tracking of a lateral offset target in arc length: a critically damped second-order
    response over `settle_time_s` at the current speed, with lateral acceleration and heading
    offset capped. Produces lane changes of about 3-4 s without overshoot."""

    settle_time_s: float = 3.0
    min_settle_m: float = 8.0
    max_lateral_accel_mps2: float = 1.5
    max_lateral_speed_mps: float = 1.3
    max_heading_offset_rad: float = 0.3

    def __post_init__(self) -> None:
        if min(self.settle_time_s, self.min_settle_m, self.max_lateral_accel_mps2, self.max_lateral_speed_mps,
               self.max_heading_offset_rad) <= 0:
            raise ValueError(f"lateral parameters must be positive, got {self}")


def lateral_step(error: float, slope: float, speed: float, ds: float, p: LateralParams) -> tuple[float, float]:
    """Advance the tracking error (m) and its slope d(error)/ds over `ds` metres of travel."""
    if ds <= 0.0:
        return error, slope
    v = max(speed, 2.0)
    omega = 4.0 / max(v * p.settle_time_s, p.min_settle_m)
    kmax = p.max_lateral_accel_mps2 / (v * v)
    hmax = min(p.max_heading_offset_rad, p.max_lateral_speed_mps / v)
    curv = min(max(-omega * omega * error - 2.0 * omega * slope, -kmax), kmax)
    new_slope = min(max(slope + curv * ds, -hmax), hmax)
    return error + 0.5 * (slope + new_slope) * ds, new_slope


def smoothstep(x):
    """C2 ramp from 0 (x <= 0) to 1 (x >= 1)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


PEDESTRIAN_LOOKAHEAD_S = 2.0


def obstacle_corners(x, y, yaw, vx, vy, length, width, kind) -> np.ndarray:
    """Corners (M, 4, 2) of the boxes drivers keep out of: each agent's box, pedestrians'
    stretched along their walking velocity over the next PEDESTRIAN_LOOKAHEAD_S, so that a
    pedestrian about to step into a lane already blocks it."""
    x, y, yaw, vx, vy, length, width = (np.asarray(a, dtype=np.float64) for a in (x, y, yaw, vx, vy, length, width))
    walk = (np.asarray(kind) == AgentKind.PEDESTRIAN) & (np.hypot(vx, vy) > 0.05)
    if not walk.any():
        return box_corners(x, y, yaw, length, width).reshape(-1, 4, 2)
    reach = np.where(walk, np.hypot(vx, vy) * PEDESTRIAN_LOOKAHEAD_S, 0.0)
    heading = np.where(walk, np.arctan2(vy, vx), yaw)
    # a walking pedestrian: a box along its velocity from where it is to where it will be
    cx = np.where(walk, x + 0.5 * vx * PEDESTRIAN_LOOKAHEAD_S, x)
    cy = np.where(walk, y + 0.5 * vy * PEDESTRIAN_LOOKAHEAD_S, y)
    return box_corners(cx, cy, heading, np.where(walk, np.maximum(length, width) + reach, length), width).reshape(-1, 4, 2)


def agent_obstacle_corners(agents: AgentStates) -> np.ndarray:
    """(N, 4, 2) obstacle_corners of agent states."""
    return obstacle_corners(agents.x, agents.y, agents.yaw, agents.vx, agents.vy, agents.length, agents.width,
                            agents.kind)
