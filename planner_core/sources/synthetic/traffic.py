"""Driving behaviour of the procedural world's road users.

Vehicles drive along lane paths (lane ids; a neighbour step in a path is a lane change there).
Each keeps (path position, arc length s, lateral offset d from its lane centre, d's slope, speed):
- car following by IDM; the leader is the nearest box (vehicle, ego, parked car, pedestrian)
  in its corridor ahead, or a red (or stoppable yellow) stop line, or the end of a lane it
  must leave but cannot yet;
- lane changes when the path demands one, or (MOBIL) when a parallel lane is faster and the
  gap is safe; a change switches the reference lane at once and the lateral offset then
  decays over about 3-4 s, so yaw = lane heading + atan(d slope);
- the ego is a box like any other, so vehicles behind it brake for it.
Pedestrians walk their crosswalk path from their start time and pause while a vehicle stands in
the next few metres of it.

The geometry (lane chains, footprints), IDM and the lateral controller are the expert's
(planner_core/simulation/expert.py): traffic and the ego obey the same rules of motion.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from planner_core.map.chains import CHAIN_SPACING_M, WINDOW_STRIDE, chain_windows, footprints
from planner_core.map.lanes import LaneNetwork
from planner_core.simulation.controls import (
    STOP_SHORT_M,
    IdmParams,
    LateralParams,
    idm_accel,
    idm_free_accel,
    idm_interaction,
    lateral_step,
    must_stop,
    obstacle_corners,
)
from planner_core.sources.synthetic.layout import PedestrianSpawn, VehicleSpawn
from planner_core.world.geometry import box_corners, boxes_overlap, polyline_arclength, wrap_angle
from planner_core.world.scene import AgentKind

PEDESTRIAN_SIZE_M = 0.6


class TrafficError(ValueError):
    """A road user the traffic model cannot drive (e.g. a lane path that is not connected)."""


@dataclass(frozen=True)
class TrafficParams:
    """How traffic drives: IDM and lateral control as the expert's, MOBIL lane-change rules."""
    idm: IdmParams = field(default_factory=IdmParams)
    lateral: LateralParams = field(default_factory=LateralParams)
    max_accel_mps2: float = 2.0
    max_decel_mps2: float = 6.0
    comfort_stop_decel_mps2: float = 3.0
    corridor_margin_m: float = 0.35
    pedestrian_margin_m: float = 1.0
    lookahead_m: float = 70.0
    mobil_politeness: float = 0.3
    mobil_threshold_mps2: float = 0.4
    safe_decel_mps2: float = 2.0
    lane_change_cooldown_s: float = 6.0
    max_lateral_accel_curve_mps2: float = 2.0

    def __post_init__(self) -> None:
        if self.lookahead_m <= 0 or self.max_decel_mps2 <= 0 or self.max_accel_mps2 <= 0:
            raise ValueError(f"traffic parameters must be positive, got {self}")


# --------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleState:
    """One vehicle. `path[run_start:run_end]` are the successor-linked lanes of the chain it
    drives now; s and d are in that chain's frame; `active` False once it left its path."""

    path: tuple[int, ...]
    run_start: int
    run_end: int
    s: float
    d: float
    slope: float
    speed: float
    desired_speed: float
    length: float
    width: float
    may_change_lanes: bool
    active: bool = True
    since_change_s: float = 1e9

    @property
    def run(self) -> tuple[int, ...]:
        return self.path[self.run_start:self.run_end]

    @property
    def next_change(self) -> int | None:
        """Path index of the lane it must change into at the end of this run, if any."""
        return self.run_end if self.run_end < len(self.path) else None


@dataclass(frozen=True)
class PedestrianState:
    """A pedestrian `progress_m` along its path (P, 2) with cumulative arc length path_s (P,);
    present from start_s (scene seconds) until it reaches the path's end."""

    path: np.ndarray  # (P, 2)
    path_s: np.ndarray  # (P,)
    speed: float
    start_s: float
    progress_m: float = 0.0
    walking: bool = False

    @property
    def done(self) -> bool:
        return self.progress_m >= float(self.path_s[-1])


@dataclass(frozen=True)
class Box:
    """A box in the world at one step (the ego, a parked car)."""

    x: float
    y: float
    yaw: float
    speed: float
    length: float
    width: float


