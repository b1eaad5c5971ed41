"""Scene + ego state -> the planner's BEV raster: agent and ego boxes over history, map layers,
traffic-light states and the route, as uint8 channels (C, H, W) in one `BevFrame`.

The map is static, so a `Rasterizer` draws it once per scene into world-aligned tiles at
`map_pixel_size_m` on a fixed lattice (tile (i, j) always holds the same world square, drawn on
its own), and each frame warps the mosaic of the tiles its view needs into the BEV with one
`cv2.warpAffine` per 4-layer stack. Which tiles a frame uses depends on its pose alone, so a
frame's raster is a pure function of (scene, pose, time, config): the same bytes whatever was
rasterized before (a cache placed where the ego happened to be would resample the map on another
grid). Boxes move every frame and are drawn directly, all boxes of a channel in one `cv2.fillPoly`
call with sub-pixel coordinates.

Pixel values are coverage in 0..255 (anti-aliased edges). Two choices, measured in
tests/test_raster.py and benchmarks/raster_bench.py:
- Map warping uses bilinear interpolation: the cached image is finer than the BEV, so bilinear
  keeps the anti-aliased edges and moves the map smoothly with sub-pixel ego motion, where
  nearest would snap it to the cache grid. On 4-channel uint8 stacks it costs ~0.1 ms a stack.
- OpenCV's polygon fill marks every pixel its outline reaches (anti-aliased or not), which grows
  a box by about half a pixel on each side: +88% area for a car at 0.5 m/px. Polygons are
  therefore pulled in by that overreach along their normals before filling with LINE_AA, which
  brings the drawn mass within a few percent of the true area (see _PULL_PX).
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numpy as np

from planner_core.bev.frame import BevConfig, BevFrame
from planner_core.map.route import route_lane_ids, route_neighbour_lane_ids
from planner_core.world.geometry import box_corners, boxes_overlap
from planner_core.world.scene import EgoState, LightState, MapData, Scene, Tracks

MAP_CHANNELS = (
    "drivable_area",
    "lane_boundaries",
    "lane_centrelines",
    "crosswalks",
    "light_red",
    "light_yellow",
    "light_green",
    "route",
)
LIGHT_CHANNELS = {LightState.RED: "light_red", LightState.YELLOW: "light_yellow", LightState.GREEN: "light_green"}
SPEED_LIMIT_CHANNEL = "speed_limit"
SPEED_LIMIT_FULL_SCALE_MPS = 20.0  # the speed limit channel's 255; the procedural limits are 8-15 m/s
EGO_SPEED_CHANNEL = "ego_speed"  # the ego's current speed on every pixel, on the speed limit's scale

_SHIFT = 8  # fractional bits of the fixed-point coordinates given to OpenCV's drawing functions
_ONE = float(1 << _SHIFT)
_MIN_HALF_SIZE_PX = 0.1  # shrunk boxes keep this half size, so that tiny objects stay visible
# OpenCV's anti-aliased fill reaches beyond a polygon's outline by about this much (px) along u
# and along v, so polygons are pulled in by it first (an edge of unit normal n by
# _PULL_PX (|n_u| + |n_v|)). Fitted against 16x supersampled coverage of random boxes 2-12 px
# long: drawn mass within 1% of the true area on average, mean |error| 0.19 of the area,
# centroid error 0.07 px RMS along u. Along v OpenCV snaps the filled span to whole rows, which
# leaves 0.18 px RMS (0.5 px at worst) whatever the pull-in; 0.55 rather than 0.5 keeps boxes
# whose edges sit on pixel centres symmetric. Without the pull-in the mass is 88% too large;
# the non-anti-aliased fill does worse (mean |error| 0.30, centroid 0.2 px RMS both ways).
_PULL_PX = 0.55
_LIGHT_STACK_BUDGET_BYTES = 128 << 20  # memory for the light-state stacks a Rasterizer keeps


class RasterError(ValueError):
    """A raster configuration, request or array that breaks the raster's invariants."""


