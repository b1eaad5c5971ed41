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
import collections
import csv
import dataclasses
import enum
import json
import multiprocessing
import os
import re
import shlex
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner_core.evaluation.figures import FAILURES_PNG, WALL_TIMES_PNG, write_figures
from planner_core.metrics import SceneResult
from planner_core.models.goal_selection import ARGMAX, GoalSelection
from planner_core.models.registry import HEATMAP_IDS
from planner_core.runtime.command_line import (
    AGENT_THRESHOLD_HELP,
    EXIT_DATA,
    EXIT_USAGE,
    OneLineArgumentParser,
    add_driving_flags,
    agent_threshold_arg,
    did_you_mean,
    goal_selection_of,
)
from planner_core.runtime.interrupts import EXIT_INTERRUPTED, ignore_stop_signals, sigterm_raises_keyboard_interrupt
from planner_core.runtime.progress import progress_bar
from planner_core.runtime.threads import inference_threads
from planner_core.simulation import loop as sim
from planner_core.simulation.expert import ExpertError
from planner_core.simulation.perturb import PerturbConfig, perturb
from planner_core.sources import LYFT_AGENT_THRESHOLD, check_agent_threshold
from planner_core.world.scene import Category, LightState, Scene

REFERENCE_PLANNERS = ("log", "expert")  # read the scene, need no raster


class EvalError(ValueError):
    """Evaluation settings that cannot run: unknown suite or model, missing checkpoint, no Ray."""


class EvalInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM during run_evaluation: `done` of `total` scenes have their results in
    `out_dir`/jobs (those kept from an earlier run included); resume=True finishes the run."""

    def __init__(self, done: int, total: int, out_dir: Path) -> None:
        super().__init__(f"interrupted after {done} of {total} scenes")
        self.done, self.total, self.out_dir = done, total, out_dir


class Backend(enum.Enum):
    PROCESS = "process"
    RAY = "ray"


class Variant(enum.Enum):
    NOMINAL = "nominal"
    OOD = "ood"  # perturbed start and agents (Table III)


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate. `scene_ids`, when given, replaces the suites' scenes (small runs);
    Table I needs the `collision-1000` suite, Tables II and III `paper-50`."""

    models: tuple[str, ...]
    out_dir: Path
    suites: tuple[str, ...] = ("paper-50",)
    scene_ids: tuple[str, ...] | None = None
    workers: int = 1
    ood: bool = True
    ood_seed: int = 0
    agents: sim.AgentsMode = sim.AgentsMode.LOG
    num_steps: int | None = None
    backend: Backend = Backend.PROCESS
    progress: bool = True
    resume: bool = False  # skip scenes whose results out_dir/jobs holds under the same settings
    agent_threshold: float = LYFT_AGENT_THRESHOLD  # Lyft agents' label filter (sources.check_agent_threshold)
    ego_model: sim.EgoModel = sim.EgoModel.TRACKER  # how learned planners' plans move the ego
    goal_selection: GoalSelection = ARGMAX  # the heatmap models' goal rule

    def __post_init__(self) -> None:
        from planner_core.models.registry import PLANNERS
        from planner_core.sources.synthetic.suites import SUITES, unknown_suite_message

        if not self.models:
            raise EvalError(f"no models given; valid models: {', '.join(PLANNERS)}")
        unknown = [m for m in self.models if m not in PLANNERS]
        if unknown:
            hint = did_you_mean(unknown[0], PLANNERS) if isinstance(unknown[0], str) else ""
            raise EvalError(f"unknown model {unknown[0]!r}; valid models: {', '.join(PLANNERS)}"
                            + (f"; {hint}" if hint else ""))
        if len(set(self.models)) != len(self.models):
            raise EvalError(f"models must be distinct, got {', '.join(self.models)}")
        bad = [s for s in self.suites if s not in SUITES]
        if bad:
            raise EvalError(unknown_suite_message(bad[0]))
        if self.workers < 1:
            raise EvalError(f"workers must be >= 1, got {self.workers}")
        if self.num_steps is not None and (isinstance(self.num_steps, bool) or self.num_steps < 1):
            raise EvalError(f"steps must be a positive number, got {self.num_steps}")
        if not isinstance(self.backend, Backend) or not isinstance(self.agents, sim.AgentsMode):
            raise EvalError("backend must be a Backend and agents an AgentsMode")
        if not isinstance(self.ego_model, sim.EgoModel) or not isinstance(self.goal_selection, GoalSelection):
            raise EvalError("ego_model must be an EgoModel and goal_selection a GoalSelection")
        if self.scene_ids is not None and not self.scene_ids:
            raise EvalError("scene_ids, when given, must name at least one scene")
        suites = [s for s in self.scene_ids or () if s in SUITES]
        if suites:
            raise EvalError(f"{suites[0]!r} is a suite, not a scene id: run it with --suite {suites[0]} "
                            f"(--scenes takes scene ids, e.g. follow-0000)")
        try:
            check_agent_threshold(self.agent_threshold)
        except ValueError as exc:
            raise EvalError(str(exc)) from None


