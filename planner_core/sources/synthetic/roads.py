"""Lane geometry for procedural maps: reference curves, multi-lane roads, intersections, signal plans.

A road is a reference curve (straight and constant-curvature pieces) with lanes at fixed lateral
offsets, cut into sections at given stations so that lanes can end (lane drops) or be joined by
a lane change inside one section. Lanes of one section that drive the same way are neighbours;
a lane's successor is the same lane in the next section. Every lane is sampled from the analytic
curve at the same stations as its neighbours, so neighbours stay exactly parallel and a
successor starts exactly where its predecessor ends.

Conventions: metres, radians; lateral offsets are left-positive with respect to the reference
curve's direction; forward lanes are indexed rightmost first.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from planner_core.sources.synthetic.layout import LightPhase, LightProgram
from planner_core.world.geometry import polyline_arclength, wrap_angle
from planner_core.world.scene import Lane, LightState, MapData, StopLine

SAMPLE_SPACING_M = 0.75  # centreline points at most this far apart
EDGE_MARGIN_M = 0.3  # drivable area reaches this far beyond the outermost lane boundary
MIN_LANE_WIDTH_M = 3.0
MAX_LANE_WIDTH_M = 3.8


class RoadError(ValueError):
    """A road, intersection or signal specification that cannot be built."""


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise RoadError(message)


def _check_width(width_m: float, what: str) -> None:
    _check(MIN_LANE_WIDTH_M <= width_m <= MAX_LANE_WIDTH_M,
           f"{what} width {width_m:.2f} m is outside [{MIN_LANE_WIDTH_M}, {MAX_LANE_WIDTH_M}] m")


# --------------------------------------------------------------------------------------------
# Reference curves
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReferencePath:
    """A planar curve of constant-curvature pieces starting at pose (x0, y0, yaw0).

    `pieces` are (length_m, curvature_1pm) pairs; curvature 0 is a straight, positive turns left.
    Sampling beyond either end extrapolates the first or last piece.
    """

    x0: float
    y0: float
    yaw0: float
    pieces: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        _check(len(self.pieces) > 0, "a reference path needs at least one piece")
        for length, curvature in self.pieces:
            _check(length > 0, f"path piece lengths must be positive, got {length}")
            _check(abs(curvature) * 10.0 < 1.0, f"path curvature {curvature} 1/m is tighter than a 10 m radius")

    @property
    def length(self) -> float:
        return float(sum(p[0] for p in self.pieces))

    def _piece_starts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Station, pose (x, y, yaw) and curvature at the start of each piece: (K,), (K, 3), (K,)."""
        stations, poses = [0.0], [(self.x0, self.y0, self.yaw0)]
        for length, k in self.pieces[:-1]:
            x, y, yaw = poses[-1]
            (px, py), pyaw = _advance(x, y, yaw, k, np.array([length]))
            poses.append((float(px[0]), float(py[0]), float(pyaw[0])))
            stations.append(stations[-1] + length)
        return np.array(stations), np.array(poses), np.array([p[1] for p in self.pieces])

    def sample(self, stations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 2) and headings (N,) at stations (N,) along the path."""
        stations = np.asarray(stations, dtype=np.float64)
        starts, poses, curvatures = self._piece_starts()
        k = np.clip(np.searchsorted(starts, stations, side="right") - 1, 0, len(starts) - 1)
        (x, y), yaw = _advance(poses[k, 0], poses[k, 1], poses[k, 2], curvatures[k], stations - starts[k])
        return np.stack([x, y], -1), yaw

    def offset_length(self, s_start: float, s_end: float, offset_m: float) -> float:
        """Arc length between two stations of the curve shifted `offset_m` to the left."""
        total, start = 0.0, 0.0
        for length, k in self.pieces:
            lo, hi = max(s_start, start), min(s_end, start + length)
            if hi > lo:
                total += (hi - lo) * (1.0 - k * offset_m)
            start += length
        return total

    def end_pose(self) -> tuple[float, float, float]:
        p, yaw = self.sample(np.array([self.length]))
        return float(p[0, 0]), float(p[0, 1]), float(yaw[0])


def _advance(x, y, yaw, curvature, ds) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    """Pose after driving ds along a constant-curvature arc from (x, y, yaw); all broadcast."""
    x, y, yaw, curvature, ds = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, yaw, curvature, ds)))
    yaw1 = yaw + curvature * ds
    straight = np.abs(curvature) < 1e-12
    k = np.where(straight, 1.0, curvature)
    ax = np.where(straight, ds * np.cos(yaw), (np.sin(yaw1) - np.sin(yaw)) / k)
    ay = np.where(straight, ds * np.sin(yaw), -(np.cos(yaw1) - np.cos(yaw)) / k)
    return (x + ax, y + ay), yaw1


def straight_path(x0: float, y0: float, yaw0: float, length_m: float) -> ReferencePath:
    return ReferencePath(x0, y0, yaw0, ((length_m, 0.0),))


def arc_path(x0: float, y0: float, yaw0: float, length_m: float, radius_m: float) -> ReferencePath:
    """A constant-curvature arc; positive radius turns left, negative right."""
    return ReferencePath(x0, y0, yaw0, ((length_m, 1.0 / radius_m),))


def bend_path(x0: float, y0: float, yaw0: float, lead_m: float, radius_m: float, angle_rad: float,
              tail_m: float) -> ReferencePath:
    """Straight, then an arc of `radius_m` turning by `angle_rad` (positive left), then straight."""
    _check(radius_m > 0, f"bend radius must be positive, got {radius_m}")
    arc_len = abs(angle_rad) * radius_m
    return ReferencePath(x0, y0, yaw0, ((lead_m, 0.0), (arc_len, np.sign(angle_rad) / radius_m), (tail_m, 0.0)))


def station_grid(s_start: float, s_end: float, spacing_m: float = SAMPLE_SPACING_M) -> np.ndarray:
    """Evenly spaced stations from s_start to s_end inclusive, at most `spacing_m` apart."""
    n = max(int(np.ceil((s_end - s_start) / spacing_m - 1e-9)), 1) + 1
    return np.linspace(s_start, s_end, n)


# --------------------------------------------------------------------------------------------
# Map assembly
# --------------------------------------------------------------------------------------------


@dataclass
class _LaneDraft:
    centreline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    successors: list[int] = field(default_factory=list)
    left_neighbour: int | None = None
    right_neighbour: int | None = None
    light_id: int | None = None
    is_intersection: bool = False


class MapBuilder:
    """Collects lanes, polygons and stop lines with integer ids, then freezes them as MapData."""

    def __init__(self) -> None:
        self._lanes: dict[int, _LaneDraft] = {}
        self._crosswalks: list[np.ndarray] = []
        self._drivable: list[np.ndarray] = []
        self._stop_lines: list[StopLine] = []

    def add_lane(self, centreline: np.ndarray, left_boundary: np.ndarray, right_boundary: np.ndarray,
                 is_intersection: bool = False) -> int:
        lane_id = len(self._lanes)
        self._lanes[lane_id] = _LaneDraft(centreline, left_boundary, right_boundary, is_intersection=is_intersection)
        return lane_id

    def connect(self, lane_id: int, successor_id: int) -> None:
        if successor_id not in self._lanes[lane_id].successors:
            self._lanes[lane_id].successors.append(successor_id)

    def set_neighbours(self, right_id: int, left_id: int) -> None:
        """Declare `left_id` the same-direction lane immediately left of `right_id`."""
        self._lanes[right_id].left_neighbour = left_id
        self._lanes[left_id].right_neighbour = right_id

    def set_light(self, lane_id: int, light_id: int) -> None:
        self._lanes[lane_id].light_id = light_id

    def add_drivable_area(self, polygon: np.ndarray) -> None:
        self._drivable.append(np.asarray(polygon, dtype=np.float64))

    def add_crosswalk(self, polygon: np.ndarray) -> int:
        self._crosswalks.append(np.asarray(polygon, dtype=np.float64))
        return len(self._crosswalks) - 1

    def add_stop_line(self, lane_id: int, light_id: int | None) -> None:
        """A stop line across the end of `lane_id`, from its left to its right boundary."""
        lane = self._lanes[lane_id]
        points = np.stack([lane.left_boundary[-1], lane.right_boundary[-1]])
        self._stop_lines.append(StopLine(points, lane_id, light_id))

    def centreline(self, lane_id: int) -> np.ndarray:
        return self._lanes[lane_id].centreline

    def lane_end(self, lane_id: int, at_end: bool = True) -> tuple[np.ndarray, float, float]:
        """Point (2,), heading and width at the end (or start) of a lane."""
        lane = self._lanes[lane_id]
        k, (i, j) = (-1, (-2, -1)) if at_end else (0, (0, 1))
        d = lane.centreline[j] - lane.centreline[i]
        width = float(np.linalg.norm(lane.left_boundary[k] - lane.right_boundary[k]))
        return lane.centreline[k].copy(), float(np.arctan2(d[1], d[0])), width

    def build(self) -> MapData:
        lanes = tuple(
            Lane(i, d.centreline, d.left_boundary, d.right_boundary, tuple(d.successors), d.left_neighbour,
                 d.right_neighbour, d.light_id, d.is_intersection)
            for i, d in self._lanes.items()
        )
        return MapData(lanes, tuple(self._crosswalks), tuple(self._drivable), tuple(self._stop_lines))


def offset_points(points: np.ndarray, yaw: np.ndarray, offset_m: float | np.ndarray) -> np.ndarray:
    """Points (N, 2) moved `offset_m` (scalar or (N,)) to the left of headings yaw (N,)."""
    normal = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    return points + np.asarray(offset_m, dtype=np.float64)[..., None] * normal


def _strip_polygon(path: ReferencePath, s_start: float, s_end: float, right_m: float, left_m: float) -> np.ndarray:
    """Polygon (V, 2) of the band between lateral offsets right_m < left_m over [s_start, s_end]."""
    stations = station_grid(s_start, s_end, 2.0)
    pts, yaw = path.sample(stations)
    return np.concatenate([offset_points(pts, yaw, right_m), offset_points(pts, yaw, left_m)[::-1]])


# --------------------------------------------------------------------------------------------
# Roads
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoadSpec:
    """A road along `path`: forward lanes (widths rightmost first) cut at `section_bounds_m`,
    optional oncoming lanes (widths, their rightmost first) left of a painted median.

    `right_lane_ends_at_m`: the rightmost forward lane ends there (a lane drop, no successor; the
    road narrows and its traffic merges left); it must be one of the inner section bounds.
    `right_shoulder_m`: drivable strip (parking, shoulder) right of the rightmost lane.
    """

    path: ReferencePath
    forward_widths_m: tuple[float, ...]
    section_bounds_m: tuple[float, ...] = ()
    oncoming_widths_m: tuple[float, ...] = ()
    median_m: float = 0.0
    right_shoulder_m: float = 0.0
    right_lane_ends_at_m: float | None = None
    drop_taper_m: float = 30.0

    def __post_init__(self) -> None:
        _check(len(self.forward_widths_m) >= 1, "a road needs at least one forward lane")
        for w in self.forward_widths_m + self.oncoming_widths_m:
            _check_width(w, "lane")
        _check(self.median_m >= 0 and self.right_shoulder_m >= 0, "median and shoulder must be non-negative")
        bounds = self.bounds
        _check(all(b1 - b0 >= 5.0 for b0, b1 in zip(bounds[:-1], bounds[1:])),
               f"section bounds must increase by at least 5 m within [0, {self.path.length:.1f}], got {self.section_bounds_m}")
        if self.right_lane_ends_at_m is not None:
            _check(len(self.forward_widths_m) >= 2, "a lane drop needs a second forward lane to merge into")
            _check(any(abs(b - self.right_lane_ends_at_m) < 1e-9 for b in bounds[1:-1]),
                   f"the lane drop at {self.right_lane_ends_at_m} m must be an inner section bound of {bounds}")

    @property
    def bounds(self) -> tuple[float, ...]:
        """Section stations including 0 and the path's length."""
        inner = tuple(b for b in self.section_bounds_m if 0.0 < b < self.path.length)
        return (0.0,) + inner + (self.path.length,)

    def forward_offsets_m(self) -> tuple[float, ...]:
        """Lateral offset of each forward lane's centreline, rightmost first (all negative)."""
        widths = np.array(self.forward_widths_m)
        outer = self.median_m / 2.0 + np.cumsum(widths[::-1])[::-1]  # distance of each lane's right edge
        return tuple(float(v) for v in -(outer - widths / 2.0))

    def oncoming_offsets_m(self) -> tuple[float, ...]:
        """Lateral offset of each oncoming lane's centreline, their rightmost first (all positive)."""
        if not self.oncoming_widths_m:
            return ()
        widths = np.array(self.oncoming_widths_m)
        outer = self.median_m / 2.0 + np.cumsum(widths[::-1])[::-1]
        return tuple(float(v) for v in outer - widths / 2.0)


