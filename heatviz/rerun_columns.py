"""Row logging, sent as columns.

A replay logs some seventy entities per planner and step: thirty raster channels, the ground
truth's parts, the heatmap layers, forty scalars. Building one Rerun archetype per entity and
step (about 0.1 ms of Python each) and logging it made the logging slower than the simulation
it records. `ColumnBuffer` takes the rows the way a RecordingStream does, `set_time(timeline,
sequence=... | duration=...)` and `log(entity, *archetypes)`, and two cheaper ways for the bulk:

- `image(entity, rr.Image | rr.DepthImage | rr.SegmentationImage, pixels, **fields)` keeps only
  the pixels; the archetype is built once per flush and its buffers filled from the stacked rows;
- `scalar(entity, value)` keeps the number; with `series_name`, a series is named the first time
  it appears (a static rr.SeriesLines), which is what a plot's legend and hover show.

Every `flush_every_steps` steps (or on `flush()`) each entity's pending rows go out with one
`rr.send_columns`. The recording holds the same rows at the same times, cut into the same chunks
on every run (flushing on wall time would not be); a live viewer receives them in bursts of that
many steps. Static data goes straight to the stream: it has no time and shadows every row anyway.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import rerun as rr

Timelines = tuple[tuple[str, str], ...]  # (name, "sequence" | "duration") of each timeline set


@dataclass(frozen=True)
class _Arrow:
    """A ready Arrow array in the shape `rr.ComponentColumn` reads."""

    array: pa.Array

    def as_arrow_array(self) -> pa.Array:
        return self.array


@dataclass
class _Rows:
    """The pending rows of one group (an entity with one set of components and timelines): the
    times of each row on each timeline, and each row's payload."""

    times: dict[str, list[float | int]] = field(default_factory=dict)
    payloads: list = field(default_factory=list)

    def add(self, now: dict[str, tuple[str, float | int]], payload) -> None:
        for timeline, (_, value) in now.items():
            self.times.setdefault(timeline, []).append(value)
        self.payloads.append(payload)

    def indexes(self, timelines: Timelines) -> list[rr.TimeColumn]:
        return [rr.TimeColumn(name, sequence=np.asarray(self.times[name], np.int64)) if kind == "sequence"
                else rr.TimeColumn(name, duration=_nanoseconds(self.times[name])) for name, kind in timelines]


