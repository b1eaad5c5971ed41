"""The expert driver: a rule-based planner over the generic data model (MapData, Route, agent
boxes and velocities, light states), so that it drives the ego while procedural scenes are
generated and later in closed-loop replay of any log with a map.

It reads the world through a `WorldView` (everything at the current step) and plans 2 s ahead:
- lateral: a reference lane chain (the current lane, or a neighbour it changes into) and a
  target offset from its centre (0, or a nudge around a parked car), tracked by a saturated
  second-order controller in arc length, so that lane changes take about 3-4 s;
- longitudinal: IDM against the nearest obstacle in its corridor (vehicles, pedestrians, red or
  stoppable-yellow stop lines, the end of a lane it must leave), under curvature and nudge
  speed caps.
It keeps no decision state: the current lane, a lane change in progress, a nudge under way are
all derived from the pose, so replanning from any pose gives the same behaviour.

The lane geometry it needs (`LaneNetwork`, `Chain`, `footprints_on_chain`), IDM and the lateral
controller are shared with the procedural traffic (planner_core/sources/synthetic/traffic.py).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from planner_core.world.geometry import box_corners, polyline_arclength, resample_polyline, wrap_angle
from planner_core.world.scene import AgentKind, LightState, MapData, Route, StopLine, Tracks

CHAIN_SPACING_M = 0.5


class ExpertError(ValueError):
    """The expert cannot drive in this world (no map, no route, ego off every lane)."""


# --------------------------------------------------------------------------------------------
# Car following and lateral control
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Lane geometry
# --------------------------------------------------------------------------------------------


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


@dataclass(frozen=True)
class LaneGeometry:
    id: int
    points: np.ndarray  # (P, 2) resampled centreline
    heading: np.ndarray  # (P,)
    length: float
    width: float  # median lane width, m


class LaneNetwork:
    """Lane geometry and topology of a map, with chains of lanes built once and cached."""

    def __init__(self, map_data: MapData) -> None:
        if not map_data.lanes:
            raise ExpertError("the map has no lanes")
        self.map = map_data
        self.lanes: dict[int, LaneGeometry] = {}
        self.predecessors: dict[int, list[int]] = {lane.id: [] for lane in map_data.lanes}
        self.raw = map_data.lanes_by_id
        for lane in map_data.lanes:
            pts = resample_polyline(lane.centreline, CHAIN_SPACING_M)
            heading = _headings(pts)
            width = _lane_width(lane.left_boundary, lane.right_boundary)
            self.lanes[lane.id] = LaneGeometry(lane.id, pts, heading, float(polyline_arclength(pts)[-1]), width)
            for succ in lane.successors:
                self.predecessors[succ].append(lane.id)
        self.stop_lines: dict[int, StopLine] = {sl.lane_id: sl for sl in map_data.stop_lines}
        self._chains: dict[tuple[int, ...], Chain] = {}
        self._stop_s: dict[int, float] = {}  # where along its lane each stop line is
        self._stops: dict[tuple[int, ...], tuple[tuple[float, int], ...]] = {}
        for sl in map_data.stop_lines:
            s_stop, _, _ = self.chain((sl.lane_id,)).project(sl.points.mean(0)[None])
            self._stop_s[sl.lane_id] = float(np.clip(s_stop[0], 0.0, self.lanes[sl.lane_id].length))
        ids = list(self.lanes)
        self._all_points = np.concatenate([self.lanes[i].points for i in ids])
        self._all_heading = np.concatenate([self.lanes[i].heading for i in ids])
        self._all_lane = np.concatenate([np.full(len(self.lanes[i].points), i) for i in ids])

    def locate(self, x: float, y: float, yaw: float, prefer: frozenset[int] = frozenset(),
               max_distance_m: float = 6.0) -> int | None:
        """The lane a pose drives in: nearest centreline point, penalising heading mismatch,
        with a bonus for `prefer` lanes (the route). None if no lane is near."""
        d2 = (self._all_points[:, 0] - x) ** 2 + (self._all_points[:, 1] - y) ** 2
        near = np.flatnonzero(d2 < max_distance_m ** 2)
        if len(near) == 0:
            return None
        dh = np.abs(wrap_angle(yaw - self._all_heading[near]))
        cost = np.sqrt(d2[near]) + 4.0 * dh + np.where(dh > 1.2, 100.0, 0.0)
        if prefer:
            cost = cost - 0.75 * np.isin(self._all_lane[near], list(prefer))
        best = int(np.argmin(cost))
        return None if cost[best] > 50.0 else int(self._all_lane[near[best]])

    def chain(self, lane_ids: tuple[int, ...]) -> Chain:
        """The chain of consecutive lanes `lane_ids` (each a successor of the one before)."""
        cached = self._chains.get(lane_ids)
        if cached is not None:
            return cached
        pieces, starts, total = [], [], 0.0
        for i, lane_id in enumerate(lane_ids):
            pts = self.lanes[lane_id].points
            starts.append(total)
            pieces.append(pts if i == 0 else pts[1:])
            total += self.lanes[lane_id].length
        points = np.concatenate(pieces)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=-1) > 1e-6])
        points = points[keep]
        s = polyline_arclength(points)
        heading = _headings(points)
        ds = np.maximum(np.gradient(s), 1e-6)
        curvature = np.abs(np.gradient(np.unwrap(heading)) / ds)
        curvature = np.convolve(curvature, np.ones(5) / 5, mode="same")  # sample noise of the polyline
        chain = Chain(tuple(lane_ids), np.array(starts), points, s, heading, curvature, np.unwrap(heading))
        self._chains[lane_ids] = chain
        return chain

    def continuation(self, lane_id: int, route: tuple[int, ...], ahead_m: float) -> tuple[int, ...]:
        """`lane_id` and the lanes after it for at least `ahead_m` beyond its end, one lane
        before it if any: at forks prefer route lanes, then the straightest successor."""
        route_set = set(route)
        before = self._pick(self.predecessors[lane_id], route_set, None)
        ids = ([before] if before is not None else []) + [lane_id]
        total = 0.0
        current = lane_id
        while total < ahead_m:
            nxt = self._pick(list(self.raw[current].successors), route_set, current)
            if nxt is None or nxt in ids:
                break
            ids.append(nxt)
            total += self.lanes[nxt].length
            current = nxt
        return tuple(ids)

    def _pick(self, candidates: list[int], route_set: set[int], after: int | None) -> int | None:
        if not candidates:
            return None
        on_route = [c for c in candidates if c in route_set]
        if on_route:
            return on_route[0]
        if after is None or len(candidates) == 1:
            return candidates[0]
        h_end = self.lanes[after].heading[-1]
        return min(candidates, key=lambda c: abs(float(wrap_angle(self.lanes[c].heading[-1] - h_end))))

    def stops_on(self, chain: Chain) -> tuple[tuple[float, int], ...]:
        """(arc length, light id) of the signalised stop lines at the ends of a chain's lanes."""
        cached = self._stops.get(chain.lane_ids)
        if cached is None:
            cached = tuple((chain.offset_of(lane_id) + self._stop_s[lane_id], self.stop_lines[lane_id].light_id)
                           for lane_id in chain.lane_ids
                           if lane_id in self.stop_lines and self.stop_lines[lane_id].light_id is not None)
            self._stops[chain.lane_ids] = cached
        return cached

    def neighbours(self, lane_id: int) -> tuple[int | None, int | None]:
        lane = self.raw[lane_id]
        return lane.left_neighbour, lane.right_neighbour