@dataclass(frozen=True)
class Road:
    """Lane ids of a built road. `forward[i][k]` is forward lane i (rightmost first) in section k,
    None after a drop; `oncoming[i]` the oncoming lanes (one section each)."""

    spec: RoadSpec
    forward: tuple[tuple[int | None, ...], ...]
    oncoming: tuple[int, ...]

    @property
    def bounds(self) -> tuple[float, ...]:
        return self.spec.bounds

    def section_at(self, station_m: float) -> int:
        b = np.asarray(self.bounds)
        return int(np.clip(np.searchsorted(b, station_m, side="right") - 1, 0, len(b) - 2))

    def forward_position(self, lane_index: int, station_m: float) -> tuple[int | None, float]:
        """(lane id, distance along that lane) of forward lane `lane_index` at a station."""
        k = self.section_at(station_m)
        offset = self.spec.forward_offsets_m()[lane_index]
        return self.forward[lane_index][k], self.spec.path.offset_length(self.bounds[k], station_m, offset)

    def oncoming_position(self, lane_index: int, station_m: float) -> tuple[int, float]:
        """(lane id, distance along that lane) of oncoming lane `lane_index` at a station."""
        offset = self.spec.oncoming_offsets_m()[lane_index]
        return self.oncoming[lane_index], self.spec.path.offset_length(station_m, self.spec.path.length, offset)

    def corridor(self, lane_index: int, from_section: int = 0) -> tuple[int, ...]:
        """Lane ids of forward lane `lane_index` from a section on, up to where it ends."""
        ids = []
        for lane_id in self.forward[lane_index][from_section:]:
            if lane_id is None:
                break
            ids.append(lane_id)
        return tuple(ids)


