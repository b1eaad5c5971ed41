"""Argoverse 2 logs: `av2:<folder>`, a sensor-dataset log or a motion-forecasting scenario.

The folder's files say which it is:
- sensor log: `annotations.feather` (or `annotations_with_ego.feather`): 3D cuboids of every
  tracked object at 10 Hz in the ego frame of their sweep; `city_SE3_egovehicle.feather`: ego
  poses in the city frame (~200 Hz, resampled here to the annotation timestamps); the vector map
  `map/log_map_archive_*.json`;
- scenario: `scenario_*.parquet`: one row per track per 0.1 s step in the city frame, the AV's
  own track (`track_id == "AV"`) being the ego; the map `log_map_archive_*.json` beside it.
Poses are quaternions (qw, qx, qy, qz) and translations; map points are {"x", "y", "z"} dicts.

Lanes keep their boundaries, successors, same-direction neighbours and intersection flag;
drivable areas and pedestrian crossings become polygons. The route is the lane sequence matched
along the ego's logged path (`match_route`). Scenarios carry no box sizes: each object type gets
a typical size (OBJECT_SIZES_M). AV2 has no traffic-light states, so the light channels stay
empty, which the scene's notes say.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner_core.map.lanes import LaneNetwork
from planner_core.sources.real_log import (
    LOG_DT_S,
    AgentObservations,
    LogReadError,
    check_10hz,
    check_plausible_motion,
    existing_path,
    first_appearance_columns,
    integer_track_ids,
    majority_kind,
    reading,
    require,
    smoothed_ego_path,
    speed_along,
    track_velocities,
)
from planner_core.world.geometry import polyline_headings, wrap_angle
from planner_core.world.scene import AgentKind, EgoTrack, Lane, MapData, Route, Scene, Tracks

SOURCE = "av2"
EGO_LENGTH_M = 4.87  # the AV2 fleet's Ford Fusion Hybrid
EGO_WIDTH_M = 1.85
AV_TRACK_ID = "AV"
MAX_COORD_M = 1e6
MAX_SIZE_M = 50.0
NO_LIGHTS_NOTE = "Argoverse 2 has no traffic-light states: the light channels stay empty"

SENSOR_KINDS: dict[str, AgentKind] = {
    **dict.fromkeys(("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER",
                     "SCHOOL_BUS", "ARTICULATED_BUS", "RAILED_VEHICLE"), AgentKind.VEHICLE),
    **dict.fromkeys(("PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR"), AgentKind.PEDESTRIAN),
    **dict.fromkeys(("BICYCLIST", "MOTORCYCLIST", "WHEELED_RIDER", "BICYCLE", "MOTORCYCLE", "WHEELED_DEVICE"),
                    AgentKind.CYCLIST),
    **dict.fromkeys(("BOLLARD", "CONSTRUCTION_CONE", "CONSTRUCTION_BARREL", "SIGN", "STOP_SIGN",
                     "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MESSAGE_BOARD_TRAILER", "TRAFFIC_LIGHT_TRAILER"),
                    AgentKind.STATIC),
    **dict.fromkeys(("ANIMAL", "DOG"), AgentKind.UNKNOWN),
}
EGO_CATEGORY = "EGO_VEHICLE"  # the ego's own cuboid in annotations_with_ego.feather; it is the ego, not an agent
SCENARIO_KINDS: dict[str, AgentKind] = {
    "vehicle": AgentKind.VEHICLE, "bus": AgentKind.VEHICLE, "pedestrian": AgentKind.PEDESTRIAN,
    "motorcyclist": AgentKind.CYCLIST, "cyclist": AgentKind.CYCLIST, "riderless_bicycle": AgentKind.CYCLIST,
    "static": AgentKind.STATIC, "construction": AgentKind.STATIC, "background": AgentKind.UNKNOWN,
    "unknown": AgentKind.UNKNOWN,
}
OBJECT_SIZES_M: dict[str, tuple[float, float]] = {  # (length, width) for scenario tracks, which carry none
    "vehicle": (4.5, 1.9), "bus": (12.0, 2.6), "pedestrian": (0.6, 0.6), "motorcyclist": (2.0, 0.8),
    "cyclist": (1.8, 0.7), "riderless_bicycle": (1.8, 0.6), "static": (1.0, 1.0), "construction": (0.5, 0.5),
    "background": (1.0, 1.0), "unknown": (1.0, 1.0),
}
DRIVING_LANE_TYPES = ("VEHICLE", "BUS")  # the lanes a route may use
ROUTE_MIN_STEPS = 3  # a lane matched for fewer consecutive steps is noise (a brush past its edge)
ROUTE_AHEAD_M = 40.0  # route lanes added beyond where the log ends, for the planner's horizon


class Layout(enum.Enum):
    SENSOR = "sensor log"
    SCENARIO = "motion-forecasting scenario"


@dataclass(frozen=True)
class Av2Files:
    """The files of one AV2 folder: `tracks` is the annotations (sensor) or scenario file;
    `poses` the ego poses (sensor only); `map` the vector map JSON."""

    layout: Layout
    folder: Path
    tracks: Path
    poses: Path | None
    map: Path


def find_files(folder: Path) -> Av2Files:
    """Which layout `folder` holds, and its files; LogReadError naming what is missing."""
    folder = Path(folder)
    expected = ("an Argoverse 2 sensor log (annotations.feather, city_SE3_egovehicle.feather, map/) or "
                "motion-forecasting scenario (scenario_*.parquet, log_map_archive_*.json)")
    require(folder.is_dir(), folder, f"a folder holding {expected}")
    scenarios = sorted(folder.glob("scenario_*.parquet"))
    annotations = [p for p in (folder / "annotations.feather", folder / "annotations_with_ego.feather") if p.is_file()]
    if annotations:
        poses = folder / "city_SE3_egovehicle.feather"
        require(poses.is_file(), poses, "the ego poses of the sensor log (file missing)")
        return Av2Files(Layout.SENSOR, folder, annotations[0], poses, _one_map(folder / "map"))
    require(len(scenarios) <= 1, folder, f"one scenario_*.parquet, found {len(scenarios)}")
    require(len(scenarios) == 1, folder, expected)
    return Av2Files(Layout.SCENARIO, folder, scenarios[0], None, _one_map(folder))


def _one_map(folder: Path) -> Path:
    maps = sorted(folder.glob("log_map_archive_*.json"))
    require(len(maps) == 1, folder, f"one vector map log_map_archive_*.json, found {len(maps)}")
    return maps[0]


# --- arrow tables ------------------------------------------------------------------------------


def _read_table(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named columns of a feather or parquet file as numpy arrays, fully validated."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from pyarrow import feather

    kind = "a parquet table" if path.suffix == ".parquet" else "a feather (Arrow IPC) table"
    with reading(path, kind):
        table = pq.read_table(path) if path.suffix == ".parquet" else feather.read_table(path)
        table.validate(full=True)  # offsets and UTF-8 of string columns: what flipped bytes break first
    missing = [c for c in columns if c not in table.column_names]
    require(not missing, path, f"columns {', '.join(columns)}; missing {', '.join(missing)}")
    out = {}
    with reading(path, kind):
        for name in columns:
            column = table.column(name)
            require(column.null_count == 0, path, f"no missing values in column {name}")
            out[name] = column.to_numpy() if not pa.types.is_string(column.type) else np.array(column.to_pylist())
    return out


def _finite(path: Path, cols: dict[str, np.ndarray], names: tuple[str, ...], bound: float) -> None:
    for name in names:
        v = cols[name].astype(np.float64)
        require(bool(np.isfinite(v).all() and (np.abs(v) < bound).all()), path, f"finite {name} below {bound:g}")


def quaternion_matrices(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    """Rotation matrices (R, 3, 3) of unit quaternions (R,)."""
    return np.stack([
        np.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)], -1),
        np.stack([2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)], -1),
        np.stack([2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)], -1),
    ], -2)


def _unit_quaternions(path: Path, cols: dict[str, np.ndarray]) -> np.ndarray:
    q = np.stack([cols[k].astype(np.float64) for k in ("qw", "qx", "qy", "qz")], -1)
    norm = np.linalg.norm(q, axis=-1)
    require(bool(np.isfinite(norm).all() and (np.abs(norm - 1.0) < 1e-3).all()), path, "unit quaternions qw, qx, qy, qz")
    return q


# --- sensor logs -------------------------------------------------------------------------------

POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "qw", "qx", "qy", "qz",
                      "tx_m", "ty_m", "tz_m")


def ego_poses_at(path: Path, times_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The city_SE3_egovehicle poses at `times_ns` (T,): rotations (T, 3, 3) and translations
    (T, 3), interpolated linearly (quaternions normalised) between the two nearest poses."""
    cols = _read_table(path, POSE_COLUMNS)
    ts = cols["timestamp_ns"].astype(np.int64)
    require(len(ts) >= 1 and bool((np.diff(ts) > 0).all()), path, "strictly increasing timestamp_ns")
    _finite(path, cols, ("tx_m", "ty_m", "tz_m"), MAX_COORD_M)
    q = _unit_quaternions(path, cols)
    t = np.stack([cols[k].astype(np.float64) for k in ("tx_m", "ty_m", "tz_m")], -1)
    require(bool(times_ns.min() >= ts[0] and times_ns.max() <= ts[-1]), path,
            "ego poses covering every annotation timestamp")
    hi = np.clip(np.searchsorted(ts, times_ns), 1, max(len(ts) - 1, 1))
    lo = hi - 1 if len(ts) > 1 else hi
    span = np.maximum(ts[hi] - ts[lo], 1).astype(np.float64)
    w = np.clip((times_ns - ts[lo]) / span, 0.0, 1.0)[:, None]
    q_hi = np.where((np.sum(q[lo] * q[hi], -1) < 0)[:, None], -q[hi], q[hi])  # the short way round
    qi = (1 - w) * q[lo] + w * q_hi
    qi /= np.linalg.norm(qi, axis=-1, keepdims=True)
    return quaternion_matrices(*qi.T), (1 - w) * t[lo] + w * t[hi]


