"""Rerun entities and timelines for closed-loop replays (the layout: heatviz.blueprint).

Entity layout (one subtree per planner, so planners compare side by side in one recording):
  world/map/...                 static vector map, logged once
  world/agents                  the other agents as 3D boxes, per frame (world/<planner>/agents
                                when they react to that planner's ego: --agents reactive)
  world/lights                  stop lines coloured by their light's state, per frame
  world/<planner>/ego           that planner's ego box; /plan and /log_future as 3D lines
  <planner>/bev/raster          composite colour image of what the planner saw
  <planner>/bev/channels/<name> every raster channel (with --channels all)
  <planner>/bev/plan, /log_future  2D lines in raster pixels
  <planner>/bev/heatmap         the predicted heatmap as a colour overlay on its goal region (the road in
                                the box the argmax searched; transparent elsewhere), /goal (value on
                                hover), /goal/label (the label, set off the modes and agents), /modes
                                (top-k, scores on hover)
  <planner>/bev/heatmap_band    the same overlay on the rest of the raster, the unsupervised band around
                                the goal region, 32 levels (the blueprint hides it; shown, it completes
                                bev/heatmap to the whole heatmap)
  <planner>/<view>/legend/<layer>  colour bar of a colour-mapped layer (bev: heatmap, cost_map; pred:
                                heatmap, cost_map; gt: heatmap, difference): segments, and /range, its
                                ends labelled with the shown values (AnyValues low, high)
  <planner>/pred/heatmap        the predicted heatmap's values in the box the argmax searched, the loss
                                region (16-bit, exact to 2e-5; hover shows them), 0 outside
  <planner>/bev/cost_map        M1's cost map as a colour overlay (viridis over its range)
  <planner>/pred/cost_map       its values (int16, meter = the scale: hover shows the cost)
  <planner>/bev/candidates      M1's candidate trajectories in raster pixels (cost on hover), /chosen the
                                cheapest, the plan (AnyValues index, cost)
  <planner>/gt/difference       predicted minus ground-truth heatmap (blue below, red above) on the loss
                                region, 255 levels over [-1, 1] (DIFFERENCE_CLASSES; hover shows the
                                difference), a clear class outside
  <planner>/gt/heatmap, /positive, /negative, /loss_weight  the ground truth and its parts on the
                                loss region, as 16-bit values like pred/heatmap (0 outside); /road_mask,
                                /patch (loss region box), /goal, /sigma_px; with --targets M3 /red_zone
                                (255 where the target is 0 beyond a red light's stop line)
  compare/heatmap_difference    with several heatmap planners: the first's heatmap minus the second's
  <planner>/metrics/<name>      scalars
  <planner>/events              text log
  <planner>/events/failures     each failure of the verdict at its step: ERROR text, a red marker
                                plotted at 0 (heatviz.blueprint puts it in every metric plot)
Timelines: `step` (sequence: the log step index t) and `time` (duration: t x dt, the scene's clock;
step 59 = 5.9 s), one clock for every message, event and timeline.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr

from heatviz.blueprint import FAILURES
from heatviz.palette import (
    AGENT_COLOURS,
    BEV_GOAL_COLOUR,
    BEV_MODES_COLOUR,
    LIGHT_COLOURS,
    LOG_FUTURE_COLOUR,
    MAP_LAYER_COLOURS,
    PLAN_COLOUR,
    VIRIDIS_LEVELS,
    diverging_rgb,
    heatmap_overlay,
    viridis_rgb,
)
from heatviz.rerun_columns import (
    RowLog,
    RowTemplate,
    log_pixels,
    log_scalar,
    packed_colours,
    points_row,
    strips_row,
)
from heatviz.step_view import StepView
from planner_core.metrics import Event, EventLevel
from planner_core.models.plan_diagnostics import goal_region
from planner_core.simulation.loop import StepRecord
from planner_core.world.scene import AgentKind, LightState, MapData, Scene

GROUND_Z = 0.0
MAP_Z = 0.02

AGENT_HEIGHTS_M = {AgentKind.VEHICLE: 1.6, AgentKind.PEDESTRIAN: 1.8, AgentKind.CYCLIST: 1.7,
                   AgentKind.STATIC: 1.0, AgentKind.UNKNOWN: 1.5}


class ChannelMode(enum.Enum):
    """Which raster images each step logs: the composite only, every channel too, or none."""

    COMPOSITE = "composite"
    ALL = "all"
    NONE = "none"


@dataclass(frozen=True)
class SinkConfig:
    """channels: which raster images each step logs; process: build and encode the recording in
    a logging process of its own (heatviz.log_worker; where the system can fork), off the
    replay's core."""

    channels: ChannelMode = ChannelMode.ALL
    process: bool = True


