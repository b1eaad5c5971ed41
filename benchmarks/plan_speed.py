"""How fast does a plan ask the ego to go? An open-loop probe on fresh procedural scenes (seeds
9000-9999): at every fifth logged step the ego sits on its log, the model plans, and the plan's
progress over its first second is compared with the distance the log covers in that second, both
as the tracker measures it (the path's arc length) and along the plan's own headings (the
`tracker-heading` option, planner_core.simulation.tracker.plan_progress_along_heading).

    python -m benchmarks.plan_speed --models M3 M2d --families intersection --seeds 9036 9044

The tracker sets its acceleration from that progress, so a plan whose poses stand still but drift
sideways with centimetres of jitter reads as a creep: printed per band of logged speed, the median
excess of each measure over the log's own progress (m in 1 s, i.e. m/s), and the states counted;
and, to tell the two stages apart, the plan's progress along its headings when its second stage
is given the log's own position 2 s ahead as the goal (the debugger's what-if probe), and how far
the chosen goal lies short of or beyond that position.
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks.fresh_seeds import add_seeds_argument, fresh_seeds
from benchmarks.logged_states import plans_on_the_log

FAMILIES = ("follow", "lanechange", "intersection", "nudge", "slowlead")
STEP_EVERY = 5
ONE_SECOND_STEPS = 10
GOAL_STEPS = 20  # the goal is the position 2 s ahead
SPEED_BANDS_MPS = ((0.0, 0.5), (0.5, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 40.0))


def probe(model_id: str, families: list[str], seeds: range) -> np.ndarray:
    """Rows (logged speed, log's progress, plan's arc, plan's progress along heading, each in 1 s;
    the progress along heading of the plan to the log's goal; the chosen goal's distance from the
    ego less the log's goal's, m)."""
    from planner_core.models.registry import build_planner
    from planner_core.simulation.tracker import plan_progress, plan_progress_along_heading

    planner = build_planner(model_id)
    rows = []
    for scene, t, raster, plan in plans_on_the_log(planner, families, seeds, STEP_EVERY, GOAL_STEPS):
        log = scene.ego
        span = slice(t, t + ONE_SECOND_STEPS + 1)
        logged = float(np.hypot(np.diff(log.x[span]), np.diff(log.y[span])).sum())
        horizon = ONE_SECOND_STEPS * scene.dt
        goal_world = np.array([log.x[t + GOAL_STEPS], log.y[t + GOAL_STEPS]])
        if getattr(planner, "has_heatmap", False):
            to_log_goal = planner.plan_for_goal(raster, raster.frame.world_to_pixel(goal_world), float(log.speed[t]))
            staged = (plan_progress_along_heading(to_log_goal, scene.dt, horizon),
                      float(np.hypot(*plan.goal_m) - np.hypot(*(goal_world - [log.x[t], log.y[t]]))))
        else:
            staged = (np.nan, np.nan)  # one stage: no goal to give it
        rows.append((float(log.speed[t]), logged, plan_progress(plan, scene.dt, horizon),
                     plan_progress_along_heading(plan, scene.dt, horizon), *staged))
    return np.array(rows).reshape(-1, 6)


def band_lines(model_id: str, rows: np.ndarray) -> list[str]:
    out = []
    for lo, hi in SPEED_BANDS_MPS:
        band = rows[(rows[:, 0] >= lo) & (rows[:, 0] < hi)]
        if len(band):
            arc, heading = np.median(band[:, 2] - band[:, 1]), np.median(band[:, 3] - band[:, 1])
            line = (f"{model_id} logged {lo:g}-{hi:g} m/s: {len(band)} states, log covers "
                    f"{np.median(band[:, 1]):.2f} m; plan's arc {arc:+.3f} m over it, along heading {heading:+.3f} m")
            if band.shape[1] > 4 and np.isfinite(band[:, 4]).all():
                line += (f"; to the log's goal {np.median(band[:, 4] - band[:, 1]):+.3f} m; "
                         f"its goal {np.median(band[:, 5]):+.2f} m beyond the log's")
            out.append(line)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.plan_speed", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["M3"])
    p.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    add_seeds_argument(p, (9036, 9044))
    args = p.parse_args(argv)
    seeds = fresh_seeds(p, args.seeds)
    for model_id in args.models:
        for line in band_lines(model_id, probe(model_id, args.families, seeds)):
            print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