def _path_lane(builder: MapBuilder, path: ReferencePath, s0: float, s1: float, offset_m: float, width_m: float,
               reverse: bool = False) -> int:
    stations = station_grid(s0, s1)
    pts, yaw = path.sample(stations)
    centre = offset_points(pts, yaw, offset_m)
    left = offset_points(pts, yaw, offset_m + width_m / 2.0)
    right = offset_points(pts, yaw, offset_m - width_m / 2.0)
    if reverse:
        centre, left, right = centre[::-1], right[::-1], left[::-1]
    return builder.add_lane(np.ascontiguousarray(centre), np.ascontiguousarray(left), np.ascontiguousarray(right))


def build_road(builder: MapBuilder, spec: RoadSpec) -> Road:
    """Add a road's lanes and drivable areas to `builder`."""
    bounds = spec.bounds
    n_sections = len(bounds) - 1
    offsets = spec.forward_offsets_m()
    drop_section = None if spec.right_lane_ends_at_m is None else bounds.index(
        min(bounds, key=lambda b: abs(b - spec.right_lane_ends_at_m)))  # first section without the lane

    forward: list[list[int | None]] = []
    for i, (offset, width) in enumerate(zip(offsets, spec.forward_widths_m)):
        ids: list[int | None] = []
        for k in range(n_sections):
            present = not (i == 0 and drop_section is not None and k >= drop_section)
            ids.append(_path_lane(builder, spec.path, bounds[k], bounds[k + 1], offset, width) if present else None)
        for a, b in zip(ids[:-1], ids[1:]):
            if a is not None and b is not None:
                builder.connect(a, b)
        forward.append(ids)
    for k in range(n_sections):
        for right, left in zip(forward[:-1], forward[1:]):
            if right[k] is not None and left[k] is not None:
                builder.set_neighbours(right[k], left[k])

    oncoming = [
        _path_lane(builder, spec.path, 0.0, spec.path.length, offset, width, reverse=True)
        for offset, width in zip(spec.oncoming_offsets_m(), spec.oncoming_widths_m)
    ]
    for right, left in zip(oncoming[:-1], oncoming[1:]):
        builder.set_neighbours(right, left)

    # Drivable area: one band per section over the whole cross-section, slightly overlapping.
    left_edge = spec.median_m / 2.0 + sum(spec.oncoming_widths_m) + EDGE_MARGIN_M
    if not spec.oncoming_widths_m:
        left_edge = offsets[-1] + spec.forward_widths_m[-1] / 2.0 + EDGE_MARGIN_M
    for k in range(n_sections):
        first = 1 if (drop_section is not None and k >= drop_section) else 0
        right_edge = offsets[first] - spec.forward_widths_m[first] / 2.0 - spec.right_shoulder_m - EDGE_MARGIN_M
        builder.add_drivable_area(_strip_polygon(spec.path, bounds[k] - 0.5, bounds[k + 1] + 0.5, right_edge, left_edge))
    if drop_section is not None:
        s_drop = bounds[drop_section]
        old_edge = offsets[0] - spec.forward_widths_m[0] / 2.0 - spec.right_shoulder_m - EDGE_MARGIN_M
        new_edge = offsets[1] - spec.forward_widths_m[1] / 2.0 - spec.right_shoulder_m - EDGE_MARGIN_M
        (p0, p1), yaw = spec.path.sample(np.array([s_drop, min(s_drop + spec.drop_taper_m, spec.path.length)]))
        builder.add_drivable_area(np.stack([
            offset_points(p0[None], yaw[:1], old_edge)[0],
            offset_points(p1[None], yaw[1:], new_edge)[0],
            offset_points(p0[None], yaw[:1], new_edge + 0.5)[0],
        ]))
    return Road(spec, tuple(tuple(ids) for ids in forward), tuple(oncoming))


