"""The viser 3D scene of a closed-loop replay: nodes built once, then moved and refilled per step.

World geometry is drawn in display coordinates, the world shifted by an origin near the ego's
start (GPU buffers are float32, and real logs live kilometres from their map's origin). The BEV
lives in a frame node placed at the ego with the raster's yaw; inside it, pixel (row, col) sits
at local ((col - ego_col) * px, (ego_row - row) * px): +x forward, +y left, as in the ego frame.

Node tree:
  /map/{drivable_area,lane_boundaries,lane_centrelines,crosswalks,route,stop_lines}
  /agents (one batched box mesh, an instance per track), /ego (box, the shown model's) /ego/label
  /compared/<k> (the other compared models' egos, translucent) /compared/<k>/label
  /bev (frame) /raster (composite texture), /heatmap, /ground_truth (height fields)
  /plan, /log_future (lines), /goals/topk (points), /goals/chosen (sphere) /goals/chosen/label

The predicted heatmaps are drawn on their goal region (the road in the box the argmax searched,
planner_core.models.plan_diagnostics.goal_region) unless `full_heatmap`: outside it the output was never
supervised, and its bright band hid the one peak that mattered. Masked pixels are clear and flat.
  /what_if (frame beside the BEV) /raster, /heatmap, /plan, /goal, /label
  /probe/plan, /probe/goal (the clicked goal's waypoints)
"""

from __future__ import annotations

import enum
import json
import struct
from dataclasses import dataclass

import numpy as np
import viser

from heatviz.formatting import format_number
from heatviz.palette import AGENT_COLOURS, EGO_COLOURS, LIGHT_COLOURS, LOG_FUTURE_COLOUR, PLAN_COLOUR, viridis_rgb
from heatviz.rerun_sink import AGENT_HEIGHTS_M
from heatviz.step_view import step_view
from planner_core.bev.frame import BevConfig, BevFrame
from planner_core.models.plan_diagnostics import goal_region
from planner_core.simulation.loop import StepRecord
from planner_core.world.scene import AgentKind, AgentStates, LightState, Scene

MAP_Z = 0.03
LINE_Z = 0.25
HEAT_Z = 0.06
EGO_HEIGHT_M = 1.7
EGO_COLOUR = (255, 128, 32)
PROBE_COLOUR = (0, 230, 255)
WHAT_IF_COLOUR = (170, 255, 60)
GOAL_COLOUR = (255, 255, 255)
TOPK_COLOUR = (255, 200, 0)
HEAT_OPACITY = 0.9  # at value 1
HEAT_FLOOR_OPACITY = 0.2  # at values up to 0.5
WHAT_IF_GAP_M = 4.0  # between the BEV and the what-if panel beside it
HEAT_CLEAR_BELOW = 0.02  # values up to this are not drawn at all
COMPARED_OPACITY = 0.45
# The egos of compared models often share a pose (all start on the log): each model's label sits
# its own step behind and above its ego, so the labels stack instead of covering one another
# whichever way the camera looks (behind: apart from above; above: apart in the chase view).
EGO_LABEL_STEP_BACK_M = 4.0
EGO_LABEL_STEP_UP_M = 1.5
GOAL_LABEL_Z = max(AGENT_HEIGHTS_M.values()) + 1.0  # above the tallest agent box, off a parked car's roof


class Layer(enum.Enum):
    """What the layer toggles show and hide."""

    RASTER = "raster"
    MAP = "map"
    AGENTS = "agents"
    HEATMAP = "heatmap"
    GROUND_TRUTH = "ground truth"
    PLAN = "plan"
    LOG_FUTURE = "log future"
    GOALS = "goals"
    WHAT_IF = "what-if"


