"""Speed perturbation: the ego arrives faster than its log, and the label still brings it to the
logged goal.

In closed loop M2d reaches a red stop line, or a queue, faster than the logged driver did (it
crossed intersection-0002's red line at 4.8 m/s where the log had slowed to 0.3), a state the
expert's frames never show: there the goal 2 s ahead always fits the speed the history
channels show, and the network learns to read the goal's distance off the ego's past. A
speed-perturbed sample shows the same scene with the ego's past drawn as if it had come in
`factor` times faster, and keeps the logged goal, so the network must place the goal by the
scene (the line, the car ahead), whatever the speed:

- the history: the pose k steps ago moves to `factor` times its logged distance back along the
  logged path (straight on behind the oldest pose beyond it), headings along the path;
- the speed: `factor` times the logged one;
- the future: the logged path re-timed to leave at the new speed and end on the logged goal at
  2 s: s'(t) = s(t) + (factor - 1) v t (1 - t / T), held monotone. The extra term adds
  (factor - 1) v to the first waypoint's speed and vanishes at T;
- feasibility: the factor is lowered until the constant deceleration from the new speed to the
  goal, 2 (v' T - s(T)) / T^2, is at most `max_decel_mps2`; a sample that allows a factor
  within MIN_CHANGE of 1 keeps its log.

A factor below 1 is the slow-down: the ego came in slower than its log and the label still
reaches the logged goal, so it must speed up to it. It answers the other half of the same
habit: after a green light a network that had braked for the red kept its goal a few metres
ahead and pulled away at half the log's pace, never leaving the junction in time. The factor
is raised until the constant acceleration onto the goal, 2 (s(T) - v' T) / T^2, is at most
`max_accel_mps2` (the tracker's own limit).

A nearly standing ego (less than MIN_TRAVEL_M over the history or the horizon) keeps its log:
there is no speed to scale. `roll_in` covers it: the ego is drawn as if it were still rolling in
at a low speed v (ROLL_IN_SPEED_MPS) and braking at a (ROLL_IN_DECEL_MPS2) onto its logged pose,
the stop at the logged goal's place or before it. Its current pose moves v^2 / (2a) back along its
logged track (straight back behind the track's start), its past rolls at v behind that, and its
future brakes onto the logged pose (the log's own creep added), ending on the logged goal. In closed
loop a network that read the goal's distance off the past kept its goal about 2 m ahead at 1 m/s
and crept over a red stop line; the expert's frames never show a slow ego whose goal is where it
stands. Only an ego that stands over its past and its horizon both is rolled in (a start at
green keeps its log). All poses are world (x, y, yaw).
"""

from __future__ import annotations

import math

import numpy as np

MIN_TRAVEL_M = 1.0
MIN_CHANGE = 0.05  # a factor closer to 1 would change nothing a raster pixel shows
MAX_DECEL_MPS2 = 4.0  # a firm stop a driver makes on purpose, below the tracker's 6 m/s2 limit
MAX_ACCEL_MPS2 = 2.0  # the tracker's acceleration limit (simulation.tracker.TrackerLimits)
ROLL_IN_SPEED_MPS = (0.5, 3.0)
ROLL_IN_DECEL_MPS2 = (1.5, 3.0)  # with the speeds above every stop ends within the 2 s horizon


def _arc(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points[:, :2], axis=0).T))])


def _poses_at(poses: np.ndarray, arc: np.ndarray, s: np.ndarray, beyond_sign: float) -> np.ndarray:
    """Poses (K, 3) at arc lengths s along the polyline of `poses` (N, 3) with arcs `arc` (N,);
    beyond its end, straight on along the last pose's heading (times beyond_sign: -1 goes
    backwards, as behind the oldest history pose)."""
    keep = np.concatenate([[True], np.diff(arc) > 1e-9])
    poses, arc = poses[keep], arc[keep]
    yaw = np.unwrap(poses[:, 2])
    x, y = np.interp(s, arc, poses[:, 0]), np.interp(s, arc, poses[:, 1])
    extra = np.clip(s - arc[-1], 0.0, None) * beyond_sign
    x, y = x + extra * math.cos(yaw[-1]), y + extra * math.sin(yaw[-1])
    return np.stack([x, y, np.interp(s, arc, yaw)], -1)


def feasible_factor(factor: float, speed: float, future_travel_m: float, horizon_s: float,
                    max_decel_mps2: float, max_accel_mps2: float = MAX_ACCEL_MPS2) -> float:
    """`factor` moved towards 1 (never past it) so that reaching a goal `future_travel_m` ahead in `horizon_s`
    from factor * speed takes at most max_decel_mps2 of braking (factor above 1) or
    max_accel_mps2 of acceleration (below 1) on average."""
    if speed <= 0.0:
        return 1.0
    if factor >= 1.0:
        return float(max(min(factor, (future_travel_m + 0.5 * max_decel_mps2 * horizon_s**2) / (speed * horizon_s)), 1.0))
    return float(min(max(factor, (future_travel_m - 0.5 * max_accel_mps2 * horizon_s**2) / (speed * horizon_s)), 1.0))


