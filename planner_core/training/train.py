"""Training the learned planners: `train(model_id, TrainConfig()) -> checkpoint path`, or
`heatviz train MODEL_ID` / `python -m planner_core.training.train MODEL_ID` (see `main`).

Samples come from procedural scenes with training seeds only (planner_core.training.samples, cached on
disk); a held-out validation split of other training-seed scenes, unaugmented, gives the
validation loss per epoch and the open-loop figures stored in the checkpoint. Adam, lr 1e-4,
constant or (`--lr-schedule cosine`) decayed along a half cosine to LR_FLOOR of it.

Runs unchanged under `torchrun --nproc_per_node N -m planner_core.training.train MODEL_ID ...`: each
process trains a DistributedDataParallel replica (gloo on CPUs, NCCL on GPUs) on its shard of
each epoch's draw; rank 0 builds the sample cache (the others wait for it), shows the progress
bar, validates and writes the checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from planner_core.bev.raster import RasterConfig, channel_names
from planner_core.bev.targets import TARGET_CONFIGS, TargetConfig, TargetError, TargetLoss, loss_region_of
from planner_core.models.goal_selection import ARGMAX, GoalSelection
from planner_core.models.unet import OutputUpsampling
from planner_core.models.zoo import (
    DEFAULT_WIDTH,
    MODEL_IDS,
    ModelKind,
    Network,
    build_network,
    default_model_config,
    model_kind,
)
from planner_core.runtime.command_line import EXIT_USAGE, OneLineArgumentParser, did_you_mean
from planner_core.runtime.interrupts import (
    EXIT_INTERRUPTED,
    sigterm_raises_keyboard_interrupt,
    stop_signals_deferred,
    stop_signals_ignored,
)
from planner_core.simulation.perturb import HistoryRule
from planner_core.simulation.tracker import TrackerLimits
from planner_core.sources.synthetic.suites import TRAIN_SEEDS
from planner_core.training.batches import Batch, make_batch, with_jittered_goals
from planner_core.training.checkpoint import (
    FORMAT,
    WEIGHTS_SUFFIX,
    CheckpointInfo,
    OpenLoopFigures,
    TrainingRecord,
    code_version,
    load_checkpoint,
    save_checkpoint,
    sha256_of,
)
from planner_core.training.dagger import (
    FIRST_LOOKAHEAD_S,
    NO_DAGGER,
    DaggerConfig,
    DaggerRecord,
    DaggerRound,
    DaggerStage,
    earlier_rounds,
    record_of,
    stages_of,
)
from planner_core.training.goal_jitter import GoalJitter
from planner_core.training.losses import heatmap_l2_loss, max_margin_loss, relaxed_hourglass_loss, waypoint_l2_loss
from planner_core.training.relabel import merged, relabelled_samples, round_scenes
from planner_core.training.samples import (
    DEFAULT_CACHE_DIR,
    METHOD_AUGMENTATION,
    NO_AUGMENTATION,
    AugmentConfig,
    SampleSet,
    SampleSpec,
    build_samples,
    scene_refs,
)
from planner_core.training.sampling import HARD_CASE_SAMPLING, SamplingConfig, format_mix, mix_of, weights_of

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
LR_SCHEDULES = ("constant", "cosine")
LR_FLOOR = 0.05  # the cosine schedule ends at this share of the peak lr rather than at 0
COST_MAP_REGULARISER = 1e-3  # weight of mean(cost^2): the max-margin loss ignores the cost map's offset

# Augmentation per model (docs/design.md, the models table): M2d has all of the method's contributions, M2a-M2c
# none; the baselines M0 (as in ChauffeurNet) and M1 train with the same augmentation as M2d.
DEFAULT_AUGMENTATION: dict[str, AugmentConfig] = {
    "M0": METHOD_AUGMENTATION, "M1": METHOD_AUGMENTATION, "M2a": NO_AUGMENTATION, "M2b": NO_AUGMENTATION,
    "M2c": NO_AUGMENTATION, "M2d": METHOD_AUGMENTATION, "M3": METHOD_AUGMENTATION,
}
# Expert relabelling per model (planner_core.training.dagger): ours, M3, only; the paper's models imitate the log.
# M3's six rounds in three stages: two with uniform draws, then four with the relabelled states drawn by the
# sampling weights and pull-away samples up-weighted 3x, which took the red-light runs of two rounds away
# without leaving the ego standing after the green (README, "M3").
# Its rollouts drive under the tracker's first lookahead (1 s), as the shipped M3's did (its weights come from a
# chain of four runs under that lookahead, README "M3"); --dagger-lookahead-s 0.6 rolls out under the shared
# tracker of today, which passed fewer fresh scenes (README, "M3": the retraining under the shorter lookahead).
DEFAULT_DAGGER: dict[str, DaggerConfig] = {"M3": DaggerConfig(rounds=6, stages=(
    DaggerStage(2), DaggerStage(2, weighted=True, pull_away_weight=3.0), DaggerStage(2, weighted=True, pull_away_weight=3.0)),
    rollout_lookahead_s=FIRST_LOOKAHEAD_S)}
# The goal rule each checkpoint names for itself (CheckpointInfo.goal_selection): the paper's argmax for
# M2a-M2d; ours, M3, blurs its heatmap by 1 px first, so that the flat top of a goal kernel cut off at the
# road's edge does not put the goal on the edge's last pixel (README, "Why M2d failed": cause 9), and
# refines the chosen pixel to its sub-pixel peak, which passed more fresh scenes than the blur alone
# (README, "M3": the goal rule).
DEFAULT_GOAL_SELECTION: dict[str, GoalSelection] = {"M3": GoalSelection(blur_sigma_px=1.0, subpixel=True)}


class TrainConfigError(ValueError):
    """Training settings that cannot be run."""


class TrainInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM during train() after `steps` of `total_steps` optimiser steps; `path` is
    the checkpoint written with those weights (its sidecar says interrupted), None when nothing
    was written (stopped before the first step, or not the writing rank)."""

    def __init__(self, steps: int, total_steps: int, path: Path | None) -> None:
        super().__init__(f"interrupted after {steps} of {total_steps} steps")
        self.steps, self.total_steps, self.path = steps, total_steps, path


