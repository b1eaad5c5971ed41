"""The ego's logged path ahead of step t, and the signalised stop lines it crosses at red or
yellow: what the hard cases of the training mix (planner_core.training.hard_cases) and the
red-light target (planner_core.bev.red_light_zone) read from a logged scene.

- The path: the ego's logged positions over the horizon (t .. t + horizon_steps), then straight
  on along its last logged heading; the part of it from the ego's front bumper to `ahead_m`
  beyond.
- A red-light stop: a signalised stop line (scene.map.stop_lines, light_id not None) whose light
  is red or yellow at t and that the path crosses in its lane's direction (the path's segment
  that crosses it within 90 degrees of the lane's heading near the line, the direction test of
  planner_core.metrics.red_light_violations). A stop line the front bumper has passed is behind
  the path, so these are the stops of the approach, including those standing at the line (the
  path runs on straight past a logged stop). An unknown light state (LightState.UNKNOWN) is
  not one to brake for.
"""

from __future__ import annotations

import numpy as np

from planner_core.world.geometry import heading_near, interpolate_polyline, segments_cross
from planner_core.world.scene import LightState, Scene

PATH_AHEAD_M = 30.0
PATH_SPACING_M = 0.5  # path points this far apart: a box (>= 0.5 m long) cannot slip between two
PATH_HORIZON_STEPS = 20  # the planners' 2 s of 0.1 s steps (planner_core.models.base.NUM_WAYPOINTS)
STOP_LIGHT_STATES = (LightState.RED, LightState.YELLOW)  # the lights a red-light stop brakes for


def logged_drive(scene: Scene, t: int, horizon_steps: int = PATH_HORIZON_STEPS) -> np.ndarray:
    """(K + 1, 3) the ego's logged poses (x, y, yaw) at t .. t + K, K = horizon_steps or up to the
    log's end."""
    ego = scene.ego
    end = min(t + horizon_steps, scene.num_steps - 1)
    return np.stack([ego.x[t:end + 1], ego.y[t:end + 1], ego.yaw[t:end + 1]], -1)


def ego_path(scene: Scene, t: int, ahead_m: float = PATH_AHEAD_M, spacing_m: float = PATH_SPACING_M,
             drive: np.ndarray | None = None) -> np.ndarray:
    """(P, 2) world points every `spacing_m` along the ego's path (see the module docstring) from
    its front bumper (half its length along the path from its centre) to `ahead_m` beyond it.
    `drive` (K + 1, 3) world poses from step t on replaces the logged drive (logged_drive): a
    closed-loop state and the plan an expert would drive from it."""
    ego = scene.ego
    drive = logged_drive(scene, t) if drive is None else np.asarray(drive, np.float64)
    logged = drive[:, :2]
    moves = np.concatenate([[True], np.linalg.norm(np.diff(logged, axis=0), axis=-1) > 1e-6])
    logged = logged[moves]  # a standing ego logs one point
    start_m = ego.length / 2.0
    travelled = float(np.linalg.norm(np.diff(logged, axis=0), axis=-1).sum())
    beyond = max(start_m + ahead_m - travelled, 0.0) + spacing_m
    heading = np.array([np.cos(drive[-1, 2]), np.sin(drive[-1, 2])])
    polyline = np.concatenate([logged, logged[-1:] + beyond * heading])
    points, _ = interpolate_polyline(polyline, np.arange(start_m, start_m + ahead_m + 1e-9, spacing_m))
    return points


def stop_line_heading(scene: Scene, stop_index: int) -> float:
    """The heading of the lane a stop line stands across, near the line: its driving direction."""
    stop = scene.map.stop_lines[stop_index]
    _, heading = heading_near(scene.map.lanes_by_id[stop.lane_id].centreline, stop.points.mean(0))
    return float(heading)


def red_light_stops(scene: Scene, t: int, drive: np.ndarray | None = None) -> np.ndarray:
    """(S,) bool, one per scene.map.stop_lines: signalised, its light red or yellow at t, and
    crossed by the ego's path (of `drive`, default the log's, see ego_path) in its lane's
    direction (see the module docstring)."""
    stops = scene.map.stop_lines
    out = np.zeros(len(stops), bool)
    lit = [i for i, stop in enumerate(stops) if stop.light_id is not None
           and int(scene.light_states[t, stop.light_id]) in STOP_LIGHT_STATES]
    if not lit:
        return out
    path = ego_path(scene, t, drive=drive)
    p0, p1 = path[:-1], path[1:]
    for i in lit:
        stop = stops[i]
        crossing = np.flatnonzero(segments_cross(p0, p1, stop.points[0], stop.points[1]))
        if not len(crossing):
            continue
        d = p1[crossing] - p0[crossing]
        out[i] = bool((np.cos(np.arctan2(d[:, 1], d[:, 0]) - stop_line_heading(scene, i)) > 0.0).any())
    return out
