"""Driving metrics of a closed-loop rollout, its events, and the pass/fail verdict per scene.

Everything here is a pure function of a `Rollout` (the simulated ego and the agents it drove
among, as arrays over the K closed-loop steps) and the `Scene` it came from (map, route, lights,
the ego's log). Per-step metrics return a `Series`: values (K,) and a validity mask (K,) that is
False where the metric is undefined (no map, no route, no agent in view). They are registered by
name in `STEP_METRICS`.

Conventions follow nuPlan and L5Kit where the issue names them: collisions are typed front /
side / rear by the side of the ego that overlaps the agent most, at fault unless rear or the ego
stands still, counted once per agent; the closed-loop score multiplies (no at-fault collision,
drivable-area compliance, making progress) into a weighted mean of (progress, time to
collision, comfort).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from planner_core.world.geometry import box_corners, boxes_overlap, points_in_polygon, project_to_polyline, wrap_angle
from planner_core.world.scene import Category, LightState, Scene

OFF_ROAD_TOLERANCE_M = 0.3
OFF_ROUTE_DISTANCE_M = 4.0
STUCK_SPEED_MPS = 0.5
STUCK_DURATION_S = 5.0
GOAL_JUMP_M = 4.0
STOPPED_SPEED_MPS = 0.1  # an ego slower than this is not at fault in a collision (nuPlan)
TTC_HORIZON_S = 3.0
TTC_THRESHOLD_S = 0.95  # nuPlan's time-to-collision limit
MIN_PROGRESS_RATIO = 0.2  # nuPlan's "making progress" multiplier
LANE_FOLLOWING_PROGRESS = 0.8
COMFORT_SMOOTHING_STEPS = 5
# Divergence from the log: the ego more than LOG_DIVERGENCE_M from its logged pose (same log step)
# for more than LOG_DIVERGENCE_S. 8 m is about two car lengths behind or two lanes beside where the
# log drove, past which the log-replayed agents were recorded around a different ego; 2 s lets a
# nudge or a brief hesitation pass. L5Kit's closed-loop validators allow 30 m from the logged pose
# but also only 4 m from the logged path; the one time-aligned bound here sits between the two.
# It is a failure only where no map can judge the ego's path (map_checks_unavailable).
LOG_DIVERGENCE_M = 8.0
LOG_DIVERGENCE_S = 2.0


@dataclass(frozen=True)
class ComfortLimits:
    """nuPlan's comfort bounds (ego_is_comfortable)."""

    min_lon_accel_mps2: float = -4.05
    max_lon_accel_mps2: float = 2.40
    max_abs_lat_accel_mps2: float = 4.89
    max_abs_yaw_rate_rps: float = 0.95
    max_abs_yaw_accel_rps2: float = 1.93
    max_abs_lon_jerk_mps3: float = 4.13


@dataclass(frozen=True)
class ScoreWeights:
    """Weights of the nuPlan-style score's weighted terms."""

    progress: float = 5.0
    ttc: float = 5.0
    comfort: float = 2.0

    def __post_init__(self) -> None:
        if min(self.progress, self.ttc, self.comfort) < 0 or self.progress + self.ttc + self.comfort <= 0:
            raise ValueError(f"score weights must be >= 0 with a positive sum, got {self}")


# --------------------------------------------------------------------------------------------
# Events
# --------------------------------------------------------------------------------------------


class EventKind(enum.Enum):
    COLLISION = "collision"
    OFF_ROAD = "off_road"
    OFF_ROUTE = "off_route"
    RED_LIGHT = "red_light"
    STUCK = "stuck"
    GOAL_JUMP = "goal_jump"
    PLANNER_FAULT = "planner_fault"
    DIVERGED_FROM_LOG = "diverged_from_log"


class EventLevel(enum.Enum):
    INFO = "info"
    WARN = "warn"
    ERROR = "error"


@dataclass(frozen=True)
class Event:
    """Something that happened at log step `t`; `message` is one line; `agent_id` is the track
    id of the agent involved, where one is."""

    kind: EventKind
    t: int
    level: EventLevel
    message: str
    agent_id: int | None = None

    def __post_init__(self) -> None:
        if "\n" in self.message:
            raise ValueError(f"event message must be one line, got {self.message!r}")

    def __str__(self) -> str:
        return f"[{self.kind.value}] step {self.t}: {self.message}"


class CollisionType(enum.Enum):
    FRONT = "front"
    SIDE = "side"
    REAR = "rear"