def _run_end(network: LaneNetwork, path: tuple[int, ...], start: int) -> int:
    end = start + 1
    while end < len(path) and path[end] in network.raw[path[end - 1]].successors:
        end += 1
    return end


def init_vehicle(network: LaneNetwork, spawn: VehicleSpawn) -> VehicleState:
    for a, b in zip(spawn.lane_path[:-1], spawn.lane_path[1:]):
        lane = network.raw[a]
        if b not in lane.successors and b not in (lane.left_neighbour, lane.right_neighbour):
            raise TrafficError(f"vehicle lane path {spawn.lane_path}: lane {b} neither follows nor neighbours lane {a}")
    path = tuple(spawn.lane_path)
    return VehicleState(path, 0, _run_end(network, path, 0), float(spawn.s0_m), 0.0, 0.0, float(spawn.speed_mps),
                        float(spawn.desired_speed_mps), float(spawn.length_m), float(spawn.width_m),
                        bool(spawn.may_change_lanes))


def init_pedestrian(spawn: PedestrianSpawn) -> PedestrianState:
    path = np.asarray(spawn.path, dtype=np.float64)
    path_s = polyline_arclength(path)
    progress = max(0.0, -spawn.start_s) * spawn.speed_mps  # a walk that began before the scene
    return PedestrianState(path, path_s, float(spawn.speed_mps), float(spawn.start_s), progress, spawn.start_s <= 0.0)


def vehicle_pose(network: LaneNetwork, v: VehicleState) -> tuple[float, float, float]:
    x, y, heading = network.chain(v.run).pose_at(v.s, v.d)
    yaw = math.remainder(heading + math.atan(v.slope), 2.0 * math.pi)
    return x, y, math.pi if yaw == -math.pi else yaw


def pedestrian_pose(p: PedestrianState) -> tuple[float, float, float, float, float]:
    """x, y, yaw, vx, vy."""
    s = min(p.progress_m, float(p.path_s[-1]))
    k = int(np.clip(np.searchsorted(p.path_s, s, side="right") - 1, 0, len(p.path) - 2))
    seg = p.path[k + 1] - p.path[k]
    t = (s - p.path_s[k]) / max(p.path_s[k + 1] - p.path_s[k], 1e-9)
    x, y = p.path[k] + t * seg
    yaw = math.atan2(seg[1], seg[0])
    v = p.speed if p.walking else 0.0
    return float(x), float(y), yaw, v * math.cos(yaw), v * math.sin(yaw)


def pedestrian_present(p: PedestrianState, time_s: float) -> bool:
    return time_s >= p.start_s - 1e-9 and not p.done


# --------------------------------------------------------------------------------------------
# The world at one step, as boxes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Occupancy:
    """All boxes at one step: corners (M, 4, 2) (pedestrians' stretched over where they walk in
    the next seconds, see planner_core.simulation.expert.obstacle_corners), velocities (M, 2), kinds (M,)
    int8, which vehicle (index into the vehicle list, -1 for others) each box is, and the
    vehicles' poses (V, 3) (NaN for inactive ones)."""

    corners: np.ndarray
    velocity: np.ndarray
    kind: np.ndarray
    vehicle_index: np.ndarray
    vehicle_poses: np.ndarray


def occupancy(network: LaneNetwork, vehicles: tuple[VehicleState, ...], others: tuple[Box, ...],
              pedestrians: tuple[PedestrianState, ...], time_s: float) -> Occupancy:
    rows: list[tuple[float, ...]] = []
    kinds, idx = [], []
    poses = np.full((len(vehicles), 3), np.nan)
    for i, v in enumerate(vehicles):
        if not v.active:
            continue
        x, y, yaw = vehicle_pose(network, v)
        poses[i] = x, y, yaw
        rows.append((x, y, yaw, v.speed * math.cos(yaw), v.speed * math.sin(yaw), v.length, v.width))
        kinds.append(AgentKind.VEHICLE); idx.append(i)
    for b in others:
        rows.append((b.x, b.y, b.yaw, b.speed * math.cos(b.yaw), b.speed * math.sin(b.yaw), b.length, b.width))
        kinds.append(AgentKind.VEHICLE); idx.append(-1)
    for p in pedestrians:
        if pedestrian_present(p, time_s):
            rows.append(pedestrian_pose(p) + (PEDESTRIAN_SIZE_M, PEDESTRIAN_SIZE_M))
            kinds.append(AgentKind.PEDESTRIAN); idx.append(-1)
    a = np.array(rows, dtype=np.float64).reshape(-1, 7)
    kind = np.array(kinds, np.int8)
    corners = obstacle_corners(*a.T, kind)
    return Occupancy(corners, a[:, 3:5].copy(), kind, np.array(idx, np.int64), poses)


