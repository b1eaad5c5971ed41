"""`python -m benchmarks.training_mix [--scenes N] [--first-seed S] [--stride K]`: the training
sampler's mix of draws on the default recipe's training scenes, before and after issue 17.

For every sample the recipe would render (scenes S..S+N-1, families cycling; one sample every K
steps) it takes the turn class, the interaction, overtake and red-light flags and the ego's
speed from the logged scene, exactly as planner_core.training.samples.render_scene does, without rendering a raster,
and prints the mix (planner_core.training.sampling.format_mix) under
- uniform draws (every sample once an epoch: M2a-M2c),
- the rule before issue 17 (turn classes equalised, EQUALISED_SAMPLING),
- the rule now (turns capped, hard cases up-weighted, HARD_CASE_SAMPLING),
with, for each, the share of draws that are nudge frames with the parked car ahead (nudge
interaction frames) and the most draws one sample gets in an epoch. Importing this module runs
nothing.
"""

from __future__ import annotations

import argparse

import numpy as np

from planner_core.sources import load_scene
from planner_core.sources.synthetic.families import Family
from planner_core.training.hard_cases import is_interaction, is_overtake, is_red_light
from planner_core.training.samples import SampleSpec, SceneRef, scene_refs, turn_class
from planner_core.training.sampling import (
    EQUALISED_SAMPLING,
    HARD_CASE_SAMPLING,
    SampleMix,
    SamplingConfig,
    draw_weights,
    format_mix,
    sample_mix,
)
from planner_core.training.train import TrainConfig


def frames_of(ref: SceneRef, spec: SampleSpec) -> dict[str, np.ndarray]:
    """The sampled steps of one scene: family, turn, interaction, overtake, red_light, speed (each (n,))."""
    scene = load_scene(ref.id)
    steps = [int(t) for t in spec.steps(scene.num_steps)]
    return {"family": np.full(len(steps), list(Family).index(ref.family)),
            "turn": np.array([turn_class(scene, t) for t in steps], np.int64),
            "interaction": np.array([is_interaction(scene, t) for t in steps], bool),
            "overtake": np.array([is_overtake(scene, t) for t in steps], bool),
            "red_light": np.array([is_red_light(scene, t) for t in steps], bool),
            "speed": scene.ego.speed[steps]}


def report(name: str, frames: dict[str, np.ndarray], sampling: SamplingConfig | None) -> SampleMix:
    n = len(frames["turn"])
    weights = np.ones(n) if sampling is None else draw_weights(frames["turn"], frames["interaction"],
                                                               frames["overtake"], frames["red_light"], sampling)
    mix = sample_mix(frames["family"], frames["turn"], frames["interaction"], frames["overtake"],
                     frames["red_light"], frames["speed"], weights)
    nudge_ahead = (frames["family"] == list(Family).index(Family.NUDGE)) & frames["interaction"]
    print(format_mix(mix, name))
    print(f"  nudge frames with the parked car ahead: {nudge_ahead.sum()} samples, "
          f"{weights[nudge_ahead].sum() / weights.sum():.1%} of the draws")
    print(f"  most draws of one sample in an epoch: {n * weights.max() / weights.sum():.1f}\n")
    return mix


def main(argv: list[str] | None = None) -> int:
    recipe = TrainConfig()
    p = argparse.ArgumentParser(prog="python -m benchmarks.training_mix", description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=recipe.train_scenes, help="training scenes (the recipe's 500)")
    p.add_argument("--first-seed", type=int, default=recipe.first_seed)
    p.add_argument("--stride", type=int, default=recipe.step_stride, help="one sample every this many steps")
    args = p.parse_args(argv)
    spec = SampleSpec(step_stride=args.stride)
    parts = [frames_of(ref, spec) for ref in scene_refs(args.first_seed, args.scenes)]
    frames = {k: np.concatenate([part[k] for part in parts]) for k in parts[0]}
    print(f"scenes {args.first_seed}-{args.first_seed + args.scenes - 1}, one sample every {args.stride} steps\n")
    report("uniform (every sample once an epoch)", frames, None)
    report("before: turn classes equalised", frames, EQUALISED_SAMPLING)
    report(f"after: turns capped at {HARD_CASE_SAMPLING.turn_cap:g}x, interaction x"
           f"{HARD_CASE_SAMPLING.interaction_weight:g}, overtake x{HARD_CASE_SAMPLING.overtake_weight:g}, "
           f"red light x{HARD_CASE_SAMPLING.red_light_weight:g}",
           frames, HARD_CASE_SAMPLING)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
