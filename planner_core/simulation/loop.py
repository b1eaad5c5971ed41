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

import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from planner_core import metrics as M
from planner_core.bev.raster import Raster, Rasterizer
from planner_core.bev.targets import Target, TargetBuilder, TargetConfig, road_mask_of
from planner_core.metrics import Event, Rollout, SceneResult, StepMetrics
from planner_core.models.base import Observation, Planner, PlanOutput
from planner_core.simulation.agents import ReactiveAgents, SimulatedTracks
from planner_core.simulation.config import AgentsMode, EgoModel, SimConfig, resolve_num_steps
from planner_core.simulation.ego import brake, braking_plan, ego_step, follows_plan_exactly, plan_fault
from planner_core.world.geometry import local_to_world
from planner_core.world.scene import AgentStates, EgoState, Scene, Tracks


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
    agents: AgentStates | None = None


class _Trace:
    """The run so far as growing lists, turned into Rollouts (the last few steps, or all)."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.t: list[int] = []
        self.ego: list[tuple[float, float, float, float]] = []
        self.agents: list[AgentStates] = []
        self.goal: list[tuple[float, float]] = []
        self.goal_valid: list[bool] = []
        self.fault: list[bool] = []

    def add(self, t: int, ego: EgoState, agents: AgentStates, plan: PlanOutput, fault: bool) -> None:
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
            agents=Tracks(x=stack("x"), y=stack("y"), yaw=stack("yaw"), vx=stack("vx"), vy=stack("vy"),
                          length=a.length[t], width=a.width[t], valid=stack("valid").astype(bool), kind=a.kind,
                          track_ids=a.track_ids),
            goal_world=np.array(self.goal[sl], float).reshape(-1, 2),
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
        return plan, plan_fault(plan, raster.frame.config.shape if raster is not None else None)
    except Exception as err:  # a planner that returns no PlanOutput at all fails in plan_fault
        if not config.catch_planner_errors:
            raise
        fault = f"planner raised {type(err).__name__}: {' '.join(str(err).split())}; the ego brakes"
        return braking_plan(observation.ego, observation.scene.dt, config.limits.fault_brake_mps2), fault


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
        rows = reactive.rows(agent_state, t) if reactive is not None else scene.agents.at(t)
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
