"""The learned models by id (the paper's Table I, docs/design.md): which network each id is, its default
configuration for a raster, and building a network from a configuration."""

from __future__ import annotations

import enum

from torch import nn

from planner_core.bev.frame import BevConfig
from planner_core.bev.targets import loss_region_of, target_config
from planner_core.models.costmap import CostMapPlanner, CostMapPlannerConfig
from planner_core.models.ensemble import HeatmapEnsemble
from planner_core.models.heatmap import HeatmapPlanner, HeatmapPlannerConfig
from planner_core.models.regression import RegressionPlanner, RegressionPlannerConfig
from planner_core.models.resnet import EncoderConfig, ModelConfigError
from planner_core.models.unet import OutputUpsampling

ModelConfig = RegressionPlannerConfig | CostMapPlannerConfig | HeatmapPlannerConfig
Network = RegressionPlanner | CostMapPlanner | HeatmapPlanner | HeatmapEnsemble

DEFAULT_WIDTH = 16  # the shipped checkpoints' width: ~1M parameters, < 4 MB in float32 (64 = the paper's)


class ModelKind(enum.Enum):
    REGRESSION = "regression"  # M0
    COST_MAP = "cost_map"  # M1
    HEATMAP = "heatmap"  # M2a-M2d, M3


MODEL_KINDS: dict[str, ModelKind] = {
    "M0": ModelKind.REGRESSION,
    "M1": ModelKind.COST_MAP,
    "M2a": ModelKind.HEATMAP,
    "M2b": ModelKind.HEATMAP,
    "M2c": ModelKind.HEATMAP,
    "M2d": ModelKind.HEATMAP,
    "M3": ModelKind.HEATMAP,  # ours: M2d with the targets of issue 18 (planner_core.bev.targets)
}
MODEL_IDS: tuple[str, ...] = tuple(MODEL_KINDS)
CONFIG_TYPES: dict[ModelKind, type] = {
    ModelKind.REGRESSION: RegressionPlannerConfig,
    ModelKind.COST_MAP: CostMapPlannerConfig,
    ModelKind.HEATMAP: HeatmapPlannerConfig,
}


class UnknownModelError(ModelConfigError):
    """A model id that is not one of MODEL_IDS."""


def model_kind(model_id: str) -> ModelKind:
    try:
        return MODEL_KINDS[model_id]
    except (KeyError, TypeError):
        raise UnknownModelError(f"unknown model {model_id!r}; valid models: {', '.join(MODEL_IDS)}") from None


def kind_of_config(config: ModelConfig) -> ModelKind:
    for kind, cls in CONFIG_TYPES.items():
        if type(config) is cls:
            return kind
    raise ModelConfigError(f"not a model configuration: {type(config).__name__}")


def default_model_config(model_id: str, in_channels: int, bev: BevConfig = BevConfig(),
                         width: int = DEFAULT_WIDTH,
                         output_upsampling: OutputUpsampling = OutputUpsampling.PIXEL_SHUFFLE) -> ModelConfig:
    """The configuration of `model_id` for rasters of `in_channels` channels on grid `bev`. The
    heatmap models search their goal where their loss was computed (M2d: the centre patch); M0
    and the heatmap models' second stage take the ego's speed (M1's lattice starts from it);
    `output_upsampling` is the heatmap models' decoder head (planner_core.models.unet)."""
    kind = model_kind(model_id)
    encoder = EncoderConfig(in_channels=in_channels, width=width)
    if kind is ModelKind.REGRESSION:
        return RegressionPlannerConfig(encoder, speed_input=True)
    if kind is ModelKind.COST_MAP:
        return CostMapPlannerConfig(encoder, bev)
    box, _ = loss_region_of(target_config(model_id), bev)
    return HeatmapPlannerConfig(encoder, bev, goal_search_box=tuple(int(v) for v in box), speed_input=True,
                                output_upsampling=output_upsampling)


def build_network(config: ModelConfig) -> Network:
    kind = kind_of_config(config)
    if kind is ModelKind.REGRESSION:
        return RegressionPlanner(config)
    if kind is ModelKind.COST_MAP:
        return CostMapPlanner(config)
    return HeatmapEnsemble(config) if config.members > 1 else HeatmapPlanner(config)


def parameter_count(network: nn.Module) -> int:
    return sum(p.numel() for p in network.parameters())
