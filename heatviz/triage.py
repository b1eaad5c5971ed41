"""Triage an evaluation: recordings of its failures and the table that opens each one at its step.

`record_runs(out_dir, RecordMode.FAILED)` replays each failed (or every) nominal (scene, planner)
of a finished `heatviz eval` run, as the run drove it (its steps, agents, ego model and goal rule),
into `<out>/recordings/<scene>-<planner>.rrd`, then points report.md's failure table at them.
`triage_rows(out_dir, TriageFilter(...))` is that table, read from the run's results.csv (never
from the Markdown), filtered and sorted, each row with the one command that opens it
(`heatviz view FILE --at STEP`, or the replay where nothing was recorded). Out-of-distribution
runs start from a perturbed state a replay cannot start from: they keep the replay command of
their scene.
`write_triage_page(out_dir)` writes the same table as `<out>/triage.html` beside report.md, with a
PNG of each recorded failure's BEV at its step (drawn by heatviz.export from the recording).
"""

from __future__ import annotations

import argparse
import enum
import html
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from planner_core import evaluation as E
from planner_core.runtime.command_line import did_you_mean


class TriageError(ValueError):
    """A run folder, filter or row that cannot be triaged; the message says what would be valid."""


class RecordMode(enum.Enum):
    NONE = "none"
    FAILED = "failed"
    ALL = "all"


class SortKey(enum.Enum):
    STEP = "step"  # earliest failure first
    SCORE = "score"  # lowest score first
    SCENE = "scene"  # by scene id, then planner


@dataclass(frozen=True)
class TriageFilter:
    """Which failures the table shows (empty: all) and in what order."""

    planners: tuple[str, ...] = ()
    reasons: tuple[str, ...] = ()  # a failure is shown when any of its reasons is one of these
    variants: tuple[str, ...] = ()
    sort: SortKey = SortKey.STEP


@dataclass(frozen=True)
class TriageRow:
    """One failure of the run and the command that opens it at its step."""

    number: int  # 1-based, in the table's order: what `--open N` names
    failure: E.Failure
    recording: Path | None
    command: str


@dataclass(frozen=True)
class RecordedRun:
    scene_id: str
    model: str
    path: Path
    steps: int
    size_bytes: int
    verdict_agrees: bool  # the replay's verdict is the evaluation's (both are deterministic)


@dataclass
class RecordProgress:
    """What record_runs has written so far (kept when it is interrupted)."""

    planned: int = 0
    written: list[RecordedRun] = field(default_factory=list)


# --------------------------------------------------------------------------------------------
# Recording a run's failures
# --------------------------------------------------------------------------------------------


def rows_to_record(rows: Sequence[E.Row], mode: RecordMode) -> list[E.Row]:
    """The nominal rows `mode` records: every evaluated one, or the failed ones a planner drove
    (a planner that refused the scene has no run to record)."""
    if mode is RecordMode.NONE:
        return []
    nominal = [r for r in rows if r.variant == E.Variant.NOMINAL.value and r.evaluated
               and r.fail_reasons != E.PLANNER_CANNOT_DRIVE]
    return nominal if mode is RecordMode.ALL else [r for r in nominal if not r.passed]


def record_runs(out_dir: Path, mode: RecordMode, progress: bool = True,
                done: RecordProgress | None = None) -> RecordProgress:
    """Replay the rows `mode` names of the run in `out_dir` into its recordings folder and point
    report.md's failure table at them. A recording cut short by Ctrl-C is removed (the table keeps
    the replay command for it) and the KeyboardInterrupt goes on; `done` then holds what was
    written."""
    from heatviz.replay import ReplayInterrupted, record_to_file
    from planner_core.bev.targets import target_config
    from planner_core.models.registry import HEATMAP_IDS, build_planner
    from planner_core.simulation.config import SimConfig
    from planner_core.sources import load_scene

    config, rows = read_run(out_dir)
    todo = rows_to_record(rows, mode)
    done = done if done is not None else RecordProgress()
    done.planned = len(todo)
    folder = Path(out_dir) / E.RECORDINGS_DIR
    sim_config = SimConfig(num_steps=config.num_steps, agents=config.agents, ego_model=config.ego_model)
    try:
        for scene_id in dict.fromkeys(r.scene_id for r in todo):
            scene = load_scene(scene_id, config.agent_threshold)
            for row in (r for r in todo if r.scene_id == scene_id):
                planner = build_planner(row.model, config.goal_selection if row.model in HEATMAP_IDS else None)
                path = folder / E.recording_name(scene_id, row.model)
                folder.mkdir(parents=True, exist_ok=True)
                flags = {"models": row.model, "steps": str(config.num_steps or "all"),
                         "agents": config.agents.value, "targets": "M2d", "channels": "all",
                         "agent-threshold": f"{config.agent_threshold:g}", "ego-model": config.ego_model.value,
                         "from-eval": str(out_dir)}
                try:
                    stats = record_to_file(scene, [planner], path, sim_config, progress=progress,
                                           target_config=target_config("M2d"), flags=flags)
                except ReplayInterrupted:
                    path.unlink(missing_ok=True)  # valid but cut short: not the run the table describes
                    raise
                verdict = stats.verdicts[planner.name]
                agrees = verdict.passed == row.passed and (
                    row.passed or (verdict.failures[0].t, verdict.failures[0].reason.value)
                    == (row.first_fail_step, row.fail_reasons.split(";")[0]))
                done.written.append(RecordedRun(scene_id, row.model, path, stats.steps, stats.size_bytes, agrees))
        write_triage_page(Path(out_dir))
    finally:
        E.refresh_failure_table(Path(out_dir))
    return done


