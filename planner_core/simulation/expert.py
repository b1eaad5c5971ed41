"""The expert driver: a rule-based planner over the generic data model (MapData, Route, agent
boxes and velocities, light states), so that it drives the ego while procedural scenes are
generated and later in closed-loop replay of any log with a map.

It reads the world through a `WorldView` (everything at the current step) and plans 2 s ahead:
- lateral: a reference lane chain (the current lane, or a neighbour it changes into) and a
  target offset from its centre (0, or a nudge around a parked car), tracked by a saturated
  second-order controller in arc length, so that lane changes take about 3-4 s;
- longitudinal: IDM against the nearest obstacle in its corridor (vehicles, pedestrians, red or
  stoppable-yellow stop lines, the end of a lane it must leave), under curvature and nudge
  speed caps.
It keeps no decision state: the current lane, a lane change in progress, a nudge under way are
all derived from the pose, so replanning from any pose gives the same behaviour.

The lanes come from planner_core.map (`LaneNetwork`, `Chain`, `footprints_on_chain`); IDM and
the lateral controller from planner_core.simulation.controls, shared with the procedural
traffic (planner_core/sources/synthetic/traffic.py).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from planner_core.map.chains import Chain, Footprints, footprints_on_chain
from planner_core.map.lanes import LaneNetwork
from planner_core.simulation.controls import (
    STOP_SHORT_M,
    IdmParams,
    LateralParams,
    agent_obstacle_corners,
    idm_accel,
    lateral_step,
    must_stop,
    smoothstep,
)
from planner_core.world.geometry import wrap_angle
from planner_core.world.scene import AgentKind, AgentStates, Route, Tracks


class ExpertError(ValueError):
    """The expert cannot drive in this world (no map, no route, ego off every lane)."""


def agents_at(tracks: Tracks, t: int) -> AgentStates:
    """The agents valid at step t of a scene's tracks."""
    return tracks.at(t).valid_only()


@dataclass(frozen=True)
class WorldView:
    """Everything the expert reads at one step. `light_states` (n_lights,) int8 LightState."""

    network: LaneNetwork
    route: Route
    ego_pose: tuple[float, float, float]
    ego_speed: float
    ego_length: float
    ego_width: float
    agents: AgentStates
    light_states: np.ndarray
    desired_speed_mps: float


class Manoeuvre(enum.Enum):
    """What the expert is doing, for logs and tests."""

    KEEP = "keep"  # follow the lane centre
    NUDGE = "nudge"  # pass a parked car within the lane
    LANE_CHANGE = "lane_change"  # move into a neighbour lane its route goes on in
    WAIT_FOR_GAP = "wait_for_gap"  # its route needs a neighbour lane, not safe yet
    OVERTAKE = "overtake"  # pass a very slow leader in a neighbour lane


@dataclass(frozen=True)
class ExpertPlan:
    """Poses (20, 3) world (x, y, yaw) at t + 0.1 s ... t + 2 s, speeds (20,), and what the
    expert decided (for logs and tests)."""

    poses: np.ndarray
    speeds: np.ndarray
    lane_id: int
    target_lane_id: int
    manoeuvre: Manoeuvre
    lateral_target_m: float


@dataclass(frozen=True)
class ExpertConfig:
    """How the expert drives: comfort limits, margins, nudge and overtake rules."""

    idm: IdmParams = field(default_factory=IdmParams)
    lateral: LateralParams = field(default_factory=LateralParams)
    horizon_steps: int = 20
    dt: float = 0.1
    max_accel_mps2: float = 2.0
    max_decel_mps2: float = 6.0
    comfort_stop_decel_mps2: float = 3.0  # stop for yellow when this suffices
    max_lateral_accel_curve_mps2: float = 2.0
    corridor_margin_m: float = 0.35  # lateral slack beyond the ego's half width for leaders
    pedestrian_margin_m: float = 1.0
    nudge_clearance_m: float = 0.5  # aimed; the requirement is >= 0.4 m
    nudge_over_line_m: float = 0.5  # how far a nudge may cross a lane line into a drivable neighbour
    nudge_speed_mps: float = 5.0
    slow_leader_ratio: float = 0.5  # overtake leaders slower than this fraction of the desired speed
    overtake_lookahead_m: float = 45.0
    lookahead_m: float = 90.0

    def __post_init__(self) -> None:
        if self.horizon_steps < 1 or self.dt <= 0:
            raise ValueError(f"expert horizon must be >= 1 step of positive dt, got {self.horizon_steps} x {self.dt}")
        if not 0 < self.slow_leader_ratio < 1:
            raise ValueError(f"slow_leader_ratio must be in (0, 1), got {self.slow_leader_ratio}")


