"""M2, the heatmap planner: a ResNet18 encoder and a UNet decoder regress a goal heatmap over
the BEV (sigmoid, one value in [0, 1] per pixel); a two-layer MLP takes the pooled encoder
embedding and a goal and regresses the 20 waypoints that reach it. Trained with the logged goal
(teacher forcing) or one jittered around it with a re-timed path (planner_core.training.goal_jitter), run
with the heatmap's argmax. With `speed_input` the MLP also takes the ego's current speed, so that
it can reach a goal at a speed the ego can get to from where it is. M2a-M2d share this network; they differ in
their targets, loss and augmentation (planner_core.bev.targets, planner_core.training.train).

Frames: goals and waypoints are in *raster metres*, the frame of the raster's axes with the ego
at the origin (x along +col, y along -row). It is the ego frame when the rendering frame is not
rotated (inference); under rotation augmentation it keeps targets consistent with the picture.
The MLP predicts waypoints as a residual on the straight line to the goal, so waypoint k sits at
(k + 1) / 20 of the goal plus a learned correction: the goal conditions the plan directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from planner_core.bev.frame import BevConfig
from planner_core.models.base import NUM_WAYPOINTS
from planner_core.models.goal_selection import (
    ARGMAX,
    GoalSelection,
    gaussian_blur,
    keep_previous,
    reachable_mask,
    subpixel_peak,
)
from planner_core.models.resnet import EncoderConfig, ModelConfigError, ResNet18Encoder, pooled_embedding
from planner_core.models.unet import OutputUpsampling, UNetDecoder

GOAL_SCALE_M = 20.0  # goals enter the MLP divided by this
SPEED_SCALE_MPS = 10.0  # so does the ego's speed
RESIDUAL_SCALE_M = 5.0  # the MLP's xy residuals are multiplied by this


@dataclass(frozen=True)
class PixelGrid:
    """Raster pixels (row, col) <-> raster metres (x, y) on tensors: BevConfig.pixel_to_raster_m
    and its inverse, the one formula, with torch.stack."""

    bev: BevConfig

    @classmethod
    def of(cls, bev: BevConfig) -> "PixelGrid":
        return cls(bev)

    def to_metres(self, px: torch.Tensor) -> torch.Tensor:
        """(..., 2) (row, col) -> (..., 2) (x, y) metres."""
        return self.bev.pixel_to_raster_m(px, stack=torch.stack)

    def to_pixels(self, xy: torch.Tensor) -> torch.Tensor:
        """(..., 2) (x, y) metres -> (..., 2) (row, col) float pixels."""
        return self.bev.raster_m_to_pixel(xy, stack=torch.stack)


@dataclass(frozen=True)
class HeatmapPlannerConfig:
    """encoder: the ResNet18's input channels and width; bev: the raster grid; hidden_dim: the
    waypoint MLP's hidden layer; goal_search_box: (row0, col0, row1, col1), half-open, where the
    argmax goal and the top-k goals are searched (the loss region the model was trained on; the
    whole image for models trained on it); top_k and nms_radius_px: alternative goals;
    speed_input: the MLP takes the ego's speed (False: checkpoints from before it did);
    output_upsampling: the decoder's last doubling (planner_core.models.unet); PIXEL_SHUFFLE, the
    shipped models' (and what a sidecar that does not name it means); members: how many networks
    of this configuration one model averages (planner_core.models.ensemble; 1: a single network,
    what a sidecar that does not name it means)."""

    encoder: EncoderConfig
    bev: BevConfig
    goal_search_box: tuple[int, int, int, int]
    hidden_dim: int = 256
    top_k: int = 5
    nms_radius_px: int = 4
    speed_input: bool = False
    output_upsampling: OutputUpsampling = OutputUpsampling.PIXEL_SHUFFLE
    members: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.output_upsampling, OutputUpsampling):
            raise ModelConfigError(f"output_upsampling must be one of {[u.value for u in OutputUpsampling]}, "
                                   f"got {self.output_upsampling!r}")
        if not isinstance(self.speed_input, bool):
            raise ModelConfigError(f"speed_input must be true or false, got {self.speed_input!r}")
        if not isinstance(self.encoder, EncoderConfig) or not isinstance(self.bev, BevConfig):
            raise ModelConfigError("heatmap planner config needs an EncoderConfig and a BevConfig")
        r0, c0, r1, c1 = self.goal_search_box
        h, w = self.bev.shape
        if not (0 <= r0 < r1 <= h and 0 <= c0 < c1 <= w):
            raise ModelConfigError(f"goal_search_box must lie inside the {h}x{w} raster with positive size, "
                                   f"got {self.goal_search_box}")
        for name in ("hidden_dim", "top_k", "nms_radius_px", "members"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ModelConfigError(f"{name} must be a positive integer, got {getattr(self, name)!r}")


def speed_column(speed: torch.Tensor | None, batch: int) -> torch.Tensor:
    """The ego's speed (B,) as a (B, 1) column; a model that takes the speed needs it."""
    if speed is None:
        raise ModelConfigError("this model takes the ego's speed: pass speed (B,) in m/s")
    speed = torch.as_tensor(speed).reshape(-1, 1)
    if speed.shape[0] != batch:
        raise ModelConfigError(f"speed must hold one value per batch row ({batch}), got {speed.shape[0]}")
    return speed


