"""Peak memory: the maximum resident set of a replay and of an evaluation worker, each in a
fresh child process, read from the kernel's accounting of that child when it exits.

`run_child(argv)` runs a command and returns its wall time and peak RSS (`os.wait4`: the
largest of that child and the descendants it waited for, no other process mixed in; started
from a small launcher so that this process's own size does not leak into the figure).
`measure_replay_memory` runs `heatviz replay` with nothing logged (`--no-save`) and, by default,
again logging to an .rrd at the default settings; `measure_eval_worker_memory` runs
`python -m benchmarks.memory_bench eval-worker`, which is what one `heatviz eval` pool worker
does: one torch thread, then `evaluate_job` for each scene in turn (nominal and, by default, the
perturbed start). Importing this module runs nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HEATVIZ = (sys.executable, "-m", "heatviz.cli")  # `heatviz` of this environment


class ChildError(RuntimeError):
    """A benchmarked command that failed or ran past its time limit."""


@dataclass(frozen=True)
class ChildRun:
    """A finished child process: its command, wall seconds and peak resident set in bytes."""

    argv: tuple[str, ...]
    wall_s: float
    max_rss_bytes: int


def run_child(argv: list[str] | tuple[str, ...], timeout_s: float = 900.0) -> ChildRun:
    """Run `argv` from the repository root (stdout discarded) and return its wall time and peak
    RSS; a non-zero exit or a timeout is a ChildError with the last line it wrote to stderr.

    The command is started by a small launcher process (this module, stdlib only) rather than
    from here: a process's ru_maxrss starts at the high-water mark of the address space it was
    exec'd from, so a child forked straight from this large process would report at least this
    process's own peak."""
    argv = tuple(str(a) for a in argv)
    launcher = [sys.executable, "-m", "benchmarks.memory_bench", "launch", "--timeout", str(timeout_s), "--", *argv]
    done = subprocess.run(launcher, cwd=REPO, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise ChildError(f"{shlex.join(argv)}: {(done.stderr.strip().splitlines() or ['launcher failed'])[-1]}")
    report = json.loads(done.stdout)
    return ChildRun(argv, report["wall_s"], report["max_rss_bytes"])


def launch(argv: list[str], timeout_s: float) -> int:
    """The launcher: run `argv`, reap it with os.wait4 and print its wall time and peak RSS as
    JSON; a failure or a timeout exits 1 with the command and its last stderr line."""
    with tempfile.TemporaryFile() as stderr:
        started = time.perf_counter()
        child = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=stderr)
        timer = threading.Timer(timeout_s, child.kill)
        timer.start()
        try:
            _, status, usage = os.wait4(child.pid, 0)
        finally:
            timer.cancel()
        wall_s = time.perf_counter() - started
        child.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
        if child.returncode != 0:
            stderr.seek(0)
            lines = stderr.read().decode(errors="replace").strip().splitlines() or ["(no output)"]
            why = f"ran past {timeout_s:.0f} s" if wall_s >= timeout_s else f"exited with {child.returncode}"
            print(f"{why}: {lines[-1]}", file=sys.stderr)
            return 1
    # Linux reports ru_maxrss in KiB: the largest of the child and the descendants it waited for
    print(json.dumps({"wall_s": wall_s, "max_rss_bytes": usage.ru_maxrss * 1024}))
    return 0


def _figure(kind: str, command: str, run: ChildRun, **settings) -> dict:
    return {"process": kind, **settings, "command": command, "wall_s": run.wall_s, "max_rss_bytes": run.max_rss_bytes}


def measure_replay_memory(scene_id: str, planner_id: str = "M2d", num_steps: int | None = None,
                          logged: bool = True) -> list[dict]:
    """Peak RSS of `heatviz replay` without a sink and, when `logged`, logging to an .rrd at the
    default settings."""
    steps = [] if num_steps is None else ["--steps", str(num_steps)]
    flags = [scene_id, "--models", planner_id, "--viewer", "none", "--no-progress", *steps]
    command = " ".join(["heatviz replay", *flags])
    settings = {"scene": scene_id, "planner": planner_id, "steps": num_steps or "all"}
    figures = [_figure("replay, no sink", f"{command} --no-save", run_child([*HEATVIZ, "replay", *flags, "--no-save"]),
                       **settings)]
    if logged:
        with tempfile.TemporaryDirectory() as tmp:
            run = run_child([*HEATVIZ, "replay", *flags, "--save", str(Path(tmp) / "replay.rrd")])
        figures.append(_figure("replay, logging to .rrd", f"{command} --save <tmp>.rrd", run, **settings))
    return figures


def measure_eval_worker_memory(scene_ids: list[str], model_id: str = "M2d", num_steps: int | None = None,
                               ood: bool = True) -> dict:
    """Peak RSS of one evaluation worker that runs `scene_ids` one after another."""
    argv = [sys.executable, "-m", "benchmarks.memory_bench", "eval-worker", "--model", model_id,
            "--scenes", *scene_ids]
    if num_steps is not None:
        argv += ["--steps", str(num_steps)]
    if not ood:
        argv.append("--no-ood")
    run = run_child(argv)
    return _figure("eval worker", " ".join(["python", *argv[1:]]), run, scenes=len(scene_ids), model=model_id,
                   steps=num_steps or "all", ood=ood)


def eval_worker(scene_ids: list[str], model_id: str, num_steps: int | None, ood: bool) -> None:
    """What a `heatviz eval` pool worker does with these scenes (its initializer sets one thread)."""
    import torch

    from planner_core.evaluation.jobs import EvalConfig, evaluate_job, jobs_of

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        config = EvalConfig(models=(model_id,), out_dir=Path(tmp), scene_ids=tuple(scene_ids), ood=ood,
                            num_steps=num_steps, progress=False)
        for job in jobs_of(config):
            evaluate_job(job)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.memory_bench")
    commands = parser.add_subparsers(dest="command", required=True)
    launcher = commands.add_parser("launch", help="run a command and print its wall time and peak RSS as JSON")
    launcher.add_argument("--timeout", type=float, required=True)
    launcher.add_argument("argv", nargs="+")
    worker = commands.add_parser("eval-worker", help="run scenes as one evaluation worker does")
    worker.add_argument("--model", default="M2d")
    worker.add_argument("--scenes", nargs="+", required=True)
    worker.add_argument("--steps", type=int, default=None)
    worker.add_argument("--no-ood", action="store_true")
    args = parser.parse_args(argv)
    if args.command == "launch":
        return launch(args.argv, args.timeout)
    eval_worker(args.scenes, args.model, args.steps, not args.no_ood)
    return 0


if __name__ == "__main__":
    sys.exit(main())
