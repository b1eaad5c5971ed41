"""`heatviz list | replay ...`: the command line."""

from __future__ import annotations

import argparse
import errno
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import warnings
from dataclasses import dataclass
from pathlib import Path

from planner_core.runtime.command_line import EXIT_DATA, EXIT_USAGE, add_driving_flags, goal_selection_of

PROBE_BYTES = 4096  # written and synced in the recordings folder before a replay starts
# Rerun logs its own lines about failed sinks; heatviz reports a failed write as its one line
RERUN_LOG_FILTER = "warn,re_log_encoding::rrd=off,re_sdk::recording_stream=off"


class CliError(Exception):
    """An error the user can fix: printed as one line, exits with `code`."""

    def __init__(self, message: str, code: int = EXIT_USAGE) -> None:
        super().__init__(message)
        self.code = code


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {value}")
    return value


def port_number(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 1-65535, got {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 1-65535, got {value}")
    return value


def _add_closed_loop_flags(parser: argparse.ArgumentParser, targets_help: str) -> None:
    """--steps, --agents and --targets, shared by the commands that run a closed loop."""
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="closed-loop steps of 0.1 s (default: as many as the log allows, 151 steps = 15 s "
                             "for built-in scenes)")
    parser.add_argument("--agents", choices=["log", "reactive"], default="log",
                        help="other agents replay their logs (default) or follow IDM and react to the ego")
    parser.add_argument("--targets", choices=["M2a", "M2b", "M2c", "M2d", "M3", "none"], default="M2d",
                        help=f"{targets_help} (default: M2d)")
    parser.add_argument("--perturbed", type=int, nargs="?", const=0, default=None, metavar="SEED",
                        help="start from the evaluation's out-of-distribution start instead of the logged one: the ego "
                             "shifted 1-3 m sideways and turned 0.2-0.6 rad, the other agents perturbed, as `heatviz "
                             "eval` draws it with --ood-seed SEED (default 0, the evaluation's)")
    add_driving_flags(parser)


def _add_agent_threshold(parser: argparse.ArgumentParser) -> None:
    from planner_core.runtime.command_line import AGENT_THRESHOLD_HELP, agent_threshold_arg
    from planner_core.sources import LYFT_AGENT_THRESHOLD

    parser.add_argument("--agent-threshold", type=agent_threshold_arg, default=LYFT_AGENT_THRESHOLD,
                        metavar="P", help=AGENT_THRESHOLD_HELP)


DEFAULT_WEB_PORT, DEFAULT_GRPC_PORT = 9090, 9876  # fixed, so one ssh tunnel line keeps working


def _add_web_viewer_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--web-port", type=port_number, default=DEFAULT_WEB_PORT,
                        help=f"HTTP port of the web viewer page (--viewer web; default {DEFAULT_WEB_PORT})")
    parser.add_argument("--grpc-port", type=port_number, default=DEFAULT_GRPC_PORT,
                        help=f"port the web viewer streams the recording from (--viewer web; default "
                             f"{DEFAULT_GRPC_PORT})")


