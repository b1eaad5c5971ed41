"""Which tracker passes more? Shipped models over fresh procedural scenes, from the logged start
and from the evaluation's perturbed start, under variants of the shared tracker's limits:

    python -m benchmarks.tracker_variants --models M2d M3 --seeds 9400 9436 \\
        --trackers "" lookahead_s=1.0 anticipation_s=1.0

Each --trackers entry lists TrackerLimits fields (comma-separated NAME=VALUE) that replace the
shared tracker's; the empty entry "" is the shared tracker itself. For each model and variant it
prints the passes from the logged start and from the perturbed starts the realism filter keeps, per
family, and the runs with an at-fault collision. The runs are the evaluation's own
(`planner_core.evaluation.jobs.evaluate_job`), so the shared tracker's line gives `heatviz eval`'s
verdicts for those scenes. About 6 minutes a model and variant over 180 scenes with 2 workers on
the 2-core machine.

`--plot SCENE --out P.png` draws instead how each model drives SCENE from its logged start under
each tracker: its signed distance from the logged path (left of it positive) and its speed less
the log's at the same step, a cross where the run first fails:

    python -m benchmarks.tracker_variants --models M2d --trackers "" lookahead_s=1.0 \\
        --plot intersection-9310 --out docs/images/tracker-variants-intersection-9310.png
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.figure_path import checked_figure_path
from benchmarks.fresh_seeds import add_seeds_argument, fresh_seeds

FAMILIES = ("follow", "lanechange", "intersection", "nudge", "slowlead")
FAMILY_LABELS = ("LF", "LC", "INT", "NUDGE", "SL")


def parse_tracker(text: str):
    """`NAME=VALUE,...` as TrackerLimits (planner_core.simulation.tracker.tracker_from_fields), its
    refusal as argparse's one-line error."""
    from planner_core.simulation.tracker import TrackerConfigError, tracker_from_fields

    try:
        return tracker_from_fields(text)
    except TrackerConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@dataclass(frozen=True)
class Tally:
    """One model under one tracker: passes per family from the logged start and from the kept
    perturbed starts, how many of each were run, and the runs with an at-fault collision."""

    nominal: tuple[int, ...]
    nominal_runs: int
    perturbed: tuple[int, ...]
    perturbed_runs: int
    at_fault_runs: int

    @property
    def passes(self) -> int:
        return sum(self.nominal) + sum(self.perturbed)


def tally(rows: Iterable, model: str) -> Tally:
    """`model`'s evaluated rows (planner_core.evaluation.jobs.Row) counted as a Tally."""
    passed: Counter[tuple[str, str]] = Counter()
    runs: Counter[str] = Counter()
    at_fault = 0
    for row in rows:
        if row.model != model or not row.evaluated:
            continue
        family = row.scene_id.split("-")[0]
        runs[row.variant] += 1
        passed[(row.variant, family)] += bool(row.passed)
        at_fault += row.at_fault_collisions > 0
    return Tally(tuple(passed[("nominal", f)] for f in FAMILIES), runs["nominal"],
                 tuple(passed[("ood", f)] for f in FAMILIES), runs["ood"], at_fault)


def tally_line(model: str, label: str, t: Tally) -> str:
    def families(counts: Sequence[int]) -> str:
        return ", ".join(f"{name} {n}" for name, n in zip(FAMILY_LABELS, counts))

    return (f"{model} [{label}]: logged start {sum(t.nominal)}/{t.nominal_runs} ({families(t.nominal)}); "
            f"perturbed {sum(t.perturbed)}/{t.perturbed_runs} ({families(t.perturbed)}); "
            f"{t.passes} passes; at-fault collision runs {t.at_fault_runs}")


def run_variant(models: tuple[str, ...], scene_ids: Sequence[str], limits, workers: int, steps: int | None,
                progress: bool) -> list:
    """Every scene for every model under `limits`, from the logged and the perturbed start: the rows."""
    from planner_core import simulation as sim
    from planner_core.evaluation.backends import run_jobs
    from planner_core.evaluation.jobs import EvalConfig, Job

    jobs = [Job(s, (), models, True, 0, sim.AgentsMode.LOG, steps, tracker=limits) for s in scene_ids]
    rows: list = []
    config = EvalConfig(models=models, out_dir=Path("."), workers=workers, progress=progress)
    run_jobs(jobs, config, lambda job, items: rows.extend(row for row, _ in items))
    return rows


