"""Does a planner steer back when the ego is off its log? An open-loop probe: at logged steps of
fresh procedural scenes (seeds 9000-9999, in no suite and no training set) the ego is shifted
sideways by -1.5 ... +1.5 m by planner_core.simulation.perturb.shift_ego, its past moved by `--history`
(rigid: as at the evaluation's out-of-distribution starts, the ego has been driving there;
fade: as in the training augmentation, it has just drifted off its log), the raster rendered
from there, and the plan's end point compared with the log's pose 2 s ahead seen from the
shifted ego.

    python -m benchmarks.recovery --models M2d-prev M2d M0 --seeds 9000 9004 --history fade

A planner that has learned to recover aims back at the log: its end point's lateral offset
follows the log's (about -shift). One that has not keeps aiming straight ahead (lateral ~0 at
every shift) and, in closed loop, keeps any drift it picked up. Prints, per model and shift, the
median lateral offset of the plan's end point and of the log's, and the median error between
them; and the share of steps whose end point moved back towards the log by at least half the
shift ("recovers").
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from benchmarks.fresh_seeds import add_seeds_argument, fresh_seeds

SHIFTS_M = (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)
FAMILIES = ("follow", "intersection", "nudge", "slowlead", "lanechange")
MIN_SPEED_MPS = 2.0  # a standing ego's end point says nothing about steering
STEP_EVERY = 25


@dataclass(frozen=True)
class Probe:
    """One (step, shift): the plan's and the log's end point laterals in the shifted ego frame."""

    shift_m: float
    plan_lateral_m: float
    log_lateral_m: float

    @property
    def recovers(self) -> bool:
        return self.shift_m != 0.0 and -np.sign(self.shift_m) * self.plan_lateral_m >= 0.5 * abs(self.shift_m)


def probe_model(model_id: str, seeds: range, history_rule: str = "rigid") -> list[Probe]:
    from planner_core.models.base import Observation
    from planner_core.models.learned import Rasterizers
    from planner_core.models.registry import build_planner
    from planner_core.simulation.perturb import HistoryRule, shift_ego
    from planner_core.sources import load_scene
    from planner_core.training.samples import log_future_world, world_poses_to_ego
    from planner_core.world.scene import EgoState

    planner = build_planner(model_id)
    probes = []
    for family in FAMILIES:
        for seed in seeds:
            scene = load_scene(f"{family}-{seed:04d}")
            planner.reset(scene)
            rasterizer = Rasterizers(scene).for_planner(planner)
            history = rasterizer.config.history_steps
            for t in range(15, scene.num_steps - 25, STEP_EVERY):
                logged = EgoState.from_log(scene.ego, t, history)
                if logged.speed < MIN_SPEED_MPS:
                    continue
                future, _ = log_future_world(scene, t)
                for shift in SHIFTS_M:
                    ego = shift_ego(logged, shift, 0.0, HistoryRule(history_rule))
                    plan = planner.plan(Observation(scene, t, ego, rasterizer.rasterize(t, ego, 0.0)))
                    log_end = world_poses_to_ego((ego.x, ego.y, ego.yaw), future)[-1]
                    probes.append(Probe(shift, float(plan.waypoints[-1, 1]), float(log_end[1])))
    return probes


def summary_lines(model_id: str, probes: list[Probe]) -> list[str]:
    lines = [f"{model_id}: {len(probes) // len(SHIFTS_M)} steps",
             "  shift m | plan lateral | log lateral | error | recovers"]
    for shift in SHIFTS_M:
        at = [p for p in probes if p.shift_m == shift]
        plan = np.array([p.plan_lateral_m for p in at])
        log = np.array([p.log_lateral_m for p in at])
        recovers = "" if shift == 0.0 else f"{np.mean([p.recovers for p in at]):.0%}"
        lines.append(f"  {shift:+7.1f} | {np.median(plan):+12.2f} | {np.median(log):+11.2f} | "
                     f"{np.median(np.abs(plan - log)):5.2f} | {recovers:>8}")
    off = [p for p in probes if p.shift_m != 0.0]
    lines.append(f"  recovers over all shifts: {np.mean([p.recovers for p in off]):.0%}")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.recovery", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["M2d"])
    p.add_argument("--history", choices=["rigid", "fade"], default="rigid",
                   help="how the ego's past moves with it (planner_core.simulation.perturb.HistoryRule; default rigid)")
    add_seeds_argument(p, (9000, 9004))
    args = p.parse_args(argv)
    seeds = fresh_seeds(p, args.seeds)
    for model_id in args.models:
        print("\n".join(summary_lines(f"{model_id} (past: {args.history})",
                                       probe_model(model_id, seeds, args.history))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
