"""The colours and colour maps both viewers (Rerun, viser), `heatviz export` and `heatviz inspect`
use, so a heatmap, a plan or an agent looks the same wherever it is drawn. Heatmaps are viridis
(perceptual, readable by colour-blind users); signed differences are blue-white-red."""

from __future__ import annotations

import cv2
import numpy as np

from planner_core.world.scene import AgentKind, LightState

HEATMAP_COLORMAP = "viridis"  # the name matplotlib and Rerun know it by

AGENT_COLOURS = {
    AgentKind.VEHICLE: (70, 140, 230),
    AgentKind.PEDESTRIAN: (240, 170, 40),
    AgentKind.CYCLIST: (60, 200, 160),
    AgentKind.STATIC: (150, 150, 150),
    AgentKind.UNKNOWN: (200, 80, 200),
}
LIGHT_COLOURS = {LightState.UNKNOWN: (120, 120, 120), LightState.RED: (230, 40, 40),
                 LightState.YELLOW: (240, 200, 30), LightState.GREEN: (40, 200, 70)}
PLAN_COLOUR = (255, 80, 200)
LOG_FUTURE_COLOUR = (255, 255, 255)
EGO_COLOURS = [(255, 80, 200), (255, 140, 0), (0, 220, 255), (170, 255, 60)]
BEV_GOAL_COLOUR = (255, 255, 255)
BEV_MODES_COLOUR = (255, 200, 0)
MAP_LAYER_COLOURS = {"drivable_area": (90, 90, 90), "lane_boundaries": (200, 200, 200),
                     "lane_centrelines": (110, 110, 160), "crosswalks": (230, 230, 230), "route": (60, 200, 255)}


def _viridis_levels() -> np.ndarray:
    """(256, 3) uint8 RGB: OpenCV's viridis at each of the 256 levels."""
    bgr = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], cv2.COLORMAP_VIRIDIS)[0]
    return np.ascontiguousarray(bgr[:, ::-1])


VIRIDIS_LEVELS = _viridis_levels()
_VIRIDIS_RGBA = np.concatenate([VIRIDIS_LEVELS, np.zeros((256, 1), np.uint8)], 1)  # alpha set per pixel


def _levels(values: np.ndarray, vmax: float = 1.0) -> np.ndarray:
    scaled = np.clip(np.asarray(values, dtype=np.float32) / vmax, 0.0, 1.0)
    return np.round(scaled * 255).astype(np.uint8)


def viridis_rgb(values: np.ndarray, vmax: float = 1.0) -> np.ndarray:
    """(H, W) values in [0, vmax] -> (H, W, 3) uint8 RGB, perceptual (viridis) colour map."""
    return VIRIDIS_LEVELS.take(_levels(values, vmax), axis=0)


def heatmap_overlay(values: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """(H, W) values in [0, 1] -> (H, W, 4) uint8 RGBA: viridis colour, alpha the squared value, so
    the raster shows through where the heatmap is cold and the modes stand out; with `region`
    (H, W) bool, clear outside it."""
    alpha = np.round(np.clip(values, 0.0, 1.0) ** 2 * 255).astype(np.uint8)
    if region is not None:
        alpha *= region
    rgba = _VIRIDIS_RGBA.take(_levels(values), axis=0)
    rgba.view(np.uint32)[..., 0] *= alpha != 0  # one value for every clear pixel: compresses to nothing
    rgba[..., 3] = alpha
    return rgba


def diverging_rgb(values: np.ndarray) -> np.ndarray:
    """(H, W) values in [-1, 1] -> (H, W, 3) uint8 RGB: blue below zero, white at zero, red above."""
    v = np.clip(np.asarray(values, dtype=np.float32), -1.0, 1.0)[..., None]
    white, red, blue = np.float32([255, 255, 255]), np.float32([200, 30, 40]), np.float32([40, 80, 200])
    rgb = np.where(v >= 0, white + v * (red - white), white - v * (blue - white))
    return np.round(rgb).astype(np.uint8)