@dataclass(frozen=True)
class RasterConfig:
    """What the raster holds and how it is drawn.

    history_steps: past frames (0.1 s apart) drawn for agents and ego besides the current one.
    map_pixel_size_m: resolution of the cached world-aligned map tiles (at most the BEV's).
    map_tile_px: side of one map tile in cache pixels; the tiles cover the world on a fixed
        lattice, and a frame warps the mosaic of the tiles its view reaches (2x2 to 3x3 at the
        defaults: 64 m tiles for a view that reaches 58 m from the ego).
    route_neighbours: the route channel also holds, at half value, the same-direction lanes
        beside the route's lanes: the lanes the ego may legitimately pass or overtake in, which
        a logged drive uses (so input and label agree), while the route itself (full value)
        still says which lane to be in at the end. False: the route's lanes only.
    junction_lights: a light's state colours only the lanes it controls inside the junction, so
        that the colour begins at the stop line (as nuPlan gives its lane connectors their light's
        status). False (the default, every shipped checkpoint's): also the approach lane before
        the stop line, some 75 m of it on the procedural roads. An M2d trained with it still ran
        red lights, three on paper-50 (README, "What else was measured").
    speed_limit: one more channel after MAP_CHANNELS, the drivable area at the scene's speed
        limit (255 = SPEED_LIMIT_FULL_SCALE_MPS), as nuPlan's map gives its lanes a limit; empty
        where the scene has none (the real logs' maps). False (the default, and every checkpoint
        from before it): no such channel.
    ego_speed: one more channel after those, the ego's current speed on every pixel (255 =
        SPEED_LIMIT_FULL_SCALE_MPS), so that the heatmap knows how fast the ego goes without its
        past channels (which --history-dropout blanks). False (the default, and every checkpoint
        from before it): no such channel.
    """

    bev: BevConfig = field(default_factory=BevConfig)
    history_steps: int = 10
    map_pixel_size_m: float = 0.25
    map_tile_px: int = 256
    route_neighbours: bool = True
    junction_lights: bool = False
    speed_limit: bool = False
    ego_speed: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.bev, BevConfig):
            raise RasterError(f"bev must be a BevConfig, got {type(self.bev).__name__}")
        if isinstance(self.history_steps, bool) or not isinstance(self.history_steps, (int, np.integer)) \
                or not 0 <= self.history_steps <= 100:
            raise RasterError(f"history_steps must be an integer in [0, 100], got {self.history_steps!r}")
        if not 0 < self.map_pixel_size_m <= self.bev.pixel_size_m:
            raise RasterError(
                f"map_pixel_size_m must lie in (0, bev.pixel_size_m = {self.bev.pixel_size_m}], "
                f"got {self.map_pixel_size_m}"
            )
        if isinstance(self.map_tile_px, bool) or not isinstance(self.map_tile_px, (int, np.integer)) \
                or not 16 <= self.map_tile_px <= 4096:
            raise RasterError(f"map_tile_px must be an integer in [16, 4096], got {self.map_tile_px!r}")
        if not isinstance(self.route_neighbours, (bool, np.bool_)):
            raise RasterError(f"route_neighbours must be true or false, got {self.route_neighbours!r}")
        if not isinstance(self.junction_lights, (bool, np.bool_)):
            raise RasterError(f"junction_lights must be true or false, got {self.junction_lights!r}")
        if not isinstance(self.speed_limit, (bool, np.bool_)):
            raise RasterError(f"speed_limit must be true or false, got {self.speed_limit!r}")
        if not isinstance(self.ego_speed, (bool, np.bool_)):
            raise RasterError(f"ego_speed must be true or false, got {self.ego_speed!r}")

    @property
    def view_reach_m(self) -> float:
        """Farthest distance from the ego to any point of the BEV, whatever the rotation."""
        b = self.bev
        cols = (-0.5 - b.ego_col, b.width_px - 0.5 - b.ego_col)
        rows = (-0.5 - b.ego_row, b.height_px - 0.5 - b.ego_row)
        return b.pixel_size_m * max(float(np.hypot(c, r)) for c in cols for r in rows)


EGO_PAST_PREFIX = "ego_t-"  # the ego's past channels: ego_t-1 (0.1 s ago) ... ego_t-<history_steps>


def channel_names(config: RasterConfig) -> tuple[str, ...]:
    """The raster's channels in order: agents_t0, agents_t-1, ..., ego_t0, ..., then MAP_CHANNELS
    (and SPEED_LIMIT_CHANNEL, EGO_SPEED_CHANNEL where the config draws them)."""
    steps = range(config.history_steps + 1)
    return (
        tuple("agents_t0" if k == 0 else f"agents_t-{k}" for k in steps)
        + tuple("ego_t0" if k == 0 else f"{EGO_PAST_PREFIX}{k}" for k in steps)
        + MAP_CHANNELS
        + ((SPEED_LIMIT_CHANNEL,) if config.speed_limit else ())
        + ((EGO_SPEED_CHANNEL,) if config.ego_speed else ())
    )


def ego_speed_code(speed_mps: float) -> int:
    """The ego speed channel's value for `speed_mps`: 255 at SPEED_LIMIT_FULL_SCALE_MPS and above,
    0 standing."""
    return int(np.clip(round(255.0 * speed_mps / SPEED_LIMIT_FULL_SCALE_MPS), 0, 255))


def speed_limit_code(speed_limit_mps: float | None) -> int:
    """The speed limit channel's value for a limit (0 for none), clipped to 255."""
    if speed_limit_mps is None:
        return 0
    return int(np.clip(round(255.0 * speed_limit_mps / SPEED_LIMIT_FULL_SCALE_MPS), 1, 255))


