"""Closed-loop replay: the ego follows a planner while the other agents replay their logs (or,
in the reactive mode, follow IDM along their logged paths and react to the simulated ego).

`run` yields one StepRecord per 0.1 s step, with the step's metrics and events. The scene is
never modified; the ego's state evolves by pure functions. A learned planner's plan is driven
by the shared controller (planner_core.simulation.tracker: pure pursuit and a speed profile within
acceleration, jerk and curvature limits); the reference planners (log, expert), whose plans are
feasible by construction, are landed on exactly by `step`, which moves the ego to the plan's
pose at t + 0.1 s when a kinematic bicycle can get there within its limits. `run_scene` rolls a
planner out and returns the run's arrays and its verdict (planner_core.metrics).
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from planner_core import metrics as M
from planner_core.bev.raster import Raster, Rasterizer
from planner_core.bev.targets import Target, TargetBuilder, TargetConfig, road_mask_of
from planner_core.metrics import Event, EventKind, EventLevel, Rollout, SceneResult, StepMetrics  # noqa: F401
from planner_core.models.base import NUM_WAYPOINTS, Observation, Planner, PlanOutput
from planner_core.simulation.tracker import TrackerLimits, integrate_arc, track
from planner_core.world.geometry import local_to_world, polyline_arclength, project_to_polyline, wrap_angle
from planner_core.world.scene import AgentKind, EgoState, Scene, Tracks


class SimConfigError(ValueError):
    """Replay settings that do not fit the scene."""


class EgoModel(enum.Enum):
    TRACKER = "tracker"  # the shared controller drives the plan (reference planners land on theirs, as in WAYPOINT)
    WAYPOINT = "waypoint"  # the ego lands on the plan's first pose when a kinematic bicycle can get there within its limits
    IDEAL = "ideal"  # the ego lands on the plan's first pose, whatever it is


class AgentsMode(enum.Enum):
    LOG = "log"  # other agents replay their logs (non-reactive, as in the paper)
    REACTIVE = "reactive"  # vehicles follow IDM along their logged paths, reacting to the ego


@dataclass(frozen=True)
class KinematicLimits:
    """What the ego can do in one step. Curvature is 1/m; its rate is per second (the steering
    rate); `heading_slip_rad` is how far the end heading may differ from the arc's (a planner's
    yaw is never exactly its path's); `fault_brake_mps2` is the braking on a faulty plan."""

    max_accel_mps2: float = 4.0
    max_brake_mps2: float = 8.0
    max_curvature_per_m: float = 0.3
    max_curvature_rate_per_m_s: float = 1.5
    heading_slip_rad: float = 0.08
    fault_brake_mps2: float = 4.0
    # below this step length, curvature is not measurable: 1 mm of lateral noise (real localisation)
    # makes 2 * 1 mm / d^2 of curvature, 0.8 /m at d = 5 cm but 0.05 /m at 20 cm
    min_arc_m: float = 0.2

    def __post_init__(self) -> None:
        values = (self.max_accel_mps2, self.max_brake_mps2, self.max_curvature_per_m, self.max_curvature_rate_per_m_s,
                  self.heading_slip_rad, self.fault_brake_mps2, self.min_arc_m)
        if not all(math.isfinite(v) and v > 0 for v in values):
            raise SimConfigError(f"kinematic limits must be positive and finite, got {self}")


