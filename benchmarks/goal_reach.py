"""How far does the chosen goal reach when the log speeds up? An open-loop probe on fresh
procedural scenes (seeds 9000-9999): at every third logged step the ego sits on its log, the
model picks its goal by its own rule, and the goal's distance from the ego is compared with the
log's own position 2 s on (both straight-line distances), per band of the log's speed change
over those 2 s and of its speed.

    python -m benchmarks.goal_reach --models M3 M2d --families intersection slowlead follow --seeds 9500 9518

A goal that falls short while the log accelerates is a plan that accelerates less than the log,
and in closed loop the gap grows: the next raster's past shows the slower drive, and the goal is
read off it again (README, "M3": what holds M3 back now). The last line per model correlates the
shortfall with the scene's desired speed (the expert's, the fastest the log drives), which no
input shows the network.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator

import numpy as np

from benchmarks.fresh_seeds import add_seeds_argument, fresh_seeds
from benchmarks.logged_states import plans_on_the_log

FAMILIES = ("follow", "lanechange", "intersection", "nudge", "slowlead")
STEP_EVERY = 3
GOAL_STEPS = 20  # the goal is the position 2 s ahead
CHANGE_BANDS_MPS = (("brakes", -np.inf, -1.0), ("steady", -1.0, 1.0), ("speeds up", 1.0, np.inf))
SPEED_BANDS_MPS = ((0.0, 2.0), (2.0, 5.0), (5.0, 9.0), (9.0, 40.0))
MIN_STATES = 5  # bands with fewer states are left out


def probe(model_id: str, families: list[str], seeds: range) -> np.ndarray:
    """Rows (logged speed m/s, its change over the next 2 s, the goal's distance less the log's
    2 s distance m, the log's 2 s distance m, the scene's desired speed m/s)."""
    from planner_core.models.expert import desired_speed_of
    from planner_core.models.registry import build_planner

    planner = build_planner(model_id)
    rows = []
    for scene, t, _, plan in plans_on_the_log(planner, families, seeds, STEP_EVERY, GOAL_STEPS):
        log = scene.ego
        logged = float(np.hypot(log.x[t + GOAL_STEPS] - log.x[t], log.y[t + GOAL_STEPS] - log.y[t]))
        rows.append((float(log.speed[t]), float(log.speed[t + GOAL_STEPS] - log.speed[t]),
                     float(np.hypot(*plan.goal_m)) - logged, logged, desired_speed_of(scene)))
    return np.array(rows).reshape(-1, 5)


def bands(rows: np.ndarray) -> Iterator[tuple[str, float, float, np.ndarray]]:
    """(change band name, low speed, high speed, its rows) for each band of the log's speed change
    (column 1) and speed (column 0) that holds at least MIN_STATES rows."""
    for name, lo_change, hi_change in CHANGE_BANDS_MPS:
        changing = (rows[:, 1] >= lo_change) & (rows[:, 1] < hi_change)
        for lo, hi in SPEED_BANDS_MPS:
            band = rows[changing & (rows[:, 0] >= lo) & (rows[:, 0] < hi)]
            if len(band) >= MIN_STATES:
                yield name, lo, hi, band


def band_lines(model_id: str, rows: np.ndarray) -> list[str]:
    """One line per band of speed change and speed with at least MIN_STATES states: the median
    shortfall in metres and as a share of the log's distance; then the correlation of the
    shortfall with the desired speed over the states that speed up."""
    out = []
    for name, lo, hi, band in bands(rows):
        share = np.median(band[:, 2] / np.maximum(band[:, 3], 1.0))
        out.append(f"{model_id} {name} at {lo:g}-{hi:g} m/s: {len(band)} states, "
                   f"log goes {np.median(band[:, 3]):.1f} m; "
                   f"goal {np.median(band[:, 2]):+.2f} m beyond it ({share:+.1%})")
    up = rows[rows[:, 1] >= 1.0]
    if len(up) >= MIN_STATES and np.ptp(up[:, 4]) > 0 and np.ptp(up[:, 2]) > 0:
        out.append(f"{model_id} speeding up: shortfall against the scene's desired speed, correlation "
                   f"{np.corrcoef(up[:, 4], up[:, 2])[0, 1]:+.2f} over {len(up)} states")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.goal_reach", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["M3", "M2d"])
    p.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    add_seeds_argument(p, (9500, 9518))
    args = p.parse_args(argv)
    seeds = fresh_seeds(p, args.seeds)
    from planner_core.models.registry import HEATMAP_IDS

    goalless = [m for m in args.models if m not in HEATMAP_IDS]
    if goalless:
        verb = "picks" if len(goalless) == 1 else "pick"
        p.error(f"--models: {', '.join(goalless)} {verb} no goal; give heatmap models ({', '.join(HEATMAP_IDS)})")
    for model_id in args.models:
        for line in band_lines(model_id, probe(model_id, args.families, seeds)):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