# --------------------------------------------------------------------------------------------
# Vehicles
# --------------------------------------------------------------------------------------------


def _accelerations(network: LaneNetwork, vehicles: list[VehicleState], which: list[int], occ: Occupancy,
                   lights: np.ndarray, params: TrafficParams) -> tuple[np.ndarray, np.ndarray]:
    """IDM accelerations (len(which),) of vehicles on their current chains: against everything
    ahead in their corridors and red or stoppable-yellow stop lines and the end of a lane they
    have to leave (what they do), and car following alone (what MOBIL weighs). Batched."""
    if not which:
        return np.zeros(0), np.zeros(0)
    p = params.idm
    vs = [vehicles[i] for i in which]
    chains = [network.chain(v.run) for v in vs]
    s = np.array([v.s for v in vs]); d = np.array([v.d for v in vs])
    speed = np.array([v.speed for v in vs]); desired = np.array([v.desired_speed for v in vs])
    length = np.array([v.length for v in vs]); width = np.array([v.width for v in vs])
    num = int(np.ceil(params.lookahead_m / (WINDOW_STRIDE * CHAIN_SPACING_M))) + 4
    window = chain_windows(chains, s - 5.0, num)
    front = s + length / 2.0
    # curvature: approach no faster than the bends ahead allow
    ahead = window.s - s[:, None]
    v_curve = np.sqrt(params.max_lateral_accel_curve_mps2 / np.maximum(window.curvature, 1e-4))
    reach = np.where(window.valid & (ahead > -2.0) & (ahead < 40.0), np.sqrt(v_curve ** 2 + 3.0 * np.maximum(ahead, 0.0)), np.inf)
    v0 = np.minimum(desired, reach.min(1))
    accel = idm_free_accel(speed, v0, p)
    if occ.kind.size:
        fp = footprints(window, occ.corners, occ.velocity)
        is_ped = (occ.kind == AgentKind.PEDESTRIAN)[None]
        margin = np.where(is_ped, params.pedestrian_margin_m, params.corridor_margin_m)
        lo = (np.minimum(d, 0.0) - width / 2.0)[:, None] - margin
        hi = (np.maximum(d, 0.0) + width / 2.0)[:, None] + margin
        hit = fp.near & (occ.vehicle_index[None] != np.array(which)[:, None]) & (fp.d_max > lo) & (fp.d_min < hi) \
            & (fp.s_max > front[:, None] - 0.5)
        gaps = fp.s_min - front[:, None]
        lead_v = np.where(is_ped, 0.0, np.maximum(fp.speed_along, 0.0))
        s0 = np.where(is_ped, 2.0, p.min_gap_m)
        inter = idm_interaction(speed[:, None], np.where(hit, gaps, 1.0), lead_v, s0, p)
        accel = accel - np.where(hit, inter, 0.0).max(1)
    following = np.clip(accel, -params.max_decel_mps2, params.max_accel_mps2)
    for j, (v, chain) in enumerate(zip(vs, chains)):
        stop_gaps = []
        for end_s, light_id in network.stops_on(chain):
            gap = end_s - front[j]
            if gap > params.lookahead_m or light_id >= len(lights):
                continue
            if must_stop(int(lights[light_id]), v.speed, gap, params.comfort_stop_decel_mps2):
                stop_gaps.append(gap - STOP_SHORT_M)
        if v.next_change is not None:  # a lane change it has not managed yet: do not run off the lane
            stop_gaps.append(chain.length - front[j] - 2.0)
        if stop_gaps:
            gap = max(min(stop_gaps), 0.05)
            accel[j] -= float(idm_interaction(v.speed, gap, 0.0, 0.5, p))
            needed = v.speed ** 2 / (2.0 * gap)  # the constant deceleration that stops at the line
            if needed > 1.0:
                accel[j] = min(accel[j], -1.1 * needed)
    return np.clip(accel, -params.max_decel_mps2, params.max_accel_mps2), following