def add_record_flag(parser: argparse.ArgumentParser) -> None:
    """`heatviz eval --record failed|all|none`."""
    parser.add_argument("--record", choices=[m.value for m in RecordMode], default=RecordMode.NONE.value,
                        help=f"after the evaluation, write a Rerun recording of each failed (or every) nominal "
                             f"(scene, planner) to <out>/{E.RECORDINGS_DIR}/<scene>-<planner>.rrd; report.md's "
                             "failure table then opens each at its step (default: none)")


def record_after_eval(out_dir: Path, args: argparse.Namespace) -> None:
    """`heatviz eval --record`: the recordings of the finished run, one line each on stderr."""
    mode = RecordMode(args.record)
    if mode is not RecordMode.NONE:
        record_and_report(out_dir, mode, progress=not args.no_progress, command="eval")


def record_and_report(out_dir: Path, mode: RecordMode, progress: bool, command: str) -> RecordProgress:
    """record_runs with a line per recording and a summary; on Ctrl-C, what was written and how
    to record the rest, then exit 130."""
    from planner_core.runtime.interrupts import EXIT_INTERRUPTED

    done = RecordProgress()
    try:
        record_runs(out_dir, mode, progress, done)
    except KeyboardInterrupt:
        print(f"heatviz {command}: interrupted while recording: {len(done.written)} of {done.planned} recordings "
              f"written to {Path(out_dir) / E.RECORDINGS_DIR}; record them all with: heatviz triage "
              f"{shlex.quote(str(out_dir))} --record {mode.value}", file=sys.stderr)
        raise SystemExit(EXIT_INTERRUPTED) from None
    for run in done.written:
        note = "" if run.verdict_agrees else " (warning: its verdict differs from the evaluation's)"
        print(f"recorded {run.scene_id} · {run.model}: {run.steps} steps, {run.size_bytes / 1e6:.2f} MB, "
              f"{run.path}{note}", file=sys.stderr)
    what = "failed runs" if mode is RecordMode.FAILED else "runs"
    print(f"recorded {len(done.written)} {what} (nominal) into {Path(out_dir) / E.RECORDINGS_DIR}; "
          f"`heatviz triage {shlex.quote(str(out_dir))}` lists them", file=sys.stderr)
    return done


# --------------------------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------------------------


def check_run_dir(out_dir: Path) -> None:
    if not Path(out_dir).exists():
        raise TriageError(f"run folder {str(out_dir)!r} does not exist; give the --out folder of a heatviz eval run")
    if not Path(out_dir).is_dir():
        raise TriageError(f"{str(out_dir)!r} is not a folder; give the --out folder of a heatviz eval run")


def read_run(out_dir: Path) -> tuple[E.EvalConfig, list[E.Row]]:
    """A finished run's settings and results; TriageError naming what is missing."""
    check_run_dir(out_dir)
    try:
        return E.load_config(out_dir), E.read_rows(out_dir)
    except E.ResultsError as exc:
        raise TriageError(str(exc)) from None


def triage_rows(out_dir: Path, selection: TriageFilter = TriageFilter()) -> list[TriageRow]:
    """The run's failures that `selection` keeps, in its order, numbered from 1. TriageError for
    a missing folder or a filter naming nothing in the run (with what it holds)."""
    config, rows = read_run(out_dir)
    failures = E.failures_of(rows)
    _check_names("planner", selection.planners, config.models)
    _check_names("reason", selection.reasons, sorted({r for f in failures for r in f.reasons.split(";")}),
                 "failure reasons in this run")
    _check_names("variant", selection.variants, [v.value for v in E.Variant])
    kept = [f for f in failures
            if (not selection.planners or f.model in selection.planners)
            and (not selection.reasons or set(f.reasons.split(";")) & set(selection.reasons))
            and (not selection.variants or f.variant in selection.variants)]
    kept.sort(key=_sort_key(selection.sort))
    return [TriageRow(n, f, E.recording_path(config.out_dir, f), E.open_command(config, f))
            for n, f in enumerate(kept, 1)]