# --------------------------------------------------------------------------------------------
# Signal plans
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SignalTiming:
    """Per-approach interval lengths of a protected cycle (seconds)."""

    green_s: float = 7.0
    yellow_s: float = 2.5
    all_red_s: float = 2.0

    def __post_init__(self) -> None:
        _check(self.green_s > 0 and self.yellow_s > 0 and self.all_red_s >= 0,
               f"signal intervals must be positive, got {self}")

    @property
    def approach_s(self) -> float:
        return self.green_s + self.yellow_s + self.all_red_s


@dataclass(frozen=True)
class ProtectedCycle:
    """A fixed-time cycle in which approaches get green one after another (all their movements at
    once, nothing conflicting), followed by an exclusive pedestrian walk with every light red.

    `order` lists the light ids (one per approach) in the order they go green; the k-th starts
    green at cycle time k * timing.approach_s. The walk runs over [walk_start_s, walk_end_s),
    then an all-red clearance closes the cycle.
    """

    order: tuple[int, ...]
    timing: SignalTiming
    walk_s: float

    def __post_init__(self) -> None:
        _check(len(self.order) >= 1, "a signal needs at least one approach")
        _check(sorted(self.order) == list(range(len(self.order))),
               f"signal order must be a permutation of the light ids 0..{len(self.order) - 1}, got {self.order}")
        _check(self.walk_s > 0, f"pedestrian walk must be positive, got {self.walk_s}")

    @property
    def num_approaches(self) -> int:
        return len(self.order)

    def green_start_s(self, light: int) -> float:
        return self.order.index(light) * self.timing.approach_s

    @property
    def walk_start_s(self) -> float:
        return self.num_approaches * self.timing.approach_s

    @property
    def walk_end_s(self) -> float:
        return self.walk_start_s + self.walk_s

    @property
    def cycle_s(self) -> float:
        return self.walk_end_s + self.timing.all_red_s

    def program(self, offset_s: float) -> LightProgram:
        t = self.timing
        phases = []
        for j in range(self.num_approaches):
            g0 = self.green_start_s(j)
            bounds = [(0.0, g0, LightState.RED), (g0, g0 + t.green_s, LightState.GREEN),
                      (g0 + t.green_s, g0 + t.green_s + t.yellow_s, LightState.YELLOW),
                      (g0 + t.green_s + t.yellow_s, self.cycle_s, LightState.RED)]
            phases.append(tuple(LightPhase(a, b, s) for a, b, s in bounds if b > a))
        return LightProgram(self.cycle_s, tuple(phases), float(np.mod(offset_s, self.cycle_s)))

    def walk_windows(self, offset_s: float, duration_s: float) -> tuple[tuple[float, float], ...]:
        """Scene-time intervals (start, end) of pedestrian walks overlapping [0, duration_s];
        a start may be negative (the walk began before the scene)."""
        first = self.walk_start_s - np.mod(offset_s, self.cycle_s)
        first -= self.cycle_s * np.ceil((first + self.walk_s) / self.cycle_s)  # earliest possibly overlapping
        windows = []
        start = first
        while start < duration_s:
            if start + self.walk_s > 0:
                windows.append((float(start), float(start + self.walk_s)))
            start += self.cycle_s
        return tuple(windows)