@dataclass(frozen=True)
class SimConfig:
    """start_step: the log step the closed loop starts at (leaves room for raster history);
    num_steps: closed-loop steps, None for as many as the log allows with a 2 s future;
    catch_planner_errors: a planner that raises is recorded as a planner fault (the ego brakes)
    rather than ending the run."""

    start_step: int = 10
    num_steps: int | None = None
    history_steps: int = 10
    ego_model: EgoModel = EgoModel.TRACKER
    limits: KinematicLimits = field(default_factory=KinematicLimits)
    tracker: TrackerLimits = field(default_factory=TrackerLimits)
    agents: AgentsMode = AgentsMode.LOG
    catch_planner_errors: bool = True
    with_metrics: bool = True

    def __post_init__(self) -> None:
        if self.start_step < 0:
            raise SimConfigError(f"start step must be >= 0, got {self.start_step}")
        if self.num_steps is not None and self.num_steps < 1:
            raise SimConfigError(f"steps must be a positive number, got {self.num_steps}")
        if self.history_steps < 0:
            raise SimConfigError(f"history steps must be >= 0, got {self.history_steps}")
        if not isinstance(self.ego_model, EgoModel):
            raise SimConfigError(f"ego_model must be one of {', '.join(m.value for m in EgoModel)}, got {self.ego_model!r}")
        if not isinstance(self.agents, AgentsMode):
            raise SimConfigError(f"agents must be one of {', '.join(m.value for m in AgentsMode)}, got {self.agents!r}")
        if not isinstance(self.limits, KinematicLimits):
            raise SimConfigError(f"limits must be KinematicLimits, got {type(self.limits).__name__}")
        if not isinstance(self.tracker, TrackerLimits):
            raise SimConfigError(f"tracker must be TrackerLimits, got {type(self.tracker).__name__}")


def max_closed_loop_steps(scene: Scene, start_step: int) -> int:
    """Steps from `start_step` for which the log still reaches 2 s ahead."""
    return scene.num_steps - NUM_WAYPOINTS - start_step


def resolve_num_steps(scene: Scene, config: SimConfig) -> int:
    available = max_closed_loop_steps(scene, config.start_step)
    if available < 1:
        raise SimConfigError(
            f"scene {scene.id} has {scene.num_steps} log steps: too short to start at step "
            f"{config.start_step} with a 2 s future"
        )
    if config.num_steps is None:
        return available
    if config.num_steps > available:
        raise SimConfigError(
            f"steps must be in 1..{available} for scene {scene.id} "
            f"({scene.num_steps} log steps, starting at {config.start_step}), got {config.num_steps}"
        )
    return config.num_steps


@dataclass(frozen=True)
class StepRecord:
    """Everything about one closed-loop step. `t` indexes the scene's log. `agents` are the other
    agents as simulated at t in the reactive mode (None: they are the log's)."""

    t: int
    sim_time_s: float
    ego: EgoState
    raster: Raster | None
    plan: PlanOutput
    target: Target | None = None  # where the log reaches 2 s ahead
    metrics: StepMetrics | None = None
    events: tuple[Event, ...] = ()
    agents: AgentRows | None = None


# --------------------------------------------------------------------------------------------
# The ego's step
# --------------------------------------------------------------------------------------------


def plan_fault(plan: PlanOutput, heatmap_shape: tuple[int, int] | None = None) -> str | None:
    """Why a plan cannot be followed, or None: non-finite waypoints or speeds, speeds that are not
    one per waypoint, a non-finite goal, or a heatmap that is not finite or not (H, W) =
    `heatmap_shape` (the raster's, where known). A broken heatmap or goal makes the waypoints
    conditioned on it untrustworthy too, so every such plan is a planner fault (the ego brakes)."""
    if not np.isfinite(plan.waypoints).all():
        bad = int((~np.isfinite(plan.waypoints).all(-1)).sum())
        return f"plan has {bad} non-finite waypoints (NaN or inf); the ego brakes"
    if plan.speeds is not None:
        speeds = np.asarray(plan.speeds)
        if speeds.shape != (NUM_WAYPOINTS,):
            return f"plan has speeds of shape {speeds.shape}, expected ({NUM_WAYPOINTS},); the ego brakes"
        if not np.isfinite(speeds).all():
            return "plan has non-finite speeds (NaN or inf); the ego brakes"
    for name in ("goal_m", "goal_px"):
        goal = getattr(plan, name)
        if goal is not None and not (np.shape(goal) == (2,) and np.isfinite(goal).all()):
            return f"plan's {name} is {np.asarray(goal).tolist()!r}, not 2 finite numbers; the ego brakes"
    if plan.heatmap is not None:
        heatmap = np.asarray(plan.heatmap)
        expected = heatmap_shape if heatmap_shape is not None else heatmap.shape[:2]
        if heatmap.ndim != 2 or heatmap.shape != tuple(expected):
            return (f"plan's heatmap has shape {heatmap.shape}, expected {tuple(expected)} (the raster's); "
                    f"the ego brakes")
        finite = np.isfinite(heatmap)
        if not finite.all():
            return f"plan's heatmap has {int((~finite).sum())} non-finite pixels (NaN or inf); the ego brakes"
    return None


