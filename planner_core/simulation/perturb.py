"""Out-of-distribution starts (the paper's Table III): the ego's initial pose shifted sideways by
1-3 m and turned by 0.2-0.6 rad, the other agents' trajectories perturbed (a smooth sideways
offset and a change of pace), and unrealistic cases filtered out and counted.

`perturb(scene, start_step, history_steps, config, seed)` is a pure function of its arguments:
the same scene and seed give the same perturbation, whichever worker draws it.
"""

from __future__ import annotations

import dataclasses
import enum
import zlib
from dataclasses import dataclass

import numpy as np

from planner_core.map.route import in_route_neighbour_lane
from planner_core.metrics import OFF_ROAD_TOLERANCE_M, OFF_ROUTE_DISTANCE_M
from planner_core.world.geometry import (box_corners, boxes_overlap, distance_outside_polygons, project_to_polyline,
                                         wrap_angle)
from planner_core.world.scene import AgentKind, EgoState, Scene, Tracks


class PerturbError(ValueError):
    """Perturbation settings that make no sense."""


@dataclass(frozen=True)
class PerturbConfig:
    """Ranges drawn uniformly (each with a random sign for the ego): ego lateral shift and
    heading offset; agents' peak sideways offset and pace factor; `unavoidable_horizon_s`: a
    start from which full braking still hits an agent within this time is filtered out."""

    ego_lateral_m: tuple[float, float] = (1.0, 3.0)
    ego_heading_rad: tuple[float, float] = (0.2, 0.6)
    agent_lateral_m: float = 0.5
    agent_pace: tuple[float, float] = (0.9, 1.1)
    brake_mps2: float = 8.0
    unavoidable_horizon_s: float = 1.5
    unavoidable_off_road_s: float = 0.3  # too soon for any steering within the ego's limits (off the route too)

    def __post_init__(self) -> None:
        for name in ("ego_lateral_m", "ego_heading_rad", "agent_pace"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise PerturbError(f"{name} must be a range 0 <= low <= high, got {(lo, hi)}")
        if self.agent_lateral_m < 0 or self.brake_mps2 <= 0 or self.unavoidable_horizon_s <= 0:
            raise PerturbError(f"agent_lateral_m must be >= 0, brake and horizon positive, got {self}")


class Unrealistic(enum.Enum):
    """Why a perturbed start was filtered out."""

    START_OFF_ROAD = "start_off_road"
    START_OVERLAP = "start_overlap"
    UNAVOIDABLE_COLLISION = "unavoidable_collision"
    UNAVOIDABLE_OFF_ROAD = "unavoidable_off_road"
    UNAVOIDABLE_OFF_ROUTE = "unavoidable_off_route"
    AGENTS_OVERLAP = "agents_overlap"


@dataclass(frozen=True)
class Perturbation:
    """A perturbed scene (agents changed; the ego's log kept as the reference) and the ego's
    perturbed start state; `rejected` says why the case is unrealistic, or None."""

    scene: Scene
    start: EgoState
    lateral_m: float
    heading_rad: float
    rejected: Unrealistic | None


def seed_for(scene_id: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(scene_id.encode()), int(seed)])


def _signed(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi) * rng.choice([-1.0, 1.0]))


class HistoryRule(enum.Enum):
    """What shifting the ego does to its past poses (the raster's history channels)."""

    RIGID = "rigid"  # every past pose moves with the current one: the ego has been driving there
    FADE = "fade"  # the shift fades linearly to 0 over FADE_STEPS past poses: it has just drifted off its log


FADE_STEPS = 10


def shifted_history(history: np.ndarray, offset: np.ndarray, rule: HistoryRule,
                    fade_steps: int = FADE_STEPS) -> np.ndarray:
    """Past poses (H, 3), row k = k + 1 steps ago, moved by `offset` (dx, dy, dyaw) the current
    pose moved by: in full (RIGID), or by 1 - (k + 1) / fade_steps of it, 0 from fade_steps
    steps ago on (FADE)."""
    if rule is HistoryRule.RIGID:
        weight = np.ones(len(history))
    else:
        weight = np.clip(1.0 - np.arange(1, len(history) + 1) / fade_steps, 0.0, None)
    moved = history + weight[:, None] * offset
    moved[:, 2] = wrap_angle(moved[:, 2])
    return moved


