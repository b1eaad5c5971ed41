"""Open-loop figures of a learned planner on held-out samples (ISSUE 4, item 7): goal error
(the model's goal to the logged goal), ADE and FDE of the waypoints against the log, and for the
heatmap planners the distance from the last waypoint to the goal it was given (the argmax)."""

from __future__ import annotations

import numpy as np
import torch

from planner_core.checkpoint import OpenLoopFigures
from planner_core.models.costmap import CostMapPlanner
from planner_core.models.heatmap import HeatmapPlanner, PixelGrid
from planner_core.models.zoo import Network
from planner_core.samples import SampleSet


@torch.no_grad()
def predict(network: Network, raster: torch.Tensor, speed: torch.Tensor,
            rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Waypoints (B, 20, 3) and goal (B, 2), raster metres, of a network at inference."""
    if isinstance(network, HeatmapPlanner):
        out = network.infer(raster)
        return out.waypoints, out.goal_m
    if isinstance(network, CostMapPlanner):
        out = network.infer(raster, speed, rotation)
        return out.waypoints, out.waypoints[:, -1, :2]
    waypoints = network.infer(raster)
    return waypoints, waypoints[:, -1, :2]


@torch.no_grad()
def openloop_figures(network: Network, samples: SampleSet, batch_size: int = 32,
                     device: torch.device | str = "cpu") -> OpenLoopFigures:
    """The figures over every sample of `samples` (the network is left in eval mode)."""
    from planner_core.train import make_batch

    network.eval()
    grid = PixelGrid.of(samples.spec.raster.bev)
    goal_err, ade, fde, last_to_goal = [], [], [], []
    for start in range(0, len(samples), batch_size):
        idx = np.arange(start, min(start + batch_size, len(samples)))
        batch = make_batch(samples, idx, torch.device(device))
        waypoints, goal = predict(network, batch.raster, batch.speed, batch.rotation)
        log = batch.waypoints
        logged_goal = grid.to_metres(torch.from_numpy(np.ascontiguousarray(samples.goal_px[idx])).to(goal))
        dist = (waypoints[..., :2] - log[..., :2]).norm(dim=-1)  # (B, 20)
        goal_err.append((goal - logged_goal).norm(dim=-1))
        ade.append(dist.mean(-1))
        fde.append(dist[:, -1])
        last_to_goal.append((waypoints[:, -1, :2] - goal).norm(dim=-1))
    goal_err, ade, fde, last = (torch.cat(v).cpu().numpy() for v in (goal_err, ade, fde, last_to_goal))
    return OpenLoopFigures(
        num_samples=len(samples), goal_error_median_m=float(np.median(goal_err)),
        goal_error_mean_m=float(goal_err.mean()), ade_m=float(ade.mean()), fde_m=float(fde.mean()),
        last_to_goal_median_m=float(np.median(last)) if isinstance(network, HeatmapPlanner) else None,
    )
