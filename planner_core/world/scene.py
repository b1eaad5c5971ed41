"""The data model: a driving scene, its map, its tracks, and the ego's state.

Every type is a frozen dataclass of numpy arrays, validated on construction; update with
`dataclasses.replace`. Shapes use T for time steps, N for agents, P for polyline points.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass, field

import numpy as np


class SceneError(ValueError):
    """A scene, map or track that breaks the data model's invariants."""


class AgentKind(enum.IntEnum):
    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    STATIC = 3  # cones, bollards, barriers
    UNKNOWN = 4


class LightState(enum.IntEnum):
    UNKNOWN = 0
    RED = 1
    YELLOW = 2
    GREEN = 3


class Category(enum.Enum):
    """The paper's four evaluation categories."""

    LANE_FOLLOWING = "lane_following"
    LANE_CHANGING = "lane_changing"
    INTERSECTION = "intersection"
    FLEXIBILITY = "flexibility"


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise SceneError(message)


def _check_points(name: str, points: np.ndarray, min_points: int = 2) -> None:
    _check(isinstance(points, np.ndarray), f"{name} must be a numpy array, got {type(points).__name__}")
    _check(points.ndim == 2 and points.shape[1] == 2, f"{name} must be shaped (P, 2), got {points.shape}")
    _check(points.shape[0] >= min_points, f"{name} needs at least {min_points} points, got {points.shape[0]}")
    _check(points.dtype == np.float64, f"{name} must be float64, got {points.dtype}")
    _check(bool(np.isfinite(points).all()), f"{name} has non-finite values")


@dataclass(frozen=True)
class Lane:
    """One lane: centreline and boundaries (P, 2) float64 in world metres, driving direction
    from the first point to the last. Topology by lane id."""

    id: int
    centreline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    successors: tuple[int, ...] = ()
    left_neighbour: int | None = None
    right_neighbour: int | None = None
    light_id: int | None = None  # index into Scene.light_states columns
    is_intersection: bool = False

    def __post_init__(self) -> None:
        for name in ("centreline", "left_boundary", "right_boundary"):
            _check_points(f"lane {self.id} {name}", getattr(self, name))


@dataclass(frozen=True)
class StopLine:
    """A stop line (2, 2) across `lane_id`, enforced by light `light_id` (or None: a stop sign)."""

    points: np.ndarray
    lane_id: int
    light_id: int | None = None

    def __post_init__(self) -> None:
        _check_points(f"stop line of lane {self.lane_id}", self.points)
        _check(self.points.shape[0] == 2, f"stop line must have 2 points, got {self.points.shape[0]}")


@dataclass(frozen=True)
class MapData:
    """Vector map in world metres. Polygons are (V, 2) float64, V >= 3, not closed."""

    lanes: tuple[Lane, ...] = ()
    crosswalks: tuple[np.ndarray, ...] = ()
    drivable_areas: tuple[np.ndarray, ...] = ()
    stop_lines: tuple[StopLine, ...] = ()

    def __post_init__(self) -> None:
        ids = [lane.id for lane in self.lanes]
        _check(len(set(ids)) == len(ids), "lane ids must be unique")
        known = set(ids)
        for lane in self.lanes:
            refs = list(lane.successors) + [r for r in (lane.left_neighbour, lane.right_neighbour) if r is not None]
            missing = [r for r in refs if r not in known]
            _check(not missing, f"lane {lane.id} refers to unknown lanes {missing}")
        for kind, polys in (("crosswalk", self.crosswalks), ("drivable area", self.drivable_areas)):
            for i, poly in enumerate(polys):
                _check_points(f"{kind} {i}", poly, min_points=3)
        for stop in self.stop_lines:
            _check(stop.lane_id in known, f"stop line refers to unknown lane {stop.lane_id}")

    @property
    def is_empty(self) -> bool:
        return not (self.lanes or self.crosswalks or self.drivable_areas)

    def lane(self, lane_id: int) -> Lane:
        for lane in self.lanes:
            if lane.id == lane_id:
                return lane
        raise KeyError(f"no lane {lane_id} in the map")

    @property
    def lanes_by_id(self) -> dict[int, Lane]:
        return {lane.id: lane for lane in self.lanes}


