"""Row logging, sent as columns.

A replay logs some seventy entities per planner and step (raster channels, ground-truth parts,
scalars). Each `RecordingStream.log` call costs about 0.2 ms in Rerun's native layer, whatever
its size, which made logging slower than the simulation it records. `ColumnBuffer` takes the
same calls, `set_time(timeline, sequence=... | duration=...)` and `log(entity, *archetypes)`,
keeps each row's Arrow arrays, and sends all the rows an entity collected with one
`rr.send_columns` per flush, every `flush_every_steps` steps. The recording holds the same rows
at the same times, cut into the same chunks on every run (flushing on wall time would not be);
a live viewer receives them in bursts of that many steps.

Static data goes straight to the stream: it has no time and shadows every row anyway.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import pyarrow as pa
import rerun as rr


@dataclass(frozen=True)
class _Arrow:
    """A ready Arrow array in the shape `rr.ComponentColumn` reads."""

    array: pa.Array

    def as_arrow_array(self) -> pa.Array:
        return self.array


@dataclass
class _Rows:
    """The pending rows of one entity with one set of components and timelines."""

    descriptors: tuple
    times: dict[str, list[float | int]] = field(default_factory=dict)
    arrays: list[list[pa.Array]] = field(default_factory=list)  # per descriptor, one array per row

    def add(self, now: dict[str, tuple[str, float | int]], arrays: list[pa.Array]) -> None:
        for timeline, (_, value) in now.items():
            self.times.setdefault(timeline, []).append(value)
        if not self.arrays:
            self.arrays = [[] for _ in self.descriptors]
        for column, array in zip(self.arrays, arrays):
            column.append(array)


def _component_batches(archetypes: Iterable) -> list:
    """What `rr.log` would send for these archetypes (or component batches), in order."""
    batches = []
    for item in archetypes:
        as_batches = getattr(item, "as_component_batches", None)
        batches.extend(as_batches() if as_batches is not None else item)
    return batches


class ColumnBuffer:
    """A RecordingStream's `set_time` and `log`, batched per entity into `send_columns`.
    `flush()` sends everything pending; `maybe_flush()` does once rows of `flush_every_steps`
    distinct values of `step_timeline` are pending."""

    def __init__(self, rec: rr.RecordingStream, flush_every_steps: int = 32, step_timeline: str = "step") -> None:
        if flush_every_steps < 1:
            raise ValueError(f"flush_every_steps must be a positive integer, got {flush_every_steps!r}")
        self.rec = rec
        self.flush_every_steps, self.step_timeline = flush_every_steps, step_timeline
        self._now: dict[str, tuple[str, float | int]] = {}
        self._pending: dict[tuple, _Rows] = {}
        self._steps: set = set()

    def set_time(self, timeline: str, *, sequence: int | None = None, duration: float | None = None) -> None:
        if (sequence is None) == (duration is None):
            raise ValueError(f"set_time({timeline!r}) needs exactly one of sequence= or duration=")
        self._now[timeline] = ("sequence", int(sequence)) if sequence is not None else ("duration", float(duration))

    def log(self, entity: str, *archetypes, static: bool = False) -> None:
        if static:
            self.rec.log(entity, *archetypes, static=True)
            return
        descriptors, arrays = [], []
        for batch in _component_batches(archetypes):
            array = batch.as_arrow_array()
            if array is not None:
                descriptors.append(batch.component_descriptor())
                arrays.append(array)
        timelines = tuple((name, kind) for name, (kind, _) in sorted(self._now.items()))
        key = (entity, tuple(descriptors), timelines)
        rows = self._pending.get(key)
        if rows is None:
            rows = self._pending[key] = _Rows(tuple(descriptors))
        rows.add(dict(sorted(self._now.items())), arrays)
        self._steps.add(self._now.get(self.step_timeline))

    def maybe_flush(self) -> None:
        if len(self._steps) >= self.flush_every_steps:
            self.flush()

    def flush(self) -> None:
        pending, self._pending, self._steps = self._pending, {}, set()
        for (entity, descriptors, timelines), rows in pending.items():
            if not descriptors:
                continue
            indexes = [rr.TimeColumn(name, sequence=rows.times[name]) if kind == "sequence"
                       else rr.TimeColumn(name, duration=rows.times[name]) for name, kind in timelines]
            columns = [rr.ComponentColumn(descriptor, _Arrow(pa.concat_arrays(column)),
                                          lengths=[len(a) for a in column])
                       for descriptor, column in zip(rows.descriptors, rows.arrays)]
            rr.send_columns(entity, indexes=indexes, columns=columns, recording=self.rec)


RowLog = rr.RecordingStream | ColumnBuffer  # what the logging functions write to