def _sensor_scene(files: Av2Files, scene_id: str) -> Scene:
    path = files.tracks
    cols = _read_table(path, ANNOTATION_COLUMNS)
    _finite(path, cols, ("tx_m", "ty_m", "tz_m"), MAX_COORD_M)
    for name in ("length_m", "width_m"):
        v = cols[name].astype(np.float64)
        require(bool(np.isfinite(v).all() and (v > 0).all() and (v < MAX_SIZE_M).all()), path,
                f"{name} in (0, {MAX_SIZE_M:g}) m")
    q = _unit_quaternions(path, cols)
    categories = cols["category"].astype(str)
    unknown = sorted(set(categories) - set(SENSOR_KINDS) - {EGO_CATEGORY})
    require(not unknown, path, f"Argoverse 2 categories, got {', '.join(unknown[:3])}")
    stamps = cols["timestamp_ns"].astype(np.int64)
    times, step = np.unique(stamps, return_inverse=True)
    check_10hz(times * 1e-9, path)
    rotation, translation = ego_poses_at(files.poses, times)

    # cuboids: ego frame of their sweep -> city frame
    obj_rot = quaternion_matrices(*q.T)  # (R, 3, 3)
    local = np.stack([cols[k].astype(np.float64) for k in ("tx_m", "ty_m", "tz_m")], -1)
    city = np.einsum("rij,rj->ri", rotation[step], local) + translation[step]
    heading = np.einsum("rij,rj->ri", rotation[step], obj_rot[:, :, 0])
    keep = categories != EGO_CATEGORY
    names, column = first_appearance_columns(cols["track_uuid"].astype(str)[keep])
    kind = majority_kind(column, np.array([SENSOR_KINDS[c] for c in categories[keep]], np.int8), len(names))
    rows = AgentObservations(step=step[keep], column=column, x=city[keep, 0], y=city[keep, 1],
                     yaw=np.arctan2(heading[keep, 1], heading[keep, 0]), vx=np.zeros(int(keep.sum())),
                     vy=np.zeros(int(keep.sum())), length=cols["length_m"][keep].astype(np.float64),
                     width=cols["width_m"][keep].astype(np.float64))
    tracks = rows.to_tracks(len(times), kind, integer_track_ids(names), path)
    vx, vy = track_velocities(tracks.x, tracks.y, tracks.valid, LOG_DT_S)
    tracks = dataclasses.replace(tracks, vx=vx, vy=vy)
    ego_yaw = np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0])
    return _scene(files, scene_id, tracks, translation[:, 0], translation[:, 1], ego_yaw)


