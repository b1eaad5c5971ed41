"""The training losses of the compared planners, as batched torch functions returning scalars.

- `relaxed_hourglass_loss` (M2c, M2d) and `heatmap_l2_loss` (M2a, M2b) on goal heatmaps;
- `waypoint_l2_loss` (M0 and every model's second stage) on (x, y, yaw) waypoints;
- `max_margin_loss` (M1), the structured hinge of the neural motion planner over candidate
  trajectories scored by a learned cost map.

Regions and masks are bool or float tensors; a float region weighs pixels (0 leaves one out).
"""

from __future__ import annotations

import math

import torch

RELAXED_WEIGHT = 0.6  # the weight of pixels whose target is exactly BASE_VALUE
BASE_VALUE = 0.5


class LossShapeError(ValueError):
    """Loss inputs whose shapes or values do not fit together."""


def _check_same_shape(**tensors: torch.Tensor) -> torch.Size:
    shapes = {name: tuple(t.shape) for name, t in tensors.items() if t is not None}
    first = next(iter(shapes.values()))
    if any(s != first for s in shapes.values()):
        raise LossShapeError("shapes must match, got " + ", ".join(f"{n} {s}" for n, s in shapes.items()))
    return torch.Size(first)


def _region_mean(per_pixel: torch.Tensor, region: torch.Tensor | None) -> torch.Tensor:
    """Mean of `per_pixel` over the pixels in `region` (all pixels when None), pooled over the batch."""
    if region is None:
        return per_pixel.mean()
    region = region.to(per_pixel.dtype)
    return (per_pixel * region).sum() / region.sum().clamp_min(1.0)


def relaxed_hourglass_loss(pred: torch.Tensor, target: torch.Tensor, region: torch.Tensor | None = None,
                           relaxed_weight: float = RELAXED_WEIGHT) -> torch.Tensor:
    """Weighted MSE with weight `relaxed_weight` where the target equals 0.5 exactly (drivable,
    neither goal nor agent) and 1 elsewhere, averaged over the loss region:

        sum(w * (pred - target)^2 * region) / sum(region)

    pred, target, region: (B, H, W) (region bool or float; None for every pixel). Returns a
    scalar. The sum runs over the whole batch, so every region pixel counts the same.

    The normaliser is the region's pixel count, not the sum of weights: dividing by sum(w)
    would rescale the loss back up whenever most pixels are relaxed (0.5 covers most of a
    road scene), undoing the relaxation; with the count, the relaxed pixels really weigh 0.6 of
    a plain L2 pixel and the loss stays comparable with `heatmap_l2_loss`.
    """
    _check_same_shape(pred=pred, target=target, region=region)
    weight = torch.where(target == BASE_VALUE, torch.full_like(target, relaxed_weight), torch.ones_like(target))
    return _region_mean(weight * (pred - target) ** 2, region)


def heatmap_l2_loss(pred: torch.Tensor, target: torch.Tensor, region: torch.Tensor | None = None) -> torch.Tensor:
    """Plain MSE over the loss region: sum((pred - target)^2 * region) / sum(region).
    pred, target, region: (B, H, W) (region None for every pixel). Returns a scalar."""
    _check_same_shape(pred=pred, target=target, region=region)
    return _region_mean((pred - target) ** 2, region)


def waypoint_l2_loss(pred: torch.Tensor, target: torch.Tensor, yaw_weight: float = 1.0,
                     valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over waypoints of dx^2 + dy^2 + yaw_weight * dyaw^2, dyaw wrapped to (-pi, pi]
    (a plan at yaw pi - e against a target at -pi + e is off by 2 e, not 2 pi - 2 e).

    pred, target: (B, T, 3) of (x, y, yaw) in metres and radians; valid (B, T) bool or float, or
    None for all. Returns a scalar, the mean over the valid waypoints of the batch.
    """
    if pred.ndim != 3 or pred.shape[-1] != 3:
        raise LossShapeError(f"waypoints must be shaped (B, T, 3), got pred {tuple(pred.shape)}")
    _check_same_shape(pred=pred, target=target)
    if valid is not None and tuple(valid.shape) != tuple(pred.shape[:2]):
        raise LossShapeError(f"valid must be shaped {tuple(pred.shape[:2])}, got {tuple(valid.shape)}")
    if not (math.isfinite(yaw_weight) and yaw_weight >= 0):
        raise LossShapeError(f"yaw_weight must be a finite number >= 0, got {yaw_weight}")
    diff = pred - target
    dyaw = torch.atan2(torch.sin(diff[..., 2]), torch.cos(diff[..., 2]))
    per_waypoint = diff[..., 0] ** 2 + diff[..., 1] ** 2 + yaw_weight * dyaw**2  # (B, T)
    return _region_mean(per_waypoint, valid)


def max_margin_loss(costs: torch.Tensor, margins: torch.Tensor, expert_index: torch.Tensor | None = None,
                    expert_cost: torch.Tensor | None = None) -> torch.Tensor:
    """The structured hinge of the neural motion planner (Zeng et al., 2019), averaged over the batch:

        mean_b max_k [ c_expert - c_k + margin_k ]_+

    The expert's trajectory should cost less than every candidate k by at least that
    candidate's task loss margin_k (its distance to the expert's trajectory, plus penalties such
    as collisions), so only the most violating candidate of each sample gives a gradient.

    costs (B, K): the learned cost of each candidate; margins (B, K) >= 0, the task losses
    (0 for a candidate equal to the expert's); the expert's cost given either as expert_index
    (B,) int64, a candidate that is the expert's trajectory, or as expert_cost (B,). Returns a scalar.
    """
    if costs.ndim != 2:
        raise LossShapeError(f"costs must be shaped (B, K), got {tuple(costs.shape)}")
    _check_same_shape(costs=costs, margins=margins)
    if (expert_index is None) == (expert_cost is None):
        raise LossShapeError("give exactly one of expert_index (B,) and expert_cost (B,)")
    batch = costs.shape[0]
    if expert_index is not None:
        if tuple(expert_index.shape) != (batch,) or expert_index.dtype != torch.int64:
            raise LossShapeError(f"expert_index must be ({batch},) int64, got {tuple(expert_index.shape)} "
                                 f"{expert_index.dtype}")
        if batch and not bool(((expert_index >= 0) & (expert_index < costs.shape[1])).all()):
            raise LossShapeError(f"expert_index must lie in [0, {costs.shape[1]})")
        expert_cost = costs.gather(1, expert_index[:, None])[:, 0]
    elif tuple(expert_cost.shape) != (batch,):
        raise LossShapeError(f"expert_cost must be shaped ({batch},), got {tuple(expert_cost.shape)}")
    violation = (expert_cost[:, None] - costs + margins).amax(1)  # (B,)
    return violation.clamp_min(0.0).mean()