def build_parser() -> argparse.ArgumentParser:
    from heatviz.rerun_sink import ChannelMode
    from planner_core.runtime.command_line import OneLineArgumentParser

    parser = OneLineArgumentParser(
        prog="heatviz", description="Visual debugger for target-conditioned neural planners.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p_list = sub.add_parser("list", help="list built-in scene families, suites and example ids")
    p_list.add_argument("--suite", help="print every scene id of this suite")
    p_list.add_argument("--source", metavar="SOURCE",
                        help="list the scenes of a real log: lyft:<path to .zarr> or av2:<folder>")

    p_replay = sub.add_parser("replay", help="replay a scene in closed loop into a Rerun recording")
    p_replay.add_argument("scene_id", help="e.g. follow-0003, nudge-0007 (see `heatviz list`)")
    who = p_replay.add_mutually_exclusive_group()
    who.add_argument("--models", nargs="+", default=["M2d"], metavar="PLANNER",
                     help="planner ids: log, expert, M0, M1, M2a-M2d, M3 (default: M2d, the shipped heatmap planner), "
                          "or checkpoint files (.safetensors, named by their stem); several side by side in one "
                          "recording, e.g. --models M0 M2d, or --models M3 new/M3-new.safetensors to compare a "
                          "candidate with the shipped M3; PLANNER:EGO_MODEL drives that planner under its own ego "
                          "model, e.g. --models M3 M3:tracker-heading, and PLANNER:NAME=VALUE,... under its own "
                          "tracker limits, e.g. --models M2d M2d:lookahead_s=1.0 "
                          "(aliases: --planner ID, --compare ID ...)")
    who.add_argument("--planner", nargs=1, dest="models", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    who.add_argument("--compare", nargs="+", dest="models", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    _add_closed_loop_flags(p_replay, targets_help="ground-truth configuration logged under <planner>/gt each step")
    _add_agent_threshold(p_replay)
    p_replay.add_argument("--channels", choices=[m.value for m in ChannelMode], default=ChannelMode.ALL.value,
                          help="raster images to log each step (default: all)")
    save = p_replay.add_mutually_exclusive_group()
    save.add_argument("--save", metavar="PATH",
                      help="write the recording here (.rrd); a folder (an existing one, or PATH ending in /) "
                           "gets it under the default name <scene>-<planners>-<time>.rrd")
    save.add_argument("--no-save", action="store_true", help="write no recording file")
    p_replay.add_argument("--viewer", choices=["auto", "native", "web", "none"], default="auto",
                          help="open a viewer when done: auto opens the native viewer when a display exists")
    _add_web_viewer_flags(p_replay)
    p_replay.add_argument("--viser", action="store_true",
                          help="after the recording, serve the same closed loop as a viser 3D scene "
                               "(as `heatviz explore`; --viser-port, --host)")
    p_replay.add_argument("--viser-port", type=port_number, default=8080,
                          help="port of the viser scene (default 8080; the next free one when taken)")
    p_replay.add_argument("--host", default=None,
                          help="address the web viewer (--viewer web) and the viser scene serve on (default "
                               "127.0.0.1, this machine only; for another machine, tunnel with the printed ssh line)")
    p_replay.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    p_view = sub.add_parser("view", help="open a saved recording (.rrd) in the Rerun viewer")
    p_view.add_argument("path", type=Path, metavar="FILE.rrd", help="a recording written by `heatviz replay`")
    p_view.add_argument("--viewer", choices=["auto", "native", "web", "none"], default="auto",
                        help="auto opens the native viewer when a display exists, else says how to open the file")
    p_view.add_argument("--at", type=int, default=None, metavar="STEP",
                        help="select this log step in the time panel (as replay's verdict and events name steps; "
                             "default: the recording's first failure); a click there moves the cursor to it")
    _add_web_viewer_flags(p_view)
    p_view.add_argument("--host", default=None,
                        help="address the web viewer serves on (default 127.0.0.1, this machine only; for another "
                             "machine, tunnel with the printed ssh line)")

    p_train = sub.add_parser("train", add_help=False, help="train a planner (M0 M1 M2a M2b M2c M2d); "
                             "`heatviz train --help` lists its flags")
    p_train.add_argument("train_args", nargs=argparse.REMAINDER)
    p_eval = sub.add_parser("eval", add_help=False, help="closed-loop evaluation of planners over suites "
                            "(Tables I-III); `heatviz eval --help` lists its flags")
    p_eval.add_argument("eval_args", nargs=argparse.REMAINDER)

    p_inspect = sub.add_parser("inspect", help="one figure of a step: the raster, the ground-truth heatmaps "
                               "(M2a-M2d, M3) and, with --models, each planner's prediction there")
    p_inspect.add_argument("scene_id", help="e.g. intersection-0003 (see `heatviz list`)")
    at = p_inspect.add_mutually_exclusive_group(required=True)
    at.add_argument("--step", type=int, metavar="STEP",
                    help="log step (0.1 s each: step 59 = 5.9 s), as replay's events name steps")
    at.add_argument("--frame", type=int, dest="step", help=argparse.SUPPRESS)
    p_inspect.add_argument("--out", type=Path, required=True, metavar="FILE.png", help="where to write the PNG")
    p_inspect.add_argument("--target", choices=["M2a", "M2b", "M2c", "M2d", "M3"], default="M2d",
                           help="the target configuration the second row takes apart, shown in the first row with "
                                "the three before it; also what a planner not named after one is compared with "
                                "(default: M2d)")
    who = p_inspect.add_mutually_exclusive_group()
    who.add_argument("--models", nargs="+", default=[], metavar="PLANNER",
                     help="planners whose prediction at the step is shown beside the ground truth: the heatmap "
                          "models' heatmap, goal, top-k and plan, M1's cost map and plan, the others' plan; ids or "
                          "checkpoint files, as in replay (alias: --planner)")
    who.add_argument("--planner", nargs="+", dest="models", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    p_inspect.add_argument("--open-loop", action="store_true",
                           help="plan on the logged state at the step (default: each planner's closed loop drives "
                                "from the scene's start to the step)")
    p_inspect.add_argument("--agents", choices=["log", "reactive"], default="log",
                           help="closed loop: other agents replay their logs (default) or follow IDM")
    add_driving_flags(p_inspect)
    _add_agent_threshold(p_inspect)

    p_explore = sub.add_parser("explore", help="replay a scene in closed loop, then inspect it in a viser 3D scene "
                               "in the browser (scrub, play, what-if probes)")
    p_explore.add_argument("scene_id", help="e.g. intersection-0003, nudge-0007 (see `heatviz list`)")
    who = p_explore.add_mutually_exclusive_group()
    who.add_argument("--models", nargs="+", default=["M2d"], metavar="PLANNER",
                     help="planners to run, switchable in the GUI (default: M2d); e.g. --models M2d M0; ids or "
                          "checkpoint files, PLANNER:EGO_MODEL or PLANNER:NAME=VALUE,... pairs, as in replay "
                          "(aliases, as in replay: --planner ID, --compare ID ...)")
    who.add_argument("--planner", nargs=1, dest="models", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    who.add_argument("--compare", nargs="+", dest="models", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    _add_closed_loop_flags(p_explore, targets_help="ground-truth heatmap shown as the second surface")
    _add_agent_threshold(p_explore)
    p_explore.add_argument("--port", type=port_number, default=8080,
                           help="port to serve on (default 8080; the next free one when it is taken)")
    p_explore.add_argument("--host", default=None,
                           help="address to serve on (default 127.0.0.1, this machine only); another address "
                                "makes the scene reachable from other machines")
    p_explore.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    p_export = sub.add_parser("export", help="render a replay's steps to a video clip (.mp4 or .gif): a planner's "
                              "BEV, the world from above, or several planners' BEVs side by side")
    p_export.add_argument("source", metavar="RECORDING_OR_SCENE",
                          help="a scene id (e.g. nudge-0007; its closed loop runs now) or a recording saved by "
                               "`heatviz replay --save` (.rrd)")
    p_export.add_argument("--view", choices=["bev", "world", "compare"], default="bev",
                          help="bev: one planner's raster, heatmap, goal and plan (default); world: top-down in the "
                               "world frame, every planner's ego and plan; compare: the planners' BEVs side by side")
    who = p_export.add_mutually_exclusive_group()
    who.add_argument("--models", nargs="+", default=None, metavar="PLANNER",
                     help="planner ids or checkpoint files, as in replay (default: M2d for a scene, the recorded "
                          "ones for a recording); "
                          "--view compare takes two or more (aliases: --planner ID, --compare ID ...)")
    who.add_argument("--planner", nargs=1, dest="models", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    who.add_argument("--compare", nargs="+", dest="models", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    p_export.add_argument("--from", dest="first", type=int, default=None, metavar="STEP",
                          help="first log step of the clip, as replay's events name steps (default: the first, "
                               "10 for built-in scenes)")
    p_export.add_argument("--to", dest="last", type=int, default=None, metavar="STEP",
                          help="last log step of the clip (default: the last, 160 for built-in scenes)")
    p_export.add_argument("--out", type=Path, required=True, metavar="CLIP.mp4|CLIP.gif",
                          help="the clip: .mp4 (H.264, plays in browsers) or .gif")
    p_export.add_argument("--fps", type=float, default=None,
                          help="frames per second (default: the scene's step rate, 10 for built-in scenes)")
    p_export.add_argument("--agents", choices=["log", "reactive"], default="log",
                          help="scene ids: other agents replay their logs (default) or follow IDM and react to the ego")
    add_driving_flags(p_export)
    _add_agent_threshold(p_export)
    p_export.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p_triage = sub.add_parser("triage", help="the failures of a `heatviz eval` run, sorted and filtered, each with "
                              "the command that opens it at its step; --open N opens one")
    p_triage.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the --out folder of a heatviz eval run")
    p_triage.add_argument("--planner", "--models", nargs="+", dest="planners", default=[], metavar="PLANNER",
                          help="only these planners' failures")
    p_triage.add_argument("--reason", nargs="+", dest="reasons", default=[], metavar="REASON",
                          help="only failures with one of these reasons (e.g. at_fault_collision off_road)")
    p_triage.add_argument("--variant", nargs="+", dest="variants", choices=["nominal", "ood"], default=[],
                          help="only these variants (nominal: from the logged start; ood: perturbed)")
    p_triage.add_argument("--sort", choices=["step", "score", "scene"], default="step",
                          help="earliest failure first (default), lowest score first, or by scene")
    p_triage.add_argument("--record", choices=["failed", "all"], default=None,
                          help="first write the recordings of the run's failed (or every) nominal runs, as "
                               "`heatviz eval --record` does")
    p_triage.add_argument("--open", type=positive_int, default=None, metavar="N",
                          help="open row N of the table: its recording at its step (heatviz view FILE --at STEP), "
                               "or its replay where none was recorded")
    p_triage.add_argument("--viewer", choices=["auto", "native", "web", "none"], default=None,
                          help="with --open: the viewer to open it in (as heatviz view --viewer)")
    p_triage.add_argument("--print-only", action="store_true", help="with --open: print the command, do not run it")
    p_triage.add_argument("--no-progress", action="store_true", help="hide the progress bar of --record")
    return parser


def _scene_error(exc: Exception) -> CliError:
    """A scene id naming nothing is a usage error (2); a real log that cannot be read, data (1)."""
    from planner_core.sources.real_log import LogReadError

    return CliError(str(exc), EXIT_DATA if isinstance(exc, LogReadError) else EXIT_USAGE)


def _load_scene(scene_id: str, agent_threshold: float, command: str):
    """The scene of `heatviz <command> SCENE_ID`; a suite or a planner id given for the scene
    says what the command takes instead."""
    from planner_core.sources import SceneIdError, load_scene
    from planner_core.sources.synthetic.suites import SuiteIdError, suite_ids

    try:
        return load_scene(scene_id, agent_threshold)
    except SuiteIdError as exc:
        raise CliError(f"{command} takes one scene id (e.g. {suite_ids(exc.suite)[0]}), not the suite "
                       f"{exc.suite!r}; `heatviz eval --suite {exc.suite}` runs a suite "
                       f"(`heatviz list --suite {exc.suite}` lists its scene ids)") from None
    except SceneIdError as exc:
        from planner_core.models.registry import PLANNERS

        if scene_id in PLANNERS:
            raise CliError(f"{command} takes a scene id first, then the planners: {scene_id!r} is a planner id; "
                           f"e.g. heatviz {command} follow-0000 --models {scene_id}") from None
        raise _scene_error(exc) from None


def cmd_inspect(args: argparse.Namespace) -> int:
    from heatviz.inspect import InspectError, InspectView, LoopMode, check_step, inspect_figure
    from planner_core.simulation.config import AgentsMode, EgoModel, SimConfig

    planners = _build_planners(args.models, args) if args.models else []
    scene = _load_scene(args.scene_id, args.agent_threshold, args.command)
    _check_planners_accept(scene, planners)
    mode = LoopMode.OPEN if args.open_loop else LoopMode.CLOSED
    sim_config = SimConfig(agents=AgentsMode(args.agents), ego_model=EgoModel(args.ego_model))
    try:
        check_step(scene, args.step, mode if planners else None, sim_config)  # before any closed loop runs
        out = inspect_figure(scene, args.step, args.out.expanduser(), planners=planners, mode=mode,
                             sim_config=sim_config, target=args.target)
    except InspectError as exc:
        raise CliError(str(exc)) from None
    shown = f" with {', '.join(p.name for p in planners)} ({InspectView(mode).describe()})" if planners else ""
    print(f"wrote {out}: {scene.id} step {args.step}{shown}")
    return 0


def cmd_train(train_args: list[str]) -> int:
    """`heatviz train ...` is planner_core.training.train's own command line, flags and help included."""
    from planner_core.training.train import main as train_main

    return train_main(train_args)


def cmd_eval(eval_args: list[str]) -> int:
    """`heatviz eval ...` is planner_core.evaluation.evaluate's own command line, with --record (recordings of
    the failures, written here: planner_core knows no recordings)."""
    from heatviz.triage import add_record_flag, record_after_eval
    from planner_core.evaluation.evaluate import main as eval_main

    return eval_main(eval_args, extend_parser=add_record_flag, after_run=record_after_eval)


def cmd_triage(args: argparse.Namespace) -> int:
    from heatviz import triage

    selection = triage.TriageFilter(planners=tuple(args.planners), reasons=tuple(args.reasons),
                                    variants=tuple(args.variants), sort=triage.SortKey(args.sort))
    try:
        triage.check_run_dir(args.run_dir)
        if args.record:
            triage.record_and_report(args.run_dir, triage.RecordMode(args.record), not args.no_progress, "triage")
        rows = triage.triage_rows(args.run_dir, selection)
        chosen = triage.row_numbered(rows, args.open) if args.open is not None else None
    except triage.TriageError as exc:
        raise CliError(str(exc)) from None
    if chosen is None:
        print("\n".join(triage.table_lines(rows)) if rows else "no failures pass the filters")
        print(f"{len(rows)} failure{'s' if len(rows) != 1 else ''} in {args.run_dir}; "
              "--open N opens row N at its step")
        return 0
    argv = triage.open_argv(chosen, args.viewer)
    print(f"row {chosen.number}: {chosen.failure.scene_id} · {chosen.failure.model} · {chosen.failure.reason} at step "
          f"{chosen.failure.step}: heatviz {shlex.join(argv)}", flush=True)
    return 0 if args.print_only else main(argv)


def cmd_list(args: argparse.Namespace) -> int:
    from planner_core.sources.synthetic import suites

    if args.source:
        from planner_core.sources import SceneIdError, describe_source

        try:
            print("\n".join(describe_source(args.source)))
        except SceneIdError as exc:
            raise _scene_error(exc) from None
        return 0
    if args.suite:
        try:
            ids = suites.suite_ids(args.suite)
        except KeyError:
            raise CliError(suites.unknown_suite_message(args.suite)) from None
        print("\n".join(ids))
        return 0
    print("Built-in scene families (ids <family>-<NNNN>; the number seeds the generator):")
    for family in suites.Family:
        examples = ", ".join(suites.example_ids(family))
        print(f"  {family.value:<13} {suites.family_category(family).value:<15} e.g. {examples}")
    print("\nSuites (heatviz list --suite NAME prints their ids):")
    for name in suites.SUITES:
        ids = suites.suite_ids(name)
        print(f"  {name:<15} {len(ids)} scenes")
    print("\nReal logs: lyft:<path to .zarr>#<scene index>, av2:<log or scenario folder> "
          "(heatviz list --source lyft:<path to .zarr> lists a store's scenes)")
    return 0


def save_path_of(text: str, scene_id: str, planners: list[str], now: float) -> Path:
    """The file `--save TEXT` names: TEXT itself (ending in .rrd, in an existing folder), or,
    when TEXT is an existing folder or ends in a slash, a file in that folder with the default
    name (replay.default_recording_path). A CliError otherwise."""
    from heatviz.replay import default_recording_path

    path = Path(text).expanduser()
    if text.endswith(("/", os.sep)) or path.is_dir():
        if path.exists() and not path.is_dir():
            raise CliError(f"cannot save into {text!r}: {str(path)!r} is a file, not a folder")
        if not path.is_dir():
            raise CliError(f"cannot save into {text!r}: folder {str(path)!r} does not exist; create it or give "
                           "a file name ending in .rrd")
        return default_recording_path(path, scene_id, planners, now)
    if path.suffix != ".rrd":
        raise CliError(f"--save path must end in .rrd, got {str(path)!r} (or give a folder, ending in /)")
    if not path.parent.is_dir():
        raise CliError(f"cannot save to {str(path)!r}: folder {str(path.parent)!r} does not exist")
    return path


def _resolve_save_path(args: argparse.Namespace, scene_id: str, planners: list[str]) -> Path | None:
    from heatviz.replay import default_recording_path

    if args.no_save:
        return None
    if args.save is not None:
        path = save_path_of(args.save, scene_id, planners, time.time())
        folder = path.parent
    else:
        folder = Path.cwd() / "recordings"
        try:
            folder.mkdir(exist_ok=True)
        except OSError as exc:
            raise CliError(f"cannot create {str(folder)!r} ({exc.strerror}); pass --save PATH or --no-save") from None
        path = default_recording_path(folder, scene_id, planners, time.time())
    try:  # a real write, since permission bits say little to root or on read-only mounts; a full disk
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".heatviz-probe-") as probe:  # fails it too
            probe.write(bytes(PROBE_BYTES))
            probe.flush()
            os.fsync(probe.fileno())
    except OSError as exc:
        state = "is full" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else "is not writable"
        raise CliError(f"cannot save to {str(path)!r}: folder {str(folder)!r} {state} "
                       f"({exc.strerror}); pass --save PATH to a writable place or --no-save") from None
    return path


def _rerun_executable() -> str:
    """The viewer binary itself: the `rerun` console script is a Python wrapper whose child
    would outlive it when the wrapper is interrupted."""
    try:
        import rerun_cli
    except ImportError:
        rerun_cli = None
    if rerun_cli is not None:
        folder = Path(rerun_cli.__file__).parent
        for candidate in (folder / "Rerun.app" / "Contents" / "MacOS" / "Rerun", folder / "rerun",
                          folder / "rerun.exe"):
            if candidate.exists():
                return str(candidate)
    found = shutil.which("rerun")
    if found is None:
        raise CliError("the `rerun` viewer executable was not found; reinstall heatviz (it ships with rerun-sdk)",
                       EXIT_DATA)
    return found


VIEWER_START_S = 2.0  # a native viewer that cannot open its window (no display) exits well within this


def _viewer_reason(log) -> str:
    """Why a viewer exited, from what it wrote to `log` (a binary file): its last `Error:` line
    without the source location, else its last line."""
    log.seek(0)
    lines = [line.strip() for line in log.read().decode(errors="replace").splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("Error:")]
    reason = (errors or lines or [""])[-1].removeprefix("Error: ")
    return re.sub(r"os error at \S+: ", "", reason).rstrip(".")


def _viewer_failed(what: str, code: int, reason: str, hint: str) -> CliError:
    return CliError(f"{what} exited with code {code}{f' ({reason})' if reason else ''}; {hint}", EXIT_DATA)


def _run_until_interrupted(command: list[str]) -> tuple[int, str] | None:
    """Run a viewer in the foreground; Ctrl-C stops it and waits until it has exited. Its exit
    code and reason (_viewer_reason) when it ended by itself, None when Ctrl-C stopped it."""
    with tempfile.TemporaryFile() as log:
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log)
        try:
            code = process.wait()
        except KeyboardInterrupt:
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            return None
        return code, _viewer_reason(log)


def _start_viewer(path: Path, blueprint_file: Path | None = None) -> None:
    """The native viewer on `path` (and a blueprint file, loaded after it), left running on its
    own; a CliError when it exits with an error within VIEWER_START_S (no display, most often)."""
    with tempfile.TemporaryFile() as log:  # the viewer keeps writing its log here once we are gone
        viewer = subprocess.Popen([_rerun_executable(), *_viewer_files(path, blueprint_file)], start_new_session=True,
                                  stdout=subprocess.DEVNULL, stderr=log)
        try:
            code = viewer.wait(timeout=VIEWER_START_S)
        except subprocess.TimeoutExpired:
            code = 0  # still running: its window is open
        if code != 0:
            raise _viewer_failed("the Rerun viewer", code, _viewer_reason(log),
                                 f"to view it without a display, open it in a browser: {_web_view_command(path)}")
    print("opened the Rerun viewer")


def _web_view_command(path: Path, at_step: int | None = None) -> str:
    at = f" --at {at_step}" if at_step is not None else ""
    return f"heatviz view {shlex.quote(str(path))}{at} --viewer web"


def _viewer_files(path: Path, blueprint_file: Path | None) -> list[str]:
    return [str(path)] + ([str(blueprint_file)] if blueprint_file is not None else [])


@dataclass(frozen=True)
class WebServe:
    """Where `--viewer web` serves: the page on web_port, the recording's gRPC stream on
    grpc_port, both on host."""

    host: str = "127.0.0.1"
    web_port: int = DEFAULT_WEB_PORT
    grpc_port: int = DEFAULT_GRPC_PORT

    @property
    def url_host(self) -> str:
        """The host a browser names: this machine's name when serving on every interface."""
        return socket.gethostname() if self.host in ("0.0.0.0", "::", "") else self.host

    @property
    def url(self) -> str:
        """The viewer page streaming the recording."""
        data = f"rerun+http://{self.url_host}:{self.grpc_port}/proxy"
        return f"http://{self.url_host}:{self.web_port}/?url={urllib.parse.quote(data, safe='')}"

    def tunnel_line(self) -> str:
        """The one ssh command that forwards both ports from a laptop to this machine."""
        w, g = self.web_port, self.grpc_port
        return (f"from another machine: ssh -L {w}:127.0.0.1:{w} -L {g}:127.0.0.1:{g} {_ssh_host()}, "
                f"then open the address above with 127.0.0.1 as its host")


def _ssh_host() -> str:
    user = os.environ.get("USER") or os.environ.get("LOGNAME")
    return f"{user}@{socket.gethostname()}" if user else socket.gethostname()


def _web_serve_config(args: argparse.Namespace) -> WebServe:
    """--host, --web-port and --grpc-port of --viewer web, checked before anything runs: both
    ports free on the host, a warning when the host is not a loopback address."""
    from heatviz.viser_app import is_loopback

    serve = WebServe(host=args.host or "127.0.0.1", web_port=args.web_port, grpc_port=args.grpc_port)
    if serve.web_port == serve.grpc_port:
        raise CliError(f"--web-port and --grpc-port are both {serve.web_port}; give two different ports")
    for flag, port in (("--web-port", serve.web_port), ("--grpc-port", serve.grpc_port)):
        if not _port_free(port, serve.host):
            raise CliError(f"port {port} on {serve.host} is in use; pass a free one with {flag} (1-65535)")
    if not is_loopback(serve.host):
        print(f"heatviz {args.command}: warning: serving on {serve.host}: anyone who can reach this machine can open "
              "the recording", file=sys.stderr)
    return serve


def _has_display() -> bool:
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _open_viewer(mode: str, path: Path, web: WebServe | None, keep_file: bool, at_step: int | None = None,
                 blueprint_file: Path | None = None) -> None:
    """Open `path` in the viewer `mode` names; `blueprint_file` (an .rbl, e.g. one at a step)
    replaces its layout. `at_step` only words the hint of --viewer none."""
    if mode == "auto":
        mode = "native" if _has_display() else "none"
    if mode == "none":
        quoted = shlex.quote(str(path))
        native = f"rerun {quoted}" if at_step is None else f"heatviz view {quoted} --at {at_step}"
        print(f"open it with: {native} (needs a display)\n"
              f"or in a browser: {_web_view_command(path, at_step)}")
        return
    if mode == "native" and keep_file:
        _start_viewer(path, blueprint_file)
        return
    if mode == "native":  # the file is temporary: keep this process alive while the viewer reads it
        print("opening the Rerun viewer (close it to finish)", flush=True)
        ended = _run_until_interrupted([_rerun_executable(), *_viewer_files(path, blueprint_file)])
        if ended is not None and ended[0] != 0:
            raise _viewer_failed("the Rerun viewer", *ended, "the recording was temporary (--no-save): replay with "
                                 "--viewer web, or with --save PATH and open it with heatviz view PATH --viewer web")
        return
    web = web or WebServe()
    print(f"serving the Rerun web viewer at {web.url} (Ctrl-C to stop)\n{web.tunnel_line()}", flush=True)
    ended = _run_until_interrupted([_rerun_executable(), "--serve-web", "--bind", web.host,
                                    "--port", str(web.grpc_port), "--web-viewer-port", str(web.web_port),
                                    *_viewer_files(path, blueprint_file)])
    if ended is not None and ended[0] != 0:
        raise _viewer_failed("the Rerun web viewer", *ended, "nothing is served")


def _port_free(port: int, host: str = "127.0.0.1") -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def _build_planners(planner_ids: list[str], args: argparse.Namespace):
    from planner_core.models.goal_selection import GoalSelectionError
    from planner_core.models.registry import UnknownPlannerError
    from planner_core.training.checkpoint import CheckpointError

    if len(set(planner_ids)) != len(planner_ids):
        raise CliError(f"--models names a planner twice: {' '.join(planner_ids)}")
    paired = next((i for i in planner_ids if ":" in i and not i.endswith(CHECKPOINT_SUFFIX)), None)
    if paired is not None:
        raise CliError(f"--models {paired}: a PLANNER:EGO_MODEL or PLANNER:NAME=VALUE pair is for replay and "
                       f"explore; here give the planner and --ego-model")
    try:
        selection = goal_selection_of(args)
    except GoalSelectionError as exc:
        raise CliError(str(exc)) from None
    try:
        planners = [_planner_of(planner_id, selection) for planner_id in planner_ids]
    except UnknownPlannerError as exc:
        raise CliError(str(exc)) from None
    except CheckpointError as exc:
        raise CliError(str(exc), EXIT_DATA) from None
    _check_unique_names(planners)
    return planners


def _driven_planners(specs: list[str], args: argparse.Namespace):
    """replay and explore: the planners of --models, each entry a planner (as `_build_planners`
    takes it), PLANNER:EGO_MODEL (that planner under its own ego model, named PLANNER-EGO_MODEL in
    the recording), or PLANNER:NAME=VALUE,... (under its own tracker limits, named by them, e.g.
    M2d-lookahead_s-1): `--models M3 M3:tracker-heading M3:lookahead_s=1.0` puts one network under
    three controllers side by side. Returns the planners and the PlannerDrive of each such name."""
    if len(set(specs)) != len(specs):
        raise CliError(f"--models names a planner twice: {' '.join(specs)}")
    planners, drives = [], {}
    for spec in specs:
        planner_id, drive, suffix = _split_drive(spec)
        (planner,) = _build_planners([planner_id], args)
        if drive is not None:
            planner.name = f"{planner.name}-{suffix}"
            drives[planner.name] = drive
        planners.append(planner)
    _check_unique_names(planners)
    return planners, drives


def _check_unique_names(planners) -> None:
    names = [p.name for p in planners]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise CliError(f"--models names two planners {twice[0]}: a checkpoint file is named by its stem; "
                       f"rename it (e.g. {twice[0]}-new.safetensors)")


def _split_drive(spec: str):
    """'M3:tracker-heading' -> ('M3', PlannerDrive(ego_model=TRACKER_HEADING), 'tracker-heading');
    'M3:lookahead_s=1.0' -> ('M3', PlannerDrive(tracker=...), 'lookahead_s-1'); 'M3' -> ('M3', None, '')."""
    from planner_core.simulation.config import EgoModel, PlannerDrive
    from planner_core.simulation.tracker import TrackerConfigError, tracker_from_fields, tracker_label

    planner_id, sep, how = spec.rpartition(":")
    if not sep or spec.endswith(CHECKPOINT_SUFFIX):  # a checkpoint path may hold a colon
        return spec, None, ""
    valid = [m.value for m in EgoModel]
    if planner_id and "=" in how:
        try:
            limits = tracker_from_fields(how)
        except TrackerConfigError as exc:
            raise CliError(f"--models {spec}: {exc}") from None
        # named without '=', which Rerun escapes in entity paths: M2d:lookahead_s=1.0 -> M2d-lookahead_s-1
        return planner_id, PlannerDrive(tracker=limits), tracker_label(limits).replace("=", "-").replace(",", "-")
    if how not in valid or not planner_id:
        raise CliError(f"--models {spec}: give PLANNER:EGO_MODEL with an ego model of {', '.join(valid)}, "
                       f"or PLANNER:NAME=VALUE,... with tracker limits, e.g. M2d:lookahead_s=1.0")
    return planner_id, PlannerDrive(ego_model=EgoModel(how)), how


CHECKPOINT_SUFFIX = ".safetensors"
CHECKPOINT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


def _planner_of(planner_id: str, selection):
    """A planner id (registry.build_planner), or a checkpoint file of a learned model, named by
    its file's stem in recordings, plots and messages: a candidate beside the shipped model."""
    from planner_core.models.learned import LearnedPlanner
    from planner_core.models.registry import build_planner

    if not planner_id.endswith(CHECKPOINT_SUFFIX):
        return build_planner(planner_id, selection)
    path = Path(planner_id)
    if not CHECKPOINT_NAME.fullmatch(path.stem):
        raise CliError(f"--models {planner_id}: name the checkpoint file with letters, digits, '.', '-' or '_' "
                       f"(its stem names the planner in the recording)")
    planner = LearnedPlanner.from_checkpoint(path, goal_selection=selection)
    planner.name = path.stem
    return planner


def _check_planners_accept(scene, planners) -> None:
    """Each planner takes the scene before any step runs (the expert needs a lane map and a
    route), so a refusal is one line with nothing recorded."""
    from planner_core.models.registry import PLANNERS
    from planner_core.simulation.expert import ExpertError

    for planner in planners:
        try:
            planner.reset(scene)
        except ExpertError as exc:
            others = ", ".join(p for p in PLANNERS if p != planner.name)
            raise CliError(f"{exc}; planners that drive it: {others}") from None


def _closed_loop_config(scene, steps: int | None, agents: str, ego_model: str = "tracker"):
    """The simulator settings of --steps, --agents and --ego-model, checked against the scene;
    prints the scene's notes (e.g. what a real log lacks)."""
    from planner_core.simulation.config import AgentsMode, EgoModel, SimConfig, SimConfigError, resolve_num_steps

    try:
        sim_config = SimConfig(num_steps=steps, agents=AgentsMode(agents), ego_model=EgoModel(ego_model))
        resolve_num_steps(scene, sim_config)
    except SimConfigError as exc:
        raise CliError(str(exc)) from None
    for note in scene.notes:
        print(f"note: {note}", file=sys.stderr)
    return sim_config


def _start_of(scene, sim_config, seed: int | None):
    """The scene and the ego's start state a closed loop runs from: the logged start (None), or
    the evaluation's out-of-distribution start drawn with `seed` (the perturbed scene, whose
    agents are perturbed too); a start the evaluation filters out as unrealistic is a one-line
    error."""
    if seed is None:
        return scene, None
    from planner_core.simulation.perturb import PerturbConfig, perturb

    case = perturb(scene, sim_config.start_step, sim_config.history_steps, PerturbConfig(), seed)
    if case.rejected is not None:
        raise CliError(f"the perturbed start of {scene.id} with seed {seed} is one the evaluation filters out "
                       f"({case.rejected.value}); try another seed, e.g. --perturbed {seed + 1}", EXIT_DATA)
    print(f"perturbed start (seed {seed}): the ego {case.lateral_m:+.2f} m sideways, turned {case.heading_rad:+.2f} rad",
          file=sys.stderr)
    return case.scene, case.start


def cmd_replay(args: argparse.Namespace) -> int:
    from heatviz.replay import RecordingWriteError, ReplayInterrupted, record_to_file, run_replay
    from heatviz.rerun_sink import ChannelMode, SinkConfig, open_at_commands, verdict_line
    from planner_core.bev.targets import target_config

    planners, drives = _driven_planners(args.models, args)
    names = [p.name for p in planners]
    scene = _load_scene(args.scene_id, args.agent_threshold, args.command)
    _check_planners_accept(scene, planners)
    sim_config = _closed_loop_config(scene, args.steps, args.agents, args.ego_model)
    scene, start = _start_of(scene, sim_config, args.perturbed)

    web = _web_serve_config(args) if args.viewer == "web" else None  # before the replay, not after it
    serve = _viser_serve_config(args.host, args.viser_port, args.command) if args.viser else None
    sink_config = SinkConfig(channels=ChannelMode(args.channels))
    targets = None if args.targets == "none" else target_config(args.targets)
    path = _resolve_save_path(args, scene.id, names)
    progress = not args.no_progress
    if path is None and args.viewer not in ("native", "web"):
        started = time.perf_counter()
        replayed = run_replay(scene, planners, None, sim_config, progress=progress,
                              target_config=targets, keep_records=serve is not None, drives=drives,
                              start=start)
        print(f"replayed {scene.id} with {', '.join(names)}: {replayed.steps} steps in "
              f"{time.perf_counter() - started:.1f} s (nothing saved)")
        for name in names:
            print(f"{name}: {verdict_line(replayed.verdicts[name])}")
        return _serve_viser(replayed.recording, planners, serve) if serve else 0
    typed = [spec if name in drives else name  # a pair as given (M2d:lookahead_s=1.0): the flags replay it
             for spec, name in zip(args.models, names)]
    flags = {"models": " ".join(typed), "steps": str(args.steps or "all"),
             "agents": args.agents, "targets": args.targets, "channels": args.channels,
             "agent-threshold": f"{args.agent_threshold:g}", "ego-model": args.ego_model}
    if args.perturbed is not None:
        flags["perturbed"] = str(args.perturbed)
    with tempfile.TemporaryDirectory(prefix="heatviz-") as temp_dir:
        target = path or Path(temp_dir) / "replay.rrd"  # a viewer needs a file even with --no-save
        try:
            stats = record_to_file(scene, planners, target, sim_config, sink_config, progress=progress,
                                   target_config=targets, flags=flags, keep_records=serve is not None,
                                   drives=drives, start=start)
        except ReplayInterrupted as exc:
            kept = f"kept the recording of those steps in {path}" if path else "nothing saved (--no-save)"
            print(f"heatviz replay: interrupted after {exc.steps} steps; {kept}", file=sys.stderr)
            return 130
        except RecordingWriteError as exc:
            raise CliError(f"{exc}; free some space or pass --save PATH elsewhere", EXIT_DATA) from None
        where = str(path) if path else "a temporary file"
        print(f"replayed {scene.id} with {', '.join(names)}: {stats.steps} steps in {stats.wall_s:.1f} s, "
              f"saved {stats.size_bytes / 1e6:.2f} MB to {where}")
        for name in names:
            print(f"{name}: {verdict_line(stats.verdicts[name])}")
            for line in open_at_commands(stats.verdicts[name], path) if path else ():
                print(f"  {line}")
        failures = [f.t for v in stats.verdicts.values() for f in v.failures]
        _open_viewer(args.viewer, target, web, keep_file=path is not None, at_step=min(failures, default=None))
    return _serve_viser(stats.recording, planners, serve) if serve else 0  # the loop that was recorded


def check_recording(path: Path) -> None:
    """A CliError unless `path` is a complete, readable Rerun recording."""
    import rerun.chunk as rrc

    if not path.is_file():
        raise CliError(f"recording {str(path)!r} does not exist" if not path.exists()
                       else f"recording {str(path)!r} is not a file; give a .rrd file", EXIT_DATA)
    try:
        with warnings.catch_warnings():  # a file without its footer warns, then fails below
            warnings.simplefilter("ignore")
            for _ in rrc.RrdReader(path).stream():
                pass
    except (RuntimeError, OSError, ValueError) as exc:  # the reader reports bad bytes as RuntimeError
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        reason = reason.removeprefix(f"Failed to read RRD file at {path}: ")
        raise CliError(f"{str(path)!r} is not a readable Rerun recording (.rrd): {reason}", EXIT_DATA) from None


def at_step_blueprint(path: Path, at_step: int):
    """The recording's layout with its time panel at `at_step`; a CliError naming the valid
    range when the recording has no such step."""
    from heatviz.blueprint import blueprint, read_layout

    recorded = read_layout(path)
    if recorded.steps is None:
        raise CliError(f"{str(path)!r} has no `step` timeline (recorded by an older heatviz); --at needs one: "
                       "replay the scene again", EXIT_DATA)
    first, last = recorded.steps
    if not first <= at_step <= last:
        raise CliError(f"--at {at_step} is outside the recording's steps {first}-{last}")
    return blueprint(recorded.layout, at_step)


def cmd_view(args: argparse.Namespace) -> int:
    path = args.path.expanduser()
    check_recording(path)
    at = at_step_blueprint(path, args.at) if args.at is not None else None
    web = _web_serve_config(args) if args.viewer == "web" else None
    folder = Path(tempfile.mkdtemp(prefix="heatviz-")) if at is not None else None
    blueprint_file = folder / f"at-step-{args.at}.rbl" if folder is not None else None
    if at is not None:  # without --at, the recording's own blueprint selects its first failure
        at.save("heatviz", blueprint_file)
    try:
        _open_viewer(args.viewer, path, web, keep_file=True, at_step=args.at, blueprint_file=blueprint_file)
    finally:
        detached = args.viewer == "native" or (args.viewer == "auto" and _has_display())
        if folder is not None and not detached:  # a detached native viewer reads the file after we exit
            shutil.rmtree(folder, ignore_errors=True)
    return 0


def _viser_serve_config(host: str | None, port: int, command: str):
    """Where viser serves: loopback unless --host says otherwise (with a warning); checked before
    any closed loop runs."""
    from heatviz.viser_app import ExploreError, ServeConfig, choose_port, is_loopback

    try:
        serve = ServeConfig(host=host or "127.0.0.1", port=port, allow_remote=host is not None)
        choose_port(serve.host, serve.port, serve.port_tries)
    except ExploreError as exc:
        raise CliError(str(exc)) from None
    if not is_loopback(serve.host):
        print(f"heatviz {command}: warning: serving on {serve.host}: anyone who can reach this machine can open "
              "the scene", file=sys.stderr)
    return serve


def _serve_viser(recording, planners, serve) -> int:
    """Serve recorded closed loops as the viser scene until Ctrl-C, then stop listening."""
    from heatviz.viser_app import ExploreError, explore

    try:
        app = explore(recording, planners, serve)
    except ExploreError as exc:
        raise CliError(str(exc)) from None
    try:  # Ctrl-C may come as soon as the address is out
        print(f"serving {recording.scene.id} ({', '.join(p.name for p in planners)}, {recording.num_steps} steps) "
              f"at {app.url} (Ctrl-C to stop)", flush=True)
        app.serve_forever()
    except KeyboardInterrupt:
        print("stopped the viser server", flush=True)
    finally:
        app.close()
    return 0


def cmd_explore(args: argparse.Namespace) -> int:
    from planner_core.bev.targets import target_config

    serve = _viser_serve_config(args.host, args.port, args.command)  # before the replay, not after it
    planners, drives = _driven_planners(args.models, args)
    scene = _load_scene(args.scene_id, args.agent_threshold, args.command)
    _check_planners_accept(scene, planners)
    sim_config = _closed_loop_config(scene, args.steps, args.agents, args.ego_model)
    scene, start = _start_of(scene, sim_config, args.perturbed)
    targets = None if args.targets == "none" else target_config(args.targets)
    from heatviz.viser_app import ExploreError, record_runs

    try:
        recording = record_runs(scene, planners, sim_config, targets, progress=not args.no_progress,
                                drives=drives, start=start)
    except ExploreError as exc:
        raise CliError(str(exc)) from None
    return _serve_viser(recording, planners, serve)


def cmd_export(args: argparse.Namespace) -> int:
    """A clip of a scene's closed loop (run now) or of a saved recording (.rrd); the output path,
    steps and planners are checked before anything runs (heatviz.export)."""
    from heatviz import export

    view, out, progress = export.View(args.view), args.out.expanduser(), not args.no_progress
    try:
        export.check_output(out)
        if args.source.lower().endswith(".rrd"):
            clip = export.export_recording(Path(args.source).expanduser(), view, out, args.models, args.first,
                                           args.last, args.fps, progress)
        else:
            planners = _build_planners(list(export.choose_planners(view, args.models)), args)
            scene = _load_scene(args.source, args.agent_threshold, args.command)
            _check_planners_accept(scene, planners)
            sim_config = _closed_loop_config(scene, None, args.agents, args.ego_model)
            clip = export.export_scene(scene, planners, sim_config, view, out, args.first, args.last, args.fps,
                                       progress)
    except export.ExportError as exc:
        raise CliError(str(exc), EXIT_DATA if isinstance(exc, export.RecordingError) else EXIT_USAGE) from None
    print(clip.line())
    return 0


COMMANDS = {"list": cmd_list, "replay": cmd_replay, "inspect": cmd_inspect, "view": cmd_view, "explore": cmd_explore,
            "export": cmd_export, "triage": cmd_triage}


def _interrupt_on_sigterm() -> None:
    """SIGTERM stops a command the way Ctrl-C does, so what was recorded is kept."""
    def handler(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():  # signal handlers live on the main thread
        signal.signal(signal.SIGTERM, handler)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    os.environ.setdefault("RUST_LOG", RERUN_LOG_FILTER)  # read when rerun starts its logger
    _interrupt_on_sigterm()
    if argv[:1] == ["train"]:  # argparse cannot pass `--help` and friends through a subcommand
        return cmd_train(argv[1:])
    if argv[:1] == ["eval"]:
        return cmd_eval(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except CliError as exc:
        print(f"heatviz {args.command}: error: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        print(f"heatviz {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