def no_lights() -> LightProgram:
    """A program with no lights (roads without signals)."""
    return LightProgram(cycle_s=1.0, phases=())


# --------------------------------------------------------------------------------------------
# Intersections
# --------------------------------------------------------------------------------------------

CONNECTOR_SPACING_M = 0.4  # finer than roads: connectors turn tightly
_QUARTER_ARC_BEZIER = 0.5523  # control distance / radius of a cubic Bezier quarter circle


class Turn(enum.Enum):
    STRAIGHT = "straight"
    LEFT = "left"
    RIGHT = "right"


def turn_between(from_heading_rad: float, to_heading_rad: float) -> Turn | None:
    """The movement from the arm pointing `from_heading_rad` (away from the centre) to the arm
    pointing `to_heading_rad`; None unless the arms are about a right angle or straight apart."""
    rel = float(wrap_angle(to_heading_rad - from_heading_rad))
    if abs(abs(rel) - np.pi) < 0.3:
        return Turn.STRAIGHT
    if abs(rel - np.pi / 2) < 0.3:
        return Turn.RIGHT  # arriving drivers head opposite the arm; a quarter turn clockwise
    if abs(rel + np.pi / 2) < 0.3:
        return Turn.LEFT
    return None


@dataclass(frozen=True)
class ArmSpec:
    """One road meeting the junction. `heading_rad` points away from the centre. Incoming
    through lanes and outgoing lanes are given by width, rightmost first (as their drivers see
    it), either side of a painted median; `left_turn_bay_m`, if set, turns the last stretch of
    the median into a dedicated left-turn lane of the median's width."""

    heading_rad: float
    incoming_widths_m: tuple[float, ...]
    outgoing_widths_m: tuple[float, ...]
    median_m: float
    left_turn_bay_m: float | None = None
    length_m: float = 280.0

    def __post_init__(self) -> None:
        _check(len(self.incoming_widths_m) >= 1 and len(self.outgoing_widths_m) >= 1,
               "an arm needs at least one incoming and one outgoing lane")
        for w in self.incoming_widths_m + self.outgoing_widths_m:
            _check_width(w, "lane")
        if self.left_turn_bay_m is not None:
            _check_width(self.median_m, "left-turn bay (the median)")
            _check(10.0 <= self.left_turn_bay_m <= self.length_m - 10.0,
                   f"left-turn bay length {self.left_turn_bay_m} must lie in [10, {self.length_m - 10}] m")

    def half_widths_m(self) -> tuple[float, float]:
        """Extent (incoming side, outgoing side) of the carriageway from the median's centre."""
        return (self.median_m / 2 + sum(self.incoming_widths_m) + EDGE_MARGIN_M,
                self.median_m / 2 + sum(self.outgoing_widths_m) + EDGE_MARGIN_M)