def current_curvature(state: EgoState, min_arc_m: float) -> float:
    """The curvature of the ego's last step, from its history; 0 when unknown or too short."""
    if len(state.history) == 0 or not state.history_valid[0]:
        return 0.0
    px, py, pyaw = state.history[0]
    arc = math.hypot(state.x - px, state.y - py)
    if arc < min_arc_m:
        return 0.0
    return float(wrap_angle(state.yaw - pyaw)) / arc


def brake(state: EgoState, dt: float, decel_mps2: float, limits: KinematicLimits | None = None) -> EgoState:
    """Brake at `decel_mps2` keeping the current curvature."""
    kappa = current_curvature(state, (limits or KinematicLimits()).min_arc_m)
    return integrate_arc(state, max(state.speed - decel_mps2 * dt, 0.0), kappa, dt)


def step(state: EgoState, plan: PlanOutput, dt: float, limits: KinematicLimits | None = None) -> EgoState:
    """The ego one step later. `limits` None: it lands on the plan's first waypoint (ideal
    tracking). Otherwise a kinematic bicycle: the ego lands on the waypoint when the step's
    acceleration, curvature (of the arc through the waypoint), steering rate and heading are
    within `limits`; else it drives the arc the limits allow towards it. A non-finite plan
    brakes. Pure: neither `state` nor `plan` is changed."""
    if plan_fault(plan) is not None:
        return brake(state, dt, (limits or KinematicLimits()).fault_brake_mps2, limits)
    wx, wy, wyaw = (float(v) for v in plan.waypoints[0])
    dist = math.hypot(wx, wy)
    speed_next = float(plan.speeds[0]) if plan.speeds is not None else dist / dt
    if limits is None:
        x, y = local_to_world(state.pose, plan.waypoints[0, :2])
        return state.advanced(float(x), float(y), float(wrap_angle(state.yaw + wyaw)), speed_next,
                              (speed_next - state.speed) / dt)

    v = state.speed
    lo, hi = max(v - limits.max_brake_mps2 * dt, 0.0), v + limits.max_accel_mps2 * dt
    kappa_prev = current_curvature(state, limits.min_arc_m)
    kappa = 2.0 * wy / (dist * dist) if dist >= limits.min_arc_m else kappa_prev  # the arc through the waypoint
    tol = 1e-6
    speeds_ok = lo - tol <= speed_next <= hi + tol and lo - tol <= dist / dt <= hi + tol
    if dist >= limits.min_arc_m:
        path_ok = (wx > 0.0 and abs(kappa) <= limits.max_curvature_per_m + tol
                   and abs(kappa - kappa_prev) <= limits.max_curvature_rate_per_m_s * dt + tol
                   and abs(float(wrap_angle(wyaw - kappa * dist))) <= limits.heading_slip_rad)
    else:
        path_ok = wx > -limits.min_arc_m and abs(wyaw) <= limits.max_curvature_per_m * limits.min_arc_m + limits.heading_slip_rad
    if speeds_ok and path_ok:
        x, y = local_to_world(state.pose, plan.waypoints[0, :2])
        return state.advanced(float(x), float(y), float(wrap_angle(state.yaw + wyaw)), speed_next,
                              (speed_next - state.speed) / dt)

    target_speed = speed_next if wx > 0.0 else 0.0  # no reversing: a waypoint behind means stop
    speed_next = min(max(target_speed, lo), hi)
    rate = limits.max_curvature_rate_per_m_s * dt
    kappa = min(max(kappa, kappa_prev - rate, -limits.max_curvature_per_m), kappa_prev + rate, limits.max_curvature_per_m)
    return integrate_arc(state, speed_next, kappa, dt)


