"""The online monitor: metrics and events of each step as the run goes, from a window of its last
steps and the state carried from the step before."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner_core.metrics.events import Event, EventKind, EventLevel
from planner_core.metrics.incidents import collisions, red_light_violations
from planner_core.metrics.rollout import Rollout
from planner_core.metrics.series import (
    GOAL_JUMP_M,
    LOG_DIVERGENCE_M,
    OFF_ROAD_TOLERANCE_M,
    OFF_ROUTE_DISTANCE_M,
    STUCK_DURATION_S,
    STUCK_SPEED_MPS,
    Series,
    compute_metric,
    divergence_steps,
    map_checks_unavailable,
    off_road_distance,
    off_route as off_route_steps,
    route_frame,
    time_to_collision,
)
from planner_core.world.scene import Scene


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
    local["off_road_m"] = _padded(off_road_distance(scene, window.tail(1)), k)
    last = window.t[k:k + 1]
    ttc = time_to_collision(scene, window.tail(1))

    def value(s: Series, i: int = k) -> float:
        return float(s.values[i]) if s.valid[i] else math.nan

    start_s, progress_m = state.start_s, math.nan
    if scene.route is not None:
        s_now = float(route_frame(scene, window.tail(1))[0][0])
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
    for c in collisions(window.tail(1)):
        if c.agent_id not in collided:
            collided.add(c.agent_id)
            fault = "at fault" if c.at_fault else "not at fault"
            events.append(Event(EventKind.COLLISION, t, EventLevel.ERROR,
                                f"{c.type.value} collision with agent {c.agent_id} ({fault})", c.agent_id))
    off_road = metrics.off_road_m > OFF_ROAD_TOLERANCE_M  # NaN compares False
    if off_road and not state.off_road:
        events.append(Event(EventKind.OFF_ROAD, t, EventLevel.ERROR,
                            f"ego {metrics.off_road_m:.2f} m outside the drivable area"))
    # the distance first: the lanes beside the route are only looked at when it is over the limit
    off_route = metrics.route_distance_m > OFF_ROUTE_DISTANCE_M and bool(off_route_steps(scene, window.tail(1))[0])
    if off_route and not state.off_route:
        events.append(Event(EventKind.OFF_ROUTE, t, EventLevel.ERROR, f"ego {metrics.route_distance_m:.1f} m from the route"))
    if stuck_s > STUCK_DURATION_S >= state.stuck_steps * window.dt:
        events.append(Event(EventKind.STUCK, t, EventLevel.WARN, f"ego stopped for {stuck_s:.1f} s while the log moves"))
    if k >= 1:
        for v in red_light_violations(scene, window.tail(2)):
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
        window = r.head(k + 1).tail(WINDOW_STEPS)
        _, events, state = monitor_step(scene, window, state, (fault_messages or {}).get(int(r.t[k])))
        out.extend(events)
    return tuple(out)


def _padded(s: Series, k: int) -> Series:
    """A one-step Series placed at index k of a window (earlier steps invalid)."""
    values = np.zeros(k + 1)
    valid = np.zeros(k + 1, bool)
    values[k], valid[k] = s.values[0], s.valid[0]
    return Series(values, valid)