LAYER_NODES = {
    Layer.RASTER: ("/bev/raster",),
    Layer.MAP: ("/map",),
    Layer.AGENTS: ("/agents", "/ego", "/compared"),
    Layer.HEATMAP: ("/bev/heatmap",),
    Layer.GROUND_TRUTH: ("/bev/ground_truth",),
    Layer.PLAN: ("/plan",),
    Layer.LOG_FUTURE: ("/log_future",),
    Layer.GOALS: ("/goals",),
    Layer.WHAT_IF: ("/what_if",),
}
HIDDEN_AT_START = (Layer.GROUND_TRUTH,)


class CameraPreset(enum.Enum):
    FREE = "free"
    TOP = "follow from above"
    CHASE = "chase"


@dataclass(frozen=True)
class CameraPose:
    position: np.ndarray  # (3,)
    look_at: np.ndarray  # (3,)
    up: np.ndarray  # (3,)


def camera_pose(preset: CameraPreset, ego: tuple[float, float, float]) -> CameraPose | None:
    """Where a following camera sits for the ego at display pose `ego` (x, y, yaw); None: free."""
    x, y, yaw = ego
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    at = np.array([x, y, 0.0])
    if preset is CameraPreset.TOP:  # above the BEV's centre, forward pointing up the screen
        centre = at + 16.0 * forward
        return CameraPose(centre + np.array([0.0, 0.0, 90.0]), centre, forward)
    if preset is CameraPreset.CHASE:
        return CameraPose(at - 18.0 * forward + np.array([0.0, 0.0, 9.0]), at + 20.0 * forward,
                          np.array([0.0, 0.0, 1.0]))
    return None


def yaw_wxyz(yaw: np.ndarray | float) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) of rotations by `yaw` about +z."""
    half = np.asarray(yaw, np.float64) / 2.0
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, zeros, np.sin(half)], -1)


def bev_local_xy(config: BevConfig) -> np.ndarray:
    """(H, W, 2) local metres of the pixel centres in the BEV frame node (see module doc)."""
    rows, cols = np.mgrid[0:config.height_px, 0:config.width_px].astype(np.float64)
    return config.pixel_to_raster_m(np.stack([rows, cols], -1))


def bev_image_centre(config: BevConfig) -> np.ndarray:
    """(3,) local position of the image's centre in the BEV frame node."""
    centre = config.pixel_to_raster_m(np.array([(config.height_px - 1) / 2, (config.width_px - 1) / 2]))
    return np.append(centre, 0.0)


def height_field_faces(height: int, width: int) -> np.ndarray:
    """(2 (H-1) (W-1), 3) uint32 triangles of a grid of H x W vertices (row-major), upward."""
    r, c = np.mgrid[0:height - 1, 0:width - 1]
    i = (r * width + c).ravel()
    # rows run towards -y, columns towards +x: (i, i + W, i + 1) is counter-clockwise from above
    return np.concatenate([np.stack([i, i + width, i + 1], -1),
                           np.stack([i + 1, i + width, i + width + 1], -1)]).astype(np.uint32)


def heat_alpha(values: np.ndarray, opacity: float = HEAT_OPACITY) -> np.ndarray:
    """Opacity of heatmap values in [0, 1]: clear at ~0 and faint up to 0.5 (the ground truth's
    "drivable, not preferred" level), so the raster and the agents show through but at the peaks."""
    v = np.asarray(values, np.float32)
    return np.where(v > HEAT_CLEAR_BELOW,
                    HEAT_FLOOR_OPACITY + (opacity - HEAT_FLOOR_OPACITY) * np.clip(2 * v - 1, 0, 1), 0.0)


def heat_rgba(values: np.ndarray, opacity: float = HEAT_OPACITY) -> np.ndarray:
    """(H, W) values in [0, 1] -> (H, W, 4) uint16 linear RGBA: viridis (heatviz.palette, as the
    Rerun viewer draws it), with heat_alpha's opacity."""
    v = np.asarray(values, np.float32)
    srgb = viridis_rgb(v).astype(np.float64) / 255.0
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    alpha = heat_alpha(v, opacity)
    return np.round(np.concatenate([linear, alpha[..., None]], -1) * 65535).astype(np.uint16)


