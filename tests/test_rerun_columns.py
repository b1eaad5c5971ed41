"""ColumnBuffer: rows logged through it read back like rows logged one by one."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr

from heatviz.rerun_columns import ColumnBuffer
from heatviz.rerun_sink import time_at
from tests.rrd_query import images_of, read_contents, rows_of


def _log_steps(target, steps: range) -> None:
    """Images, scalars, points with and without labels, and a text row per step."""
    for step in steps:
        time_at(target, step, 0.1)
        target.log("a/image", rr.Image(np.full((4, 5), step, np.uint8)))
        target.log("a/speed", rr.Scalars(float(step) / 2))
        labels = [f"p{step}"] if step % 2 else None  # two component sets on one entity
        target.log("a/points", rr.Points2D([[step, 1.0]], labels=labels), rr.AnyValues(k=step))
        target.log("a/events", rr.TextLog(f"step {step}"))


def _recording(path, fill) -> None:
    rec = rr.RecordingStream("test_columns")
    rec.save(path)
    fill(rec)
    rec.flush()
    rec.disconnect()


def test_buffered_rows_read_back_like_rows_logged_one_by_one(tmp_path):
    direct, buffered = tmp_path / "direct.rrd", tmp_path / "buffered.rrd"
    _recording(direct, lambda rec: _log_steps(rec, range(10, 20)))

    def fill(rec):
        rows = ColumnBuffer(rec, flush_every_steps=4)
        _log_steps(rows, range(10, 20))
        rows.flush()

    _recording(buffered, fill)
    for entity, component in [("/a/speed", "Scalars:scalars"), ("/a/points", "Points2D:positions"),
                              ("/a/points", "Points2D:labels"), ("/a/points", "k"), ("/a/events", "TextLog:text")]:
        assert rows_of(buffered, entity, component) == rows_of(direct, entity, component), (entity, component)
    assert [s for s, _ in rows_of(buffered, "/a/speed", "Scalars:scalars")] == list(range(10, 20))
    assert rows_of(buffered, "/a/points", "Points2D:labels") == [(s, [f"p{s}"]) for s in range(11, 20, 2)]
    images = images_of(buffered, "/a/image")
    assert sorted(images) == list(range(10, 20)) and all((images[s] == s).all() for s in images)
    assert read_contents(buffered).timelines >= {"step", "time"}


def test_rows_wait_for_a_flush_every_n_steps_and_static_data_goes_straight_through(tmp_path):
    path = tmp_path / "partial.rrd"
    rec = rr.RecordingStream("test_columns")
    rec.save(path)
    rows = ColumnBuffer(rec, flush_every_steps=3)
    for step in range(7):
        time_at(rows, step, 0.1)
        rows.log("a/speed", rr.Scalars(float(step)))
        rows.maybe_flush()
    rows.log("a/colours", rr.AnnotationContext([(1, "one", (255, 0, 0))]), static=True)
    rec.flush()
    rec.disconnect()
    # steps 0-2 and 3-5 went out as two chunks; step 6 waits for the next flush
    assert [s for s, _ in rows_of(path, "/a/speed", "Scalars:scalars")] == list(range(6))
    assert read_contents(path).rows_per_entity["/a/speed"] == 6
    assert "/a/colours" in read_contents(path).static_entities


def test_set_time_needs_exactly_one_kind_of_value():
    rows = ColumnBuffer(rr.RecordingStream("test_columns"))
    with pytest.raises(ValueError, match="exactly one of sequence= or duration="):
        rows.set_time("step")
    with pytest.raises(ValueError, match="flush_every_steps must be a positive integer"):
        ColumnBuffer(rr.RecordingStream("test_columns"), flush_every_steps=0)
