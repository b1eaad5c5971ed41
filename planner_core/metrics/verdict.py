"""The verdict on one scene: pass or fail with every reason and its step, and the nuPlan-style
closed-loop score."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from planner_core.metrics.incidents import Collision, CollisionType, collisions, red_light_violations
from planner_core.metrics.rollout import Rollout
from planner_core.metrics.series import (
    LOG_DIVERGENCE_M,
    LOG_DIVERGENCE_S,
    OFF_ROAD_TOLERANCE_M,
    STUCK_DURATION_S,
    TTC_HORIZON_S,
    divergence_steps,
    log_distance,
    map_checks_unavailable,
    off_road_distance,
    off_route,
    progress,
    route_distance,
    route_frame,
    run_lengths,
    smoothed,
    stuck_time,
    time_to_collision,
)
from planner_core.world.geometry import project_to_polyline
from planner_core.world.scene import Category, Scene

TTC_THRESHOLD_S = 0.95  # nuPlan's time-to-collision limit
MIN_PROGRESS_RATIO = 0.2  # nuPlan's "making progress" multiplier
LANE_FOLLOWING_PROGRESS = 0.8
COMFORT_SMOOTHING_STEPS = 5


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
    speed_s = smoothed(r.speed, COMFORT_SMOOTHING_STEPS)
    yaw_s = smoothed(np.unwrap(r.yaw), COMFORT_SMOOTHING_STEPS)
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
    valid0 = r.agents.valid[0]
    if not valid0.any():
        return None
    pts = np.stack([r.agents.x[0], r.agents.y[0]], -1)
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
    last = np.flatnonzero(r.agents.valid[:, j])
    if len(last) == 0:
        return True
    k = last[-1]
    s_a, _ = project_to_polyline(np.array([[r.agents.x[k, j], r.agents.y[k, j]]]), scene.route.polyline)
    return bool(s_ego[0] - r.length / 2.0 > s_a[0] + r.agents.length[k, j] / 2.0)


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
        off = off_route(scene, r)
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
    over = run_lengths(distance > LOG_DIVERGENCE_M) > divergence_steps(r.dt)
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
        from planner_core.map.lanes import LaneNetwork  # lane lookup, shared with the expert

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
            out.append(Failure(FailReason.NOT_PAST_OBSTACLE, last_t, f"not past agent {int(r.agents.track_ids[j])} by the end"))
        stuck = stuck_time(scene, r)
        if (stuck.values > STUCK_DURATION_S).any():
            k = int(np.argmax(stuck.values > STUCK_DURATION_S))
            out.append(Failure(FailReason.STUCK, int(r.t[k]), f"stopped over {STUCK_DURATION_S:.0f} s while the log moves"))
    return out
