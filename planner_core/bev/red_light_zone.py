"""Where a red light forbids the goal: the part of the raster beyond a stop line the ego has to
stop at (M3's target, planner_core.bev.targets.TargetConfig.stop_at_red).

A stop line binds the ego at step t when its light is red or yellow at t and the ego's logged
path crosses it in its lane's direction (planner_core.world.logged_path.red_light_stops), and
the logged drive stops before it: its front bumper at t + horizon has not crossed the line (a
closed-loop state relabelled by the expert, planner_core.training.dagger, reads the expert's
plan instead of the log).
A yellow the log drives through, or a red that turns green in time for the log to cross, does
not bind (the log's goal lies beyond the line, and the target must not contradict its own goal).

The zone of a binding line is the half-plane of goal positions whose front bumper would be past
the line: centres within half the ego's length of the line, or beyond it, along the lane's
heading at the line. It covers the junction and whatever lies beyond, on every road: none of
it is reachable in 2 s without crossing the line.
"""

from __future__ import annotations

import numpy as np

from planner_core.bev.frame import BevFrame
from planner_core.world.logged_path import logged_drive, red_light_stops, stop_line_heading
from planner_core.world.scene import Scene


def binding_stop_lines(scene: Scene, t: int, horizon_steps: int, drive: np.ndarray | None = None) -> np.ndarray:
    """(S,) bool, one per scene.map.stop_lines: binds the ego at step t (see the module docstring).
    `drive` (horizon + 1, 3) world poses from t on replaces the logged drive (a closed-loop state
    and the expert's plan from it, planner_core.training.dagger)."""
    drive = logged_drive(scene, t, horizon_steps) if drive is None else np.asarray(drive, np.float64)
    binding = red_light_stops(scene, t, drive)
    if not binding.any():
        return binding
    x, y, yaw = drive[-1]
    bumper = np.array([x, y]) + scene.ego.length / 2.0 * np.array([np.cos(yaw), np.sin(yaw)])
    for i in np.flatnonzero(binding):
        heading = stop_line_heading(scene, int(i))
        along = np.array([np.cos(heading), np.sin(heading)])
        binding[i] = float((bumper - scene.map.stop_lines[i].points.mean(0)) @ along) < 0.0
    return binding


def red_light_zone(scene: Scene, t: int, frame: BevFrame, horizon_steps: int,
                   drive: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool in `frame`: the pixels whose centre, as the ego's goal, puts its front bumper
    past a stop line that binds it at step t (see the module docstring; `drive` as in
    binding_stop_lines); all False when none does."""
    shape = frame.config.shape
    zone = np.zeros(shape, bool)
    binding = np.flatnonzero(binding_stop_lines(scene, t, horizon_steps, drive))
    if not len(binding):
        return zone
    rows, cols = np.indices(shape)
    centres = frame.pixel_to_world(np.stack([rows, cols], -1).reshape(-1, 2).astype(np.float64))  # (H*W, 2)
    for i in binding:
        heading = stop_line_heading(scene, int(i))
        along = np.array([np.cos(heading), np.sin(heading)])
        beyond = (centres - scene.map.stop_lines[i].points.mean(0)) @ along > -scene.ego.length / 2.0
        zone |= beyond.reshape(shape)
    return zone
