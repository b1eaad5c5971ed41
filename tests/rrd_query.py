"""Read back what a recording holds: entity paths, timelines, static entities."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun.chunk as rrc


@dataclass(frozen=True)
class RecordingContents:
    entities: frozenset[str]
    static_entities: frozenset[str]
    timelines: frozenset[str]
    rows_per_entity: dict[str, int]


def read_contents(path: Path) -> RecordingContents:
    entities, static, timelines, rows = set(), set(), set(), {}
    for chunk in rrc.RrdReader(path).stream():
        entity = str(chunk.entity_path)
        entities.add(entity)
        if chunk.is_static:
            static.add(entity)
        timelines.update(chunk.timeline_names)
        rows[entity] = rows.get(entity, 0) + chunk.num_rows
    return RecordingContents(frozenset(entities), frozenset(static), frozenset(timelines), rows)


# ChannelDatatype codes of Rerun's ImageFormat, and channel counts of its ColorModel codes
_DTYPES = {6: np.uint8, 7: np.int8, 8: np.uint16, 9: np.int16, 10: np.uint32, 11: np.int32, 33: np.float16,
           34: np.float32, 35: np.float64}
_CHANNELS = {None: 1, 1: 1, 2: 3, 3: 4, 4: 3, 5: 4}


def rows_of(path: Path, entity: str, component: str) -> list[tuple[int, object]]:
    """(step, value) of every row of `entity` that holds `component` (e.g. "Scalars:scalars"),
    sorted by step (the `step` timeline: the log step index); static rows have step -1."""
    out = []
    for chunk in rrc.RrdReader(path).stream():
        if str(chunk.entity_path) != entity:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        steps = batch.column("step").to_pylist() if "step" in batch.schema.names else [-1] * batch.num_rows
        for step, value in zip(steps, batch.column(component).to_pylist()):
            if value is not None:
                out.append((step, value))
    return sorted(out, key=lambda row: row[0])


def images_of(path: Path, entity: str, archetype: str = "Image") -> dict[int, np.ndarray]:
    """step -> decoded image array (H, W) or (H, W, C) of an Image or DepthImage entity."""
    buffers = dict(rows_of(path, entity, f"{archetype}:buffer"))
    formats = dict(rows_of(path, entity, f"{archetype}:format"))
    images = {}
    for step, (buffer,) in buffers.items():
        (fmt,) = formats[step]
        dtype, channels = _DTYPES[fmt["channel_datatype"]], _CHANNELS[fmt["color_model"]]
        array = np.frombuffer(bytes(buffer), dtype=dtype).reshape(fmt["height"], fmt["width"], channels)
        images[step] = array[..., 0] if channels == 1 else array
    return images


def scalars_of(path: Path, entity: str) -> dict[int, float]:
    return {step: value[0] for step, value in rows_of(path, entity, "Scalars:scalars")}


def times_of(path: Path, entity: str) -> dict[int, float]:
    """step -> seconds on the `time` timeline of every row of `entity`."""
    out = {}
    for chunk in rrc.RrdReader(path).stream():
        if str(chunk.entity_path) != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        for step, time in zip(batch.column("step").to_pylist(), batch.column("time").to_pylist()):
            out[step] = time.total_seconds()
    return out


def static_rows_of(path: Path, entity: str, component: str) -> list[object]:
    """The values of `component` in the static rows of `entity`."""
    out = []
    for chunk in rrc.RrdReader(path).stream():
        if str(chunk.entity_path) == entity and chunk.is_static:
            batch = chunk.to_record_batch()
            if component in batch.schema.names:
                out += [v for v in batch.column(component).to_pylist() if v is not None]
    return out