@dataclass(frozen=True)
class DriveTrace:
    """One model's drive of a scene under one tracker, per step from the start: the log step, the
    signed distance from the logged path (m, left positive), the speed less the log's (m/s), and
    the step of the first failure (None where it passes)."""

    t: np.ndarray
    lateral_m: np.ndarray
    speed_over_log_mps: np.ndarray
    first_fail_step: int | None


def drive_trace(scene, planner, limits) -> DriveTrace:
    from planner_core import simulation as sim
    from planner_core.models.learned import Rasterizers
    from planner_core.world.geometry import project_to_polyline

    run = sim.run_scene(scene, planner, sim.SimConfig(tracker=limits), Rasterizers(scene).for_planner(planner))
    rollout, log = run.rollout, scene.ego
    lateral = project_to_polyline(np.stack([rollout.x, rollout.y], -1), np.stack([log.x, log.y], -1))[1]
    first = min((f.t for f in run.result.failures), default=None)
    return DriveTrace(rollout.t, lateral, rollout.speed - log.speed[rollout.t], first)


def plot(scene_id: str, traces: dict[str, DriveTrace], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for label, trace in traces.items():
        line, = top.plot(trace.t, trace.lateral_m, label=label)
        bottom.plot(trace.t, trace.speed_over_log_mps, color=line.get_color())
        if trace.first_fail_step is not None:
            i = int(np.searchsorted(trace.t, trace.first_fail_step))
            i = min(i, len(trace.t) - 1)
            top.plot(trace.t[i], trace.lateral_m[i], "x", color=line.get_color(), ms=10, mew=2)
    for ax in (top, bottom):
        ax.axhline(0.0, color="grey", lw=0.8, ls=":")
    top.set_ylabel("from the logged path (m, left +)")
    bottom.set_ylabel("speed less the log's (m/s)")
    bottom.set_xlabel("log step (0.1 s); x: the run's first failure")
    top.set_title(f"{scene_id} from its logged start, by tracker")
    top.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.tracker_variants", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["M2d", "M3"])
    add_seeds_argument(p, (9400, 9436), "scenes of every family")
    p.add_argument("--trackers", nargs="+", type=parse_tracker, default=[parse_tracker("")], metavar="NAME=VALUE,...",
                   help='TrackerLimits fields that replace the shared tracker\'s; "" is the shared tracker')
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--steps", type=int, default=None, help="steps per run (default: the whole scene)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--plot", metavar="SCENE", help="draw SCENE's drives under each tracker instead of the tallies")
    p.add_argument("--out", default="tracker-variants.png", help="the picture of --plot (.png)")
    args = p.parse_args(argv)
    seeds = fresh_seeds(p, args.seeds)
    out = checked_figure_path(p, "--out", args.out) if args.plot else None
    if args.workers < 1 or (args.steps is not None and args.steps < 1):
        p.error(f"--workers and --steps must be positive, got {args.workers} and {args.steps}")
    from planner_core.evaluation.jobs import EvalConfig, EvalError, check_checkpoints

    from planner_core.simulation.tracker import tracker_label

    models = tuple(args.models)
    try:
        EvalConfig(models=models, out_dir=Path("."))  # unknown or repeated models
        check_checkpoints(models)
    except EvalError as exc:
        p.error(str(exc))
    if args.plot:
        from planner_core.models.registry import build_planner
        from planner_core.sources import load_scene

        try:
            scene = load_scene(args.plot)
        except ValueError as exc:  # an unknown or unreadable scene id
            p.error(f"--plot {args.plot}: {exc}")
        traces = {f"{model} [{tracker_label(limits)}]": drive_trace(scene, build_planner(model), limits)
                  for model in models for limits in args.trackers}
        plot(args.plot, traces, out)
        print(f"wrote {out}")
        return 0
    scene_ids = [f"{family}-{seed:04d}" for family in FAMILIES for seed in seeds]
    for limits in args.trackers:
        rows = run_variant(models, scene_ids, limits, args.workers, args.steps, not args.no_progress)
        for model in models:
            print(tally_line(model, tracker_label(limits), tally(rows, model)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