@dataclass(frozen=True)
class Job:
    """One scene for some models, so that each worker builds the scene once; results are
    kept per (scene, model)."""

    scene_id: str
    suites: tuple[str, ...]
    models: tuple[str, ...]
    ood: bool
    ood_seed: int
    agents: sim.AgentsMode
    num_steps: int | None
    agent_threshold: float = LYFT_AGENT_THRESHOLD
    ego_model: sim.EgoModel = sim.EgoModel.TRACKER
    goal_selection: GoalSelection = ARGMAX


@dataclass(frozen=True)
class Row:
    """One (scene, model, variant) result, flat for the CSV."""

    scene_id: str
    suites: str  # "+"-joined
    category: str
    model: str
    variant: str
    evaluated: bool  # False: an OOD case filtered out as unrealistic
    filtered_reason: str
    passed: bool
    fail_reasons: str  # ";"-joined FailReason values
    first_fail_step: int
    collisions: int
    at_fault_collisions: int
    rear_collisions: int
    red_lights: int
    planner_faults: int
    progress_ratio: float
    min_ttc_s: float
    comfortable: bool
    score: float
    steps: int
    wall_s: float
    failure_steps: str = ""  # ";"-joined reason@step, every failure in step order
    unavailable: str = ""  # ";"-joined Unavailable values: checks the scene's data cannot support


def result_json(result: SceneResult) -> dict:
    """A SceneResult as plain JSON types (enums by value)."""

    def plain(value):
        if isinstance(value, enum.Enum):
            return value.value
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        if isinstance(value, np.generic):  # numpy bools and numbers from the metrics
            return value.item()
        return value

    return plain(result)


PLANNER_CANNOT_DRIVE = "planner_cannot_drive"  # the planner refused the scene (the expert without a lane map)


class Unavailable(enum.Enum):
    """A check a scene's data cannot support; the verdict and score count it as met."""

    OFF_ROAD = "off_road"  # no drivable area
    ROUTE = "route"  # no route: off-route, progress and the category's end-of-scene rules
    RED_LIGHT = "red_light"  # no signalised stop line whose light the log knows


UNAVAILABLE_LABEL = {Unavailable.OFF_ROAD: "off-road (no map)", Unavailable.ROUTE: "route and progress (no route)",
                     Unavailable.RED_LIGHT: "red lights (no lights)"}


def unavailable_checks(scene: Scene) -> tuple[Unavailable, ...]:
    """The checks `scene` cannot support, in Unavailable's order."""
    signalised = sorted({stop.light_id for stop in scene.map.stop_lines if stop.light_id is not None})
    lights = bool((scene.light_states[:, signalised] != LightState.UNKNOWN).any()) if signalised else False
    missing = {Unavailable.OFF_ROAD: not scene.map.drivable_areas, Unavailable.ROUTE: scene.route is None,
               Unavailable.RED_LIGHT: not lights}
    return tuple(check for check in Unavailable if missing[check])


def failure_steps(failures) -> str:
    """A SceneResult's failures as "reason@step;..." (the CSV's failure_steps)."""
    return ";".join(f"{f.reason.value}@{f.t}" for f in failures)