# --- scenarios ---------------------------------------------------------------------------------

SCENARIO_COLUMNS = ("track_id", "object_type", "timestep", "position_x", "position_y", "heading", "velocity_x",
                    "velocity_y")


def _scenario_scene(files: Av2Files, scene_id: str) -> Scene:
    path = files.tracks
    cols = _read_table(path, SCENARIO_COLUMNS)
    _finite(path, cols, ("position_x", "position_y", "velocity_x", "velocity_y"), MAX_COORD_M)
    _finite(path, cols, ("heading",), 10.0)
    step = cols["timestep"].astype(np.int64)
    require(len(step) > 0 and step.min() >= 0 and step.max() < 10_000, path, "timesteps in [0, 10000)")
    num_steps = int(step.max()) + 1
    ids = cols["track_id"].astype(str)
    types = cols["object_type"].astype(str)
    unknown = sorted(set(types) - set(SCENARIO_KINDS))
    require(not unknown, path, f"Argoverse 2 object types, got {', '.join(unknown[:3])}")
    av = ids == AV_TRACK_ID
    av_steps = step[av]
    require(len(av_steps) == num_steps and bool((np.sort(av_steps) == np.arange(num_steps)).all()), path,
            f"the AV's track ({AV_TRACK_ID!r}) at every one of the {num_steps} timesteps")
    order = np.argsort(av_steps)
    ego_x, ego_y = cols["position_x"][av][order], cols["position_y"][av][order]
    ego_yaw = cols["heading"][av][order]

    others = ~av
    names, column = first_appearance_columns(ids[others])
    size = np.array([OBJECT_SIZES_M[t] for t in types[others]], np.float64).reshape(-1, 2)
    kind = majority_kind(column, np.array([SCENARIO_KINDS[t] for t in types[others]], np.int8), len(names))
    rows = AgentObservations(step=step[others], column=column, x=cols["position_x"][others], y=cols["position_y"][others],
                     yaw=cols["heading"][others], vx=cols["velocity_x"][others], vy=cols["velocity_y"][others],
                     length=size[:, 0], width=size[:, 1])
    tracks = rows.to_tracks(num_steps, kind, integer_track_ids(names), path)
    return _scene(files, scene_id, tracks, ego_x.astype(np.float64), ego_y.astype(np.float64),
                  ego_yaw.astype(np.float64))