def follows_plan_exactly(planner: Planner) -> bool:
    """Whether the simulator lands the ego on this planner's plans rather than tracking them:
    the reference planners say so (`follows_plan_exactly = True`), so that the log retraces
    itself and the expert stays the reference it is."""
    return bool(getattr(planner, "follows_plan_exactly", False))


def ego_step(state: EgoState, plan: PlanOutput, dt: float, config: SimConfig, exact: bool) -> EgoState:
    """The ego one step later under `config.ego_model`: the shared tracker drives the plan, or
    (WAYPOINT, and reference planners under TRACKER) `step` lands on its first pose within the
    kinematic limits, or (IDEAL) it lands there whatever it is. A faulty plan brakes."""
    if plan_fault(plan) is not None:
        return brake(state, dt, config.limits.fault_brake_mps2, config.limits)
    if config.ego_model is EgoModel.IDEAL:
        return step(state, plan, dt, None)
    if config.ego_model is EgoModel.WAYPOINT or exact:
        return step(state, plan, dt, config.limits)
    return track(state, plan, dt, config.tracker, current_curvature(state, config.limits.min_arc_m))


def braking_plan(state: EgoState, dt: float, decel_mps2: float) -> PlanOutput:
    """A plan that brakes straight ahead: what the simulator records for a planner that raised."""
    v = state.speed - decel_mps2 * dt * np.arange(1, NUM_WAYPOINTS + 1)
    v = np.maximum(v, 0.0)
    s = np.cumsum(0.5 * (np.concatenate([[state.speed], v[:-1]]) + v) * dt)
    return PlanOutput(waypoints=np.stack([s, np.zeros_like(s), np.zeros_like(s)], -1), speeds=v)


