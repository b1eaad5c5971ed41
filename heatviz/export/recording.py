"""A saved replay (.rrd) read back into ExportSteps through Rerun's chunk reader
(rerun.chunk.RrdReader, as tests/rrd_query.py reads recordings): the entities the sink logged for
the BEV and the world, per log step (the `step` timeline; `time` gives its seconds), the static map, and the recording's
properties (scene id, planners). Rerun 0.41's dataframe query (ChunkStore.reader) needs the
optional `datafusion` package; reading chunks needs nothing beyond rerun-sdk and pyarrow."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from heatviz.export.layers import BevLayers, EgoLayers, ExportError, ExportStep, WorldBoxes, WorldLayers
from heatviz.palette import EGO_COLOURS, MAP_LAYER_COLOURS
from heatviz.rerun_sink import HEATMAP_OPACITY, STEP_TIMELINE, TIME_TIMELINE
from planner_core.bev.raster import RasterConfig


@dataclass(frozen=True)
class RecordingInfo:
    """What a heatviz .rrd holds: its scene id, its planners in order, its steps (sorted log
    steps every chosen planner has), its step length, and the static map (map_lines' layers)."""

    scene_id: str
    planners: tuple[str, ...]
    steps: tuple[int, ...]
    dt: float
    map: dict[str, list[np.ndarray]]


# ChannelDatatype codes of Rerun's ImageFormat, and channel counts of its ColorModel codes
_IMAGE_DTYPES = {6: np.uint8, 8: np.uint16, 34: np.float32}
_COLOUR_CHANNELS = {None: 1, 1: 1, 2: 3, 3: 4}


def _rgb(packed: int) -> tuple[int, int, int]:
    """Rerun's packed 0xRRGGBBAA colour -> (r, g, b)."""
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


RANGE_VALUES = ("low", "high")  # the AnyValues of a colour bar's /range: the values its layer shows


def _range(rows: _Rows, entity: str, t: int) -> tuple[float, float] | None:
    low, high = (rows.get(entity, t, name) for name in RANGE_VALUES)
    if low is None or high is None or not low.as_py() or not high.as_py():
        return None
    return float(low.as_py()[0]), float(high.as_py()[0])


class _Rows:
    """Per entity, per log step: the values of the components read, as arrow scalars; the
    seconds of each step on the scene's clock (the `time` timeline)."""

    def __init__(self) -> None:
        self.by_entity: dict[str, dict[int, dict[str, object]]] = {}
        self.static: dict[str, dict[str, object]] = {}
        self.time_s: dict[int, float] = {}

    def get(self, entity: str, frame: int, component: str):
        row = self.by_entity.get(entity, {}).get(frame)
        return None if row is None else row.get(component)


def _read_rows(path: Path, wanted) -> tuple[_Rows, dict[str, object]]:
    """The rows of the entities `wanted(entity)` accepts, and the heatviz recording properties."""
    import rerun.chunk as rrc

    rows, properties = _Rows(), {}
    for chunk in rrc.RrdReader(path).stream():
        entity = str(chunk.entity_path)
        if entity == "/__properties/heatviz":
            batch = chunk.to_record_batch()
            properties = {name: batch.column(name)[0].as_py() for name in batch.schema.names
                          if not name.startswith("rerun.")}  # each a list: AnyValues are batches
            continue
        if not wanted(entity):
            continue
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n or n in RANGE_VALUES]
        if chunk.is_static:
            target = rows.static.setdefault(entity, {})
            for name in names:
                value = batch.column(name)[batch.num_rows - 1]
                if value.is_valid:
                    target[name] = value
            continue
        if STEP_TIMELINE not in batch.schema.names:
            continue
        frames = batch.column(STEP_TIMELINE).to_pylist()
        times = (batch.column(TIME_TIMELINE).to_pylist() if TIME_TIMELINE in batch.schema.names
                 else [None] * len(frames))
        per_frame = rows.by_entity.setdefault(entity, {})
        for i, frame in enumerate(frames):
            if frame is None:
                continue
            if times[i] is not None:
                rows.time_s[frame] = times[i].total_seconds()
            target = per_frame.setdefault(frame, {})
            for name in names:
                value = batch.column(name)[i]
                if value.is_valid:
                    target[name] = value
    return rows, properties