@dataclass(frozen=True)
class AgentStates:
    """The agents at one step, one row of `Tracks` (`Tracks.at(t)`): (N,) arrays x, y, yaw, vx,
    vy, length, width (float64), valid (bool), kind (int8 AgentKind), track_ids (int64). What the
    simulator, the expert and the viewers hold of the agents at a step; `valid_only()` keeps the
    agents present then."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray
    valid: np.ndarray
    kind: np.ndarray
    track_ids: np.ndarray

    FIELDS = ("x", "y", "yaw", "vx", "vy", "length", "width", "valid", "kind", "track_ids")

    def __post_init__(self) -> None:
        n = np.shape(self.x)
        for name in self.FIELDS:
            _check(np.shape(getattr(self, name)) == n and len(n) == 1,
                   f"agent states {name} must be shaped like x {n}, got {np.shape(getattr(self, name))}")

    @property
    def count(self) -> int:
        return int(self.x.shape[0])

    @property
    def velocity(self) -> np.ndarray:
        """(N, 2) world velocity."""
        return np.stack([self.vx, self.vy], -1)

    def valid_only(self) -> "AgentStates":
        """Only the agents valid at this step."""
        keep = np.asarray(self.valid, bool)
        return AgentStates(*(getattr(self, name)[keep] for name in self.FIELDS))

    @classmethod
    def empty(cls) -> "AgentStates":
        e = np.zeros(0)
        return cls(e, e, e, e, e, e, e, np.zeros(0, bool), np.zeros(0, np.int8), np.zeros(0, np.int64))


@dataclass(frozen=True)
class Tracks:
    """Agent tracks. Arrays (T, N) float64 except `valid` (T, N) bool; `kind` (N,) int8 of
    AgentKind; `track_ids` (N,) int64. Values where `valid` is False are ignored (kept finite)."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray
    valid: np.ndarray
    kind: np.ndarray
    track_ids: np.ndarray

    FLOAT_FIELDS = ("x", "y", "yaw", "vx", "vy", "length", "width")

    def __post_init__(self) -> None:
        shape = self.valid.shape
        _check(self.valid.ndim == 2, f"tracks valid must be (T, N), got {shape}")
        _check(self.valid.dtype == np.bool_, f"tracks valid must be bool, got {self.valid.dtype}")
        for name in self.FLOAT_FIELDS:
            arr = getattr(self, name)
            _check(arr.shape == shape, f"tracks {name} must be {shape}, got {arr.shape}")
            _check(arr.dtype == np.float64, f"tracks {name} must be float64, got {arr.dtype}")
            _check(bool(np.isfinite(arr[self.valid]).all()), f"tracks {name} has non-finite values where valid")
        valid = self.valid
        _check(bool((self.length[valid] > 0).all() and (self.width[valid] > 0).all()),
               "tracks need positive length and width where valid")
        _check(bool((np.abs(self.yaw[valid]) <= np.pi + 1e-9).all()), "tracks yaw must be wrapped to (-pi, pi]")
        _check(self.kind.shape == (shape[1],) and self.kind.dtype == np.int8,
               f"tracks kind must be ({shape[1]},) int8, got {self.kind.shape} {self.kind.dtype}")
        _check(bool(np.isin(self.kind, [k.value for k in AgentKind]).all()), "tracks kind has unknown values")
        _check(self.track_ids.shape == (shape[1],) and self.track_ids.dtype == np.int64,
               f"tracks track_ids must be ({shape[1]},) int64")

    @property
    def num_steps(self) -> int:
        return self.valid.shape[0]

    @property
    def num_agents(self) -> int:
        return self.valid.shape[1]

    def at(self, t: int) -> AgentStates:
        """Every agent at step t, valid or not."""
        return AgentStates(*(getattr(self, name)[t] for name in self.FLOAT_FIELDS), valid=self.valid[t],
                           kind=self.kind, track_ids=self.track_ids)

    def steps(self, index) -> "Tracks":
        """The tracks at steps `index` (a slice or an index array into the T steps)."""
        return self._part({name: getattr(self, name)[index] for name in self.FLOAT_FIELDS + ("valid",)})

    def columns(self, cols) -> "Tracks":
        """Only agents `cols` (a slice, an index array or a mask over the N agents)."""
        per_step = {name: getattr(self, name)[:, cols] for name in self.FLOAT_FIELDS + ("valid",)}
        return self._part(dict(per_step, kind=self.kind[cols], track_ids=self.track_ids[cols]))

    def _part(self, changes: dict) -> "Tracks":
        """These tracks with `changes`, a part of them, not checked again: a part of valid tracks
        is valid, and the monitor slices the run's tracks several times a step."""
        part = object.__new__(Tracks)
        for name in (f.name for f in dataclasses.fields(self)):
            object.__setattr__(part, name, changes.get(name, getattr(self, name)))
        return part

    @classmethod
    def empty(cls, num_steps: int) -> "Tracks":
        zeros = np.zeros((num_steps, 0))
        return cls(*(zeros.copy() for _ in cls.FLOAT_FIELDS), valid=np.zeros((num_steps, 0), bool),
                   kind=np.zeros(0, np.int8), track_ids=np.zeros(0, np.int64))