@dataclass(frozen=True)
class IntersectionSpec:
    """Three or four arms about right angles apart around `centre`; crosswalks lie across every
    arm `crosswalk_gap_m` outside the junction box, stop lines `stop_gap_m` beyond them."""

    arms: tuple[ArmSpec, ...]
    centre_x: float = 0.0
    centre_y: float = 0.0
    crosswalk_width_m: float = 3.0
    crosswalk_gap_m: float = 0.5
    stop_gap_m: float = 1.5

    def __post_init__(self) -> None:
        _check(len(self.arms) in (3, 4), f"an intersection needs 3 or 4 arms, got {len(self.arms)}")
        for i, a in enumerate(self.arms):
            for b in self.arms[i + 1:]:
                _check(turn_between(a.heading_rad, b.heading_rad) is not None,
                       f"arm headings {a.heading_rad:.2f} and {b.heading_rad:.2f} rad are not a right angle or straight apart")

    @property
    def box_half_m(self) -> float:
        """Half-size of the junction box: every arm's carriageway fits across it."""
        return max(max(a.half_widths_m()) for a in self.arms) + 1.0

    @property
    def crosswalk_near_m(self) -> float:
        return self.box_half_m + self.crosswalk_gap_m

    @property
    def arm_start_m(self) -> float:
        """Distance from the centre to the stop lines, where arm lanes begin and end."""
        return self.crosswalk_near_m + self.crosswalk_width_m + self.stop_gap_m


