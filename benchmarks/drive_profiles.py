"""How planners drive, step by step: speed, acceleration, yaw rate and goal jumps over a set of
scenes, for (planner, ego model) pairs, beside the log; and a picture of one scene.

    python -m benchmarks.drive_profiles \\
        --runs M2d-prev:waypoint M2d-prev:tracker M2d:tracker --plot nudge-0001 --out docs/images/nudge-0001-drive.png

`--checkpoint NAME=PATH` runs a checkpoint file under NAME (`--runs M2d cand --checkpoint cand=c.safetensors`).

For each run it prints, over all steps of all scenes: the median |acceleration| and |yaw rate|,
the number of steps whose goal moved more than 4 m in the world from the step before, the
passes, and the same for the log. The figures are the closed loop's, under the simulator's
default settings otherwise (151 steps, agents replaying their logs).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.figure_path import checked_figure_path

GOAL_JUMP_M = 4.0


@dataclass(frozen=True)
class Drive:
    """One run's arrays: time (s), speed, world xy, yaw, goal xy (NaN where none), passed."""

    label: str
    t: np.ndarray
    speed: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    goal: np.ndarray
    passed: bool

    @property
    def accel(self) -> np.ndarray:
        return np.diff(self.speed) / np.diff(self.t)

    @property
    def yaw_rate(self) -> np.ndarray:
        return np.angle(np.exp(1j * np.diff(self.yaw))) / np.diff(self.t)

    @property
    def goal_jumps(self) -> int:
        step = np.hypot(*np.diff(self.goal, axis=0).T)
        return int(np.sum(step[np.isfinite(step)] > GOAL_JUMP_M))


def drive(scene, planner_id: str, ego_model: str, checkpoints: dict[str, Path] | None = None) -> Drive:
    """One closed-loop run; `checkpoints` maps extra planner names to checkpoint files."""
    from planner_core import simulation as sim
    from planner_core.models.learned import LearnedPlanner, Rasterizers
    from planner_core.models.registry import build_planner

    if checkpoints and planner_id in checkpoints:
        planner = LearnedPlanner.from_checkpoint(checkpoints[planner_id])
        planner.name = planner_id
    else:
        planner = build_planner(planner_id)
    config = sim.SimConfig(ego_model=sim.EgoModel(ego_model))
    run = sim.run_scene(scene, planner, config, Rasterizers(scene).for_planner(planner))
    r = run.rollout
    goal = np.where(r.goal_valid[:, None], r.goal_world, np.nan)
    return Drive(f"{planner_id} ({ego_model})", r.t * r.dt, r.speed, np.stack([r.x, r.y], -1), r.yaw, goal,
                 run.result.passed)


def log_drive(scene, start: int, steps: int) -> Drive:
    e = scene.ego
    idx = np.arange(start, start + steps)
    return Drive("log", idx * scene.dt, e.speed[idx], np.stack([e.x[idx], e.y[idx]], -1), e.yaw[idx],
                 np.full((steps, 2), np.nan), True)


def summary(drives: list[Drive]) -> str:
    accel = np.concatenate([np.abs(d.accel) for d in drives])
    yaw_rate = np.concatenate([np.abs(d.yaw_rate) for d in drives])
    return (f"median |accel| {np.median(accel):.2f} m/s2, median |yaw rate| {np.median(yaw_rate):.3f} rad/s, "
            f"goal jumps over {GOAL_JUMP_M:g} m {sum(d.goal_jumps for d in drives)}, "
            f"passed {sum(d.passed for d in drives)}/{len(drives)}")