def evaluate_job(job: Job) -> list[tuple[Row, dict | None]]:
    """Run one scene for every model (and its OOD variant); rows and per-scene JSON."""
    from planner_core.models.registry import build_planner
    from planner_core.sources import load_scene

    scene = load_scene(job.scene_id, job.agent_threshold)
    config = sim.SimConfig(num_steps=job.num_steps, agents=job.agents, ego_model=job.ego_model)
    from planner_core.models.learned import Rasterizers

    needs_raster = any(m not in REFERENCE_PLANNERS for m in job.models)
    rasterizers = Rasterizers(scene)
    cases: list[tuple[Variant, object]] = [(Variant.NOMINAL, None)]
    if job.ood:
        cases.append((Variant.OOD, perturb(scene, config.start_step, config.history_steps, PerturbConfig(), job.ood_seed)))
    out = []
    unavailable = ";".join(check.value for check in unavailable_checks(scene))
    for model in job.models:
        planner = build_planner(model, job.goal_selection)
        for variant, case in cases:
            base = {"scene_id": job.scene_id, "suites": "+".join(job.suites), "category": _category(scene.category),
                    "model": model, "variant": variant.value, "unavailable": unavailable}
            if case is not None and case.rejected is not None:
                out.append((Row(**base, evaluated=False, filtered_reason=case.rejected.value, passed=False, fail_reasons="",
                                first_fail_step=-1, collisions=0, at_fault_collisions=0, rear_collisions=0, red_lights=0,
                                planner_faults=0, progress_ratio=0.0, min_ttc_s=0.0, comfortable=False, score=0.0,
                                steps=0, wall_s=0.0), None))
                continue
            the_scene = scene if case is None else case.scene
            the_raster = None
            if needs_raster:  # the perturbed scene is another scene: its own rasterizer
                the_raster = (rasterizers if case is None else Rasterizers(the_scene)).for_planner(planner)
            try:
                run = sim.run_scene(the_scene, planner, config, the_raster, None if case is None else case.start)
            except ExpertError as exc:  # e.g. the expert on a log without a lane map: this model fails here
                out.append((Row(**base, evaluated=True, filtered_reason="", passed=False,
                                fail_reasons=PLANNER_CANNOT_DRIVE, first_fail_step=config.start_step, collisions=0,
                                failure_steps=f"{PLANNER_CANNOT_DRIVE}@{config.start_step}",
                                at_fault_collisions=0, rear_collisions=0, red_lights=0, planner_faults=0,
                                progress_ratio=0.0, min_ttc_s=0.0, comfortable=False, score=0.0, steps=0, wall_s=0.0),
                            {"passed": False, "failures": [{"reason": PLANNER_CANNOT_DRIVE, "message": str(exc)}]}))
                continue
            r = run.result
            row = Row(**base, evaluated=True, filtered_reason="", passed=r.passed,
                      fail_reasons=";".join(dict.fromkeys(f.reason.value for f in r.failures)),
                      first_fail_step=r.failures[0].t if r.failures else -1, collisions=r.num_collisions,
                      failure_steps=failure_steps(r.failures),
                      at_fault_collisions=r.num_at_fault_collisions, rear_collisions=r.num_rear_collisions,
                      red_lights=r.num_red_lights, planner_faults=r.num_planner_faults,
                      progress_ratio=round(r.progress_ratio, 6), min_ttc_s=round(r.min_ttc_s, 6),
                      comfortable=r.comfortable, score=round(r.score, 6), steps=run.rollout.num_steps,
                      wall_s=round(run.wall_s, 4))
            detail = result_json(r)
            detail["events"] = [result_json(e) for e in run.events]
            if case is not None:
                detail["perturbation"] = {"lateral_m": case.lateral_m, "heading_rad": case.heading_rad}
            out.append((row, detail))
    return out


def _category(category: Category | None) -> str:
    return category.value if category is not None else ""


def jobs_of(config: EvalConfig) -> list[Job]:
    """The jobs in a fixed order: scenes in suite order, each once with the suites it is in."""
    from planner_core.sources.synthetic.suites import suite_ids

    membership: dict[str, list[str]] = {}
    if config.scene_ids is not None:
        for sid in config.scene_ids:
            membership.setdefault(sid, []).extend(s for s in config.suites if sid in suite_ids(s))
    else:
        for suite in config.suites:
            for sid in suite_ids(suite):
                membership.setdefault(sid, []).append(suite)
    # OOD (Table III) is measured on paper-50 (or on the given scenes)
    return [Job(sid, tuple(suites), config.models,
                config.ood and (config.scene_ids is not None or "paper-50" in suites), config.ood_seed,
                config.agents, config.num_steps, config.agent_threshold, config.ego_model, config.goal_selection)
            for sid, suites in membership.items()]


def _check_checkpoints(models: Sequence[str]) -> None:
    from planner_core.models.registry import LEARNED_IDS, shipped_weights

    missing = [m for m in models if m in LEARNED_IDS and not shipped_weights(m).is_file()]
    if missing:
        raise EvalError(f"no shipped checkpoint for {', '.join(missing)} (expected {shipped_weights(missing[0])}); "
                        f"train with `heatviz train {missing[0]}`")


Items = list[tuple[Row, dict | None]]


def _indexed(numbered: tuple[int, Job]) -> tuple[int, Items]:
    index, job = numbered
    return index, evaluate_job(job)


