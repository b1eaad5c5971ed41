"""M1, the neural-motion-planner-style baseline (Zeng et al., 2019): a UNet regresses a cost per
BEV pixel; a lattice of candidate trajectories is sampled from the current speed (speed profiles
of constant acceleration x path shapes: circular arcs of fixed curvature and smooth lateral
shifts); a trajectory's cost is the cost map summed at its 20 waypoints; training pushes the
logged trajectory's cost below every candidate's by a margin, that candidate's distance to the
log (max-margin, planner_core.training.losses.max_margin_loss); at inference the cheapest candidate is the
plan. Waypoints are in raster metres (see planner_core.models.heatmap)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from planner_core.bev.frame import BevConfig
from planner_core.models.base import NUM_WAYPOINTS
from planner_core.models.heatmap import PixelGrid
from planner_core.models.resnet import EncoderConfig, ModelConfigError, ResNet18Encoder
from planner_core.models.unet import UNetDecoder

MIN_CANDIDATES = 64


@dataclass(frozen=True)
class LatticeConfig:
    """Candidates = accelerations x (curvatures + lateral shifts). A shift moves the path
    sideways by that many metres with a quintic smoothstep over the candidate's travelled
    distance, but never over less than shift_min_length_m. Speeds are clamped at 0 and at
    max_speed_mps."""

    accelerations_mps2: tuple[float, ...] = (-6.0, -3.5, -2.0, -1.0, 0.0, 0.7, 1.5, 2.5)
    curvatures_per_m: tuple[float, ...] = (-0.12, -0.06, -0.025, -0.008, 0.0, 0.008, 0.025, 0.06, 0.12)
    lateral_shifts_m: tuple[float, ...] = (-3.5, -1.75, 1.75, 3.5)
    shift_min_length_m: float = 15.0
    max_speed_mps: float = 25.0
    dt_s: float = 0.1

    def __post_init__(self) -> None:
        if self.num_candidates < MIN_CANDIDATES:
            raise ModelConfigError(f"the lattice must hold at least {MIN_CANDIDATES} candidates "
                                   f"(accelerations x (curvatures + shifts)), got {self.num_candidates}")
        if not (self.shift_min_length_m > 0 and self.max_speed_mps > 0 and self.dt_s > 0):
            raise ModelConfigError("shift_min_length_m, max_speed_mps and dt_s must be positive")

    @property
    def num_shapes(self) -> int:
        return len(self.curvatures_per_m) + len(self.lateral_shifts_m)

    @property
    def num_candidates(self) -> int:
        return len(self.accelerations_mps2) * self.num_shapes


def lattice(speed: torch.Tensor, config: LatticeConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidates from the current speed (B,) in the ego frame: poses (B, K, 20, 3) and speeds
    (B, K, 20), K = config.num_candidates, ordered acceleration-major."""
    dt = config.dt_s
    acc = speed.new_tensor(config.accelerations_mps2)  # (A,)
    steps = torch.arange(1, NUM_WAYPOINTS + 1, device=speed.device, dtype=speed.dtype)
    v = (speed[:, None, None] + acc[None, :, None] * steps * dt).clamp(0.0, config.max_speed_mps)  # (B, A, 20)
    v_prev = torch.cat([speed[:, None, None].expand(-1, len(acc), 1), v[..., :-1]], -1)
    s = torch.cumsum(0.5 * (v + v_prev) * dt, -1)  # (B, A, 20) travelled distance

    kappa = speed.new_tensor(config.curvatures_per_m)[None, None, :, None]  # (1, 1, Kc, 1)
    sa = s[:, :, None, :]  # (B, A, 1, 20)
    small = kappa.abs() < 1e-6
    safe = torch.where(small, torch.ones_like(kappa), kappa)
    arc_x = torch.where(small, sa, torch.sin(safe * sa) / safe)
    arc_y = torch.where(small, 0.5 * kappa * sa**2, (1 - torch.cos(safe * sa)) / safe)
    arc_yaw = kappa * sa
    arcs = torch.stack(torch.broadcast_tensors(arc_x, arc_y, arc_yaw), -1)  # (B, A, Kc, 20, 3)

    shift = speed.new_tensor(config.lateral_shifts_m)[None, None, :, None]  # (1, 1, Ks, 1)
    length = s[..., -1:].clamp_min(config.shift_min_length_m)[:, :, None, :]  # (B, A, 1, 1)
    u = (sa / length).clamp(0.0, 1.0)
    shift_y = shift * (10 * u**3 - 15 * u**4 + 6 * u**5)
    shift_slope = shift * (30 * u**2 - 60 * u**3 + 30 * u**4) / length
    shifts = torch.stack(torch.broadcast_tensors(sa, shift_y, torch.atan(shift_slope)), -1)  # (B, A, Ks, 20, 3)

    poses = torch.cat([arcs, shifts], 2).flatten(1, 2)  # (B, K, 20, 3)
    speeds = v[:, :, None, :].expand(-1, -1, config.num_shapes, -1).flatten(1, 2)  # (B, K, 20)
    return poses, speeds