def masked_heatmap(heatmap: np.ndarray, region: np.ndarray | None) -> np.ndarray:
    """The heatmap (H, W) with 0 outside `region` (H, W) bool: clear and flat there when drawn."""
    return heatmap if region is None else np.where(region, heatmap, 0.0).astype(np.float32)


ROAD_GREY = (90, 90, 90)  # the raster's drivable area, what the heatmap is mostly seen over


def colour_bar(width: int = 300, height: int = 18) -> np.ndarray:
    """(height + 16, width, 3) uint8: the heatmap colour map from 0 (left) to 1 (right), blended
    over the road's grey as the height field is, with ticks at 0, 0.5 and 1 below it."""
    import cv2

    values = np.linspace(0.0, 1.0, width, dtype=np.float32)[None]
    alpha = heat_alpha(values)[..., None]
    bar = np.round(alpha * viridis_rgb(values) + (1 - alpha) * np.array(ROAD_GREY)).astype(np.uint8)
    image = np.full((height + 16, width, 3), 255, np.uint8)
    image[:height] = np.repeat(bar, height, 0)
    for value, text in ((0.0, "0"), (0.5, "0.5"), (1.0, "1")):
        x = round(value * (width - 1))
        image[height:height + 4, max(x - 1, 0):x + 1] = 0
        (w, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)
        cv2.putText(image, text, (min(max(x - w // 2, 0), width - w), height + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return image


def ego_label_position(model_index: int, ego_length_m: float) -> np.ndarray:
    """(3,) where model `model_index`'s label sits in its ego's frame: stacked behind and above."""
    return np.array([-(ego_length_m / 2 + EGO_LABEL_STEP_BACK_M * model_index), 0.0,
                     EGO_HEIGHT_M + 0.5 + EGO_LABEL_STEP_UP_M * model_index])


def height_field_glb(local_xy: np.ndarray, heights: np.ndarray, rgba: np.ndarray, faces: np.ndarray) -> bytes:
    """A binary glTF 2.0 mesh: vertices at `local_xy` (H, W, 2) lifted to `heights` (H, W),
    coloured `rgba` (H, W, 4) uint16 linear, unlit, blended, both sides; `faces` from
    height_field_faces. Written directly: a few array copies, no mesh library in the loop."""
    positions = np.concatenate([local_xy, heights[..., None]], -1).reshape(-1, 3).astype(np.float32)
    colours = np.ascontiguousarray(rgba.reshape(-1, 4), np.uint16)
    views = [positions.tobytes(), colours.tobytes(), faces.tobytes()]
    offsets = np.cumsum([0] + [len(v) for v in views])
    doc = {
        "asset": {"version": "2.0", "generator": "heatviz"},
        "extensionsUsed": ["KHR_materials_unlit"],
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "COLOR_0": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0.0},
                       "alphaMode": "BLEND", "doubleSided": True, "extensions": {"KHR_materials_unlit": {}}}],
        "buffers": [{"byteLength": int(offsets[-1])}],
        "bufferViews": [{"buffer": 0, "byteOffset": int(offsets[k]), "byteLength": len(views[k]), "target": target}
                        for k, target in enumerate((34962, 34962, 34963))],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": len(positions), "type": "VEC3",
             "min": positions.min(0).tolist(), "max": positions.max(0).tolist()},
            {"bufferView": 1, "componentType": 5123, "normalized": True, "count": len(colours), "type": "VEC4"},
            {"bufferView": 2, "componentType": 5125, "count": faces.size, "type": "SCALAR"},
        ],
    }
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary = b"".join(views)  # every view's length is a multiple of 4
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join([struct.pack("<III", 0x46546C67, 2, total), struct.pack("<II", len(text), 0x4E4F534A), text,
                     struct.pack("<II", len(binary), 0x004E4942), binary])