@dataclass(frozen=True)
class TrainConfig:
    """width: the ResNet18 width (64 = the paper's); train_scenes / val_scenes: procedural
    scenes from first_seed on (families cycling), validation after training; step_stride:
    one sample every this many steps of a scene; epochs over the training samples (each epoch
    draws len(train samples) of them, weighted by `sampling` where the augmentation's
    turn_balance says so, else each once);
    max_steps: stop after this many optimiser steps (None: run every epoch); augment: None for
    the model's default (DEFAULT_AUGMENTATION); waypoint_loss_weight: the heatmap models'
    second-stage L2 against their heatmap loss; goal_jitter: the heatmap models' second stage
    also learns goals moved around the logged one (planner_core.training.goal_jitter; None: logged goals
    only); dagger: expert relabelling rounds after the epochs (planner_core.training.dagger;
    None: the model's default, DEFAULT_DAGGER); init_from: start from these weights (a
    checkpoint of the same model) instead of a fresh network, e.g. with epochs 0 to run only the
    DAgger rounds on a trained model; target: the heatmap target to train on (None: the model's
    TARGET_CONFIGS entry; the sidecar records one that differs); output_upsampling: the heatmap
    models' decoder head (planner_core.models.unet; the sidecar's architecture records it);
    goal_selection: the goal rule the checkpoint names for itself (None: the model's default,
    DEFAULT_GOAL_SELECTION; callers may still name another); out: the weights path (default
    planner_core/weights/<model>.safetensors); cache_dir: None renders samples into memory.

    The defaults are the shipped recipe, sized for 45 minutes on a 2-core CPU: 500 scenes x 31
    samples (15.5k, a ~8.5 GB cache), 10 epochs of batch 32 (~4.8k steps; ~86-128 samples/s at
    width 16, rendering ~2.5-4 scenes/s). The paper-size model is `--width 64` with more
    scenes (e.g. --train-scenes 5000) under torchrun on GPUs."""

    width: int = DEFAULT_WIDTH
    train_scenes: int = 500
    val_scenes: int = 30
    first_seed: int = TRAIN_SEEDS.start
    step_stride: int = 5
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-4
    lr_schedule: str = "constant"
    max_steps: int | None = None
    seed: int = 0
    augment: AugmentConfig | None = None
    sampling: SamplingConfig = HARD_CASE_SAMPLING
    waypoint_loss_weight: float = 0.1
    goal_jitter: GoalJitter | None = GoalJitter()
    raster: RasterConfig = field(default_factory=RasterConfig)
    dagger: DaggerConfig | None = None
    init_from: str | None = None
    target: TargetConfig | None = None
    output_upsampling: OutputUpsampling = OutputUpsampling.PIXEL_SHUFFLE
    goal_selection: GoalSelection | None = None
    out: str | None = None
    cache_dir: str | None = str(DEFAULT_CACHE_DIR)
    workers: int = 2
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("width", "train_scenes", "val_scenes", "step_stride", "epochs", "batch_size", "workers"):
            value = getattr(self, name)
            low = 0 if name in ("val_scenes", "workers", "epochs") else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise TrainConfigError(f"{name} must be an integer >= {low}, got {value!r}")
        last = self.first_seed + self.train_scenes + self.val_scenes - 1
        if self.first_seed not in TRAIN_SEEDS or last not in TRAIN_SEEDS:
            raise TrainConfigError(f"scene seeds {self.first_seed}-{last} leave the training seeds "
                                   f"{TRAIN_SEEDS.start}-{TRAIN_SEEDS.stop - 1}")
        if self.max_steps is not None and (not isinstance(self.max_steps, int) or self.max_steps < 1):
            raise TrainConfigError(f"max_steps must be a positive integer or None, got {self.max_steps!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise TrainConfigError(f"lr must be a positive number, got {self.lr!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise TrainConfigError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if not (math.isfinite(self.waypoint_loss_weight) and self.waypoint_loss_weight >= 0):
            raise TrainConfigError(f"waypoint_loss_weight must be >= 0, got {self.waypoint_loss_weight!r}")
        if self.augment is not None and not isinstance(self.augment, AugmentConfig):
            raise TrainConfigError(f"augment must be an AugmentConfig or None, got {self.augment!r}")
        if not isinstance(self.output_upsampling, OutputUpsampling):
            raise TrainConfigError(f"output_upsampling must be one of {[u.value for u in OutputUpsampling]}, "
                                   f"got {self.output_upsampling!r}")
        if not isinstance(self.sampling, SamplingConfig):
            raise TrainConfigError(f"sampling must be a SamplingConfig, got {self.sampling!r}")
        if self.goal_selection is not None and not isinstance(self.goal_selection, GoalSelection):
            raise TrainConfigError(f"goal_selection must be a GoalSelection or None, got {self.goal_selection!r}")
        if self.goal_jitter is not None and not isinstance(self.goal_jitter, GoalJitter):
            raise TrainConfigError(f"goal_jitter must be a GoalJitter or None, got {self.goal_jitter!r}")
        if self.dagger is not None and not isinstance(self.dagger, DaggerConfig):
            raise TrainConfigError(f"dagger must be a DaggerConfig or None, got {self.dagger!r}")
        if self.out is not None and Path(self.out).suffix != WEIGHTS_SUFFIX:
            # checked here, not only when the weights are written after the whole run
            raise TrainConfigError(f"--out {self.out}: the weights file must end in {WEIGHTS_SUFFIX} "
                                   f"(its sidecar .json is written beside it), e.g. {Path(self.out).stem}{WEIGHTS_SUFFIX}")
        if self.epochs == 0 and self.init_from is None:
            raise TrainConfigError("epochs 0 trains nothing from scratch: give init_from (--init-from WEIGHTS) "
                                   "to run only the DAgger rounds on a trained model, or epochs >= 1")

    def augmentation(self, model_id: str) -> AugmentConfig:
        return DEFAULT_AUGMENTATION[model_id] if self.augment is None else self.augment

    def sampling_of(self, model_id: str) -> SamplingConfig | None:
        """The draw weights `model_id` trains with; None: every sample once an epoch."""
        return self.sampling if self.augmentation(model_id).turn_balance else None

    def dagger_of(self, model_id: str) -> DaggerConfig:
        return DEFAULT_DAGGER.get(model_id, NO_DAGGER) if self.dagger is None else self.dagger

    def goal_selection_of(self, model_id: str) -> GoalSelection:
        """The goal rule `model_id`'s checkpoint names for itself."""
        return DEFAULT_GOAL_SELECTION.get(model_id, ARGMAX) if self.goal_selection is None else self.goal_selection

    def goal_jitter_of(self, model_id: str) -> GoalJitter | None:
        """The goal jitter `model_id` trains its second stage with (heatmap models only)."""
        return self.goal_jitter if model_kind(model_id) is ModelKind.HEATMAP else None

    def weights_path(self, model_id: str) -> Path:
        return Path(self.out) if self.out is not None else WEIGHTS_DIR / f"{model_id}.safetensors"


# --- losses ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Objective:
    """How one model id is trained: its kind, heatmap target and loss region, and weights."""

    model_id: str
    kind: ModelKind
    target: TargetConfig | None
    region: torch.Tensor | None  # (H, W) bool, the heatmap loss region
    waypoint_weight: float

    @classmethod
    def of(cls, model_id: str, raster: RasterConfig, waypoint_weight: float,
           target: TargetConfig | None = None) -> Objective:
        """`target` replaces the model's TARGET_CONFIGS entry (a heatmap model trained with
        other target options, e.g. M3 without one of its additions)."""
        kind = model_kind(model_id)
        if target is None and kind is ModelKind.HEATMAP:
            target = TARGET_CONFIGS[model_id]
        region = None if target is None else torch.from_numpy(loss_region_of(target, raster.bev)[1])
        return cls(model_id, kind, target, region, waypoint_weight)

    def loss(self, network: nn.Module, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        """The training loss of one batch through `network` (the model or its DDP wrapper) and
        its parts as floats."""
        if self.kind is ModelKind.REGRESSION:
            loss = waypoint_l2_loss(network(batch.raster, batch.speed), batch.waypoints)
            return loss, {"waypoints": float(loss.detach())}
        if self.kind is ModelKind.COST_MAP:
            costs, log_cost, margins, cost_map = network(batch.raster, batch.speed, batch.rotation, batch.waypoints)
            hinge = max_margin_loss(costs, margins, expert_cost=log_cost)
            loss = hinge + COST_MAP_REGULARISER * cost_map.pow(2).mean()
            return loss, {"max_margin": float(hinge.detach())}
        heatmap, waypoints = network(batch.raster, batch.goal_m, batch.speed)
        region = self.region.to(heatmap.device).expand_as(heatmap)
        if self.target.loss is TargetLoss.RELAXED_HOURGLASS:
            heat = relaxed_hourglass_loss(heatmap, batch.heatmap, region, self.target.relaxed_weight)
        else:
            heat = heatmap_l2_loss(heatmap, batch.heatmap, region)
        wp = waypoint_l2_loss(waypoints, batch.waypoints)
        return heat + self.waypoint_weight * wp, {"heatmap": float(heat.detach()), "waypoints": float(wp.detach())}


def epoch_indices(samples: SampleSet, weights: np.ndarray | None, seed: int, epoch: int, rank: int,
                  world: int) -> np.ndarray:
    """This rank's sample indices for one epoch: len(samples) draws, with replacement and
    probability proportional to `weights` (N,) (planner_core.training.sampling.draw_weights), or a
    permutation when None; split evenly over the ranks (every rank gets the same count, so the
    ranks step together)."""
    rng = np.random.default_rng([seed, epoch])
    n = len(samples)
    if weights is not None:
        order = rng.choice(n, size=n, replace=True, p=weights / weights.sum())
    else:
        order = rng.permutation(n)
    per_rank = n // world
    return order[rank * per_rank:(rank + 1) * per_rank]


# --- the loop ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _init_distributed() -> tuple[_Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist(), torch.device("cuda" if torch.cuda.is_available() else "cpu")
    local_rank = int(os.environ.get("LOCAL_RANK", os.environ.get("RANK", "0")))
    if torch.cuda.is_available():
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
        backend = "nccl"
    else:
        device = torch.device("cpu")
        backend = "gloo"
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", world))
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // local_world))
    if not dist.is_initialized():
        dist.init_process_group(backend)
    return _Dist(dist.get_rank(), dist.get_world_size(), local_rank), device


def _barrier(d: _Dist) -> None:
    if d.world > 1:
        dist.barrier()


def train(model_id: str, config: TrainConfig = TrainConfig()) -> Path:
    """Train `model_id` (one of MODEL_IDS) and write its checkpoint; returns the weights path."""
    from planner_core.runtime.progress import progress_bar
    from planner_core.training.openloop import openloop_figures

    if model_id not in MODEL_IDS:
        hint = did_you_mean(model_id, MODEL_IDS) if isinstance(model_id, str) else ""
        raise TrainConfigError(f"unknown model {model_id!r}; valid models: {', '.join(MODEL_IDS)}"
                               + (f"; {hint}" if hint else ""))
    if not isinstance(config, TrainConfig):
        raise TrainConfigError(f"config must be a TrainConfig, got {type(config).__name__}")
    if config.output_upsampling is not OutputUpsampling.PIXEL_SHUFFLE and model_kind(model_id) is not ModelKind.HEATMAP:
        raise TrainConfigError(f"--output-upsampling {config.output_upsampling.value} is for the heatmap models "
                               f"(M2a-M2d, M3); {model_id} has no heatmap")
    if not config.goal_selection_of(model_id).is_argmax and model_kind(model_id) is not ModelKind.HEATMAP:
        raise TrainConfigError(f"--goal-blur is for the heatmap models (M2a-M2d, M3); {model_id} has no heatmap")
    initial, initial_info = load_checkpoint(config.init_from, model_id) if config.init_from is not None else (None, None)
    earlier = earlier_rounds(None if initial_info is None else initial_info.training.dagger,
                             config.dagger_of(model_id), f"--init-from {config.init_from}")
    d, device = _init_distributed()
    augment = config.augmentation(model_id)
    if config.target is not None and model_kind(model_id) is not ModelKind.HEATMAP:
        raise TrainConfigError(f"{model_id} has no heatmap target: target options apply to M2a-M2d and M3")
    objective = Objective.of(model_id, config.raster, config.waypoint_loss_weight, config.target)
    refs = scene_refs(config.first_seed, config.train_scenes + config.val_scenes)
    train_refs, val_refs = refs[:config.train_scenes], refs[config.train_scenes:]
    spec = SampleSpec(raster=config.raster, target=objective.target, augment=augment,
                      step_stride=config.step_stride, seed=config.seed)
    val_spec = dataclasses.replace(spec, augment=NO_AUGMENTATION)
    show = config.progress and d.is_main

    def samples_of(r, s):
        return build_samples(r, s, config.cache_dir, workers=config.workers, progress=show)

    if config.cache_dir is not None and d.world > 1:  # rank 0 renders the cache, the others then read it
        if d.is_main:
            samples_of(train_refs, spec)
            if val_refs:
                samples_of(val_refs, val_spec)
        _barrier(d)
    train_set = samples_of(train_refs, spec)
    val_set = samples_of(val_refs, val_spec) if val_refs else None
    sampling = config.sampling_of(model_id)
    weights = weights_of(train_set, sampling)
    mix = mix_of(train_set, weights)
    goal_jitter = config.goal_jitter_of(model_id)
    if d.is_main:
        print(format_mix(mix, f"{model_id} training mix"), flush=True)
        if goal_jitter is not None:
            print(f"{model_id} second stage: {goal_jitter.prob:.0%} of the goals moved by up to "
                  f"{goal_jitter.max_offset_m:g} m on each axis, paths re-timed to reach them", flush=True)

    torch.manual_seed(config.seed)
    network = build_network(default_model_config(model_id, len(channel_names(config.raster)), config.raster.bev,
                                                 config.width, config.output_upsampling))
    if initial is not None:
        if initial_info.architecture != network.config or initial_info.raster_config != config.raster:
            raise TrainConfigError(f"--init-from {config.init_from}: its architecture or raster is not the one "
                                   f"this run trains ({model_id}, width {config.width}); train from scratch instead")
        network.load_state_dict(initial.state_dict())
    network = network.to(device, memory_format=torch.channels_last)
    dagger = config.dagger_of(model_id)
    if dagger.rounds and d.world > 1:
        raise TrainConfigError("DAgger rounds run in one process; train with --dagger-rounds 0 under torchrun, "
                               "then run the rounds with --init-from WEIGHTS --epochs 0")
    model: nn.Module = network
    if d.world > 1:
        model = nn.parallel.DistributedDataParallel(network, device_ids=[device] if device.type == "cuda" else None)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)

    per_rank = len(train_set) // d.world
    steps_per_epoch = max(1, per_rank // config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)
    epochs = math.ceil(total_steps / steps_per_epoch)
    bar = progress_bar(total=total_steps, desc=f"training {model_id}", unit="step", disable=not show or not total_steps)
    step, epoch, start = 0, 0, time.perf_counter()
    stopped = False  # Ctrl-C or SIGTERM: keep the weights of the last finished step
    relabelling = _Relabelling(dagger, earlier)
    base_steps = 0  # the epochs' optimiser steps, before any DAgger round
    try:
        for epoch in range(epochs):
            model.train()
            order = epoch_indices(train_set, None if sampling is None else weights, config.seed, epoch, d.rank,
                                  d.world)
            for k in range(steps_per_epoch):
                if step >= total_steps:
                    break
                with stop_signals_deferred():  # a checkpoint of `step` steps holds exactly those
                    batch = make_batch(train_set, order[k * config.batch_size:(k + 1) * config.batch_size], device)
                    if goal_jitter is not None:
                        batch = with_jittered_goals(batch, goal_jitter, np.random.default_rng([config.seed, d.rank, step]))
                    loss, parts = objective.loss(model, batch)
                    for group in optimiser.param_groups:
                        group["lr"] = learning_rate(config.lr, config.lr_schedule, step, total_steps)
                    optimiser.zero_grad(set_to_none=True)
                    loss.backward()
                    optimiser.step()
                    step += 1
                bar.update()
                bar.set_postfix(epoch=epoch, loss=f"{float(loss.detach()):.4g}",
                                **{k: f"{v:.3g}" for k, v in parts.items()})
            if d.is_main and val_set is not None and show:
                bar.write(f"epoch {epoch}: validation loss {validation_loss(network, objective, val_set, device):.4g}")
        bar.close()
        base_steps = step
        if dagger.rounds:
            step = relabelling.run(model_id, network, objective, config, train_refs, spec, train_set, goal_jitter,
                                   step, val_set, device, show)
    except KeyboardInterrupt:
        stopped = True
        if relabelling.step == 0:  # stopped during the epochs
            base_steps = step
        step = max(step, relabelling.step)
    bar.close()
    wall = time.perf_counter() - start
    path = config.weights_path(model_id)
    if d.is_main:
        figures = None
        if not stopped and val_set is not None:
            try:
                figures = openloop_figures(network, val_set, device=device)
            except KeyboardInterrupt:
                stopped = True
        if stopped and step == 0:
            raise TrainInterrupted(0, total_steps, None)
        if stopped:  # beside the finished checkpoint (e.g. the shipped one), never over it
            path = interrupted_path(path)
        info = CheckpointInfo(
            format=FORMAT, model_id=model_id, model_kind=objective.kind, architecture=network.config,
            raster_channels=channel_names(config.raster), raster_config=config.raster,
            training=TrainingRecord(
                train_seeds=tuple(r.seed for r in train_refs), val_seeds=tuple(r.seed for r in val_refs),
                num_train_samples=len(train_set), num_val_samples=0 if val_set is None else len(val_set),
                step_stride=config.step_stride, steps=step, epochs=epoch + 1 if base_steps else 0,
                batch_size=config.batch_size, lr=config.lr, lr_schedule=config.lr_schedule, world_size=d.world,
                wall_time_s=round(wall, 2),
                samples_per_s=round(step * config.batch_size * d.world / max(wall, 1e-9), 2), augmentation=augment,
                interrupted=stopped, sampling=sampling, mix=mix, goal_jitter=goal_jitter,
                dagger=relabelling.record() if dagger.rounds else None,
                init_from=None if config.init_from is None else sha256_of(Path(config.init_from)),
                target=config.target, seed=config.seed,
            ),
            validation=figures, code_version=code_version(), weights_sha256="", weights_bytes=0,
            goal_selection=config.goal_selection_of(model_id),
        )
        with stop_signals_ignored():  # a second Ctrl-C must not leave half a checkpoint
            save_checkpoint(path, network.cpu(), info)
    if stopped:  # the other ranks were interrupted too: no barrier to wait at
        raise TrainInterrupted(step, total_steps, path if d.is_main else None)
    _barrier(d)
    return path


class _Relabelling:
    """The DAgger rounds of one run (planner_core.training.dagger): what they have done so far is
    kept here, so an interrupted run still records its finished rounds."""

    def __init__(self, config: DaggerConfig, earlier: tuple[DaggerRound, ...] = ()) -> None:
        self.config = config
        self.earlier = earlier  # the starting checkpoint's rounds, which these continue
        self.rounds: list[DaggerRound] = []
        self.step = 0

    def record(self) -> DaggerRecord:
        return record_of(self.config, self.earlier + tuple(self.rounds))

    def run(self, model_id: str, network: Network, objective: Objective, config: TrainConfig, train_refs,
            spec: SampleSpec, train_set: SampleSet, goal_jitter: GoalJitter | None, step: int,
            val_set: SampleSet | None, device: torch.device, show: bool) -> int:
        """Every stage, every round of it: roll out, relabel, fine-tune; returns the optimiser step
        count after them. A stage starts a fresh optimiser at config.lr and a pool of its own
        rounds' states, as a run of `--init-from W --epochs 0` for that stage alone would."""
        self.step = step
        r = len(self.earlier)
        first_stage = len(stages_of(self.earlier))
        for j, stage in enumerate(self.config.plan()):
            sampling = config.sampling_of(model_id)
            if sampling is not None and stage.pull_away_weight is not None:
                sampling = dataclasses.replace(sampling, pull_away_weight=stage.pull_away_weight)
            if show:
                print(f"DAgger stage {first_stage + j + 1}: rounds {r + 1}-{r + stage.rounds}, "
                      f"{stage.describe()}", flush=True)
            optimiser = torch.optim.Adam(network.parameters(), lr=config.lr)
            self._stage(model_id, network, optimiser, objective, config, train_refs, spec, train_set, sampling,
                        goal_jitter, stage, first_stage + j, range(r, r + stage.rounds), val_set, device, show)
            r += stage.rounds
        return self.step

    def _stage(self, model_id: str, network: Network, optimiser: torch.optim.Optimizer, objective: Objective,
               config: TrainConfig, train_refs, spec: SampleSpec, train_set: SampleSet,
               sampling: SamplingConfig | None, goal_jitter: GoalJitter | None, stage: DaggerStage,
               stage_index: int, round_indices: range, val_set: SampleSet | None, device: torch.device,
               show: bool) -> None:
        from planner_core.models.learned import LearnedPlanner
        from planner_core.runtime.progress import progress_bar
        from planner_core.training.samples import _sample_set

        dagger, channels = self.config, channel_names(config.raster)
        relabelled: dict[str, np.ndarray] = {}
        extra_per_batch = max(1, round(config.batch_size * dagger.batch_share))
        weights = None if sampling is None else weights_of(train_set, sampling)
        p = None if weights is None else weights / weights.sum()
        recorded = dict(stage=stage_index, pull_away_weight=None if sampling is None else sampling.pull_away_weight)
        for r in round_indices:
            began = time.perf_counter()
            with torch.no_grad():
                planner = LearnedPlanner(network, model_id, channels)
                arrays, done = relabelled_samples(planner, round_scenes(train_refs, dagger, r), spec, dagger, r, show)
            network.train()
            relabelled = merged(relabelled, arrays)
            if not relabelled:
                self.rounds.append(dataclasses.replace(done, **recorded))
                continue
            extra = _sample_set(spec, tuple(train_refs), relabelled)
            base_n = config.batch_size - extra_per_batch
            if show:
                print(f"DAgger round {r + 1}: {done.states} states labelled by the expert ({len(extra)} in all), "
                      f"{done.perturbed_starts} of {len(done.scene_seeds)} runs from a perturbed start, "
                      f"{done.expert_refusals} states the expert could not plan from; median goal gap to the "
                      f"expert {done.goal_disagreement_median_m:.2f} m", flush=True)
            bar = progress_bar(total=dagger.steps_per_round, desc=f"DAgger round {r + 1}: fine-tuning", unit="step",
                               disable=not show)
            extra_p = None
            if stage.weighted and sampling is not None:
                extra_weights = weights_of(extra, sampling)
                extra_p = extra_weights / extra_weights.sum()
            for k in range(dagger.steps_per_round):
                rng = np.random.default_rng([config.seed, 1 + r, k])
                with stop_signals_deferred():
                    parts = [make_batch(extra, rng.choice(len(extra), extra_per_batch, p=extra_p), device)]
                    if base_n:
                        parts.append(make_batch(train_set, rng.choice(len(train_set), base_n, p=p), device))
                    batch = concat_batches(parts)
                    if goal_jitter is not None:
                        batch = with_jittered_goals(batch, goal_jitter, rng)
                    loss, losses = objective.loss(network, batch)
                    optimiser.zero_grad(set_to_none=True)
                    loss.backward()
                    optimiser.step()
                    self.step += 1
                bar.update()
                bar.set_postfix(loss=f"{float(loss.detach()):.4g}", **{n: f"{v:.3g}" for n, v in losses.items()})
            bar.close()
            self.rounds.append(dataclasses.replace(done, steps=dagger.steps_per_round, weighted=extra_p is not None,
                                                   wall_time_s=round(time.perf_counter() - began, 2), **recorded))
            if val_set is not None and show:
                print(f"DAgger round {r + 1}: validation loss {validation_loss(network, objective, val_set, device):.4g}",
                      flush=True)


def train_members(model_id: str, config: TrainConfig, members: int) -> Path:
    """Train `members` networks of `model_id` by `config` with seeds config.seed, config.seed + 1,
    ... (each one's checkpoint kept under the cache folder and reused when it is there), and
    write their ensemble where `config` says; returns its path."""
    from planner_core.training.ensemble import combine, finished_member, recipe_key

    if model_kind(model_id) is not ModelKind.HEATMAP:
        raise TrainConfigError(f"--members: {model_id} has no heatmap; ensembles are of M2a-M2d and M3")
    if not isinstance(members, int) or members < 2:
        raise TrainConfigError(f"--members must be at least 2 (1 is the single network), got {members!r}")
    with tempfile.TemporaryDirectory(prefix="heatviz-members-") as scratch:
        folder = Path(config.cache_dir).expanduser() / "members" if config.cache_dir else Path(scratch)
        folder.mkdir(parents=True, exist_ok=True)
        paths = []
        for i in range(members):
            seed = config.seed + i
            path = folder / f"{model_id}-{recipe_key(config)}-seed{seed}.safetensors"
            if finished_member(path, seed):
                print(f"{model_id} member {i + 1}/{members} (seed {seed}): {path}, trained before", flush=True)
            else:
                print(f"{model_id} member {i + 1}/{members} (seed {seed}) -> {path}", flush=True)
                train(model_id, dataclasses.replace(config, seed=seed, out=str(path)))
            paths.append(path)
        return combine(paths, config.weights_path(model_id), config.cache_dir, config.progress)


def concat_batches(parts: list[Batch]) -> Batch:
    """Batches joined along the sample axis (the raster kept channels-last)."""
    if len(parts) == 1:
        return parts[0]
    joined = {f.name: None if getattr(parts[0], f.name) is None else torch.cat([getattr(b, f.name) for b in parts])
              for f in dataclasses.fields(Batch)}
    joined["raster"] = joined["raster"].contiguous(memory_format=torch.channels_last)
    return Batch(**joined)


def learning_rate(lr: float, schedule: str, step: int, total_steps: int) -> float:
    """The lr of optimiser step `step` (0-based) of `total_steps`: `lr` throughout, or a half
    cosine from `lr` at step 0 to LR_FLOOR * lr at the last step."""
    if schedule == "constant" or total_steps <= 1:
        return lr
    progress = min(step / (total_steps - 1), 1.0)
    return lr * (LR_FLOOR + (1.0 - LR_FLOOR) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def interrupted_path(path: Path) -> Path:
    """Where an interrupted run writes its weights: M2d.safetensors -> M2d.interrupted.safetensors."""
    return path.with_name(f"{path.stem}.interrupted{path.suffix}")


@torch.no_grad()
def validation_loss(network: Network, objective: Objective, samples: SampleSet, device: torch.device,
                    batch_size: int = 64) -> float:
    """The training loss over a sample set, in eval mode (the network is put back in train mode)."""
    network.eval()
    total, count = 0.0, 0
    for start in range(0, len(samples), batch_size):
        idx = np.arange(start, min(start + batch_size, len(samples)))
        loss, _ = objective.loss(network, make_batch(samples, idx, device))
        total += float(loss) * len(idx)
        count += len(idx)
    network.train()
    return total / max(count, 1)


# --- command line -----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    defaults = TrainConfig()
    p = OneLineArgumentParser(prog="heatviz train", description="Train a learned planner and write its checkpoint.")
    p.add_argument("model_id", choices=MODEL_IDS, help="the model to train")
    p.add_argument("--width", type=int, default=defaults.width, help="ResNet18 width (64 = the paper's)")
    p.add_argument("--train-scenes", type=int, default=defaults.train_scenes, help="procedural training scenes")
    p.add_argument("--val-scenes", type=int, default=defaults.val_scenes, help="held-out validation scenes")
    p.add_argument("--first-seed", type=int, default=defaults.first_seed, help="seed of the first scene (>= 1000)")
    p.add_argument("--step-stride", type=int, default=defaults.step_stride, help="one sample every N scene steps")
    p.add_argument("--epochs", type=int, default=defaults.epochs)
    p.add_argument("--batch-size", type=int, default=defaults.batch_size, help="per process")
    p.add_argument("--lr", type=float, default=defaults.lr, help="Adam's (peak) learning rate")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, default=defaults.lr_schedule,
                   help=f"constant (default), or a half cosine down to {LR_FLOOR:g} of --lr at the last step")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many optimiser steps")
    p.add_argument("--seed", type=int, default=defaults.seed)
    sampling = defaults.sampling
    p.add_argument("--turn-cap", type=float, default=sampling.turn_cap,
                   help="a turning sample weighs at most this many straight ones (M0, M1, M2d)")
    p.add_argument("--interaction-weight", type=float, default=sampling.interaction_weight,
                   help="weight factor of interaction frames (a slow agent within 30 m in the ego's path)")
    p.add_argument("--overtake-weight", type=float, default=sampling.overtake_weight,
                   help="weight factor of overtake frames (the ego gets past slower traffic within 2 s)")
    p.add_argument("--red-light-weight", type=float, default=sampling.red_light_weight,
                   help="weight factor of red-light frames (a red or yellow light's stop line within 30 m "
                        "in the ego's path)")
    p.add_argument("--pull-away-weight", type=float, default=sampling.pull_away_weight,
                   help="weight factor of pull-away samples (an ego below 3 m/s whose label accelerates it, "
                        "as at a green light; default 1: not up-weighted)")
    jitter = defaults.goal_jitter
    p.add_argument("--goal-jitter", type=float, default=jitter.prob, metavar="SHARE",
                   help="share of the heatmap models' training goals moved off the log, paths re-timed (0: none)")
    p.add_argument("--goal-jitter-m", type=float, default=jitter.max_offset_m, metavar="METRES",
                   help="how far a jittered goal moves, at most, on each axis")
    p.add_argument("--perturb", type=float, default=None, metavar="SHARE",
                   help="share of samples whose ego pose is shifted and turned, the future re-fitted back to the "
                        "log (default: the model's recipe, 0.1 for M0, M1, M2d and 0 for M2a-M2c)")
    p.add_argument("--perturb-lateral-m", type=float, default=None, metavar="METRES",
                   help="largest sideways shift of a perturbed pose")
    p.add_argument("--perturb-heading", type=float, default=None, metavar="RAD",
                   help="largest heading change of a perturbed pose")
    p.add_argument("--perturb-history", choices=[r.value for r in HistoryRule], default=None,
                   help="a perturbed pose's past: fade (it has just drifted off its log) or rigid (it has been "
                        "driving there, as an out-of-distribution start)")
    p.add_argument("--speedup", type=float, default=None, metavar="SHARE",
                   help="share of samples whose ego comes in faster than its log, the label still the logged goal "
                        "(planner_core.training.speedup; default 0)")
    p.add_argument("--speedup-max", type=float, default=None, metavar="FACTOR",
                   help="largest speed factor of a sped-up sample (default 1.5)")
    p.add_argument("--slowdown", type=float, default=None, metavar="SHARE",
                   help="share of samples whose ego comes in slower than its log, the label still the logged goal "
                        "(a share beside --speedup's; default 0)")
    p.add_argument("--slowdown-min", type=float, default=None, metavar="FACTOR",
                   help="smallest speed factor of a slowed-down sample (default 0.6)")
    p.add_argument("--history-dropout", type=float, default=None, metavar="SHARE",
                   help="share of samples whose raster shows none of the ego's past, so that the goal is read off "
                        "the scene (past-motion dropout; default 0)")
    p.add_argument("--roll-in", type=float, default=None, metavar="SHARE",
                   help="share of standing egos drawn rolling in at 0.5-3 m/s and braking onto their logged pose "
                        "(planner_core.training.speedup.roll_in; default 0)")
    p.add_argument("--junction-lights", action=argparse.BooleanOptionalAction, default=None,
                   help="raster: a light colours only its junction lanes, so the colour begins at the stop line "
                        "(RasterConfig.junction_lights; default off)")
    p.add_argument("--speed-limit", action=argparse.BooleanOptionalAction, default=None,
                   help="raster: one more channel, the drivable area at the scene's speed limit (empty where the "
                        "map has none, as the real logs'; RasterConfig.speed_limit; default off)")
    p.add_argument("--ego-speed", action=argparse.BooleanOptionalAction, default=None,
                   help="raster: one more channel, the ego's current speed on every pixel, so that the heatmap "
                        "knows it without the past channels (RasterConfig.ego_speed; default off)")
    p.add_argument("--speed-limit-dropout", type=float, default=None, metavar="SHARE",
                   help="with --speed-limit: share of samples (logged and relabelled) whose speed limit channel is "
                        "empty, as on a map without limits (default 0)")
    p.add_argument("--dagger-rounds", type=int, default=None, metavar="N",
                   help="expert relabelling rounds after the epochs: roll the model out on training scenes, label "
                        "the states it visits with the expert's plan, fine-tune; N gives one stage of N rounds "
                        "(default: M3 six, in three stages: 2 uniform, then 2 and 2 with --dagger-weighted and "
                        "pull-away weight 3; 0 otherwise)")
    p.add_argument("--dagger-scenes", type=int, default=NO_DAGGER.scenes_per_round, metavar="N",
                   help="training scenes rolled out per round")
    p.add_argument("--dagger-steps", type=int, default=NO_DAGGER.steps_per_round, metavar="N",
                   help="fine-tuning steps per round")
    p.add_argument("--dagger-lookahead-s", type=float, default=None, metavar="S",
                   help="the tracker's pure-pursuit lookahead in the rollouts, seconds of the current speed (default: "
                        f"M3 {FIRST_LOOKAHEAD_S:g}, the lookahead its shipped weights were made under; the shared "
                        f"tracker's is {TrackerLimits().lookahead_s:g})")
    p.add_argument("--dagger-weighted", action="store_true",
                   help="one stage of rounds whose relabelled states are drawn by the run's sampling weights (hard "
                        "cases, turn cap) as the logged samples are (default: uniformly)")
    p.add_argument("--output-upsampling", choices=[u.value for u in OutputUpsampling],
                   default=defaults.output_upsampling.value,
                   help="heatmap models: the decoder's last doubling (pixel_shuffle, the shipped models'; bilinear: "
                        "upsample, then one conv, no 2x2 pattern on the heatmap)")
    p.add_argument("--init-from", default=None, metavar="WEIGHTS",
                   help="start from this checkpoint of the same model (with --epochs 0: only the DAgger rounds; "
                        "rounds on a checkpoint that had its own continue them, on the next scenes)")
    p.add_argument("--stop-at-red", action=argparse.BooleanOptionalAction, default=None,
                   help="heatmap target: 0 beyond a red light's stop line the log stops at (default: on for M3 only)")
    p.add_argument("--swept-negatives", action=argparse.BooleanOptionalAction, default=None,
                   help="heatmap target: negatives along the way to each goal, not only at it (default: on for M3 "
                        "only)")
    p.add_argument("--ego-length-negatives", action=argparse.BooleanOptionalAction, default=None,
                   help="heatmap target: grow each agent's negative box by the ego's half length along the ego's "
                        "heading at the goal, so a goal that puts the ego's body into a car is 0 (M2c, M2d; with M3's "
                        "swept negatives the ego's front along the way counts too; default off)")
    p.add_argument("--goal-blur", type=float, default=None, metavar="PX",
                   help="heatmap models: the goal rule the checkpoint names for itself, a blur of this sigma before "
                        "the argmax (0: the paper's argmax; default: M3 1 px and the sub-pixel peak, the others 0; "
                        "given, the blur alone); eval, replay and inspect use it unless given --goal-* flags")
    p.add_argument("--members", type=int, default=1, metavar="N",
                   help="heatmap models: train N networks by this recipe (seeds --seed, --seed + 1, ...) and write "
                        "their ensemble, which chooses its goal from the mean heatmap (default 1: one network)")
    p.add_argument("--out", default=None, help="weights path (default planner_core/weights/<MODEL_ID>.safetensors)")
    p.add_argument("--cache-dir", default=defaults.cache_dir, help="sample cache folder")
    p.add_argument("--no-cache", action="store_true", help="render samples into memory, write no cache")
    p.add_argument("--workers", type=int, default=defaults.workers, help="processes rendering the samples")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


GOAL_WARNING_M = 3.0  # a heatmap that has learned its goal peak puts it within about 1 m (M2d 0.85)


def goal_warning(figures: OpenLoopFigures) -> str | None:
    """A one-line warning where the held-out goal error says the network found no goal: a
    training draw can converge on the road and the negatives and never learn the peak."""
    if figures.goal_error_median_m <= GOAL_WARNING_M:
        return None
    return (f"the held-out goal error is {figures.goal_error_median_m:.1f} m (above {GOAL_WARNING_M:.0f} m): this "
            f"network has not learned where the goal is; check it with `heatviz inspect` before use, or train "
            f"again with another --seed")


def augmentation_from_args(args: argparse.Namespace) -> AugmentConfig | None:
    """The model's recipe with the perturbation flags (pose and speed) that were given; None when none was."""
    given = {"perturb_prob": args.perturb, "perturb_lateral_m": args.perturb_lateral_m,
             "perturb_heading_rad": args.perturb_heading,
             "perturb_history": None if args.perturb_history is None else HistoryRule(args.perturb_history),
             "speedup_prob": args.speedup, "speedup_max": args.speedup_max,
             "slowdown_prob": args.slowdown, "slowdown_min": args.slowdown_min, "roll_in_prob": args.roll_in,
             "history_dropout_prob": args.history_dropout, "speed_limit_dropout_prob": args.speed_limit_dropout}
    given = {k: v for k, v in given.items() if v is not None}
    return dataclasses.replace(DEFAULT_AUGMENTATION[args.model_id], **given) if given else None


def dagger_from_args(args: argparse.Namespace) -> DaggerConfig | None:
    """The model's DAgger default with the flags given; None when none was. --dagger-rounds or
    --dagger-weighted make the rounds one stage (of the default's count unless given)."""
    base = DEFAULT_DAGGER.get(args.model_id, NO_DAGGER)
    given = {"rounds": args.dagger_rounds}
    if args.dagger_scenes != NO_DAGGER.scenes_per_round:
        given["scenes_per_round"] = args.dagger_scenes
    if args.dagger_steps != NO_DAGGER.steps_per_round:
        given["steps_per_round"] = args.dagger_steps
    if args.dagger_weighted:
        given["weighted"] = True
    given["rollout_lookahead_s"] = args.dagger_lookahead_s
    given = {k: v for k, v in given.items() if v is not None}
    if "rounds" in given or "weighted" in given:
        given["stages"] = ()
    return dataclasses.replace(base, **given) if given else None


def target_from_args(args: argparse.Namespace) -> TargetConfig | None:
    """The model's target with the target flags given; None when none was (or it is the same)."""
    given = {k: v for k, v in (("stop_at_red", args.stop_at_red), ("swept_negatives", args.swept_negatives),
                               ("ego_length_negatives", args.ego_length_negatives)) if v is not None}
    if not given:
        return None
    if model_kind(args.model_id) is not ModelKind.HEATMAP:
        raise TrainConfigError(f"{args.model_id} has no heatmap target: --stop-at-red, --swept-negatives and "
                               "--ego-length-negatives apply to M2a-M2d and M3")
    base = TARGET_CONFIGS[args.model_id]
    try:
        changed = dataclasses.replace(base, **given)
    except TargetError as e:
        raise TrainConfigError(f"{args.model_id}'s target: {e}") from None
    return None if changed == base else changed


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The shipped recipe (TrainConfig's defaults) with the flags given."""
    if args.speed_limit_dropout is not None and not args.speed_limit:
        raise TrainConfigError("--speed-limit-dropout blanks the speed limit channel: give --speed-limit too")
    raster_flags = {k: v for k, v in (("junction_lights", args.junction_lights), ("speed_limit", args.speed_limit),
                                      ("ego_speed", args.ego_speed)) if v is not None}
    raster = RasterConfig(**raster_flags)
    return TrainConfig(augment=augmentation_from_args(args), raster=raster, train_scenes=args.train_scenes, lr=args.lr,
        lr_schedule=args.lr_schedule, width=args.width, val_scenes=args.val_scenes, first_seed=args.first_seed,
        step_stride=args.step_stride, epochs=args.epochs, batch_size=args.batch_size,
        max_steps=args.max_steps, seed=args.seed, out=args.out,
        sampling=SamplingConfig(turn_cap=args.turn_cap, interaction_weight=args.interaction_weight,
                                overtake_weight=args.overtake_weight, red_light_weight=args.red_light_weight,
                                pull_away_weight=args.pull_away_weight),
        goal_jitter=GoalJitter(args.goal_jitter, args.goal_jitter_m) if args.goal_jitter != 0 else None,
        cache_dir=None if args.no_cache else args.cache_dir, workers=args.workers, progress=not args.no_progress,
        dagger=dagger_from_args(args), init_from=args.init_from, target=target_from_args(args),
        output_upsampling=OutputUpsampling(args.output_upsampling),
        goal_selection=None if args.goal_blur is None else GoalSelection(blur_sigma_px=args.goal_blur),
    )


def main(argv: list[str] | None = None) -> int:
    """`heatviz train MODEL_ID [flags]`: trains, prints the checkpoint path and its open-loop
    figures; returns the exit status (2 with a one-line message on bad settings; 130 on Ctrl-C or
    SIGTERM, with the weights of the last step written, marked interrupted)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    sigterm_raises_keyboard_interrupt()
    try:
        config = config_from_args(args)
        if args.members != 1:
            path = train_members(args.model_id, config, args.members)
        else:
            path = train(args.model_id, config)
    except (TrainConfigError, ValueError) as e:
        print(f"heatviz train: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as stop:
        if isinstance(stop, TrainInterrupted) and stop.path is not None:
            print(f"heatviz train: interrupted after {stop.steps} of {stop.total_steps} steps; wrote {stop.path} "
                  f"(its sidecar says interrupted, {stop.steps} steps)", file=sys.stderr)
        elif int(os.environ.get("RANK", "0")) == 0:
            steps = stop.steps if isinstance(stop, TrainInterrupted) else 0
            print(f"heatviz train: interrupted after {steps} steps, before any weights were trained; "
                  f"no checkpoint written", file=sys.stderr)
        if dist.is_initialized():
            dist.destroy_process_group()
        return EXIT_INTERRUPTED
    if int(os.environ.get("RANK", "0")) == 0:
        from planner_core.training.checkpoint import read_info

        info = read_info(path)
        print(f"wrote {path} ({info.weights_bytes / 1e6:.2f} MB, {info.training.steps} steps, "
              f"{info.training.wall_time_s:.0f} s)")
        if info.validation is not None:
            v = info.validation
            print(f"open loop on {v.num_samples} held-out samples: goal error median {v.goal_error_median_m:.2f} m, "
                  f"ADE {v.ade_m:.2f} m, FDE {v.fde_m:.2f} m"
                  + ("" if v.last_to_goal_median_m is None else f", last waypoint to goal {v.last_to_goal_median_m:.2f} m"))
            warning = goal_warning(v)
            if warning:
                print(f"heatviz train: warning: {warning}", file=sys.stderr)
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