# --- the map -----------------------------------------------------------------------------------


def _points(path: Path, raw, what: str, min_points: int) -> np.ndarray:
    require(isinstance(raw, list), path, f"{what} as a list of {{x, y, z}} points")
    try:
        pts = np.array([[float(p["x"]), float(p["y"])] for p in raw], np.float64).reshape(-1, 2)
    except (TypeError, KeyError, ValueError):
        raise LogReadError(f"{path}: expected {what} as a list of {{x, y, z}} points") from None
    require(bool(np.isfinite(pts).all() and (np.abs(pts) < MAX_COORD_M).all()), path, f"finite points in {what}")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=-1) > 1e-6]) if len(pts) else []
    pts = pts[keep]
    require(len(pts) >= min_points, path, f"at least {min_points} distinct points in {what}")
    return pts


def midline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """The centreline (P, 2) between two boundaries (L, 2), (R, 2) of the same direction: both
    resampled to the same arc-length fractions and averaged."""
    n = max(len(left), len(right), 2)

    def at_fractions(line: np.ndarray) -> np.ndarray:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=-1))])
        f = np.linspace(0.0, s[-1], n)
        return np.stack([np.interp(f, s, line[:, 0]), np.interp(f, s, line[:, 1])], -1)

    return 0.5 * (at_fractions(left) + at_fractions(right))


