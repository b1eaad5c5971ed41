"""Frames of a clip, drawn with OpenCV from ExportSteps: (H, W, 3) uint8 RGB, H and W even.

--view bev: one planner's raster composite with the heatmap overlay blended in as the Rerun
viewer shows it, the log future, the plan, the top-k modes and the goal, at the sink's colours and
line widths, BEV_SCALE screen pixels a raster pixel, under a header naming planner, scene and
step. --view compare: those tiles side by side. --view world: top-down in the world frame (+x
right, +y up), WORLD_SPAN_M across, following the first planner's ego.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from heatviz.export.layers import BevLayers, ExportStep, View, WorldBoxes
from heatviz.palette import (
    BEV_GOAL_COLOUR,
    BEV_MODES_COLOUR,
    LOG_FUTURE_COLOUR,
    MAP_LAYER_COLOURS,
    PLAN_COLOUR,
    viridis_rgb,
)

BEV_SCALE = 4  # screen pixels per raster pixel: 128 px rasters become 512 px tiles
HEADER_PX = 28  # the label strip above each tile
GAP_PX = 4  # between the tiles of --view compare
WORLD_SIZE_PX = 640  # --view world: square, WORLD_SPAN_M across
WORLD_SPAN_M = 80.0
BACKGROUND = (24, 24, 24)
HEADER_BACKGROUND = (40, 40, 46)
TEXT_COLOUR = (235, 235, 235)
DRIVABLE_FILL = (58, 58, 62)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SHIFT = 4  # OpenCV's fixed-point bits: points drawn at 1/16 px


def _fixed(points: np.ndarray) -> np.ndarray:
    """(..., 2) float pixel positions -> int32 at OpenCV's fixed-point _SHIFT."""
    return np.round(np.asarray(points, np.float64) * (1 << _SHIFT)).astype(np.int32)


def _polyline(image: np.ndarray, points: np.ndarray | None, colour, thickness: int, closed: bool = False) -> None:
    if points is None or len(points) < 2 or not np.isfinite(points).all():
        return
    cv2.polylines(image, [_fixed(points)], closed, colour, thickness, cv2.LINE_AA, _SHIFT)


def _disc(image: np.ndarray, centre: np.ndarray, radius: float, colour, outline=None) -> None:
    if not np.isfinite(centre).all():
        return
    c = tuple(int(v) for v in _fixed(centre))
    r = round(radius * (1 << _SHIFT))
    cv2.circle(image, c, r, colour, -1, cv2.LINE_AA, _SHIFT)
    if outline is not None:
        cv2.circle(image, c, r, outline, 1, cv2.LINE_AA, _SHIFT)


def _label(image: np.ndarray, text: str, origin: tuple[int, int], scale: float = 0.42) -> None:
    """`text` on a dark box whose lower left corner is at `origin` (x, y)."""
    (w, h), base = cv2.getTextSize(text, _FONT, scale, 1)
    x, y = origin
    cv2.rectangle(image, (x - 2, y - h - 3), (x + w + 2, y + base - 1), HEADER_BACKGROUND, -1)
    cv2.putText(image, text, (x, y - 1), _FONT, scale, TEXT_COLOUR, 1, cv2.LINE_AA)


def _header(width: int, text: str, chips: Sequence[tuple[str, tuple[int, int, int]]] = ()) -> np.ndarray:
    """A HEADER_PX strip: `text` on the left, then a coloured chip and name per `chips` entry."""
    strip = np.empty((HEADER_PX, width, 3), np.uint8)
    strip[:] = HEADER_BACKGROUND
    cv2.putText(strip, text, (8, HEADER_PX - 9), _FONT, 0.5, TEXT_COLOUR, 1, cv2.LINE_AA)
    x = 16 + cv2.getTextSize(text, _FONT, 0.5, 1)[0][0]
    for name, colour in chips:
        cv2.rectangle(strip, (x, 8), (x + 12, HEADER_PX - 8), colour, -1)
        cv2.putText(strip, name, (x + 17, HEADER_PX - 9), _FONT, 0.5, TEXT_COLOUR, 1, cv2.LINE_AA)
        x += 30 + cv2.getTextSize(name, _FONT, 0.5, 1)[0][0]
    return strip


def _step_text(scene_id: str, step: ExportStep) -> str:
    # OpenCV's Hershey fonts draw ASCII only
    return f"{scene_id}   step {step.t}   {step.time_s:.1f} s"


COLOUR_BAR_PX = (160, 8)  # (width, height) of the heatmap's colour bar in screen pixels
COLOUR_BAR_ORIGIN = (8, 22)  # its top-left corner, below the labels of its ends