@dataclass(frozen=True)
class Movement:
    from_arm: int
    to_arm: int
    turn: Turn
    from_lane: int  # the incoming lane ending at the stop line
    connector: int  # the lane inside the junction
    to_lane: int  # the outgoing lane it joins


@dataclass(frozen=True)
class Intersection:
    """Lane ids of a built intersection. Per arm: `approaches[a]` is a Road driving towards the
    centre (its forward lanes are the incoming through lanes, its oncoming lanes the outgoing
    ones); `bays[a]` the left-turn lane or None; `crosswalks[a]` the crosswalk index and
    `crossings[a]` a pedestrian line (2, 2) along it from kerb to kerb. Light a is arm a's."""

    spec: IntersectionSpec
    approaches: tuple[Road, ...]
    bays: tuple[int | None, ...]
    movements: tuple[Movement, ...]
    crosswalks: tuple[int, ...]
    crossings: tuple[np.ndarray, ...]

    def incoming_end_lanes(self, arm: int) -> tuple[int, ...]:
        """The lanes of arm `arm` that end at its stop line (through lanes, then the bay)."""
        ids = tuple(lanes[-1] for lanes in self.approaches[arm].forward)
        bay = self.bays[arm]
        return ids + ((bay,) if bay is not None else ())

    def movement(self, from_lane: int, turn: Turn | None = None) -> tuple[Movement, ...]:
        return tuple(m for m in self.movements if m.from_lane == from_lane and (turn is None or m.turn == turn))


