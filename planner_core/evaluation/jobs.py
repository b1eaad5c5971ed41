"""What an evaluation runs: its settings (`EvalConfig`), one job per scene with every planner
(`Job`), and the closed-loop runs of a job into result rows (`evaluate_job`)."""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner_core import simulation as sim
from planner_core.metrics import SceneResult
from planner_core.models.goal_selection import GoalSelection
from planner_core.runtime.command_line import (
    did_you_mean,
)
from planner_core.simulation.expert import ExpertError
from planner_core.simulation.perturb import PerturbConfig, perturb
from planner_core.simulation.tracker import TrackerLimits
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
    goal_selection: GoalSelection | None = None  # the heatmap models' goal rule; None: each checkpoint's own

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
        if not isinstance(self.ego_model, sim.EgoModel) or not isinstance(self.goal_selection, (GoalSelection, type(None))):
            raise EvalError("ego_model must be an EgoModel and goal_selection a GoalSelection or None")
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
    goal_selection: GoalSelection | None = None
    tracker: TrackerLimits = TrackerLimits()  # the shared tracker; other limits only in benchmarks.tracker_variants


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
    config = sim.SimConfig(num_steps=job.num_steps, agents=job.agents, ego_model=job.ego_model, tracker=job.tracker)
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


def check_checkpoints(models: Sequence[str]) -> None:
    from planner_core.models.registry import LEARNED_IDS, shipped_weights

    missing = [m for m in models if m in LEARNED_IDS and not shipped_weights(m).is_file()]
    if missing:
        raise EvalError(f"no shipped checkpoint for {', '.join(missing)} (expected {shipped_weights(missing[0])}); "
                        f"train with `heatviz train {missing[0]}`")