def _pixels(rows: _Rows, entity: str, frame: int, archetype: str = "Image") -> np.ndarray | None:
    """(H, W, channels) uint8 of an 8-bit image row of `archetype` (Image, SegmentationImage), or None."""
    buffer, fmt = rows.get(entity, frame, f"{archetype}:buffer"), rows.get(entity, frame, f"{archetype}:format")
    if buffer is None or fmt is None:
        return None
    fmt = fmt.as_py()[0]
    dtype, channels = _IMAGE_DTYPES.get(fmt["channel_datatype"]), _COLOUR_CHANNELS.get(fmt.get("color_model"))
    if dtype is not np.uint8 or channels is None:
        return None
    data = buffer.values[0].values.to_numpy(zero_copy_only=False)
    return np.asarray(data, np.uint8).reshape(fmt["height"], fmt["width"], channels)


def _image(rows: _Rows, entity: str, frame: int) -> np.ndarray | None:
    """An RGB or RGBA image row, (H, W, 3 | 4) uint8."""
    image = _pixels(rows, entity, frame)
    return image if image is not None and image.shape[-1] in (3, 4) else None


def _class_colours(rows: _Rows, entity: str) -> np.ndarray | None:
    """(256, 4) uint8 RGBA by class id of `entity`'s static AnnotationContext (clear where it names none)."""
    context = rows.static.get(entity, {}).get("AnnotationContext:context")
    if context is None:
        return None
    table = np.zeros((256, 4), np.uint8)
    for entry in (context.as_py() or [[]])[0]:  # a batch of one context
        packed = entry["class_description"]["info"]["color"]
        if packed is not None and 0 <= entry["class_id"] < 256:
            table[entry["class_id"]] = (*_rgb(packed), packed & 255)
    return table


def _overlay(rows: _Rows, entity: str, frame: int) -> tuple[np.ndarray | None, object]:
    """A colour overlay row as (H, W, 4) RGBA and its opacity component: an RGBA image, or a
    segmentation image of levels coloured by its entity's annotation context."""
    rgba = _image(rows, entity, frame)
    if rgba is not None:
        return (rgba if rgba.shape[-1] == 4 else None), rows.get(entity, frame, "Image:opacity")
    levels, colours = _pixels(rows, entity, frame, "SegmentationImage"), _class_colours(rows, entity)
    if levels is None or colours is None:
        return None, None
    return colours.take(levels[..., 0], axis=0), rows.get(entity, frame, "SegmentationImage:opacity")


def _points(value, dims: int = 2) -> np.ndarray:
    """A list of fixed-size points (arrow) -> (N, dims) float64."""
    if value is None or not len(value.values):
        return np.zeros((0, dims))
    return np.asarray(value.values.flatten().to_numpy(zero_copy_only=False), np.float64).reshape(-1, dims)


def _strips(value, dims: int) -> list[np.ndarray]:
    """A list of line strips (arrow) -> [(P, 2)] (z dropped)."""
    if value is None:
        return []
    return [np.asarray(strip, np.float64).reshape(-1, dims)[:, :2] for strip in value.as_py()]


def _first_strip(value, dims: int) -> np.ndarray | None:
    strips = _strips(value, dims)
    return strips[0] if strips else None


def _colours(value, n: int, default: tuple[int, int, int]) -> list[tuple[int, int, int]]:
    packed = value.as_py() if value is not None else []
    if not packed:
        return [default] * n
    return [_rgb(p) for p in packed] if len(packed) == n else [_rgb(packed[0])] * n


def _yaw_of_quaternions(value, n: int) -> np.ndarray:
    q = _points(value, 4)
    return 2.0 * np.arctan2(q[:, 2], q[:, 3]) if len(q) == n else np.zeros(n)