def log_image(rec: RowLog, entity: str, image: np.ndarray) -> None:
    """A raw image: the recording's chunk compression packs these mostly flat rasters as small
    as PNG would, at a fraction of the encoding time."""
    log_pixels(rec, entity, rr.Image, image)


VALUE_SCALE = 65535  # [0, 1] values as uint16: exact to 1 / 131070, half the bytes of float32


def log_values(rec: RowLog, entity: str, values: np.ndarray) -> None:
    """(H, W) values in [0, 1] as a 16-bit image the viewer colour-maps (viridis) and whose hover
    shows the value itself (meter = VALUE_SCALE), so scalars can be recomputed from the recording."""
    quantised = np.round(np.clip(values, 0.0, 1.0) * VALUE_SCALE).astype(np.uint16)
    log_pixels(rec, entity, rr.DepthImage, quantised, meter=VALUE_SCALE, colormap="viridis",
               depth_range=(0.0, float(VALUE_SCALE)))  # raw units


def decode_values(buffer: np.ndarray) -> np.ndarray:
    """Inverse of log_values's quantisation: uint16 -> float32 in [0, 1]."""
    return np.asarray(buffer, dtype=np.float32) / VALUE_SCALE


def _yaw_quaternions(yaw: np.ndarray) -> np.ndarray:
    """(N, 4) xyzw quaternions of rotations about +z."""
    half = np.asarray(yaw, dtype=np.float64) / 2.0
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], -1)


def _with_z(points: np.ndarray, z: float) -> np.ndarray:
    return np.concatenate([points, np.full(points.shape[:-1] + (1,), z)], -1)


def _closed(polygon: np.ndarray) -> np.ndarray:
    return np.concatenate([polygon, polygon[:1]])


STEP_TIMELINE = "step"  # sequence: the log step index t, the number every message and event names
TIME_TIMELINE = "time"  # duration: t x dt on the scene's clock (step 59 = 5.9 s)


def time_at(rec: RowLog, step: int, dt: float) -> None:
    """Both timelines at log step `step` of a scene whose steps last `dt` seconds."""
    rec.set_time(STEP_TIMELINE, sequence=step)
    rec.set_time(TIME_TIMELINE, duration=step * dt)




def map_lines(map_data: MapData, scene: Scene | None = None) -> dict[str, list[np.ndarray]]:
    """The vector map as (P, 2) world polylines by layer (the entity names under world/map, keys
    of MAP_LAYER_COLOURS; closed polygons repeat their first point), the route of `scene` too;
    layers with nothing to draw are left out."""
    layers: dict[str, list[np.ndarray]] = {}
    if not map_data.is_empty:
        if map_data.drivable_areas:
            layers["drivable_area"] = [_closed(p) for p in map_data.drivable_areas]
        if map_data.lanes:
            layers["lane_boundaries"] = [b for lane in map_data.lanes for b in (lane.left_boundary, lane.right_boundary)]
            layers["lane_centrelines"] = [lane.centreline for lane in map_data.lanes]
        if map_data.crosswalks:
            layers["crosswalks"] = [_closed(p) for p in map_data.crosswalks]
    if scene is not None and scene.route is not None:
        layers["route"] = [scene.route.polyline]
    return layers


def log_map(rec: RowLog, map_data: MapData) -> None:
    """The vector map, static, under world/map."""
    layers = map_lines(map_data)
    colours = MAP_LAYER_COLOURS
    if "drivable_area" in layers:
        rec.log("world/map/drivable_area", rr.LineStrips3D(
            [_with_z(p, MAP_Z) for p in layers["drivable_area"]], colors=colours["drivable_area"], radii=0.08),
            static=True)
    if "lane_boundaries" in layers:
        rec.log("world/map/lane_boundaries", rr.LineStrips3D(
            [_with_z(b, MAP_Z) for b in layers["lane_boundaries"]],
            colors=colours["lane_boundaries"], radii=0.05), static=True)
        rec.log("world/map/lane_centrelines", rr.LineStrips3D(
            [_with_z(c, MAP_Z) for c in layers["lane_centrelines"]],
            colors=colours["lane_centrelines"], radii=0.03, labels=[str(lane.id) for lane in map_data.lanes],
            show_labels=False), static=True)
    if "crosswalks" in layers:
        rec.log("world/map/crosswalks", rr.LineStrips3D(
            [_with_z(p, MAP_Z) for p in layers["crosswalks"]], colors=colours["crosswalks"], radii=0.1),
            static=True)


def log_route(rec: RowLog, scene: Scene) -> None:
    if scene.route is not None:
        rec.log("world/map/route", rr.LineStrips3D([_with_z(scene.route.polyline, MAP_Z + 0.01)],
                                                   colors=MAP_LAYER_COLOURS["route"], radii=0.15), static=True)