def plot(scene, drives: list[Drive], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, (ax_speed, ax_path) = plt.subplots(2, 1, figsize=(9, 7), gridspec_kw={"height_ratios": [1, 1.2]})
    for d in drives:
        style = dict(color="black", lw=2.5, alpha=0.5) if d.label == "log" else dict(lw=1.5)
        label = d.label if d.label == "log" else f"{d.label}: {'pass' if d.passed else 'fail'}"
        ax_speed.plot(d.t, d.speed, label=label, **style)
        ax_path.plot(d.xy[:, 0], d.xy[:, 1], **style)
    a = scene.agents
    t0 = int(round(drives[0].t[0] / scene.dt))
    for j in range(a.num_agents):  # the other agents where they are at the first step
        if not a.valid[t0, j]:
            continue
        c, s = math.cos(a.yaw[t0, j]), math.sin(a.yaw[t0, j])
        hl, hw = a.length[t0, j] / 2, a.width[t0, j] / 2
        corners = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw], [hl, hw]]) @ np.array([[c, s], [-s, c]])
        ax_path.fill(a.x[t0, j] + corners[:, 0], a.y[t0, j] + corners[:, 1], color="grey", alpha=0.4)
    lo, hi = drives[0].xy.min(0) - 10, drives[0].xy.max(0) + 10
    ax_path.set_xlim(lo[0], hi[0])
    ax_path.set_ylim(lo[1], hi[1])
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_speed.set_xlabel("time (s)")
    ax_speed.set_ylabel("speed (m/s)")
    ax_path.set_xlabel("x (m)")
    ax_path.set_ylabel("y (m)")
    ax_speed.legend(fontsize=8)
    ax_speed.set_title(f"{scene.id}: speed, and the path driven (other agents at the start in grey)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from planner_core.sources import load_scene
    from planner_core.sources.synthetic.suites import suite_ids

    p = argparse.ArgumentParser(prog="python -m benchmarks.drive_profiles", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=None, help="scene ids (default: paper-50's flexibility scenes)")
    p.add_argument("--runs", nargs="+", default=["M2d-prev:waypoint", "M2d-prev:tracker", "M2d:tracker"],
                   help="PLANNER:EGO_MODEL pairs (ego models: tracker, tracker-heading, waypoint, ideal)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                   help="a checkpoint file to run under NAME in --runs (repeatable), e.g. a candidate beside the "
                        "shipped M2d")
    p.add_argument("--plot", default=None, help="scene id to draw (it need not be in --scenes)")
    p.add_argument("--out", type=Path, default=Path("drive.png"), help="the picture's path")
    args = p.parse_args(argv)
    if args.plot:
        args.out = checked_figure_path(p, "--out", args.out)
    from planner_core.world.scene import Category

    ids = args.scenes
    if ids is None:
        ids = [sid for sid in suite_ids("paper-50") if load_scene(sid).category is Category.FLEXIBILITY]
    runs = [tuple(r.split(":", 1)) if ":" in r else (r, "tracker") for r in args.runs]
    checkpoints = {}
    for given in args.checkpoint:
        name, sep, path = given.partition("=")
        if not (sep and name and Path(path).expanduser().is_file()):
            p.error(f"--checkpoint {given!r}: give NAME=PATH with PATH an existing .safetensors file")
        checkpoints[name] = Path(path).expanduser()
    by_run: dict[str, list[Drive]] = {}
    logs = []
    from planner_core.runtime.progress import progress_bar

    for sid in progress_bar(ids, desc="drives", unit="scene"):
        scene = load_scene(sid)
        for planner_id, ego_model in runs:
            d = drive(scene, planner_id, ego_model, checkpoints)
            by_run.setdefault(d.label, []).append(d)
        first = by_run[next(iter(by_run))][-1]
        logs.append(log_drive(scene, int(round(first.t[0] / scene.dt)), len(first.t)))
    print(f"{len(ids)} scenes")
    print(f"  {'log':28s} {summary(logs)}")
    for label, drives in by_run.items():
        print(f"  {label:28s} {summary(drives)}")
    if args.plot:
        scene = load_scene(args.plot)
        drives = [drive(scene, pid, em, checkpoints) for pid, em in runs]
        plot(scene, drives + [log_drive(scene, int(round(drives[0].t[0] / scene.dt)), len(drives[0].t))], args.out)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
