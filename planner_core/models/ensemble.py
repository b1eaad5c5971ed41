"""Several heatmap networks of one configuration as one model: the goal is chosen from the mean
of their heatmaps, and the plan is the mean of their second stages' waypoints to that goal.

Two trainings of one recipe differ in where each one's heatmap is overconfident, and most in
states the logs never show (a perturbed start, an ego running late at a light); the mean keeps
the goals they agree on. Everything downstream of the heatmap (goal selection, top-k, the debugger's
what-if probe) is the single network's (planner_core.models.heatmap.GoalHeatmapModel), so an
ensemble replays, compares and evaluates like any heatmap model. Members are trained one by one
(`heatviz train M2d --members N`, planner_core.training.ensemble); the ensemble itself is never
trained.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from planner_core.models.heatmap import GoalHeatmapModel, HeatmapPlanner, HeatmapPlannerConfig
from planner_core.models.resnet import ModelConfigError


def mean_plan(plans: torch.Tensor) -> torch.Tensor:
    """(M, ..., 3) plans (x, y, heading) -> (..., 3): positions averaged, headings averaged on the
    circle (the mean of +3.1 and -3.1 rad is pi, not 0)."""
    heading = torch.atan2(plans[..., 2].sin().mean(0), plans[..., 2].cos().mean(0))
    return torch.cat([plans[..., :2].mean(0), heading[..., None]], -1)


class HeatmapEnsemble(GoalHeatmapModel):
    """`config.members` HeatmapPlanners of `config` (with members=1); their weights are
    `members.<i>.*` in the state dict. The embedding `encode` returns stacks the members' (B, M, D)."""

    def __init__(self, config: HeatmapPlannerConfig) -> None:
        if config.members < 2:
            raise ModelConfigError(f"an ensemble needs at least 2 members, got {config.members}")
        super().__init__(config)
        single = dataclasses.replace(config, members=1)
        self.members = nn.ModuleList(HeatmapPlanner(single) for _ in range(config.members))

    @classmethod
    def of(cls, networks: list[HeatmapPlanner]) -> "HeatmapEnsemble":
        """An ensemble holding (copies of the weights of) `networks`, which must share one configuration."""
        configs = {n.config for n in networks}
        if len(configs) != 1:
            raise ModelConfigError("ensemble members must share one architecture (width, grid, search box, "
                                   "second stage); these differ")
        ensemble = cls(dataclasses.replace(networks[0].config, members=len(networks)))
        for member, network in zip(ensemble.members, networks):
            member.load_state_dict(network.state_dict())
        return ensemble.eval()

    def encode(self, raster: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """raster (B, C, H, W) -> the members' mean heatmap (B, H, W) and their embeddings (B, M, 8w)."""
        heatmaps, embeddings = zip(*(member.encode(raster) for member in self.members))
        return torch.stack(heatmaps).mean(0), torch.stack(embeddings, 1)

    def waypoints_for_goal(self, embedding: torch.Tensor, goal_m: torch.Tensor,
                           speed: torch.Tensor | None = None) -> torch.Tensor:
        """embedding (B, M, 8w) as `encode` returns it, goal_m (B, 2), speed (B,) -> the members'
        mean waypoints (B, 20, 3) to that goal (headings averaged on the circle)."""
        return mean_plan(torch.stack([member.waypoints_for_goal(embedding[:, i], goal_m, speed)
                                      for i, member in enumerate(self.members)]))

    def forward(self, *args, **kwargs):
        raise ModelConfigError("an ensemble is not trained as one: train its members (heatviz train <ID> --members N)")