def shift_ego(state: EgoState, lateral_m: float, heading_rad: float,
              history: HistoryRule = HistoryRule.RIGID) -> EgoState:
    """The one ego perturbation: `state` moved `lateral_m` to its left (negative: right) and
    turned by `heading_rad` (counter-clockwise), its past poses moved by `history`. The
    out-of-distribution starts and the viewer's what-if use RIGID, so that the raster shows a
    consistent past; the training augmentation uses FADE unless its AugmentConfig.perturb_history
    says RIGID (planner_core.training.samples.perturb_pose)."""
    offset = np.array([-np.sin(state.yaw) * lateral_m, np.cos(state.yaw) * lateral_m, heading_rad])
    past = shifted_history(state.history, offset, history) if len(state.history) else state.history.copy()
    return dataclasses.replace(state, x=state.x + offset[0], y=state.y + offset[1],
                               yaw=float(wrap_angle(state.yaw + heading_rad)), history=past,
                               history_valid=state.history_valid.copy())


def perturb_agents(tracks: Tracks, rng: np.random.Generator, config: PerturbConfig, dt: float) -> Tracks:
    """Each moving vehicle changes pace (its log replayed faster or slower) and drifts sideways
    along a half-sine of random sign and amplitude; other agents keep their logs."""
    x, y, yaw, vx, vy = (getattr(tracks, n).copy() for n in ("x", "y", "yaw", "vx", "vy"))
    steps = np.arange(tracks.num_steps, dtype=np.float64)
    for j in range(tracks.num_agents):
        valid = tracks.valid[:, j]
        idx = np.flatnonzero(valid)
        amp = float(rng.uniform(-config.agent_lateral_m, config.agent_lateral_m))
        pace = float(rng.uniform(*config.agent_pace))
        moving = np.hypot(tracks.vx[valid, j], tracks.vy[valid, j]).max(initial=0.0) > 0.5
        if tracks.kind[j] != AgentKind.VEHICLE or len(idx) < 2 or not moving:
            continue
        t0 = idx[0]
        warped = t0 + (idx - t0) * pace
        yaw_u = np.unwrap(tracks.yaw[idx, j])
        x[idx, j] = np.interp(warped, steps[idx], tracks.x[idx, j])
        y[idx, j] = np.interp(warped, steps[idx], tracks.y[idx, j])
        new_yaw = np.interp(warped, steps[idx], yaw_u)
        vx[idx, j] = np.interp(warped, steps[idx], tracks.vx[idx, j]) * pace
        vy[idx, j] = np.interp(warped, steps[idx], tracks.vy[idx, j]) * pace
        phase = (idx - t0) / max(idx[-1] - t0, 1)
        offset = amp * np.sin(np.pi * phase)
        x[idx, j] -= np.sin(new_yaw) * offset
        y[idx, j] += np.cos(new_yaw) * offset
        yaw[idx, j] = wrap_angle(new_yaw)
    return Tracks(x=x, y=y, yaw=yaw, vx=vx, vy=vy, length=tracks.length, width=tracks.width, valid=tracks.valid,
                  kind=tracks.kind, track_ids=tracks.track_ids)


def _agents_overlap(tracks: Tracks, from_step: int) -> bool:
    """Whether two vehicles' boxes overlap at any step from `from_step` on (they did not in the log)."""
    vehicles = np.flatnonzero(tracks.kind == AgentKind.VEHICLE)
    if len(vehicles) < 2:
        return False
    sl = (slice(from_step, None), vehicles)
    corners = box_corners(tracks.x[sl], tracks.y[sl], tracks.yaw[sl], tracks.length[sl], tracks.width[sl])  # (T, V, 4, 2)
    hit = boxes_overlap(corners[:, :, None], corners[:, None])  # (T, V, V)
    valid = tracks.valid[sl]
    hit &= valid[:, :, None] & valid[:, None, :]
    hit &= ~np.eye(len(vehicles), dtype=bool)[None]
    return bool(hit.any())


def _off_route(scene: Scene, x: float, y: float) -> bool:
    """As the verdict's off-route (`metrics.off_route`), for one point."""
    _, lateral = project_to_polyline(np.array([[x, y]]), scene.route.polyline)
    return bool(abs(lateral[0]) > OFF_ROUTE_DISTANCE_M) and not in_route_neighbour_lane(scene, np.array([[x, y]]))[0]


