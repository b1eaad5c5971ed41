"""The lane network of a map: each lane's resampled centreline, heading and width, its
topology, chains of lanes built once and cached, and two lookups of the lane a point is on:
`LaneNetwork.locate` (the lane a pose drives in, the nearest centreline with a heading penalty and
a bonus for the route: the expert, the verdict, the AV2 route) and `LaneNetwork.lanes_at` (the
lane whose centreline passes within half its width of a point: the targets' followers). Both
read one width per lane, the median distance between its boundaries (`lane_width`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner_core.map.chains import CHAIN_SPACING_M, Chain
from planner_core.world.geometry import polyline_arclength, resample_polyline, wrap_angle
from planner_core.world.scene import MapData, StopLine


class MapError(ValueError):
    """A map the lane network cannot be built from (no lanes)."""


@dataclass(frozen=True)
class LaneGeometry:
    id: int
    points: np.ndarray  # (P, 2) resampled centreline
    heading: np.ndarray  # (P,)
    length: float
    width: float  # median lane width, m


@dataclass(frozen=True)
class LaneSegments:
    """A map's lanes as one table of centreline segments, for "which lane is this point on".

    Segment arrays (S, ...): start points `a` (S, 2), directions `ab` (S, 2), headings (S,), the
    lane (index into `ids`) each belongs to (S,); per lane: half widths (L,). `cells` buckets the
    segments by the square cell of side `cell_m` holding their start, with `cell_m` at least the
    farthest a point on a lane can lie from its segment's start, so a point's segments are in
    the 3 x 3 cells around it. The segments are the map's own centreline vertices (not resampled)."""

    ids: tuple[int, ...]
    a: np.ndarray
    ab: np.ndarray
    heading: np.ndarray
    lane: np.ndarray
    half_widths: np.ndarray
    cell_m: float
    cells: dict[tuple[int, int], np.ndarray]

    @classmethod
    def of(cls, centrelines: dict[int, np.ndarray], half_widths: dict[int, float]) -> LaneSegments:
        ids = tuple(centrelines)
        lines = [centrelines[i] for i in ids]
        half = np.array([half_widths[i] for i in ids])
        a = np.concatenate([c[:-1] for c in lines])
        ab = np.concatenate([np.diff(c, axis=0) for c in lines])
        lane = np.repeat(np.arange(len(lines)), [len(c) - 1 for c in lines]).astype(np.int64)
        cell_m = float(max(half.max() + np.sqrt((ab**2).sum(-1)).max(), 4.0))
        keys = np.floor(a / cell_m).astype(np.int64)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        unique, starts = np.unique(keys[order], axis=0, return_index=True)
        cells = {(int(i), int(j)): seg for (i, j), seg in zip(unique, np.split(order, starts[1:]))}
        return cls(ids, a, ab, np.arctan2(ab[:, 1], ab[:, 0]), lane, half, cell_m, cells)

    def lanes_at(self, points: np.ndarray, yaws: np.ndarray, max_heading_diff_rad: float) -> list[int | None]:
        """See LaneNetwork.lanes_at."""
        points = np.asarray(points, np.float64).reshape(-1, 2)
        cells = {(i + di, j + dj) for i, j in np.floor(points / self.cell_m).astype(np.int64).tolist()
                 for di in (-1, 0, 1) for dj in (-1, 0, 1)}
        near = [self.cells[c] for c in cells if c in self.cells]
        if not near:
            return [None] * len(points)
        seg = np.concatenate(near)  # every segment within reach of some point
        a, ab, lane = self.a[seg], self.ab[seg], self.lane[seg]
        ap = points[:, None] - a[None]  # (P, S, 2)
        along = np.clip((ap * ab).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12), 0.0, 1.0)
        dist2 = ((ap - along[..., None] * ab) ** 2).sum(-1)  # (P, S)
        turn = np.abs(wrap_angle(np.asarray(yaws, np.float64).reshape(-1, 1) - self.heading[seg]))
        dist2 = np.where((turn <= max_heading_diff_rad) & (dist2 <= self.half_widths[lane] ** 2), dist2, np.inf)
        best = dist2.argmin(1)
        found = np.isfinite(dist2[np.arange(len(points)), best])
        return [self.ids[lane[k]] if ok else None for k, ok in zip(best.tolist(), found.tolist())]


class LaneNetwork:
    """Lane geometry and topology of a map, with chains of lanes built once and cached."""

    def __init__(self, map_data: MapData) -> None:
        if not map_data.lanes:
            raise MapError("the map has no lanes")
        self.map = map_data
        self.lanes: dict[int, LaneGeometry] = {}
        self.predecessors: dict[int, list[int]] = {lane.id: [] for lane in map_data.lanes}
        self.raw = map_data.lanes_by_id
        for lane in map_data.lanes:
            pts = resample_polyline(lane.centreline, CHAIN_SPACING_M)
            heading = _headings(pts)
            width = lane_width(lane.left_boundary, lane.right_boundary)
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
        self._segments: LaneSegments | None = None

    def lanes_at(self, points: np.ndarray, yaws: np.ndarray, max_heading_diff_rad: float) -> list[int | None]:
        """For each point (P, 2) with heading yaws (P,): the id of the lane whose centreline
        passes within half the lane's width of it along a segment heading within
        `max_heading_diff_rad` of the point's, the closest such lane if several; else None."""
        if self._segments is None:
            self._segments = LaneSegments.of({i: lane.centreline for i, lane in self.raw.items()},
                                             {i: geometry.width / 2.0 for i, geometry in self.lanes.items()})
        return self._segments.lanes_at(points, yaws, max_heading_diff_rad)

    def own_lane_ids(self, lane_id: int, depth: int) -> set[int]:
        """`lane_id` and its predecessors up to `depth` lanes back."""
        found, frontier = {lane_id}, {lane_id}
        for _ in range(depth):
            frontier = {p for lane in frontier for p in self.predecessors.get(lane, ())} - found
            found |= frontier
        return found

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


def lane_width(left: np.ndarray, right: np.ndarray) -> float:
    """Median distance from points along the left boundary to the right boundary."""
    l = resample_polyline(left, max(polyline_arclength(left)[-1] / 12.0, 0.1))
    r = resample_polyline(right, max(polyline_arclength(right)[-1] / 60.0, 0.1))
    d2 = ((l[:, None, :] - r[None]) ** 2).sum(-1)
    return float(np.median(np.sqrt(d2.min(1))))