@dataclass(frozen=True)
class EgoTrack:
    """The ego's logged track: x, y, yaw, speed (T,) float64; its box size in metres."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    length: float = 4.8
    width: float = 1.9

    def __post_init__(self) -> None:
        n = self.x.shape
        for name in ("x", "y", "yaw", "speed"):
            arr = getattr(self, name)
            _check(arr.ndim == 1 and arr.shape == n, f"ego {name} must be shaped {n}, got {arr.shape}")
            _check(arr.dtype == np.float64, f"ego {name} must be float64, got {arr.dtype}")
            _check(bool(np.isfinite(arr).all()), f"ego {name} has non-finite values")
        _check(n[0] >= 1, "ego track is empty")
        _check(bool((np.abs(self.yaw) <= np.pi + 1e-9).all()), "ego yaw must be wrapped to (-pi, pi]")
        _check(self.length > 0 and self.width > 0, "ego needs positive length and width")

    def pose(self, t: int) -> tuple[float, float, float]:
        return float(self.x[t]), float(self.y[t]), float(self.yaw[t])


@dataclass(frozen=True)
class Route:
    """The ego's navigation route: lane ids in driving order and a polyline (P, 2) along them."""

    lane_ids: tuple[int, ...]
    polyline: np.ndarray

    def __post_init__(self) -> None:
        _check_points("route polyline", self.polyline)


@dataclass(frozen=True)
class AgentFilter:
    """Which of a log's agent rows (one per agent per frame) became tracks: `rule` in words, its
    `threshold`, and the tracks and rows kept and dropped. A track is kept where at least one of
    its rows is; it is valid at the frames whose rows are kept."""

    rule: str
    threshold: float
    tracks_kept: int
    tracks_dropped: int
    rows_kept: int
    rows_dropped: int

    def __post_init__(self) -> None:
        counts = (self.tracks_kept, self.tracks_dropped, self.rows_kept, self.rows_dropped)
        _check(all(c >= 0 for c in counts), f"agent filter counts must be >= 0, got {counts}")
        _check(self.tracks_kept <= self.rows_kept, "an agent filter keeps at least one row per kept track")