# --------------------------------------------------------------------------------------------
# Other agents
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentRows:
    """The other agents at one step: (N,) arrays as in Tracks (x, y, yaw, vx, vy, valid)."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray

    @classmethod
    def of_log(cls, tracks: Tracks, t: int) -> AgentRows:
        return cls(tracks.x[t], tracks.y[t], tracks.yaw[t], tracks.vx[t], tracks.vy[t], tracks.valid[t])


@dataclass(frozen=True)
class ReactiveState:
    """Vehicles driving along their logged paths: arc length s (N,) and speed v (N,) on each."""

    s: np.ndarray
    v: np.ndarray


class ReactiveAgents:
    """Vehicles follow IDM along the path they drove in the log (their logged positions as a
    polyline), aiming at the log's own progress and braking for the simulated ego when it is in
    their path ahead. Other kinds replay the log. Built once per scene; `step` is pure."""

    def __init__(self, scene: Scene) -> None:
        from planner_core.simulation.controls import IdmParams

        self.scene = scene
        self.idm = IdmParams()
        a = scene.agents
        self.paths: list[np.ndarray | None] = []
        self.path_s: list[np.ndarray | None] = []
        self.log_s = np.zeros((a.num_steps, a.num_agents))
        for j in range(a.num_agents):
            valid = a.valid[:, j]
            pts = np.stack([a.x[valid, j], a.y[valid, j]], -1)
            if a.kind[j] != AgentKind.VEHICLE or len(pts) < 2 or polyline_arclength(pts)[-1] < 1.0:
                self.paths.append(None)
                self.path_s.append(None)
                continue
            s = polyline_arclength(pts)
            self.paths.append(pts)
            self.path_s.append(s)
            self.log_s[valid, j] = s
            self.log_s[~valid, j] = np.interp(np.flatnonzero(~valid), np.flatnonzero(valid), s)

    def initial(self, t: int) -> ReactiveState:
        a = self.scene.agents
        return ReactiveState(self.log_s[t].copy(), np.hypot(a.vx[t], a.vy[t]))

    def rows(self, state: ReactiveState, t: int) -> AgentRows:
        log = AgentRows.of_log(self.scene.agents, t)
        x, y, yaw, vx, vy = (arr.copy() for arr in (log.x, log.y, log.yaw, log.vx, log.vy))
        for j, pts in enumerate(self.paths):
            if pts is None:
                continue
            s_path = self.path_s[j]
            sj = float(np.clip(state.s[j], 0.0, s_path[-1]))
            i = min(int(np.searchsorted(s_path, sj, side="right")) - 1, len(s_path) - 2)
            seg = pts[i + 1] - pts[i]
            u = (sj - s_path[i]) / max(s_path[i + 1] - s_path[i], 1e-9)
            x[j], y[j] = pts[i] + u * seg
            heading = math.atan2(seg[1], seg[0])
            yaw[j] = heading
            vx[j], vy[j] = state.v[j] * math.cos(heading), state.v[j] * math.sin(heading)
        return AgentRows(x, y, yaw, vx, vy, log.valid)

    def step(self, state: ReactiveState, t: int, ego: EgoState) -> ReactiveState:
        """The vehicles at t + 1, given the ego at t."""
        from planner_core.simulation.controls import idm_accel

        a, dt = self.scene.agents, self.scene.dt
        s, v = state.s.copy(), state.v.copy()
        ego_len = self.scene.ego.length
        ego_w = self.scene.ego.width
        for j, pts in enumerate(self.paths):
            if pts is None:
                continue
            t1 = min(t + 1, a.num_steps - 1)
            log_v = float(np.hypot(a.vx[t, j], a.vy[t, j]))
            # track the log: the acceleration that lands on the log's position next step
            accel_log = 2.0 * (self.log_s[t1, j] - s[j] - v[j] * dt) / (dt * dt)
            accel = min(max(accel_log, -6.0), 3.0)
            se, de = project_to_polyline(np.array([[ego.x, ego.y]]), pts)
            half = 0.5 * (a.width[t, j] + ego_w) + 0.3
            gap = float(se[0]) - s[j] - 0.5 * (a.length[t, j] + ego_len)
            if float(se[0]) > s[j] and abs(float(de[0])) < half and gap < 60.0:
                heading_path = self.paths_heading(j, float(se[0]))
                ego_along = max(ego.speed * math.cos(float(wrap_angle(ego.yaw - heading_path))), 0.0)
                accel = min(accel, float(idm_accel(v[j], max(log_v, 1.0), max(gap, 0.1), ego_along, self.idm)))
                accel = max(accel, -8.0)
            v_next = max(v[j] + accel * dt, 0.0)
            s[j] = s[j] + 0.5 * (v[j] + v_next) * dt
            v[j] = v_next
        return ReactiveState(s, v)

    def paths_heading(self, j: int, s: float) -> float:
        pts, s_path = self.paths[j], self.path_s[j]
        i = min(max(int(np.searchsorted(s_path, s, side="right")) - 1, 0), len(s_path) - 2)
        d = pts[i + 1] - pts[i]
        return math.atan2(d[1], d[0])


class SimulatedTracks:
    """The agents as the closed loop has moved them so far: the scene's tracks with every row up
    to the current step replaced by the simulated one (rows ahead keep the log)."""

    MOVING_FIELDS = ("x", "y", "yaw", "vx", "vy")

    def __init__(self, log: Tracks) -> None:
        self.log = log
        self.arrays = {name: getattr(log, name).copy() for name in self.MOVING_FIELDS}

    def record(self, t: int, rows: AgentRows) -> Tracks:
        """Store the agents at step t and return the tracks as they stand."""
        for name, values in self.arrays.items():
            values[t] = getattr(rows, name)
        a = self.log
        return Tracks(**{name: values.copy() for name, values in self.arrays.items()}, length=a.length,
                      width=a.width, valid=a.valid, kind=a.kind, track_ids=a.track_ids)


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


class _Trace:
    """The run so far as growing lists, turned into Rollouts (the last few steps, or all)."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.t: list[int] = []
        self.ego: list[tuple[float, float, float, float]] = []
        self.agents: list[AgentRows] = []
        self.goal: list[tuple[float, float]] = []
        self.goal_valid: list[bool] = []
        self.fault: list[bool] = []

    def add(self, t: int, ego: EgoState, agents: AgentRows, plan: PlanOutput, fault: bool) -> None:
        self.t.append(t)
        self.ego.append((ego.x, ego.y, ego.yaw, ego.speed))
        self.agents.append(agents)
        goal = plan.goal_m
        ok = goal is not None and np.shape(goal) == (2,) and bool(np.isfinite(goal).all())
        self.goal.append(tuple(local_to_world(ego.pose, np.asarray(goal, float))) if ok else (0.0, 0.0))
        self.goal_valid.append(ok)
        self.fault.append(fault)

    def rollout(self, last: int | None = None) -> Rollout:
        sl = slice(-last, None) if last else slice(None)
        scene, a = self.scene, self.scene.agents
        ego = np.array(self.ego[sl]).reshape(-1, 4)
        t = np.array(self.t[sl], dtype=np.int64)
        rows = self.agents[sl]
        stack = lambda name: np.stack([getattr(r, name) for r in rows]).reshape(len(t), a.num_agents)
        return Rollout(
            t=t, dt=scene.dt, x=ego[:, 0], y=ego[:, 1], yaw=ego[:, 2], speed=ego[:, 3],
            length=scene.ego.length, width=scene.ego.width,
            agent_x=stack("x"), agent_y=stack("y"), agent_yaw=stack("yaw"), agent_vx=stack("vx"), agent_vy=stack("vy"),
            agent_length=a.length[t], agent_width=a.width[t], agent_valid=stack("valid").astype(bool),
            agent_kind=a.kind, agent_ids=a.track_ids, goal_world=np.array(self.goal[sl], float).reshape(-1, 2),
            goal_valid=np.array(self.goal_valid[sl], bool), planner_fault=np.array(self.fault[sl], bool),
        )


