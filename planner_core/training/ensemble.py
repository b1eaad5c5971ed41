"""Ensembles of a heatmap model (planner_core.models.ensemble): train the members one by one, each
by the same recipe with its own seed, and write them as one checkpoint.

`heatviz train M2d --members 2` (planner_core.training.train.train_members) trains seeds s and
s + 1 (s: --seed) and writes their ensemble.
Each member's own checkpoint is kept under the sample cache folder
(`members/<model>-<recipe>-seed<s>.safetensors`), so a run stopped after its first member starts
again at the second. The ensemble is stored in float16: two width-16 networks take the 3.9 MB of
one in float32 (the heatmaps of the float16 weights differ from the float32 ones by less than
1e-3; tests/test_ensemble.py).

`python -m planner_core.training.ensemble A.safetensors B.safetensors --out M2d.safetensors` writes
the ensemble of checkpoints trained before.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
from collections.abc import Sequence
from pathlib import Path

from planner_core.bev.targets import TARGET_CONFIGS
from planner_core.models.ensemble import HeatmapEnsemble
from planner_core.models.zoo import ModelKind, model_kind
from planner_core.training.checkpoint import (
    CheckpointError,
    CheckpointInfo,
    MemberRecord,
    TrainingRecord,
    code_version,
    load_checkpoint,
    read_info,
    save_checkpoint,
)

ENSEMBLE_DTYPE = "float16"
# what may differ between an ensemble's members: the seed, the target (recorded per member) and the run's figures
PER_MEMBER_FIELDS = ("seed", "target", "steps", "wall_time_s", "samples_per_s", "dagger", "init_from")


def _recipe_of(training: TrainingRecord) -> TrainingRecord:
    return dataclasses.replace(training, **{name: None if name in ("target", "dagger", "init_from") else 0
                                            for name in PER_MEMBER_FIELDS})


def _first_difference(a: TrainingRecord, b: TrainingRecord) -> str:
    for f in dataclasses.fields(TrainingRecord):
        if getattr(a, f.name) != getattr(b, f.name):
            return f.name
    return ""


def ensemble_info(infos: Sequence[CheckpointInfo], validation) -> CheckpointInfo:
    """The sidecar of the ensemble of checkpoints `infos` (weights' hash and size left to save_checkpoint)."""
    if len(infos) < 2:
        raise CheckpointError(f"an ensemble needs at least 2 checkpoints, got {len(infos)}")
    first = infos[0]
    if model_kind(first.model_id) is not ModelKind.HEATMAP:
        raise CheckpointError(f"{first.model_id} has no heatmap: only M2a-M2d and M3 make ensembles")
    for info in infos:
        if info.model_id != first.model_id:
            raise CheckpointError(f"ensemble members must be one model: {first.model_id} and {info.model_id}")
        if info.architecture.members != 1:
            raise CheckpointError(f"ensemble members must be single networks; one holds {info.architecture.members}")
        if info.architecture != first.architecture or info.raster_config != first.raster_config:
            raise CheckpointError("ensemble members must share one architecture and raster; these differ")
        if info.training.interrupted:
            raise CheckpointError(f"an interrupted training ({info.training.steps} steps) is not an ensemble member")
        if info.goal_selection != first.goal_selection:
            raise CheckpointError(f"ensemble members must name one goal rule; {first.goal_selection.describe()} and "
                                  f"{info.goal_selection.describe()} differ")
        difference = _first_difference(_recipe_of(info.training), _recipe_of(first.training))
        if difference:
            raise CheckpointError(f"ensemble members must share one recipe but for their seeds and targets; "
                                  f"training.{difference} differs")
    members = tuple(MemberRecord(weights_sha256=i.weights_sha256, seed=i.training.seed, steps=i.training.steps,
                                 wall_time_s=i.training.wall_time_s, validation=i.validation, target=i.training.target)
                    for i in infos)
    steps = sum(m.steps for m in members)
    wall = sum(m.wall_time_s for m in members)
    training = dataclasses.replace(
        first.training, steps=steps, wall_time_s=round(wall, 2),
        samples_per_s=round(steps * first.training.batch_size * first.training.world_size / max(wall, 1e-9), 2),
        members=members)
    return dataclasses.replace(first, architecture=dataclasses.replace(first.architecture, members=len(infos)),
                               training=training, validation=validation, code_version=code_version(),
                               weights_sha256="", weights_bytes=0, weights_dtype=ENSEMBLE_DTYPE)


def validation_samples(info: CheckpointInfo, cache_dir: str | None, progress: bool = False):
    """The held-out samples a member was validated on: its validation scenes, no augmentation,
    in its raster and target."""
    from planner_core.training.samples import NO_AUGMENTATION, SampleSpec, build_samples, scene_refs

    t = info.training
    if not t.val_seeds:
        return None
    refs = scene_refs(t.train_seeds[0], len(t.train_seeds) + len(t.val_seeds))[len(t.train_seeds):]
    spec = SampleSpec(raster=info.raster_config, target=t.target or TARGET_CONFIGS[info.model_id],
                      augment=NO_AUGMENTATION, step_stride=t.step_stride, seed=t.seed)
    return build_samples(refs, spec, cache_dir, progress=progress)


def combine(paths: Sequence[str | Path], out: str | Path, cache_dir: str | None = None,
            progress: bool = False) -> Path:
    """Write the ensemble of the checkpoints at `paths` to `out` (its sidecar beside it), with
    open-loop figures on the first member's validation scenes; returns `out`."""
    from planner_core.training.openloop import openloop_figures

    loaded = [load_checkpoint(p) for p in paths]
    infos = [info for _, info in loaded]
    ensemble_info(infos, None)  # refuse mismatched members before any work
    ensemble = HeatmapEnsemble.of([network for network, _ in loaded])
    samples = validation_samples(infos[0], cache_dir, progress)
    validation = openloop_figures(ensemble, samples) if samples is not None else None
    return save_checkpoint(out, ensemble, ensemble_info(infos, validation))


def recipe_key(config) -> str:
    """12 hex digits naming a TrainConfig's recipe: everything but the seed and where things go."""
    plain = dataclasses.replace(config, seed=0, out=None, cache_dir=None, workers=1, progress=False)
    return hashlib.sha256(repr(plain).encode()).hexdigest()[:12]


def finished_member(path: Path, seed: int) -> bool:
    """Whether `path` holds a finished training of seed `seed` (a member to reuse)."""
    if not path.is_file():
        return False
    try:
        info = read_info(path)
    except CheckpointError:
        return False
    return info.training.seed == seed and not info.training.interrupted


def main(argv: list[str] | None = None) -> int:
    from planner_core.runtime.command_line import EXIT_USAGE, OneLineArgumentParser
    from planner_core.training.samples import DEFAULT_CACHE_DIR

    parser = OneLineArgumentParser(prog="python -m planner_core.training.ensemble",
                                   description="write the ensemble of trained checkpoints of one heatmap model")
    parser.add_argument("weights", nargs="+", help="the members' .safetensors files (at least 2)")
    parser.add_argument("--out", required=True, help="the ensemble's weights path (.safetensors)")
    parser.add_argument("--cache-dir", default=str(DEFAULT_CACHE_DIR),
                        help="sample cache folder (the validation samples; default: heatviz train's)")
    args = parser.parse_args(argv)
    try:
        path = combine(args.weights, args.out, args.cache_dir)
    except (CheckpointError, ValueError) as e:
        print(f"ensemble: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    info = read_info(path)
    print(f"wrote {path} ({info.weights_bytes / 1e6:.1f} MB, {len(info.training.members)} members)")
    if info.validation is not None:
        print(f"validation: goal error median {info.validation.goal_error_median_m:.2f} m, "
              f"ADE {info.validation.ade_m:.2f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