def colour_bar(low: float, high: float, width: int = COLOUR_BAR_PX[0], height: int = COLOUR_BAR_PX[1]) -> np.ndarray:
    """(height, width, 3) uint8: viridis from the colour of `low` to that of `high` (values on
    the heatmap's 0-1 scale), as the Rerun sink's colour bar shows the range the overlay holds."""
    values = np.clip(np.linspace(low, high, width), 0.0, 1.0)
    return np.repeat(viridis_rgb(values[None]), height, axis=0)


def _draw_colour_bar(image: np.ndarray, value_range: tuple[float, float]) -> None:
    """The heatmap's colour bar at COLOUR_BAR_ORIGIN with its ends labelled above it."""
    low, high = value_range
    x, y = COLOUR_BAR_ORIGIN
    width, height = COLOUR_BAR_PX
    if image.shape[1] < x + width + 8 or image.shape[0] < y + height:
        return
    image[y:y + height, x:x + width] = colour_bar(low, high, width, height)
    cv2.rectangle(image, (x - 1, y - 1), (x + width, y + height), TEXT_COLOUR, 1)
    _label(image, f"{low:.2f}", (x, y - 4), 0.38)
    text = f"{high:.2f}"
    _label(image, text, (x + width - cv2.getTextSize(text, _FONT, 0.38, 1)[0][0], y - 4), 0.38)


def bev_picture(layers: BevLayers, scale: int = BEV_SCALE) -> np.ndarray:
    """(H * scale, W * scale, 3) uint8 RGB: the raster composite with the heatmap overlay blended
    in (its alpha times heatmap_opacity, as the viewer draws it), then the log future, the plan,
    the top-k modes and the goal with its label, at the sink's line widths and colours, and the
    heatmap's colour bar over the range its overlay shows."""
    h, w = layers.shape
    base = layers.composite.astype(np.float32) if layers.composite is not None else np.full((h, w, 3), BACKGROUND,
                                                                                             np.float32)
    if layers.heatmap_rgba is not None and layers.heatmap_rgba.shape[:2] == (h, w):
        alpha = layers.heatmap_rgba[..., 3:].astype(np.float32) / 255.0 * layers.heatmap_opacity
        base = base * (1.0 - alpha) + layers.heatmap_rgba[..., :3].astype(np.float32) * alpha
    image = cv2.resize(np.round(base).astype(np.uint8), (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    to_screen = lambda uv: (np.asarray(uv, np.float64) + 0.5) * scale - 0.5  # raster pixel centres
    if layers.log_future_uv is not None:  # Rerun radii in raster pixels: 0.4 and 0.6
        _polyline(image, to_screen(layers.log_future_uv), LOG_FUTURE_COLOUR, max(1, round(0.8 * scale)))
    if layers.plan_uv is not None:
        _polyline(image, to_screen(layers.plan_uv), PLAN_COLOUR, max(1, round(1.2 * scale)))
    for mode in layers.modes_uv:
        _disc(image, to_screen(mode), 1.0 * scale, BEV_MODES_COLOUR, (0, 0, 0))
    if layers.goal_uv is not None:
        goal = to_screen(layers.goal_uv)
        _disc(image, goal, 1.5 * scale, BEV_GOAL_COLOUR, (0, 0, 0))
        if layers.goal_text and np.isfinite(goal).all():
            _label(image, layers.goal_text, (int(goal[0] + 2.5 * scale), int(goal[1] - 2.5 * scale)))
    if layers.heatmap_range is not None:
        _draw_colour_bar(image, layers.heatmap_range)
    return image


def render_bev(layers: BevLayers, scene_id: str, step: ExportStep, scale: int = BEV_SCALE) -> np.ndarray:
    """One planner's BEV tile under a header naming the planner, the scene and the step."""
    picture = bev_picture(layers, scale)
    header = _header(picture.shape[1], f"{layers.planner}   {_step_text(scene_id, step)}")
    return np.concatenate([header, picture])


def render_compare(step: ExportStep, scene_id: str, scale: int = BEV_SCALE) -> np.ndarray:
    """The planners' BEV tiles side by side, GAP_PX apart, each under its own header."""
    tiles = [render_bev(layers, scene_id, step, scale) for layers in step.bev]
    height = max(tile.shape[0] for tile in tiles)
    parts = []
    for k, tile in enumerate(tiles):
        if tile.shape[0] < height:  # planners trained on other raster sizes
            tile = np.concatenate([tile, np.full((height - tile.shape[0], tile.shape[1], 3), BACKGROUND, np.uint8)])
        if k:
            parts.append(np.full((height, GAP_PX, 3), BACKGROUND, np.uint8))
        parts.append(tile)
    return np.concatenate(parts, 1)


def _box_corners(boxes: WorldBoxes) -> np.ndarray:
    """(N, 4, 2) world corners of oriented boxes."""
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], np.float64)
    local = signs[None] * boxes.half_sizes[:, None, :]  # (N, 4, 2)
    x = local[..., 0] * c[:, None] - local[..., 1] * s[:, None]
    y = local[..., 0] * s[:, None] + local[..., 1] * c[:, None]
    return np.stack([x, y], -1) + boxes.centres[:, None, :]