def light_lines(scene: Scene, t: int) -> tuple[list[np.ndarray], list[tuple[int, int, int]]]:
    """The light-controlled stop lines as (P, 2) world polylines and the colour of their light's
    state at step t."""
    stops = [s for s in scene.map.stop_lines if s.light_id is not None]
    states = scene.light_states[t] if stops else None
    return [s.points for s in stops], [LIGHT_COLOURS[LightState(int(states[s.light_id]))] for s in stops]


def log_lights(rec: RowLog, scene: Scene, t: int) -> None:
    """Stop lines coloured by the state of their light at step t."""
    lines, colours = light_lines(scene, t)
    if not lines:
        return
    rec.log("world/lights", rr.LineStrips3D([_with_z(p, MAP_Z + 0.02) for p in lines], colors=colours, radii=0.25))


@dataclass(frozen=True)
class AgentBoxes:
    """The agents valid at one step, all (N, ...): centre (x, y) in the world, half length and
    width, yaw, kind, track id."""

    centres: np.ndarray  # (N, 2)
    half_sizes: np.ndarray  # (N, 2)
    yaw: np.ndarray  # (N,)
    kinds: tuple[AgentKind, ...]
    track_ids: np.ndarray  # (N,)

    @property
    def colours(self) -> list[tuple[int, int, int]]:
        return [AGENT_COLOURS[k] for k in self.kinds]


def agent_boxes(scene: Scene, t: int, rows=None) -> AgentBoxes:
    """The agents valid at step t: the log's, or `rows` (AgentStates, the simulated agents of a
    reactive run)."""
    a = scene.agents
    x, y, yaw, valid = (a.x[t], a.y[t], a.yaw[t], a.valid[t]) if rows is None else (rows.x, rows.y, rows.yaw, rows.valid)
    idx = np.flatnonzero(valid)
    return AgentBoxes(centres=np.stack([x[idx], y[idx]], -1).reshape(-1, 2),
                      half_sizes=np.stack([a.length[t, idx] / 2, a.width[t, idx] / 2], -1).reshape(-1, 2),
                      yaw=np.asarray(yaw[idx]), kinds=tuple(AgentKind(int(k)) for k in a.kind[idx]),
                      track_ids=a.track_ids[idx])


def log_agents(rec: RowLog, entity: str, scene: Scene, t: int, rows=None) -> None:
    """The agents valid at step t as 3D boxes, labelled by track id: the log's, or `rows`
    (AgentStates, the simulated agents of a reactive run)."""
    boxes = agent_boxes(scene, t, rows)
    heights = np.array([AGENT_HEIGHTS_M[k] for k in boxes.kinds])
    n = len(boxes.kinds)
    rec.log(entity, rr.Boxes3D(
        centers=np.concatenate([boxes.centres, heights[:, None] / 2], -1) if n else np.zeros((0, 3)),
        half_sizes=np.concatenate([boxes.half_sizes, heights[:, None] / 2], -1) if n else np.zeros((0, 3)),
        quaternions=_yaw_quaternions(boxes.yaw),
        colors=boxes.colours,
        labels=[str(i) for i in boxes.track_ids],
        show_labels=False,
        fill_mode=rr.components.FillMode.Solid,
    ))


def log_ego(rec: RowLog, planner: str, scene: Scene, record: StepRecord, colour) -> None:
    """The ego as a transform (so a 3D camera can track it) carrying its box."""
    e = record.ego
    rec.log(f"world/{planner}/ego", rr.Transform3D(
        translation=[e.x, e.y, 0.0], rotation_axis_angle=rr.RotationAxisAngle(axis=[0, 0, 1], radians=e.yaw)))
    rec.log(f"world/{planner}/ego", _ego_box(planner, float(scene.ego.length), float(scene.ego.width), colour).row({}))


@functools.cache
def _ego_box(planner: str, length: float, width: float, colour: tuple[int, ...]) -> RowTemplate:
    """The ego's box in its own frame: the same row at every step, converted once."""
    height = 1.6
    return RowTemplate(rr.Boxes3D(centers=[[0.0, 0.0, height / 2]], half_sizes=[[length / 2, width / 2, height / 2]],
                                  colors=[colour], labels=[planner], fill_mode=rr.components.FillMode.Solid))


def log_trajectories(rec: RowLog, planner: str, view: StepView) -> None:
    """The plan and the log's 2 s future, in the world (3D) and in raster pixels (2D)."""
    plan_world, future_world = view.plan_world, view.log_future_world
    if plan_world is None:
        return
    rec.log(f"world/{planner}/plan", strips_row([_with_z(plan_world, 0.1)], PLAN_COLOUR, 0.12))
    rec.log(f"world/{planner}/log_future", strips_row([_with_z(future_world, 0.08)], LOG_FUTURE_COLOUR, 0.08))
    if view.frame is not None:
        rec.log(f"{planner}/bev/plan", strips_row([view.frame.world_to_uv(plan_world)], PLAN_COLOUR, 0.6, 20.0))
        rec.log(f"{planner}/bev/log_future", strips_row([view.frame.world_to_uv(future_world)], LOG_FUTURE_COLOUR,
                                                        0.4, 19.0))