@dataclass(frozen=True)
class Raster:
    """One BEV raster: data (C, H, W) uint8 coverage 0..255, one name per channel, and the frame
    that owns the world<->pixel transform."""

    data: np.ndarray
    channel_names: tuple[str, ...]
    frame: BevFrame

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if not isinstance(self.data, np.ndarray) or self.data.dtype != np.uint8 or self.data.ndim != 3:
            got = f"{self.data.dtype} {self.data.shape}" if isinstance(self.data, np.ndarray) else type(self.data).__name__
            raise RasterError(f"raster data must be a (C, H, W) uint8 array, got {got}")
        if self.data.shape[0] != len(self.channel_names):
            raise RasterError(f"raster has {self.data.shape[0]} channels but {len(self.channel_names)} names")
        if len(set(self.channel_names)) != len(self.channel_names):
            raise RasterError(f"raster channel names must be unique, got {self.channel_names}")
        if self.data.shape[1:] != self.frame.config.shape:
            raise RasterError(f"raster is {self.data.shape[1:]} px but its frame is {self.frame.config.shape}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape[1], self.data.shape[2]

    def channel(self, name: str) -> np.ndarray:
        """The (H, W) uint8 channel called `name`."""
        try:
            return self.data[self.channel_names.index(name)]
        except ValueError:
            raise KeyError(f"no raster channel {name!r}; valid channels: {', '.join(self.channel_names)}") from None

    def composite(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB picture for display: grey road, lanes, crosswalks, the route
        tinted blue, lanes in their light's colour, agents in blue and the ego in orange, each
        with its history fading behind it."""
        rgb = np.empty((3, *self.shape), np.float32)  # colour planes: each blend runs along whole rows
        rgb[:] = _BACKGROUND[:, None, None]
        index = {name: i for i, name in enumerate(self.channel_names)}
        rows_covered, cols_covered = self.data.any(2), self.data.any(1)  # (C, H), (C, W): every channel at once

        def layers(names: list[str], colours: list[np.ndarray], alphas: list[float]) -> None:
            """The channels `names` blended in order, inside the bounding box of all they cover."""
            ks = [index[name] for name in names]
            rows, cols = np.flatnonzero(rows_covered[ks].any(0)), np.flatnonzero(cols_covered[ks].any(0))
            if len(rows) == 0:
                return
            window = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
            for k, colour, alpha in zip(ks, colours, alphas):
                if rows_covered[k].any():
                    _blend(rgb[:, window[0], window[1]], self.data[k][window], colour, alpha)

        for name, colour, alpha in _MAP_STYLE:
            if name in index:
                layers([name], [colour], [alpha])
        for prefix, colour in (("agents", _AGENT_COLOUR), ("ego", _EGO_COLOUR)):
            history = [n for n in self.channel_names if n.startswith(prefix + "_t")]
            oldest_first = list(reversed(list(enumerate(history))))  # the present on top
            fades = [1.0 - 0.75 * age / max(len(history) - 1, 1) for age, _ in oldest_first]
            layers([name for _, name in oldest_first], [colour * (0.55 + 0.45 * fade) for fade in fades],
                   [0.35 + 0.65 * fade for fade in fades])
        return np.ascontiguousarray(np.clip(rgb + 0.5, 0, 255).astype(np.uint8).transpose(1, 2, 0))


_BACKGROUND = np.array([18, 19, 24], np.float32)
_AGENT_COLOUR = np.array([70, 150, 255], np.float32)
_EGO_COLOUR = np.array([255, 128, 32], np.float32)
_MAP_STYLE = (  # drawn in this order: (channel, RGB, opacity)
    ("drivable_area", np.array([72, 74, 82], np.float32), 1.0),
    ("crosswalks", np.array([150, 150, 158], np.float32), 0.6),
    ("route", np.array([40, 110, 200], np.float32), 0.35),
    ("light_red", np.array([230, 45, 45], np.float32), 0.55),
    ("light_yellow", np.array([240, 200, 30], np.float32), 0.55),
    ("light_green", np.array([40, 200, 80], np.float32), 0.55),
    ("lane_centrelines", np.array([135, 135, 150], np.float32), 0.6),
    ("lane_boundaries", np.array([225, 225, 225], np.float32), 0.9),
)


def _blend(rgb: np.ndarray, coverage: np.ndarray, colour: np.ndarray, alpha: float) -> None:
    """rgb (3, h, w) float32 colour planes <- over-composite `colour` (3,) with per-pixel opacity
    alpha * coverage (h, w) uint8 (0 where the channel is empty: those pixels stay as they are)."""
    a = coverage.astype(np.float32) * np.float32(alpha / 255.0)
    for plane, value in zip(rgb, colour):
        plane += a * (value - plane)


# --- map geometry and drawing (shared by the cache and by any per-frame renderer) -------------


@dataclass(frozen=True)
class MapGeometry:
    """A map's drawable shapes in world metres with their world bounding boxes
    (K, 4) = (xmin, ymin, xmax, ymax), prepared once so frames can cull cheaply.

    lane_areas[i] is the polygon between lane i's boundaries (left forward, right backward);
    lane_light_ids[i] is the light whose state colours it, or -1; lane_ids[i] its id.
    """

    lane_ids: np.ndarray
    lane_light_ids: np.ndarray
    lane_areas: tuple[np.ndarray, ...]
    lane_area_boxes: np.ndarray
    boundaries: tuple[np.ndarray, ...]
    boundary_boxes: np.ndarray
    centrelines: tuple[np.ndarray, ...]
    centreline_boxes: np.ndarray
    crosswalks: tuple[np.ndarray, ...]
    crosswalk_boxes: np.ndarray
    drivable_areas: tuple[np.ndarray, ...]
    drivable_boxes: np.ndarray

    @classmethod
    def from_map(cls, map_data: MapData, junction_lights: bool = False) -> "MapGeometry":
        """junction_lights: only lanes inside a junction take their light's colour (RasterConfig)."""
        lanes = map_data.lanes
        areas = tuple(np.concatenate([ln.left_boundary, ln.right_boundary[::-1]]) for ln in lanes)
        boundaries = tuple(b for ln in lanes for b in (ln.left_boundary, ln.right_boundary))
        centrelines = tuple(ln.centreline for ln in lanes)
        return cls(
            lane_ids=np.array([ln.id for ln in lanes], np.int64),
            lane_light_ids=np.array([-1 if ln.light_id is None or (junction_lights and not ln.is_intersection)
                                     else ln.light_id for ln in lanes], np.int64),
            lane_areas=areas,
            lane_area_boxes=_bounding_boxes(areas),
            boundaries=boundaries,
            boundary_boxes=_bounding_boxes(boundaries),
            centrelines=centrelines,
            centreline_boxes=_bounding_boxes(centrelines),
            crosswalks=tuple(map_data.crosswalks),
            crosswalk_boxes=_bounding_boxes(map_data.crosswalks),
            drivable_areas=tuple(map_data.drivable_areas),
            drivable_boxes=_bounding_boxes(map_data.drivable_areas),
        )

    @property
    def is_empty(self) -> bool:
        return not (self.lane_areas or self.crosswalks or self.drivable_areas)

    @property
    def bounds(self) -> np.ndarray:
        """(4,) world box of everything drawn: (xmin, ymin, xmax, ymax)."""
        boxes = np.concatenate([self.lane_area_boxes, self.boundary_boxes, self.crosswalk_boxes, self.drivable_boxes])
        return np.concatenate([boxes[:, :2].min(0), boxes[:, 2:].max(0)])

    def lane_indices(self, lane_ids: tuple[int, ...] | np.ndarray) -> np.ndarray:
        """Positions in `lane_areas` of the given lane ids."""
        return np.flatnonzero(np.isin(self.lane_ids, np.asarray(lane_ids, np.int64)))


def _bounding_boxes(shapes: tuple[np.ndarray, ...]) -> np.ndarray:
    if not shapes:
        return np.zeros((0, 4))
    return np.array([np.concatenate([s.min(0), s.max(0)]) for s in shapes])


def frame_world_bounds(frame: BevFrame) -> np.ndarray:
    """(4,) world box (xmin, ymin, xmax, ymax) covered by a frame's pixels."""
    h, w = frame.config.shape
    corners = frame.pixel_to_world(np.array([[-0.5, -0.5], [-0.5, w - 0.5], [h - 0.5, -0.5], [h - 0.5, w - 0.5]]))
    return np.concatenate([corners.min(0), corners.max(0)])


def _visible(boxes: np.ndarray, bounds: np.ndarray, pad_m: float) -> np.ndarray:
    """Indices of world boxes (K, 4) that reach into bounds (4,) grown by pad_m."""
    return np.flatnonzero(
        (boxes[:, 0] <= bounds[2] + pad_m) & (boxes[:, 2] >= bounds[0] - pad_m)
        & (boxes[:, 1] <= bounds[3] + pad_m) & (boxes[:, 3] >= bounds[1] - pad_m)
    )


def _fixed_point_uv(frame: BevFrame, points: np.ndarray) -> np.ndarray:
    """World points (..., 2) -> OpenCV fixed-point pixel coordinates (..., 2) int32."""
    return np.rint(frame.world_to_uv(points) * _ONE).astype(np.int32)


def inset_for_fill(uv: np.ndarray) -> np.ndarray:
    """Pixel polygon (V, 2) (u, v) with every edge, of inward unit normal n, pulled in by
    _PULL_PX (|n_u| + |n_v|), which OpenCV's fill adds back; vertices move to where
    the two moved edges meet, at most a pixel."""
    edge = np.roll(uv, -1, 0) - uv  # edge i runs from vertex i to vertex i + 1
    length = np.hypot(edge[:, 0], edge[:, 1])
    if (length < 1e-9).any():  # repeated points would give no normal
        uv = uv[length >= 1e-9]
        if len(uv) < 3:
            return uv
        edge = np.roll(uv, -1, 0) - uv
        length = np.hypot(edge[:, 0], edge[:, 1])
    twice_area = float((uv[:, 0] * np.roll(uv[:, 1], -1) - np.roll(uv[:, 0], -1) * uv[:, 1]).sum())
    inward = np.sign(twice_area) * np.stack([-edge[:, 1], edge[:, 0]], -1) / length[:, None]
    pull = _PULL_PX * np.abs(inward).sum(-1)
    na, nb, da, db = np.roll(inward, 1, 0), inward, np.roll(pull, 1), pull  # edges before, after vertex
    det = na[:, 0] * nb[:, 1] - na[:, 1] * nb[:, 0]
    parallel = np.abs(det) < 1e-6
    safe = np.where(parallel, 1.0, det)
    shift = np.stack([(da * nb[:, 1] - db * na[:, 1]) / safe, (na[:, 0] * db - nb[:, 0] * da) / safe], -1)
    shift[parallel] = (0.5 * (da + db))[parallel, None] * nb[parallel]
    norm = np.hypot(shift[:, 0], shift[:, 1])
    shift *= np.minimum(1.0, 1.0 / np.maximum(norm, 1e-12))[:, None]
    return uv + shift


def fill_polygons(image: np.ndarray, frame: BevFrame, polygons, indices: np.ndarray) -> None:
    """Fill the world polygons `polygons[i]` for i in `indices` into `image` (H, W) uint8 with
    anti-aliased edges, inset by half a pixel so the fill covers the true area. One call per
    polygon: a joint call would hollow out overlaps (even-odd)."""
    for i in indices:
        uv = inset_for_fill(frame.world_to_uv(polygons[i]))
        cv2.fillPoly(image, [np.rint(uv * _ONE).astype(np.int32)], 255, cv2.LINE_AA, _SHIFT)


def draw_polylines(image: np.ndarray, frame: BevFrame, polylines, indices: np.ndarray, width_m: float) -> None:
    """Draw the world polylines `polylines[i]` for i in `indices`, `width_m` wide, anti-aliased."""
    if len(indices) == 0:
        return
    thickness = max(1, int(round(width_m / frame.config.pixel_size_m)))
    lines = [_fixed_point_uv(frame, polylines[i]) for i in indices]
    cv2.polylines(image, lines, False, 255, thickness, cv2.LINE_AA, _SHIFT)


def render_static_layers(geometry: MapGeometry, frame: BevFrame, line_width_m: float) -> np.ndarray:
    """(4, H, W) uint8: drivable_area (drivable polygons and every lane's area), lane_boundaries,
    lane_centrelines, crosswalks, drawn directly in `frame`."""
    layers = np.zeros((4,) + frame.config.shape, np.uint8)
    bounds, pad = frame_world_bounds(frame), line_width_m
    fill_polygons(layers[0], frame, geometry.drivable_areas, _visible(geometry.drivable_boxes, bounds, pad))
    fill_polygons(layers[0], frame, geometry.lane_areas, _visible(geometry.lane_area_boxes, bounds, pad))
    draw_polylines(layers[1], frame, geometry.boundaries, _visible(geometry.boundary_boxes, bounds, pad), line_width_m)
    draw_polylines(layers[2], frame, geometry.centrelines, _visible(geometry.centreline_boxes, bounds, pad), line_width_m)
    fill_polygons(layers[3], frame, geometry.crosswalks, _visible(geometry.crosswalk_boxes, bounds, pad))
    return layers


def render_lane_areas(geometry: MapGeometry, frame: BevFrame, lane_indices: np.ndarray) -> np.ndarray:
    """(H, W) uint8: the areas of the lanes at `lane_indices`, drawn directly in `frame`."""
    image = np.zeros(frame.config.shape, np.uint8)
    keep = np.intersect1d(lane_indices, _visible(geometry.lane_area_boxes, frame_world_bounds(frame), 0.0))
    fill_polygons(image, frame, geometry.lane_areas, keep)
    return image


def render_route(geometry: MapGeometry, frame: BevFrame, route_lanes: np.ndarray,
                 neighbour_lanes: np.ndarray) -> np.ndarray:
    """(H, W) uint8: the route's lanes at 255, the lanes beside them at 128."""
    route = render_lane_areas(geometry, frame, route_lanes)
    if len(neighbour_lanes):
        beside = render_lane_areas(geometry, frame, neighbour_lanes).astype(np.uint16)
        route = np.maximum(route, ((beside + 1) // 2).astype(np.uint8))
    return route


def light_lane_indices(geometry: MapGeometry, light_states_t: np.ndarray) -> dict[LightState, np.ndarray]:
    """For each drawn light state, the lanes (indices into geometry) whose light is in it;
    light_states_t (n_lights,) int8 of LightState."""
    controlled = geometry.lane_light_ids >= 0
    lane_state = np.zeros(len(geometry.lane_ids), np.int64)
    lane_state[controlled] = light_states_t[geometry.lane_light_ids[controlled]]
    return {state: np.flatnonzero(controlled & (lane_state == state)) for state in LIGHT_CHANNELS}


def render_map_channels(
    geometry: MapGeometry, frame: BevFrame, light_states_t: np.ndarray, route_lanes: np.ndarray, line_width_m: float,
    route_neighbours: np.ndarray = np.zeros(0, np.int64),
) -> np.ndarray:
    """(8, H, W) uint8: the MAP_CHANNELS drawn directly in `frame`, no cache. `route_lanes` and
    `route_neighbours` are lane indices into geometry. The reference the cached `Rasterizer` is
    tested against."""
    static = render_static_layers(geometry, frame, line_width_m)
    lights = light_lane_indices(geometry, light_states_t)
    dynamic = [render_lane_areas(geometry, frame, lights[state]) for state in LIGHT_CHANNELS]
    return np.concatenate([static, np.stack(dynamic + [render_route(geometry, frame, route_lanes, route_neighbours)])])


# --- boxes ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Boxes:
    """Oriented boxes prepared for drawing in any frame; leading shape S, e.g. (T, N) or (K,).

    corners (*S, 4, 2): world corners (geometry.box_corners order); along_length, along_width
    (*S, 4, 2): each corner's unit step away from the centre along the box's length and width
    axes (the corners of a 2 x 0 and a 0 x 2 box), so corners can be pulled in per frame;
    half_length, half_width, cos_yaw, sin_yaw (*S,).
    """

    corners: np.ndarray
    along_length: np.ndarray
    along_width: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray
    cos_yaw: np.ndarray
    sin_yaw: np.ndarray

    @classmethod
    def of(cls, x, y, yaw, length, width) -> "Boxes":
        """Boxes centred at (x, y) with heading yaw, arrays of one shape S (metres, radians)."""
        yaw, length, width = (np.asarray(v, np.float64) for v in (yaw, length, width))
        corners = box_corners(x, y, yaw, length, width)  # FL, RL, RR, FR
        length, width = np.broadcast_to(length, corners.shape[:-2]), np.broadcast_to(width, corners.shape[:-2])
        # FL - RL = length * f and FL - FR = width * n; sizes of invalid track entries may be 0
        along_length = (corners - corners[..., [1, 0, 3, 2], :]) / np.maximum(length, 1e-9)[..., None, None]
        along_width = (corners - corners[..., [3, 2, 1, 0], :]) / np.maximum(width, 1e-9)[..., None, None]
        yaw = np.broadcast_to(yaw, corners.shape[:-2])
        return cls(corners, along_length, along_width, length / 2, width / 2, np.cos(yaw), np.sin(yaw))

    def take(self, *index) -> "Boxes":
        """The boxes at a numpy index into S, e.g. take(rows, cols) for S = (T, N)."""
        return Boxes(*(getattr(self, f.name)[index] for f in dataclasses.fields(self)))

    def polygons_uv(self, frame: BevFrame) -> tuple[np.ndarray, np.ndarray]:
        """Fixed-point pixel polygons (K, 4, 2) int32 of the boxes (S = (K,)) that reach into
        `frame`, and their indices (K,) among these boxes. Each box is pulled in by OpenCV's fill
        overreach _PULL_PX projected on its edge normals, keeping half sizes of
        at least _MIN_HALF_SIZE_PX."""
        fc, fs = np.cos(frame.frame_yaw), np.sin(frame.frame_yaw)
        rel_cos = np.abs(self.cos_yaw * fc + self.sin_yaw * fs)  # |cos|, |sin| of yaw relative to the frame
        rel_sin = np.abs(self.sin_yaw * fc - self.cos_yaw * fs)
        px = frame.config.pixel_size_m
        floor_m = _MIN_HALF_SIZE_PX * px
        pull_m = _PULL_PX * px * (rel_cos + rel_sin)  # the same for both axes of a box
        pull_l = np.clip(np.minimum(pull_m, self.half_length - floor_m), 0.0, None)
        pull_w = np.clip(np.minimum(pull_m, self.half_width - floor_m), 0.0, None)
        world = self.corners - pull_l[:, None, None] * self.along_length - pull_w[:, None, None] * self.along_width
        m = frame.uv_from_world
        u = m[0, 0] * world[..., 0] + m[0, 1] * world[..., 1] + m[0, 2]  # (K, 4)
        v = m[1, 0] * world[..., 0] + m[1, 1] * world[..., 1] + m[1, 2]
        h, w = frame.config.shape
        keep = np.flatnonzero((u.max(1) > -1) & (u.min(1) < w) & (v.max(1) > -1) & (v.min(1) < h))
        uv = np.stack([u[keep], v[keep]], -1)
        return np.rint(uv * _ONE).astype(np.int32), keep


def overlapping_boxes(boxes: Boxes, valid: np.ndarray) -> np.ndarray:
    """(T, N) bool: which valid boxes of boxes (S = (T, N)) overlap another valid box of the same
    step (separating-axis test on the pairs whose circumscribed circles meet)."""
    centre = boxes.corners.mean(-2)  # (T, N, 2)
    radius = np.hypot(boxes.half_length, boxes.half_width)
    flags = np.zeros(valid.shape, bool)
    for t in range(valid.shape[0]):
        idx = np.flatnonzero(valid[t])
        if len(idx) < 2:
            continue
        c, r = centre[t, idx], radius[t, idx]
        near = ((c[:, None] - c[None]) ** 2).sum(-1) < (r[:, None] + r[None]) ** 2
        i, j = np.nonzero(np.triu(near, 1))
        hit = boxes_overlap(boxes.corners[t, idx[i]], boxes.corners[t, idx[j]])
        flags[t, idx[i[hit]]] = True
        flags[t, idx[j[hit]]] = True
    return flags


def fill_boxes(image: np.ndarray, polygons: np.ndarray, refill: np.ndarray) -> None:
    """Fill fixed-point box polygons (K, 4, 2) into `image` (H, W) uint8: their union.

    One fillPoly call draws them all, but OpenCV fills several contours even-odd, leaving a hole
    where two boxes overlap; the boxes flagged in `refill` (K,) bool (those that may overlap)
    are filled again one by one. Where only the anti-aliased rims of disjoint boxes meet, the
    joint call adds their coverage, as coverage of disjoint shapes should."""
    if len(polygons) == 0:
        return
    cv2.fillPoly(image, polygons, 255, cv2.LINE_AA, _SHIFT)
    if len(polygons) > 1:
        for i in np.flatnonzero(refill):
            cv2.fillPoly(image, polygons[i:i + 1], 255, cv2.LINE_AA, _SHIFT)


@dataclass(frozen=True)
class AgentBoxes:
    """A scene's agent tracks prepared once for drawing: boxes (T, N), valid (T, N) and the
    boxes that may overlap another at their step (T, N)."""

    boxes: Boxes
    valid: np.ndarray
    may_overlap: np.ndarray

    @classmethod
    def of(cls, tracks: Tracks) -> "AgentBoxes":
        boxes = Boxes.of(tracks.x, tracks.y, tracks.yaw, tracks.length, tracks.width)
        return cls(boxes, tracks.valid, overlapping_boxes(boxes, tracks.valid))

    def draw(self, data: np.ndarray, t: int, frame: BevFrame, history_steps: int) -> None:
        """Draw the valid agents at steps t, t-1, ..., t-history_steps into data
        (history_steps + 1, H, W); steps before 0 stay empty."""
        steps = t - np.arange(history_steps + 1)
        steps = steps[steps >= 0]
        if self.valid.shape[1] == 0 or len(steps) == 0:
            return
        slot, agent = np.nonzero(self.valid[steps])  # slot ascending
        rows = steps[slot]
        polygons, keep = self.boxes.take(rows, agent).polygons_uv(frame)
        refill = self.may_overlap[rows[keep], agent[keep]]
        bounds = np.searchsorted(slot[keep], np.arange(len(steps) + 1))
        for k in range(len(steps)):
            fill_boxes(data[k], polygons[bounds[k]:bounds[k + 1]], refill[bounds[k]:bounds[k + 1]])


def tracks_window(tracks: Tracks, start: int, stop: int) -> Tracks:
    """Rows [start, stop) of `tracks`."""
    rows = slice(start, stop)
    return Tracks(*(getattr(tracks, name)[rows] for name in Tracks.FLOAT_FIELDS), valid=tracks.valid[rows],
                  kind=tracks.kind, track_ids=tracks.track_ids)


def draw_ego_history(
    data: np.ndarray, ego: EgoState, length: float, width: float, frame: BevFrame, history_steps: int
) -> None:
    """Draw the ego now and at its valid history rows into data (history_steps + 1, H, W)."""
    n = min(history_steps, len(ego.history))
    valid = np.concatenate([[True], ego.history_valid[:n]])
    poses = np.concatenate([[ego.pose], ego.history[:n]])[valid]
    slots = np.flatnonzero(valid)
    polygons, keep = Boxes.of(poses[:, 0], poses[:, 1], poses[:, 2], length, width).polygons_uv(frame)
    for i, slot in enumerate(slots[keep]):
        cv2.fillPoly(data[slot], polygons[i:i + 1], 255, cv2.LINE_AA, _SHIFT)


# --- the per-scene rasterizer -------------------------------------------------------------------


_TILE_PAD_PX = 8  # a tile is drawn this much larger and cropped, so no line is clipped at its edge
_TILE_CACHE_SIZE = 64  # tiles a Rasterizer keeps (about 0.4 MB each), least recently used out first


@dataclass(frozen=True)
class _Tile:
    """The map inside one lattice square, in cache pixels: `static` (P, P, 4) = drivable,
    boundaries, centrelines, crosswalks; `route` (P, P); `light_masks` per light id the
    (row0, col0, crop) of its lane areas inside the tile, or None where it has none."""

    static: np.ndarray
    route: np.ndarray
    light_masks: tuple[tuple[int, int, np.ndarray] | None, ...]


@dataclass(frozen=True)
class _Mosaic:
    """The tiles (i0..i1) x (j0..j1) side by side: a world-aligned frame (yaw 0, pixel (0, 0) at
    the top-left pixel centre), its `static` (Hm, Wm, 4) and `route` (Hm, Wm) layers, and per
    light id the pieces (row0, col0, crop) of its lane areas."""

    tiles: tuple[int, int, int, int]  # i0, j0, i1, j1
    frame: BevFrame
    static: np.ndarray
    route: np.ndarray
    light_masks: tuple[tuple[tuple[int, int, np.ndarray], ...], ...]


class Rasterizer:
    """Draws rasters of one scene. Built once per scene: prepares the map geometry; the map is
    drawn lazily into fixed world tiles, which `rasterize` warps into each frame."""

    def __init__(self, scene: Scene, config: RasterConfig = RasterConfig()) -> None:
        if not isinstance(config, RasterConfig):
            raise RasterError(f"config must be a RasterConfig, got {type(config).__name__}")
        self.scene = scene
        self.config = config
        self.channel_names = channel_names(config)
        self.geometry = MapGeometry.from_map(scene.map, config.junction_lights)
        self.agent_boxes = AgentBoxes.of(scene.agents)
        self._route_lanes = self.geometry.lane_indices(route_lane_ids(scene))
        self._route_neighbours = self.geometry.lane_indices(route_neighbour_lane_ids(scene) if config.route_neighbours
                                                             else ())
        self._n_lights = scene.light_states.shape[1]
        self._line_width_m = config.bev.pixel_size_m
        pad = self._line_width_m + 2 * config.map_pixel_size_m  # line width, interpolation support
        self._map_bounds = None if self.geometry.is_empty else self.geometry.bounds + np.array([-pad, -pad, pad, pad])
        self._tiles: OrderedDict[tuple[int, int], _Tile] = OrderedDict()
        self._mosaic: _Mosaic | None = None
        self._light_stacks: OrderedDict[bytes, np.ndarray] = OrderedDict()  # light states -> (Hm, Wm, 4)

    # The map tiles ------------------------------------------------------------------------

    @property
    def _tile_m(self) -> float:
        return self.config.map_tile_px * self.config.map_pixel_size_m

    def _tile_frame(self, i: int, j: int, pad_px: int) -> BevFrame:
        """The world-aligned frame of tile (i, j) grown by pad_px on each side. Lattice pixel
        centres sit at integer multiples of map_pixel_size_m: tile (i, j) holds columns
        i P .. (i + 1) P - 1 and rows (from the top) of y = ((j + 1) P - 1) s down to j P s."""
        p, s = self.config.map_tile_px, self.config.map_pixel_size_m
        side = p + 2 * pad_px
        config = BevConfig(height_px=side, width_px=side, pixel_size_m=s, ego_fraction_col=0.0, ego_fraction_row=0.0)
        return config.frame(((i * p - pad_px) * s, ((j + 1) * p - 1 + pad_px) * s, 0.0))

    def _tile(self, i: int, j: int) -> _Tile:
        """Tile (i, j), drawn on first use and kept (least recently used out first)."""
        key = (i, j)
        tile = self._tiles.get(key)
        if tile is not None:
            self._tiles.move_to_end(key)
            return tile
        frame, crop = self._tile_frame(i, j, _TILE_PAD_PX), slice(_TILE_PAD_PX, _TILE_PAD_PX + self.config.map_tile_px)
        static = render_static_layers(self.geometry, frame, self._line_width_m)[:, crop, crop]
        route = render_route(self.geometry, frame, self._route_lanes, self._route_neighbours)[crop, crop]
        light_masks = []
        for light in range(self._n_lights):
            mask = render_lane_areas(self.geometry, frame, np.flatnonzero(self.geometry.lane_light_ids == light))
            mask = mask[crop, crop]
            rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
            light_masks.append(
                None if len(rows) == 0
                else (int(rows[0]), int(cols[0]), mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].copy())
            )
        tile = _Tile(np.ascontiguousarray(static.transpose(1, 2, 0)), np.ascontiguousarray(route), tuple(light_masks))
        self._tiles[key] = tile
        if len(self._tiles) > _TILE_CACHE_SIZE:
            self._tiles.popitem(last=False)
        return tile

    def _tiles_for(self, frame: BevFrame) -> tuple[int, int, int, int] | None:
        """The tile range (i0, j0, i1, j1) that holds the map a frame at this pose can sample
        (its view reach, whatever the rotation, and the interpolation's neighbours), or None
        when no map lies there. A function of the pose alone."""
        if self._map_bounds is None:
            return None
        x, y = frame.ego_pose[:2]
        reach = self.config.view_reach_m + 2 * self.config.map_pixel_size_m
        mb = self._map_bounds
        lo = np.maximum(np.array([x, y]) - reach, mb[:2])
        hi = np.minimum(np.array([x, y]) + reach, mb[2:])
        if (lo >= hi).any():
            return None
        s = self.config.map_pixel_size_m
        # tile i holds lattice columns whose pixels span [(i P - 0.5) s, ((i + 1) P - 0.5) s)
        i0, j0 = np.floor((lo / s + 0.5) / self.config.map_tile_px).astype(int)
        i1, j1 = np.floor((hi / s + 0.5) / self.config.map_tile_px).astype(int)
        return int(i0), int(j0), int(i1), int(j1)

    def _mosaic_of(self, tiles: tuple[int, int, int, int]) -> _Mosaic:
        """The tiles side by side (the last mosaic is kept: consecutive frames share it)."""
        if self._mosaic is not None and self._mosaic.tiles == tiles:
            return self._mosaic
        i0, j0, i1, j1 = tiles
        p = self.config.map_tile_px
        height, width = (j1 - j0 + 1) * p, (i1 - i0 + 1) * p
        static = np.zeros((height, width, 4), np.uint8)
        route = np.zeros((height, width), np.uint8)
        pieces: list[list[tuple[int, int, np.ndarray]]] = [[] for _ in range(self._n_lights)]
        for j in range(j0, j1 + 1):
            for i in range(i0, i1 + 1):
                tile, r0, c0 = self._tile(i, j), (j1 - j) * p, (i - i0) * p
                static[r0:r0 + p, c0:c0 + p] = tile.static
                route[r0:r0 + p, c0:c0 + p] = tile.route
                for light, mask in enumerate(tile.light_masks):
                    if mask is not None:
                        pieces[light].append((r0 + mask[0], c0 + mask[1], mask[2]))
        config = BevConfig(height_px=height, width_px=width, pixel_size_m=self.config.map_pixel_size_m,
                           ego_fraction_col=0.0, ego_fraction_row=0.0)
        frame = config.frame(self._tile_frame(i0, j1, 0).ego_pose)
        self._mosaic = _Mosaic(tiles, frame, static, route, tuple(tuple(p) for p in pieces))
        self._light_stacks.clear()
        return self._mosaic

    def _lights_and_route(self, mosaic: _Mosaic, states: np.ndarray) -> np.ndarray:
        """(Hm, Wm, 4) uint8 = light_red, light_yellow, light_green, route for one vector of
        light states, built on first use and kept (within _LIGHT_STACK_BUDGET_BYTES, least
        recently used out first) for the few distinct vectors a signal cycle has."""
        key = states.tobytes()
        stack = self._light_stacks.get(key)
        if stack is not None:
            self._light_stacks.move_to_end(key)
            return stack
        stack = np.zeros(mosaic.static.shape, np.uint8)
        stack[..., 3] = mosaic.route
        for channel, state in enumerate(LIGHT_CHANNELS):
            for light in np.flatnonzero(states == state):
                for r0, c0, crop in mosaic.light_masks[light]:
                    region = stack[r0:r0 + crop.shape[0], c0:c0 + crop.shape[1], channel]
                    np.maximum(region, crop, out=region)
        self._light_stacks[key] = stack
        if len(self._light_stacks) > max(1, _LIGHT_STACK_BUDGET_BYTES // stack.nbytes):
            self._light_stacks.popitem(last=False)
        return stack

    # Frames -------------------------------------------------------------------------------

    def rasterize(self, t: int, ego: EgoState, rotation_offset_rad: float = 0.0,
                  agents: Tracks | None = None) -> Raster:
        """The raster at step t seen from `ego` (its pose and history), the rendering frame turned
        by `rotation_offset_rad` about the ego. Lights come from the scene's log, and so do the
        agents unless `agents` is given: tracks shaped like the scene's whose rows up to t hold
        the agents to draw (the simulated ones of a reactive closed loop)."""
        if not 0 <= t < self.scene.num_steps:
            raise RasterError(f"step t must lie in [0, {self.scene.num_steps}), got {t}")
        if not np.isfinite(rotation_offset_rad):
            raise RasterError(f"rotation_offset_rad must be finite, got {rotation_offset_rad}")
        cfg = self.config
        frame = cfg.bev.frame(ego.pose, rotation_offset_rad)
        k = cfg.history_steps + 1
        data = np.zeros((len(self.channel_names),) + cfg.bev.shape, np.uint8)
        if agents is None:
            self.agent_boxes.draw(data[:k], t, frame, cfg.history_steps)
        else:
            first = max(0, t - cfg.history_steps)  # only the rows the history channels show
            AgentBoxes.of(tracks_window(agents, first, t + 1)).draw(data[:k], t - first, frame, cfg.history_steps)
        draw_ego_history(data[k:2 * k], ego, self.scene.ego.length, self.scene.ego.width, frame, cfg.history_steps)
        tiles = self._tiles_for(frame)
        if tiles is not None:
            mosaic = self._mosaic_of(tiles)
            # pixel in the mosaic <- pixel in the BEV: both transforms are BevFrame's
            bev_to_mosaic = (mosaic.frame.uv_from_world @ frame.world_from_uv)[:2]
            size = (cfg.bev.width_px, cfg.bev.height_px)
            flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
            static = cv2.warpAffine(mosaic.static, bev_to_mosaic, size, flags=flags, borderValue=0)
            dynamic = cv2.warpAffine(
                self._lights_and_route(mosaic, self.scene.light_states[t]), bev_to_mosaic, size, flags=flags,
                borderValue=0,
            )
            m = 2 * k
            data[m:m + 4] = static.transpose(2, 0, 1)
            data[m + 4:m + 8] = dynamic.transpose(2, 0, 1)
            if cfg.speed_limit:  # the drivable area (channel m) scaled to the limit's code
                code = speed_limit_code(self.scene.speed_limit_mps)
                data[m + 8] = (data[m].astype(np.uint16) * code // 255).astype(np.uint8)
        if cfg.ego_speed:
            data[-1] = ego_speed_code(ego.speed)
        return Raster(data, self.channel_names, frame)
