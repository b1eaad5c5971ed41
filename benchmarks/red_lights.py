"""How a heatmap model approaches a red light: on its log, and in its own closed loop.

    python -m benchmarks.red_lights --models M3 M2d --seeds 9000 9036
    python -m benchmarks.red_lights --models M3 --weights /tmp/new/M3.safetensors

`--weights` adds checkpoints by path (named by their file), each with its own goal rule.
`--plot SCENE --out P.png` draws each model's speed against its distance to the scene's red line.

On fresh intersection scenes (seeds 9000-9999, in no suite and no training set), a step counts
where a signalised stop line on the ego's path is red or yellow and the ego's front bumper is
0-30 m short of it. Printed per model:

- open loop (the ego on its log at every second step): the share of those steps whose goal puts
  the front bumper past the line, where M3's target binds there (the log stops short of it,
  planner_core.bev.red_light_zone) and where it does not (a yellow the log drives through, a red
  that turns green in time);
- closed loop (the model drives from step 10 under the shared tracker): the runs that cross a red
  line, and on the approach to a red line the share of steps whose goal lies past it and the
  ego's speed against the log's at the same distance to the same line (median of the
  difference, per 5 m of distance). A model that brakes later than its log comes to the line
  faster than any logged state it learned from;
- after a green (a red or yellow turning green while the log is 0-30 m short of the line, and
  the ego too, in its lane): how much later than its log the ego's bumper is 3 m past the line,
  and the starts after which it is not within the run (a hesitant pull-away fails the
  intersection's junction-exit check).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.figure_path import checked_figure_path
from benchmarks.fresh_seeds import add_seeds_argument, fresh_seeds

APPROACH_M = 30.0  # a stop line this far ahead, or less, is being approached
BIN_M = 5.0
CLEAR_M = 3.0  # this far past the line the ego is in the junction (measured along the lane: a turn goes no further)
MAX_ACROSS_M = 3.5  # a lane's width: the line of the ego's lane or the next one's
OPEN_LOOP_EVERY = 2


@dataclass(frozen=True)
class LineStep:
    """One step approaching a red or yellow stop line: the front bumper's distance short of it
    (m), whether the goal puts the bumper past it, the ego's speed and the log's at the same
    distance (NaN where the log never was that far short of the line), whether M3's target binds
    (open loop only) and the light."""

    gap_m: float
    goal_past: bool
    speed: float
    log_speed: float
    binds: bool
    red: bool


def gap_to_line(xy: np.ndarray, yaw: np.ndarray, half_length: float, centre: np.ndarray, heading: float) -> np.ndarray:
    """(N,) how far the front bumper of poses (N, 2) + yaws (N,) is short of a stop line through
    `centre` across a lane heading `heading` (negative: past it)."""
    along = np.array([np.cos(heading), np.sin(heading)])
    bumper = np.asarray(xy, float) + half_length * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return (np.asarray(centre, float) - bumper) @ along


def speed_at_gap(gaps: np.ndarray, speeds: np.ndarray, gap: float) -> float:
    """The log's speed where its bumper was `gap` m short of the line, by linear interpolation
    over its approach (the steps up to its first crossing, `gaps` decreasing); NaN outside it."""
    gaps, speeds = np.asarray(gaps, float), np.asarray(speeds, float)
    crossed = np.flatnonzero(gaps < 0.0)
    end = int(crossed[0]) + 1 if len(crossed) else len(gaps)
    g, v = gaps[:end], speeds[:end]
    keep = np.concatenate([[True], np.diff(g) < 0.0])  # standing still: the first time at each gap
    g, v = g[keep], v[keep]
    if len(g) < 2 or not g.min() <= gap <= g.max():
        return float("nan")
    return float(np.interp(gap, g[::-1], v[::-1]))


def goal_gap(ego_xy: np.ndarray, ego_yaw: float, goal_ego_m: np.ndarray, half_length: float,
             centre: np.ndarray, heading: float) -> float:
    """How far short of the line the bumper of an ego on the goal (ego frame, heading as the
    line's lane) would be; negative: past it."""
    cos, sin = np.cos(ego_yaw), np.sin(ego_yaw)
    goal = np.asarray(ego_xy, float) + goal_ego_m[0] * np.array([cos, sin]) + goal_ego_m[1] * np.array([-sin, cos])
    return float(gap_to_line(goal[None], np.array([heading]), half_length, centre, heading)[0])


def _lines(scene):
    """The signalised stop lines: (index, centre, heading, light id)."""
    from planner_core.world.logged_path import stop_line_heading

    return [(i, s.points.mean(0), stop_line_heading(scene, i), s.light_id)
            for i, s in enumerate(scene.map.stop_lines) if s.light_id is not None]


def _approached(scene, lines, t: int, x: float, y: float, yaw: float):
    """The red or yellow line the ego at (x, y, yaw) approaches at step t, as (line, gap), or None:
    its lane runs within 45 degrees of the ego's heading, the bumper 0-30 m short, within a lane
    of the line's centre across; of several (the lines of neighbouring lanes), the nearest across."""
    from planner_core.world.scene import LightState

    best = None
    for line in lines:
        _, centre, heading, light = line
        if int(scene.light_states[t, light]) not in (LightState.RED, LightState.YELLOW):
            continue
        if np.cos(heading - yaw) < np.cos(np.pi / 4):
            continue
        gap = float(gap_to_line(np.array([[x, y]]), np.array([yaw]), scene.ego.length / 2, centre, heading)[0])
        offset = np.array([x, y]) - centre
        across = abs(float(offset @ np.array([-np.sin(heading), np.cos(heading)])))
        if 0.0 <= gap <= APPROACH_M and across <= MAX_ACROSS_M and (best is None or across < best[2]):
            best = (line, gap, across)
    return None if best is None else best[:2]


def _log_gaps(scene, line) -> np.ndarray:
    _, centre, heading, _ = line
    ego = scene.ego
    return gap_to_line(np.stack([ego.x, ego.y], -1), ego.yaw, ego.length / 2, centre, heading)


def open_loop(planner, scene) -> list[LineStep]:
    from planner_core.bev.red_light_zone import binding_stop_lines
    from planner_core.models.base import Observation
    from planner_core.models.learned import Rasterizers
    from planner_core.world.scene import EgoState, LightState

    rasterizer = Rasterizers(scene).for_planner(planner)
    history, lines, out = rasterizer.config.history_steps, _lines(scene), []
    for t in range(history, scene.num_steps - 20, OPEN_LOOP_EVERY):
        found = _approached(scene, lines, t, scene.ego.x[t], scene.ego.y[t], scene.ego.yaw[t])
        if found is None:
            continue
        (index, centre, heading, light), gap = found
        ego = EgoState.from_log(scene.ego, t, history, scene.dt)
        planner.reset(scene)
        plan = planner.plan(Observation(scene, t, ego, rasterizer.rasterize(t, ego)))
        past = goal_gap(np.array([ego.x, ego.y]), ego.yaw, plan.goal_m, scene.ego.length / 2, centre, heading) < 0
        binds = bool(binding_stop_lines(scene, t, 20)[index])
        out.append(LineStep(gap, bool(past), ego.speed, ego.speed, binds,
                            int(scene.light_states[t, light]) == LightState.RED))
    return out


def clearing_step(gaps: np.ndarray, first: int) -> int | None:
    """The first index from `first` on at which the bumper is CLEAR_M past the line; None: never."""
    past = np.flatnonzero(np.asarray(gaps)[first:] <= -CLEAR_M)
    return None if not len(past) else first + int(past[0])


def green_starts(light_states: np.ndarray, log_gaps: np.ndarray) -> list[int]:
    """Steps at which a light (T,) turns green from red or yellow while the log's bumper (T,) is
    0-30 m short of its line: the log waited at it, or was coming up to it."""
    from planner_core.world.scene import LightState

    states = np.asarray(light_states, np.int64)
    turned = np.flatnonzero((states[1:] == LightState.GREEN) & (states[:-1] != LightState.GREEN)) + 1
    return [int(t) for t in turned if 0.0 <= log_gaps[t] <= APPROACH_M]


def pull_away_lags(scene, lines, ego_t: np.ndarray, ego_pose: np.ndarray) -> list[float | None]:
    """For each green start (green_starts) at a line the ego is also short of then, in its lane: how many seconds after its log the ego's bumper is CLEAR_M past the line (None: not
    within the run)."""
    out: list[float | None] = []
    half = scene.ego.length / 2
    for line in lines:
        _, centre, heading, light = line
        log_gaps = _log_gaps(scene, line)
        for t in green_starts(scene.light_states[:, light], log_gaps):
            log_clear = clearing_step(log_gaps, t)
            k = np.flatnonzero(ego_t == t)
            if log_clear is None or not len(k):
                continue
            gaps = gap_to_line(ego_pose[:, :2], ego_pose[:, 2], half, centre, heading)
            offset = ego_pose[k[0], :2] - centre
            across = abs(float(offset @ np.array([-np.sin(heading), np.cos(heading)])))
            if not (0.0 <= gaps[k[0]] <= APPROACH_M and across <= MAX_ACROSS_M / 2):  # its own lane's line
                continue
            cleared = clearing_step(gaps, int(k[0]))
            out.append(None if cleared is None else float(ego_t[cleared] - log_clear) * scene.dt)
    return out


def closed_loop(planner, scene) -> tuple[list[LineStep], bool, list[float | None]]:
    """The approach steps of the model's own drive, whether it ran a red light, and its pull-away
    lags after each green (pull_away_lags)."""
    from planner_core.models.learned import Rasterizers
    from planner_core.simulation.loop import JudgedRun, SimConfig
    from planner_core.world.scene import LightState

    run = JudgedRun(scene, planner, Rasterizers(scene).for_planner(planner), SimConfig())
    lines, out, ego_t, ego_pose = _lines(scene), [], [], []
    for rec in run:
        e = rec.ego
        ego_t.append(rec.t)
        ego_pose.append((e.x, e.y, e.yaw))
        found = _approached(scene, lines, rec.t, e.x, e.y, e.yaw)
        if found is None or rec.plan.goal_m is None:
            continue
        line, gap = found
        _, centre, heading, light = line
        if int(scene.light_states[rec.t, light]) != LightState.RED:
            continue
        past = goal_gap(np.array([e.x, e.y]), e.yaw, rec.plan.goal_m, scene.ego.length / 2, centre, heading) < 0
        log_speed = speed_at_gap(_log_gaps(scene, line), scene.ego.speed, gap)
        out.append(LineStep(gap, bool(past), e.speed, log_speed, False, True))
    lags = pull_away_lags(scene, lines, np.array(ego_t), np.array(ego_pose, float).reshape(-1, 3))
    return out, run.result.num_red_lights > 0, lags


def open_loop_line(label: str, steps: list[LineStep]) -> str:
    parts = []
    for name, group in (("binds", [s for s in steps if s.binds]), ("free", [s for s in steps if not s.binds])):
        share = f"{np.mean([s.goal_past for s in group]):.0%}" if group else "-"
        parts.append(f"{name}: {len(group)} steps, goal past the line {share}")
    return f"{label} open loop: " + "; ".join(parts)


def closed_loop_line(label: str, steps: list[LineStep], runs: int, ran_red: int) -> str:
    diff = np.array([s.speed - s.log_speed for s in steps if np.isfinite(s.log_speed)])
    bins = []
    for lo in np.arange(0.0, APPROACH_M, BIN_M):
        d = np.array([s.speed - s.log_speed for s in steps if lo <= s.gap_m < lo + BIN_M and np.isfinite(s.log_speed)])
        bins.append(f"{lo:.0f}-{lo + BIN_M:.0f} m {np.median(d):+.1f}" if len(d) else f"{lo:.0f}-{lo + BIN_M:.0f} m -")
    past = f"{np.mean([s.goal_past for s in steps]):.0%}" if steps else "-"
    median = f"{np.median(diff):+.2f}" if len(diff) else "-"
    return (f"{label} closed loop: {ran_red} of {runs} runs cross a red line; {len(steps)} steps approaching a red "
            f"line, goal past it {past}; speed minus the log's at the same gap {median} m/s (median; "
            + ", ".join(bins) + ")")


def approach_curve(planner, scene, line) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model's own drive on `scene` against stop line `line` (_lines): the step, the front
    bumper's gap to the line and the speed, at every step."""
    from planner_core.models.learned import Rasterizers
    from planner_core.simulation.loop import JudgedRun, SimConfig

    _, centre, heading, _ = line
    t, pose, speed = [], [], []
    for rec in JudgedRun(scene, planner, Rasterizers(scene).for_planner(planner), SimConfig()):
        t.append(rec.t)
        pose.append((rec.ego.x, rec.ego.y, rec.ego.yaw))
        speed.append(rec.ego.speed)
    pose = np.array(pose, float)
    return np.array(t), gap_to_line(pose[:, :2], pose[:, 2], scene.ego.length / 2, centre, heading), np.array(speed)


def first_red_line(scene):
    """The line of the ego's lane the log first comes up to on red (0-30 m short), or None."""
    from planner_core.world.scene import LightState

    lines = _lines(scene)
    for t in range(scene.num_steps):
        found = _approached(scene, lines, t, scene.ego.x[t], scene.ego.y[t], scene.ego.yaw[t])
        if found is not None and int(scene.light_states[t, found[0][3]]) == LightState.RED:
            return found[0]
    return None


def _approach_window(gaps: np.ndarray) -> np.ndarray:
    """Steps from APPROACH_M + 10 m short of the line to the first 12 m past it (a turn's
    distance along the lane stops growing, and what follows is no longer the approach)."""
    past = np.flatnonzero(gaps < -12.0)
    end = int(past[0]) if len(past) else len(gaps)
    window = np.zeros(len(gaps), bool)
    window[:end] = gaps[:end] <= APPROACH_M + 10
    return window


def draw_approach(named: list[tuple[str, object]], scene_id: str, out_path: str | Path) -> str:
    """Speed against the distance to the red line of `scene_id`, for the log and each model's
    own drive, the green marked on each; returns what was drawn, in words."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from planner_core.sources import load_scene
    from planner_core.world.scene import LightState

    scene = load_scene(scene_id)
    line = first_red_line(scene)
    if line is None:
        raise SystemExit(f"--plot {scene_id}: its log comes up to no red light; give an intersection scene whose "
                         f"log stops at one")
    log_gaps = _log_gaps(scene, line)
    greens = green_starts(scene.light_states[:, line[3]], log_gaps)
    fig, ax = plt.subplots(figsize=(7, 3.8), dpi=120)
    said = []
    for k, (name, planner) in enumerate(named):
        t, gaps, speed = approach_curve(planner, scene, line)
        label = Path(name).stem
        shown = _approach_window(gaps)
        ax.plot(gaps[shown], speed[shown], lw=1.6, color=f"C{k}", label=label)
        at_green = np.flatnonzero(t == greens[0]) if greens else []
        if len(at_green):
            i = int(at_green[0])
            ax.plot(gaps[i], speed[i], "o", color=f"C{k}", ms=6)
            said.append(f"{label} {gaps[i]:.1f} m short at {speed[i]:.1f} m/s at the green")
        crossed = np.flatnonzero((gaps[:-1] >= 0) & (gaps[1:] < 0))
        if len(crossed) and int(scene.light_states[t[crossed[0] + 1], line[3]]) == LightState.RED:
            said.append(f"{label} crosses on red at step {t[crossed[0] + 1]}")
    shown = _approach_window(log_gaps)
    ax.plot(log_gaps[shown], scene.ego.speed[shown], "k--", lw=1.2, label="log")
    if greens:
        ax.plot(log_gaps[greens[0]], scene.ego.speed[greens[0]], "ko", ms=6)
        said.append(f"log {log_gaps[greens[0]]:.1f} m short at {scene.ego.speed[greens[0]]:.1f} m/s at the green")
    ax.axvline(0.0, color="tab:red", lw=2)
    ax.invert_xaxis()  # driving towards the line, left to right
    ax.set_xlabel("front bumper short of the stop line, m (past it: negative)")
    ax.set_ylabel("speed, m/s")
    ax.set_title(f"{scene_id}: the approach to its red light (dots: the light turns green)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_path)
    plt.close(fig)
    return f"wrote {out_path}: " + "; ".join(said)


def pull_away_line(label: str, lags: list[float | None]) -> str:
    done = np.array([lag for lag in lags if lag is not None])
    median = f"{np.median(done):+.1f} s" if len(done) else "-"
    return (f"{label} after a green: {len(lags)} starts; {CLEAR_M:g} m past the line {median} after the log "
            f"(median), {int(np.sum(done > 1.0))} more than 1 s late, {len(lags) - len(done)} not within the run")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.red_lights", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["M3"])
    p.add_argument("--weights", nargs="*", default=[], type=Path, help="more checkpoints, by path")
    add_seeds_argument(p, (9000, 9036), "intersection seeds")
    p.add_argument("--plot", metavar="SCENE", help="draw speed against the distance to SCENE's red line instead")
    p.add_argument("--out", default="red-light-approach.png", help="where --plot writes its PNG")
    args = p.parse_args(argv)
    seeds = fresh_seeds(p, args.seeds)
    if args.plot:
        args.out = checked_figure_path(p, "--out", args.out)
    for path in args.weights:
        if not path.is_file():
            p.error(f"--weights {path}: no such file")
    from planner_core.models.learned import LearnedPlanner
    from planner_core.models.registry import build_planner
    from planner_core.runtime.progress import progress_bar
    from planner_core.sources import load_scene

    named = [(m, build_planner(m)) for m in args.models] + [(str(w), LearnedPlanner.from_checkpoint(w))
                                                           for w in args.weights]
    if args.plot:
        print(draw_approach(named, args.plot, args.out))
        return 0
    for name, planner in named:
        if not getattr(planner, "has_heatmap", False):
            p.error(f"{name} has no heatmap; give a heatmap model (M2a-M2d, M3)")
        opened, closed, lags, ran_red = [], [], [], 0
        for seed in progress_bar(seeds, desc=f"{name} red lights", unit="scene"):
            scene = load_scene(f"intersection-{seed:04d}")
            opened += open_loop(planner, scene)
            steps, ran, pulled = closed_loop(planner, scene)
            closed += steps
            lags += pulled
            ran_red += int(ran)
        print(open_loop_line(name, opened))
        print(closed_loop_line(name, closed, len(seeds), ran_red))
        print(pull_away_line(name, lags))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
