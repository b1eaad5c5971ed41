"""What a plan says about the planner's mind at one step: heatmap shape and mass, agreement with
the ground truth, and the consistency of goal and waypoints. Pure functions over arrays; a
figure that does not apply (no heatmap, no ground truth, goal outside the raster) is None.

The heatmap's figures are taken where it means something: its *goal region*, the road inside
the box the argmax searches (`PlanOutput.search_box`). Outside that box the output is never
supervised (the loss region is the box's centre patch), so a bright band there is noise the
model was not trained to suppress, and counting it made `heatmap_modes` 198 and `mass_off_road`
0.74 on a heatmap whose one peak sat on the lane. Maximum, entropy and modes are over the goal
region; the mass off the road and on agents are shares of the box's mass."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from planner_core.models.base import PlanOutput

MODE_MIN_VALUE = 0.1  # a mode is a local maximum at least this high ...
MODE_MIN_FRACTION = 0.5  # ... and at least this fraction of the heatmap's maximum
MODE_RADIUS_PX = 3  # local maxima closer than this merge into one mode
OCCUPIED_COVERAGE = 128  # agents_t0 coverage from which a pixel counts as occupied


@dataclass(frozen=True)
class PlanDiagnostics:
    heatmap_max: float | None
    heatmap_entropy_nats: float | None  # of the heatmap normalised to sum 1
    heatmap_modes: int | None
    heatmap_at_logged_goal: float | None
    goal_error_m: float | None  # chosen goal to the logged goal
    target_loss: float | None  # relaxed hourglass (or L2) against the ground truth, in its loss region
    mass_off_road: float | None  # share of the search box's heatmap mass off the drivable area
    mass_on_agents: float | None  # share of the search box's mass on cells occupied by agents now
    last_waypoint_to_goal_m: float | None
    inference_ms: float


def heatmap_entropy(heatmap: np.ndarray) -> float | None:
    """Entropy (nats) of heatmap (H, W) >= 0 normalised to a distribution; None when all zero."""
    total = float(heatmap.sum(dtype=np.float64))
    if total <= 0.0:
        return None
    p = heatmap.astype(np.float64).ravel() / total
    p = p[p > 0]
    return float(-(p * np.log(p)).sum())


def count_modes(heatmap: np.ndarray, radius_px: int = MODE_RADIUS_PX) -> int:
    """Local maxima of heatmap (H, W) within `radius_px` that reach MODE_MIN_VALUE and
    MODE_MIN_FRACTION of the maximum; a plateau counts once."""
    h = heatmap.astype(np.float32)
    peak = float(h.max(initial=0.0))
    floor = max(MODE_MIN_VALUE, MODE_MIN_FRACTION * peak)
    if peak < floor:
        return 0
    size = 2 * radius_px + 1
    local_max = (h >= cv2.dilate(h, np.ones((size, size), np.uint8))) & (h >= floor)
    count, _ = cv2.connectedComponents(local_max.astype(np.uint8))
    return count - 1  # label 0 is the background


def drawable_heatmap(plan: PlanOutput, shape: tuple[int, int] | None = None) -> np.ndarray | None:
    """The plan's heatmap when it can be shown and measured: (H, W) = `shape` (the raster's, where
    known) and finite everywhere; None otherwise (no heatmap, or a faulty one, which the
    simulator records as a planner fault)."""
    h = plan.heatmap
    if h is None:
        return None
    h = np.asarray(h)
    if h.ndim != 2 or (shape is not None and h.shape != tuple(shape)) or not np.isfinite(h).all():
        return None
    return h


def search_mask(plan: PlanOutput, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the box the plan's argmax searched (the whole image when the plan names none)."""
    mask = np.zeros(shape, bool)
    if plan.search_box is None:
        mask[:] = True
        return mask
    r0, c0, r1, c1 = plan.search_box
    mask[max(r0, 0):min(r1, shape[0]), max(c0, 0):min(c1, shape[1])] = True
    return mask


def goal_region(plan: PlanOutput, raster=None, shape: tuple[int, int] | None = None) -> np.ndarray | None:
    """(H, W) bool: where the heatmap is shown and measured, the searched box on the drivable
    area of `raster` (the box alone without a raster, or where the box holds no road); None
    when the plan has no drawable heatmap."""
    shape = shape if shape is not None else (raster.frame.config.shape if raster is not None else None)
    h = drawable_heatmap(plan, shape)
    if h is None:
        return None
    box = search_mask(plan, h.shape)
    if raster is None:
        return box
    on_road = box & (raster.channel("drivable_area") >= 128)
    return on_road if on_road.any() else box


def _inside(pixel: np.ndarray, shape: tuple[int, int]) -> tuple[int, int] | None:
    r, c = round(float(pixel[0])), round(float(pixel[1]))
    return (r, c) if 0 <= r < shape[0] and 0 <= c < shape[1] else None


def diagnose(plan: PlanOutput, raster=None, target=None) -> PlanDiagnostics:
    """Diagnostics of `plan` at one step; `raster` (planner_core.bev.raster.Raster) gives the road
    and the agents, `target` (planner_core.bev.targets.Target) the ground truth."""
    shape = raster.frame.config.shape if raster is not None else None
    if shape is None and target is not None:
        shape = target.heatmap.shape
    h = drawable_heatmap(plan, shape)
    finite = h is not None
    goal_m = plan.goal_m if plan.goal_m is not None and np.shape(plan.goal_m) == (2,) else None
    last_to_goal = None
    if goal_m is not None and np.isfinite(plan.waypoints).all():
        last_to_goal = float(np.hypot(*(plan.waypoints[-1, :2] - goal_m)))
    goal_error = None
    if goal_m is not None and target is not None:
        goal_error = float(np.hypot(*(np.asarray(goal_m) - target.goal_ego_m)))
    at_goal = loss = off_road = on_agents = None
    if finite and target is not None:
        pixel = _inside(target.goal_px, h.shape)
        at_goal = float(h[pixel]) if pixel is not None else None
        region = target.patch_mask
        loss = float((target.loss_weight * (h - target.heatmap) ** 2)[region].mean())
    region = goal_region(plan, raster, h.shape) if finite else None
    in_region = np.where(region, h, 0.0).astype(np.float32) if finite else None
    if finite and raster is not None:
        box = search_mask(plan, h.shape)
        total = float(h[box].sum(dtype=np.float64))
        if total > 0:
            road = raster.channel("drivable_area") >= 128
            occupied = raster.channel("agents_t0") >= OCCUPIED_COVERAGE
            off_road = float(h[box & ~road].sum(dtype=np.float64) / total) if road.any() else None
            on_agents = float(h[box & occupied].sum(dtype=np.float64) / total)
    return PlanDiagnostics(
        heatmap_max=float(h[region].max()) if finite else None,
        heatmap_entropy_nats=heatmap_entropy(h[region]) if finite else None,
        heatmap_modes=count_modes(in_region) if finite else None,
        heatmap_at_logged_goal=at_goal,
        goal_error_m=goal_error,
        target_loss=loss,
        mass_off_road=off_road,
        mass_on_agents=on_agents,
        last_waypoint_to_goal_m=last_to_goal,
        inference_ms=1e3 * plan.inference_s,
    )
