"""`python -m benchmarks.targets_sigma [--seeds N] [--stride S]`: the M2d target's adaptive sigma
and negative kernels on training scenes, before and after issue 17.

Builds the M2d target of the logged ego state every `stride` steps of seeds 1000..1000+N-1 of
each synthetic family (the training seeds; no training, no rasters: neither the sigma nor the
negative kernels depend on the road mask) and prints
- the share of targets with each candidate sigma, per family and overall, under the rule before
  issue 17 (the largest sigma whose 3-sigma square around the goal pixel holds no footprint
  pixel, `square_support_sigma`) and the current one (the 1-sigma core disc, TargetBuilder);
- the mean mass (sum over pixels) of one agent's negative kernel before (a Gaussian of sigma
  3 px on the agent's centre pixel) and now (targets.box_kernels over its box), for cars and
  vans in those scenes and for a hand-placed car and truck. Only agents whose centre lies
  MARGIN_PX inside the image count, so that neither kernel is cut by the border;
- the share of targets whose goal pixel the negative kernels lower below 1 (no road mask).
Importing this module runs nothing.
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import numpy as np

from planner_core.bev.frame import BevConfig, BevFrame
from planner_core.bev.targets import (
    TARGET_CONFIGS,
    TargetBuilder,
    TargetConfig,
    box_kernels,
    footprint_window,
    goal_pixel_of,
    kernel_radius_px,
    splat_kernels,
)
from planner_core.sources import load_scene
from planner_core.sources.synthetic.families import Family
from planner_core.world.geometry import box_corners

FIRST_TRAIN_SEED = 1000
OLD_NEGATIVE_SIGMA_PX = 3.0  # TargetConfig.negative_sigma_px before issue 17
MARGIN_PX = 20  # agents whose centre lies this far inside the image have uncut kernels
VAN_LENGTH_M = 5.1  # synthetic cars are 4.2..5.0 m long, vans 5.2..6.0 m
HAND_PLACED = {"car 4.5 x 1.85 m (hand-placed)": (4.5, 1.85), "truck 10 x 2.5 m (hand-placed)": (10.0, 2.5)}


def square_support_sigma(frame: BevFrame, goal_pixel: np.ndarray, corners: np.ndarray,
                         candidates: tuple[float, ...]) -> float:
    """The adaptive rule before issue 17: the largest candidate whose 3-sigma square around the
    goal pixel holds no footprint pixel of the boxes `corners` (M, 4, 2) (world); the smallest
    when every one does."""
    r_max = kernel_radius_px(candidates[-1])
    rows, cols = np.nonzero(footprint_window(frame, goal_pixel, r_max, corners))
    nearest = int(np.maximum(np.abs(rows - r_max), np.abs(cols - r_max)).min()) if len(rows) else r_max + 1
    fitting = [s for s in candidates if kernel_radius_px(s) < nearest]
    return float(fitting[-1]) if fitting else float(candidates[0])


def kernel_masses(centre_pixel: np.ndarray, corners_px: np.ndarray, config: TargetConfig,
                  shape: tuple[int, int]) -> tuple[float, float]:
    """One agent's negative kernel mass (px) before (centred Gaussian) and now (over its box)."""
    before = splat_kernels(np.asarray(centre_pixel)[None], OLD_NEGATIVE_SIGMA_PX, shape).sum()
    return float(before), float(box_kernels(corners_px[None], config.negative_sigma_px, shape).sum())


@dataclass
class Tally:
    sigmas: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))  # (family, rule) -> sigma
    masses: dict[str, list[tuple[float, float]]] = field(default_factory=lambda: defaultdict(list))
    goal_below_one: Counter = field(default_factory=Counter)  # "before" / "after" / "targets"


