"""How a heatmap planner picks its goal from its heatmap.

The paper's rule, and the default for M2a-M2d, is the argmax inside the goal search box. Three
options change it, each from the heatmap and the ego's own state only (no agents, no map):

- blur: the heatmap is smoothed by a Gaussian of `blur_sigma_px` before the argmax, so a broad
  hill of probability beats a lone spike beside it;
- reachable: only goals the ego can reach in 2 s from its current speed within the tracker's
  acceleration and braking limits (planner_core.simulation.tracker), give or take `reach_margin_m`;
- hysteresis: last step's goal (carried in the world frame by the planner) is kept while its
  score stays within `hysteresis` (a fraction) of the best one, so that two near-equal peaks do
  not make the goal jump back and forth between steps;
- subpixel: the chosen pixel is refined to the peak of a parabola through it and its neighbours
  along each axis (at most half a pixel off), so that the goal is not snapped to the 0.5 m grid:
  at walking pace a goal one pixel to the side of the log's is a heading 45 degrees off it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from planner_core.models.base import HORIZON_S
from planner_core.simulation.tracker import TrackerLimits


class GoalSelectionError(ValueError):
    """Goal selection settings that cannot be used."""


@dataclass(frozen=True)
class GoalSelection:
    """blur_sigma_px: 0 for none; reachable: mask goals outside the distance band the ego can
    reach in 2 s; hysteresis: 0 for none, else the fraction of the best score last step's goal
    may fall short of and still be kept."""

    blur_sigma_px: float = 0.0
    reachable: bool = False
    hysteresis: float = 0.0
    reach_margin_m: float = 3.0
    subpixel: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.blur_sigma_px) and 0.0 <= self.blur_sigma_px <= 10.0):
            raise GoalSelectionError(f"goal blur must be between 0 and 10 pixels, got {self.blur_sigma_px!r}")
        for name in ("reachable", "subpixel"):
            if not isinstance(getattr(self, name), bool):
                raise GoalSelectionError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if not (math.isfinite(self.hysteresis) and 0.0 <= self.hysteresis < 1.0):
            raise GoalSelectionError(f"goal hysteresis must be in [0, 1), got {self.hysteresis!r}")
        if not (math.isfinite(self.reach_margin_m) and self.reach_margin_m >= 0.0):
            raise GoalSelectionError(f"reach margin must be >= 0 m, got {self.reach_margin_m!r}")

    @property
    def is_argmax(self) -> bool:
        return self.blur_sigma_px == 0.0 and not self.reachable and self.hysteresis == 0.0 and not self.subpixel

    def describe(self) -> str:
        if self.is_argmax:
            return "argmax"
        parts = ([f"blur {self.blur_sigma_px:g} px"] if self.blur_sigma_px else []) \
            + (["reachable"] if self.reachable else []) \
            + ([f"hysteresis {self.hysteresis:g}"] if self.hysteresis else [])
        refined = ", refined to a sub-pixel peak" if self.subpixel else ""
        return ("argmax after " + ", ".join(parts) if parts else "argmax") + refined


ARGMAX = GoalSelection()


def gaussian_blur(heatmap: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """heatmap (B, H, W) smoothed by a separable Gaussian of sigma_px (3-sigma support),
    edges replicated; sigma 0 returns it unchanged."""
    if sigma_px <= 0.0:
        return heatmap
    radius = max(1, int(math.ceil(3.0 * sigma_px)))
    x = torch.arange(-radius, radius + 1, dtype=heatmap.dtype, device=heatmap.device)
    kernel = torch.exp(-0.5 * (x / sigma_px) ** 2)
    kernel = kernel / kernel.sum()
    image = F.pad(heatmap[:, None], (radius, radius, radius, radius), mode="replicate")
    image = F.conv2d(image, kernel.view(1, 1, 1, -1))
    image = F.conv2d(image, kernel.view(1, 1, -1, 1))
    return image[:, 0]


def reach_band_m(speed: float, margin_m: float, limits: TrackerLimits = TrackerLimits(),
                 horizon_s: float = HORIZON_S) -> tuple[float, float]:
    """The distances (near, far) the ego can cover in `horizon_s` from `speed` within the
    tracker's limits (braking to a stop, accelerating all the way), widened by margin_m."""
    stop_s = speed / limits.max_brake_mps2
    near = speed * stop_s / 2.0 if stop_s < horizon_s else speed * horizon_s - limits.max_brake_mps2 * horizon_s**2 / 2.0
    far = speed * horizon_s + limits.max_accel_mps2 * horizon_s**2 / 2.0
    return max(near - margin_m, 0.0), far + margin_m


def reachable_mask(distance_m: torch.Tensor, speed: torch.Tensor, margin_m: float) -> torch.Tensor:
    """(B, H, W) bool: the pixels whose distance from the ego (H, W) lies in each row's reach band."""
    bands = torch.tensor([reach_band_m(float(v), margin_m) for v in speed.reshape(-1)], dtype=distance_m.dtype)
    return (distance_m[None] >= bands[:, 0, None, None]) & (distance_m[None] <= bands[:, 1, None, None])


def keep_previous(scores: torch.Tensor, best_px: torch.Tensor, previous_px: torch.Tensor | None,
                  hysteresis: float) -> torch.Tensor:
    """The goal pixels (B, 2): last step's goal (previous_px (B, 2) float, NaN where none) where
    its score in `scores` (B, H, W) is at least (1 - hysteresis) of the best, else `best_px`."""
    if previous_px is None or hysteresis <= 0.0:
        return best_px
    h, w = scores.shape[1:]
    out = best_px.clone()
    for b in range(len(out)):
        prev = previous_px[b]
        if not torch.isfinite(prev).all():
            continue
        r, c = int(round(float(prev[0]))), int(round(float(prev[1])))
        if not (0 <= r < h and 0 <= c < w):
            continue
        best = scores[b, int(best_px[b, 0]), int(best_px[b, 1])]
        if torch.isfinite(scores[b, r, c]) and scores[b, r, c] >= (1.0 - hysteresis) * best:
            out[b] = torch.tensor([r, c], dtype=out.dtype)
    return out


def subpixel_peak(heatmap: torch.Tensor, goal_px: torch.Tensor) -> torch.Tensor:
    """goal_px (B, 2) pixels (row, col) of local maxima of heatmap (B, H, W), each moved to the
    vertex of the parabola through its value and its two neighbours along each axis, by at most
    half a pixel; an axis at the image's edge or without a concave neighbourhood is kept."""
    out = goal_px.to(heatmap.dtype).clone()
    h, w = heatmap.shape[1:]
    for b in range(len(out)):
        r, c = int(round(float(goal_px[b, 0]))), int(round(float(goal_px[b, 1])))
        for axis, (size, at) in enumerate(((h, r), (w, c))):
            if not 0 < at < size - 1:
                continue
            line = heatmap[b, at - 1:at + 2, c] if axis == 0 else heatmap[b, r, at - 1:at + 2]
            before, peak, after = (float(v) for v in line)
            curvature = before - 2.0 * peak + after
            if curvature < 0.0:
                out[b, axis] = at + max(-0.5, min(0.5, 0.5 * (before - after) / curvature))
    return out