def polyline_segments(points: np.ndarray, z: float) -> np.ndarray:
    """(P, 2) polyline -> (P - 1, 2, 3) float32 segments at height z."""
    return _polyline_points(np.concatenate([points, np.full((len(points), 1), z)], -1))


def _segments(polylines, z: float, closed: bool = False) -> np.ndarray:
    parts = [polyline_segments(np.concatenate([p, p[:1]]) if closed else p, z) for p in polylines]
    return np.concatenate(parts) if parts else np.zeros((0, 2, 3), np.float32)


@dataclass(frozen=True)
class AgentInstances:
    """One box per track, all (N, ...): invalid tracks get zero scale."""

    positions: np.ndarray  # (N, 3)
    wxyzs: np.ndarray  # (N, 4)
    scales: np.ndarray  # (N, 3) length, width, height
    colours: np.ndarray  # (N, 3) uint8


def agent_instances(scene: Scene, t: int, rows: AgentStates, origin: np.ndarray) -> AgentInstances:
    a = scene.agents
    kinds = [AgentKind(int(k)) for k in a.kind]
    heights = np.array([AGENT_HEIGHTS_M[k] for k in kinds])
    valid = rows.valid.astype(np.float64)
    positions = np.stack([rows.x - origin[0], rows.y - origin[1], heights / 2], -1)
    scales = np.stack([a.length[t], a.width[t], heights], -1) * valid[:, None]
    colours = np.array([AGENT_COLOURS[k] for k in kinds], np.uint8).reshape(-1, 3)
    return AgentInstances(positions, yaw_wxyz(rows.yaw), scales, colours)


@dataclass(frozen=True)
class SceneStep:
    """What one recorded step shows, in display coordinates (world minus origin).

    ego (3,) x, y, yaw; bev_frame the raster's BevFrame (world); composite (H, W, 3) uint8;
    heatmap and truth (H, W) or None; goal_region (H, W) bool where the heatmap is shown by
    default (None: no heatmap); plan and log_future (21, 3) polylines from the ego; goal (3,) or
    None and goal_value its heatmap value; topk (K, 3); stop_colours (S, 2, 3) uint8 per
    stop-line segment end.
    """

    ego: tuple[float, float, float]
    bev_frame: BevFrame
    composite: np.ndarray | None
    heatmap: np.ndarray | None
    goal_region: np.ndarray | None
    truth: np.ndarray | None
    agents: AgentInstances
    plan: np.ndarray | None
    log_future: np.ndarray
    goal: np.ndarray | None
    goal_value: float | None
    topk: np.ndarray
    stop_colours: np.ndarray


def _lift(points: np.ndarray, origin: np.ndarray, z: float) -> np.ndarray:
    return np.concatenate([points - origin, np.full((len(points), 1), z)], -1)


def scene_step(scene: Scene, record: StepRecord, origin: np.ndarray, bev: BevConfig) -> SceneStep:
    """The step's layers (heatviz.step_view, computed once) placed in display coordinates."""
    view = step_view(scene, record)
    e = record.ego
    frame = view.frame if view.frame is not None else bev.frame(e.pose)
    plan_line = _lift(view.plan_world, origin, LINE_Z) if view.plan_world is not None else None
    goal = _lift(frame.pixel_to_world(view.goal_px)[None], origin, LINE_Z)[0] if view.goal_px is not None else None
    topk = _lift(frame.pixel_to_world(view.modes_px), origin, LINE_Z) if len(view.modes_px) else np.zeros((0, 3))
    return SceneStep(
        ego=(e.x - origin[0], e.y - origin[1], e.yaw), bev_frame=frame,
        composite=record.raster.composite() if record.raster is not None else None, heatmap=view.heatmap,
        goal_region=view.goal_region, truth=record.target.heatmap if record.target is not None else None,
        agents=agent_instances(scene, record.t, view.agents, origin), plan=plan_line,
        log_future=_lift(view.log_future_world, origin, LINE_Z), goal=goal, goal_value=view.goal_value, topk=topk,
        stop_colours=stop_line_colours(scene, record.t),
    )