def _run_jobs(jobs: list[Job], config: EvalConfig, on_done: Callable[[Job, Items], None]) -> None:
    """Run every job; `on_done(job, items)` is called as each finishes (in the order they finish,
    so that an interrupted run keeps what it did)."""
    if not jobs:
        return
    bar = progress_bar(total=len(jobs), desc="eval", unit="scene", disable=not config.progress)

    def finished(index: int, items: Items) -> None:
        on_done(jobs[index], items)
        bar.update()

    try:
        if config.backend is Backend.RAY:
            for index, items in _run_ray(jobs):
                finished(index, items)
        elif config.workers == 1:
            with inference_threads():  # as the worker processes do (1 thread each), less one core
                for index, job in enumerate(jobs):
                    finished(index, evaluate_job(job))
        else:
            ctx = multiprocessing.get_context("spawn")  # no inherited torch or BLAS threads
            with ctx.Pool(min(config.workers, len(jobs)), initializer=_worker_init) as pool:
                for index, items in pool.imap_unordered(_indexed, enumerate(jobs), chunksize=1):
                    finished(index, items)
            # leaving the block terminates the workers, on Ctrl-C too
    finally:
        bar.close()


def _worker_init() -> None:
    ignore_stop_signals()  # Ctrl-C reaches the whole process group; the parent stops the workers
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def _run_ray(jobs: list[Job]) -> Iterator[tuple[int, Items]]:
    """The same jobs as Ray tasks (on the cluster `ray.init()` finds through RAY_ADDRESS, or a
    local one), yielded as (index, items) in the order they finish."""
    try:
        import ray
    except ImportError:
        raise EvalError("--backend ray needs Ray, which is not installed: pip install 'heatviz[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS"), ignore_reinit_error=True, log_to_driver=False,
                 include_dashboard=False)
    task = ray.remote(num_cpus=1)(evaluate_job)
    index_of = {task.remote(job): index for index, job in enumerate(jobs)}
    pending = list(index_of)
    try:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                yield index_of[ref], ray.get(ref)
    finally:
        for ref in pending:  # interrupted: stop what has not run
            ray.cancel(ref, force=True)


# --------------------------------------------------------------------------------------------
# Writing the results
# --------------------------------------------------------------------------------------------

# The paper's figures (DESIGN.md): collisions / rear-end in 1000 scenes, fails in 50, passes per
# category, out-of-distribution pass rate. None where the paper gives no figure for a model.
PAPER_TABLE_I = {"M0": (11, 9, 13), "M1": (27, 18, 21), "M2d": (8, 5, 4)}
PAPER_TABLE_II = {"M0": (None, None, None, 5), "M2d": (8, 13, 10, 15)}
PAPER_TABLE_III = {"M0": 0.63, "M1": 0.48, "M2d": 0.94}
CATEGORY_ORDER = (Category.LANE_FOLLOWING, Category.LANE_CHANGING, Category.INTERSECTION, Category.FLEXIBILITY)
CATEGORY_LABEL = {Category.LANE_FOLLOWING: "LF", Category.LANE_CHANGING: "LC", Category.INTERSECTION: "INT",
                  Category.FLEXIBILITY: "FLEX"}


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def scene_file_stem(scene_id: str) -> str:
    """A file name for a scene id: built-in ids as they are; a real log's id (lyft:/path#0,
    av2:/path) has its path separators and prefix colon replaced, so it stays one file."""
    return re.sub(r"[^A-Za-z0-9_.#-]+", "_", scene_id).strip("_")


def _write_config(out_dir: Path, config: EvalConfig) -> None:
    def plain(v):
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, enum.Enum):
            return v.value
        return dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v

    _write_json(out_dir / "config.json", {f.name: plain(getattr(config, f.name)) for f in dataclasses.fields(config)})