def _switch_run(network: LaneNetwork, v: VehicleState, path: tuple[int, ...], start: int,
                pose: tuple[float, float, float]) -> VehicleState:
    """The vehicle re-referenced to the run of `path` starting at `start` (a lane change)."""
    end = _run_end(network, path, start)
    chain = network.chain(path[start:end])
    s, d, _ = chain.project(np.array([pose[:2]]))
    heading = chain.heading_at(s[0])
    slope = math.tan(float(np.clip(wrap_angle(pose[2] - heading), -1.0, 1.0)))
    return dataclasses.replace(v, path=path, run_start=start, run_end=end, s=float(s[0]), d=float(d[0]),
                               slope=slope, since_change_s=0.0)


@dataclass(frozen=True)
class _GapResult:
    safe: bool
    accel_there: float
    follower_accel_change: float


def _gap_checks(network: LaneNetwork, vehicles: list[VehicleState], candidates: list[tuple[int, tuple[int, ...]]],
                occ: Occupancy, params: TrafficParams) -> list[_GapResult]:
    """For each (vehicle index, target run): whether moving there is safe, the vehicle's IDM
    acceleration there and the change of the new follower's acceleration (for MOBIL)."""
    if not candidates:
        return []
    p = params.idm
    # the target lanes with the lane before them, so that followers still behind it count
    chains = [network.chain(tuple(network.predecessors[run[0]][:1]) + run) for _, run in candidates]
    s = np.array([float(chain.project(occ.vehicle_poses[i, None, :2])[0][0]) for (i, _), chain in zip(candidates, chains)])
    num = int(np.ceil((50.0 + params.lookahead_m) / (WINDOW_STRIDE * CHAIN_SPACING_M))) + 1
    fp = footprints(chain_windows(chains, s - 50.0, num), occ.corners, occ.velocity)
    out = []
    for j, (i, run) in enumerate(candidates):
        v = vehicles[i]
        half_lane = network.lanes[run[0]].width / 2.0
        row = fp.row(j)
        in_lane = row.near & (occ.vehicle_index != i) & (row.d_min < half_lane - 0.2) & (row.d_max > -half_lane + 0.2)
        half = v.length / 2.0
        ahead = in_lane & (row.s_min > s[j] + half)
        behind = in_lane & (row.s_max < s[j] - half)
        if (in_lane & ~ahead & ~behind).any():
            out.append(_GapResult(False, -np.inf, -np.inf))
            continue
        lead_gap, lead_v, fol_gap, fol_v = np.inf, 0.0, np.inf, 0.0
        if ahead.any():
            k = np.flatnonzero(ahead)[np.argmin(row.s_min[ahead])]
            lead_gap, lead_v = row.s_min[k] - (s[j] + half), max(float(row.speed_along[k]), 0.0)
        if behind.any():
            k = np.flatnonzero(behind)[np.argmax(row.s_max[behind])]
            fol_gap, fol_v = (s[j] - half) - row.s_max[k], max(float(row.speed_along[k]), 0.0)
        if lead_gap < 3.0 + 0.3 * v.speed or fol_gap < 3.0 + 0.5 * fol_v:
            out.append(_GapResult(False, -np.inf, -np.inf))
            continue
        a_self = float(idm_accel(v.speed, v.desired_speed, lead_gap, lead_v, p))
        if np.isfinite(fol_gap):
            a_new = float(idm_accel(fol_v, fol_v + 1.0, fol_gap, v.speed, p))
            a_old = float(idm_accel(fol_v, fol_v + 1.0, np.inf, 0.0, p))
        else:
            a_new = a_old = 0.0
        safe = a_new > -params.safe_decel_mps2 and a_self > -params.safe_decel_mps2
        out.append(_GapResult(safe, a_self, a_new - a_old))
    return out


def _parallel_path(network: LaneNetwork, v: VehicleState, side: str) -> tuple[int, ...] | None:
    """The path one lane to the `side` of the rest of v's path, if every lane of the rest has a
    neighbour there and those neighbours follow one another."""
    if v.next_change is not None:
        return None
    out: list[int] = []
    for lane_id in v.path[v.run_start:]:
        lane = network.raw[lane_id]
        n = lane.left_neighbour if side == "left" else lane.right_neighbour
        if n is None or (out and n not in network.raw[out[-1]].successors):
            return None
        out.append(n)
    return tuple(out)