def _headings(points: np.ndarray) -> np.ndarray:
    d = np.gradient(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def _lane_width(left: np.ndarray, right: np.ndarray) -> float:
    """Median distance from points along the left boundary to the right boundary."""
    l = resample_polyline(left, max(polyline_arclength(left)[-1] / 12.0, 0.1))
    r = resample_polyline(right, max(polyline_arclength(right)[-1] / 60.0, 0.1))
    d2 = ((l[:, None, :] - r[None]) ** 2).sum(-1)
    return float(np.median(np.sqrt(d2.min(1))))


# --------------------------------------------------------------------------------------------
# What the expert sees
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentsNow:
    """Other road users at the current step, valid ones only: arrays (M,) in world metres;
    kind (M,) int8 AgentKind."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray
    kind: np.ndarray

    def __post_init__(self) -> None:
        m = self.x.shape
        for name in ("y", "yaw", "vx", "vy", "length", "width", "kind"):
            if getattr(self, name).shape != m:
                raise ValueError(f"agents {name} must be shaped {m}, got {getattr(self, name).shape}")

    @property
    def count(self) -> int:
        return int(self.x.shape[0])

    @property
    def corners(self) -> np.ndarray:
        """Obstacle corners (M, 4, 2), see obstacle_corners."""
        return obstacle_corners(self.x, self.y, self.yaw, self.vx, self.vy, self.length, self.width, self.kind)

    @property
    def velocity(self) -> np.ndarray:
        return np.stack([self.vx, self.vy], -1)

    @classmethod
    def from_rows(cls, x, y, yaw, vx, vy, length, width, valid, kind) -> "AgentsNow":
        """The valid entries of one step's rows (N,) each."""
        m = np.asarray(valid, dtype=bool)
        fields = (np.asarray(a, dtype=np.float64)[m] for a in (x, y, yaw, vx, vy, length, width))
        return cls(*fields, kind=np.asarray(kind, dtype=np.int8)[m])

    @classmethod
    def none(cls) -> "AgentsNow":
        e = np.zeros(0)
        return cls(e, e, e, e, e, e, e, np.zeros(0, np.int8))


def agents_at(tracks: Tracks, t: int) -> AgentsNow:
    """The agents valid at step t of a scene's tracks."""
    return AgentsNow.from_rows(*(getattr(tracks, name)[t] for name in Tracks.FLOAT_FIELDS), tracks.valid[t],
                               tracks.kind)


@dataclass(frozen=True)
class WorldView:
    """Everything the expert reads at one step. `light_states` (n_lights,) int8 LightState."""

    network: LaneNetwork
    route: Route
    ego_pose: tuple[float, float, float]
    ego_speed: float
    ego_length: float
    ego_width: float
    agents: AgentsNow
    light_states: np.ndarray
    desired_speed_mps: float


class Manoeuvre(enum.Enum):
    """What the expert is doing, for logs and tests."""

    KEEP = "keep"  # follow the lane centre
    NUDGE = "nudge"  # pass a parked car within the lane
    LANE_CHANGE = "lane_change"  # move into a neighbour lane its route goes on in
    WAIT_FOR_GAP = "wait_for_gap"  # its route needs a neighbour lane, not safe yet
    OVERTAKE = "overtake"  # pass a very slow leader in a neighbour lane


@dataclass(frozen=True)
class ExpertPlan:
    """Poses (20, 3) world (x, y, yaw) at t + 0.1 s ... t + 2 s, speeds (20,), and what the
    expert decided (for logs and tests)."""

    poses: np.ndarray
    speeds: np.ndarray
    lane_id: int
    target_lane_id: int
    manoeuvre: Manoeuvre
    lateral_target_m: float


# --------------------------------------------------------------------------------------------
# The expert
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExpertConfig:
    """How the expert drives: comfort limits, margins, nudge and overtake rules."""

    idm: IdmParams = field(default_factory=IdmParams)
    lateral: LateralParams = field(default_factory=LateralParams)
    horizon_steps: int = 20
    dt: float = 0.1
    max_accel_mps2: float = 2.0
    max_decel_mps2: float = 6.0
    comfort_stop_decel_mps2: float = 3.0  # stop for yellow when this suffices
    max_lateral_accel_curve_mps2: float = 2.0
    corridor_margin_m: float = 0.35  # lateral slack beyond the ego's half width for leaders
    pedestrian_margin_m: float = 1.0
    nudge_clearance_m: float = 0.5  # aimed; the requirement is >= 0.4 m
    nudge_over_line_m: float = 0.5  # how far a nudge may cross a lane line into a drivable neighbour
    nudge_speed_mps: float = 5.0
    slow_leader_ratio: float = 0.5  # overtake leaders slower than this fraction of the desired speed
    overtake_lookahead_m: float = 45.0
    lookahead_m: float = 90.0

    def __post_init__(self) -> None:
        if self.horizon_steps < 1 or self.dt <= 0:
            raise ValueError(f"expert horizon must be >= 1 step of positive dt, got {self.horizon_steps} x {self.dt}")
        if not 0 < self.slow_leader_ratio < 1:
            raise ValueError(f"slow_leader_ratio must be in (0, 1), got {self.slow_leader_ratio}")


@dataclass(frozen=True)
class _Frame:
    """The ego seen from one lane's chain: arc length, offset, d(offset)/ds, and the agents."""

    chain: Chain
    s: float
    d: float
    slope: float
    fp: Footprints


@dataclass(frozen=True)
class _Obstacle:
    gap_m: float  # from the ego's front bumper along the chain
    speed_mps: float
    min_gap_m: float
    brake_to_stop: bool = False  # a stop line: also brake at the constant deceleration it needs


class Expert:
    """Plans 2 s for the ego from a WorldView. Stateless: `reset` exists for symmetry."""

    def __init__(self, config: ExpertConfig = ExpertConfig()) -> None:
        self.config = config

    def reset(self) -> None:
        pass

    # ---------------------------------------------------------------- top level
    def plan(self, view: WorldView) -> ExpertPlan:
        net = view.network
        x, y, yaw = view.ego_pose
        route = tuple(view.route.lane_ids)
        lane = net.locate(x, y, yaw, frozenset(route))
        if lane is None:
            raise ExpertError(f"the ego at ({x:.1f}, {y:.1f}) is not near any lane of the map")
        corners = view.agents.corners
        velocity = view.agents.velocity
        here = self._frame(view, lane, route, corners, velocity)
        target, manoeuvre = self._choose_lane(view, lane, route, here, corners, velocity)
        frame = here if target == lane else self._frame(view, target, route, corners, velocity)
        chain, s0 = frame.chain, frame.s

        d_target, caps, nudge_blocked = self._lateral_target(view, chain, s0, frame.fp, target)
        if np.any(d_target != 0.0) and manoeuvre == Manoeuvre.KEEP:
            manoeuvre = Manoeuvre.NUDGE
        grid_ds, d_plan, slope_plan = self._lateral_plan(view, s0, frame.d, frame.slope, d_target)
        obstacles = self._obstacles(view, chain, s0, frame.fp, grid_ds, d_plan, nudge_blocked)
        speeds, travelled = self._speed_plan(view, chain, s0, obstacles, caps)
        d_k = np.interp(travelled, grid_ds, d_plan)
        slope_k = np.interp(travelled, grid_ds, slope_plan)
        xy, heading = chain.pose(s0 + travelled, d_k)
        yaw_k = wrap_angle(heading + np.arctan(slope_k))
        poses = np.concatenate([xy, yaw_k[:, None]], -1)
        return ExpertPlan(poses, speeds, lane, target, manoeuvre, float(d_target[0]))

    def _frame(self, view: WorldView, lane: int, route: tuple[int, ...], corners, velocity) -> "_Frame":
        cfg = self.config
        net = view.network
        chain = net.chain(net.continuation(lane, route, cfg.lookahead_m + 60.0))
        x, y, yaw = view.ego_pose
        s, d, _ = chain.project(np.array([[x, y]]))
        s0 = float(s[0])
        slope = math.tan(float(np.clip(wrap_angle(yaw - chain.heading_at(s0)), -1.2, 1.2)))
        fp = footprints_on_chain(chain, corners, velocity, s0 - 60.0, s0 + cfg.lookahead_m)
        return _Frame(chain, s0, float(d[0]), slope, fp)

    # ---------------------------------------------------------------- lane choice
    def _choose_lane(self, view: WorldView, lane: int, route: tuple[int, ...], here: "_Frame", corners,
                     velocity) -> tuple[int, Manoeuvre]:
        net = view.network
        left, right = net.neighbours(lane)
        route_set = set(route)
        mandatory = None
        if lane in route_set:
            i = route.index(lane)
            if i + 1 < len(route) and route[i + 1] in (left, right):
                mandatory = route[i + 1]
        else:
            for n in (left, right):
                if n is not None and n in route_set:
                    mandatory = n
                    break
        lane_end = here.chain.lane_end_s(lane)
        if mandatory is None and not net.raw[lane].successors and lane_end - here.s < 120.0:
            for n in (left, right):  # the lane ends: merge into a neighbour that goes on
                if n is not None and net.raw[n].successors:
                    mandatory = n
                    break
        if mandatory is not None and lane not in route_set and lane_end - here.s > 60.0:
            # back to the route after overtaking, unless that puts us behind the slow leader again
            back = self._frame(view, mandatory, route, corners, velocity)
            if self._wants_overtake(view, mandatory, back):
                return lane, Manoeuvre.OVERTAKE
        if mandatory is not None:
            if self._gap_acceptable(view, mandatory, route, corners, velocity):
                return mandatory, Manoeuvre.LANE_CHANGE
            return lane, Manoeuvre.WAIT_FOR_GAP
        if lane in route_set and self._wants_overtake(view, lane, here):
            for n in (left, right):
                if n is not None and self._gap_acceptable(view, n, route, corners, velocity):
                    return n, Manoeuvre.OVERTAKE
        return lane, Manoeuvre.KEEP

    def _wants_overtake(self, view: WorldView, lane: int, here: "_Frame") -> bool:
        """A very slow leader close ahead in the ego's lane that cannot be nudged around, away
        from junctions (a car queued at a light is no slow leader)."""
        cfg = self.config
        fp = here.fp
        if self._junction_ahead(view, here.chain, here.s, cfg.overtake_lookahead_m + 60.0):
            return False
        half = view.ego_width / 2.0 + cfg.corridor_margin_m
        front = here.s + view.ego_length / 2.0
        ahead = fp.near & (fp.d_min < half) & (fp.d_max > -half) & (fp.s_min > front) \
            & (fp.s_min < front + cfg.overtake_lookahead_m) & (view.agents.kind == AgentKind.VEHICLE)
        if not ahead.any():
            return False
        i = int(np.flatnonzero(ahead)[np.argmin(fp.s_min[ahead])])
        if fp.speed_along[i] >= cfg.slow_leader_ratio * view.desired_speed_mps:
            return False
        if fp.speed_along[i] > 0.5:
            return True
        # a parked car we can nudge past needs no lane change
        return self._nudge_offset(view, view.network.lanes[lane].width, fp.d_min[i], fp.d_max[i], lane) is None

    def _junction_ahead(self, view: WorldView, chain: Chain, s0: float, within_m: float) -> bool:
        """Whether a junction lane or a stop line lies on the chain within `within_m` ahead."""
        net = view.network
        for lane_id, start in zip(chain.lane_ids, chain.lane_start_s):
            if start > s0 + within_m:
                break
            if chain.lane_end_s(lane_id) < s0:
                continue
            if net.raw[lane_id].is_intersection or lane_id in net.stop_lines:
                return True
        return False

    def _gap_acceptable(self, view: WorldView, target: int, route: tuple[int, ...], corners, velocity) -> bool:
        """Whether the ego may move into `target`: nothing alongside, a safe gap to the vehicle
        ahead there, and the one behind need not brake hard."""
        cfg = self.config
        net = view.network
        chain = net.chain(net.continuation(target, route, 80.0))
        s0, _, _ = chain.project(np.array(view.ego_pose[:2])[None])
        s0 = float(s0[0])
        fp = footprints_on_chain(chain, corners, velocity, s0 - 60.0, s0 + 80.0)
        half_lane = net.lanes[target].width / 2.0
        in_lane = fp.near & (fp.d_min < half_lane - 0.2) & (fp.d_max > -half_lane + 0.2)
        if not in_lane.any():
            return True
        v = view.ego_speed
        half_len = view.ego_length / 2.0
        p = cfg.idm
        for i in np.flatnonzero(in_lane):
            if fp.s_min[i] > s0 + half_len:  # ahead
                gap = fp.s_min[i] - (s0 + half_len)
                lead_v = max(fp.speed_along[i], 0.0)
                if gap < 3.0 + 0.3 * v:
                    return False
                if idm_accel(v, view.desired_speed_mps, gap, lead_v, p) < -2.0:
                    return False
            elif fp.s_max[i] < s0 - half_len:  # behind
                gap = (s0 - half_len) - fp.s_max[i]
                fol_v = max(fp.speed_along[i], 0.0)
                if gap < 3.0 + 0.5 * fol_v:
                    return False
                if float(idm_accel(fol_v, fol_v + 1.0, gap, v, p)) < -2.0:
                    return False
            else:
                return False  # alongside
        return True

    # ---------------------------------------------------------------- lateral
    def _nudge_offset(self, view: WorldView, lane_width: float, d_min: float, d_max: float, lane: int) -> float | None:
        """Offset from the lane centre that passes a box spanning [d_min, d_max] with the
        clearance, or None if it cannot be done within the lane (plus a little over a line
        into a drivable neighbour)."""
        cfg = self.config
        half_w = view.ego_width / 2.0
        left, right = view.network.neighbours(lane)
        centre = 0.5 * (d_min + d_max)
        if centre < 0:  # obstacle on the right: pass on its left
            offset = d_max + cfg.nudge_clearance_m + half_w
            room = lane_width / 2.0 - half_w + (cfg.nudge_over_line_m if left is not None else 0.2)
        else:
            offset = d_min - cfg.nudge_clearance_m - half_w
            room = lane_width / 2.0 - half_w + (cfg.nudge_over_line_m if right is not None else 0.2)
        if abs(offset) > room:
            return None
        return max(offset, 0.0) if centre < 0 else min(offset, 0.0)

    def _lateral_target(self, view: WorldView, chain: Chain, s0: float, fp: Footprints, lane: int):
        """Target offset d over a grid ahead (see _grid), speed caps [(s_from, s_to, v)], and
        the agents that block the lane (cannot be nudged)."""
        cfg = self.config
        grid = self._grid(view)
        s_grid = s0 + grid
        target = np.zeros_like(grid)
        caps: list[tuple[float, float, float]] = []
        blocked = np.zeros(view.agents.count, bool)
        half_w = view.ego_width / 2.0
        width = view.network.lanes[lane].width
        ramp = max(10.0, 1.8 * view.ego_speed)
        static = fp.near & (np.hypot(view.agents.vx, view.agents.vy) < 0.3) & (view.agents.kind != AgentKind.PEDESTRIAN)
        relevant = static & (fp.s_max > s0 - view.ego_length / 2.0 - ramp) & (fp.s_min < s0 + cfg.lookahead_m) \
            & (fp.d_min < half_w + cfg.nudge_clearance_m) & (fp.d_max > -half_w - cfg.nudge_clearance_m)
        for i in np.flatnonzero(relevant):
            offset = self._nudge_offset(view, width, fp.d_min[i], fp.d_max[i], lane)
            if offset is None:
                blocked[i] = True
                continue
            a, b = fp.s_min[i] - view.ego_length / 2.0 - 2.0, fp.s_max[i] + view.ego_length / 2.0 + 1.0
            weight = smoothstep((s_grid - (a - ramp)) / ramp) * (1.0 - smoothstep((s_grid - b) / ramp))
            target = np.where(np.abs(offset * weight) > np.abs(target), offset * weight, target)
            caps.append((a - 1.0, b, cfg.nudge_speed_mps))
        return target, caps, blocked

    def _grid(self, view: WorldView) -> np.ndarray:
        """Distances ahead (G,) at which the lateral plan is sampled."""
        near = view.ego_speed * self.config.horizon_steps * self.config.dt * 1.2 + 5.0  # where the plan's poses lie
        reach = max(near + 3.0, self.config.lookahead_m)
        return np.concatenate([np.arange(0.0, near, 2.0), np.arange(near, reach + 4.0, 4.0)])

    def _lateral_plan(self, view: WorldView, s0: float, d0: float, slope0: float, d_target: np.ndarray):
        """Lateral offset (G,) and its slope (G,) over the grid: the target plus a tracking
        error that decays from the current one."""
        grid = self._grid(view)
        target_slope = np.gradient(d_target, grid)
        error, slope = d0 - d_target[0], slope0 - target_slope[0]
        errors = np.zeros_like(grid)
        slopes = np.zeros_like(grid)
        errors[0], slopes[0] = error, slope
        v = view.ego_speed
        lat = self.config.lateral
        max_step = max(0.1 * max(max(v, 2.0) * lat.settle_time_s, lat.min_settle_m), 0.5)  # accurate integration
        for g in range(1, len(grid)):
            if abs(error) < 1e-3 and abs(slope) < 1e-4:
                break  # settled: the rest stays zero
            ds = float(grid[g] - grid[g - 1])
            n = max(1, math.ceil(ds / max_step))
            for _ in range(n):
                error, slope = lateral_step(error, slope, v, ds / n, self.config.lateral)
            errors[g], slopes[g] = error, slope
        return grid, d_target + errors, target_slope + slopes

    # ---------------------------------------------------------------- longitudinal
    def _obstacles(self, view: WorldView, chain: Chain, s0: float, fp: Footprints,
                   grid: np.ndarray, d_plan: np.ndarray, blocked: np.ndarray) -> list[_Obstacle]:
        cfg = self.config
        agents = view.agents
        front = s0 + view.ego_length / 2.0
        half = view.ego_width / 2.0
        obstacles: list[_Obstacle] = []
        # where the ego will be laterally when its front reaches the box, and when it passes it
        d_in = np.interp(np.clip(fp.s_min - front, 0.0, None), grid, d_plan) if agents.count else np.zeros(0)
        d_out = np.interp(np.clip(fp.s_max - s0 + view.ego_length / 2.0, 0.0, None), grid, d_plan) \
            if agents.count else np.zeros(0)
        is_ped = agents.kind == AgentKind.PEDESTRIAN
        margin = np.where(is_ped, cfg.pedestrian_margin_m, cfg.corridor_margin_m)
        lo = np.minimum(d_in, d_out) - half - margin
        hi = np.maximum(d_in, d_out) + half + margin
        hit = fp.near & (fp.d_max > lo) & (fp.d_min < hi) & (fp.s_max > front - 0.5)
        hit |= blocked & fp.near
        for i in np.flatnonzero(hit):
            gap = fp.s_min[i] - front
            if is_ped[i]:
                obstacles.append(_Obstacle(gap, 0.0, 2.0))
            else:
                obstacles.append(_Obstacle(gap, max(float(fp.speed_along[i]), 0.0), cfg.idm.min_gap_m))
        obstacles += self._stop_lines(view, chain, front)
        end_lane = chain.lane_ids[-1]
        if not view.network.raw[end_lane].successors and chain.length - front < cfg.lookahead_m:
            obstacles.append(_Obstacle(chain.length - front - 1.0, 0.0, 0.5))  # lane or map ends
        return obstacles

    def _stop_lines(self, view: WorldView, chain: Chain, front: float) -> list[_Obstacle]:
        out = []
        for stop_s, light_id in view.network.stops_on(chain):
            gap = stop_s - front
            if gap > self.config.lookahead_m or light_id >= len(view.light_states):
                continue
            if must_stop(int(view.light_states[light_id]), view.ego_speed, gap, self.config.comfort_stop_decel_mps2):
                out.append(_Obstacle(gap - STOP_SHORT_M, 0.0, 0.5, brake_to_stop=True))
        return out

    def _speed_plan(self, view: WorldView, chain: Chain, s0: float, obstacles: list[_Obstacle],
                    caps: list[tuple[float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
        """Speeds (K,) and distances travelled (K,) at the K plan steps."""
        cfg = self.config
        p = cfg.idm
        # speed limit along the way: curvature and nudge caps, approached with gentle braking
        s_ahead = np.arange(0.0, cfg.lookahead_m, 1.0)
        curv = np.interp(s0 + s_ahead, chain.s, chain.curvature)
        v_cap = np.sqrt(cfg.max_lateral_accel_curve_mps2 / np.maximum(curv, 1e-4))
        for a, b, vmax in caps:
            v_cap = np.where((s0 + s_ahead >= a) & (s0 + s_ahead <= b), np.minimum(v_cap, vmax), v_cap)
        rel = s_ahead[None, :] - s_ahead[:, None]  # (from, to)
        reach = np.where(rel >= -1.0, np.sqrt(v_cap[None] ** 2 + 3.0 * np.maximum(rel, 0.0)), np.inf)
        v0_at = np.minimum(reach.min(1), view.desired_speed_mps).tolist()  # desired speed a metre on, at each metre
        sqrt_ab = 2.0 * math.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2)
        v = view.ego_speed
        speeds = np.empty(cfg.horizon_steps)
        travelled = np.empty(cfg.horizon_steps)
        dist = 0.0
        for k in range(cfg.horizon_steps):
            v0 = max(v0_at[min(int(dist), len(v0_at) - 1)], 0.1)
            accel = p.max_accel_mps2 * (1.0 - (v / v0) ** p.exponent) if v <= v0 else max(v0 - v, -3.0)
            brake = 0.0
            for o in obstacles:
                gap = max(o.gap_m + o.speed_mps * k * cfg.dt - dist, 0.1)
                s_star = o.min_gap_m + max(0.0, v * p.time_headway_s + v * (v - o.speed_mps) / sqrt_ab)
                brake = max(brake, p.max_accel_mps2 * (s_star / gap) ** 2)
                if o.brake_to_stop:
                    need = v * v / (2.0 * max(o.gap_m - dist, 0.05))
                    if need > 1.0:
                        brake = max(brake, accel + 1.1 * need)
            accel = min(max(accel - brake, -cfg.max_decel_mps2), cfg.max_accel_mps2)
            v_next = max(v + accel * cfg.dt, 0.0)
            dist += 0.5 * (v + v_next) * cfg.dt
            v = v_next
            speeds[k], travelled[k] = v, dist
        return speeds, travelled