def _check_names(what: str, given: Sequence[str], valid: Sequence[str], valid_label: str | None = None) -> None:
    for name in given:
        if name not in valid:
            hint = did_you_mean(name, valid)
            listed = ", ".join(valid) if valid else "none"
            raise TriageError(f"no {what} {name!r} in this run; {valid_label or what + 's'}: {listed}"
                              + (f"; {hint}" if hint else ""))


def _sort_key(sort: SortKey):
    if sort is SortKey.STEP:
        return lambda f: (f.step, f.score, f.scene_id, f.model, f.variant)
    if sort is SortKey.SCORE:
        return lambda f: (f.score, f.step, f.scene_id, f.model, f.variant)
    return lambda f: (f.scene_id, f.model, f.variant)


TABLE_HEADER = ("#", "scene", "planner", "variant", "first failure", "step", "score", "open it")


def table_lines(rows: Sequence[TriageRow]) -> list[str]:
    """The table as aligned text, a header line first."""
    cells = [TABLE_HEADER] + [(str(r.number), r.failure.scene_id, r.failure.model, r.failure.variant, r.failure.reason,
                               str(r.failure.step), f"{r.failure.score:.2f}", r.command) for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(TABLE_HEADER) - 1)]
    right = {0, 5, 6}  # numbers
    return ["  ".join([*(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths))),
                       row[-1]]).rstrip() for row in cells]


def row_numbered(rows: Sequence[TriageRow], number: int) -> TriageRow:
    if not 1 <= number <= len(rows):
        shown = f"1..{len(rows)}" if rows else "none: no failure passes the filters"
        raise TriageError(f"--open {number}: the table has {len(rows)} row{'s' if len(rows) != 1 else ''} "
                          f"(valid: {shown})")
    return rows[number - 1]


def open_argv(row: TriageRow, viewer: str | None = None) -> list[str]:
    """The heatviz arguments of a row's command (after `heatviz`), with --viewer where given."""
    argv = shlex.split(row.command)[1:]
    return argv + (["--viewer", viewer] if viewer else [])


# --------------------------------------------------------------------------------------------
# The static page
# --------------------------------------------------------------------------------------------

TRIAGE_PAGE = E.TRIAGE_PAGE
TRIAGE_PICTURES_DIR = "triage"


def failure_picture(recording: Path, step: int, out: Path) -> Path:
    """The BEV of the recording's planner at `step` (or the last recorded step before it) as a
    PNG, drawn as `heatviz export --view bev` draws a frame."""
    import cv2

    from heatviz.export.frames import render_bev
    from heatviz.export.recording import Recording

    read = Recording(recording, with_world=False)
    info = read.info()
    shown = max([t for t in info.steps if t <= step] or [info.steps[0]])
    at = read.step(info, shown, with_world=False)
    picture = render_bev(at.bev[0], info.scene_id, at)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.stem + ".partial.png")
    if not cv2.imwrite(str(partial), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {partial}")
    partial.replace(out)
    return out


def write_triage_page(out_dir: Path) -> Path:
    """triage.html beside report.md: the failure table (earliest failure first), each recorded
    failure with the picture of its BEV at its step, each row with the command that opens it."""
    rows = triage_rows(out_dir)
    cells = []
    for row in rows:
        f = row.failure
        picture = ""
        if row.recording is not None:
            name = f"{row.recording.stem}-step{f.step}.png"
            failure_picture(row.recording, f.step, Path(out_dir) / TRIAGE_PICTURES_DIR / name)
            picture = f'<img src="{TRIAGE_PICTURES_DIR}/{html.escape(name)}" alt="BEV at step {f.step}" width="384">'
        cells.append("<tr>" + "".join(f"<td>{html.escape(str(v))}</td>" for v in (
            row.number, f.scene_id, f.model, f.variant, f.reason, f.step, f"{f.score:.2f}"))
            + f"<td><code>{html.escape(row.command)}</code></td><td>{picture}</td></tr>")
    header = "".join(f"<th>{html.escape(h)}</th>" for h in (*TABLE_HEADER, "BEV at the step"))
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>heatviz triage: {html.escape(str(out_dir))}</title>
<style>body{{font-family:sans-serif;margin:1.5em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px;vertical-align:top;text-align:left}} code{{font-size:90%}}</style>
</head><body>
<h1>Failures of {html.escape(str(out_dir))}</h1>
<p>{len(rows)} failure{"s" if len(rows) != 1 else ""}, earliest first; step = log step (0.1 s each). Each command opens
the failure at its step (see report.md; <code>heatviz triage {html.escape(shlex.quote(str(out_dir)))}</code> sorts and
filters this table).</p>
<table><tr>{header}</tr>
{chr(10).join(cells)}
</table></body></html>
"""
    path = Path(out_dir) / TRIAGE_PAGE
    partial = path.with_name(path.name + ".partial")
    partial.write_text(page)
    partial.replace(path)
    return path