def log_bev(rec: RowLog, planner: str, record: StepRecord, mode: ChannelMode) -> None:
    raster = record.raster
    if raster is None or mode is ChannelMode.NONE:
        return
    log_image(rec, f"{planner}/bev/raster", raster.composite())
    if mode is ChannelMode.ALL:
        for name, channel in zip(raster.channel_names, raster.data):
            log_image(rec, f"{planner}/bev/channels/{name}", channel)


HEATMAP_OPACITY = 0.8  # on top of the alpha ramp; change it in the viewer's selection panel


def goal_label(heatmap: np.ndarray, goal_px: np.ndarray) -> str:
    """'goal 0.82': the heatmap's value at the chosen goal (row, col)."""
    row, col = np.clip(np.round(goal_px).astype(int), 0, np.array(heatmap.shape) - 1)
    return f"goal {float(heatmap[row, col]):.2f}"


def shown_heatmap(plan, raster, heatmap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The overlay the BEV shows by default, (H, W, 4) RGBA: palette.heatmap_overlay on the goal
    region (plan_diagnostics.goal_region: the road in the box the argmax searched), alpha 0
    elsewhere, where the model was never trained; and that region (H, W) bool."""
    region = goal_region(plan, raster, heatmap.shape)
    return region_overlay(heatmap, region), region


def region_overlay(heatmap: np.ndarray, region: np.ndarray) -> np.ndarray:
    """(H, W, 4) RGBA: palette.heatmap_overlay on `region` (H, W) bool, clear elsewhere."""
    return heatmap_overlay(heatmap, region)


COLOUR_LEVELS = 256
# The heatmap outside its goal region, hidden by default, is mostly the unsupervised band's noise:
# 32 steps of viridis read as well there (on the AV2 sensor log: 6.6 KB a step, 8.8 at 64 levels).
BAND_LEVELS = 32
# A layer shown on a region only (the difference to the truth, on the loss region) takes levels
# 0..254 for its values (over [-1, 1], 255 levels put 0 on one of them) and OUTSIDE, a clear
# class, for the rest, which compresses to nothing.
REGION_LEVELS = 255
OUTSIDE = REGION_LEVELS


def colour_map_classes(alpha: np.ndarray, labels: list[str] | None = None,
                       rgb: np.ndarray | None = None, outside: str | None = None) -> rr.AnnotationContext:
    """Class i of len(alpha) levels = `rgb`[i] (default viridis at i / (levels - 1)) with
    `alpha`[i] (uint8): the colour map of a layer logged as a segmentation image of levels
    (levels_image); with `outside`, one more class after them, clear, labelled `outside` (what a
    hover over a pixel outside the layer's region says)."""
    levels = len(alpha)
    rgb = viridis_rgb(np.linspace(0.0, 1.0, levels)[None])[0] if rgb is None else rgb
    classes = [rr.ClassDescription(info=rr.AnnotationInfo(
        id=i, label=labels[i] if labels else None, color=(*map(int, rgb[i]), int(alpha[i]))))
        for i in range(levels)]
    if outside is not None:
        classes.append(rr.ClassDescription(info=rr.AnnotationInfo(id=levels, label=outside, color=(0, 0, 0, 0))))
    return rr.AnnotationContext(classes)


_BAND = np.linspace(0.0, 1.0, BAND_LEVELS)
# the band's overlay as classes: alpha the squared value, as palette.heatmap_overlay; hover shows the value
BAND_CLASSES = colour_map_classes(np.round(_BAND ** 2 * 255), [f"{v:.2f}" for v in _BAND])
COST_MAP_CLASSES = colour_map_classes(np.full(COLOUR_LEVELS, 255))
_SIGNED = np.linspace(-1.0, 1.0, REGION_LEVELS)
DIFFERENCE_CLASSES = colour_map_classes(np.full(REGION_LEVELS, 255), [f"{v:+.2f}" for v in _SIGNED],
                                        diverging_rgb(_SIGNED[None])[0], outside="outside the loss region")


def levels_image(values: np.ndarray, low: float, high: float, levels: int = COLOUR_LEVELS,
                 outside: np.ndarray | None = None) -> np.ndarray:
    """(H, W) values -> uint8 levels 0..levels - 1 over [low, high]: a colour-mapped layer as a
    segmentation image, a quarter of the bytes of its RGBA overlay and as compressible as the
    values are smooth (the whole heatmap's unsupervised band and M1's cost map are not); with
    `outside` (H, W) bool, level `levels` there (the clear class of colour_map_classes)."""
    span = high - low if high > low else 1.0
    scaled = np.clip((np.asarray(values, np.float32) - low) / span, 0.0, 1.0)
    image = np.round(scaled * (levels - 1)).astype(np.uint8)
    if outside is not None:
        image[outside] = levels
    return image


LABEL_GAP_PX = 2.0  # between a point and its label's box
LABEL_CHAR_PX = (3.0, 8.0)  # a label character's width and height in raster pixels at a BEV panel's zoom
AGENT_PIXEL = 128  # agents_t0 coverage from which a pixel holds an agent


def label_box(anchor_uv: np.ndarray, text: str) -> tuple[float, float, float, float]:
    """(u0, v0, u1, v1): where the viewer draws the label of a point at `anchor_uv`, centred
    under it (estimated in raster pixels)."""
    width, height = LABEL_CHAR_PX[0] * (len(text) + 1), LABEL_CHAR_PX[1]
    u, v = anchor_uv
    return u - width / 2, v, u + width / 2, v + height


def label_anchor(point_uv: np.ndarray, text: str, avoid_uv: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Where to anchor the label `text` of the point (u, v) so that its box (label_box) sits
    beside the point, above, below, left or right of it (or at a corner), inside the image, and
    covers as few of the points `avoid_uv` (K, 2) (the other modes, the agents' pixels) as
    possible; among equals, the first of above, below, right, left, then the corners."""
    _, _, half_w, h = label_box(np.zeros(2), text)
    gap = LABEL_GAP_PX
    offsets = np.array([[0, -gap - h], [0, gap], [gap + half_w, -h / 2], [-gap - half_w, -h / 2],
                        [gap + half_w, -gap - h], [-gap - half_w, -gap - h], [gap + half_w, gap],
                        [-gap - half_w, gap]])
    height, width = shape
    best, best_cost = point_uv + offsets[0], np.inf
    for anchor in point_uv + offsets:
        bu0, bv0, bu1, bv1 = label_box(anchor, text)
        if bu0 < 0 or bv0 < 0 or bu1 > width or bv1 > height:
            continue
        covered = ((avoid_uv[:, 0] >= bu0 - 1) & (avoid_uv[:, 0] <= bu1 + 1) & (avoid_uv[:, 1] >= bv0 - 1)
                   & (avoid_uv[:, 1] <= bv1 + 1)).sum() if len(avoid_uv) else 0
        if covered < best_cost:
            best, best_cost = anchor, covered
    return best


def _agent_pixels_uv(raster) -> np.ndarray:
    if raster is None or "agents_t0" not in raster.channel_names:
        return np.zeros((0, 2))
    rows, cols = np.nonzero(raster.channel("agents_t0") >= AGENT_PIXEL)
    return np.stack([cols, rows], -1).astype(np.float64)


@dataclass(frozen=True)
class ColourBar:
    """A colour bar drawn into the BEV at its top-left corner (behind the ego and off to its side,
    where nothing the planner weighs lies): a row of short line segments coloured from the colour
    map's value at `low` to its value at `high` (the range of what the layer shows at this step;
    `vmin`/`vmax` are the colour map's ends), its ends labelled with the values. Drawn as lines
    and points in raster pixels rather than as a separate image, so it needs no transform, stays
    crisp at any zoom, sits beside the data in the same view and costs a few hundred bytes. The
    viewer draws a point's label under the point, so the labels hang under the bar's ends, inside
    the image."""

    low: float
    high: float
    vmin: float = 0.0
    vmax: float = 1.0
    diverging: bool = False  # palette.diverging_rgb over [vmin, vmax] instead of viridis

    LENGTH_PX = 40.0
    SEGMENTS = 20
    LEFT_PX = 8.0  # room for half the low end's label
    TOP_PX = 3.0

    def strips(self) -> tuple[np.ndarray, np.ndarray]:
        """The bar's segments (SEGMENTS, 2, 2) as (u, v) ends and their RGB colours (SEGMENTS, 3)."""
        edges = self.LEFT_PX + np.linspace(0.0, self.LENGTH_PX, self.SEGMENTS + 1)
        ends = np.stack([edges[:-1], edges[1:]], -1)  # (SEGMENTS, 2): each segment's left and right u
        segments = np.stack([ends, np.full_like(ends, self.TOP_PX)], -1)
        return segments, self.colours()

    def colours(self) -> np.ndarray:
        """(SEGMENTS, 3) uint8 RGB: the colour map from `low` to `high`."""
        centres = np.linspace(self.low, self.high, self.SEGMENTS)
        span = self.vmax - self.vmin if self.vmax > self.vmin else 1.0
        unit = np.clip((centres - self.vmin) / span, 0.0, 1.0)
        if self.diverging:
            return diverging_rgb(unit[None] * 2 - 1)[0]
        return VIRIDIS_LEVELS[np.round(unit * 255).astype(np.intp)]

    def end_points(self) -> np.ndarray:
        """(2, 2) (u, v) of the labels of the low and the high end, just under the bar."""
        v = self.TOP_PX + 1.5
        return np.array([[self.LEFT_PX, v], [self.LEFT_PX + self.LENGTH_PX, v]])




@functools.cache
def _colour_bar_templates() -> tuple[RowTemplate, RowTemplate]:
    """The colour bar's segments and its labelled ends, built once: only colours, labels and the
    range change from row to row."""
    bar = ColourBar(0.0, 1.0)
    segments, colours = bar.strips()
    strips = RowTemplate(rr.LineStrips2D(segments, colors=colours, radii=1.2, draw_order=30.0))
    ends = RowTemplate(rr.Points2D(bar.end_points(), colors=(255, 255, 255), radii=0.3, labels=["0", "1"],
                                   show_labels=True, draw_order=30.5), rr.AnyValues(low=0.0, high=1.0))
    return strips, ends


def log_colour_bar(rec: RowLog, entity: str, bar: ColourBar) -> None:
    """`bar` at `entity` (the segments) and `entity`/range (the labelled ends; its exact range as
    AnyValues low/high)."""
    strips, ends = _colour_bar_templates()
    rec.log(entity, strips.row({"LineStrips2D:colors": packed_colours(bar.colours())}))
    rec.log(f"{entity}/range", ends.row({"Points2D:labels": pa.array([f"{bar.low:.2f}", f"{bar.high:.2f}"]),
                                         "low": pa.array([bar.low], pa.float64()),
                                         "high": pa.array([bar.high], pa.float64())}))


def log_heatmap(rec: RowLog, planner: str, view: StepView) -> None:
    """The predicted heatmap as an overlay on the raster, on its goal region (bev/heatmap: RGBA,
    palette.heatmap_overlay, clear elsewhere) and on the band around it (bev/heatmap_band,
    hidden by the blueprint; BAND_CLASSES, clear on the goal region, so the two together show
    the whole heatmap once), its colour bar over the goal region's values, its values where the
    argmax searched (pred/heatmap: the loss region, where the model was trained; 0 outside), the
    chosen goal with its label set off the modes and agents, the top-k alternatives (scores on
    hover); with a ground truth, the signed difference predicted minus ground truth on the loss
    region."""
    record, heatmap, region, searched = view.record, view.heatmap, view.goal_region, view.searched
    if heatmap is None:  # none, or a faulty one: the planner-fault event says what was wrong
        return
    base = f"{planner}/bev/heatmap"
    # RGBA, not levels (6 KB a step more on a real log): with a segmentation image here, headless
    # Chromium's software-rendered viewer had not loaded a 40-step replay after 3 minutes, twice
    log_pixels(rec, base, rr.Image, region_overlay(heatmap, region), opacity=HEATMAP_OPACITY, draw_order=5.0)
    band = levels_image(heatmap, 0.0, 1.0, BAND_LEVELS)
    band[region] = 0  # level 0 is clear
    log_pixels(rec, f"{planner}/bev/heatmap_band", rr.SegmentationImage, band, opacity=HEATMAP_OPACITY,
               draw_order=4.9)
    shown = heatmap[region]
    log_colour_bar(rec, f"{planner}/bev/legend/heatmap", ColourBar(float(shown.min()), float(shown.max())))
    log_values(rec, f"{planner}/pred/heatmap", np.where(searched, heatmap, 0.0))
    trained = heatmap[searched]
    log_colour_bar(rec, f"{planner}/pred/legend/heatmap", ColourBar(float(trained.min()), float(trained.max())))
    modes, scores, goal = view.modes_px, view.mode_scores, view.goal_px
    if goal is not None:
        row, col = goal
        label = goal_label(heatmap, goal)
        rec.log(f"{base}/goal", points_row(np.array([[col, row]]), [label], BEV_GOAL_COLOUR, 1.5, 22.0, False))
        avoid = np.concatenate([modes[:, ::-1], _agent_pixels_uv(record.raster)])
        rec.log(f"{base}/goal/label", points_row(label_anchor(np.array([col, row]), label, avoid, heatmap.shape)[None],
                                                 [label], BEV_GOAL_COLOUR, 0.01, 22.5, True))
    if len(modes):
        rec.log(f"{base}/modes", points_row(modes[:, ::-1], [f"{s:.2f}" for s in scores], BEV_MODES_COLOUR, 1.0, 21.5,
                                            False))
    target = record.target
    if target is not None and target.heatmap.shape == heatmap.shape:  # DIFFERENCE_CLASSES colours it
        difference = heatmap - target.heatmap
        log_pixels(rec, f"{planner}/gt/difference", rr.SegmentationImage,
                   levels_image(difference, -1.0, 1.0, REGION_LEVELS, ~target.patch_mask))
        compared = difference[target.patch_mask]
        log_colour_bar(rec, f"{planner}/gt/legend/difference",
                       ColourBar(float(compared.min()), float(compared.max()), -1.0, 1.0, diverging=True))


COST_MAP_OPACITY = 0.6
CANDIDATE_COLOUR = (210, 210, 210, 110)  # RGBA: many thin lines that the chosen one stands out of
CHOSEN_CANDIDATE_COLOUR = (255, 230, 0)
COST_SCALE = 32767  # int16 full scale for the largest |cost| of the step


def _cost_values_image(cost_map: np.ndarray) -> rr.DepthImage:
    """A signed cost map as int16 scaled so its largest |cost| is COST_SCALE (meter = that
    scale: hover shows the cost itself, exact to max|cost| / 32767), viridis over its range."""
    peak = float(np.abs(cost_map).max())
    meter = COST_SCALE / peak if peak > 0 else 1.0
    quantised = np.round(cost_map * meter).astype(np.int16)
    return rr.DepthImage(quantised, meter=meter, colormap="viridis",
                         depth_range=(float(quantised.min()), float(max(quantised.max(), quantised.min() + 1))))


def decode_costs(buffer: np.ndarray, meter: float) -> np.ndarray:
    """Inverse of _cost_values_image: int16 and its meter -> float32 costs."""
    return np.asarray(buffer, dtype=np.float32) / meter


def log_cost_map(rec: RowLog, planner: str, view: StepView) -> None:
    """M1's reasoning: its cost map as a colour overlay (bev/cost_map: levels over the map's range,
    cheap dark, expensive yellow; COST_MAP_CLASSES) with a colour bar and as
    values (pred/cost_map), every candidate trajectory it weighed (bev/candidates; each one's
    cost on hover) and the chosen, cheapest one (bev/candidates/chosen, labelled); nothing for a
    planner without a cost map."""
    record, raster, reasoning = view.record, view.record.raster, view.cost_map
    if reasoning is None:
        return
    cost_map = reasoning.cost_map
    low, high = float(cost_map.min()), float(cost_map.max())
    log_pixels(rec, f"{planner}/bev/cost_map", rr.SegmentationImage, levels_image(cost_map, low, high),
               opacity=COST_MAP_OPACITY, draw_order=5.0)
    rec.log(f"{planner}/pred/cost_map", _cost_values_image(cost_map))
    bar = ColourBar(low, high, low, high)
    log_colour_bar(rec, f"{planner}/bev/legend/cost_map", bar)
    log_colour_bar(rec, f"{planner}/pred/legend/cost_map", bar)
    if not len(reasoning.costs):
        return
    start = raster.frame.world_to_uv(np.array([[record.ego.x, record.ego.y]])) if raster is not None else None
    # 1/32 px is finer than the viewer draws and leaves the float's low bits zero, which compresses
    uv = reasoning.candidates_px[..., ::-1]
    if start is not None:
        uv = np.concatenate([np.broadcast_to(start, (len(uv), 1, 2)), uv], 1)
    lines = np.round(uv * 32) / 32  # one (K, P, 2) array: Rerun converts it at once, not strip by strip
    rec.log(f"{planner}/bev/candidates", rr.LineStrips2D(
        lines, colors=CANDIDATE_COLOUR, radii=0.15, draw_order=18.0,
        labels=[f"cost {c:.2f}" for c in reasoning.costs], show_labels=False))
    if 0 <= reasoning.chosen < len(lines):
        cost = reasoning.costs[reasoning.chosen]
        rec.log(f"{planner}/bev/candidates/chosen", rr.LineStrips2D(
            [lines[reasoning.chosen]], colors=CHOSEN_CANDIDATE_COLOUR, radii=0.35, draw_order=20.5,
            labels=[f"chosen, cost {cost:.2f}"], show_labels=False),
            rr.AnyValues(index=reasoning.chosen, cost=float(cost)))


COMPARE_DIFFERENCE = "compare/heatmap_difference"


def log_heatmap_difference(rec: RowLog, first: np.ndarray, second: np.ndarray) -> None:
    """The first heatmap planner's heatmap minus the second's at one frame (each in its own ego
    frame: the two drive their own closed loops)."""
    rec.log(COMPARE_DIFFERENCE, rr.Image(diverging_rgb(first - second)))


GT_GOAL_COLOUR = (255, 60, 60)


def log_target(rec: RowLog, planner: str, target) -> None:
    """The ground-truth heatmap and its parts (planner_core.bev.targets.Target) in raster pixels:
    the values on the loss region (target.patch_mask), which is all the loss compares (0 outside,
    as pred/heatmap); the road mask, the patch's box, the goal and the kernel width."""
    base, loss_region = f"{planner}/gt", target.patch_mask
    compared = target.heatmap[loss_region]
    log_values(rec, f"{base}/heatmap", np.where(loss_region, target.heatmap, 0.0))
    log_colour_bar(rec, f"{base}/legend/heatmap", ColourBar(float(compared.min()), float(compared.max())))
    for part in ("positive", "negative", "loss_weight"):
        log_values(rec, f"{base}/{part}", np.where(loss_region, getattr(target, part), 0.0))
    log_image(rec, f"{base}/road_mask", target.road_mask.astype(np.uint8) * 255)
    if target.config.stop_at_red:  # M3: where the target is 0 beyond a red light's stop line
        log_image(rec, f"{base}/red_zone", target.red_zone.astype(np.uint8) * 255)
    row0, col0, row1, col1 = target.patch
    rec.log(f"{base}/patch", rr.Boxes2D(mins=[[col0 - 0.5, row0 - 0.5]], sizes=[[col1 - col0, row1 - row0]],
                                        colors=(255, 255, 255), radii=0.3, draw_order=15.0))
    row, col = target.goal_px
    rec.log(f"{base}/goal", points_row(np.array([[col, row]]), [f"goal, sigma {target.sigma_px:g} px"], GT_GOAL_COLOUR,
                                       1.2, 21.0, False))
    log_scalar(rec, f"{base}/sigma_px", target.sigma_px)


TEXT_LOG_LEVELS = {EventLevel.INFO: rr.TextLogLevel.INFO, EventLevel.WARN: rr.TextLogLevel.WARN,
                   EventLevel.ERROR: rr.TextLogLevel.ERROR}


def log_step_scalars(rec: RowLog, planner: str, record: StepRecord) -> None:
    """Every finite per-step metric as a scalar under <planner>/metrics/<name>."""
    if record.metrics is None:
        log_scalar(rec, f"{planner}/metrics/speed_mps", record.ego.speed)
        return
    for name, value in dataclasses.asdict(record.metrics).items():
        if value is not None and np.isfinite(value):
            log_scalar(rec, f"{planner}/metrics/{name}", value)


def log_plan_diagnostics(rec: RowLog, planner: str, view: StepView) -> None:
    """The plan's diagnostics (heatmap max, entropy, modes, value at the logged goal, goal error,
    loss against the ground truth, mass off road and on agents, ...) where they apply."""
    for name, value in dataclasses.asdict(view.diagnostics).items():
        if value is not None and np.isfinite(value):
            log_scalar(rec, f"{planner}/metrics/{name}", value)


def log_step_events(rec: RowLog, planner: str, events: Sequence[Event]) -> None:
    for event in events:
        log_event(rec, planner, str(event), TEXT_LOG_LEVELS[event.level])


def log_event(rec: RowLog, planner: str, text: str, level: str = rr.TextLogLevel.INFO) -> None:
    rec.log(f"{planner}/events", rr.TextLog(text, level=level))


def verdict_line(result) -> str:
    """One line: 'PASS ...' or 'FAIL: reason at step t (message); ...'."""
    head = f"{'PASS' if result.passed else 'FAIL'} {result.scene_id}, score {result.score:.2f}"
    if result.passed:
        return head
    reasons = "; ".join(f"{f.reason.value} at step {f.t} ({f.message})" for f in result.failures)
    return f"{head}: {reasons}"


def open_at_commands(result, recording: Path) -> list[str]:
    """For each failure of `result`, the one command that opens `recording` at its step."""
    return [f"{f.reason.value} at step {f.t}: open it: heatviz view {shlex.quote(str(recording))} --at {f.t}"
            for f in result.failures]


FAILURE_MARKER = rr.SeriesPoints(colors=[(230, 30, 30)], markers=["cross"], marker_sizes=[8.0], names=["failure"])


def log_failures(rec: RowLog, planner: str, dt: float, failures) -> None:
    """Each failure (metrics.Failure) at its own step under <planner>/events/failures: an ERROR
    text the events table lists, and a red cross at 0 that every metric plot shows (the time
    panel marks the entity's steps too)."""
    if not failures:
        return
    entity = f"{planner}/{FAILURES}"
    rec.log(entity, FAILURE_MARKER, static=True)
    for failure in failures:
        time_at(rec, failure.t, dt)
        rec.log(entity, rr.TextLog(f"{failure.reason.value} at step {failure.t} ({failure.t * dt:.1f} s): "
                                   f"{failure.message}", level=rr.TextLogLevel.ERROR), rr.Scalars(0.0))