def step_vehicles(network: LaneNetwork, vehicles: tuple[VehicleState, ...], occ: Occupancy, lights: np.ndarray,
                  step_index: int, dt: float, params: TrafficParams) -> tuple[VehicleState, ...]:
    """All vehicles 0.1 s later: a pure function of the step's occupancy and lights."""
    vehicles = list(vehicles)
    active = [i for i, v in enumerate(vehicles) if v.active]
    accel_all, following_all = _accelerations(network, vehicles, active, occ, lights, params)
    accel, following = dict(zip(active, accel_all)), dict(zip(active, following_all))
    # lane changes: demanded by the path, or (MOBIL, each vehicle once a second) worth it; MOBIL
    # weighs car following only: a red light is no reason to change lanes
    candidates: list[tuple[int, tuple[int, ...]]] = []
    for i in active:
        v = vehicles[i]
        if v.next_change is not None:
            # the change happens in the run's last lane, alongside the lane it changes into
            if v.s >= network.chain(v.run).offset_of(v.run[-1]):
                candidates.append((i, v.path[v.next_change:_run_end(network, v.path, v.next_change)]))
        elif (v.may_change_lanes and (step_index + i) % 10 == 0 and v.since_change_s > params.lane_change_cooldown_s
              and v.speed >= 3.0 and abs(v.d) < 0.3
              and following[i] < float(idm_free_accel(v.speed, v.desired_speed, params.idm)) - 0.3):
            for side in ("left", "right"):
                alt = _parallel_path(network, v, side)
                if alt is not None:
                    candidates.append((i, alt))
    best: dict[int, tuple[float, tuple[int, ...], bool]] = {}
    for (i, run), res in zip(candidates, _gap_checks(network, vehicles, candidates, occ, params)):
        v = vehicles[i]
        if not res.safe:
            continue
        mandatory = v.next_change is not None
        gain = np.inf if mandatory else res.accel_there - following[i] + params.mobil_politeness * res.follower_accel_change
        if (mandatory or gain > params.mobil_threshold_mps2) and (i not in best or gain > best[i][0]):
            best[i] = (gain, run, mandatory)
    changed = []
    for i, (_, run, mandatory) in best.items():
        v = vehicles[i]
        pose = tuple(occ.vehicle_poses[i])
        if mandatory:
            vehicles[i] = _switch_run(network, v, v.path, v.next_change, pose)
        else:
            vehicles[i] = _switch_run(network, v, v.path[:v.run_start] + run, v.run_start, pose)
        changed.append(i)
    accel.update(zip(changed, _accelerations(network, vehicles, changed, occ, lights, params)[0]))
    for i in active:
        vehicles[i] = _advance(network, vehicles[i], float(accel[i]), dt, params)
    return tuple(vehicles)


def _advance(network: LaneNetwork, v: VehicleState, accel: float, dt: float, params: TrafficParams) -> VehicleState:
    speed = max(v.speed + accel * dt, 0.0)
    ds = 0.5 * (v.speed + speed) * dt
    d, slope = lateral_step(v.d, v.slope, v.speed, ds, params.lateral)
    v = dataclasses.replace(v, s=v.s + ds, d=d, slope=slope, speed=speed, since_change_s=v.since_change_s + dt)
    if v.s > network.chain(v.run).length:
        if v.next_change is not None:  # forced onto the next lane at the very end
            return _switch_run(network, v, v.path, v.next_change, vehicle_pose(network, v))
        return dataclasses.replace(v, active=False)
    return v


def step_pedestrian(p: PedestrianState, time_s: float, dt: float, occ: Occupancy) -> PedestrianState:
    """Walk on from `time_s` to `time_s + dt`, pausing while a vehicle stands just ahead."""
    if p.done or time_s + dt < p.start_s:
        return p
    x, y, yaw, _, _ = pedestrian_pose(p)
    vehicles = occ.kind == AgentKind.VEHICLE
    if vehicles.any():
        ahead = box_corners(x + 1.0 * math.cos(yaw), y + 1.0 * math.sin(yaw), yaw, 1.4, PEDESTRIAN_SIZE_M)
        if boxes_overlap(ahead[None], occ.corners[vehicles], margin=0.3).any():
            return dataclasses.replace(p, walking=False)
    start = max(time_s, p.start_s)
    walked = p.speed * max(time_s + dt - start, 0.0)
    return dataclasses.replace(p, progress_m=p.progress_m + walked, walking=True)
