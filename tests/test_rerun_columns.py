"""ColumnBuffer: rows logged through it read back like rows logged one by one."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from heatviz.rerun_columns import (
    ColumnBuffer,
    RowTemplate,
    log_pixels,
    log_scalar,
    packed_colours,
    points_row,
    strips_row,
)
from heatviz.rerun_sink import time_at
from tests.rrd_query import images_of, read_contents, rows_of, static_rows_of

BAR = RowTemplate(rr.LineStrips2D([[[0, 0], [1, 0]], [[1, 0], [2, 0]]], colors=[(0, 0, 0)] * 2, radii=1.0),
                  rr.AnyValues(low=0.0))


def _log_steps(target, steps: range) -> None:
    """Images of three archetypes, scalars, points with and without labels, template rows and a
    text row per step, through the plain calls and the ColumnBuffer's cheap ones alike."""
    for step in steps:
        time_at(target, step, 0.1)
        target.log("a/image", rr.Image(np.full((4, 5), step, np.uint8)))
        log_pixels(target, "a/rgba", rr.Image, np.full((4, 5, 4), step, np.uint8), opacity=0.5, draw_order=3.0)
        log_pixels(target, "a/values", rr.DepthImage, np.full((3, 2), 1000 * step, np.uint16), meter=100.0,
                   colormap="viridis", depth_range=(0.0, 65535.0))
        log_pixels(target, "a/levels", rr.SegmentationImage, np.arange(6, dtype=np.uint8).reshape(2, 3) + step)
        log_scalar(target, "a/speed", step / 2)
        labels = [f"p{step}"] if step % 2 else None  # two component sets on one entity
        target.log("a/points", rr.Points2D([[step, 1.0]], labels=labels), rr.AnyValues(k=step))
        target.log("a/bar", BAR.row({"LineStrips2D:colors": packed_colours(np.full((2, 3), step)),
                                     "low": pa.array([step / 10], pa.float64())}))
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
    for entity, component in [("/a/bar", "LineStrips2D:colors"), ("/a/bar", "LineStrips2D:strips"), ("/a/bar", "low"),
                              ("/a/rgba", "Image:opacity"), ("/a/rgba", "Image:draw_order"),
                              ("/a/values", "DepthImage:meter"), ("/a/values", "DepthImage:depth_range")]:
        assert rows_of(buffered, entity, component) == rows_of(direct, entity, component), (entity, component)
    for entity, archetype in [("/a/image", "Image"), ("/a/rgba", "Image"), ("/a/values", "DepthImage"),
                              ("/a/levels", "SegmentationImage")]:
        images, expected = images_of(buffered, entity, archetype), images_of(direct, entity, archetype)
        assert sorted(images) == list(range(10, 20)) == sorted(expected), entity
        assert all(images[s].shape == expected[s].shape and (images[s] == expected[s]).all() for s in images), entity
    assert (images_of(buffered, "/a/values", "DepthImage")[12] == 12000).all()
    assert images_of(buffered, "/a/rgba")[13].shape == (4, 5, 4)
    assert rows_of(buffered, "/a/bar", "low") == [(s, [pytest.approx(s / 10)]) for s in range(10, 20)]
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


def test_each_scalar_series_is_named_once_when_it_first_appears(tmp_path):
    path = tmp_path / "named.rrd"
    rec = rr.RecordingStream("test_columns")
    rec.save(path)
    rows = ColumnBuffer(rec, flush_every_steps=2, series_name=lambda entity: entity.upper())
    for step in range(5):
        time_at(rows, step, 0.1)
        rows.scalar("a/speed", float(step))
        if step >= 3:  # a series that starts late is named then
            rows.scalar("a/ttc", 1.0)
        rows.maybe_flush()
    rows.flush()
    rec.flush()
    rec.disconnect()
    assert static_rows_of(path, "/a/speed", "SeriesLines:names") == [["A/SPEED"]]
    assert static_rows_of(path, "/a/ttc", "SeriesLines:names") == [["A/TTC"]]
    assert [s for s, _ in rows_of(path, "/a/ttc", "Scalars:scalars")] == [3, 4]
    unnamed = tmp_path / "unnamed.rrd"
    rec = rr.RecordingStream("test_columns")
    rec.save(unnamed)
    rows = ColumnBuffer(rec)
    time_at(rows, 0, 0.1)
    rows.scalar("a/speed", 1.0)
    rows.flush()
    rec.flush()
    rec.disconnect()
    assert static_rows_of(unnamed, "/a/speed", "SeriesLines:names") == []


def test_a_template_row_names_only_components_it_has():
    with pytest.raises(KeyError, match="no component \\['Points2D:labels'\\]"):
        BAR.row({"Points2D:labels": pa.array(["x"])})


def test_set_time_needs_exactly_one_kind_of_value():
    rows = ColumnBuffer(rr.RecordingStream("test_columns"))
    with pytest.raises(ValueError, match="exactly one of sequence= or duration="):
        rows.set_time("step")
    with pytest.raises(ValueError, match="flush_every_steps must be a positive integer"):
        ColumnBuffer(rr.RecordingStream("test_columns"), flush_every_steps=0)


def _components(row) -> dict:
    """component name -> (descriptor, Arrow array) of a row (DescribedArrays, or an archetype)."""
    batches = row.as_component_batches() if hasattr(row, "as_component_batches") else row
    return {b.component_descriptor().component: (b.component_descriptor(), b.as_arrow_array()) for b in batches}


@pytest.mark.parametrize("dims, draw_order", [(2, 20.0), (3, None)])
def test_a_strips_row_is_the_row_its_archetype_would_log(dims, draw_order):
    strips = [np.random.default_rng(dims).normal(size=(20, dims)) * 50]
    fields = {} if draw_order is None else {"draw_order": draw_order}
    archetype = (rr.LineStrips3D if dims == 3 else rr.LineStrips2D)(strips, colors=(255, 80, 200), radii=0.6, **fields)
    assert _components(strips_row(strips, (255, 80, 200), 0.6, draw_order)) == _components(archetype)


def test_a_points_row_is_the_row_its_archetype_would_log():
    positions = np.array([[12.5, 40.0], [3.0, 7.25], [90.0, 1.0]])
    labels = ["0.91", "0.40", "0.12"]
    archetype = rr.Points2D(positions, colors=(255, 200, 0), radii=1.0, labels=labels, show_labels=False,
                            draw_order=21.5)
    assert _components(points_row(positions, labels, (255, 200, 0), 1.0, 21.5, False)) == _components(archetype)
    one = points_row(np.array([[5.0, 6.0]]), ["goal 0.82"], (255, 255, 255), 1.5, 22.0, True)
    assert _components(one) == _components(rr.Points2D([[5.0, 6.0]], colors=(255, 255, 255), radii=1.5,
                                                       labels=["goal 0.82"], show_labels=True, draw_order=22.0))
