"""How far does a perturbed start drift before the tracker turns it back? Closed loop from the
evaluation's out-of-distribution starts (planner_core.simulation.perturb, perturb seed 0) of fresh
procedural scenes (seeds 9000-9999), for each model under each pure-pursuit lookahead of the
shared tracker (TrackerLimits.lookahead_s, seconds of the current speed):

    python -m benchmarks.ood_turn_back --models M3 M2d --lookahead-s 1.0 0.6 --seeds 9036 9048 \\
        --plot lanechange-9000 --out docs/images/ood-turn-back.png

Over the first 3 s of each start that the realism filter keeps, it prints the median of how much
further from its logged path the ego gets than it started (m: the outward drift before it turns
back), the median time until it is back within 0.5 m of that path (s; starts that do not get back
within the 3 s count as 3 s), and how many of the starts have left the road or the route by then.
`--plot SCENE` draws the ego's distance from its logged path over those 3 s, one line per model
and lookahead.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.figure_path import checked_figure_path
from benchmarks.fresh_seeds import add_seeds_argument, fresh_seeds

FAMILIES = ("follow", "lanechange", "intersection", "nudge", "slowlead")
WINDOW_STEPS = 30  # 3 s
BACK_WITHIN_M = 0.5
EARLY_FAILURES = ("off_road", "off_route")


@dataclass(frozen=True)
class TurnBack:
    """One start under one lookahead: the ego's distance from its logged path per step (m, from
    the start on), and whether it left the road or the route within the window."""

    scene_id: str
    distance_m: np.ndarray
    left_early: bool

    @property
    def drift_m(self) -> float:
        return float(self.distance_m.max() - self.distance_m[0])

    @property
    def back_s(self) -> float:
        back = np.flatnonzero(self.distance_m <= BACK_WITHIN_M)
        return 0.1 * float(back[0]) if len(back) else 0.1 * WINDOW_STEPS


def distance_from_path(path_xy: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(T,) distance of each point (T, 2) from the polyline path_xy (N, 2), metres."""
    from planner_core.world.geometry import project_to_polyline

    return np.abs(project_to_polyline(xy, path_xy)[1])


def turn_back(scene_id: str, planner, lookahead_s: float) -> TurnBack | None:
    """`planner`'s drive from the start under `lookahead_s`, or None where the realism filter
    rejects the start."""
    from planner_core import simulation as sim
    from planner_core.models.learned import Rasterizers
    from planner_core.simulation.perturb import PerturbConfig, perturb
    from planner_core.simulation.tracker import TrackerLimits
    from planner_core.sources import load_scene

    scene = load_scene(scene_id)
    config = sim.SimConfig(num_steps=WINDOW_STEPS + 1,
                           tracker=dataclasses.replace(TrackerLimits(), lookahead_s=lookahead_s))
    case = perturb(scene, config.start_step, config.history_steps, PerturbConfig(), 0)
    if case.rejected is not None:
        return None
    run = sim.run_scene(case.scene, planner, config, Rasterizers(case.scene).for_planner(planner), case.start)
    xy = np.stack([run.rollout.x, run.rollout.y], -1)
    path = np.stack([scene.ego.x, scene.ego.y], -1)
    left = any(f.reason.value in EARLY_FAILURES for f in run.result.failures)
    return TurnBack(scene_id, distance_from_path(path, xy), left)


def summary_line(model_id: str, lookahead_s: float, runs: list[TurnBack]) -> str:
    drift = np.median([r.drift_m for r in runs])
    back = np.median([r.back_s for r in runs])
    left = sum(r.left_early for r in runs)
    return (f"{model_id} lookahead {lookahead_s:g} s: {len(runs)} starts, outward drift median {drift:.2f} m, "
            f"back within {BACK_WITHIN_M:g} m after {back:.1f} s (median), off the road or route within 3 s: {left}")


def plot(scene_id: str, curves: dict[str, TurnBack], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for label, run in curves.items():
        ax.plot(0.1 * np.arange(len(run.distance_m)), run.distance_m, label=label + (" (leaves)" if run.left_early else ""))
    ax.axhline(BACK_WITHIN_M, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("time since the perturbed start (s)")
    ax.set_ylabel("distance from the logged path (m)")
    ax.set_title(f"{scene_id}, perturbed start: the tracker's pure-pursuit lookahead")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.ood_turn_back", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["M3"])
    p.add_argument("--lookahead-s", nargs="+", type=float, default=[1.0, 0.6], metavar="S")
    p.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    add_seeds_argument(p, (9036, 9048))
    p.add_argument("--plot", metavar="SCENE", help="draw this scene's perturbed start (any scene id)")
    p.add_argument("--out", type=Path, default=Path("ood-turn-back.png"))
    args = p.parse_args(argv)
    seeds = fresh_seeds(p, args.seeds)
    if args.plot:
        args.out = checked_figure_path(p, "--out", args.out)
    if any(not np.isfinite(s) or s <= 0 for s in args.lookahead_s):
        p.error(f"--lookahead-s must be seconds > 0, got {' '.join(f'{s:g}' for s in args.lookahead_s)}")
    from planner_core.models.registry import build_planner

    planners = {model_id: build_planner(model_id) for model_id in args.models}  # loaded once, reset per drive
    scene_ids = [f"{family}-{seed:04d}" for family in args.families for seed in seeds]
    for model_id, planner in planners.items():
        for lookahead in args.lookahead_s:
            runs = [r for r in (turn_back(s, planner, lookahead) for s in scene_ids) if r is not None]
            print(summary_line(model_id, lookahead, runs))
    if args.plot:
        curves = {f"{m}, {s:g} s": turn_back(args.plot, planner, s) for m, planner in planners.items()
                  for s in args.lookahead_s}
        if any(c is None for c in curves.values()):
            p.error(f"the perturbed start of {args.plot} is filtered out as unrealistic; --plot another scene")
        plot(args.plot, curves, args.out)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