def _nanoseconds(seconds: list[float]) -> np.ndarray:
    """Durations in seconds as timedelta64[ns], rounded as `rr.set_time(duration=...)` rounds one
    (Rerun converts a list of floats one by one, a numpy array at once)."""
    return np.round(np.asarray(seconds, np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def component_batches(archetypes: Iterable) -> list:
    """What `rr.log` would send for these archetypes (or component batches), in order."""
    batches = []
    for item in archetypes:
        as_batches = getattr(item, "as_component_batches", None)
        batches.extend(as_batches() if as_batches is not None else item)
    return batches


@dataclass(frozen=True)
class DescribedArray:
    """A component array with its descriptor, as `rr.log` and ColumnBuffer.log take them."""

    descriptor: object  # rr.ComponentDescriptor
    array: pa.Array

    def component_descriptor(self):
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self.array


class RowTemplate:
    """The components of some archetypes, built once; `row(changed)` is one row of them with the
    arrays of the components named in `changed` (e.g. "LineStrips2D:colors") swapped in. For rows
    whose shape stays and whose values change, it skips the archetypes' construction, which
    costs more than logging them."""

    def __init__(self, *archetypes) -> None:
        self.components = {b.component_descriptor().component: DescribedArray(b.component_descriptor(),
                                                                           b.as_arrow_array())
                           for b in component_batches(archetypes)}

    def row(self, changed: dict[str, pa.Array]) -> list[DescribedArray]:
        unknown = set(changed) - set(self.components)
        if unknown:
            raise KeyError(f"the template has no component {sorted(unknown)}; it has {sorted(self.components)}")
        return [DescribedArray(c.descriptor, changed[name]) if name in changed else c
                for name, c in self.components.items()]


@functools.cache
def _strips_template(dims: int, colour: tuple[int, ...], radius: float, draw_order: float | None) -> RowTemplate:
    archetype = rr.LineStrips3D if dims == 3 else rr.LineStrips2D
    fields = {} if draw_order is None else {"draw_order": draw_order}
    return RowTemplate(archetype([np.zeros((2, dims))], colors=colour, radii=radius, **fields))


def strips_row(strips: list[np.ndarray], colour: tuple[int, ...], radius: float,
               draw_order: float | None = None) -> list[DescribedArray]:
    """The row `rr.LineStrips{2,3}D(strips, colors=colour, radii=radius, draw_order=...)` would
    log (strips (P, 2) or (P, 3) each), with only the strips converted: the archetype's other
    components come from a template."""
    dims = strips[0].shape[-1]
    batch = (rr.components.LineStrip3DBatch if dims == 3 else rr.components.LineStrip2DBatch)(strips)
    return _strips_template(dims, colour, radius, draw_order).row({f"LineStrips{dims}D:strips": batch.as_arrow_array()})


@functools.cache
def _points_template(colour: tuple[int, ...], radius: float, draw_order: float, show_labels: bool) -> RowTemplate:
    return RowTemplate(rr.Points2D([[0.0, 0.0]], colors=colour, radii=radius, labels=[""], show_labels=show_labels,
                                   draw_order=draw_order))


def points_row(positions: np.ndarray, labels: list[str], colour: tuple[int, ...], radius: float, draw_order: float,
               show_labels: bool) -> list[DescribedArray]:
    """The row `rr.Points2D(positions, colors=colour, radii=radius, labels=labels, show_labels=...,
    draw_order=...)` would log, with only the positions (N, 2) and labels converted."""
    return _points_template(colour, radius, draw_order, show_labels).row({
        "Points2D:positions": rr.components.Position2DBatch(positions).as_arrow_array(),
        "Points2D:labels": rr.components.TextBatch(labels).as_arrow_array()})


def packed_colours(rgb: np.ndarray) -> pa.Array:
    """(N, 3) uint8 RGB -> Rerun's packed 0xRRGGBBAA colours, opaque."""
    rgb = np.asarray(rgb, np.uint32)
    return pa.array((rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | 255, pa.uint32())


def _repeated(array: pa.Array, n: int) -> pa.Array:
    """A one-instance component array repeated for n rows."""
    return array.take(pa.array(np.zeros(n, np.int64)))


def image_columns(archetype: type, pixels: list[np.ndarray], fields: dict) -> list[rr.ComponentColumn]:
    """The columns of len(pixels) rows of `archetype(pixels[k], **fields)`: built once from the first
    row, its buffer replaced by every row's bytes, its other components repeated."""
    template = archetype(pixels[0], **fields)
    n = len(pixels)
    rows = np.stack(pixels).reshape(n, -1).view(np.uint8)  # each row's raw bytes, as Rerun keeps them
    columns = []
    for batch in template.as_component_batches():
        descriptor, array = batch.component_descriptor(), batch.as_arrow_array()
        if descriptor.component.endswith(":buffer"):
            offsets = pa.array(np.arange(n + 1, dtype=np.int32) * rows.shape[1])
            array = pa.ListArray.from_arrays(offsets, pa.array(rows.ravel()), type=array.type)
        else:
            array = _repeated(array, n)
        columns.append(rr.ComponentColumn(descriptor, _Arrow(array)))
    return columns


class ColumnBuffer:
    """A RecordingStream's `set_time` and `log`, and `image` and `scalar` rows, batched per entity
    into `send_columns`. `flush()` sends everything pending; `maybe_flush()` does once rows of
    `flush_every_steps` distinct values of `step_timeline` are pending. `series_name(entity)`,
    if given, names each scalar series once, statically, when its first row arrives."""

    def __init__(self, rec: rr.RecordingStream, flush_every_steps: int = 32, step_timeline: str = "step",
                 series_name: Callable[[str], str] | None = None) -> None:
        if flush_every_steps < 1:
            raise ValueError(f"flush_every_steps must be a positive integer, got {flush_every_steps!r}")
        self.rec = rec
        self.flush_every_steps, self.step_timeline = flush_every_steps, step_timeline
        self.series_name = series_name
        self._named: set[str] = set()
        self._now: dict[str, tuple[str, float | int]] = {}
        self._timelines: Timelines = ()
        self._pending: dict[tuple, _Rows] = {}
        self._steps: set = set()

    def set_time(self, timeline: str, *, sequence: int | None = None, duration: float | None = None) -> None:
        if (sequence is None) == (duration is None):
            raise ValueError(f"set_time({timeline!r}) needs exactly one of sequence= or duration=")
        self._now[timeline] = ("sequence", int(sequence)) if sequence is not None else ("duration", float(duration))
        self._now = dict(sorted(self._now.items()))
        self._timelines: Timelines = tuple((name, kind) for name, (kind, _) in self._now.items())

    def _add(self, key: tuple, payload) -> None:
        rows = self._pending.get(key + (self._timelines,))
        if rows is None:
            rows = self._pending[key + (self._timelines,)] = _Rows()
        rows.add(self._now, payload)
        self._steps.add(self._now.get(self.step_timeline))

    def log(self, entity: str, *archetypes, static: bool = False) -> None:
        if static:
            self.rec.log(entity, *archetypes, static=True)
            return
        descriptors, arrays = [], []
        for batch in component_batches(archetypes):
            array = batch.as_arrow_array()
            if array is not None:
                descriptors.append(batch.component_descriptor())
                arrays.append(array)
        if descriptors:
            self._add(("rows", entity, tuple(descriptors)), arrays)

    def image(self, entity: str, archetype: type, pixels: np.ndarray, **fields) -> None:
        """One row of `archetype(pixels, **fields)` (rr.Image, rr.DepthImage or
        rr.SegmentationImage); `fields` (opacity, draw_order, meter, colormap, depth_range) must be
        hashable, and rows whose shape, dtype or fields differ go out as separate groups."""
        pixels = np.array(pixels, copy=True, order="C")  # the caller may reuse its array before the flush
        self._add(("image", entity, archetype, pixels.shape, pixels.dtype.str, tuple(sorted(fields.items()))), pixels)

    def scalar(self, entity: str, value: float) -> None:
        """One row of rr.Scalars(value)."""
        if self.series_name is not None and entity not in self._named:
            self.rec.log(entity, rr.SeriesLines(names=[self.series_name(entity)]), static=True)
            self._named.add(entity)
        self._add(("scalar", entity), float(value))

    def maybe_flush(self) -> None:
        if len(self._steps) >= self.flush_every_steps:
            self.flush()

    def flush(self) -> None:
        pending, self._pending, self._steps = self._pending, {}, set()
        for key, rows in pending.items():
            kind, entity, timelines = key[0], key[1], key[-1]
            if kind == "scalar":
                columns = rr.Scalars.columns(scalars=np.array(rows.payloads))
            elif kind == "image":
                columns = image_columns(key[2], rows.payloads, dict(key[5]))
            else:
                columns = [rr.ComponentColumn(descriptor, _Arrow(pa.concat_arrays(column)),
                                              lengths=[len(a) for a in column])
                           for descriptor, column in zip(key[2], zip(*rows.payloads))]
            rr.send_columns(entity, indexes=rows.indexes(timelines), columns=columns, recording=self.rec)


RowLog = rr.RecordingStream | ColumnBuffer  # what the logging functions write to


def log_pixels(rec: RowLog, entity: str, archetype: type, pixels: np.ndarray, **fields) -> None:
    """`archetype(pixels, **fields)` at `entity`: a ColumnBuffer's cheap image row, or a plain log."""
    if isinstance(rec, ColumnBuffer):
        rec.image(entity, archetype, pixels, **fields)
    else:
        rec.log(entity, archetype(pixels, **fields))


def log_scalar(rec: RowLog, entity: str, value: float) -> None:
    if isinstance(rec, ColumnBuffer):
        rec.scalar(entity, value)
    else:
        rec.log(entity, rr.Scalars(float(value)))