# --------------------------------------------------------------------------------------------
# The rollout
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Rollout:
    """A closed-loop run as arrays over its K steps.

    t (K,) int64 log steps; ego x, y, yaw, speed (K,) float64; ego size in metres. Agents as
    driven in the run (the log, or the reactive simulation): (K, N) float64 x, y, yaw, vx, vy,
    length, width, (K, N) bool valid; agent_kind (N,) int8; agent_ids (N,) int64. goal_world
    (K, 2) where the planner named a goal (goal_valid (K,) bool); planner_fault (K,) bool.
    """

    t: np.ndarray
    dt: float
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    length: float
    width: float
    agent_x: np.ndarray
    agent_y: np.ndarray
    agent_yaw: np.ndarray
    agent_vx: np.ndarray
    agent_vy: np.ndarray
    agent_length: np.ndarray
    agent_width: np.ndarray
    agent_valid: np.ndarray
    agent_kind: np.ndarray
    agent_ids: np.ndarray
    goal_world: np.ndarray
    goal_valid: np.ndarray
    planner_fault: np.ndarray

    def __post_init__(self) -> None:
        k = self.t.shape
        for name in ("x", "y", "yaw", "speed", "goal_valid", "planner_fault"):
            if getattr(self, name).shape != k:
                raise ValueError(f"rollout {name} must be shaped {k}, got {getattr(self, name).shape}")
        shape = self.agent_valid.shape
        if shape[0] != k[0]:
            raise ValueError(f"rollout agents have {shape[0]} steps, ego has {k[0]}")
        for name in ("agent_x", "agent_y", "agent_yaw", "agent_vx", "agent_vy", "agent_length", "agent_width"):
            if getattr(self, name).shape != shape:
                raise ValueError(f"rollout {name} must be shaped {shape}, got {getattr(self, name).shape}")
        if self.goal_world.shape != k + (2,):
            raise ValueError(f"rollout goal_world must be shaped {k + (2,)}, got {self.goal_world.shape}")

    @property
    def num_steps(self) -> int:
        return int(self.t.shape[0])

    @classmethod
    def from_log_agents(cls, scene: Scene, t: np.ndarray, x, y, yaw, speed, goal_world=None, goal_valid=None,
                        planner_fault=None) -> Rollout:
        """A rollout whose agents are the scene's logged ones at steps t."""
        t = np.asarray(t, dtype=np.int64)
        a = scene.agents
        k = len(t)
        return cls(
            t=t, dt=scene.dt, x=np.asarray(x, float), y=np.asarray(y, float), yaw=np.asarray(yaw, float),
            speed=np.asarray(speed, float), length=scene.ego.length, width=scene.ego.width,
            agent_x=a.x[t], agent_y=a.y[t], agent_yaw=a.yaw[t], agent_vx=a.vx[t], agent_vy=a.vy[t],
            agent_length=a.length[t], agent_width=a.width[t], agent_valid=a.valid[t], agent_kind=a.kind,
            agent_ids=a.track_ids,
            goal_world=np.zeros((k, 2)) if goal_world is None else np.asarray(goal_world, float),
            goal_valid=np.zeros(k, bool) if goal_valid is None else np.asarray(goal_valid, bool),
            planner_fault=np.zeros(k, bool) if planner_fault is None else np.asarray(planner_fault, bool),
        )

    @classmethod
    def of_log(cls, scene: Scene, t: np.ndarray) -> Rollout:
        """The logged ego itself at steps t, as a rollout."""
        t = np.asarray(t, dtype=np.int64)
        e = scene.ego
        return cls.from_log_agents(scene, t, e.x[t], e.y[t], e.yaw[t], e.speed[t])

    def ego_corners(self) -> np.ndarray:
        """(K, 4, 2) FL, RL, RR, FR."""
        return box_corners(self.x, self.y, self.yaw, self.length, self.width)

    def agent_corners(self) -> np.ndarray:
        """(K, N, 4, 2)."""
        return box_corners(self.agent_x, self.agent_y, self.agent_yaw, self.agent_length, self.agent_width)

    def front_bumper(self) -> np.ndarray:
        """(K, 2) the middle of the ego's front edge."""
        h = self.length / 2.0
        return np.stack([self.x + h * np.cos(self.yaw), self.y + h * np.sin(self.yaw)], -1)


@dataclass(frozen=True)
class Series:
    """A per-step metric: values (K,) float64, valid (K,) bool."""

    values: np.ndarray
    valid: np.ndarray


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------


def distance_outside_polygons(points: np.ndarray, polygons: tuple[np.ndarray, ...]) -> np.ndarray:
    """How far points (M, 2) lie outside the union of polygons (0 inside any of them). (M,)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    inside = np.zeros(len(points), bool)
    dist = np.full(len(points), np.inf)
    for poly in polygons:
        inside |= points_in_polygon(points, poly)
    outside = np.flatnonzero(~inside)
    for poly in polygons if len(outside) else ():
        a, b = poly, np.roll(poly, -1, axis=0)
        ab = b - a  # (V, 2)
        ap = points[outside, None, :] - a[None]  # (M', V, 2)
        u = np.clip((ap * ab).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(ap - u[..., None] * ab, axis=-1).min(-1)
        dist[outside] = np.minimum(dist[outside], d)
    return np.where(inside, 0.0, dist)


def segments_cross(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Whether segments p0-p1 (K, 2) cross the segment q0-q1 (2,), touching included. (K,)."""

    def orient(a, b, c):
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])

    d1, d2 = orient(q0, q1, p0), orient(q0, q1, p1)
    d3, d4 = orient(p0, p1, q0), orient(p0, p1, q1)
    return (d1 * d2 <= 0) & (d3 * d4 <= 0) & ~((d1 == 0) & (d2 == 0))


def _smoothed(values: np.ndarray, steps: int) -> np.ndarray:
    """Centred moving average with the ends reflected, so a constant stays constant."""
    if steps <= 1 or len(values) < steps:
        return values
    pad = steps // 2
    padded = np.pad(values, pad, mode="edge")
    return np.convolve(padded, np.ones(steps) / steps, mode="valid")[: len(values)]


def _run_steps(mask: np.ndarray) -> np.ndarray:
    """(K,) int: for how many steps in a row, up to and including each, `mask` (K,) has held."""
    index = np.arange(len(mask))
    last_break = np.maximum.accumulate(np.where(mask, -1, index))
    return np.where(mask, index - last_break, 0)