def _bezier_connector(builder: MapBuilder, p0: np.ndarray, yaw0: float, w0: float, p1: np.ndarray, yaw1: float,
                      w1: float) -> int:
    """A junction lane from pose (p0, yaw0) to (p1, yaw1): a cubic Bezier whose control points sit
    on the end tangents (a near-circular arc for turns), width blending from w0 to w1."""
    t0, t1 = np.array([np.cos(yaw0), np.sin(yaw0)]), np.array([np.cos(yaw1), np.sin(yaw1)])
    chord = float(np.linalg.norm(p1 - p0))
    cross = t0[0] * t1[1] - t0[1] * t1[0]
    if abs(cross) < 1e-6:
        a = b = chord / 3.0
    else:  # distances from each end to where the two tangent lines meet
        d = p1 - p0
        a = (d[0] * t1[1] - d[1] * t1[0]) / cross
        b = (t0[0] * d[1] - t0[1] * d[0]) / cross
        a, b = _QUARTER_ARC_BEZIER * a, _QUARTER_ARC_BEZIER * b
        _check(a > 0 and b > 0, "a turning connector's tangents must meet ahead of both ends")
    ctrl = np.stack([p0, p0 + a * t0, p1 - b * t1, p1])  # (4, 2)

    def evaluate(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = u[:, None]
        pts = ((1 - u) ** 3 * ctrl[0] + 3 * (1 - u) ** 2 * u * ctrl[1] + 3 * (1 - u) * u ** 2 * ctrl[2]
               + u ** 3 * ctrl[3])
        vel = 3 * (1 - u) ** 2 * (ctrl[1] - ctrl[0]) + 6 * (1 - u) * u * (ctrl[2] - ctrl[1]) + 3 * u ** 2 * (ctrl[3] - ctrl[2])
        return pts, np.arctan2(vel[:, 1], vel[:, 0])

    dense_u = np.linspace(0.0, 1.0, 120)
    dense_s = polyline_arclength(evaluate(dense_u)[0])
    s = station_grid(0.0, dense_s[-1], CONNECTOR_SPACING_M)
    u = np.interp(s, dense_s, dense_u)
    u[0], u[-1] = 0.0, 1.0
    pts, yaw = evaluate(u)
    pts[0], pts[-1] = p0, p1  # exact joins with the lanes either side
    half = (w0 + (w1 - w0) * s / s[-1]) / 2.0
    return builder.add_lane(pts, offset_points(pts, yaw, half), offset_points(pts, yaw, -half), is_intersection=True)


def build_intersection(builder: MapBuilder, spec: IntersectionSpec) -> Intersection:
    """Add an intersection's arms, junction lanes, crosswalks, stop lines and drivable areas.

    Lights: arm a's incoming lanes at the stop line, and their junction lanes, get light a.
    """
    centre = np.array([spec.centre_x, spec.centre_y])
    d0 = spec.arm_start_m
    approaches, bays = [], []
    for a, arm in enumerate(spec.arms):
        out_dir = np.array([np.cos(arm.heading_rad), np.sin(arm.heading_rad)])
        far = centre + (d0 + arm.length_m) * out_dir
        path = straight_path(float(far[0]), float(far[1]), float(wrap_angle(arm.heading_rad + np.pi)), arm.length_m)
        bay_start = None if arm.left_turn_bay_m is None else arm.length_m - arm.left_turn_bay_m
        road = build_road(builder, RoadSpec(path, arm.incoming_widths_m, () if bay_start is None else (bay_start,),
                                            arm.outgoing_widths_m, median_m=arm.median_m))
        bay = None
        if bay_start is not None:
            bay = _path_lane(builder, path, bay_start, arm.length_m, 0.0, arm.median_m)
            builder.set_neighbours(road.forward[-1][-1], bay)
        approaches.append(road)
        bays.append(bay)

    movements = []
    for a, arm in enumerate(spec.arms):
        exits = {turn_between(arm.heading_rad, other.heading_rad): b for b, other in enumerate(spec.arms) if b != a}
        through = [lanes[-1] for lanes in approaches[a].forward]
        plan: list[tuple[int, Turn, int]] = []  # (incoming lane, turn, index of outgoing lane)
        if Turn.STRAIGHT in exits:
            n_out = len(spec.arms[exits[Turn.STRAIGHT]].outgoing_widths_m)
            plan += [(lane, Turn.STRAIGHT, min(i, n_out - 1)) for i, lane in enumerate(through)]
        if Turn.RIGHT in exits:
            n_out = len(spec.arms[exits[Turn.RIGHT]].outgoing_widths_m)
            turning = through[:1] if Turn.STRAIGHT in exits else through
            plan += [(lane, Turn.RIGHT, min(i, n_out - 1)) for i, lane in enumerate(turning)]
        if Turn.LEFT in exits:
            n_out = len(spec.arms[exits[Turn.LEFT]].outgoing_widths_m)
            source = bays[a] if bays[a] is not None else through[-1]
            plan.append((source, Turn.LEFT, n_out - 1))
        for lane, turn, out_index in plan:
            b = exits[turn]
            out_lane = approaches[b].oncoming[out_index]
            p0, yaw0, w0 = builder.lane_end(lane, at_end=True)
            p1, yaw1, w1 = builder.lane_end(out_lane, at_end=False)
            connector = _bezier_connector(builder, p0, yaw0, w0, p1, yaw1, w1)
            builder.connect(lane, connector)
            builder.connect(connector, out_lane)
            builder.set_light(connector, a)
            movements.append(Movement(a, b, turn, lane, connector, out_lane))

    crosswalks, crossings = [], []
    for a, arm in enumerate(spec.arms):
        for lane in approaches[a].forward:
            builder.set_light(lane[-1], a)
        if bays[a] is not None:
            builder.set_light(bays[a], a)
        ends = [lanes[-1] for lanes in approaches[a].forward] + ([bays[a]] if bays[a] is not None else [])
        for lane in ends:
            builder.add_stop_line(lane, a)
        out_dir = np.array([np.cos(arm.heading_rad), np.sin(arm.heading_rad)])
        left = np.array([-out_dir[1], out_dir[0]])  # incoming lanes lie on this side
        half_in, half_out = arm.half_widths_m()
        near, far = spec.crosswalk_near_m, spec.crosswalk_near_m + spec.crosswalk_width_m
        lat_in, lat_out = half_in + 1.5, -(half_out + 1.5)
        corners = [centre + r * out_dir + q * left for r, q in ((near, lat_out), (far, lat_out), (far, lat_in), (near, lat_in))]
        crosswalks.append(builder.add_crosswalk(np.stack(corners)))
        mid = (near + far) / 2.0
        crossings.append(np.stack([centre + mid * out_dir + (half_in + 1.0) * left,
                                   centre + mid * out_dir - (half_out + 1.0) * left]))

    half_box = d0 + 0.5
    box_dir = np.array([np.cos(spec.arms[0].heading_rad), np.sin(spec.arms[0].heading_rad)])
    box_left = np.array([-box_dir[1], box_dir[0]])
    builder.add_drivable_area(np.stack([centre + half_box * (sx * box_dir + sy * box_left)
                                        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]))
    return Intersection(spec, tuple(approaches), tuple(bays), tuple(movements), tuple(crosswalks), tuple(crossings))