def render_world(world_map: dict[str, list[np.ndarray]], step: ExportStep, scene_id: str,
                 size_px: int = WORLD_SIZE_PX, span_m: float = WORLD_SPAN_M) -> np.ndarray:
    """Top-down, in the world frame (+x right, +y up), span_m across, centred on the first
    planner's ego: drivable area filled, lane boundaries, centrelines, crosswalks, the route,
    stop lines in their light's colour, the agents, every planner's ego (in its colour) and
    plan, and the logged ego's 2 s future in white."""
    world = step.world
    image = np.empty((size_px, size_px, 3), np.uint8)
    image[:] = BACKGROUND
    px_per_m = size_px / span_m
    cx, cy = world.egos[0].pose[:2] if world.egos else (0.0, 0.0)
    half = (size_px - 1) / 2

    def screen(points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, np.float64)
        return np.stack([half + (p[..., 0] - cx) * px_per_m, half - (p[..., 1] - cy) * px_per_m], -1)

    def width(radius_m: float) -> int:  # the sink's 3D line radii
        return max(1, round(2 * radius_m * px_per_m))

    drivable = world_map.get("drivable_area", [])
    if drivable:
        cv2.fillPoly(image, [_fixed(screen(p)) for p in drivable], DRIVABLE_FILL, cv2.LINE_AA, _SHIFT)
    for layer, radius in (("drivable_area", 0.08), ("lane_boundaries", 0.05), ("lane_centrelines", 0.03),
                          ("crosswalks", 0.1), ("route", 0.15)):
        for line in world_map.get(layer, []):
            _polyline(image, screen(line), MAP_LAYER_COLOURS[layer], width(radius))
    for line, colour in zip(world.lights, world.light_colours):
        _polyline(image, screen(line), colour, width(0.25))
    corners = screen(_box_corners(world.agents)) if len(world.agents.centres) else np.zeros((0, 4, 2))
    for box, colour in zip(corners, world.agents.colours):
        cv2.fillConvexPoly(image, _fixed(box), tuple(int(v) for v in colour), cv2.LINE_AA, _SHIFT)
        cv2.polylines(image, [_fixed(box)], True, (15, 15, 15), 1, cv2.LINE_AA, _SHIFT)
    _polyline(image, screen(world.log_future) if world.log_future is not None else None, LOG_FUTURE_COLOUR,
              width(0.08))
    for ego in world.egos:
        if ego.plan is not None:
            _polyline(image, screen(ego.plan), ego.colour, width(0.12))
    for ego in world.egos:
        x, y, yaw = ego.pose
        box = WorldBoxes(np.array([[x, y]]), np.array([ego.half_size]), np.array([yaw]), np.zeros((1, 3), np.uint8))
        outline = _fixed(screen(_box_corners(box)[0]))
        cv2.fillConvexPoly(image, outline, ego.colour, cv2.LINE_AA, _SHIFT)
        cv2.polylines(image, [outline], True, (255, 255, 255), 1, cv2.LINE_AA, _SHIFT)
        front = _fixed(screen(_box_corners(box)[0][:2]))  # the front edge, marked so heading shows
        cv2.polylines(image, [front], False, (255, 255, 255), 2, cv2.LINE_AA, _SHIFT)
    chips = [(ego.planner, ego.colour) for ego in world.egos]
    header = _header(size_px, f"{_step_text(scene_id, step)}   world, north up, {span_m:g} m", chips)
    return np.concatenate([header, image])


def even_sized(frame: np.ndarray) -> np.ndarray:
    """`frame` padded by a row and/or column of background to even height and width (yuv420p
    halves both for its colour planes)."""
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    out = np.empty((h + h % 2, w + w % 2, 3), np.uint8)
    out[:] = BACKGROUND
    out[:h, :w] = frame
    return out


def render_frame(view: View, step: ExportStep, scene_id: str, world_map: dict[str, list[np.ndarray]] | None = None
                 ) -> np.ndarray:
    """The clip's frame of `step`: (H, W, 3) uint8 RGB, H and W even."""
    if view is View.BEV:
        frame = render_bev(step.bev[0], scene_id, step)
    elif view is View.COMPARE:
        frame = render_compare(step, scene_id)
    else:
        frame = render_world(world_map or {}, step, scene_id)
    return even_sized(np.ascontiguousarray(frame))