def _boxes(rows: _Rows, entity: str, frame: int) -> WorldBoxes:
    centres = _points(rows.get(entity, frame, "Boxes3D:centers"), 3)[:, :2]
    n = len(centres)
    if not n:
        return WorldBoxes.empty()
    half = _points(rows.get(entity, frame, "Boxes3D:half_sizes"), 3)[:, :2]
    colours = _colours(rows.get(entity, frame, "Boxes3D:colors"), n, (128, 128, 128))
    return WorldBoxes(centres, half if len(half) == n else np.ones((n, 2)),
                      _yaw_of_quaternions(rows.get(entity, frame, "Boxes3D:quaternions"), n),
                      np.array(colours, np.uint8))


class RecordingError(ExportError):
    """A recording that cannot be exported: missing, unreadable, or no heatviz replay."""


class Recording:
    """A saved replay (.rrd) read back through Rerun's chunk reader (rerun.chunk.RrdReader): the
    entities the chosen views draw, per log step. `planners` are those it recorded, in order."""

    def __init__(self, path: Path, with_bev: bool = True, with_world: bool = True) -> None:
        if not path.is_file():
            raise RecordingError(f"recording {str(path)!r} does not exist" if not path.exists()
                                 else f"recording {str(path)!r} is not a file; give a .rrd file")
        try:
            self._rows, properties = _read_rows(path, lambda e: _wanted_entity(e, with_bev, with_world))
        except (RuntimeError, OSError, ValueError) as exc:  # the reader reports bad bytes as RuntimeError
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            reason = reason.removeprefix(f"Failed to read RRD file at {path}: ")
            raise RecordingError(f"{str(path)!r} is not a readable Rerun recording (.rrd): {reason}") from None
        self.path = path
        self.planners: tuple[str, ...] = tuple(properties.get("planners") or ())
        if not self.planners:
            raise RecordingError(f"{str(path)!r} holds no heatviz replay (no planners in its properties); "
                                 "export a recording saved by `heatviz replay --save`, or give a scene id")
        self.scene_id = str((properties.get("scene_id") or [path.stem])[0])
        self._reactive = any(f"/world/{p}/agents" in self._rows.by_entity for p in self.planners)

    def info(self, planners: Sequence[str] | None = None) -> RecordingInfo:
        """What the recording holds for `planners` (None: all it recorded): the steps every one
        of them has, the step length (from the time timeline), the static map."""
        chosen = tuple(planners) if planners else self.planners
        missing = [p for p in chosen if p not in self.planners]
        if missing:
            raise ExportError(f"{str(self.path)!r} holds no planner {', '.join(missing)}; it holds "
                              f"{', '.join(self.planners)}")
        rows = self._rows
        steps = None
        for planner in chosen:
            frames = set(rows.by_entity.get(f"/world/{planner}/ego", {}))
            steps = frames if steps is None else steps & frames
        steps = tuple(sorted(steps or ()))
        if not steps:
            raise RecordingError(f"{str(self.path)!r} holds no steps of {', '.join(chosen)}")
        gaps = [(b - a, rows.time_s.get(b, 0.0) - rows.time_s.get(a, 0.0)) for a, b in itertools.pairwise(steps)]
        dts = [seconds / frames for frames, seconds in gaps if frames > 0 and seconds > 0]
        world_map = {layer: _strips(rows.static.get(f"/world/map/{layer}", {}).get("LineStrips3D:strips"), 3)
                     for layer in MAP_LAYER_COLOURS}
        return RecordingInfo(scene_id=self.scene_id, planners=chosen, steps=steps,
                             dt=float(np.median(dts)) if dts else 0.1,
                             map={layer: lines for layer, lines in world_map.items() if lines})

    def step(self, info: RecordingInfo, t: int, with_world: bool = True) -> ExportStep:
        """What log step t shows for info.planners."""
        rows = self._rows
        bev = tuple(_recorded_bev(rows, p, t) for p in info.planners)
        world = _recorded_world(rows, info.planners, t, self._reactive, self.planners) if with_world else None
        return ExportStep(t=t, time_s=rows.time_s.get(t, t * info.dt), bev=bev, world=world)