def _derivative(values: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Backward difference (K,) and its validity (the first step has none)."""
    out = np.zeros_like(values)
    out[1:] = np.diff(values) / dt
    valid = np.ones(len(values), bool)
    valid[:1] = False
    return out, valid


# --------------------------------------------------------------------------------------------
# Per-step metrics, registered by name
# --------------------------------------------------------------------------------------------

StepMetricFn = Callable[[Scene, Rollout], Series]
STEP_METRICS: dict[str, StepMetricFn] = {}


def step_metric(name: str) -> Callable[[StepMetricFn], StepMetricFn]:
    def register(fn: StepMetricFn) -> StepMetricFn:
        if name in STEP_METRICS:
            raise ValueError(f"step metric {name!r} is registered twice")
        STEP_METRICS[name] = fn
        return fn

    return register


class UnknownMetricError(ValueError):
    """A metric name that is not registered."""


def compute_metric(name: str, scene: Scene, rollout: Rollout) -> Series:
    try:
        fn = STEP_METRICS[name]
    except KeyError:
        raise UnknownMetricError(f"unknown metric {name!r}; valid metrics: {', '.join(STEP_METRICS)}") from None
    return fn(scene, rollout)


@step_metric("speed_mps")
def speed(scene: Scene, r: Rollout) -> Series:
    return Series(r.speed.copy(), np.ones(r.num_steps, bool))


@step_metric("accel_mps2")
def acceleration(scene: Scene, r: Rollout) -> Series:
    return Series(*_derivative(r.speed, r.dt))


@step_metric("jerk_mps3")
def jerk(scene: Scene, r: Rollout) -> Series:
    accel, valid = _derivative(r.speed, r.dt)
    out, valid2 = _derivative(accel, r.dt)
    return Series(out, valid2 & np.concatenate([[False], valid[:-1]]))


@step_metric("yaw_rate_rps")
def yaw_rate(scene: Scene, r: Rollout) -> Series:
    out = np.zeros(r.num_steps)
    out[1:] = wrap_angle(np.diff(r.yaw)) / r.dt
    valid = np.ones(r.num_steps, bool)
    valid[:1] = False
    return Series(out, valid)


@step_metric("lat_accel_mps2")
def lateral_acceleration(scene: Scene, r: Rollout) -> Series:
    rate = yaw_rate(scene, r)
    return Series(rate.values * r.speed, rate.valid)


@step_metric("min_agent_distance_m")
def min_agent_distance(scene: Scene, r: Rollout) -> Series:
    """Distance between the ego's centre and the nearest valid agent's centre, minus nothing:
    a centre distance, cheap and monotone with clearance (box gaps are in `collisions`)."""
    d = np.hypot(r.agent_x - r.x[:, None], r.agent_y - r.y[:, None])
    d = np.where(r.agent_valid, d, np.inf)
    out = d.min(1) if d.shape[1] else np.full(r.num_steps, np.inf)
    return Series(np.where(np.isfinite(out), out, 0.0), np.isfinite(out))


@step_metric("ttc_s")
def time_to_collision(scene: Scene, r: Rollout) -> Series:
    """Time until the ego's box overlaps an agent's, both at constant velocity, up to
    TTC_HORIZON_S; valid where the ego moves and a collision lies within the horizon (else the
    value is the horizon itself and valid stays True: "no collision in sight"). Agents already
    overlapping are left to `collisions`."""
    k, n = r.agent_valid.shape
    out = np.full(k, TTC_HORIZON_S)
    valid = r.speed > STOPPED_SPEED_MPS
    if n == 0:
        return Series(out, valid)
    # only agents that could come near within the horizon
    reach = (r.speed[:, None] + np.hypot(r.agent_vx, r.agent_vy)) * TTC_HORIZON_S + r.length + r.agent_length + 1.0
    near = r.agent_valid & (np.hypot(r.agent_x - r.x[:, None], r.agent_y - r.y[:, None]) < reach)
    cols = np.flatnonzero(near.any(0))
    if len(cols) == 0:
        return Series(out, valid)
    if len(cols) < n:
        r = _columns(r, cols)
    taus = np.arange(1, round(TTC_HORIZON_S / r.dt) + 1) * r.dt  # (H,)
    ex = r.x[:, None] + np.cos(r.yaw)[:, None] * r.speed[:, None] * taus  # (K, H)
    ey = r.y[:, None] + np.sin(r.yaw)[:, None] * r.speed[:, None] * taus
    ax = r.agent_x[:, None, :] + r.agent_vx[:, None, :] * taus[None, :, None]  # (K, H, N)
    ay = r.agent_y[:, None, :] + r.agent_vy[:, None, :] * taus[None, :, None]
    now = boxes_overlap(r.ego_corners()[:, None], r.agent_corners())  # (K, N)
    # as nuPlan, only collisions the ego would cause count: the agent ahead of the ego's centre then
    ahead = (np.cos(r.yaw)[:, None, None] * (ax - ex[..., None]) + np.sin(r.yaw)[:, None, None] * (ay - ey[..., None])) > 0
    # boxes whose circumscribed circles are apart cannot overlap: the box test runs on the rest only
    touching_distance = 0.5 * (np.hypot(r.length, r.width) + np.hypot(r.agent_length, r.agent_width))  # (K, N) centres
    close = np.hypot(ax - ex[..., None], ay - ey[..., None]) <= touching_distance[:, None, :] + 1e-9
    candidate = close & r.agent_valid[:, None, :] & ~now[:, None, :] & ahead  # (K, H, N)
    k_i, h_i, n_i = np.nonzero(candidate)
    hit = np.zeros_like(candidate)
    if len(k_i):
        ego = box_corners(ex[k_i, h_i], ey[k_i, h_i], r.yaw[k_i], r.length, r.width)  # (M, 4, 2)
        agents = box_corners(ax[k_i, h_i, n_i], ay[k_i, h_i, n_i], r.agent_yaw[k_i, n_i], r.agent_length[k_i, n_i],
                             r.agent_width[k_i, n_i])
        hit[k_i, h_i, n_i] = boxes_overlap(ego, agents)
    any_hit = hit.any(-1)  # (K, H)
    first = np.where(any_hit.any(-1), taus[np.argmax(any_hit, -1)], TTC_HORIZON_S)
    return Series(np.minimum(out, first), valid)


def _columns(r: Rollout, cols: np.ndarray) -> Rollout:
    """The rollout with only agents `cols`."""
    import dataclasses

    names = ("agent_x", "agent_y", "agent_yaw", "agent_vx", "agent_vy", "agent_length", "agent_width", "agent_valid")
    return dataclasses.replace(r, **{n: getattr(r, n)[:, cols] for n in names}, agent_kind=r.agent_kind[cols],
                               agent_ids=r.agent_ids[cols])


def route_frame(scene: Scene, r: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """Arc length along the route (K,) and signed lateral offset (K,) of the ego's centre."""
    return project_to_polyline(np.stack([r.x, r.y], -1), scene.route.polyline)


@step_metric("route_distance_m")
def route_distance(scene: Scene, r: Rollout) -> Series:
    if scene.route is None:
        return Series(np.zeros(r.num_steps), np.zeros(r.num_steps, bool))
    _, d = route_frame(scene, r)
    return Series(np.abs(d), np.ones(r.num_steps, bool))


@step_metric("progress_m")
def progress(scene: Scene, r: Rollout) -> Series:
    """Distance along the route since the first step."""
    if scene.route is None:
        return Series(np.zeros(r.num_steps), np.zeros(r.num_steps, bool))
    s, _ = route_frame(scene, r)
    return Series(s - s[0], np.ones(r.num_steps, bool))


@step_metric("off_road_m")
def off_road_distance(scene: Scene, r: Rollout) -> Series:
    """How far the ego's worst corner lies outside the drivable area."""
    if not scene.map.drivable_areas:
        return Series(np.zeros(r.num_steps), np.zeros(r.num_steps, bool))
    corners = r.ego_corners().reshape(-1, 2)
    out = distance_outside_polygons(corners, scene.map.drivable_areas).reshape(r.num_steps, 4).max(-1)
    return Series(out, np.ones(r.num_steps, bool))


@step_metric("stuck_s")
def stuck_time(scene: Scene, r: Rollout) -> Series:
    """How long the ego has been under STUCK_SPEED_MPS while its log moved."""
    log_moving = scene.ego.speed[r.t] >= STUCK_SPEED_MPS
    slow = (r.speed < STUCK_SPEED_MPS) & log_moving
    steps = np.zeros(r.num_steps)
    run = 0
    for k in range(r.num_steps):
        run = run + 1 if slow[k] else 0
        steps[k] = run
    return Series(steps * r.dt, np.ones(r.num_steps, bool))


@step_metric("log_distance_m")
def log_distance(scene: Scene, r: Rollout) -> Series:
    """Distance between the ego's centre and the logged ego's at the same log step."""
    return Series(np.hypot(r.x - scene.ego.x[r.t], r.y - scene.ego.y[r.t]), np.ones(r.num_steps, bool))


def divergence_steps(dt: float) -> int:
    """The steps of LOG_DIVERGENCE_S: a run of more than these far from the log has diverged."""
    return round(LOG_DIVERGENCE_S / dt)


@step_metric("diverged_s")
def diverged_time(scene: Scene, r: Rollout) -> Series:
    """How long the ego has been more than LOG_DIVERGENCE_M from its logged pose, without a break."""
    far = log_distance(scene, r).values > LOG_DIVERGENCE_M
    return Series(_run_steps(far) * r.dt, np.ones(r.num_steps, bool))


def map_checks_unavailable(scene: Scene) -> bool:
    """Neither the off-road nor the route check can judge the ego's path: the scene has no
    drivable area and no route (a Lyft log without its semantic map)."""
    return not scene.map.drivable_areas and scene.route is None


@step_metric("goal_jump_m")
def goal_jump(scene: Scene, r: Rollout) -> Series:
    """How far the chosen goal moved (world frame) since the previous step."""
    out = np.zeros(r.num_steps)
    out[1:] = np.linalg.norm(np.diff(r.goal_world, axis=0), axis=-1)
    valid = np.concatenate([[False], r.goal_valid[1:] & r.goal_valid[:-1]])
    return Series(np.where(valid, out, 0.0), valid)


# --------------------------------------------------------------------------------------------
# Discrete findings: collisions, red lights
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Collision:
    """The first step k (index into the rollout) the ego overlapped agent `agent_id`."""

    k: int
    t: int
    agent_id: int
    type: CollisionType
    at_fault: bool


def _edge_samples(corners: np.ndarray, n: int = 9) -> dict[CollisionType, np.ndarray]:
    """Points along the ego's front, rear and side edges (corners (4, 2): FL, RL, RR, FR)."""
    fl, rl, rr, fr = corners
    u = np.linspace(0.0, 1.0, n)[:, None]
    line = lambda a, b: a + u * (b - a)
    return {CollisionType.FRONT: line(fl, fr), CollisionType.REAR: line(rl, rr),
            CollisionType.SIDE: np.concatenate([line(fl, rl), line(fr, rr)])}


def collision_type(ego_corners: np.ndarray, agent_corners: np.ndarray, ego_pose: tuple[float, float, float],
                   ego_size: tuple[float, float]) -> CollisionType:
    """Which side of the ego overlaps the agent most: the edge with the largest share of its
    length inside the agent's box; if no edge reaches inside (an agent corner pokes through),
    the side the agent's centre lies towards, scaled by the ego's half sizes."""
    shares = {kind: float(points_in_polygon(pts, agent_corners).mean()) for kind, pts in _edge_samples(ego_corners).items()}
    shares[CollisionType.SIDE] *= 2.0  # two edges sampled: compare one edge's share
    best = max(shares, key=shares.get)
    if shares[best] > 0.0:
        return best
    x, y, yaw = ego_pose
    c = agent_corners.mean(0)
    dx, dy = c[0] - x, c[1] - y
    lon = (math.cos(yaw) * dx + math.sin(yaw) * dy) / (ego_size[0] / 2.0)
    lat = (-math.sin(yaw) * dx + math.cos(yaw) * dy) / (ego_size[1] / 2.0)
    if abs(lat) > abs(lon):
        return CollisionType.SIDE
    return CollisionType.FRONT if lon > 0 else CollisionType.REAR


def collisions(r: Rollout) -> tuple[Collision, ...]:
    """Every agent the ego overlaps, once, at the first step it does."""
    if r.agent_valid.shape[1] == 0:
        return ()
    ego = r.ego_corners()
    agents = r.agent_corners()
    overlap = boxes_overlap(ego[:, None], agents) & r.agent_valid  # (K, N)
    out = []
    for j in np.flatnonzero(overlap.any(0)):
        k = int(np.argmax(overlap[:, j]))
        kind = collision_type(ego[k], agents[k, j], (r.x[k], r.y[k], r.yaw[k]), (r.length, r.width))
        at_fault = bool(kind is not CollisionType.REAR and r.speed[k] >= STOPPED_SPEED_MPS)
        out.append(Collision(k, int(r.t[k]), int(r.agent_ids[j]), kind, at_fault))
    return tuple(sorted(out, key=lambda c: (c.k, c.agent_id)))


@dataclass(frozen=True)
class RedLightViolation:
    k: int
    t: int
    lane_id: int
    light_id: int


def red_light_violations(scene: Scene, r: Rollout) -> tuple[RedLightViolation, ...]:
    """Steps at which the ego's front bumper crossed a signalised stop line, in its lane's
    direction, while that light was red."""
    bumper = r.front_bumper()
    out = []
    if r.num_steps < 2:
        return ()
    lanes = scene.map.lanes_by_id
    for stop in scene.map.stop_lines:
        if stop.light_id is None:
            continue
        crossed = segments_cross(bumper[:-1], bumper[1:], stop.points[0], stop.points[1])
        lane = lanes[stop.lane_id].centreline
        _, lane_heading = heading_near(lane, stop.points.mean(0))
        along = np.cos(wrap_angle(r.yaw[1:] - lane_heading)) > 0.0
        red = scene.light_states[r.t[1:], stop.light_id] == LightState.RED
        for k in np.flatnonzero(crossed & along & red):
            out.append(RedLightViolation(int(k) + 1, int(r.t[k + 1]), stop.lane_id, stop.light_id))
    return tuple(sorted(out, key=lambda v: v.k))


def heading_near(polyline: np.ndarray, point: np.ndarray) -> tuple[int, float]:
    """(j, heading): the segment j of `polyline` (V, 2) that starts at (or, at the end, just
    before) its vertex nearest `point`, and that segment's heading (rad)."""
    i = int(np.argmin(np.linalg.norm(polyline - point, axis=-1)))
    j = min(i, len(polyline) - 2)
    d = polyline[j + 1] - polyline[j]
    return j, float(math.atan2(d[1], d[0]))


# --------------------------------------------------------------------------------------------
# Online: metrics and events of each step as the run goes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepMetrics:
    """Metrics of one step; NaN where undefined (see the per-step Series' validity)."""

    speed_mps: float
    accel_mps2: float
    jerk_mps3: float
    yaw_rate_rps: float
    lat_accel_mps2: float
    min_agent_distance_m: float
    ttc_s: float
    route_distance_m: float
    progress_m: float
    off_road_m: float
    stuck_s: float
    goal_jump_m: float
    log_distance_m: float
    diverged_s: float


@dataclass(frozen=True)
class MonitorState:
    """What the online monitor carries from step to step: the route position at the start, the
    time stuck and diverged from the log so far, the agents already collided with, and which
    conditions hold now."""

    start_s: float | None = None
    stuck_steps: int = 0
    collided: frozenset[int] = frozenset()
    off_road: bool = False
    off_route: bool = False
    diverged_steps: int = 0


WINDOW_STEPS = 3  # enough for jerk (two differences)


def monitor_step(scene: Scene, window: Rollout, state: MonitorState,
                 fault_message: str | None = None) -> tuple[StepMetrics, tuple[Event, ...], MonitorState]:
    """Metrics and events of the last step of `window` (the run's last <= WINDOW_STEPS steps),
    given the state after the step before. Pure: the same inputs give the same outputs. Events
    mark onsets (a collision once per agent, off-road when it begins, ...), at the step they
    happen; the scene's verdict (`evaluate_rollout`) uses the same primitives over the whole run."""
    k = window.num_steps - 1
    t = int(window.t[k])
    local = {name: compute_metric(name, scene, window)
             for name in ("speed_mps", "accel_mps2", "jerk_mps3", "yaw_rate_rps", "lat_accel_mps2",
                          "min_agent_distance_m", "route_distance_m", "goal_jump_m", "log_distance_m")}
    local["off_road_m"] = _padded(off_road_distance(scene, _tail(window, 1)), k)
    last = window.t[k:k + 1]
    ttc = time_to_collision(scene, _tail(window, 1))

    def value(s: Series, i: int = k) -> float:
        return float(s.values[i]) if s.valid[i] else math.nan

    start_s, progress_m = state.start_s, math.nan
    if scene.route is not None:
        s_now = float(route_frame(scene, _tail(window, 1))[0][0])
        start_s = s_now if start_s is None else start_s
        progress_m = s_now - start_s
    log_moving = scene.ego.speed[last[0]] >= STUCK_SPEED_MPS
    stuck_steps = state.stuck_steps + 1 if (window.speed[k] < STUCK_SPEED_MPS and log_moving) else 0
    stuck_s = stuck_steps * window.dt
    log_distance_m = value(local["log_distance_m"])
    diverged_steps = state.diverged_steps + 1 if log_distance_m > LOG_DIVERGENCE_M else 0

    metrics = StepMetrics(
        speed_mps=value(local["speed_mps"]), accel_mps2=value(local["accel_mps2"]), jerk_mps3=value(local["jerk_mps3"]),
        yaw_rate_rps=value(local["yaw_rate_rps"]), lat_accel_mps2=value(local["lat_accel_mps2"]),
        min_agent_distance_m=value(local["min_agent_distance_m"]), ttc_s=value(ttc, 0),
        route_distance_m=value(local["route_distance_m"]), progress_m=progress_m, off_road_m=value(local["off_road_m"]),
        stuck_s=stuck_s, goal_jump_m=value(local["goal_jump_m"]), log_distance_m=log_distance_m,
        diverged_s=diverged_steps * window.dt,
    )

    events: list[Event] = []
    if window.planner_fault[k]:
        events.append(Event(EventKind.PLANNER_FAULT, t, EventLevel.ERROR, fault_message or "planner fault: the ego brakes"))
    collided = set(state.collided)
    for c in collisions(_tail(window, 1)):
        if c.agent_id not in collided:
            collided.add(c.agent_id)
            fault = "at fault" if c.at_fault else "not at fault"
            events.append(Event(EventKind.COLLISION, t, EventLevel.ERROR,
                                f"{c.type.value} collision with agent {c.agent_id} ({fault})", c.agent_id))
    off_road = metrics.off_road_m > OFF_ROAD_TOLERANCE_M  # NaN compares False
    if off_road and not state.off_road:
        events.append(Event(EventKind.OFF_ROAD, t, EventLevel.ERROR,
                            f"ego {metrics.off_road_m:.2f} m outside the drivable area"))
    off_route = metrics.route_distance_m > OFF_ROUTE_DISTANCE_M
    if off_route and not state.off_route:
        events.append(Event(EventKind.OFF_ROUTE, t, EventLevel.ERROR, f"ego {metrics.route_distance_m:.1f} m from the route"))
    if stuck_s > STUCK_DURATION_S >= state.stuck_steps * window.dt:
        events.append(Event(EventKind.STUCK, t, EventLevel.WARN, f"ego stopped for {stuck_s:.1f} s while the log moves"))
    if k >= 1:
        for v in red_light_violations(scene, _tail(window, 2)):
            events.append(Event(EventKind.RED_LIGHT, t, EventLevel.ERROR,
                                f"crossed the stop line of lane {v.lane_id} at red (light {v.light_id})"))
    if metrics.goal_jump_m > GOAL_JUMP_M:
        events.append(Event(EventKind.GOAL_JUMP, t, EventLevel.WARN, f"goal moved {metrics.goal_jump_m:.1f} m since the last step"))
    if diverged_steps == divergence_steps(window.dt) + 1:
        events.append(_divergence_event(scene, t, log_distance_m, diverged_steps * window.dt))
    new_state = MonitorState(start_s, stuck_steps, frozenset(collided), bool(off_road), bool(off_route),
                             diverged_steps)
    return metrics, tuple(events), new_state


def _divergence_event(scene: Scene, t: int, distance_m: float, duration_s: float) -> Event:
    """A warning; an error where no map can judge the path, since the verdict then fails it."""
    counts = map_checks_unavailable(scene)
    return Event(EventKind.DIVERGED_FROM_LOG, t, EventLevel.ERROR if counts else EventLevel.WARN,
                 f"ego {distance_m:.1f} m from its logged pose, more than {LOG_DIVERGENCE_M:g} m for {duration_s:.1f} s"
                 + ("; no map to judge its path by, so a failure" if counts else ""))


def rollout_events(scene: Scene, r: Rollout, fault_messages: dict[int, str] | None = None) -> tuple[Event, ...]:
    """Every event of a whole rollout, as the online monitor reports them step by step."""
    state = MonitorState()
    out: list[Event] = []
    for k in range(r.num_steps):
        window = _tail(_head(r, k + 1), WINDOW_STEPS)
        _, events, state = monitor_step(scene, window, state, (fault_messages or {}).get(int(r.t[k])))
        out.extend(events)
    return tuple(out)


def _head(r: Rollout, n: int) -> Rollout:
    import dataclasses

    per_step = ("t", "x", "y", "yaw", "speed", "agent_x", "agent_y", "agent_yaw", "agent_vx", "agent_vy", "agent_length",
                "agent_width", "agent_valid", "goal_world", "goal_valid", "planner_fault")
    return dataclasses.replace(r, **{name: getattr(r, name)[:n] for name in per_step})


def _padded(s: Series, k: int) -> Series:
    """A one-step Series placed at index k of a window (earlier steps invalid)."""
    values = np.zeros(k + 1)
    valid = np.zeros(k + 1, bool)
    values[k], valid[k] = s.values[0], s.valid[0]
    return Series(values, valid)


def _tail(r: Rollout, n: int) -> Rollout:
    """The last n steps of a rollout."""
    sl = slice(max(r.num_steps - n, 0), None)
    return Rollout(
        t=r.t[sl], dt=r.dt, x=r.x[sl], y=r.y[sl], yaw=r.yaw[sl], speed=r.speed[sl], length=r.length, width=r.width,
        agent_x=r.agent_x[sl], agent_y=r.agent_y[sl], agent_yaw=r.agent_yaw[sl], agent_vx=r.agent_vx[sl],
        agent_vy=r.agent_vy[sl], agent_length=r.agent_length[sl], agent_width=r.agent_width[sl],
        agent_valid=r.agent_valid[sl], agent_kind=r.agent_kind, agent_ids=r.agent_ids, goal_world=r.goal_world[sl],
        goal_valid=r.goal_valid[sl], planner_fault=r.planner_fault[sl],
    )


# --------------------------------------------------------------------------------------------
# The scene's verdict
# --------------------------------------------------------------------------------------------


class FailReason(enum.Enum):
    AT_FAULT_COLLISION = "at_fault_collision"
    OFF_ROAD = "off_road"
    OFF_ROUTE = "off_route"
    RED_LIGHT = "red_light"
    PLANNER_FAULT = "planner_fault"
    INSUFFICIENT_PROGRESS = "insufficient_progress"
    NOT_IN_TARGET_LANE = "not_in_target_lane"
    NO_JUNCTION_EXIT = "no_junction_exit"
    NOT_PAST_OBSTACLE = "not_past_obstacle"
    STUCK = "stuck"
    DIVERGED_FROM_LOG = "diverged_from_log"


@dataclass(frozen=True)
class Failure:
    reason: FailReason
    t: int  # log step it happened at (the last step for end-of-scene rules)
    message: str


@dataclass(frozen=True)
class SceneResult:
    """The verdict on one rollout: pass/fail with reasons, event counts, the score and its parts.

    Metrics that need a map are unavailable, not zero, on a scene without one (a real log with
    no semantic map): the progress fields are NaN when the scene has no route, and
    `drivable_compliant` is None when its map has no drivable area. The score then counts them
    as met (it rates what can be measured)."""

    scene_id: str
    category: Category | None
    passed: bool
    failures: tuple[Failure, ...]
    collisions: tuple[Collision, ...]
    num_red_lights: int
    num_planner_faults: int
    progress_m: float
    log_progress_m: float
    progress_ratio: float
    min_ttc_s: float
    comfortable: bool
    drivable_compliant: bool | None
    score: float

    @property
    def num_collisions(self) -> int:
        return len(self.collisions)

    @property
    def num_at_fault_collisions(self) -> int:
        return sum(c.at_fault for c in self.collisions)

    @property
    def num_rear_collisions(self) -> int:
        return sum(c.type is CollisionType.REAR for c in self.collisions)


def comfort_ok(r: Rollout, limits: ComfortLimits = ComfortLimits()) -> bool:
    """nuPlan's comfort test on speed and yaw smoothed over COMFORT_SMOOTHING_STEPS."""
    if r.num_steps < 3:
        return True
    speed_s = _smoothed(r.speed, COMFORT_SMOOTHING_STEPS)
    yaw_s = _smoothed(np.unwrap(r.yaw), COMFORT_SMOOTHING_STEPS)
    acc = np.diff(speed_s) / r.dt
    jerk_ = np.diff(acc) / r.dt
    rate = np.diff(yaw_s) / r.dt
    yaw_acc = np.diff(rate) / r.dt
    lat = rate * speed_s[1:]
    return bool(
        (acc >= limits.min_lon_accel_mps2).all() and (acc <= limits.max_lon_accel_mps2).all()
        and (np.abs(lat) <= limits.max_abs_lat_accel_mps2).all()
        and (np.abs(rate) <= limits.max_abs_yaw_rate_rps).all()
        and (np.abs(yaw_acc) <= limits.max_abs_yaw_accel_rps2).all()
        and (np.abs(jerk_) <= limits.max_abs_lon_jerk_mps3).all()
    )


def progress_ratio(ego_progress_m: float, log_progress_m: float) -> float:
    """The ego's route progress against the log's, in [0, 1]; a log that barely moves (< 1 m)
    asks for nothing more than not falling behind it."""
    if log_progress_m < 1.0:
        return 1.0 if ego_progress_m >= log_progress_m - 1.0 else 0.0
    return float(np.clip(ego_progress_m / log_progress_m, 0.0, 1.0))


def closed_loop_score(at_fault_collision: bool, drivable_compliant: bool, ratio: float, min_ttc_s: float,
                      comfortable: bool, weights: ScoreWeights = ScoreWeights()) -> float:
    """nuPlan-style: product of multipliers times the weighted mean of the scored terms."""
    multiplier = float(not at_fault_collision) * float(drivable_compliant) * float(ratio >= MIN_PROGRESS_RATIO)
    terms = weights.progress * ratio + weights.ttc * float(min_ttc_s >= TTC_THRESHOLD_S) + weights.comfort * float(comfortable)
    return multiplier * terms / (weights.progress + weights.ttc + weights.comfort)


def _route_index(scene: Scene, network, x: float, y: float, yaw: float) -> int:
    """Index in the route of the lane the pose drives in; -1 off the route."""
    route = scene.route.lane_ids
    lane = network.locate(x, y, yaw, frozenset(route))
    return route.index(lane) if lane in route else -1


def _target_lane_index(scene: Scene) -> int | None:
    """Index of the first route lane after the route's last step into a neighbour lane."""
    lanes = scene.map.lanes_by_id
    ids = scene.route.lane_ids
    last = None
    for i in range(len(ids) - 1):
        lane = lanes[ids[i]]
        if ids[i + 1] in (lane.left_neighbour, lane.right_neighbour):
            last = i + 1
    return last


def _exit_index(scene: Scene) -> int | None:
    """Index of the first route lane after the route's last junction lane."""
    lanes = scene.map.lanes_by_id
    ids = scene.route.lane_ids
    junction = [i for i, lane_id in enumerate(ids) if lanes[lane_id].is_intersection]
    return min(junction[-1] + 1, len(ids) - 1) if junction else None


def _obstacle(scene: Scene, r: Rollout) -> int | None:
    """Column of the parked or slow vehicle a flexibility scene is about: the nearest vehicle
    ahead of the ego on its route, within a lane width of it, at the first step, slower on
    average than half the ego's logged top speed. None if there is none."""
    s_ego, _ = route_frame(scene, r)
    a = scene.agents
    valid0 = r.agent_valid[0]
    if not valid0.any():
        return None
    pts = np.stack([r.agent_x[0], r.agent_y[0]], -1)
    s, d = project_to_polyline(pts, scene.route.polyline)
    mean_speed = np.array([np.hypot(a.vx[a.valid[:, j], j], a.vy[a.valid[:, j], j]).mean() if a.valid[:, j].any() else 0.0
                           for j in range(a.num_agents)])
    slow = mean_speed < 0.5 * float(scene.ego.speed.max())
    candidates = valid0 & (s > s_ego[0]) & (np.abs(d) < 3.5) & slow & (a.kind == 0)
    if not candidates.any():
        return None
    return int(np.flatnonzero(candidates)[np.argmin(np.where(candidates, s, np.inf)[candidates])])


def _past(scene: Scene, r: Rollout, j: int) -> bool:
    """Whether the ego's rear is ahead of agent j's front along the route at the last step."""
    s_ego, _ = project_to_polyline(np.array([[r.x[-1], r.y[-1]]]), scene.route.polyline)
    last = np.flatnonzero(r.agent_valid[:, j])
    if len(last) == 0:
        return True
    k = last[-1]
    s_a, _ = project_to_polyline(np.array([[r.agent_x[k, j], r.agent_y[k, j]]]), scene.route.polyline)
    return bool(s_ego[0] - r.length / 2.0 > s_a[0] + r.agent_length[k, j] / 2.0)


def evaluate_rollout(scene: Scene, r: Rollout, fault_messages: dict[int, str] | None = None,
                     weights: ScoreWeights = ScoreWeights()) -> SceneResult:
    """Pass/fail with reasons, counts and the score. Rules for every scene: no at-fault
    collision, off-road, off-route, red-light violation or planner fault, and where no map can
    judge the path (map_checks_unavailable) no divergence from the log; then per category:
    lane following needs LANE_FOLLOWING_PROGRESS of the log's progress; lane changing the target
    lane by the end; intersection the exit by the route's lane; flexibility to be past the parked
    or slow vehicle and never stuck. The end-of-scene rules ask for what the log achieved: a log
    that never reaches the exit (a long red) does not ask the ego to."""
    failures: list[Failure] = []
    last_t = int(r.t[-1])
    cols = collisions(r)
    for c in cols:
        if c.at_fault:
            failures.append(Failure(FailReason.AT_FAULT_COLLISION, c.t, f"{c.type.value} collision with agent {c.agent_id}"))
    off_road = off_road_distance(scene, r)
    over = off_road.valid & (off_road.values > OFF_ROAD_TOLERANCE_M)
    if over.any():
        k = int(np.argmax(over))
        failures.append(Failure(FailReason.OFF_ROAD, int(r.t[k]), f"{off_road.values[k]:.2f} m outside the drivable area"))
    reds = red_light_violations(scene, r)
    for v in reds:
        failures.append(Failure(FailReason.RED_LIGHT, v.t, f"crossed the stop line of lane {v.lane_id} at red"))
    if r.planner_fault.any():
        k = int(np.argmax(r.planner_fault))
        msg = (fault_messages or {}).get(int(r.t[k]), "planner fault")
        failures.append(Failure(FailReason.PLANNER_FAULT, int(r.t[k]), f"{int(r.planner_fault.sum())} faulty plans, first: {msg}"))
    failures += _divergence_failures(scene, r)

    log = Rollout.of_log(scene, r.t)
    ego_progress = log_progress = 0.0
    if scene.route is not None:
        dist = route_distance(scene, r)
        off = dist.values > OFF_ROUTE_DISTANCE_M
        if off.any():
            k = int(np.argmax(off))
            failures.append(Failure(FailReason.OFF_ROUTE, int(r.t[k]), f"{dist.values[k]:.1f} m from the route"))
        ego_progress = float(progress(scene, r).values[-1])
        log_progress = float(progress(scene, log).values[-1])
    ratio = progress_ratio(ego_progress, log_progress) if scene.route is not None else 1.0
    failures += _category_failures(scene, r, log, ratio, last_t)

    ttc = time_to_collision(scene, r)
    min_ttc = float(ttc.values[ttc.valid].min()) if ttc.valid.any() else TTC_HORIZON_S
    comfortable = comfort_ok(r)
    compliant = not over.any()
    score = closed_loop_score(any(c.at_fault for c in cols), compliant, ratio, min_ttc, comfortable, weights)
    failures.sort(key=lambda f: f.t)
    if scene.route is None:  # unavailable, not zero
        ego_progress = log_progress = ratio = math.nan
    return SceneResult(
        scene_id=scene.id, category=scene.category, passed=not failures, failures=tuple(failures), collisions=cols,
        num_red_lights=len(reds), num_planner_faults=int(r.planner_fault.sum()), progress_m=ego_progress,
        log_progress_m=log_progress, progress_ratio=ratio, min_ttc_s=min_ttc, comfortable=comfortable,
        drivable_compliant=compliant if off_road.valid.any() else None, score=score,
    )


def _divergence_failures(scene: Scene, r: Rollout) -> list[Failure]:
    """Diverged from the log (see LOG_DIVERGENCE_M), where no map check can see it."""
    if not map_checks_unavailable(scene):
        return []
    distance = log_distance(scene, r).values
    over = _run_steps(distance > LOG_DIVERGENCE_M) > divergence_steps(r.dt)
    if not over.any():
        return []
    k = int(np.argmax(over))
    return [Failure(FailReason.DIVERGED_FROM_LOG, int(r.t[k]),
                    f"{distance[k]:.1f} m from the logged ego, more than {LOG_DIVERGENCE_M:g} m for over "
                    f"{LOG_DIVERGENCE_S:g} s, and no map to judge its path by")]


def _category_failures(scene: Scene, r: Rollout, log: Rollout, ratio: float, last_t: int) -> list[Failure]:
    cat = scene.category
    if scene.route is None or cat is None:
        return []
    out: list[Failure] = []
    if cat is Category.LANE_FOLLOWING and ratio < LANE_FOLLOWING_PROGRESS:
        out.append(Failure(FailReason.INSUFFICIENT_PROGRESS, last_t,
                           f"progress {ratio:.0%} of the log's, needs {LANE_FOLLOWING_PROGRESS:.0%}"))
    if cat in (Category.LANE_CHANGING, Category.INTERSECTION) and scene.map.lanes:
        from planner_core.simulation.expert import LaneNetwork  # lane lookup, shared with the expert

        network = LaneNetwork(scene.map)
        need = _target_lane_index(scene) if cat is Category.LANE_CHANGING else _exit_index(scene)
        if need is not None:
            ego_i = _route_index(scene, network, r.x[-1], r.y[-1], r.yaw[-1])
            log_i = _route_index(scene, network, log.x[-1], log.y[-1], log.yaw[-1])
            need = min(need, max(log_i, 0))
            if ego_i < need:
                reason = FailReason.NOT_IN_TARGET_LANE if cat is Category.LANE_CHANGING else FailReason.NO_JUNCTION_EXIT
                lane = scene.route.lane_ids[need]
                where = "off the route" if ego_i < 0 else f"on route lane {scene.route.lane_ids[ego_i]}"
                out.append(Failure(reason, last_t, f"ends {where}, needs lane {lane}"))
    if cat is Category.FLEXIBILITY:
        j = _obstacle(scene, r)
        if j is not None and _past(scene, log, j) and not _past(scene, r, j):
            out.append(Failure(FailReason.NOT_PAST_OBSTACLE, last_t, f"not past agent {int(r.agent_ids[j])} by the end"))
        stuck = stuck_time(scene, r)
        if (stuck.values > STUCK_DURATION_S).any():
            k = int(np.argmax(stuck.values > STUCK_DURATION_S))
            out.append(Failure(FailReason.STUCK, int(r.t[k]), f"stopped over {STUCK_DURATION_S:.0f} s while the log moves"))
    return out