def initial_state(scene: Scene, config: SimConfig) -> EgoState:
    return EgoState.from_log(scene.ego, config.start_step, config.history_steps, scene.dt)


def observe(scene: Scene, t: int, ego: EgoState, seen_agents: Tracks | None, rasterizer: Rasterizer | None,
            targets: TargetBuilder | None, target_config: TargetConfig | None) -> tuple[Observation, Target | None]:
    """What the planner sees at step t: the raster of the ego's state (None without a rasterizer)
    and the scene with `seen_agents` (the simulated ones, in the reactive mode; None: the log's);
    and, with `targets`, the ground truth in that raster's frame."""
    raster = rasterizer.rasterize(t, ego, agents=seen_agents) if rasterizer is not None else None
    target = None
    if targets is not None and raster is not None:
        road = None if scene.map.is_empty else road_mask_of(raster)
        target = targets.build(t, raster.frame, road, target_config)
    seen = scene.replace(agents=seen_agents) if seen_agents is not None else scene
    return Observation(scene=seen, t=t, ego=ego, raster=raster), target


def plan_step(planner: Planner, observation: Observation, config: SimConfig) -> tuple[PlanOutput, str | None]:
    """The planner's plan, and why the ego cannot follow it (None if it can: see `plan_fault`).
    A planner that raises gets a braking plan and the error as its fault, unless
    `config.catch_planner_errors` is off."""
    raster = observation.raster
    try:
        plan = planner.plan(observation)
    except Exception as err:
        if not config.catch_planner_errors:
            raise
        fault = f"planner raised {type(err).__name__}: {' '.join(str(err).split())}; the ego brakes"
        return braking_plan(observation.ego, observation.scene.dt, config.limits.fault_brake_mps2), fault
    return plan, plan_fault(plan, raster.frame.config.shape if raster is not None else None)


def advance(ego: EgoState, plan: PlanOutput, fault: str | None, dt: float, config: SimConfig, exact: bool) -> EgoState:
    """The ego one step later: braking on a faulty plan, else following the plan (`ego_step`)."""
    if fault is not None:
        limits = None if config.ego_model is EgoModel.IDEAL else config.limits
        return brake(ego, dt, config.limits.fault_brake_mps2, limits)
    return ego_step(ego, plan, dt, config, exact)