def _same_direction(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether centreline b runs the same way as centreline a where they are closest."""
    i = int(np.argmin(np.linalg.norm(b[:, None] - a[None], axis=-1).min(1)))
    j = int(np.argmin(np.linalg.norm(a - b[i], axis=-1)))
    return abs(float(wrap_angle(polyline_headings(a)[j] - polyline_headings(b)[i]))) < math.pi / 2


def read_map(path: Path) -> tuple[MapData, frozenset[int]]:
    """The vector map at `path` and the ids of its driving lanes (DRIVING_LANE_TYPES).

    Neighbours are kept where they run the same direction and, for driving lanes, are driving
    lanes too (a car does not change into a bike lane); references to segments outside this
    local map are dropped."""
    with reading(path, "a JSON vector map"):
        data = json.loads(Path(path).read_text())
    require(isinstance(data, dict) and all(isinstance(data.get(k), dict) for k in
                                           ("lane_segments", "drivable_areas", "pedestrian_crossings")),
            path, "a JSON object with lane_segments, drivable_areas and pedestrian_crossings")
    raw_lanes: dict[int, dict] = {}
    geometry: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for key, seg in data["lane_segments"].items():
        require(isinstance(seg, dict) and "left_lane_boundary" in seg and "right_lane_boundary" in seg, path,
                f"lane segment {key} with left_lane_boundary and right_lane_boundary")
        with reading(path, f"lane segment {key}"):
            lane_id = int(seg.get("id", key))
        left = _points(path, seg["left_lane_boundary"], f"lane {lane_id} left boundary", 2)
        right = _points(path, seg["right_lane_boundary"], f"lane {lane_id} right boundary", 2)
        centre = (_points(path, seg["centerline"], f"lane {lane_id} centreline", 2) if seg.get("centerline")
                  else midline(left, right))
        raw_lanes[lane_id] = seg
        geometry[lane_id] = (centre, left, right)
    driving = frozenset(i for i, seg in raw_lanes.items() if seg.get("lane_type", "VEHICLE") in DRIVING_LANE_TYPES)

    def neighbour(lane_id: int, key: str) -> int | None:
        other = raw_lanes[lane_id].get(key)
        if other is None:
            return None
        with reading(path, f"lane {lane_id} {key}"):
            other = int(other)
        if other not in geometry or (lane_id in driving and other not in driving):
            return None
        return other if _same_direction(geometry[lane_id][0], geometry[other][0]) else None

    lanes = []
    for lane_id, seg in raw_lanes.items():
        with reading(path, f"lane {lane_id} successors"):
            successors = tuple(dict.fromkeys(int(s) for s in seg.get("successors") or () if int(s) in geometry))
        centre, left, right = geometry[lane_id]
        lanes.append(Lane(lane_id, centre, left, right, successors, neighbour(lane_id, "left_neighbor_id"),
                          neighbour(lane_id, "right_neighbor_id"), None, bool(seg.get("is_intersection", False))))
    areas = []
    for key, area in data["drivable_areas"].items():
        require(isinstance(area, dict), path, f"drivable area {key} as an object")
        pts = _points(path, area.get("area_boundary"), f"drivable area {key} boundary", 3)
        areas.append(pts[:-1] if len(pts) > 3 and np.allclose(pts[0], pts[-1]) else pts)
    crossings = []
    for key, cross in data["pedestrian_crossings"].items():
        require(isinstance(cross, dict), path, f"pedestrian crossing {key} as an object")
        edge1 = _points(path, cross.get("edge1"), f"pedestrian crossing {key} edge1", 2)
        edge2 = _points(path, cross.get("edge2"), f"pedestrian crossing {key} edge2", 2)
        crossings.append(np.concatenate([edge1, edge2[::-1]]))
    with reading(path, "a map the scene model accepts"):
        return MapData(tuple(lanes), tuple(crossings), tuple(areas)), driving


# --- the route ---------------------------------------------------------------------------------


def driving_map(map_data: MapData, driving: frozenset[int]) -> MapData:
    """The map's driving lanes only, their references to other lanes dropped."""
    lanes = []
    for lane in map_data.lanes:
        if lane.id not in driving:
            continue
        keep = lambda ref: ref if ref in driving else None
        lanes.append(Lane(lane.id, lane.centreline, lane.left_boundary, lane.right_boundary,
                          tuple(s for s in lane.successors if s in driving), keep(lane.left_neighbour),
                          keep(lane.right_neighbour), lane.light_id, lane.is_intersection))
    return MapData(tuple(lanes))


def _connect(network: LaneNetwork, a: int, b: int, max_depth: int = 4) -> list[int] | None:
    """Lanes strictly between a and b along successors (breadth first), or None if b is not
    reached within max_depth lanes; [] when b follows a directly or is its neighbour."""
    lane = network.raw[a]
    if b in lane.successors or b in (lane.left_neighbour, lane.right_neighbour):
        return []
    frontier = [[s] for s in lane.successors]
    for _ in range(max_depth):
        nxt = []
        for path in frontier:
            last = network.raw[path[-1]]
            if b in last.successors or b in (last.left_neighbour, last.right_neighbour):
                return path
            nxt += [path + [s] for s in last.successors if s not in path]
        frontier = nxt
    return None


def match_route(map_data: MapData, driving: frozenset[int], ego: EgoTrack) -> Route | None:
    """The lanes the ego drove along, in order, joined through successors where the matching
    skipped one, and continued ROUTE_AHEAD_M past the log's end; None without driving lanes
    near the ego's path."""
    from planner_core.sources.synthetic.world import route_polyline

    sub = driving_map(map_data, driving)
    if not sub.lanes:
        return None
    network = LaneNetwork(sub)
    matched: list[int] = []
    for t in range(ego.x.shape[0]):
        lane = network.locate(float(ego.x[t]), float(ego.y[t]), float(ego.yaw[t]), frozenset(matched[-1:]))
        if lane is not None:
            matched.append(lane)
    if not matched:
        return None
    runs: list[list[int]] = []  # [lane, steps]
    for lane in matched:
        if runs and runs[-1][0] == lane:
            runs[-1][1] += 1
        else:
            runs.append([lane, 1])
    ids = [lane for lane, steps in runs if steps >= ROUTE_MIN_STEPS] or [max(runs, key=lambda r: r[1])[0]]
    ids = list(dict.fromkeys(ids))  # a lane left and re-entered counts once
    route = [ids[0]]
    for b in ids[1:]:
        between = _connect(network, route[-1], b)
        route += (between or []) + [b]
    ahead = network.continuation(route[-1], tuple(route), ROUTE_AHEAD_M)
    route += [lane for lane in ahead[ahead.index(route[-1]) + 1:] if lane not in route]
    return Route(tuple(route), route_polyline(network, tuple(route)))


# --- the scene ---------------------------------------------------------------------------------


def _scene(files: Av2Files, scene_id: str, tracks: Tracks, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> Scene:
    check_plausible_motion(x, y, np.ones(len(x), bool), files.poses or files.tracks, "the ego")
    x, y, yaw = smoothed_ego_path(x, y, wrap_angle(yaw))
    ego = EgoTrack(x, y, yaw, speed_along(x, y, LOG_DT_S), EGO_LENGTH_M, EGO_WIDTH_M)
    map_data, driving = read_map(files.map)
    route = match_route(map_data, driving, ego)
    notes = (NO_LIGHTS_NOTE,) + (() if route is not None else
                                 ("no driving lane near the ego's path: no route, route metrics unavailable (NaN)",))
    lights = np.zeros((len(x), 0), np.int8)
    return Scene(scene_id, SOURCE, None, LOG_DT_S, map_data, tracks, ego, route, lights, notes)


def load_av2_scene(folder: Path, scene_id: str | None = None) -> Scene:
    """The AV2 sensor log or scenario in `folder` as a Scene (see the module docstring)."""
    folder = Path(folder).expanduser()
    scene_id = scene_id or f"av2:{folder}"
    existing_path(folder, scene_id)
    files = find_files(folder)
    return _sensor_scene(files, scene_id) if files.layout is Layout.SENSOR else _scenario_scene(files, scene_id)


def describe(folder: Path) -> str:
    """One line on the AV2 folder: its layout, steps, agents, lanes."""
    scene = load_av2_scene(folder)
    return (f"{find_files(Path(folder).expanduser()).layout.value}: {scene.num_steps} steps "
            f"({scene.duration_s:.1f} s), {scene.agents.num_agents} tracks, {len(scene.map.lanes)} lanes, "
            f"route of {len(scene.route.lane_ids) if scene.route else 0} lanes")