@dataclass(frozen=True)
class Scene:
    """One driving scene. `light_states` is (T, n_lights) int8 of LightState. `agent_filter`
    says how a real log's agents were filtered (None: every agent of the source is a track).
    `speed_limit_mps`: the speed limit of the scene's roads, where the source has one (the
    procedural world draws one per scene; the AV2 and Lyft maps carry none: None)."""

    id: str
    source: str
    category: Category | None
    dt: float
    map: MapData
    agents: Tracks
    ego: EgoTrack
    route: Route | None
    light_states: np.ndarray
    notes: tuple[str, ...] = field(default=())  # facts a user should know, e.g. "no semantic map"
    agent_filter: AgentFilter | None = None
    speed_limit_mps: float | None = None

    def __post_init__(self) -> None:
        t = self.ego.x.shape[0]
        _check(self.speed_limit_mps is None or (math.isfinite(self.speed_limit_mps) and self.speed_limit_mps > 0),
               f"speed_limit_mps must be positive and finite or None, got {self.speed_limit_mps!r}")
        _check(self.dt > 0, f"dt must be positive, got {self.dt}")
        _check(self.agents.num_steps == t, f"agent tracks have {self.agents.num_steps} steps, ego has {t}")
        _check(self.light_states.ndim == 2 and self.light_states.shape[0] == t,
               f"light_states must be ({t}, n_lights), got {self.light_states.shape}")
        _check(self.light_states.dtype == np.int8, f"light_states must be int8, got {self.light_states.dtype}")
        n_lights = self.light_states.shape[1]
        for lane in self.map.lanes:
            _check(lane.light_id is None or 0 <= lane.light_id < n_lights,
                   f"lane {lane.id} refers to light {lane.light_id}, scene has {n_lights}")
        if self.route is not None:
            known = {lane.id for lane in self.map.lanes}
            missing = [i for i in self.route.lane_ids if i not in known]
            _check(not missing, f"route refers to unknown lanes {missing}")

    @property
    def num_steps(self) -> int:
        return int(self.ego.x.shape[0])

    @property
    def duration_s(self) -> float:
        return (self.num_steps - 1) * self.dt

    def replace(self, **changes) -> "Scene":
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class EgoState:
    """The ego's current pose and speed, and its past poses for the raster's history channels.

    history: (H, 3) float64 of (x, y, yaw), row k the pose k+1 steps ago; history_valid (H,) bool;
    accel: the last step's acceleration in m/s2 (what a controller's jerk limit starts from).
    """

    x: float
    y: float
    yaw: float
    speed: float
    history: np.ndarray
    history_valid: np.ndarray
    accel: float = 0.0

    def __post_init__(self) -> None:
        _check(all(np.isfinite(v) for v in (self.x, self.y, self.yaw, self.speed, self.accel)),
               "ego state has non-finite values")
        _check(self.history.ndim == 2 and self.history.shape[1] == 3, f"ego history must be (H, 3), got {self.history.shape}")
        _check(self.history_valid.shape == (self.history.shape[0],) and self.history_valid.dtype == np.bool_,
               "ego history_valid must be (H,) bool")

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.yaw

    @classmethod
    def from_log(cls, ego: EgoTrack, t: int, history_steps: int, dt: float | None = None) -> "EgoState":
        """The logged ego at step t with up to `history_steps` past poses; with `dt`, its
        acceleration is the log's over the last step (0 at the log's first step)."""
        past = np.arange(t - 1, t - 1 - history_steps, -1)
        valid = past >= 0
        idx = np.clip(past, 0, None)
        history = np.stack([ego.x[idx], ego.y[idx], ego.yaw[idx]], -1) if history_steps else np.zeros((0, 3))
        accel = float(ego.speed[t] - ego.speed[t - 1]) / dt if dt and t > 0 else 0.0
        return cls(float(ego.x[t]), float(ego.y[t]), float(ego.yaw[t]), float(ego.speed[t]), history, valid, accel)

    def advanced(self, x: float, y: float, yaw: float, speed: float, accel: float = 0.0) -> "EgoState":
        """The state one step later at the given pose and speed, reached with `accel`: the
        current pose joins the history."""
        history = np.concatenate([[[self.x, self.y, self.yaw]], self.history[:-1]]) if len(self.history) else self.history
        valid = np.concatenate([[True], self.history_valid[:-1]]) if len(self.history_valid) else self.history_valid
        return EgoState(float(x), float(y), float(yaw), float(speed), history, valid, float(accel))
