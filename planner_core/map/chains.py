"""Lane chains: consecutive lanes as one polyline (`Chain`), windows sampled along several chains at
once, and the footprints of boxes in a chain's frame (arc length and lateral extents)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner_core.world.geometry import wrap_angle

CHAIN_SPACING_M = 0.5


@dataclass(frozen=True)
class Chain:
    """Consecutive lanes as one polyline: points (P, 2) about CHAIN_SPACING_M apart, arc
    length s (P,), heading (P,), |curvature| (P,), heading unwrapped (P,); lane `lane_ids[i]` spans
    [lane_start_s[i], lane_start_s[i + 1])."""

    lane_ids: tuple[int, ...]
    lane_start_s: np.ndarray
    points: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    heading_unwrapped: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def lane_end_s(self, lane_id: int) -> float:
        i = self.lane_ids.index(lane_id)
        return float(self.lane_start_s[i + 1]) if i + 1 < len(self.lane_ids) else self.length

    def offset_of(self, lane_id: int) -> float:
        return float(self.lane_start_s[self.lane_ids.index(lane_id)])

    def index(self, s) -> np.ndarray | int:
        """Index of the segment holding arc length s (scalar or array), clamped to the chain."""
        if np.ndim(s) == 0:
            return min(max(int(self.s.searchsorted(s, side="right")) - 1, 0), len(self.s) - 2)
        return np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)

    def heading_at(self, s):
        """The chain's heading at arc lengths s, interpolated between points (wrapped)."""
        return wrap_angle(np.interp(s, self.s, self.heading_unwrapped))

    def pose(self, s, d) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 2) at arc lengths s (N,) and lateral offsets d (N,), and the chain's
        heading there (N,). Beyond the ends the end segments are extended."""
        s = np.asarray(s, dtype=np.float64)
        k = self.index(s)
        seg = self.points[k + 1] - self.points[k]
        seg_len = np.maximum(self.s[k + 1] - self.s[k], 1e-9)
        t = (s - self.s[k]) / seg_len
        heading = self.heading_at(s)
        normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
        base = self.points[k] + t[..., None] * seg
        return base + np.asarray(d, dtype=np.float64)[..., None] * normal, heading

    def pose_at(self, s: float, d: float) -> tuple[float, float, float]:
        """Scalar `pose`: x, y and the chain's heading at arc length s, offset d."""
        k = min(max(int(self.s.searchsorted(s, side="right")) - 1, 0), len(self.s) - 2)
        x0, y0 = float(self.points[k, 0]), float(self.points[k, 1])
        dx, dy = float(self.points[k + 1, 0]) - x0, float(self.points[k + 1, 1]) - y0
        seg = max(float(self.s[k + 1] - self.s[k]), 1e-9)
        t = (s - float(self.s[k])) / seg
        h0 = float(self.heading[k])
        heading = h0 + min(max(t, 0.0), 1.0) * math.remainder(float(self.heading[k + 1]) - h0, 2.0 * math.pi)
        return x0 + t * dx - d * math.sin(heading), y0 + t * dy + d * math.cos(heading), heading

    def project(self, points: np.ndarray, s_lo: float = -np.inf, s_hi: float = np.inf):
        """Arc length s, signed lateral offset d (left positive) of points (N, 2) and whether
        each projects inside the searched stretch [s_lo, s_hi] (N,) bool."""
        lo = int(self.index(max(s_lo, 0.0)))
        hi = int(self.index(min(s_hi, self.length))) + 2
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        # coarse search over every STRIDE-th point, then the neighbourhood of the best one
        coarse = np.arange(lo, hi, _STRIDE)
        diff = points[:, None, :] - self.points[coarse][None]
        best = coarse[(diff * diff).sum(-1).argmin(-1)]
        fine = np.clip(best[:, None] + np.arange(-_STRIDE, _STRIDE + 1), lo, hi - 1)  # (N, 2 * STRIDE + 1)
        diff = points[:, None, :] - self.points[fine]
        k = fine[np.arange(len(points)), (diff * diff).sum(-1).argmin(-1)]
        rel = points - self.points[k]
        h = self.heading[k]
        c, sn = np.cos(h), np.sin(h)
        along = rel[:, 0] * c + rel[:, 1] * sn
        d = -rel[:, 0] * sn + rel[:, 1] * c
        s = self.s[k] + along
        inside = ~(((k == lo) & (along < -0.5) & (lo > 0)) | ((k == hi - 1) & (along > 0.5) & (k < len(self.s) - 1)))
        return s, d, inside


_STRIDE = 8


@dataclass(frozen=True)
class Window:
    """Stretches of V chains sampled every WINDOW_SPACING_M: points (V, K, 2), heading (V, K),
    arc length s (V, K), |curvature| (V, K), valid (V, K) bool (False past a chain's end)."""

    points: np.ndarray
    heading: np.ndarray
    s: np.ndarray
    curvature: np.ndarray
    valid: np.ndarray


WINDOW_STRIDE = 4  # chain points per window sample: 2 m


