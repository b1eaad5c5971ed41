"""Which part of a drive does the tracker's lookahead decide? One planner drives a scene under one
pure-pursuit lookahead (TrackerLimits.lookahead_s) up to a step and under another from there:

    python -m benchmarks.lookahead_switch --models M2d --scenes intersection-0003:70 intersection-0005:50
    python -m benchmarks.lookahead_switch --models M2d M3 --turns 9036 9044

For each SCENE:STEP it drives the four runs 0.6 / 1.0 s throughout and switched at STEP either way,
and prints the worst distance from the logged path after STEP (m, signed: left of the log is
positive) and the verdict of the drive from STEP on. Where the switched runs follow the lookahead
they end under, the part after STEP decides; where they follow the one they began under, the
part before it does. The second part starts from the first part's own state, its past included,
so a run switched at STEP to the lookahead it already had drives exactly as the run throughout.

`--turns FIRST STOP` asks, open loop, what each lookahead reads off the plan in a turn: on every
other logged state of fresh intersections FIRST..STOP-1 whose log turns by more than 0.3 rad in
the next 2 s (at 1 m/s or more), the median pursuit curvature towards the turn 3 m and 5 m along
the model's plan against the same along the log's own next 2 s.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

import numpy as np

from benchmarks.fresh_seeds import fresh_seeds

LOOKAHEADS_S = (0.6, 1.0)
TURN_RAD, TURN_MIN_SPEED_MPS = 0.3, 1.0
PURSUIT_DISTANCES_M = (3.0, 5.0)


@dataclass(frozen=True)
class SwitchedDrive:
    """One run: the lookahead up to `switch_step` and from it, the ego's signed lateral offset
    from its logged path per step from `switch_step` on (m, left positive), and the verdict of
    that part ('PASS', or its first failure and step)."""

    before_s: float
    after_s: float
    switch_step: int
    lateral_m: np.ndarray
    verdict: str

    @property
    def worst_m(self) -> float:
        return float(self.lateral_m[np.argmax(np.abs(self.lateral_m))])


def parse_case(text: str) -> tuple[str, int]:
    scene_id, sep, step = text.rpartition(":")
    if not sep or not scene_id or not step.isdigit():
        raise argparse.ArgumentTypeError(f"expected SCENE:STEP with STEP a log step, e.g. intersection-0003:70, "
                                         f"got {text!r}")
    return scene_id, int(step)


def switched_drive(scene, planner, before_s: float, after_s: float, switch_step: int) -> SwitchedDrive:
    """`planner` on `scene` from the logged start, under `before_s` until `switch_step` and
    `after_s` from it."""
    from planner_core import simulation as sim
    from planner_core.models.learned import Rasterizers
    from planner_core.simulation.tracker import TrackerLimits
    from planner_core.world.geometry import project_to_polyline

    def config(lookahead_s: float, **fields) -> sim.SimConfig:
        return sim.SimConfig(tracker=dataclasses.replace(TrackerLimits(), lookahead_s=lookahead_s), **fields)

    rasterizer = Rasterizers(scene).for_planner(planner)
    first = config(before_s)
    end = first.start_step + sim.max_closed_loop_steps(scene, first.start_step)
    if not first.start_step < switch_step < end:
        raise ValueError(f"switch step {switch_step} is outside the closed loop of {scene.id} "
                         f"(steps {first.start_step + 1}..{end - 1})")
    records = sim.run(scene, planner, rasterizer, dataclasses.replace(first, num_steps=switch_step - first.start_step + 1))
    state = next(r.ego for r in records if r.t == switch_step)
    run = sim.run_scene(scene, planner, config(after_s, start_step=switch_step), rasterizer, state)
    xy = np.stack([run.rollout.x, run.rollout.y], -1)
    lateral = project_to_polyline(xy, np.stack([scene.ego.x, scene.ego.y], -1))[1]
    failure = min(run.result.failures, key=lambda f: f.t, default=None)
    verdict = "PASS" if run.result.passed else f"{failure.reason.value} at step {failure.t}"
    return SwitchedDrive(before_s, after_s, switch_step, lateral, verdict)


def turn_curvatures(planner, seeds: range) -> np.ndarray:
    """(N, 4) per logged turn state: the pursuit curvature towards the turn at each of
    PURSUIT_DISTANCES_M along the plan, then the same along the log (1/m)."""
    from planner_core.models.base import Observation
    from planner_core.models.learned import Rasterizers
    from planner_core.simulation.tracker import (TrackerLimits, plan_path, point_at_arc, pursuit_curvature,
                                                 terminal_curvature)
    from planner_core.sources import load_scene
    from planner_core.world.geometry import wrap_angle, world_to_local
    from planner_core.world.scene import EgoState

    limit, rows = TrackerLimits().max_curvature_per_m, []
    for seed in seeds:
        scene = load_scene(f"intersection-{seed:04d}")
        rasterizer, log = Rasterizers(scene).for_planner(planner), scene.ego
        history = rasterizer.config.history_steps
        planner.reset(scene)
        for t in range(history, scene.num_steps - 20, 2):
            turn = float(wrap_angle(log.yaw[t + 20] - log.yaw[t]))
            if abs(turn) < TURN_RAD or log.speed[t] < TURN_MIN_SPEED_MPS:
                continue
            ego = EgoState.from_log(log, t, history, scene.dt)
            plan = planner.plan(Observation(scene, t, ego, rasterizer.rasterize(t, ego)))
            points, arc = plan_path(plan)
            future = world_to_local(ego.pose, np.stack([log.x[t:t + 21], log.y[t:t + 21]], -1))
            log_arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(future, axis=0).T))])
            end = (float(plan.waypoints[-1, 2]), terminal_curvature(plan, arc, limit))
            plan_k = [pursuit_curvature(point_at_arc(points, arc, d, *end)) for d in PURSUIT_DISTANCES_M]
            log_k = [pursuit_curvature(point_at_arc(future, log_arc, d, turn)) for d in PURSUIT_DISTANCES_M]
            rows.append(np.sign(turn) * np.array(plan_k + log_k))
    return np.array(rows).reshape(-1, 2 * len(PURSUIT_DISTANCES_M))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.lookahead_switch", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["M2d"])
    p.add_argument("--scenes", nargs="+", type=parse_case, default=[], metavar="SCENE:STEP",
                   help="each scene and the log step its lookahead switches at")
    p.add_argument("--turns", nargs=2, type=int, metavar=("FIRST", "STOP"),
                   help="open loop: what the plan gives a pursuit at 3 m and 5 m in fresh intersections' turns")
    args = p.parse_args(argv)
    if not args.scenes and not args.turns:
        p.error("give --scenes SCENE:STEP ... or --turns FIRST STOP")
    seeds = fresh_seeds(p, args.turns) if args.turns else None
    from planner_core.models.registry import build_planner
    from planner_core.sources import load_scene

    for model_id in args.models:
        planner = build_planner(model_id)
        if seeds is not None:
            k = turn_curvatures(planner, seeds)
            n = len(PURSUIT_DISTANCES_M)
            parts = [f"{d:g} m plan {np.median(k[:, i]):.3f} log {np.median(k[:, n + i]):.3f} "
                     f"(plan - log {np.median(k[:, i] - k[:, n + i]):+.3f})" for i, d in enumerate(PURSUIT_DISTANCES_M)]
            print(f"{model_id}: {len(k)} turn states, pursuit curvature towards the turn (1/m, median): "
                  + "; ".join(parts))
        for scene_id, step in args.scenes:
            scene = load_scene(scene_id)
            for before, after in [(s, s) for s in LOOKAHEADS_S] + [LOOKAHEADS_S, LOOKAHEADS_S[::-1]]:
                try:
                    d = switched_drive(scene, planner, before, after, step)
                except ValueError as e:
                    p.error(str(e))
                print(f"{model_id} {scene_id}: {before:g} s until step {step}, then {after:g} s: worst lateral "
                      f"{d.worst_m:+.2f} m from the log after it, {d.verdict}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
