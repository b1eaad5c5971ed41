"""Discrete findings over a rollout: collisions (typed front / side / rear, at fault or not, as
nuPlan types them) and red-light violations."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from planner_core.metrics.rollout import Rollout
from planner_core.metrics.series import STOPPED_SPEED_MPS
from planner_core.world.geometry import (
    boxes_overlap,
    heading_near,
    points_in_polygon,
    segments_cross,
    wrap_angle,
)
from planner_core.world.scene import LightState, Scene


class CollisionType(enum.Enum):
    FRONT = "front"
    SIDE = "side"
    REAR = "rear"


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
    if r.agents.valid.shape[1] == 0:
        return ()
    ego = r.ego_corners()
    agents = r.agent_corners()
    overlap = boxes_overlap(ego[:, None], agents) & r.agents.valid  # (K, N)
    out = []
    for j in np.flatnonzero(overlap.any(0)):
        k = int(np.argmax(overlap[:, j]))
        kind = collision_type(ego[k], agents[k, j], (r.x[k], r.y[k], r.yaw[k]), (r.length, r.width))
        at_fault = bool(kind is not CollisionType.REAR and r.speed[k] >= STOPPED_SPEED_MPS)
        out.append(Collision(k, int(r.t[k]), int(r.agents.track_ids[j]), kind, at_fault))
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