def _rejection(scene: Scene, start: EgoState, t0: int, config: PerturbConfig) -> Unrealistic | None:
    ego = scene.ego
    corners = box_corners(start.x, start.y, start.yaw, ego.length, ego.width)
    if scene.map.drivable_areas and distance_outside_polygons(corners, scene.map.drivable_areas).max() > OFF_ROAD_TOLERANCE_M:
        return Unrealistic.START_OFF_ROAD
    a = scene.agents
    agent_corners = box_corners(a.x[t0], a.y[t0], a.yaw[t0], a.length[t0], a.width[t0])
    if (boxes_overlap(corners[None], agent_corners, margin=0.3) & a.valid[t0]).any():
        return Unrealistic.START_OVERLAP
    # full braking straight ahead: does the ego still drive into someone (not rear-ended), or
    # off the road or its route before it could steer? (Off-route fails a run as off-road does:
    # a start 3 m off a lane-change route, turned 0.45 rad further away at 12 m/s, is 4 m off
    # within 0.2 s whatever any planner does.)
    n = round(config.unavoidable_horizon_s / scene.dt)
    n_road = round(config.unavoidable_off_road_s / scene.dt)
    if scene.route is not None and _off_route(scene, start.x, start.y):
        return Unrealistic.UNAVOIDABLE_OFF_ROUTE
    for k in range(1, min(n, scene.num_steps - 1 - t0) + 1):
        tau = k * scene.dt
        v = max(start.speed - config.brake_mps2 * tau, 0.0)
        dist = 0.5 * (start.speed + v) * tau if v > 0 else start.speed ** 2 / (2 * config.brake_mps2)
        ex, ey = start.x + np.cos(start.yaw) * dist, start.y + np.sin(start.yaw) * dist
        box = box_corners(ex, ey, start.yaw, ego.length, ego.width)
        if k <= n_road and scene.map.drivable_areas and \
                distance_outside_polygons(box, scene.map.drivable_areas).max() > OFF_ROAD_TOLERANCE_M:
            return Unrealistic.UNAVOIDABLE_OFF_ROAD
        if k <= n_road and scene.route is not None and _off_route(scene, ex, ey):
            return Unrealistic.UNAVOIDABLE_OFF_ROUTE
        t = t0 + k
        others = box_corners(a.x[t], a.y[t], a.yaw[t], a.length[t], a.width[t])
        hit = boxes_overlap(box[None], others) & a.valid[t]
        ahead = np.cos(start.yaw) * (a.x[t] - ex) + np.sin(start.yaw) * (a.y[t] - ey) > 0
        if (hit & ahead).any():
            return Unrealistic.UNAVOIDABLE_COLLISION
    if _agents_overlap(scene.agents, t0):
        return Unrealistic.AGENTS_OVERLAP
    return None


def perturb(scene: Scene, start_step: int, history_steps: int, config: PerturbConfig = PerturbConfig(),
            seed: int = 0) -> Perturbation:
    """The perturbed case for `scene` and `seed` (a pure function of both). The shift goes to the
    drawn side, or to the other one where the drawn side leaves the road or the route at once: a
    shift of up to 3 m off a two-lane road would be filtered out in a third of the scenes."""
    rng = seed_for(scene.id, seed)
    lateral = _signed(rng, config.ego_lateral_m)
    heading = _signed(rng, config.ego_heading_rad)
    perturbed = scene.replace(agents=perturb_agents(scene.agents, rng, config, scene.dt))
    # a perturbed start is a new initial state: it begins at the logged speed, not accelerating
    logged = dataclasses.replace(EgoState.from_log(scene.ego, start_step, history_steps), accel=0.0)
    start = shift_ego(logged, lateral, heading)
    rejected = _rejection(perturbed, start, start_step, config)
    if rejected in (Unrealistic.START_OFF_ROAD, Unrealistic.UNAVOIDABLE_OFF_ROAD, Unrealistic.UNAVOIDABLE_OFF_ROUTE):
        other = shift_ego(logged, -lateral, -heading)
        other_rejected = _rejection(perturbed, other, start_step, config)
        if other_rejected is None:
            return Perturbation(perturbed, other, -lateral, -heading, None)
    return Perturbation(perturbed, start, lateral, heading, rejected)
