"""Per-step metrics of a rollout, each a `Series` (values and validity over the run's steps),
registered by name in `STEP_METRICS`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from planner_core.map.route import in_route_neighbour_lane
from planner_core.metrics.rollout import Rollout
from planner_core.world.geometry import (
    box_corners,
    boxes_overlap,
    distance_outside_polygons,
    project_to_polyline,
    wrap_angle,
)
from planner_core.world.scene import Scene

OFF_ROAD_TOLERANCE_M = 0.3
OFF_ROUTE_DISTANCE_M = 4.0
STUCK_SPEED_MPS = 0.5
STUCK_DURATION_S = 5.0
GOAL_JUMP_M = 4.0
STOPPED_SPEED_MPS = 0.1  # an ego slower than this is not at fault in a collision (nuPlan)
TTC_HORIZON_S = 3.0


# Divergence from the log: the ego more than LOG_DIVERGENCE_M from its logged pose (same log step)
# for more than LOG_DIVERGENCE_S. 8 m is about two car lengths behind or two lanes beside where the
# log drove, past which the log-replayed agents were recorded around a different ego; 2 s lets a
# nudge or a brief hesitation pass. L5Kit's closed-loop validators allow 30 m from the logged pose
# but also only 4 m from the logged path; the one time-aligned bound here sits between the two.
# It is a failure only where no map can judge the ego's path (map_checks_unavailable).
LOG_DIVERGENCE_M = 8.0
LOG_DIVERGENCE_S = 2.0


@dataclass(frozen=True)
class Series:
    """A per-step metric: values (K,) float64, valid (K,) bool."""

    values: np.ndarray
    valid: np.ndarray


def smoothed(values: np.ndarray, steps: int) -> np.ndarray:
    """Centred moving average with the ends reflected, so a constant stays constant."""
    if steps <= 1 or len(values) < steps:
        return values
    pad = steps // 2
    padded = np.pad(values, pad, mode="edge")
    return np.convolve(padded, np.ones(steps) / steps, mode="valid")[: len(values)]


def run_lengths(mask: np.ndarray) -> np.ndarray:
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
    d = np.hypot(r.agents.x - r.x[:, None], r.agents.y - r.y[:, None])
    d = np.where(r.agents.valid, d, np.inf)
    out = d.min(1) if d.shape[1] else np.full(r.num_steps, np.inf)
    return Series(np.where(np.isfinite(out), out, 0.0), np.isfinite(out))


@step_metric("ttc_s")
def time_to_collision(scene: Scene, r: Rollout) -> Series:
    """Time until the ego's box overlaps an agent's, both at constant velocity, up to
    TTC_HORIZON_S; valid where the ego moves and a collision lies within the horizon (else the
    value is the horizon itself and valid stays True: "no collision in sight"). Agents already
    overlapping are left to `collisions`."""
    k, n = r.agents.valid.shape
    out = np.full(k, TTC_HORIZON_S)
    valid = r.speed > STOPPED_SPEED_MPS
    if n == 0:
        return Series(out, valid)
    # only agents that could come near within the horizon
    reach = (r.speed[:, None] + np.hypot(r.agents.vx, r.agents.vy)) * TTC_HORIZON_S + r.length + r.agents.length + 1.0
    near = r.agents.valid & (np.hypot(r.agents.x - r.x[:, None], r.agents.y - r.y[:, None]) < reach)
    cols = np.flatnonzero(near.any(0))
    if len(cols) == 0:
        return Series(out, valid)
    if len(cols) < n:
        r = r.with_agents(cols)
    taus = np.arange(1, round(TTC_HORIZON_S / r.dt) + 1) * r.dt  # (H,)
    ex = r.x[:, None] + np.cos(r.yaw)[:, None] * r.speed[:, None] * taus  # (K, H)
    ey = r.y[:, None] + np.sin(r.yaw)[:, None] * r.speed[:, None] * taus
    ax = r.agents.x[:, None, :] + r.agents.vx[:, None, :] * taus[None, :, None]  # (K, H, N)
    ay = r.agents.y[:, None, :] + r.agents.vy[:, None, :] * taus[None, :, None]
    now = boxes_overlap(r.ego_corners()[:, None], r.agent_corners())  # (K, N)
    # as nuPlan, only collisions the ego would cause count: the agent ahead of the ego's centre then
    ahead = (np.cos(r.yaw)[:, None, None] * (ax - ex[..., None]) + np.sin(r.yaw)[:, None, None] * (ay - ey[..., None])) > 0
    # boxes whose circumscribed circles are apart cannot overlap: the box test runs on the rest only
    touching_distance = 0.5 * (np.hypot(r.length, r.width) + np.hypot(r.agents.length, r.agents.width))  # (K, N) centres
    close = np.hypot(ax - ex[..., None], ay - ey[..., None]) <= touching_distance[:, None, :] + 1e-9
    candidate = close & r.agents.valid[:, None, :] & ~now[:, None, :] & ahead  # (K, H, N)
    k_i, h_i, n_i = np.nonzero(candidate)
    hit = np.zeros_like(candidate)
    if len(k_i):
        ego = box_corners(ex[k_i, h_i], ey[k_i, h_i], r.yaw[k_i], r.length, r.width)  # (M, 4, 2)
        agents = box_corners(ax[k_i, h_i, n_i], ay[k_i, h_i, n_i], r.agents.yaw[k_i, n_i], r.agents.length[k_i, n_i],
                             r.agents.width[k_i, n_i])
        hit[k_i, h_i, n_i] = boxes_overlap(ego, agents)
    any_hit = hit.any(-1)  # (K, H)
    first = np.where(any_hit.any(-1), taus[np.argmax(any_hit, -1)], TTC_HORIZON_S)
    return Series(np.minimum(out, first), valid)


def route_frame(scene: Scene, r: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """Arc length along the route (K,) and signed lateral offset (K,) of the ego's centre."""
    return project_to_polyline(np.stack([r.x, r.y], -1), scene.route.polyline)


@step_metric("route_distance_m")
def route_distance(scene: Scene, r: Rollout) -> Series:
    if scene.route is None:
        return Series(np.zeros(r.num_steps), np.zeros(r.num_steps, bool))
    _, d = route_frame(scene, r)
    return Series(np.abs(d), np.ones(r.num_steps, bool))


def off_route(scene: Scene, r: Rollout) -> np.ndarray:
    """(K,) bool: the ego's centre more than OFF_ROUTE_DISTANCE_M from the route's centreline and
    outside every same-direction lane beside the route. An overtaking ego may drive anywhere in
    the lane beside its own, which the logged drive itself uses; measured from the route alone,
    hugging that lane's far line (4.0-4.4 m from the route, the ego's body inside the lane) was
    called off-route."""
    if scene.route is None:
        return np.zeros(r.num_steps, bool)
    far = route_distance(scene, r).values > OFF_ROUTE_DISTANCE_M
    if far.any():
        far[far] = ~in_route_neighbour_lane(scene, np.stack([r.x[far], r.y[far]], -1))
    return far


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
    return Series(run_lengths(far) * r.dt, np.ones(r.num_steps, bool))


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