def _light_stops(scene: Scene):
    return [s for s in scene.map.stop_lines if s.light_id is not None]


def stop_line_colours(scene: Scene, t: int) -> np.ndarray:
    """(S, 2, 3) uint8: each segment of the light-controlled stop lines in its light's colour."""
    colours = [np.broadcast_to(np.array(LIGHT_COLOURS[LightState(int(scene.light_states[t, s.light_id]))], np.uint8),
                               (len(s.points) - 1, 2, 3)) for s in _light_stops(scene)]
    return np.concatenate(colours) if colours else np.zeros((0, 2, 3), np.uint8)


def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    """A unit cube centred at the origin: vertices (8, 3), faces (12, 3) wound outwards."""
    v = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))]
    return v, np.array(faces, np.uint32)


class SceneNodes:
    """Every node of the scene, built once for `scene`; `show` moves and refills them for a step,
    `show_egos` places the compared models' egos, `show_what_if` and `show_probe` draw the
    probes' answers. `models` names the compared models (one ego each). Call inside
    server.atomic()."""

    def __init__(self, api: viser.SceneApi, scene: Scene, origin: np.ndarray, bev: BevConfig,
                 heat_height_m: float = 4.0, models: tuple[str, ...] = ("ego",)) -> None:
        self.api, self.scene, self.origin, self.bev = api, scene, np.asarray(origin, float), bev
        self.heat_height_m = heat_height_m
        self.models = tuple(models)
        self.full_heatmap = False  # True: the unmasked heatmap, unsupervised band and all
        self._what_if_plan = None  # (raster, plan) of the what-if answer shown, redrawn on a toggle
        self._local_xy = bev_local_xy(bev)
        self._faces = height_field_faces(*bev.shape)
        self.handles: dict[str, viser.SceneNodeHandle] = {}
        self.layers_on: frozenset[Layer] = frozenset(Layer) - frozenset(HIDDEN_AT_START)
        self._empty: set[Layer] = {Layer.WHAT_IF}  # layers with nothing to show yet
        self.view: SceneStep | None = None
        self._build_map()
        self._build_step_nodes()
        self._build_probe_nodes()
        self._apply_visibility()

    # building -------------------------------------------------------------------------------

    def _add(self, handle: viser.SceneNodeHandle) -> viser.SceneNodeHandle:
        self.handles[handle.name] = handle
        return handle

    def _lines(self, name: str, segments: np.ndarray, colour, thickness: float, **kwargs) -> None:
        if len(segments):
            self._add(self.api.add_line_segments(name, segments, colour, thickness=thickness, **kwargs))

    def _build_map(self) -> None:
        api, m, o = self.api, self.scene.map, self.origin
        self._add(api.add_frame("/map", show_axes=False))
        shifted = lambda polylines: [p - o for p in polylines]
        self._lines("/map/drivable_area", _segments(shifted(m.drivable_areas), MAP_Z, closed=True), (110, 110, 110), 0.08)
        self._lines("/map/lane_boundaries", _segments(shifted(b for ln in m.lanes for b in (ln.left_boundary,
                                                                                         ln.right_boundary)), MAP_Z),
                    (215, 215, 215), 0.1)
        self._lines("/map/lane_centrelines", _segments(shifted(ln.centreline for ln in m.lanes), MAP_Z),
                    (120, 120, 170), 0.05)
        self._lines("/map/crosswalks", _segments(shifted(m.crosswalks), MAP_Z, closed=True), (235, 235, 235), 0.15)
        if self.scene.route is not None:
            self._lines("/map/route", _segments([self.scene.route.polyline - o], MAP_Z + 0.01), (60, 200, 255), 0.25)
        stops = _segments(shifted(s.points for s in _light_stops(self.scene)), MAP_Z + 0.02)
        if len(stops):
            self._add(self.api.add_line_segments("/map/stop_lines", stops,
                                                 stop_line_colours(self.scene, 0), thickness=0.5))

    def _build_step_nodes(self) -> None:
        api, n, bev = self.api, self.scene.agents.num_agents, self.bev
        if n:
            vertices, faces = _unit_box()
            self._add(api.add_batched_meshes_simple(
                "/agents", vertices, faces, np.tile([1.0, 0, 0, 0], (n, 1)), np.zeros((n, 3)),
                batched_scales=np.zeros((n, 3)), batched_colors=np.full((n, 3), 128, np.uint8), lod="off",
                flat_shading=True))
        e = self.scene.ego
        self._add(api.add_box("/ego", EGO_COLOUR, (e.length, e.width, EGO_HEIGHT_M)))
        self._add(api.add_label("/ego/label", self.models[0], position=ego_label_position(0, e.length),
                                anchor="bottom-center"))
        compared = self.models if len(self.models) > 1 else ()
        if compared:
            self._add(api.add_frame("/compared", show_axes=False))
        for k, name in enumerate(compared):
            colour = EGO_COLOURS[k % len(EGO_COLOURS)]
            self._add(api.add_box(f"/compared/{k}", colour, (e.length, e.width, EGO_HEIGHT_M), opacity=COMPARED_OPACITY,
                                  cast_shadow=False, receive_shadow=False, visible=False))
            self._add(api.add_label(f"/compared/{k}/label", name, position=ego_label_position(k, e.length),
                                    anchor="bottom-center"))
        blank = np.zeros(bev.shape + (3,), np.uint8)
        size = (bev.width_px * bev.pixel_size_m, bev.height_px * bev.pixel_size_m)
        for root in ("/bev", "/what_if"):
            self._add(api.add_frame(root, show_axes=False))
            self._add(api.add_image(f"{root}/raster", blank, *size, format="png", position=bev_image_centre(bev),
                                    cast_shadow=False, receive_shadow=False))
        flat = self._glb(np.zeros(bev.shape, np.float32), 0.0)
        for name in ("/bev/heatmap", "/bev/ground_truth", "/what_if/heatmap"):
            self._add(api.add_glb(name, flat, cast_shadow=False, receive_shadow=False))
        self._add(api.add_frame("/goals", show_axes=False))
        self._add(api.add_point_cloud("/goals/topk", np.zeros((1, 3), np.float32), TOPK_COLOUR, point_size=0.9,
                                      point_shape="circle", precision="float32"))
        self._add(api.add_icosphere("/goals/chosen", 0.6, GOAL_COLOUR))
        self._add(api.add_label("/goals/chosen/label", "goal", position=(0.0, 0.0, GOAL_LABEL_Z - LINE_Z),
                                anchor="bottom-left", font_screen_scale=0.8))
        line = np.zeros((20, 2, 3), np.float32)
        self._add(api.add_line_segments("/plan", line, PLAN_COLOUR, thickness=0.35))
        self._add(api.add_line_segments("/log_future", line, LOG_FUTURE_COLOUR, thickness=0.2))
        self._add(api.add_line_segments("/what_if/plan", line, WHAT_IF_COLOUR, thickness=0.35))
        self._add(api.add_icosphere("/what_if/goal", 0.6, WHAT_IF_COLOUR))
        self._add(api.add_label("/what_if/label", "what if", position=(0.0, 0.0, 3.0)))

    def _build_probe_nodes(self) -> None:
        self._add(self.api.add_frame("/probe", show_axes=False, visible=False))
        self._add(self.api.add_line_segments("/probe/plan", np.zeros((20, 2, 3), np.float32), PROBE_COLOUR,
                                             thickness=0.35))
        self._add(self.api.add_icosphere("/probe/goal", 0.7, PROBE_COLOUR))

    def _glb(self, values: np.ndarray, height_m: float, region: np.ndarray | None = None) -> bytes:
        """The height field of `values` (H, W), masked to `region` unless full_heatmap."""
        values = np.clip(np.asarray(values, np.float32), 0.0, 1.0)
        if not self.full_heatmap:
            values = masked_heatmap(values, region)
        return height_field_glb(self._local_xy, HEAT_Z + height_m * values, heat_rgba(values), self._faces)

    # per step -------------------------------------------------------------------------------

    def toggle(self, layer: Layer, visible: bool) -> None:
        """Show or hide a layer (remembered across steps)."""
        self.layers_on = self.layers_on | {layer} if visible else self.layers_on - {layer}
        self._apply_visibility()

    def _apply_visibility(self) -> None:
        for layer, names in LAYER_NODES.items():
            shown = layer in self.layers_on and layer not in self._empty
            for name in names:
                if name in self.handles:
                    self.handles[name].visible = shown

    def _frame_pose(self, frame: BevFrame, lateral_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and wxyz (4,) of a BEV frame node, moved `lateral_m` to the frame's left."""
        yaw = frame.frame_yaw
        x, y = np.asarray(frame.ego_pose[:2]) - self.origin
        return np.array([x - lateral_m * np.sin(yaw), y + lateral_m * np.cos(yaw), 0.0]), yaw_wxyz(yaw)

    def show(self, view: SceneStep) -> None:
        h = self.handles
        self.view = view
        h["/bev"].position, h["/bev"].wxyz = self._frame_pose(view.bev_frame)
        h["/bev/raster"].image = np.ascontiguousarray(  # viser draws image row 0 at -y
            view.composite[::-1] if view.composite is not None else np.zeros(self.bev.shape + (3,), np.uint8))
        if view.heatmap is not None:
            h["/bev/heatmap"].glb_data = self._glb(view.heatmap, self.heat_height_m, view.goal_region)
        if view.truth is not None:
            h["/bev/ground_truth"].glb_data = self._glb(view.truth, self.heat_height_m)
        if "/agents" in h:
            a, agents = view.agents, h["/agents"]
            agents.batched_positions, agents.batched_wxyzs = a.positions, a.wxyzs
            agents.batched_scales, agents.batched_colors = a.scales, a.colours
        x, y, yaw = view.ego
        h["/ego"].position, h["/ego"].wxyz = (x, y, EGO_HEIGHT_M / 2), yaw_wxyz(yaw)
        if view.plan is not None:
            h["/plan"].points = _polyline_points(view.plan)
        h["/log_future"].points = _polyline_points(view.log_future)
        if view.goal is not None:
            h["/goals/chosen"].position = view.goal
            h["/goals/chosen/label"].text = ("goal" if view.goal_value is None
                                             else f"goal {format_number(view.goal_value)}")
        h["/goals/chosen"].visible = view.goal is not None
        if len(view.topk):
            h["/goals/topk"].points = view.topk.astype(np.float32)
        h["/goals/topk"].visible = len(view.topk) > 0
        if "/map/stop_lines" in h:
            h["/map/stop_lines"].colors = view.stop_colours
        self._empty = ({Layer.HEATMAP} if view.heatmap is None else set()) | (
            {Layer.GROUND_TRUTH} if view.truth is None else set()) | ({Layer.PLAN} if view.plan is None else set()) | (
            self._empty & {Layer.WHAT_IF})
        self._apply_visibility()

    def set_heat_height(self, height_m: float) -> None:
        """Redraw the height fields `height_m` tall at value 1."""
        self.heat_height_m = height_m
        if self.view is not None:
            self.show(self.view)

    def set_full_heatmap(self, full: bool) -> None:
        """Draw the predicted heatmaps whole (True) or on their goal region only (False)."""
        self.full_heatmap = full
        if self.view is not None:
            self.show(self.view)
        if self._what_if_plan is not None:
            raster, plan = self._what_if_plan
            self.handles["/what_if/heatmap"].glb_data = self._glb(plan.heatmap, self.heat_height_m,
                                                                  goal_region(plan, raster, self.bev.shape))

    def show_egos(self, shown: int, poses: list[tuple[float, float, float] | None]) -> None:
        """The compared models' egos at this step: `poses[k]` model k's display (x, y, yaw), None
        where it has no record; model `shown` is the solid /ego, the others translucent."""
        h = self.handles
        h["/ego/label"].text = self.models[shown]
        h["/ego/label"].position = ego_label_position(shown, self.scene.ego.length)
        for k, pose in enumerate(poses if len(self.models) > 1 else ()):
            box = h[f"/compared/{k}"]
            box.visible = k != shown and pose is not None
            if box.visible:
                x, y, yaw = pose
                box.position, box.wxyz = (x, y, EGO_HEIGHT_M / 2), yaw_wxyz(yaw)

    def show_what_if(self, raster, plan, label: str) -> None:
        """The what-if answer beside the BEV: its raster (planner_core.bev.raster.Raster), the plan's
        heatmap, waypoints and goal, in the raster's own pixels (a moved ego shows as the world
        shifting under it). raster None hides the panel."""
        h = self.handles
        self._empty = self._empty - {Layer.WHAT_IF} if raster is not None else self._empty | {Layer.WHAT_IF}
        self._apply_visibility()
        if raster is None or self.view is None:
            self._what_if_plan = None
            return
        offset = self.bev.height_px * self.bev.pixel_size_m + WHAT_IF_GAP_M
        h["/what_if"].position, h["/what_if"].wxyz = self._frame_pose(self.view.bev_frame, offset)
        h["/what_if/raster"].image = np.ascontiguousarray(raster.composite()[::-1])
        h["/what_if/heatmap"].visible = plan.heatmap is not None
        self._what_if_plan = (raster, plan) if plan.heatmap is not None else None
        if plan.heatmap is not None:
            h["/what_if/heatmap"].glb_data = self._glb(plan.heatmap, self.heat_height_m,
                                                       goal_region(plan, raster, self.bev.shape))
        to_raster = _rotation(-raster.frame.rotation_offset_rad)  # ego frame -> raster frame
        line = np.concatenate([np.zeros((1, 2)), plan.waypoints[:, :2] @ to_raster.T])
        line = np.concatenate([line, np.full((len(line), 1), LINE_Z)], -1)
        h["/what_if/plan"].points = _polyline_points(line)
        goal = line[-1] if plan.goal_m is None else np.append(np.asarray(plan.goal_m) @ to_raster.T, LINE_Z)
        h["/what_if/goal"].position = goal
        h["/what_if/label"].text = f"what if: {label}"
        h["/what_if/label"].position = (0.0, self.bev.ego_row * self.bev.pixel_size_m - 2.0, 3.0)

    def show_probe(self, goal_world: np.ndarray | None, waypoints_world: np.ndarray | None,
                   ego_world: np.ndarray | None) -> None:
        """The clicked goal (2,) and the waypoints (20, 2) for it from the ego (2,), world
        coordinates; None hides them."""
        h = self.handles
        h["/probe"].visible = goal_world is not None
        if goal_world is None:
            return
        line = _lift(np.concatenate([ego_world[None], waypoints_world]), self.origin, LINE_Z + 0.05)
        h["/probe/plan"].points = _polyline_points(line)
        h["/probe/goal"].position = _lift(np.asarray(goal_world)[None], self.origin, LINE_Z)[0]



def _polyline_points(line: np.ndarray) -> np.ndarray:
    """(P, 3) polyline -> (P - 1, 2, 3) float32 segment end points."""
    return np.stack([line[:-1], line[1:]], 1).astype(np.float32)


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])