def speed_up(current: np.ndarray, history: np.ndarray, future: np.ndarray, speed: float, factor: float,
             dt: float, max_decel_mps2: float = MAX_DECEL_MPS2,
             max_accel_mps2: float = MAX_ACCEL_MPS2) -> tuple[np.ndarray, np.ndarray, float] | None:
    """current (3,), history (H, 3) (row k = k + 1 steps ago), future (20, 3) world poses, the
    logged speed -> (history, future, speed) as if the ego had come in `factor` times faster
    (slower below 1; moved towards 1 to the feasible factor), or None where the log is kept (see
    the module docstring)."""
    past = np.concatenate([current[None], history])
    ahead = np.concatenate([current[None], future])
    past_arc, ahead_arc = _arc(past), _arc(ahead)
    if past_arc[-1] < MIN_TRAVEL_M or ahead_arc[-1] < MIN_TRAVEL_M:
        return None
    horizon = dt * len(future)
    factor = feasible_factor(factor, speed, float(ahead_arc[-1]), horizon, max_decel_mps2, max_accel_mps2)
    if abs(factor - 1.0) < MIN_CHANGE:
        return None
    # the history polyline runs backwards, so its headings point the other way along it: walk
    # it with the logged yaw and extrapolate against the heading
    new_history = _poses_at(past, past_arc, factor * past_arc[1:], beyond_sign=-1.0)
    tau = dt * np.arange(1, len(future) + 1)
    s = ahead_arc[1:] + (factor - 1.0) * speed * tau * (1.0 - tau / horizon)
    s = np.minimum(np.maximum.accumulate(s), ahead_arc[-1])
    new_future = _poses_at(ahead, ahead_arc, s, beyond_sign=1.0)
    new_future[-1] = future[-1]
    new_history[:, 2] = np.arctan2(np.sin(new_history[:, 2]), np.cos(new_history[:, 2]))
    new_future[:, 2] = np.arctan2(np.sin(new_future[:, 2]), np.cos(new_future[:, 2]))
    return new_history, new_future, factor * speed


def roll_in(track: np.ndarray, future: np.ndarray, history_steps: int, speed: float, decel: float,
            dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """track (t + 1, 3) the logged ego poses up to now (the last row the current pose), future
    (20, 3) world poses -> (current, history (history_steps, 3), future) of an ego rolling in at
    `speed` that brakes at `decel` onto the logged current pose and stays there as the log does;
    None where the ego moves MIN_TRAVEL_M or more over the last `history_steps` steps or over the
    horizon (it is not standing: an ego pulling away keeps its log) or the stop would not end
    within the horizon."""
    horizon = dt * len(future)
    if speed <= 0.0 or decel <= 0.0 or speed / decel > horizon + 1e-9:
        return None
    past_travel = _arc(track[-(history_steps + 1):])[-1]
    if max(past_travel, _arc(np.concatenate([track[-1:], future]))[-1]) >= MIN_TRAVEL_M:
        return None
    stop = speed**2 / (2.0 * decel)  # the braking distance onto the logged pose
    back = track[::-1]  # the current pose first, walking back along the log
    back_arc = _arc(back)
    behind = _poses_at(back, back_arc, stop + speed * dt * np.arange(history_steps + 1), beyond_sign=-1.0)
    start, history = behind[0], behind[1:]
    between = back[(back_arc > 1e-9) & (back_arc < stop)][::-1]  # logged poses from the new start to now
    ahead = np.concatenate([start[None], between, track[-1][None], future])
    ahead_arc = _arc(ahead)
    at_logged = float(ahead_arc[len(between) + 1])
    tau = dt * np.arange(1, len(future) + 1)
    braking = np.where(tau < speed / decel, speed * tau - 0.5 * decel * tau**2, stop)
    logged = _arc(np.concatenate([track[-1][None], future]))[1:]
    s = np.minimum(np.maximum.accumulate(braking * at_logged / stop + logged), ahead_arc[-1])
    new_future = _poses_at(ahead, ahead_arc, s, beyond_sign=1.0)
    new_future[-1] = future[-1]
    for poses in (history, new_future):
        poses[:, 2] = np.arctan2(np.sin(poses[:, 2]), np.cos(poses[:, 2]))
    start[2] = math.atan2(math.sin(start[2]), math.cos(start[2]))
    return start, history, new_future