def read_recording(path: Path, planners: Sequence[str] | None = None, with_world: bool = True
                   ) -> tuple[RecordingInfo, dict[int, ExportStep]]:
    """A saved replay read back: its info for `planners` (None: all recorded) and, by log step,
    what each step shows."""
    recording = Recording(path, with_world=with_world)
    info = recording.info(planners)
    return info, {t: recording.step(info, t, with_world) for t in info.steps}


def _wanted_entity(entity: str, with_bev: bool, with_world: bool) -> bool:
    parts = entity.strip("/").split("/")
    if parts[0] == "world":
        return with_world or (len(parts) == 3 and parts[2] == "ego")  # the egos name the recorded steps
    return with_bev and len(parts) >= 3 and parts[1] == "bev" and parts[2] != "channels"


def _recorded_bev(rows: _Rows, planner: str, t: int) -> BevLayers:
    base = f"/{planner}/bev"
    composite = _image(rows, f"{base}/raster", t)
    overlay, opacity = _overlay(rows, f"{base}/heatmap", t)
    shape = (composite.shape[:2] if composite is not None else overlay.shape[:2] if overlay is not None
             else RasterConfig().bev.shape)
    goal = _points(rows.get(f"{base}/heatmap/goal", t, "Points2D:positions"))
    labels = rows.get(f"{base}/heatmap/goal", t, "Points2D:labels")
    return BevLayers(
        planner=planner, shape=tuple(shape), composite=composite[..., :3] if composite is not None else None,
        heatmap_rgba=overlay,
        heatmap_opacity=float(opacity.as_py()[0]) if opacity is not None and opacity.as_py() else HEATMAP_OPACITY,
        plan_uv=_first_strip(rows.get(f"{base}/plan", t, "LineStrips2D:strips"), 2),
        log_future_uv=_first_strip(rows.get(f"{base}/log_future", t, "LineStrips2D:strips"), 2),
        goal_uv=goal[0] if len(goal) else None,
        goal_text=(labels.as_py() or [""])[0] if labels is not None else "",
        modes_uv=_points(rows.get(f"{base}/heatmap/modes", t, "Points2D:positions")),
        heatmap_range=_range(rows, f"{base}/legend/heatmap/range", t))


def _recorded_world(rows: _Rows, planners: Sequence[str], t: int, reactive: bool,
                    recorded: Sequence[str]) -> WorldLayers:
    agents = _boxes(rows, f"/world/{planners[0]}/agents" if reactive else "/world/agents", t)
    lights = _strips(rows.get("/world/lights", t, "LineStrips3D:strips"), 3)
    light_colours = _colours(rows.get("/world/lights", t, "LineStrips3D:colors"), len(lights), (120, 120, 120))
    egos = []
    for planner in planners:
        entity = f"/world/{planner}/ego"
        position = _points(rows.get(entity, t, "Transform3D:translation"), 3)
        axis_angle = rows.get(entity, t, "Transform3D:rotation_axis_angle")
        yaw = 0.0
        if axis_angle is not None and axis_angle.as_py():
            turn = axis_angle.as_py()[0]
            yaw = float(turn["angle"]) * (1.0 if turn["axis"][2] >= 0 else -1.0)
        half = _points(rows.get(entity, t, "Boxes3D:half_sizes"), 3)
        default = EGO_COLOURS[list(recorded).index(planner) % len(EGO_COLOURS)]
        colour = _colours(rows.get(entity, t, "Boxes3D:colors"), 1, default)[0]
        x, y = (position[0, :2] if len(position) else (0.0, 0.0))
        egos.append(EgoLayers(planner=planner, pose=(float(x), float(y), yaw),
                              half_size=(float(half[0, 0]), float(half[0, 1])) if len(half) else (2.4, 0.95),
                              colour=colour,
                              plan=_first_strip(rows.get(f"/world/{planner}/plan", t, "LineStrips3D:strips"), 3)))
    future = _first_strip(rows.get(f"/world/{planners[0]}/log_future", t, "LineStrips3D:strips"), 3)
    return WorldLayers(agents=agents, lights=tuple(lights), light_colours=tuple(light_colours), egos=tuple(egos),
                       log_future=future)
