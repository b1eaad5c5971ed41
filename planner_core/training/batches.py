"""Training batches: rows of a SampleSet as the tensors the networks and losses take, and the
second stage's jittered goals applied to a batch."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from planner_core.training.goal_jitter import GoalJitter, jitter_goals
from planner_core.training.samples import SampleSet


@dataclass(frozen=True)
class Batch:
    """raster (B, C, H, W) float32 in [0, 1] (channels-last memory); heatmap (B, H, W) or None;
    waypoints (B, 20, 3); goal_m (B, 2) raster metres; speed, rotation (B,)."""

    raster: torch.Tensor
    heatmap: torch.Tensor | None
    waypoints: torch.Tensor
    goal_m: torch.Tensor
    speed: torch.Tensor
    rotation: torch.Tensor


def with_jittered_goals(batch: Batch, jitter: GoalJitter, rng: np.random.Generator) -> Batch:
    """The batch with a share of its goals moved and their waypoints re-timed (planner_core.training.goal_jitter)."""
    goals, waypoints = jitter_goals(batch.waypoints.cpu().numpy(), jitter, rng)
    device = batch.waypoints.device
    return dataclasses.replace(batch, goal_m=torch.from_numpy(goals).to(device),
                               waypoints=torch.from_numpy(waypoints).to(device))


def make_batch(samples: SampleSet, indices: np.ndarray, device: torch.device) -> Batch:
    idx = np.sort(indices)  # sorted reads from the memory map
    raster = torch.from_numpy(np.ascontiguousarray(samples.raster[idx])).to(device).float().div_(255.0)
    bev = samples.spec.raster.bev
    goal = samples.goal_px[idx]
    goal_m = bev.pixel_to_raster_m(goal)

    def tensor(a):
        return torch.from_numpy(np.ascontiguousarray(a)).to(device).float()

    return Batch(
        raster=raster.contiguous(memory_format=torch.channels_last),
        heatmap=None if samples.heatmap is None else tensor(samples.heatmap[idx]),
        waypoints=tensor(samples.waypoints[idx]), goal_m=tensor(goal_m), speed=tensor(samples.speed[idx]),
        rotation=tensor(samples.rotation[idx]),
    )
