"""One layout builder per scene family: the map, the signal plan and where everyone starts.

`build_layout(family, seed)` is a pure function of its arguments: the same (family, seed) gives
an identical Layout. Families set up a situation (a lane to leave, a parked car to nudge around,
a slow leader, a signalised junction) and leave the driving to the world simulator; they only
make sure the situation is reachable: routes long enough for the whole scene, gaps in target
lanes, and no one starting inside or close to a crash.
"""

from __future__ import annotations

import enum
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from planner_core.sources.synthetic import roads
from planner_core.sources.synthetic.layout import EgoSpawn, Layout, ParkedVehicle, PedestrianSpawn, VehicleSpawn
from planner_core.world.geometry import boxes_overlap, polyline_arclength, wrap_angle
from planner_core.world.scene import Category, LightState, MapData

SCENE_DT_S = 0.1
SCENE_STEPS = 181  # 1 s history + 15 s closed loop + 2 s future
SCENE_DURATION_S = (SCENE_STEPS - 1) * SCENE_DT_S
ROUTE_AHEAD_M = 330.0  # route length ahead of the ego's start: more than 18 s at 15 m/s
PLACEMENT_MARGIN_M = 0.5  # initial boxes keep at least this far apart
HEADWAY_S = 2.0  # initial gap to a leader in the same lane: HEADWAY_S * speed + STANDSTILL_GAP_M
STANDSTILL_GAP_M = 6.0


class Family(enum.Enum):
    FOLLOW = "follow"
    LANECHANGE = "lanechange"
    INTERSECTION = "intersection"
    NUDGE = "nudge"
    SLOWLEAD = "slowlead"

    @property
    def category(self) -> Category:
        return _CATEGORY[self]


_CATEGORY = {
    Family.FOLLOW: Category.LANE_FOLLOWING,
    Family.LANECHANGE: Category.LANE_CHANGING,
    Family.INTERSECTION: Category.INTERSECTION,
    Family.NUDGE: Category.FLEXIBILITY,
    Family.SLOWLEAD: Category.FLEXIBILITY,
}


class LayoutError(ValueError):
    """A family or seed that no layout can be built for."""


def family_rng(family: Family, seed: int) -> np.random.Generator:
    """The generator behind one (family, seed): independent streams per family."""
    return np.random.default_rng([zlib.crc32(family.value.encode()), int(seed)])


def build_layout(family: Family, seed: int) -> Layout:
    if not isinstance(family, Family):
        raise LayoutError(f"unknown family {family!r}; valid: {', '.join(f.value for f in Family)}")
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise LayoutError(f"seed must be a non-negative integer, got {seed!r}")
    return _BUILDERS[family](family_rng(family, seed))


# --------------------------------------------------------------------------------------------
# Placement: lane paths, poses, and the no-overlap / safe-headway rules
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Body:
    corners: np.ndarray  # (4, 2)
    speed: float
    length: float
    lane_path: tuple[int, ...] = ()
    s0: float = 0.0
    chain: tuple[tuple[int, float], ...] = ()  # (lane id, station of its start relative to this body)

    @property
    def centre(self) -> np.ndarray:
        return self.corners.mean(0)

    @property
    def radius(self) -> float:
        return float(np.linalg.norm(self.corners[0] - self.corners[2])) / 2.0