@dataclass(frozen=True)
class _Frame:
    """The ego seen from one lane's chain: arc length, offset, d(offset)/ds, and the agents."""

    chain: Chain
    s: float
    d: float
    slope: float
    fp: Footprints


@dataclass(frozen=True)
class _Obstacle:
    gap_m: float  # from the ego's front bumper along the chain
    speed_mps: float
    min_gap_m: float
    brake_to_stop: bool = False  # a stop line: also brake at the constant deceleration it needs


class Expert:
    """Plans 2 s for the ego from a WorldView. Stateless: `reset` exists for symmetry."""

    def __init__(self, config: ExpertConfig = ExpertConfig()) -> None:
        self.config = config

    def reset(self) -> None:
        pass

    # ---------------------------------------------------------------- top level
    def plan(self, view: WorldView) -> ExpertPlan:
        net = view.network
        x, y, yaw = view.ego_pose
        route = tuple(view.route.lane_ids)
        lane = net.locate(x, y, yaw, frozenset(route))
        if lane is None:
            raise ExpertError(f"the ego at ({x:.1f}, {y:.1f}) is not near any lane of the map")
        corners = agent_obstacle_corners(view.agents)
        velocity = view.agents.velocity
        here = self._frame(view, lane, route, corners, velocity)
        target, manoeuvre = self._choose_lane(view, lane, route, here, corners, velocity)
        frame = here if target == lane else self._frame(view, target, route, corners, velocity)
        chain, s0 = frame.chain, frame.s

        d_target, caps, nudge_blocked = self._lateral_target(view, chain, s0, frame.fp, target)
        if np.any(d_target != 0.0) and manoeuvre == Manoeuvre.KEEP:
            manoeuvre = Manoeuvre.NUDGE
        grid_ds, d_plan, slope_plan = self._lateral_plan(view, s0, frame.d, frame.slope, d_target)
        obstacles = self._obstacles(view, chain, s0, frame.fp, grid_ds, d_plan, nudge_blocked)
        speeds, travelled = self._speed_plan(view, chain, s0, obstacles, caps)
        d_k = np.interp(travelled, grid_ds, d_plan)
        slope_k = np.interp(travelled, grid_ds, slope_plan)
        xy, heading = chain.pose(s0 + travelled, d_k)
        yaw_k = wrap_angle(heading + np.arctan(slope_k))
        poses = np.concatenate([xy, yaw_k[:, None]], -1)
        return ExpertPlan(poses, speeds, lane, target, manoeuvre, float(d_target[0]))

    def _frame(self, view: WorldView, lane: int, route: tuple[int, ...], corners, velocity) -> "_Frame":
        cfg = self.config
        net = view.network
        chain = net.chain(net.continuation(lane, route, cfg.lookahead_m + 60.0))
        x, y, yaw = view.ego_pose
        s, d, _ = chain.project(np.array([[x, y]]))
        s0 = float(s[0])
        slope = math.tan(float(np.clip(wrap_angle(yaw - chain.heading_at(s0)), -1.2, 1.2)))
        fp = footprints_on_chain(chain, corners, velocity, s0 - 60.0, s0 + cfg.lookahead_m)
        return _Frame(chain, s0, float(d[0]), slope, fp)

    # ---------------------------------------------------------------- lane choice
    def _choose_lane(self, view: WorldView, lane: int, route: tuple[int, ...], here: "_Frame", corners,
                     velocity) -> tuple[int, Manoeuvre]:
        net = view.network
        left, right = net.neighbours(lane)
        route_set = set(route)
        mandatory = None
        if lane in route_set:
            i = route.index(lane)
            if i + 1 < len(route) and route[i + 1] in (left, right):
                mandatory = route[i + 1]
        else:
            for n in (left, right):
                if n is not None and n in route_set:
                    mandatory = n
                    break
        lane_end = here.chain.lane_end_s(lane)
        if mandatory is None and not net.raw[lane].successors and lane_end - here.s < 120.0:
            for n in (left, right):  # the lane ends: merge into a neighbour that goes on
                if n is not None and net.raw[n].successors:
                    mandatory = n
                    break
        if mandatory is not None and lane not in route_set and lane_end - here.s > 60.0:
            # back to the route after overtaking, unless that puts us behind the slow leader again
            back = self._frame(view, mandatory, route, corners, velocity)
            if self._wants_overtake(view, mandatory, back):
                return lane, Manoeuvre.OVERTAKE
        if mandatory is not None:
            if self._gap_acceptable(view, mandatory, route, corners, velocity):
                return mandatory, Manoeuvre.LANE_CHANGE
            return lane, Manoeuvre.WAIT_FOR_GAP
        if lane in route_set and self._wants_overtake(view, lane, here):
            for n in (left, right):
                if n is not None and self._gap_acceptable(view, n, route, corners, velocity):
                    return n, Manoeuvre.OVERTAKE
        return lane, Manoeuvre.KEEP

    def _wants_overtake(self, view: WorldView, lane: int, here: "_Frame") -> bool:
        """A very slow leader close ahead in the ego's lane that cannot be nudged around, away
        from junctions (a car queued at a light is no slow leader)."""
        cfg = self.config
        fp = here.fp
        if self._junction_ahead(view, here.chain, here.s, cfg.overtake_lookahead_m + 60.0):
            return False
        half = view.ego_width / 2.0 + cfg.corridor_margin_m
        front = here.s + view.ego_length / 2.0
        ahead = fp.near & (fp.d_min < half) & (fp.d_max > -half) & (fp.s_min > front) \
            & (fp.s_min < front + cfg.overtake_lookahead_m) & (view.agents.kind == AgentKind.VEHICLE)
        if not ahead.any():
            return False
        i = int(np.flatnonzero(ahead)[np.argmin(fp.s_min[ahead])])
        if fp.speed_along[i] >= cfg.slow_leader_ratio * view.desired_speed_mps:
            return False
        if fp.speed_along[i] > 0.5:
            return True
        # a parked car we can nudge past needs no lane change
        return self._nudge_offset(view, view.network.lanes[lane].width, fp.d_min[i], fp.d_max[i], lane) is None

    def _junction_ahead(self, view: WorldView, chain: Chain, s0: float, within_m: float) -> bool:
        """Whether a junction lane or a stop line lies on the chain within `within_m` ahead."""
        net = view.network
        for lane_id, start in zip(chain.lane_ids, chain.lane_start_s):
            if start > s0 + within_m:
                break
            if chain.lane_end_s(lane_id) < s0:
                continue
            if net.raw[lane_id].is_intersection or lane_id in net.stop_lines:
                return True
        return False

    def _gap_acceptable(self, view: WorldView, target: int, route: tuple[int, ...], corners, velocity) -> bool:
        """Whether the ego may move into `target`: nothing alongside, a safe gap to the vehicle
        ahead there, and the one behind need not brake hard."""
        cfg = self.config
        net = view.network
        chain = net.chain(net.continuation(target, route, 80.0))
        s0, _, _ = chain.project(np.array(view.ego_pose[:2])[None])
        s0 = float(s0[0])
        fp = footprints_on_chain(chain, corners, velocity, s0 - 60.0, s0 + 80.0)
        half_lane = net.lanes[target].width / 2.0
        in_lane = fp.near & (fp.d_min < half_lane - 0.2) & (fp.d_max > -half_lane + 0.2)
        if not in_lane.any():
            return True
        v = view.ego_speed
        half_len = view.ego_length / 2.0
        p = cfg.idm
        for i in np.flatnonzero(in_lane):
            if fp.s_min[i] > s0 + half_len:  # ahead
                gap = fp.s_min[i] - (s0 + half_len)
                lead_v = max(fp.speed_along[i], 0.0)
                if gap < 3.0 + 0.3 * v:
                    return False
                if idm_accel(v, view.desired_speed_mps, gap, lead_v, p) < -2.0:
                    return False
            elif fp.s_max[i] < s0 - half_len:  # behind
                gap = (s0 - half_len) - fp.s_max[i]
                fol_v = max(fp.speed_along[i], 0.0)
                if gap < 3.0 + 0.5 * fol_v:
                    return False
                if float(idm_accel(fol_v, fol_v + 1.0, gap, v, p)) < -2.0:
                    return False
            else:
                return False  # alongside
        return True

    # ---------------------------------------------------------------- lateral
    def _nudge_offset(self, view: WorldView, lane_width: float, d_min: float, d_max: float, lane: int) -> float | None:
        """Offset from the lane centre that passes a box spanning [d_min, d_max] with the
        clearance, or None if it cannot be done within the lane (plus a little over a line
        into a drivable neighbour)."""
        cfg = self.config
        half_w = view.ego_width / 2.0
        left, right = view.network.neighbours(lane)
        centre = 0.5 * (d_min + d_max)
        if centre < 0:  # obstacle on the right: pass on its left
            offset = d_max + cfg.nudge_clearance_m + half_w
            room = lane_width / 2.0 - half_w + (cfg.nudge_over_line_m if left is not None else 0.2)
        else:
            offset = d_min - cfg.nudge_clearance_m - half_w
            room = lane_width / 2.0 - half_w + (cfg.nudge_over_line_m if right is not None else 0.2)
        if abs(offset) > room:
            return None
        return max(offset, 0.0) if centre < 0 else min(offset, 0.0)

    def _lateral_target(self, view: WorldView, chain: Chain, s0: float, fp: Footprints, lane: int):
        """Target offset d over a grid ahead (see _grid), speed caps [(s_from, s_to, v)], and
        the agents that block the lane (cannot be nudged)."""
        cfg = self.config
        grid = self._grid(view)
        s_grid = s0 + grid
        target = np.zeros_like(grid)
        caps: list[tuple[float, float, float]] = []
        blocked = np.zeros(view.agents.count, bool)
        half_w = view.ego_width / 2.0
        width = view.network.lanes[lane].width
        ramp = max(10.0, 1.8 * view.ego_speed)
        static = fp.near & (np.hypot(view.agents.vx, view.agents.vy) < 0.3) & (view.agents.kind != AgentKind.PEDESTRIAN)
        relevant = static & (fp.s_max > s0 - view.ego_length / 2.0 - ramp) & (fp.s_min < s0 + cfg.lookahead_m) \
            & (fp.d_min < half_w + cfg.nudge_clearance_m) & (fp.d_max > -half_w - cfg.nudge_clearance_m)
        for i in np.flatnonzero(relevant):
            offset = self._nudge_offset(view, width, fp.d_min[i], fp.d_max[i], lane)
            if offset is None:
                blocked[i] = True
                continue
            a, b = fp.s_min[i] - view.ego_length / 2.0 - 2.0, fp.s_max[i] + view.ego_length / 2.0 + 1.0
            weight = smoothstep((s_grid - (a - ramp)) / ramp) * (1.0 - smoothstep((s_grid - b) / ramp))
            target = np.where(np.abs(offset * weight) > np.abs(target), offset * weight, target)
            caps.append((a - 1.0, b, cfg.nudge_speed_mps))
        return target, caps, blocked

    def _grid(self, view: WorldView) -> np.ndarray:
        """Distances ahead (G,) at which the lateral plan is sampled."""
        near = view.ego_speed * self.config.horizon_steps * self.config.dt * 1.2 + 5.0  # where the plan's poses lie
        reach = max(near + 3.0, self.config.lookahead_m)
        return np.concatenate([np.arange(0.0, near, 2.0), np.arange(near, reach + 4.0, 4.0)])

    def _lateral_plan(self, view: WorldView, s0: float, d0: float, slope0: float, d_target: np.ndarray):
        """Lateral offset (G,) and its slope (G,) over the grid: the target plus a tracking
        error that decays from the current one."""
        grid = self._grid(view)
        target_slope = np.gradient(d_target, grid)
        error, slope = d0 - d_target[0], slope0 - target_slope[0]
        errors = np.zeros_like(grid)
        slopes = np.zeros_like(grid)
        errors[0], slopes[0] = error, slope
        v = view.ego_speed
        lat = self.config.lateral
        max_step = max(0.1 * max(max(v, 2.0) * lat.settle_time_s, lat.min_settle_m), 0.5)  # accurate integration
        for g in range(1, len(grid)):
            if abs(error) < 1e-3 and abs(slope) < 1e-4:
                break  # settled: the rest stays zero
            ds = float(grid[g] - grid[g - 1])
            n = max(1, math.ceil(ds / max_step))
            for _ in range(n):
                error, slope = lateral_step(error, slope, v, ds / n, self.config.lateral)
            errors[g], slopes[g] = error, slope
        return grid, d_target + errors, target_slope + slopes

    # ---------------------------------------------------------------- longitudinal
    def _obstacles(self, view: WorldView, chain: Chain, s0: float, fp: Footprints,
                   grid: np.ndarray, d_plan: np.ndarray, blocked: np.ndarray) -> list[_Obstacle]:
        cfg = self.config
        agents = view.agents
        front = s0 + view.ego_length / 2.0
        half = view.ego_width / 2.0
        obstacles: list[_Obstacle] = []
        # where the ego will be laterally when its front reaches the box, and when it passes it
        d_in = np.interp(np.clip(fp.s_min - front, 0.0, None), grid, d_plan) if agents.count else np.zeros(0)
        d_out = np.interp(np.clip(fp.s_max - s0 + view.ego_length / 2.0, 0.0, None), grid, d_plan) \
            if agents.count else np.zeros(0)
        is_ped = agents.kind == AgentKind.PEDESTRIAN
        margin = np.where(is_ped, cfg.pedestrian_margin_m, cfg.corridor_margin_m)
        lo = np.minimum(d_in, d_out) - half - margin
        hi = np.maximum(d_in, d_out) + half + margin
        hit = fp.near & (fp.d_max > lo) & (fp.d_min < hi) & (fp.s_max > front - 0.5)
        hit |= blocked & fp.near
        for i in np.flatnonzero(hit):
            gap = fp.s_min[i] - front
            if is_ped[i]:
                obstacles.append(_Obstacle(gap, 0.0, 2.0))
            else:
                obstacles.append(_Obstacle(gap, max(float(fp.speed_along[i]), 0.0), cfg.idm.min_gap_m))
        obstacles += self._stop_lines(view, chain, front)
        end_lane = chain.lane_ids[-1]
        if not view.network.raw[end_lane].successors and chain.length - front < cfg.lookahead_m:
            obstacles.append(_Obstacle(chain.length - front - 1.0, 0.0, 0.5))  # lane or map ends
        return obstacles

    def _stop_lines(self, view: WorldView, chain: Chain, front: float) -> list[_Obstacle]:
        out = []
        for stop_s, light_id in view.network.stops_on(chain):
            gap = stop_s - front
            if gap > self.config.lookahead_m or light_id >= len(view.light_states):
                continue
            if must_stop(int(view.light_states[light_id]), view.ego_speed, gap, self.config.comfort_stop_decel_mps2):
                out.append(_Obstacle(gap - STOP_SHORT_M, 0.0, 0.5, brake_to_stop=True))
        return out

    def _speed_plan(self, view: WorldView, chain: Chain, s0: float, obstacles: list[_Obstacle],
                    caps: list[tuple[float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
        """Speeds (K,) and distances travelled (K,) at the K plan steps."""
        cfg = self.config
        p = cfg.idm
        # speed limit along the way: curvature and nudge caps, approached with gentle braking
        s_ahead = np.arange(0.0, cfg.lookahead_m, 1.0)
        curv = np.interp(s0 + s_ahead, chain.s, chain.curvature)
        v_cap = np.sqrt(cfg.max_lateral_accel_curve_mps2 / np.maximum(curv, 1e-4))
        for a, b, vmax in caps:
            v_cap = np.where((s0 + s_ahead >= a) & (s0 + s_ahead <= b), np.minimum(v_cap, vmax), v_cap)
        rel = s_ahead[None, :] - s_ahead[:, None]  # (from, to)
        reach = np.where(rel >= -1.0, np.sqrt(v_cap[None] ** 2 + 3.0 * np.maximum(rel, 0.0)), np.inf)
        v0_at = np.minimum(reach.min(1), view.desired_speed_mps).tolist()  # desired speed a metre on, at each metre
        sqrt_ab = 2.0 * math.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2)
        v = view.ego_speed
        speeds = np.empty(cfg.horizon_steps)
        travelled = np.empty(cfg.horizon_steps)
        dist = 0.0
        for k in range(cfg.horizon_steps):
            v0 = max(v0_at[min(int(dist), len(v0_at) - 1)], 0.1)
            accel = p.max_accel_mps2 * (1.0 - (v / v0) ** p.exponent) if v <= v0 else max(v0 - v, -3.0)
            brake = 0.0
            for o in obstacles:
                gap = max(o.gap_m + o.speed_mps * k * cfg.dt - dist, 0.1)
                s_star = o.min_gap_m + max(0.0, v * p.time_headway_s + v * (v - o.speed_mps) / sqrt_ab)
                brake = max(brake, p.max_accel_mps2 * (s_star / gap) ** 2)
                if o.brake_to_stop:
                    need = v * v / (2.0 * max(o.gap_m - dist, 0.05))
                    if need > 1.0:
                        brake = max(brake, accel + 1.1 * need)
            accel = min(max(accel - brake, -cfg.max_decel_mps2), cfg.max_accel_mps2)
            v_next = max(v + accel * cfg.dt, 0.0)
            dist += 0.5 * (v + v_next) * cfg.dt
            v = v_next
            speeds[k], travelled[k] = v, dist
        return speeds, travelled