def write_results(out_dir: Path, config: EvalConfig, items: list[tuple[Row, dict | None]], wall_s: float) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    items = sorted(items, key=lambda it: (it[0].model, it[0].variant, it[0].scene_id))
    _write_config(out_dir, config)
    for row, detail in items:
        if detail is not None:
            _write_json(out_dir / "scenes" / row.model / row.variant / f"{scene_file_stem(row.scene_id)}.json", detail)
    fields = [f.name for f in dataclasses.fields(Row)]
    with open(out_dir / "results.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for row, _ in items:
            writer.writerow(dataclasses.asdict(row))
    rows = [row for row, _ in items]
    write_figures(out_dir, config.models, rows)
    (out_dir / "report.md").write_text(report(config, rows, wall_s))
    return out_dir


def _fmt(value, total=None) -> str:
    if value is None:
        return "—"
    return f"{value}/{total}" if total is not None else str(value)


def is_real_log(scene_id: str) -> bool:
    from planner_core.sources import REAL_DATA_PREFIXES

    return scene_id.partition(":")[0] in REAL_DATA_PREFIXES


def _failures_cell(failure_steps_text: str) -> str:
    """"reason@12;reason@30;other@31" -> "reason (steps 12, 30), other (step 31)"."""
    steps: dict[str, list[str]] = {}
    for item in filter(None, failure_steps_text.split(";")):
        reason, _, step = item.rpartition("@")
        steps.setdefault(reason, []).append(step)
    return ", ".join(f"{reason} (step{'s' if len(at) > 1 else ''} {', '.join(at)})" for reason, at in steps.items()) or "—"


def _verdict_cell(row: Row) -> str:
    if not row.evaluated:
        return f"filtered out ({row.filtered_reason})"
    return "PASS" if row.passed else "FAIL"


def real_logs_section(config: EvalConfig, rows: list[Row]) -> list[str]:
    """The "Real logs" table: per real log (lyft:, av2:), planner and variant, the verdict, every
    failure with its log step, the score and the checks the log cannot support; no lines when
    the run has no real log."""
    real = [r for r in rows if is_real_log(r.scene_id)]
    if not real:
        return []
    scene_order = {sid: i for i, sid in enumerate(config.scene_ids or ())}
    variants = [v.value for v in Variant]
    real.sort(key=lambda r: (scene_order.get(r.scene_id, len(scene_order)), r.scene_id, config.models.index(r.model),
                             variants.index(r.variant)))
    lines = ["", "## Real logs", "",
             ("Each real log per planner: the verdict, every failure with the log step it happened at, the "
              "closed-loop score, and the checks the log's data cannot support (counted as met). Real logs have no "
              "category, so only the rules for every scene apply."), "",
             "| log | planner | variant | verdict | failures (log step) | score | unavailable checks |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in real:
        unavailable = ", ".join(UNAVAILABLE_LABEL[Unavailable(u)] for u in filter(None, r.unavailable.split(";")))
        lines.append(f"| {r.scene_id} | {r.model} | {r.variant} | {_verdict_cell(r)} | "
                     f"{_failures_cell(r.failure_steps) if r.evaluated else '—'} | "
                     f"{f'{r.score:.2f}' if r.evaluated else '—'} | {unavailable or 'none'} |")
    return lines


RECORDINGS_DIR = "recordings"
TRIAGE_PAGE = "triage.html"  # written by heatviz (heatviz.triage) with the recordings
FAILED_SCENES_HEADING = "## Failed scenes"


def recording_name(scene_id: str, model: str) -> str:
    """The file `heatviz eval --record` writes one (scene, model)'s nominal run to, in RECORDINGS_DIR."""
    return f"{scene_file_stem(scene_id)}-{model}.rrd"


@dataclass(frozen=True)
class Failure:
    """One failed (scene, model, variant): the failure that came first, its log step, the score."""

    scene_id: str
    model: str
    variant: str
    reason: str
    step: int
    score: float
    reasons: str  # every reason, ";"-joined, in the order they first happened


def failures_of(rows: Sequence[Row]) -> list[Failure]:
    """The failed rows (evaluated, not passed), in `rows`' order."""
    return [Failure(r.scene_id, r.model, r.variant, r.fail_reasons.split(";")[0], r.first_fail_step, r.score,
                    r.fail_reasons) for r in rows if r.evaluated and not r.passed]


def replay_flags(config: EvalConfig, model: str) -> list[str]:
    """The `heatviz replay` flags that drive `model` as the run did (those left at their default
    are left out)."""
    flags = ["--steps", str(config.num_steps)] if config.num_steps is not None else []
    if config.agents is not sim.AgentsMode.LOG:
        flags += ["--agents", config.agents.value]
    if config.ego_model is not sim.EgoModel.TRACKER:
        flags += ["--ego-model", config.ego_model.value]
    selection = config.goal_selection
    if model in HEATMAP_IDS:
        flags += ["--goal-blur", f"{selection.blur_sigma_px:g}"] if selection.blur_sigma_px else []
        flags += ["--goal-reachable"] if selection.reachable else []
        flags += ["--goal-hysteresis", f"{selection.hysteresis:g}"] if selection.hysteresis else []
        flags += ["--goal-subpixel"] if selection.subpixel else []
    if config.agent_threshold != LYFT_AGENT_THRESHOLD:
        flags += ["--agent-threshold", f"{config.agent_threshold:g}"]
    return flags


def recording_path(out_dir: Path, failure: Failure) -> Path | None:
    """The recording of a failure's run in `out_dir`, where one was written (nominal runs only:
    a replay starts from the logged state, not from a perturbed one)."""
    path = Path(out_dir) / RECORDINGS_DIR / recording_name(failure.scene_id, failure.model)
    return path if failure.variant == Variant.NOMINAL.value and path.is_file() else None


def open_command(config: EvalConfig, failure: Failure) -> str:
    """The one command that shows a failure at its step: its recording opened there, or, without
    one, the replay of its run (as the run drove it; an OOD start is not replayed)."""
    path = recording_path(config.out_dir, failure)
    if path is not None:
        return f"heatviz view {shlex.quote(str(path))} --at {failure.step}"
    words = ["heatviz", "replay", failure.scene_id, "--models", failure.model, *replay_flags(config, failure.model)]
    return shlex.join(words)


def failure_section(config: EvalConfig, rows: Sequence[Row]) -> list[str]:
    """The failure table of report.md: each failed (scene, model, variant) with its first failure,
    step, score and the command that opens it there; no lines when nothing failed."""
    failures = failures_of(rows)
    if not failures:
        return []
    lines = ["", FAILED_SCENES_HEADING, "",
             ("Each failure with the first reason it failed for, the log step it happened at and the closed-loop "
              "score; the last column opens it there (a recording of the run where `heatviz eval --record` wrote "
              "one, else the replay of the run; `heatviz triage` sorts and filters this table)."
              + (f" [{TRIAGE_PAGE}]({TRIAGE_PAGE}) shows it with each recorded failure's BEV at its step."
                 if (Path(config.out_dir) / TRIAGE_PAGE).is_file() else "")), "",
             "| scene | planner | variant | first failure | step | score | open it |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {f.scene_id} | {f.model} | {f.variant} | {f.reason} | {f.step} | {f.score:.2f} | "
              f"`{open_command(config, f)}` |" for f in failures]
    return lines


def refresh_failure_table(out_dir: Path) -> None:
    """Rewrite report.md's failure table from the run's results, so that it points at the
    recordings written since the report was (the rest of the report is kept as it is)."""
    out_dir = Path(out_dir)
    config, rows = load_config(out_dir), read_rows(out_dir)
    text = (out_dir / "report.md").read_text()
    head = text.split(f"\n{FAILED_SCENES_HEADING}\n")[0].rstrip("\n")
    tmp = out_dir / "report.md.partial"
    tmp.write_text("\n".join([head, *failure_section(config, rows)]) + "\n")
    os.replace(tmp, out_dir / "report.md")


class ResultsError(ValueError):
    """A folder that holds no evaluation results (or unreadable ones)."""


def load_config(out_dir: Path) -> EvalConfig:
    """The EvalConfig a run folder's config.json holds (out_dir as the folder is now named)."""
    path = Path(out_dir) / "config.json"
    try:
        data = json.loads(path.read_text())
        return EvalConfig(
            models=tuple(data["models"]), out_dir=Path(out_dir), suites=tuple(data["suites"]),
            scene_ids=tuple(data["scene_ids"]) if data["scene_ids"] is not None else None, workers=data["workers"],
            ood=data["ood"], ood_seed=data["ood_seed"], agents=sim.AgentsMode(data["agents"]),
            num_steps=data["num_steps"], backend=Backend(data["backend"]), progress=data["progress"],
            agent_threshold=data["agent_threshold"], ego_model=sim.EgoModel(data["ego_model"]),
            goal_selection=GoalSelection(**data["goal_selection"]))
    except FileNotFoundError:
        raise ResultsError(f"{str(out_dir)!r} holds no evaluation (no config.json); run heatviz eval --out "
                           f"{shlex.quote(str(out_dir))} first") from None
    except KeyError as exc:
        raise ResultsError(f"cannot read {str(path)!r}: it has no {exc.args[0]!r} setting (not written by "
                           "heatviz eval?)") from None
    except (OSError, ValueError, TypeError) as exc:
        raise ResultsError(f"cannot read {str(path)!r}: {exc}") from None


def read_rows(out_dir: Path) -> list[Row]:
    """results.csv of a run folder as Rows (typed as the dataclass says)."""
    path = Path(out_dir) / "results.csv"
    parse = {"str": str, "int": int, "float": float, "bool": lambda text: text == "True"}
    types = {f.name: parse[str(f.type)] for f in dataclasses.fields(Row)}
    try:
        with open(path, newline="") as f:
            return [Row(**{k: types[k](v) for k, v in line.items()}) for line in csv.DictReader(f)]
    except FileNotFoundError:
        raise ResultsError(f"{str(out_dir)!r} holds no evaluation results (no results.csv); run heatviz eval --out "
                           f"{shlex.quote(str(out_dir))} (or finish it with --resume) first") from None
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise ResultsError(f"cannot read {str(path)!r}: {exc}") from None


def report(config: EvalConfig, rows: list[Row], wall_s: float) -> str:
    """The Markdown report: Tables I-III (ours beside the paper's), wall times, failures."""
    models = config.models
    nominal = [r for r in rows if r.variant == Variant.NOMINAL.value]
    in_suite = lambda r, s: s in r.suites.split("+")
    if config.scene_ids is None:
        scenes = f"Suites: {', '.join(config.suites)}"
    else:  # the named scenes need not be in the suites
        in_suites = len({r.scene_id for r in nominal if r.suites})
        scenes = (f"Scenes: {len(config.scene_ids)} named with --scenes, {in_suites} of them in "
                  f"{' or '.join(config.suites)}")
    lines = ["# Closed-loop evaluation", "",
             f"Models: {', '.join(models)}. {scenes}. Agents: {config.agents.value}. "
             f"Ego: {config.ego_model.value}; heatmap goals: {config.goal_selection.describe()}. "
             f"Total wall time {wall_s:.1f} s with {config.workers} worker(s).", ""]

    lines += ["## Table I: collisions and fails", "",
              ("Collision cases / rear-end cases over `collision-1000` (scenes with at least one), total fails over "
               "`paper-50`; the paper's figures beside ours."), "",
              "| model | collisions | rear-end | fails | paper collisions | paper rear-end | paper fails |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for m in models:
        col = [r for r in nominal if r.model == m and in_suite(r, "collision-1000")]
        p50 = [r for r in nominal if r.model == m and in_suite(r, "paper-50")]
        c = f"{sum(r.collisions > 0 for r in col)}/{len(col)}" if col else "not run"
        rear = f"{sum(r.rear_collisions > 0 for r in col)}/{len(col)}" if col else "not run"
        fails = f"{sum(not r.passed for r in p50)}/{len(p50)}" if p50 else "not run"
        paper = PAPER_TABLE_I.get(m, (None, None, None))
        lines.append(f"| {m} | {c} | {rear} | {fails} | {_fmt(paper[0], 1000)} | {_fmt(paper[1], 1000)} | {_fmt(paper[2], 50)} |")

    lines += ["", "## Table II: pass cases per category (`paper-50`)", "",
              "| model | " + " | ".join(CATEGORY_LABEL[c] for c in CATEGORY_ORDER) + " | paper "
              + " | paper ".join(CATEGORY_LABEL[c] for c in CATEGORY_ORDER) + " |",
              "| --- |" + " --- |" * (2 * len(CATEGORY_ORDER))]
    paper_totals = (8, 13, 11, 18)
    for m in models:
        p50 = [r for r in nominal if r.model == m and (in_suite(r, "paper-50") or config.scene_ids is not None)]
        ours = []
        for cat in CATEGORY_ORDER:
            cat_rows = [r for r in p50 if r.category == cat.value]
            ours.append(f"{sum(r.passed for r in cat_rows)}/{len(cat_rows)}" if cat_rows else "—")
        paper = PAPER_TABLE_II.get(m, (None,) * 4)
        lines.append(f"| {m} | " + " | ".join(ours) + " | "
                     + " | ".join(_fmt(p, t) for p, t in zip(paper, paper_totals)) + " |")

    lines += ["", "## Table III: pass rate out of distribution", "",
              ("The ego's start shifted 1-3 m sideways and turned 0.2-0.6 rad, other agents' trajectories perturbed; "
               "unrealistic cases filtered out and counted."), "",
              "| model | pass rate | passed / evaluated | filtered out | paper |", "| --- | --- | --- | --- | --- |"]
    for m in models:
        ood = [r for r in rows if r.model == m and r.variant == Variant.OOD.value]
        ev = [r for r in ood if r.evaluated]
        paper = PAPER_TABLE_III.get(m)
        paper_cell = '—' if paper is None else f'{paper:.0%}'
        if not ood:  # --no-ood, or no scene with a perturbed start
            lines.append(f"| {m} | not run | — | — | {paper_cell} |")
            continue
        rate = f"{sum(r.passed for r in ev) / len(ev):.0%}" if ev else "none evaluated"
        filtered = collections.Counter(r.filtered_reason for r in ood if not r.evaluated)
        why = ", ".join(f"{k} {v}" for k, v in sorted(filtered.items()))
        lines.append(f"| {m} | {rate} | {sum(r.passed for r in ev)}/{len(ev)} | {sum(filtered.values())}"
                     + (f" ({why})" if why else "") + f" | {paper_cell} |")

    lines += real_logs_section(config, rows)

    lines += ["", "## Wall time per scene", "", f"![wall time per scene]({WALL_TIMES_PNG})", "",
              "| model | mean s / scene | steps / scene |", "| --- | --- | --- |"]
    for m in models:
        ev = [r for r in rows if r.model == m and r.evaluated]
        if ev:
            lines.append(f"| {m} | {sum(r.wall_s for r in ev) / len(ev):.2f} | {sum(r.steps for r in ev) / len(ev):.0f} |")

    lines += ["", "## Failures by reason", "", f"![failed scenes by their first failure]({FAILURES_PNG})", "",
              "Every reason a scene failed for (a scene can fail for several):", "",
              "| model | variant | reason | scenes |", "| --- | --- | --- | --- |"]
    for m in models:
        for variant in Variant:
            counts = collections.Counter(reason for r in rows if r.model == m and r.variant == variant.value
                                         for reason in r.fail_reasons.split(";") if reason)
            for reason, n in counts.most_common():
                lines.append(f"| {m} | {variant.value} | {reason} | {n} |")
    lines += failure_section(config, rows)
    return "\n".join(lines) + "\n"


JOBS_DIR = "jobs"


def job_settings(job: Job, model: str, checkpoints: dict[str, str]) -> dict:
    """What one model's results on a job's scene depend on, as JSON: the job with that model
    alone, and the digest of its checkpoint when it is learned. Not the suites the scene is in
    (a collision-1000 run's results serve a later run over paper-50 and collision-1000)."""
    settings = {f.name: getattr(job, f.name) for f in dataclasses.fields(Job) if f.name not in ("models", "suites")}
    settings["agents"] = job.agents.value
    settings["ego_model"] = job.ego_model.value  # always: results from before the tracker are not reused
    if model in HEATMAP_IDS:
        settings["goal_selection"] = dataclasses.asdict(job.goal_selection)
    else:
        del settings["goal_selection"]
    if not job.scene_id.startswith("lyft:"):  # only Lyft logs carry the label probabilities it filters
        del settings["agent_threshold"]
    settings["model"] = model
    if model in checkpoints:
        settings["checkpoint"] = checkpoints[model]
    return settings


def _job_path(out_dir: Path, scene_id: str, model: str) -> Path:
    return out_dir / JOBS_DIR / model / f"{scene_file_stem(scene_id)}.json"


def write_job(out_dir: Path, scene_id: str, model: str, settings: dict, items: Items) -> None:
    """One model's finished scene: its job file, then its per-scene result files."""
    _write_json(_job_path(out_dir, scene_id, model), {"settings": settings, "items": [
        {"row": dataclasses.asdict(row), "detail": detail} for row, detail in items]})
    for row, detail in items:
        if detail is not None:
            _write_json(out_dir / "scenes" / row.model / row.variant / f"{scene_file_stem(row.scene_id)}.json", detail)


def read_job(out_dir: Path, job: Job, model: str, settings: dict) -> Items | None:
    """The items of `model` on `job`'s scene from a job file written under `settings` (any suites
    it recorded aside), with the job's suites; or None (no file, other settings, or a file that is
    not one: that model runs on that scene again)."""
    path = _job_path(out_dir, job.scene_id, model)
    try:
        data = json.loads(path.read_text())
        if {k: v for k, v in data["settings"].items() if k != "suites"} != settings:
            return None
        fields = {f.name for f in dataclasses.fields(Row)}
        suites = "+".join(job.suites)
        items = [(dataclasses.replace(Row(**item["row"]), suites=suites), item["detail"]) for item in data["items"]
                 if set(item["row"]) == fields and item["row"]["model"] == model]
        return items if items and len(items) == len(data["items"]) else None
    except (OSError, ValueError, TypeError, KeyError):
        return None


def _checkpoint_digests(models: Sequence[str]) -> dict[str, str]:
    from planner_core.models.registry import LEARNED_IDS, shipped_weights
    from planner_core.training.checkpoint import read_info

    return {m: read_info(shipped_weights(m)).weights_sha256 for m in models if m in LEARNED_IDS}


def run_evaluation(config: EvalConfig) -> Path:
    """Run the evaluation and write the results folder; returns its path. Raises
    EvalInterrupted on Ctrl-C (or SIGTERM, under `heatviz eval`) with the finished scenes kept."""
    _check_checkpoints(config.models)
    out_dir = Path(config.out_dir)
    started = time.perf_counter()
    jobs = jobs_of(config)
    digests = _checkpoint_digests(config.models)
    settings = {(job.scene_id, m): job_settings(job, m, digests) for job in jobs for m in job.models}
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
            _write_config(out_dir, config)
            written[0] = True
        for model in job.models:
            key = (job.scene_id, model)
            done[key] = [item for item in items if item[0].model == model]
            write_job(out_dir, *key, settings[key], done[key])

    try:
        _run_jobs(todo, config, on_done)
    except KeyboardInterrupt:
        whole = sum(all((job.scene_id, m) in done for m in job.models) for job in jobs)
        raise EvalInterrupted(whole, len(jobs), out_dir) from None
    items = [item for job in jobs for m in job.models for item in done[(job.scene_id, m)]]
    return write_results(out_dir, config, items, time.perf_counter() - started)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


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


if __name__ == "__main__":
    raise SystemExit(main())
