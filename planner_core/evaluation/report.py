"""report.md: Tables I-III beside the paper's figures, the real logs' verdicts, wall times, and the
failed scenes with the command that opens each recording."""

from __future__ import annotations

import collections
import re
import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from planner_core import simulation as sim
from planner_core.evaluation.figures import FAILURES_PNG, WALL_TIMES_PNG
from planner_core.evaluation.jobs import UNAVAILABLE_LABEL, EvalConfig, Row, Unavailable, Variant
from planner_core.models.goal_selection import GoalSelection
from planner_core.models.registry import HEATMAP_IDS
from planner_core.sources import LYFT_AGENT_THRESHOLD
from planner_core.world.scene import Category

# The paper's figures (docs/design.md): collisions / rear-end in 1000 scenes, fails in 50, passes per
# category, out-of-distribution pass rate. None where the paper gives no figure for a model.
PAPER_TABLE_I = {"M0": (11, 9, 13), "M1": (27, 18, 21), "M2d": (8, 5, 4)}
PAPER_TABLE_II = {"M0": (None, None, None, 5), "M2d": (8, 13, 10, 15)}
PAPER_TABLE_III = {"M0": 0.63, "M1": 0.48, "M2d": 0.94}
CATEGORY_ORDER = (Category.LANE_FOLLOWING, Category.LANE_CHANGING, Category.INTERSECTION, Category.FLEXIBILITY)
CATEGORY_LABEL = {Category.LANE_FOLLOWING: "LF", Category.LANE_CHANGING: "LC", Category.INTERSECTION: "INT",
                  Category.FLEXIBILITY: "FLEX"}


def scene_file_stem(scene_id: str) -> str:
    """A file name for a scene id: built-in ids as they are; a real log's id (lyft:/path#0,
    av2:/path) has its path separators and prefix colon replaced, so it stays one file."""
    return re.sub(r"[^A-Za-z0-9_.#-]+", "_", scene_id).strip("_")


def _fmt(value, total=None) -> str:
    if value is None:
        return "—"
    return f"{value}/{total}" if total is not None else str(value)


def is_real_log(scene_id: str) -> bool:
    from planner_core.sources import REAL_DATA_PREFIXES

    return scene_id.partition(":")[0] in REAL_DATA_PREFIXES


def failures_cell(failure_steps_text: str) -> str:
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
                     f"{failures_cell(r.failure_steps) if r.evaluated else '—'} | "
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
    if model in HEATMAP_IDS and selection is not None:  # None: the checkpoint's own rule, replay's default too
        flags += ["--goal-blur", f"{selection.blur_sigma_px:g}"]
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
    one, the replay of its run as the run drove it (from the same perturbed start for an OOD row)."""
    path = recording_path(config.out_dir, failure)
    if path is not None:
        return f"heatviz view {shlex.quote(str(path))} --at {failure.step}"
    words = ["heatviz", "replay", failure.scene_id, "--models", failure.model, *replay_flags(config, failure.model)]
    if failure.variant == Variant.OOD.value:
        words += ["--perturbed", str(config.ood_seed)]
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


def goal_rules(selection: GoalSelection | None, models: Sequence[str],
               own_selections: dict[str, GoalSelection] | None = None) -> str:
    """The heatmap models' goal rule in words: the run's, or each checkpoint's own."""
    if selection is not None:
        return selection.describe()
    own = {m: rule for m, rule in (own_selections or {}).items() if m in models}
    named = [f"{m} {rule.describe()}" for m, rule in own.items()]
    return "each checkpoint's own" + (f" ({', '.join(named)})" if named else "")


def report(config: EvalConfig, rows: list[Row], wall_s: float,
           own_selections: dict[str, GoalSelection] | None = None) -> str:
    """The Markdown report: Tables I-III (ours beside the paper's), wall times, failures.
    own_selections: the heatmap models' own goal rules, named where the run gave none."""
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
             f"Ego: {config.ego_model.value}; heatmap goals: {goal_rules(config.goal_selection, models, own_selections)}. "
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
