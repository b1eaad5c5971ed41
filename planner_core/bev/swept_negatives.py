"""Negative values along the way to a goal, not only at it (M3's target,
planner_core.bev.targets.TargetConfig.swept_negatives).

M2d's negative kernel marks each agent's box at t + 2 s: a goal is bad when the ego would stand
where an agent stands at the end of the horizon. A goal beyond a slow leader in its lane passes
that test although the way there runs through the leader. The swept negative asks the question
along the way: driving from its pose at t to the goal in a straight line at an even pace, where
is the ego at each sampled step t + k, and does that point come within `conflict_m` of the
agent's box at the same step t + k? Both positions move with time, so a leader the ego follows
at its own speed is never in the way (the ego reaches a point after the leader has left it),
while a leader the ego would catch is.

Per agent the kernel is exp(-d^2 / (2 sigma^2)) with d the smallest such distance over the
sampled steps before the horizon, cut where d > conflict_m (the ego's half width: closer than
that the two boxes overlap), and M2d's end-point kernel where it is larger. The cut keeps the
swept term off the 0.5 plateau: a car passing in the next lane leaves it untouched. The swept
term is computed over the pixels of one box (the loss region), the end-point kernel everywhere.

The ego is its centre unless `ego_reach_m` is given (TargetConfig.ego_length_negatives: half the
ego's length): then it is the centre and the points half and all of that reach ahead of it along
the way to the goal, its front included, and each distance is the nearest of them. A goal a
metre short of a queued car whose rear is 2 m ahead is then marked where the ego's front would
reach the car, while the way out into the next lane beside it keeps its own distances.
"""

from __future__ import annotations

import numpy as np

from planner_core.bev.frame import BevFrame
from planner_core.world.geometry import box_distance_sq

PixelBox = tuple[int, int, int, int]
SAMPLE_EVERY_STEPS = 2  # 0.2 s: a box 4 m long is not skipped at up to 20 m/s of closing speed


def swept_distances_m(frame: BevFrame, box: PixelBox, corners: np.ndarray, valid: np.ndarray,
                      horizon_steps: int, ego_reach_m: float = 0.0,
                      exact_within_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """For each goal pixel of `box` (row0, col0, row1, col1), half-open, and each agent n:
    (N, h, w) the distance from the goal to the agent's box at t + horizon (inf where it is not
    valid then), and (N, h, w) the smallest distance over the sampled steps k in (0, horizon)
    between the ego driving straight from `frame`'s ego pose to that goal at an even pace and
    the agent's box at t + k (inf where no sampled step has the agent). Metres. With `ego_reach_m`
    each distance is the nearest of the ego's centre and the points up to that reach ahead of it
    along the way (the ego's heading for a goal within a pixel of its start).
    `exact_within_m` bounds where the points ahead are measured: a point `a` metres ahead is
    measured only where the centre is within exact_within_m + a of the box (farther, the point
    cannot come within exact_within_m), so distances up to exact_within_m are exact and larger
    ones may be the centre's. A kernel cut at or below it is unchanged, at a fraction of the cost.
    `corners` (horizon + 1, N, 4, 2) world, steps t .. t + horizon; `valid` (horizon + 1, N)."""
    row0, col0, row1, col1 = box
    rows, cols = np.mgrid[row0:row1, col0:col1]
    goals = frame.pixel_to_world(np.stack([rows, cols], -1).reshape(-1, 2).astype(np.float64))  # (P, 2)
    start = np.asarray(frame.ego_pose[:2], np.float64)
    n = corners.shape[1]
    way = goals - start
    length = np.linalg.norm(way, axis=-1, keepdims=True)
    heading = np.array([np.cos(frame.ego_pose[2]), np.sin(frame.ego_pose[2])])
    direction = np.where(length > frame.config.pixel_size_m, way / np.maximum(length, 1e-12), heading)
    ahead_m = [] if ego_reach_m <= 0 else [0.5 * ego_reach_m, ego_reach_m]  # the body ahead of its centre

    def nearest_sq(centres: np.ndarray, k: int) -> np.ndarray:  # (N, P), inf for agents absent at k
        out = np.full((n, len(centres)), np.inf)
        present = np.flatnonzero(valid[k])
        if not len(present):
            return out
        boxes = corners[k, present]
        near = box_distance_sq(np.broadcast_to(centres, (len(present), *centres.shape)), boxes)
        for ahead in ahead_m:
            agent, pixel = np.nonzero(near < (exact_within_m + ahead) ** 2)
            points = centres[pixel] + ahead * direction[pixel]
            near[agent, pixel] = np.minimum(near[agent, pixel],
                                            box_distance_sq(points[:, None], boxes[agent])[:, 0])
        out[present] = near
        return out

    end = nearest_sq(goals, horizon_steps)
    along = np.full((n, len(goals)), np.inf)
    for k in range(SAMPLE_EVERY_STEPS, horizon_steps, SAMPLE_EVERY_STEPS):
        along = np.minimum(along, nearest_sq(start + (k / horizon_steps) * (goals - start), k))
    return np.sqrt(end).reshape(n, *rows.shape), np.sqrt(along).reshape(n, *rows.shape)


def swept_negative(frame: BevFrame, box: PixelBox, corners: np.ndarray, valid: np.ndarray, horizon_steps: int,
                   sigma_m: float, conflict_m: float, ego_reach_m: float = 0.0) -> np.ndarray:
    """(h, w) float64 over the pixels of `box`: the sum over agents of the larger of the end-point
    kernel (exp(-d^2 / (2 sigma^2)) of the distance at t + horizon, cut beyond 3 sigma, M2d's) and
    the swept kernel (the same of the smallest distance along the way, cut beyond conflict_m); see
    the module docstring and swept_distances_m."""
    end, along = swept_distances_m(frame, box, corners, valid, horizon_steps, ego_reach_m,
                                   exact_within_m=max(3.0 * sigma_m, conflict_m))

    def kernel(d: np.ndarray, cut: float) -> np.ndarray:
        return np.where(d <= cut + 1e-9, np.exp(-np.minimum(d, 1e6) ** 2 / (2.0 * sigma_m**2)), 0.0)

    return np.maximum(kernel(end, 3.0 * sigma_m), kernel(along, conflict_m)).sum(0)
