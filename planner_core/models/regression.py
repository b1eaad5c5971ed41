"""M0, the ChauffeurNet / L5Kit-style baseline: a ResNet18 encoder, its pooled embedding and a
two-layer MLP regressing the 20 waypoints (x, y, yaw) directly, trained with L2. With
`speed_input` the MLP also takes the ego's current speed (as ChauffeurNet's and L5Kit's models
see the ego's motion). Waypoints are in raster metres (see planner_core.models.heatmap)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from planner_core.models.base import NUM_WAYPOINTS
from planner_core.models.heatmap import SPEED_SCALE_MPS, speed_column
from planner_core.models.resnet import EncoderConfig, ModelConfigError, ResNet18Encoder, pooled_embedding

OUTPUT_SCALE_M = 10.0  # the head's xy outputs are multiplied by this


@dataclass(frozen=True)
class RegressionPlannerConfig:
    encoder: EncoderConfig
    hidden_dim: int = 256
    speed_input: bool = False  # False: checkpoints from before the head took the speed

    def __post_init__(self) -> None:
        if not isinstance(self.speed_input, bool):
            raise ModelConfigError(f"speed_input must be true or false, got {self.speed_input!r}")
        if not isinstance(self.encoder, EncoderConfig):
            raise ModelConfigError("regression planner config needs an EncoderConfig")
        if not isinstance(self.hidden_dim, int) or self.hidden_dim < 1:
            raise ModelConfigError(f"hidden_dim must be a positive integer, got {self.hidden_dim!r}")


class RegressionPlanner(nn.Module):
    def __init__(self, config: RegressionPlannerConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = ResNet18Encoder(config.encoder)
        self.head = nn.Sequential(
            nn.Linear(config.encoder.embedding_dim + int(config.speed_input), config.hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(config.hidden_dim, NUM_WAYPOINTS * 3),
        )

    def forward(self, raster: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        """raster (B, C, H, W) in [0, 1], the ego's speed (B,) m/s where the config takes it ->
        waypoints (B, 20, 3) in raster metres and radians."""
        features = pooled_embedding(self.encoder(raster))
        if self.config.speed_input:
            features = torch.cat([features, speed_column(speed, len(features)).to(features.dtype) / SPEED_SCALE_MPS], -1)
        out = self.head(features).view(-1, NUM_WAYPOINTS, 3)
        return torch.cat([OUTPUT_SCALE_M * out[..., :2], out[..., 2:]], -1)

    @torch.no_grad()
    def infer(self, raster: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        return self(raster, speed)