def tally_scene(tally: Tally, scene, family: str, stride: int, config: TargetConfig,
                bev: BevConfig = BevConfig()) -> None:
    """Add the targets of every `stride`-th logged state of `scene` to `tally`."""
    builder = TargetBuilder(scene)
    tracks, horizon = scene.agents, config.horizon_steps(scene.dt)
    for t in range(0, scene.num_steps - horizon, stride):
        frame = bev.frame(scene.ego.pose(t))
        tg = builder.build(t, frame, None, config)
        future = t + horizon
        corners = box_corners(tracks.x[future], tracks.y[future], tracks.yaw[future], tracks.length[future],
                              tracks.width[future])[tg.footprint_agents]
        before = square_support_sigma(frame, np.array(tg.goal_pixel), corners, config.sigma_candidates_px)
        for key in (family, "all"):
            tally.sigmas[key, "before"][before] += 1
            tally.sigmas[key, "after"][tg.sigma_px] += 1

        old_negative = splat_kernels(tg.negative_px, OLD_NEGATIVE_SIGMA_PX, tg.shape)
        row, col = tg.goal_pixel
        if 0 <= row < tg.shape[0] and 0 <= col < tg.shape[1]:
            tally.goal_below_one["targets"] += 1
            tally.goal_below_one["before"] += bool(old_negative[row, col] > 0)
            tally.goal_below_one["after"] += bool(tg.negative[row, col] > 0)

        boxes_px = tg.footprints_px[np.isin(tg.footprint_agents, tg.negative_agents)]
        for agent, centre, box in zip(tg.negative_agents, tg.negative_px, boxes_px):
            if ((centre >= MARGIN_PX) & (centre < np.array(tg.shape) - MARGIN_PX)).all():
                kind = "van" if tracks.length[future, agent] >= VAN_LENGTH_M else "car"
                tally.masses[f"{kind} in the scenes"].append(kernel_masses(centre, box, config, tg.shape))


def hand_placed_masses(config: TargetConfig, bev: BevConfig = BevConfig()) -> dict[str, tuple[float, float]]:
    """Kernel masses of the HAND_PLACED boxes at the image centre, averaged over yaws 0..pi/2."""
    frame = bev.frame(np.zeros(3))
    centre_world = frame.pixel_to_world(np.array([bev.shape[0] / 2, bev.shape[1] / 2]))
    out = {}
    for name, (length, width) in HAND_PLACED.items():
        masses = []
        for yaw in np.linspace(0.0, np.pi / 2, 7):
            corners_px = frame.world_to_pixel(box_corners(*centre_world, yaw, length, width))
            masses.append(kernel_masses(goal_pixel_of(frame.world_to_pixel(centre_world)), corners_px, config,
                                        bev.shape))
        out[name] = tuple(np.mean(masses, 0))
    return out


def format_report(tally: Tally, hand: dict[str, tuple[float, float]], config: TargetConfig,
                  families: tuple[str, ...]) -> str:
    candidates = config.sigma_candidates_px
    lines = ["share of M2d targets per sigma (%), before (3-sigma square) -> after (1-sigma core disc)",
             f"{'family':<13}{'targets':>8}" + "".join(f"{f'sigma {c:g}':>16}" for c in candidates)]
    for key in (*families, "all"):
        before, after = tally.sigmas[key, "before"], tally.sigmas[key, "after"]
        n = sum(after.values())
        cells = "".join(f"{100 * before[c] / n:>7.1f} ->{100 * after[c] / n:>5.1f}" for c in candidates)
        lines.append(f"{key:<13}{n:>8}{cells}")
    lines += ["", "mean negative kernel mass of one agent (px; x 0.25 for m^2), before (centred Gaussian "
              f"sigma {OLD_NEGATIVE_SIGMA_PX:g} px) -> after (box, fall-off {config.negative_sigma_px:g} px)",
              f"{'agent':<34}{'n':>7}{'before':>10}{'after':>10}"]
    for name, values in sorted(tally.masses.items()):
        before, after = np.mean(values, 0)
        lines.append(f"{name:<34}{len(values):>7}{before:>10.1f}{after:>10.1f}")
    for name, (before, after) in hand.items():
        lines.append(f"{name:<34}{'-':>7}{before:>10.1f}{after:>10.1f}")
    g = tally.goal_below_one
    lines += ["", f"targets whose goal pixel a negative kernel lowers below 1 (goal in view, {g['targets']}): "
              f"before {100 * g['before'] / max(g['targets'], 1):.1f}%, "
              f"after {100 * g['after'] / max(g['targets'], 1):.1f}%"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.targets_sigma", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=50, help="training seeds per family, from 1000 (default 50)")
    parser.add_argument("--stride", type=int, default=10, help="steps between targets (default 10)")
    args = parser.parse_args(argv)
    config = TARGET_CONFIGS["M2d"]
    families = tuple(f.value for f in Family)
    tally = Tally()
    for family in families:
        for seed in range(FIRST_TRAIN_SEED, FIRST_TRAIN_SEED + args.seeds):
            tally_scene(tally, load_scene(f"{family}-{seed:04d}"), family, args.stride, config)
    print(f"seeds {FIRST_TRAIN_SEED}..{FIRST_TRAIN_SEED + args.seeds - 1} of {', '.join(families)}; "
          f"logged states every {args.stride} steps")
    print(format_report(tally, hand_placed_masses(config), config, families))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
