"""Suites of scenes x planners in closed loop -> a results folder reproducing the paper's tables.

`run_evaluation(EvalConfig) -> Path` runs every (scene, planner) pair, nominal and (optionally)
from a perturbed out-of-distribution start, in worker processes, and writes:

    <out>/config.json                  the EvalConfig
    <out>/jobs/<model>/<scene>.json    one model's rows and results on one scene, with the
                                       settings they were run under, written as soon as done
    <out>/scenes/<model>/<variant>/<scene>.json   one SceneResult each (failures with steps)
    <out>/results.csv                  one row per (scene, model, variant)
    <out>/report.md                    Tables I-III beside the paper's figures, the real logs'
                                       verdicts, wall times, the failures that dominate per model
    <out>/failures.png, wall_times.png the last two as pictures (report.md shows them)
    <out>/recordings/<scene>-<model>.rrd   written by the heatviz layer (`heatviz eval --record`),
                                       never here: report.md's failure table points at them

Results are sorted and every random draw is seeded by scene id, so they do not depend on the
number of workers (only the wall times do). Ctrl-C or SIGTERM stops a run with the scenes
already done kept in `jobs/`; `resume=True` (`--resume`) skips each (scene, model) whose job
file was written under the same settings (scene, model and its checkpoint, OOD, agents, steps,
a Lyft scene's agent threshold; not the suites, which do not change a result). So an interrupted
run finishes with the results of an uninterrupted one, and a model added to a finished folder
(or run into it by another process) is the only one that runs.
`main(argv) -> int` is the command line behind `heatviz eval`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from planner_core import simulation as sim
from planner_core.evaluation.backends import Items, run_jobs
from planner_core.evaluation.figures import FAILURES_PNG
from planner_core.evaluation.jobs import Backend, EvalConfig, EvalInterrupted, Job, check_checkpoints, jobs_of
from planner_core.evaluation.report import RECORDINGS_DIR, TRIAGE_PAGE
from planner_core.evaluation.results import (
    JOBS_DIR,
    checkpoint_digests,
    checkpoint_goal_selections,
    job_settings,
    read_job,
    write_config,
    write_job,
    write_results,
)
from planner_core.runtime.command_line import (
    AGENT_THRESHOLD_HELP,
    EXIT_DATA,
    EXIT_USAGE,
    OneLineArgumentParser,
    add_driving_flags,
    agent_threshold_arg,
    goal_selection_of,
)
from planner_core.runtime.interrupts import EXIT_INTERRUPTED, sigterm_raises_keyboard_interrupt
from planner_core.sources import LYFT_AGENT_THRESHOLD


def run_evaluation(config: EvalConfig) -> Path:
    """Run the evaluation and write the results folder; returns its path. Raises
    EvalInterrupted on Ctrl-C (or SIGTERM, under `heatviz eval`) with the finished scenes kept."""
    check_checkpoints(config.models)
    out_dir = Path(config.out_dir)
    started = time.perf_counter()
    jobs = jobs_of(config)
    digests = checkpoint_digests(config.models)
    own_selections = checkpoint_goal_selections(config.models)
    settings = {(job.scene_id, m): job_settings(job, m, digests, own_selections) for job in jobs for m in job.models}
    done: dict[tuple[str, str], Items] = {
        (job.scene_id, m): items for job in jobs for m in job.models if config.resume
        for items in [read_job(out_dir, job, m, settings[(job.scene_id, m)])] if items is not None}
    todo = [dataclasses.replace(job, models=missing) for job in jobs
            for missing in [tuple(m for m in job.models if (job.scene_id, m) not in done)] if missing]
    if config.resume and config.progress:
        print(f"resuming {out_dir}: {len(done)} of {len(settings)} (scene, model) results already done; "
              f"{len(todo)} scenes to run", file=sys.stderr)
    written = [False]

    def on_done(job: Job, items: Items) -> None:
        if not written[0]:  # the folder appears with the first result, not before
            write_config(out_dir, config)
            written[0] = True
        for model in job.models:
            key = (job.scene_id, model)
            done[key] = [item for item in items if item[0].model == model]
            write_job(out_dir, *key, settings[key], done[key])

    try:
        run_jobs(todo, config, on_done)
    except KeyboardInterrupt:
        whole = sum(all((job.scene_id, m) in done for m in job.models) for job in jobs)
        raise EvalInterrupted(whole, len(jobs), out_dir) from None
    items = [item for job in jobs for m in job.models for item in done[(job.scene_id, m)]]
    return write_results(out_dir, config, items, time.perf_counter() - started, own_selections)


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    """The `heatviz eval` arguments (pass a subparser to fill it)."""
    p = parser or OneLineArgumentParser(prog="heatviz eval", description="closed-loop evaluation over suites")
    p.add_argument("--suite", nargs="+", default=["paper-50"], help="suites: paper-50, collision-1000")
    p.add_argument("--models", nargs="+", required=True, help="planner ids, e.g. log expert M0 M2d")
    p.add_argument("--scenes", nargs="+", default=None, help="evaluate only these scene ids")
    p.add_argument("--scenes-from", nargs="+", default=None, type=Path, metavar="FOLDER",
                   help="evaluate every real log under these folders (with --scenes' ids): each AV2 log or "
                        "scenario folder and every scene of each .zarr store")
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1) - 1))
    p.add_argument("--out", type=Path, default=Path("results") / time.strftime("eval-%Y%m%d-%H%M%S"))
    p.add_argument("--agents", choices=[m.value for m in sim.AgentsMode], default=sim.AgentsMode.LOG.value)
    p.add_argument("--no-ood", action="store_true", help="skip Table III (perturbed starts)")
    p.add_argument("--ood-seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="closed-loop steps per scene (default: all)")
    p.add_argument("--backend", choices=[b.value for b in Backend], default=Backend.PROCESS.value)
    p.add_argument("--resume", action="store_true",
                   help="reuse the results in --out: each (scene, model) already done under the same settings is "
                        "kept, so an interrupted run finishes and an added model or suite runs only what is new")
    p.add_argument("--agent-threshold", type=agent_threshold_arg, default=LYFT_AGENT_THRESHOLD, metavar="P",
                   help=AGENT_THRESHOLD_HELP)
    add_driving_flags(p)
    p.add_argument("--no-progress", action="store_true")
    return p


def scene_ids_of(args: argparse.Namespace) -> tuple[str, ...] | None:
    """--scenes, then the real logs found under each --scenes-from folder, each id once; None
    when neither is given (the suites' scenes)."""
    from planner_core.sources.discover import real_log_ids

    found = [sid for folder in args.scenes_from or () for sid in real_log_ids(folder)]
    ids = tuple(dict.fromkeys([*(args.scenes or ()), *found]))
    return ids or None


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    return EvalConfig(models=tuple(args.models), out_dir=args.out, suites=tuple(args.suite),
                      scene_ids=scene_ids_of(args), workers=args.workers,
                      ood=not args.no_ood, ood_seed=args.ood_seed, agents=sim.AgentsMode(args.agents),
                      num_steps=args.steps, backend=Backend(args.backend), progress=not args.no_progress,
                      resume=args.resume, agent_threshold=args.agent_threshold,
                      ego_model=sim.EgoModel(args.ego_model), goal_selection=goal_selection_of(args))


def _positional_hint(word: str) -> str:
    """What a bare word after `heatviz eval` (which takes flags only) was likely meant as."""
    from planner_core.models.registry import PLANNERS
    from planner_core.sources.synthetic.suites import SUITES

    flag = "--suite" if word in SUITES else "--models" if word in PLANNERS else "--scenes"
    return (f"eval takes flags, not {word!r}: pass it as {flag} {word} "
            f"(e.g. heatviz eval --models M2d --suite paper-50; see heatviz eval --help)")


def main(argv: Sequence[str] | None = None,
         extend_parser: Callable[[argparse.ArgumentParser], None] | None = None,
         after_run: Callable[[Path, argparse.Namespace], None] | None = None) -> int:
    """`heatviz eval`; a caller may add flags (`extend_parser`) and act on the finished results
    folder before the tables are printed (`after_run`: heatviz writes recordings there; its
    ValueErrors are one-line errors as the run's are)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and not argv[0].startswith("-"):  # `heatviz eval paper-50`, `heatviz eval M2d`
        print(f"heatviz eval: error: {_positional_hint(argv[0])}", file=sys.stderr)
        return EXIT_USAGE
    parser = build_parser()
    if extend_parser is not None:
        extend_parser(parser)
    args = parser.parse_args(argv)
    sigterm_raises_keyboard_interrupt()
    out_given = any(a == "--out" or a.startswith("--out=") for a in argv)
    if args.resume and not out_given:
        print("heatviz eval: error: --resume needs the --out folder of the run to finish", file=sys.stderr)
        return EXIT_USAGE
    try:
        out = run_evaluation(config_from_args(args))
        if after_run is not None:
            after_run(out, args)
    except ValueError as err:  # EvalError, SceneIdError, SimConfigError, CheckpointError: one line
        from planner_core.sources.real_log import LogReadError
        from planner_core.training.checkpoint import CheckpointError

        print(f"heatviz eval: error: {err}", file=sys.stderr)
        return EXIT_DATA if isinstance(err, (CheckpointError, LogReadError)) else EXIT_USAGE
    except EvalInterrupted as stop:
        again = [a for a in argv if a != "--resume"]
        if not out_given:
            again += ["--out", str(stop.out_dir)]
        print(f"heatviz eval: interrupted after {stop.done} of {stop.total} scenes; their results are kept in "
              f"{stop.out_dir / JOBS_DIR}; finish with: heatviz eval {shlex.join(again)} --resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    tables = (out / "report.md").read_text().split("\n## Wall time per scene")[0]
    print(tables.rstrip() + "\n")
    recorded = f", {RECORDINGS_DIR}/ and {TRIAGE_PAGE}" if (out / TRIAGE_PAGE).is_file() else ""
    print(f"results in {out} (report.md with wall times and failures, results.csv, scenes/, {FAILURES_PNG}{recorded})")
    return 0
