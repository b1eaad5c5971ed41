"""Goals jittered around the logged one, with the logged path re-timed to reach them.

The heatmap planners' second stage is trained with the logged goal (teacher forcing), and the
logged goal always fits the ego's current speed. At run time it gets the heatmap's argmax,
metres off the log: trained on logged goals only, it reaches such a goal by jumping to whatever
speed the straight line implies. So a share of each batch gets a goal moved by up to
`max_offset_m` on each axis, and the target path becomes the logged one bent and re-timed to
end there as a car would drive it:

- along the path, the extra distance d comes at a constant extra acceleration from the current
  speed: s'(t) = s(t) + d (t / T)^2, so the first waypoint keeps the logged speed and the plan
  asks at most 2 d / T^2 (1.25 m/s2 at 2.5 m) more or less (a slow ego whose goal moves back
  would reverse: its progress is held monotone and scaled to end at the goal's distance);
- across it, the offset blends in by a smoothstep of time, so the path leaves with the logged
  heading and arrives parallel to it;
- the end lands exactly on the new goal; headings follow the new path.

A path shorter than `min_travel_m` (an ego standing still) keeps its goal: there is no speed
to re-time. Everything is in raster metres (planner_core.models.heatmap).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class GoalJitterError(ValueError):
    """Goal jitter settings that cannot be used."""


@dataclass(frozen=True)
class GoalJitter:
    """prob: the share of samples whose goal moves; max_offset_m: the offset's bound on each
    axis (uniform); min_travel_m: shorter logged paths keep their goal."""

    prob: float = 0.5
    max_offset_m: float = 2.5
    min_travel_m: float = 4.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.prob <= 1.0):
            raise GoalJitterError(f"goal jitter prob must be in [0, 1], got {self.prob!r}")
        if not (math.isfinite(self.max_offset_m) and self.max_offset_m > 0):
            raise GoalJitterError(f"goal jitter max_offset_m must be positive, got {self.max_offset_m!r}")
        if not (math.isfinite(self.min_travel_m) and self.min_travel_m >= 0):
            raise GoalJitterError(f"goal jitter min_travel_m must be >= 0, got {self.min_travel_m!r}")


def _path_point(points: np.ndarray, arc: np.ndarray, s: np.ndarray, end_yaw: float) -> np.ndarray:
    """Points (K, 2) at arc lengths s (K,) along a polyline; beyond its end, straight on along end_yaw."""
    x = np.interp(s, arc, points[:, 0])
    y = np.interp(s, arc, points[:, 1])
    beyond = np.clip(s - arc[-1], 0.0, None)
    return np.stack([x + beyond * math.cos(end_yaw), y + beyond * math.sin(end_yaw)], -1)


def retime_to_goal(waypoints: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The logged waypoints (20, 3) bent and re-timed to end at their goal + `offset` (2,)."""
    n = len(waypoints)
    points = np.concatenate([np.zeros((1, 2)), waypoints[:, :2]]).astype(np.float64)
    steps = np.hypot(*np.diff(points, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    keep = np.concatenate([[True], steps > 1e-9])  # np.interp needs increasing arc lengths
    points, arc = points[keep], arc[keep]
    end_yaw = float(waypoints[-1, 2])
    tangent = np.array([math.cos(end_yaw), math.sin(end_yaw)])
    normal = np.array([-tangent[1], tangent[0]])
    along, across = float(offset @ tangent), float(offset @ normal)
    tau = np.arange(1, n + 1) / n
    s_new = np.maximum.accumulate(np.clip(np.cumsum(steps) + along * tau**2, 0.0, None))
    end = max(arc[-1] + along, 0.0)
    if s_new[-1] > 0.0:  # a slow ego whose goal moved back: never reverse, and still end at the goal's distance
        s_new = s_new * (end / s_new[-1])
    smooth = (3.0 * tau**2 - 2.0 * tau**3)[:, None]
    xy = _path_point(points, arc, s_new, end_yaw) + across * smooth * normal
    goal = waypoints[-1, :2] + offset
    xy = xy + smooth * (goal - xy[-1])
    seg = np.diff(np.concatenate([np.zeros((1, 2)), xy]), axis=0)
    yaw = np.arctan2(seg[:, 1], seg[:, 0])
    short = np.hypot(*seg.T) < 1e-3  # no motion: keep the logged heading
    yaw[short] = waypoints[short, 2]
    yaw[:-1] = np.where(short[:-1], yaw[:-1], np.arctan2(seg[:-1, 1] + seg[1:, 1], seg[:-1, 0] + seg[1:, 0]))
    return np.concatenate([xy, yaw[:, None]], -1).astype(waypoints.dtype)


def jitter_goals(waypoints: np.ndarray, jitter: GoalJitter, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A batch of logged waypoints (B, 20, 3) -> (goals (B, 2), waypoints (B, 20, 3)): a
    `jitter.prob` share of the paths long enough moved to a goal up to max_offset_m away on each
    axis and re-timed; the others as logged (their goal the last waypoint)."""
    out = np.array(waypoints, copy=True)
    moved = rng.random(len(out)) < jitter.prob
    offsets = rng.uniform(-jitter.max_offset_m, jitter.max_offset_m, (len(out), 2))
    for i in np.flatnonzero(moved):
        path = np.concatenate([np.zeros((1, 2)), out[i, :, :2]])
        if np.hypot(*np.diff(path, axis=0).T).sum() >= jitter.min_travel_m:
            out[i] = retime_to_goal(out[i], offsets[i])
    return out[:, -1, :2].copy(), out