def _window_max(x: torch.Tensor, radius: int, dim: int) -> torch.Tensor:
    """Max of x over [i - radius, i + radius] along dim (-2 or -1), edges padded with -inf.
    Two of these give the square window's max exactly; a running elementwise maximum over the
    shifts is about ten times faster on CPUs than max_pool2d's kernel."""
    n = x.shape[dim]
    padded = F.pad(x, (radius, radius) if dim == -1 else (0, 0, radius, radius), value=-torch.inf)
    out = padded.narrow(dim, 0, n)
    for shift in range(1, 2 * radius + 1):
        out = torch.maximum(out, padded.narrow(dim, shift, n))
    return out


def nms_topk(heatmap: torch.Tensor, k: int, radius_px: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k highest local maxima of heatmap (B, H, W), each the largest value within
    `radius_px` (Chebyshev) of itself: pixels (B, k, 2) int64 (row, col) and scores (B, k).
    Pixels outside the search region should be set to -inf by the caller."""
    pooled = _window_max(_window_max(heatmap, radius_px, -2), radius_px, -1)
    peaks = torch.where(heatmap >= pooled, heatmap, torch.full_like(heatmap, -torch.inf))
    scores, flat = peaks.flatten(1).topk(k, dim=1)
    w = heatmap.shape[-1]
    return torch.stack([flat // w, flat % w], -1), scores


@dataclass(frozen=True)
class HeatmapInference:
    """heatmap (B, H, W) in [0, 1]; goal_px (B, 2) (row, col) of the argmax; goal_m (B, 2) in
    raster metres; waypoints (B, 20, 3) raster metres and radians; topk_px (B, K, 2); topk_scores (B, K)."""

    heatmap: torch.Tensor
    goal_px: torch.Tensor
    goal_m: torch.Tensor
    waypoints: torch.Tensor
    topk_px: torch.Tensor
    topk_scores: torch.Tensor


class GoalHeatmapModel(nn.Module):
    """What every heatmap model does with its heatmap: choose the goal (the argmax inside the
    search box, or what a GoalSelection asks for), the top-k alternatives, and the second stage's
    waypoints to the goal. Subclasses give `encode` (raster -> heatmap and an embedding) and
    `waypoints_for_goal` (embedding, goal, speed -> waypoints)."""

    def __init__(self, config: HeatmapPlannerConfig) -> None:
        super().__init__()
        self.config = config
        self.grid = PixelGrid.of(config.bev)

    def encode(self, raster: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def waypoints_for_goal(self, embedding: torch.Tensor, goal_m: torch.Tensor,
                           speed: torch.Tensor | None = None) -> torch.Tensor:
        raise NotImplementedError

    def search_scores(self, heatmap: torch.Tensor) -> torch.Tensor:
        """heatmap (B, H, W) with -inf outside goal_search_box."""
        r0, c0, r1, c1 = self.config.goal_search_box
        scores = torch.full_like(heatmap, -torch.inf)
        scores[:, r0:r1, c0:c1] = heatmap[:, r0:r1, c0:c1]
        return scores

    def selection_scores(self, heatmap: torch.Tensor, speed: torch.Tensor | None,
                         selection: GoalSelection) -> torch.Tensor:
        """The scores the goal is chosen from: the heatmap (blurred where `selection` says so)
        inside goal_search_box, and inside the reach band of each row's speed where it says
        so; -inf elsewhere. A reach band that leaves nothing in the box is ignored."""
        scores = self.search_scores(gaussian_blur(heatmap, selection.blur_sigma_px))
        if selection.reachable:
            if speed is None:
                raise ModelConfigError("a reachability mask needs the ego's speed: pass speed (B,) in m/s")
            mask = reachable_mask(self.pixel_distance_m, torch.as_tensor(speed).reshape(-1), selection.reach_margin_m)
            masked = scores.masked_fill(~mask, -torch.inf)
            empty = ~torch.isfinite(masked.flatten(1)).any(1)
            scores = torch.where(empty[:, None, None], scores, masked)
        return scores

    @property
    def pixel_distance_m(self) -> torch.Tensor:
        """(H, W) distance of each pixel centre from the ego, metres."""
        h, w = self.config.bev.shape
        rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                                    indexing="ij")
        xy = self.grid.to_metres(torch.stack([rows, cols], -1))
        return torch.hypot(xy[..., 0], xy[..., 1])

    @torch.no_grad()
    def infer(self, raster: torch.Tensor, goal_px: torch.Tensor | None = None,
              speed: torch.Tensor | None = None, selection: GoalSelection = ARGMAX,
              previous_goal_px: torch.Tensor | None = None) -> HeatmapInference:
        """raster (B, C, H, W), the ego's speed (B,) -> the plan of the goal `selection` picks
        (the argmax by default; `previous_goal_px` (B, 2), NaN where none, is last step's goal
        in this raster's pixels, for hysteresis), or of `goal_px` (B, 2) (row, col) when given
        (the what-if probe: the second stage on a goal the caller chooses)."""
        heatmap, embedding = self.encode(raster)
        scores = self.selection_scores(heatmap, speed, selection)
        topk_px, topk_scores = nms_topk(scores, self.config.top_k, self.config.nms_radius_px)
        if goal_px is None:
            goal_px = keep_previous(scores, topk_px[:, 0], previous_goal_px, selection.hysteresis)
            if selection.subpixel:
                goal_px = subpixel_peak(gaussian_blur(heatmap, selection.blur_sigma_px), goal_px)
        goal_px = goal_px.to(heatmap.dtype)
        goal_m = self.grid.to_metres(goal_px)
        return HeatmapInference(heatmap, goal_px, goal_m, self.waypoints_for_goal(embedding, goal_m, speed),
                                topk_px, topk_scores)


class HeatmapPlanner(GoalHeatmapModel):
    """One network: the encoder, the heatmap decoder and the waypoint MLP."""

    def __init__(self, config: HeatmapPlannerConfig) -> None:
        if config.members != 1:
            raise ModelConfigError(f"a HeatmapPlanner is one network; {config.members} members make a "
                                   "HeatmapEnsemble (planner_core.models.ensemble)")
        super().__init__(config)
        self.encoder = ResNet18Encoder(config.encoder)
        self.decoder = UNetDecoder(config.encoder, out_channels=1, upsampling=config.output_upsampling)
        self.waypoint_mlp = nn.Sequential(
            nn.Linear(config.encoder.embedding_dim + 2 + int(config.speed_input), config.hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(config.hidden_dim, NUM_WAYPOINTS * 3),
        )
        fraction = torch.arange(1, NUM_WAYPOINTS + 1, dtype=torch.float32) / NUM_WAYPOINTS
        self.register_buffer("fraction", fraction, persistent=False)  # (20,)

    def encode(self, raster: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """raster (B, C, H, W) in [0, 1] -> heatmap (B, H, W) in [0, 1] and embedding (B, 8w)."""
        features = self.encoder(raster)
        heatmap = torch.sigmoid(self.decoder(features))[:, 0]  # (B, H, W)
        return heatmap, pooled_embedding(features)

    def waypoints_for_goal(self, embedding: torch.Tensor, goal_m: torch.Tensor,
                           speed: torch.Tensor | None = None) -> torch.Tensor:
        """embedding (B, 8w), goal_m (B, 2) raster metres, speed (B,) m/s (where the config
        takes it) -> waypoints (B, 20, 3)."""
        inputs = [embedding, goal_m / GOAL_SCALE_M]
        if self.config.speed_input:
            inputs.append(speed_column(speed, len(goal_m)).to(goal_m.dtype) / SPEED_SCALE_MPS)
        out = self.waypoint_mlp(torch.cat(inputs, -1)).view(-1, NUM_WAYPOINTS, 3)
        xy = self.fraction[None, :, None] * goal_m[:, None, :] + RESIDUAL_SCALE_M * out[..., :2]  # (B, 20, 2)
        return torch.cat([xy, out[..., 2:]], -1)

    def forward(self, raster: torch.Tensor, goal_m: torch.Tensor,
                speed: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Training forward (teacher forcing): raster (B, C, H, W), the goal (B, 2), the ego's
        speed (B,) -> heatmap (B, H, W) and waypoints (B, 20, 3)."""
        heatmap, embedding = self.encode(raster)
        return heatmap, self.waypoints_for_goal(embedding, goal_m, speed)