def run(
    scene: Scene,
    planner: Planner,
    rasterizer: Rasterizer | None = None,
    config: SimConfig = SimConfig(),
    target_config: TargetConfig | None = None,
    start: EgoState | None = None,
    trace: _Trace | None = None,
    fault_messages: dict[int, str] | None = None,
) -> Iterator[StepRecord]:
    """Roll `planner` out on `scene`; yields a StepRecord per step: observe, plan, monitor, then
    step the ego (and, in the reactive mode, the agents). `rasterizer` (for this scene) renders
    what the planner sees; with a `target_config` each step also carries the ground truth in that
    raster's frame. `start` replaces the logged ego state at the start step (out-of-distribution
    starts). In the reactive mode both the raster and the planner's Observation.scene show the
    simulated agents (current step and history); the ground truth stays the log's."""
    num_steps = resolve_num_steps(scene, config)
    exact = follows_plan_exactly(planner)
    planner.reset(scene)
    targets = TargetBuilder(scene) if target_config is not None and rasterizer is not None else None
    ego = start if start is not None else initial_state(scene, config)
    reactive = ReactiveAgents(scene) if config.agents is AgentsMode.REACTIVE else None
    agent_state = reactive.initial(config.start_step) if reactive is not None else None
    simulated = SimulatedTracks(scene.agents) if reactive is not None else None
    trace = trace if trace is not None else _Trace(scene)
    monitor = M.MonitorState()
    for k in range(num_steps):
        t = config.start_step + k
        rows = reactive.rows(agent_state, t) if reactive is not None else AgentRows.of_log(scene.agents, t)
        seen_agents = simulated.record(t, rows) if simulated is not None else None
        observation, target = observe(scene, t, ego, seen_agents, rasterizer, targets, target_config)
        plan, fault = plan_step(planner, observation, config)
        trace.add(t, ego, rows, plan, fault is not None)
        if fault is not None and fault_messages is not None:
            fault_messages[t] = fault
        step_metrics, events = None, ()
        if config.with_metrics:
            step_metrics, events, monitor = M.monitor_step(scene, trace.rollout(M.WINDOW_STEPS), monitor, fault)
        yield StepRecord(t=t, sim_time_s=k * scene.dt, ego=ego, raster=observation.raster, plan=plan, target=target,
                         metrics=step_metrics, events=events, agents=rows if reactive is not None else None)
        if reactive is not None:
            agent_state = reactive.step(agent_state, t, ego)
        ego = advance(ego, plan, fault, scene.dt, config, exact)


@dataclass(frozen=True)
class SceneRun:
    """One planner on one scene: the run's arrays, its verdict, its events, and the wall time."""

    rollout: Rollout
    result: SceneResult
    events: tuple[Event, ...]
    wall_s: float
    planner_s: float


class JudgedRun:
    """The records of one run, followed by its verdict: iterate it like `run`; once the
    iteration is done, `rollout` and `result` (metrics.SceneResult) hold the judged run."""

    def __init__(self, scene: Scene, planner: Planner, rasterizer: Rasterizer | None = None,
                 config: SimConfig = SimConfig(), target_config: TargetConfig | None = None,
                 start: EgoState | None = None) -> None:
        self.scene, self.planner, self.rasterizer = scene, planner, rasterizer
        self.config, self.target_config, self.start = config, target_config, start
        self.rollout: Rollout | None = None
        self.result: SceneResult | None = None

    def __iter__(self) -> Iterator[StepRecord]:
        trace = _Trace(self.scene)
        faults: dict[int, str] = {}
        yield from run(self.scene, self.planner, self.rasterizer, self.config, self.target_config, self.start,
                       trace, faults)
        self.rollout = trace.rollout()
        self.result = M.evaluate_rollout(self.scene, self.rollout, faults)


def run_scene(scene: Scene, planner: Planner, config: SimConfig = SimConfig(), rasterizer: Rasterizer | None = None,
              start: EgoState | None = None) -> SceneRun:
    """Roll out and judge: `run` without keeping rasters, then metrics.evaluate_rollout."""
    started = time.perf_counter()
    judged = JudgedRun(scene, planner, rasterizer, config, start=start)
    events: list[Event] = []
    planner_s = 0.0
    for record in judged:
        events.extend(record.events)
        planner_s += record.plan.inference_s
    return SceneRun(judged.rollout, judged.result, tuple(events), time.perf_counter() - started, planner_s)