def _box(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    """Corners (4, 2) of one box, as geometry.box_corners, without its broadcasting overhead."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[length, width], [-length, width], [-length, -width], [length, -width]]) / 2.0
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


class _Placer:
    """Accepts road users one at a time, refusing any that would start overlapping another
    (with a margin) or too close behind or ahead of one in the same lane."""

    def __init__(self, map_data: MapData) -> None:
        self.lanes = map_data.lanes_by_id
        self._stations: dict[int, np.ndarray] = {}
        self.bodies: list[_Body] = []
        self._centres = np.zeros((0, 2))
        self._radii = np.zeros(0)

    def _lane_stations(self, lane_id: int) -> np.ndarray:
        if lane_id not in self._stations:
            self._stations[lane_id] = polyline_arclength(self.lanes[lane_id].centreline)
        return self._stations[lane_id]

    def lane_length(self, lane_id: int) -> float:
        return float(self._lane_stations(lane_id)[-1])

    def pose(self, lane_id: int, s: float) -> tuple[float, float, float]:
        line, stations = self.lanes[lane_id].centreline, self._lane_stations(lane_id)
        k = int(np.clip(np.searchsorted(stations, s, side="right") - 1, 0, len(line) - 2))
        seg = line[k + 1] - line[k]
        t = (s - stations[k]) / max(stations[k + 1] - stations[k], 1e-12)
        p = line[k] + min(max(t, 0.0), 1.0) * seg
        return float(p[0]), float(p[1]), float(np.arctan2(seg[1], seg[0]))

    def forward_path(self, lane_id: int, s0: float, min_length_m: float, rng: np.random.Generator | None = None,
                     prefer: tuple[int, ...] = ()) -> tuple[int, ...]:
        """Lane ids from `lane_id` on, following successors (those in `prefer` first, else a random
        one) and merging into the left neighbour where a lane ends, until `min_length_m` past s0."""
        path, ahead = [lane_id], self.lane_length(lane_id) - s0
        while ahead < min_length_m:
            lane = self.lanes[path[-1]]
            if lane.successors:
                preferred = [i for i in lane.successors if i in prefer]
                options = preferred or list(lane.successors)
                nxt = options[0] if rng is None or len(options) == 1 else options[int(rng.integers(len(options)))]
                path.append(nxt)
                ahead += self.lane_length(nxt)
            elif lane.left_neighbour is not None and self.lanes[lane.left_neighbour].successors:
                path.append(lane.left_neighbour)  # a lane drop: merge into the neighbour, which goes on
            else:
                break
        return tuple(path)

    def _chain(self, lane_path: tuple[int, ...], s0: float) -> tuple[tuple[int, float], ...]:
        chain, station = [(lane_path[0], -s0)], self.lane_length(lane_path[0]) - s0
        for prev, nxt in zip(lane_path[:-1], lane_path[1:]):
            if nxt not in self.lanes[prev].successors:
                break  # a lane change: what lies beyond is not this lane any more
            chain.append((nxt, station))
            station += self.lane_length(nxt)
        return tuple(chain)

    def fits(self, body: _Body) -> bool:
        for other in self.bodies:
            if not (_headway_ok(body, other) and _headway_ok(other, body)):
                return False
        near = np.linalg.norm(self._centres - body.centre, axis=1) < self._radii + body.radius + PLACEMENT_MARGIN_M
        if near.any():  # the exact test only for boxes whose bounding circles come close
            others = np.stack([b.corners for b, n in zip(self.bodies, near) if n])
            return not boxes_overlap(body.corners[None], others, margin=PLACEMENT_MARGIN_M).any()
        return True

    def add(self, body: _Body) -> bool:
        if not self.fits(body):
            return False
        self.bodies.append(body)
        self._centres = np.concatenate([self._centres, body.centre[None]])
        self._radii = np.append(self._radii, body.radius)
        return True

    def moving_body(self, lane_path: tuple[int, ...], s0: float, speed: float, length: float, width: float) -> _Body:
        x, y, yaw = self.pose(lane_path[0], s0)
        return _Body(_box(x, y, yaw, length, width), speed, length, lane_path, s0, self._chain(lane_path, s0))

    def add_vehicle(self, spawn: VehicleSpawn) -> bool:
        return self.add(self.moving_body(spawn.lane_path, spawn.s0_m, spawn.speed_mps, spawn.length_m, spawn.width_m))


def _headway_ok(follower: _Body, leader: _Body) -> bool:
    """Whether `leader`, if it starts ahead in the follower's own lane, leaves a safe gap."""
    if not follower.chain or not leader.lane_path:
        return True
    offsets = dict(follower.chain)
    start = offsets.get(leader.lane_path[0])
    if start is None:
        return True
    ahead = start + leader.s0
    if ahead < 0:
        return True
    gap = ahead - (follower.length + leader.length) / 2.0
    return gap >= HEADWAY_S * follower.speed + STANDSTILL_GAP_M


def _vehicle_size(rng: np.random.Generator) -> tuple[float, float]:
    if rng.random() < 0.15:  # vans
        return float(rng.uniform(5.2, 6.0)), float(rng.uniform(1.95, 2.1))
    return float(rng.uniform(4.2, 5.0)), float(rng.uniform(1.75, 1.95))


# --------------------------------------------------------------------------------------------
# Multi-lane roads shared by the road families
# --------------------------------------------------------------------------------------------


def _random_path(rng: np.random.Generator, length_m: float, max_curvature: float = 1.0 / 120.0) -> roads.ReferencePath:
    """Straight, a constant arc, or straight + arc + straight, starting at the origin, any heading."""
    yaw0 = float(rng.uniform(-np.pi, np.pi))
    shape = rng.choice(["straight", "arc", "bend"], p=[0.4, 0.25, 0.35])
    if shape == "straight":
        return roads.straight_path(0.0, 0.0, yaw0, length_m)
    sign = float(rng.choice([-1.0, 1.0]))
    if shape == "arc":
        low = max(250.0, 1.0 / max_curvature)
        radius = float(rng.uniform(low, max(600.0, low + 200.0)))
        return roads.arc_path(0.0, 0.0, yaw0, length_m, sign * radius)
    low = max(80.0, 1.0 / max_curvature)
    radius = float(rng.uniform(low, max(250.0, low + 150.0)))
    angle = float(rng.uniform(0.3, 1.1))
    lead = float(rng.uniform(40.0, 120.0))
    tail = length_m - lead - angle * radius
    if tail < 20.0:
        angle = (length_m - lead - 20.0) / radius
        tail = 20.0
    return roads.bend_path(0.0, 0.0, yaw0, lead, radius, sign * angle, tail)


def _lane_widths(rng: np.random.Generator, n: int, low: float = 3.1, high: float = 3.7) -> tuple[float, ...]:
    base = rng.uniform(low, high)
    return tuple(float(np.clip(base + rng.uniform(-0.1, 0.1), 3.0, 3.8)) for _ in range(n))


@dataclass(frozen=True)
class _RoadScene:
    """A built road with the ego's place on it."""

    road: roads.Road
    map: MapData
    placer: _Placer
    ego_station_m: float


def _road_scene(spec: roads.RoadSpec, ego_station_m: float) -> _RoadScene:
    builder = roads.MapBuilder()
    road = roads.build_road(builder, spec)
    map_data = builder.build()
    return _RoadScene(road, map_data, _Placer(map_data), ego_station_m)


def _ego_on_road(scene: _RoadScene, route: tuple[int, ...], speed: float, desired: float) -> EgoSpawn:
    lane_id, s0 = scene.road.forward_position(_lane_index_of(scene.road, route[0]), scene.ego_station_m)
    if lane_id != route[0]:
        raise LayoutError(f"the ego's route starts on lane {route[0]}, but its start lies on lane {lane_id}")
    ego = EgoSpawn(route, s0, speed, desired)
    scene.placer.add(scene.placer.moving_body(route, s0, speed, ego.length_m, ego.width_m))
    return ego


def _lane_index_of(road: roads.Road, lane_id: int) -> int:
    return next(i for i, ids in enumerate(road.forward) if lane_id in ids)


def _ego_route(scene: _RoadScene, lane_index: int) -> tuple[int, ...]:
    section = scene.road.section_at(scene.ego_station_m)
    return scene.road.corridor(lane_index, section)


def _fill_road_traffic(scene: _RoadScene, rng: np.random.Generator, speed_limit: float, density_per_100m: float,
                       lanes: tuple[int, ...], span: tuple[float, float],
                       keep_out: Callable[[int, float, float], bool] | None = None,
                       oncoming_density_per_100m: float = 0.0) -> list[VehicleSpawn]:
    """Random vehicles on forward lanes `lanes` over stations `span` (relative to the ego) and on
    the oncoming lanes. `keep_out(lane_index, station, speed)` may veto a forward candidate."""
    road, placer = scene.road, scene.placer
    spawns: list[VehicleSpawn] = []
    lo, hi = scene.ego_station_m + span[0], scene.ego_station_m + span[1]
    lo, hi = max(lo, 5.0), min(hi, road.bounds[-1] - 40.0)
    for i in lanes:
        n = int(rng.poisson(density_per_100m * (hi - lo) / 100.0))
        for station in np.sort(rng.uniform(lo, hi, n)):
            lane_id, s0 = road.forward_position(i, float(station))
            if lane_id is None:
                continue
            desired = speed_limit * float(rng.uniform(0.85, 1.05))
            speed = desired * float(rng.uniform(0.85, 1.0))
            if keep_out is not None and keep_out(i, float(station), speed):
                continue
            length, width = _vehicle_size(rng)
            path = placer.forward_path(lane_id, s0, ROUTE_AHEAD_M)
            spawn = VehicleSpawn(path, s0, speed, desired, length, width)
            if placer.add_vehicle(spawn):
                spawns.append(spawn)
    road_len = road.bounds[-1]
    for lane_id in road.oncoming:
        n = int(rng.poisson(oncoming_density_per_100m * (road_len - 20.0) / 100.0))
        for station in np.sort(rng.uniform(10.0, road_len - 10.0, n)):
            _, s0 = road.oncoming_position(road.oncoming.index(lane_id), float(station))
            desired = speed_limit * float(rng.uniform(0.85, 1.05))
            length, width = _vehicle_size(rng)
            spawn = VehicleSpawn((lane_id,), float(s0), desired * float(rng.uniform(0.85, 1.0)), desired, length, width)
            if placer.add_vehicle(spawn):
                spawns.append(spawn)
    return spawns


def _oncoming_widths(rng: np.random.Generator, p_two_way: float = 0.6) -> tuple[float, ...]:
    if rng.random() >= p_two_way:
        return ()
    return _lane_widths(rng, int(rng.integers(1, 3)))


# --------------------------------------------------------------------------------------------
# follow
# --------------------------------------------------------------------------------------------


def _build_follow(rng: np.random.Generator) -> Layout:
    n_lanes = int(rng.integers(2, 4))
    ego_index = int(rng.integers(0, n_lanes))
    ego_station = float(rng.uniform(50.0, 80.0))
    length = ego_station + ROUTE_AHEAD_M + 30.0
    path = _random_path(rng, length)
    bounds: tuple[float, ...] = (ego_station + float(rng.uniform(60.0, 120.0)),)
    drop_at = None
    if ego_index > 0 and rng.random() < 0.4:  # another lane (the rightmost) ends: traffic there merges
        drop_at = ego_station + float(rng.uniform(90.0, 180.0))
        bounds = (bounds[0], drop_at) if drop_at - bounds[0] >= 10.0 else (drop_at,)
    spec = roads.RoadSpec(path, _lane_widths(rng, n_lanes), tuple(sorted(bounds)), _oncoming_widths(rng),
                          median_m=float(rng.choice([0.0, 0.0, 1.0])), right_lane_ends_at_m=drop_at)
    scene = _road_scene(spec, ego_station)
    speed_limit = float(rng.uniform(8.0, 15.0))
    desired = speed_limit
    ego = _ego_on_road(scene, _ego_route(scene, ego_index), desired * float(rng.uniform(0.85, 1.0)), desired)
    vehicles = _fill_road_traffic(scene, rng, speed_limit, float(rng.uniform(0.6, 1.8)), tuple(range(n_lanes)),
                                  (-60.0, 220.0), oncoming_density_per_100m=float(rng.uniform(0.3, 1.2)))
    return Layout(Family.FOLLOW.value, Family.FOLLOW.category, scene.map, roads.no_lights(), ego, tuple(vehicles),
                  speed_limit_mps=speed_limit)


# --------------------------------------------------------------------------------------------
# lanechange
# --------------------------------------------------------------------------------------------


def _relative_track_clear(station: float, speed: float, ego_station: float, ego_speed: float,
                          window: tuple[float, float], times: np.ndarray) -> bool:
    """Whether a vehicle at constant speed stays out of [ego + window] over `times` (s)."""
    rel = (station - ego_station) + (speed - ego_speed) * times
    return not ((rel > window[0]) & (rel < window[1])).any()


def _build_lanechange(rng: np.random.Generator) -> Layout:
    n_lanes = int(rng.integers(2, 4))
    ego_station = float(rng.uniform(50.0, 80.0))
    length = ego_station + ROUTE_AHEAD_M + 30.0
    path = _random_path(rng, length)
    change_start = ego_station - float(rng.uniform(10.0, 40.0))
    change_end = ego_station + float(rng.uniform(80.0, 150.0))
    lane_drop = rng.random() < 0.6
    if lane_drop:  # the ego's (rightmost) lane ends; its route merges left
        ego_index, target = 0, 1
    else:  # the lane goes on, but the route continues in a neighbour (an exit or turn beyond the map)
        ego_index = int(rng.integers(0, n_lanes))
        target = ego_index + int(rng.choice([-1, 1]))
        if not 0 <= target < n_lanes:
            target = ego_index - (target - ego_index)
    spec = roads.RoadSpec(path, _lane_widths(rng, n_lanes), (change_start, change_end), _oncoming_widths(rng),
                          median_m=float(rng.choice([0.0, 0.0, 1.0])),
                          right_lane_ends_at_m=change_end if lane_drop else None)
    scene = _road_scene(spec, ego_station)
    road = scene.road
    route = (road.forward[ego_index][1], road.forward[target][1]) + road.corridor(target, 2)
    speed_limit = float(rng.uniform(9.0, 15.0))
    ego_speed = speed_limit * float(rng.uniform(0.8, 0.95))
    ego = _ego_on_road(scene, route, ego_speed, speed_limit)

    # Target-lane traffic at the edges of a gap beside the ego, more beyond it.
    vehicles = []
    gap_ahead, gap_behind = float(rng.uniform(35.0, 55.0)), float(rng.uniform(30.0, 45.0))
    for offset, p in ((gap_ahead, 0.75), (-gap_behind, 0.6)):
        if rng.random() < p:
            lane_id, s0 = road.forward_position(target, ego_station + offset)
            speed = ego_speed * float(rng.uniform(0.9, 1.0)) if offset < 0 else ego_speed * float(rng.uniform(0.95, 1.05))
            length_m, width_m = _vehicle_size(rng)
            spawn = VehicleSpawn(scene.placer.forward_path(lane_id, s0, ROUTE_AHEAD_M), s0, speed,
                                 min(speed * 1.05, speed_limit * 1.05), length_m, width_m)
            if scene.placer.add_vehicle(spawn):
                vehicles.append(spawn)
    times = np.linspace(0.0, 6.0, 7)

    def keep_out(lane_index: int, station: float, speed: float) -> bool:
        if lane_index == target:
            return not _relative_track_clear(station, speed, ego_station, ego_speed, (-gap_behind, gap_ahead), times)
        return False

    vehicles += _fill_road_traffic(scene, rng, speed_limit, float(rng.uniform(0.5, 1.3)), tuple(range(n_lanes)),
                                   (-60.0, 220.0), keep_out, oncoming_density_per_100m=float(rng.uniform(0.3, 1.0)))
    return Layout(Family.LANECHANGE.value, Family.LANECHANGE.category, scene.map, roads.no_lights(), ego,
                  tuple(vehicles), speed_limit_mps=speed_limit)


# --------------------------------------------------------------------------------------------
# nudge
# --------------------------------------------------------------------------------------------


def _parked_beside_lane(road: roads.Road, station: float, intrusion_m: float, skew_rad: float, length_m: float,
                        width_m: float) -> ParkedVehicle:
    """A parked car at `station` whose innermost corner reaches `intrusion_m` into the rightmost
    forward lane (negative: that far clear of it), its nose turned `skew_rad` off the road."""
    spec = road.spec
    lane_right_edge = spec.forward_offsets_m()[0] - spec.forward_widths_m[0] / 2.0
    reach = length_m / 2.0 * abs(np.sin(skew_rad)) + width_m / 2.0 * np.cos(skew_rad)
    lateral = lane_right_edge + intrusion_m - reach
    p, yaw = spec.path.sample(np.array([station]))
    centre = roads.offset_points(p, yaw, lateral)[0]
    return ParkedVehicle(float(centre[0]), float(centre[1]), float(wrap_angle(yaw[0] + skew_rad)), length_m, width_m)


def _build_nudge(rng: np.random.Generator) -> Layout:
    n_lanes = int(rng.integers(2, 4))
    ego_station = float(rng.uniform(50.0, 80.0))
    length = ego_station + ROUTE_AHEAD_M + 30.0
    path = _random_path(rng, length, max_curvature=1.0 / 300.0)
    widths = (float(rng.uniform(3.5, 3.8)),) + _lane_widths(rng, n_lanes - 1)
    park_length, park_width = float(rng.uniform(4.3, 5.0)), float(rng.uniform(1.8, 1.95))
    intrusion = float(rng.uniform(0.55, 0.85))
    skew = float(rng.uniform(-0.12, 0.12))
    outside = park_length * abs(np.sin(skew)) + park_width * np.cos(skew) - intrusion
    shoulder = max(float(rng.uniform(2.2, 2.8)), outside + 0.2)
    spec = roads.RoadSpec(path, widths, (), _oncoming_widths(rng), median_m=float(rng.choice([0.0, 1.0])),
                          right_shoulder_m=shoulder)
    scene = _road_scene(spec, ego_station)
    road = scene.road
    speed_limit = float(rng.uniform(9.0, 14.0))
    ego_speed = speed_limit * float(rng.uniform(0.8, 0.95))
    ego = _ego_on_road(scene, road.corridor(0), ego_speed, speed_limit)
    park_station = ego_station + float(rng.uniform(40.0, 80.0))
    parked = [_parked_beside_lane(road, park_station, intrusion, skew, park_length, park_width)]
    scene.placer.add(_Body(_box(parked[0].x, parked[0].y, parked[0].yaw, park_length, park_width), 0.0, park_length))
    for _ in range(int(rng.integers(0, 3))):  # cars parked properly further along the strip
        station = park_station + float(rng.choice([-1.0, 1.0])) * float(rng.uniform(25.0, 70.0))
        length_m, width_m = float(rng.uniform(4.2, 4.9)), float(rng.uniform(1.75, 1.9))
        car = _parked_beside_lane(road, station, -0.25, 0.0, length_m, width_m)
        if scene.placer.add(_Body(_box(car.x, car.y, car.yaw, length_m, width_m), 0.0, length_m)):
            parked.append(car)

    pass_time = (park_station - ego_station) / ego_speed
    times = np.linspace(0.0, pass_time + 4.0, 12)

    def keep_out(lane_index: int, station: float, speed: float) -> bool:
        if lane_index == 0:  # nothing between the ego and the parked car
            return ego_station - 10.0 < station < park_station + 15.0
        if lane_index == 1:  # the lane beside the parked car is free while the ego passes it
            rel_park = station - park_station + speed * times
            near_park = bool(((rel_park > -45.0) & (rel_park < 30.0)).any())
            return near_park or not _relative_track_clear(station, speed, ego_station, ego_speed, (-20.0, 20.0), times)
        return False

    vehicles = _fill_road_traffic(scene, rng, speed_limit, float(rng.uniform(0.4, 1.2)), tuple(range(n_lanes)),
                                  (-60.0, 220.0), keep_out, oncoming_density_per_100m=float(rng.uniform(0.3, 1.0)))
    return Layout(Family.NUDGE.value, Family.NUDGE.category, scene.map, roads.no_lights(), ego, tuple(vehicles),
                  tuple(parked), speed_limit_mps=speed_limit)


# --------------------------------------------------------------------------------------------
# slowlead
# --------------------------------------------------------------------------------------------


def _build_slowlead(rng: np.random.Generator) -> Layout:
    n_lanes = int(rng.integers(2, 4))
    ego_index = int(rng.integers(0, n_lanes - 1))  # a left neighbour to overtake in
    ego_station = float(rng.uniform(50.0, 80.0))
    length = ego_station + ROUTE_AHEAD_M + 30.0
    path = _random_path(rng, length)
    spec = roads.RoadSpec(path, _lane_widths(rng, n_lanes), (), _oncoming_widths(rng),
                          median_m=float(rng.choice([0.0, 1.0])))
    scene = _road_scene(spec, ego_station)
    road = scene.road
    desired = float(rng.uniform(10.0, 14.0))
    speed_limit = min(desired + float(rng.uniform(0.0, 1.0)), 15.0)
    lead_distance = float(rng.uniform(30.0, 60.0))
    lead_speed = float(rng.uniform(2.0, 4.0))
    if rng.random() < 0.3:  # a slow truck
        lead_length, lead_width = float(rng.uniform(7.0, 10.0)), float(rng.uniform(2.2, 2.35))
    else:
        lead_length, lead_width = _vehicle_size(rng)
    ego_length = EgoSpawn((), 0.0, 0.0, 1.0).length_m
    gap = lead_distance - (ego_length + lead_length) / 2.0
    ego_speed = min(float(rng.uniform(6.0, 9.0)), (gap - STANDSTILL_GAP_M) / HEADWAY_S - 0.1)
    ego = _ego_on_road(scene, road.corridor(ego_index), ego_speed, desired)
    lane_id, s0 = road.forward_position(ego_index, ego_station + lead_distance)
    leader = VehicleSpawn(scene.placer.forward_path(lane_id, s0, 120.0), s0, lead_speed, lead_speed, lead_length,
                          lead_width, may_change_lanes=False)
    if not scene.placer.add_vehicle(leader):
        raise LayoutError("the slow leader does not fit ahead of the ego")  # unreachable by construction
    times = np.linspace(0.0, 10.0, 11)

    def keep_out(lane_index: int, station: float, speed: float) -> bool:
        if lane_index == ego_index:  # nothing between the ego and the leader
            return ego_station - 10.0 < station < ego_station + lead_distance + 10.0
        if lane_index == ego_index + 1:  # the overtaking lane stays free around the ego for a while
            return not all(_relative_track_clear(station, speed, ego_station, v, (-60.0, 40.0), times)
                           for v in (ego_speed, desired))
        return False

    vehicles = [leader] + _fill_road_traffic(scene, rng, speed_limit, float(rng.uniform(0.3, 1.0)),
                                             tuple(range(n_lanes)), (-60.0, 220.0), keep_out,
                                             oncoming_density_per_100m=float(rng.uniform(0.3, 1.0)))
    return Layout(Family.SLOWLEAD.value, Family.SLOWLEAD.category, scene.map, roads.no_lights(), ego, tuple(vehicles),
                  speed_limit_mps=speed_limit)


# --------------------------------------------------------------------------------------------
# intersection
# --------------------------------------------------------------------------------------------

EGO_ARM = 2  # the ego arrives from the arm pointing backwards (it drives along the junction's +x)
PEDESTRIAN_SPEEDS_MPS = (1.2, 1.6)
WALK_CLEARANCE_S = 0.3  # pedestrians are off the crosswalk this long before the walk ends
PEDESTRIAN_SLOT_M = 1.0  # pedestrians on one crosswalk walk in parallel files this far apart
COMFORT_DECEL_MPS2 = 2.0  # approaching vehicles start slow enough to stop at a red light this gently


def _signal_offset(rng: np.random.Generator, cycle: roads.ProtectedCycle, light: int, arrival_s: float) -> float:
    """A cycle offset at which the ego, arriving at its stop line after `arrival_s`, meets green,
    yellow, or a red that turns green within a few seconds (so the scene shows it going)."""
    t = cycle.timing
    state = rng.choice(["green", "yellow", "red"], p=[0.45, 0.2, 0.35])
    if state == "green":
        at = float(rng.uniform(0.5, t.green_s - 1.0))
    elif state == "yellow":
        at = t.green_s + float(rng.uniform(0.2, t.yellow_s - 0.2))
    else:
        at = -float(rng.uniform(1.0, 6.0))
    return float(np.mod(cycle.green_start_s(light) + at - arrival_s, cycle.cycle_s))


def _approach_speed(distance_to_stop_m: float, speed: float, light_state_now: int) -> float:
    """Slow a vehicle down if it could not otherwise stop comfortably at a light that is not green."""
    if light_state_now == int(LightState.GREEN):
        return speed
    return float(min(speed, np.sqrt(2.0 * COMFORT_DECEL_MPS2 * max(distance_to_stop_m - 3.0, 0.0))))


def _pedestrians(rng: np.random.Generator, junction: roads.Intersection, cycle: roads.ProtectedCycle, offset_s: float,
                 favoured_arms: tuple[int, ...]) -> list[PedestrianSpawn]:
    """Pedestrians on crosswalks during the walks that overlap the scene, finishing before each
    walk ends; a walk under way at the start has its pedestrians part-way across."""
    peds = []
    half_width = junction.spec.crosswalk_width_m / 2.0 - 0.5
    n_slots = max(int(np.floor(2.0 * half_width / PEDESTRIAN_SLOT_M)) + 1, 1)
    slots = np.linspace(-half_width, half_width, n_slots) if n_slots > 1 else np.zeros(1)
    for start, end in cycle.walk_windows(offset_s, SCENE_DURATION_S):
        free = {arm: list(range(n_slots)) for arm in range(len(junction.crossings))}  # side by side, never in line
        for _ in range(int(rng.integers(1, 5))):
            arms = favoured_arms if rng.random() < 0.7 else tuple(range(len(junction.crossings)))
            arm = int(arms[int(rng.integers(len(arms)))])
            if not free[arm]:
                continue
            slot = free[arm].pop(int(rng.integers(len(free[arm]))))
            line = junction.crossings[arm]
            across = line[1] - line[0]
            along = np.array([across[1], -across[0]]) / np.linalg.norm(across)  # along the arm
            line = line + slots[slot] * along
            if rng.random() < 0.5:
                line = line[::-1]
            speed = float(rng.uniform(*PEDESTRIAN_SPEEDS_MPS))
            full = float(np.linalg.norm(line[1] - line[0]))
            if start >= 0.0:  # steps off the kerb as the walk begins, fast enough to be across in time
                t0 = start + float(rng.uniform(0.0, 1.5))
                speed = max(speed, full / (end - WALK_CLEARANCE_S - t0))
                done = 0.0
            else:  # already part-way across when the scene starts
                t0 = 0.0
                remaining = speed * (end - WALK_CLEARANCE_S)
                if remaining < 3.0:
                    continue
                least = max(0.0, full - remaining)
                done = float(rng.uniform(least, max(least, (least + full - 3.0) / 2.0)))
            frac = np.linspace(done / full, 1.0, max(int(np.ceil((full - done) / 1.0)), 1) + 1)
            path = line[0] + frac[:, None] * (line[1] - line[0])
            peds.append(PedestrianSpawn(path, speed, t0, junction.crosswalks[arm]))
    return peds


def _junction_spec(rng: np.random.Generator, present: list[int], ego_turn: roads.Turn | None,
                   ego_distance: float) -> roads.IntersectionSpec:
    """Arms at compass positions `present` (0 ahead of the ego, 1 left, 2 the ego's, 3 right); the
    main road (arms 0 and 2) and the cross road each have 1-2 lanes per direction and a median
    that becomes a left-turn bay on every approach with a left exit."""
    rotation = float(rng.uniform(-np.pi, np.pi))
    widths = {0: _lane_widths(rng, int(rng.integers(1, 3))), 1: _lane_widths(rng, int(rng.integers(1, 3)))}
    medians = {0: float(rng.uniform(3.0, 3.5)), 1: float(rng.uniform(3.0, 3.5))}
    headings = {a: float(wrap_angle(rotation + a * np.pi / 2)) for a in present}
    arms = []
    for a in present:
        has_left = any(roads.turn_between(headings[a], headings[b]) == roads.Turn.LEFT for b in present if b != a)
        bay = None
        if has_left:
            bay = float(rng.uniform(50.0, 80.0))
            if a == EGO_ARM and ego_turn == roads.Turn.LEFT:
                bay = max(bay, ego_distance + 15.0)  # the ego starts in its bay
        arms.append(roads.ArmSpec(headings[a], widths[a % 2], widths[a % 2], medians[a % 2], bay))
    return roads.IntersectionSpec(tuple(arms), crosswalk_width_m=float(rng.uniform(2.5, 4.0)))


def _ego_turn(rng: np.random.Generator, present: list[int]) -> roads.Turn:
    exits = {1: roads.Turn.LEFT, 0: roads.Turn.STRAIGHT, 3: roads.Turn.RIGHT}
    options = [exits[a] for a in (0, 1, 3) if a in present]
    weights = np.array([0.5 if t == roads.Turn.STRAIGHT else 0.25 for t in options])
    return options[int(rng.choice(len(options), p=weights / weights.sum()))]


def _ego_route_through(rng: np.random.Generator, placer: _Placer, junction: roads.Intersection, arm: int,
                       turn: roads.Turn, distance: float) -> tuple[tuple[int, ...], float, roads.Movement]:
    """The ego's route `distance` before its stop line on `arm` making `turn`: (lane ids, s0, movement)."""
    approach = junction.approaches[arm]
    if turn == roads.Turn.LEFT:
        start_lane = junction.bays[arm]
    elif turn == roads.Turn.RIGHT:
        start_lane = approach.forward[0][-1]
    else:
        start_lane = approach.forward[int(rng.integers(len(approach.forward)))][-1]
    movement = junction.movement(start_lane, turn)[0]
    tail = (movement.connector, movement.to_lane)
    end_len = placer.lane_length(start_lane)
    if distance <= end_len:
        return (start_lane,) + tail, end_len - distance, movement
    index = next(i for i, lanes in enumerate(approach.forward) if lanes[-1] == start_lane)
    first = approach.forward[index][0]  # the same through lane before the bay opens
    return (first, start_lane) + tail, placer.lane_length(first) - (distance - end_len), movement


def _junction_traffic(rng: np.random.Generator, placer: _Placer, junction: roads.Intersection, arm: int,
                      light_now: int, speed_limit: float, density_per_100m: float) -> list[VehicleSpawn]:
    """Vehicles approaching the junction on `arm` (mostly straight on, bays turning left) and
    vehicles leaving it along that arm."""
    road, bay = junction.approaches[arm], junction.bays[arm]
    candidates = []  # (lane id, s0 along it, distance to the stop line)
    for sections in road.forward:
        lengths = [placer.lane_length(lane_id) for lane_id in sections]
        for distance in rng.uniform(8.0, 150.0, int(rng.poisson(density_per_100m * 1.42))):
            back = float(distance)
            for lane_id, length in zip(reversed(sections), reversed(lengths)):
                if back <= length - 1.0:
                    candidates.append((lane_id, length - back, float(distance)))
                    break
                back -= length
    if bay is not None:
        bay_len = placer.lane_length(bay)
        for distance in rng.uniform(8.0, bay_len - 5.0, int(rng.poisson(0.8))):
            candidates.append((bay, bay_len - float(distance), float(distance)))

    spawns = []
    stop_lanes = junction.incoming_end_lanes(arm)
    for lane_id, s0, distance in candidates:
        end_lane = lane_id if lane_id in stop_lanes else placer.lanes[lane_id].successors[0]
        moves = junction.movement(end_lane)
        straight = [m for m in moves if m.turn == roads.Turn.STRAIGHT]
        move = straight[0] if straight and rng.random() < 0.7 else moves[int(rng.integers(len(moves)))]
        desired = speed_limit * float(rng.uniform(0.85, 1.05))
        speed = _approach_speed(distance, desired * float(rng.uniform(0.8, 1.0)), light_now)
        length_m, width_m = _vehicle_size(rng)
        path = placer.forward_path(lane_id, s0, ROUTE_AHEAD_M, prefer=(move.connector,))
        spawn = VehicleSpawn(path, s0, speed, desired, length_m, width_m)
        if placer.add_vehicle(spawn):
            spawns.append(spawn)
    for lane_id in road.oncoming:  # leaving the junction
        for s0 in rng.uniform(15.0, 200.0, int(rng.poisson(density_per_100m))):
            desired = speed_limit * float(rng.uniform(0.85, 1.05))
            length_m, width_m = _vehicle_size(rng)
            spawn = VehicleSpawn((lane_id,), float(s0), desired * float(rng.uniform(0.85, 1.0)), desired, length_m,
                                 width_m)
            if placer.add_vehicle(spawn):
                spawns.append(spawn)
    return spawns


def _build_intersection(rng: np.random.Generator) -> Layout:
    missing = None if rng.random() < 0.65 else int(rng.choice([0, 1, 3]))  # a T never lacks the ego's arm
    present = [a for a in (0, 1, 2, 3) if a != missing]
    ego_turn = _ego_turn(rng, present)
    ego_distance = float(rng.uniform(35.0, 80.0))  # from the ego's centre to its stop line
    builder = roads.MapBuilder()
    junction = roads.build_intersection(builder, _junction_spec(rng, present, ego_turn, ego_distance))
    map_data = builder.build()
    placer = _Placer(map_data)
    ego_arm = present.index(EGO_ARM)  # junction arm index = light id

    # Signals: the ego's approach goes first in the cycle, right after the pedestrians' walk.
    order = (ego_arm,) + tuple(i for i in range(len(present)) if i != ego_arm)
    widest = max(float(np.linalg.norm(c[1] - c[0])) for c in junction.crossings)
    cycle = roads.ProtectedCycle(order, roads.SignalTiming(), float(np.ceil(widest / PEDESTRIAN_SPEEDS_MPS[0])) + 1.0)
    speed_limit = float(rng.uniform(9.0, 14.0))
    ego_speed = speed_limit * float(rng.uniform(0.8, 1.0))
    offset = _signal_offset(rng, cycle, ego_arm, ego_distance / ego_speed)
    program = cycle.program(offset)
    states_now = program.states(1, SCENE_DT_S)[0]

    route, ego_s0, movement = _ego_route_through(rng, placer, junction, ego_arm, ego_turn, ego_distance)
    ego = EgoSpawn(route, ego_s0, ego_speed, speed_limit)
    placer.add(placer.moving_body(route, ego_s0, ego_speed, ego.length_m, ego.width_m))
    density = float(rng.uniform(0.8, 2.0))
    vehicles = [v for arm in range(len(present))
                for v in _junction_traffic(rng, placer, junction, arm, int(states_now[arm]), speed_limit, density)]
    peds = _pedestrians(rng, junction, cycle, offset, (ego_arm, movement.to_arm))
    return Layout(Family.INTERSECTION.value, Family.INTERSECTION.category, map_data, program, ego, tuple(vehicles),
                  pedestrians=tuple(peds), speed_limit_mps=speed_limit)


_BUILDERS = {
    Family.FOLLOW: _build_follow,
    Family.LANECHANGE: _build_lanechange,
    Family.NUDGE: _build_nudge,
    Family.SLOWLEAD: _build_slowlead,
    Family.INTERSECTION: _build_intersection,
}