def rotate_poses(poses: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """poses (B, ..., 3) expressed in a frame turned by `angle` (B,) radians: p -> R(-angle) p."""
    shape = (-1,) + (1,) * (poses.ndim - 2)
    c, s = torch.cos(angle).view(shape), torch.sin(angle).view(shape)
    x, y = poses[..., 0], poses[..., 1]
    return torch.stack([c * x + s * y, -s * x + c * y, poses[..., 2] - angle.view(shape)], -1)


def trajectory_task_loss(candidates: torch.Tensor, log: torch.Tensor) -> torch.Tensor:
    """Mean distance (m) between each candidate (B, K, 20, 3) and the log (B, 20, 3): (B, K)."""
    return (candidates[..., :2] - log[:, None, :, :2]).norm(dim=-1).mean(-1)


@dataclass(frozen=True)
class CostMapPlannerConfig:
    encoder: EncoderConfig
    bev: BevConfig
    lattice: LatticeConfig = field(default_factory=LatticeConfig)
    top_k: int = 5

    def __post_init__(self) -> None:
        if not isinstance(self.encoder, EncoderConfig) or not isinstance(self.bev, BevConfig) \
                or not isinstance(self.lattice, LatticeConfig):
            raise ModelConfigError("cost map planner config needs an EncoderConfig, a BevConfig and a LatticeConfig")
        if not isinstance(self.top_k, int) or not 1 <= self.top_k <= self.lattice.num_candidates:
            raise ModelConfigError(f"top_k must be in 1..{self.lattice.num_candidates}, got {self.top_k!r}")


@dataclass(frozen=True)
class CostMapInference:
    """cost_map (B, H, W); costs (B, K); waypoints (B, 20, 3) and speeds (B, 20) of the cheapest
    candidate (raster metres); goal_px (B, 2) its end pixel; topk_px (B, k, 2) the end pixels of
    the k cheapest candidates and topk_scores (B, k) minus their costs; candidates_px (B, K, 20, 2)
    every candidate's waypoints as (row, col) raster pixels and chosen (B,) the index of the
    cheapest (the plan), for a viewer to show what the cost was weighed against."""

    cost_map: torch.Tensor
    costs: torch.Tensor
    waypoints: torch.Tensor
    speeds: torch.Tensor
    goal_px: torch.Tensor
    topk_px: torch.Tensor
    topk_scores: torch.Tensor
    candidates_px: torch.Tensor | None = None
    chosen: torch.Tensor | None = None


class CostMapPlanner(nn.Module):
    def __init__(self, config: CostMapPlannerConfig) -> None:
        super().__init__()
        self.config = config
        self.grid = PixelGrid.of(config.bev)
        self.encoder = ResNet18Encoder(config.encoder)
        self.decoder = UNetDecoder(config.encoder, out_channels=1)

    def cost_map(self, raster: torch.Tensor) -> torch.Tensor:
        """raster (B, C, H, W) -> cost per pixel (B, H, W)."""
        return self.decoder(self.encoder(raster))[:, 0]

    def trajectory_costs(self, cost_map: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
        """The cost map (B, H, W) summed (bilinearly sampled, clamped at the border) at the
        waypoints of poses (B, K, 20, 3) in raster metres: (B, K)."""
        h, w = cost_map.shape[-2:]
        px = self.grid.to_pixels(poses[..., :2])  # (B, K, 20, 2) (row, col)
        grid = torch.stack([px[..., 1] / (w - 1), px[..., 0] / (h - 1)], -1) * 2 - 1  # (x, y) in [-1, 1]
        sampled = F.grid_sample(cost_map[:, None], grid, mode="bilinear", padding_mode="border", align_corners=True)
        return sampled[:, 0].sum(-1)  # (B, K)

    def candidates(self, speed: torch.Tensor, rotation_rad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The lattice from speed (B,) in the raster frame turned by rotation_rad (B,) from the
        ego's heading: poses (B, K, 20, 3), speeds (B, K, 20)."""
        poses, speeds = lattice(speed, self.config.lattice)
        return rotate_poses(poses, rotation_rad), speeds

    def forward(self, raster: torch.Tensor, speed: torch.Tensor, rotation_rad: torch.Tensor,
                log: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Training forward: raster (B, C, H, W), speed (B,), rotation (B,), the logged waypoints
        (B, 20, 3) -> candidate costs (B, K), the log's cost (B,), margins (B, K) (each
        candidate's distance to the log, m) and the cost map (B, H, W)."""
        cost_map = self.cost_map(raster)
        poses, _ = self.candidates(speed, rotation_rad)
        costs = self.trajectory_costs(cost_map, poses)
        log_cost = self.trajectory_costs(cost_map, log[:, None])[:, 0]
        return costs, log_cost, trajectory_task_loss(poses, log), cost_map

    @torch.no_grad()
    def infer(self, raster: torch.Tensor, speed: torch.Tensor,
              rotation_rad: torch.Tensor | None = None) -> CostMapInference:
        if rotation_rad is None:
            rotation_rad = torch.zeros_like(speed)
        cost_map = self.cost_map(raster)
        poses, speeds = self.candidates(speed, rotation_rad)
        costs = self.trajectory_costs(cost_map, poses)  # (B, K)
        order = costs.argsort(dim=1)[:, : self.config.top_k]  # (B, k)
        batch = torch.arange(len(costs), device=costs.device)[:, None]
        ends = self.grid.to_pixels(poses[batch, order, -1, :2])  # (B, k, 2)
        best = order[:, 0]
        b = batch[:, 0]
        return CostMapInference(cost_map, costs, poses[b, best], speeds[b, best], ends[:, 0],
                                ends, -costs[batch, order], self.grid.to_pixels(poses[..., :2]), best)
