"""The other agents of a closed-loop run: replayed from the log, or (reactive) following IDM along
their logged paths and reacting to the simulated ego; and the tracks the planner sees of them."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner_core.simulation.controls import IdmParams, idm_accel
from planner_core.world.geometry import polyline_arclength, project_to_polyline, wrap_angle
from planner_core.world.scene import AgentKind, AgentStates, EgoState, Scene, Tracks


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

    def rows(self, state: ReactiveState, t: int) -> AgentStates:
        log = self.scene.agents.at(t)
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
        return AgentStates(x, y, yaw, vx, vy, log.length, log.width, log.valid, log.kind, log.track_ids)

    def step(self, state: ReactiveState, t: int, ego: EgoState) -> ReactiveState:
        """The vehicles at t + 1, given the ego at t."""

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

    def record(self, t: int, rows: AgentStates) -> Tracks:
        """Store the agents at step t and return the tracks as they stand."""
        for name, values in self.arrays.items():
            values[t] = getattr(rows, name)
        a = self.log
        return Tracks(**{name: values.copy() for name, values in self.arrays.items()}, length=a.length,
                      width=a.width, valid=a.valid, kind=a.kind, track_ids=a.track_ids)