def chain_windows(chains: list[Chain], s_from: np.ndarray, num_samples: int) -> Window:
    """Windows of `num_samples` samples starting at arc lengths s_from (V,) on each chain."""
    v = len(chains)
    pts = np.zeros((v, num_samples, 2))
    heading = np.zeros((v, num_samples))
    s = np.zeros((v, num_samples))
    curv = np.zeros((v, num_samples))
    valid = np.zeros((v, num_samples), bool)
    steps = np.arange(num_samples) * WINDOW_STRIDE
    for i, chain in enumerate(chains):
        idx = int(chain.index(max(float(s_from[i]), 0.0))) + steps
        ok = idx < len(chain.s)
        idx = np.minimum(idx, len(chain.s) - 1)
        pts[i], heading[i], s[i], curv[i], valid[i] = chain.points[idx], chain.heading[idx], chain.s[idx], \
            chain.curvature[idx], ok
    return Window(pts, heading, s, curv, valid)


@dataclass(frozen=True)
class Footprints:
    """Boxes in chain frames: s and d extents (V, M), speed along the chain (V, M), and whether
    the box lies inside the window, near the chain (V, M) bool. V = 1 drops to (M,)."""

    s_min: np.ndarray
    s_max: np.ndarray
    d_min: np.ndarray
    d_max: np.ndarray
    speed_along: np.ndarray
    near: np.ndarray

    def row(self, i: int) -> "Footprints":
        return Footprints(self.s_min[i], self.s_max[i], self.d_min[i], self.d_max[i], self.speed_along[i], self.near[i])


def footprints(window: Window, corners: np.ndarray, velocity: np.ndarray, max_lateral_m: float = 8.0) -> Footprints:
    """Project boxes, corners (M, 4, 2) and velocities (M, 2), onto V windows at once. Only
    (window, box) pairs within reach of each other are projected; the others are not near."""
    v, k_num = window.valid.shape
    m = corners.shape[0]
    s_min, s_max = np.full((v, m), np.inf), np.full((v, m), -np.inf)
    d_min, d_max = np.full((v, m), np.inf), np.full((v, m), -np.inf)
    speed_along, near = np.zeros((v, m)), np.zeros((v, m), bool)
    if m == 0 or v == 0:
        return Footprints(s_min, s_max, d_min, d_max, speed_along, near)
    mid = window.points[:, k_num // 2]  # (V, 2)
    off = window.points - mid[:, None]
    radius2 = np.where(window.valid, off[..., 0] ** 2 + off[..., 1] ** 2, 0.0).max(1)
    centres = corners.mean(1)
    off = centres[None] - mid[:, None]  # (V, M, 2)
    reach = np.sqrt(radius2) + max_lateral_m + 6.0
    pv, pm = np.nonzero(off[..., 0] ** 2 + off[..., 1] ** 2 < (reach ** 2)[:, None])
    if len(pv) == 0:
        return Footprints(s_min, s_max, d_min, d_max, speed_along, near)
    # the sample nearest each box centre, then for each corner the sample its offset along the
    # centre's tangent points to
    diff = centres[pm][:, None, :] - window.points[pv]  # (P, K, 2)
    d2 = np.where(window.valid[pv], diff[..., 0] ** 2 + diff[..., 1] ** 2, np.inf)
    k_centre = d2.argmin(-1)  # (P,)
    last = window.valid[pv].sum(1) - 1  # (P,)
    spacing = WINDOW_STRIDE * CHAIN_SPACING_M
    rel = corners[pm] - window.points[pv, k_centre][:, None, :]  # (P, 4, 2)
    h = window.heading[pv, k_centre][:, None]
    along = rel[..., 0] * np.cos(h) + rel[..., 1] * np.sin(h)
    k = np.clip(k_centre[:, None] + np.rint(along / spacing).astype(np.int64), 0, last[:, None])  # (P, 4)
    rel = corners[pm] - window.points[pv[:, None], k]
    h = window.heading[pv[:, None], k]
    c, sn = np.cos(h), np.sin(h)
    along = rel[..., 0] * c + rel[..., 1] * sn
    lat = -rel[..., 0] * sn + rel[..., 1] * c
    s = window.s[pv[:, None], k] + along
    inside = ~(((k == 0) & (along < -1.5)) | ((k == last[:, None]) & (along > 1.5)))
    absd = np.abs(lat)
    s_min[pv, pm], s_max[pv, pm] = s.min(-1), s.max(-1)
    d_min[pv, pm], d_max[pv, pm] = lat.min(-1), lat.max(-1)
    hc = window.heading[pv, k_centre]
    speed_along[pv, pm] = velocity[pm, 0] * np.cos(hc) + velocity[pm, 1] * np.sin(hc)
    near[pv, pm] = inside.all(-1) & (absd.min(-1) < max_lateral_m) & (absd.max(-1) < 2.0 * max_lateral_m)
    return Footprints(s_min, s_max, d_min, d_max, speed_along, near)


def footprints_on_chain(chain: Chain, corners: np.ndarray, velocity: np.ndarray, s_lo: float, s_hi: float,
                        max_lateral_m: float = 8.0) -> Footprints:
    """Footprints (M,) of boxes on one chain between arc lengths s_lo and s_hi."""
    num = int(np.ceil((s_hi - max(s_lo, 0.0)) / (WINDOW_STRIDE * CHAIN_SPACING_M))) + 1
    window = chain_windows([chain], np.array([s_lo]), max(num, 2))
    return footprints(window, corners, velocity, max_lateral_m).row(0)
