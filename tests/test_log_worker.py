"""The logging process: the same recording as logging in-process, and its failures reported here."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
import rerun as rr

from heatviz.log_worker import LoggingProcess, LoggingProcessError
from heatviz.recording import RecordingSpec
from heatviz.replay import record_to_file
from heatviz.rerun_columns import ColumnBuffer, log_pixels, log_scalar
from heatviz.rerun_sink import ChannelMode, SinkConfig, time_at
from planner_core.bev.targets import target_config
from planner_core.models.registry import build_planner
from planner_core.simulation.config import SimConfig
from planner_core.sources import load_scene
from tests.rrd_query import images_of, read_contents, rows_of


@pytest.fixture(scope="module")
def both_ways(tmp_path_factory):
    """nudge-0003 with M2d for 12 steps, its rows built in a logging process and in this one."""
    tmp = tmp_path_factory.mktemp("worker")
    scene = load_scene("nudge-0003")
    paths = {}
    for process in (True, False):
        paths[process] = tmp / f"process-{process}.rrd"
        record_to_file(scene, [build_planner("M2d")], paths[process], SimConfig(num_steps=12),
                       SinkConfig(channels=ChannelMode.ALL, process=process), progress=False,
                       target_config=target_config("M2d"))
    return paths


def test_a_logging_process_records_what_logging_in_process_does(both_ways):
    forked, local = both_ways[True], both_ways[False]
    assert read_contents(forked).entities == read_contents(local).entities
    assert read_contents(forked).static_entities == read_contents(local).static_entities
    assert read_contents(forked).rows_per_entity == read_contents(local).rows_per_entity
    for entity, component in [("/M2d/metrics/speed_mps", "Scalars:scalars"), ("/M2d/bev/plan", "LineStrips2D:strips"),
                              ("/M2d/bev/legend/heatmap/range", "low"), ("/M2d/events", "TextLog:text"),
                              ("/M2d/gt/sigma_px", "Scalars:scalars"), ("/world/agents", "Boxes3D:centers")]:
        assert rows_of(forked, entity, component) == rows_of(local, entity, component), entity
    for entity, archetype in [("/M2d/bev/raster", "Image"), ("/M2d/bev/channels/route", "Image"),
                              ("/M2d/pred/heatmap", "DepthImage"), ("/M2d/bev/heatmap_band", "SegmentationImage")]:
        a, b = images_of(forked, entity, archetype), images_of(local, entity, archetype)
        assert sorted(a) == sorted(b) and len(a) == 12 and all(np.array_equal(a[s], b[s]) for s in a), entity


class _Steps:
    """A writer of one number a step, failing at step `fail_at` (None: never); `close` returns
    what it was given, as bytes."""

    def __init__(self, fail_at: int | None = None) -> None:
        self.fail_at, self.values = fail_at, []

    def log_step(self, planner: str, step: int) -> None:
        if step == self.fail_at:
            raise ValueError(f"no row for step {step}")
        self.values.append(f"{planner}:{step * 0.5}")

    def close(self) -> bytes:
        return " ".join(self.values).encode()


def test_close_waits_for_every_call_and_returns_the_writers_bytes_and_the_child_ignores_ctrl_c():
    worker = LoggingProcess(_Steps)
    os.kill(worker._process.pid, signal.SIGINT)  # a Ctrl-C reaches the whole process group
    for step in range(100):  # more than the queue holds: the loop waits for the child
        worker.call("log_step", "p", step)
    assert worker.close() == " ".join(f"p:{s * 0.5}" for s in range(100)).encode()
    assert not worker._process.is_alive() and worker._process.exitcode == 0
    assert worker.close() == " ".join(f"p:{s * 0.5}" for s in range(100)).encode()  # again: the same
    with pytest.raises(LoggingProcessError, match="call\\('log_step'\\) after close"):
        worker.call("log_step", "p", 100)


def test_an_error_in_the_child_is_raised_here_with_its_traceback():
    worker = LoggingProcess(lambda: _Steps(fail_at=3))
    with pytest.raises(LoggingProcessError, match="(?s)the logging process failed:.*ValueError: no row for step 3"):
        for step in range(200):  # the error surfaces at a later step or at close
            worker.call("log_step", "p", step)
        worker.close()
    worker.discard()
    assert not worker._process.is_alive()


def test_a_writer_in_the_child_opens_its_own_recording_and_close_returns_all_of_it(tmp_path):
    spec = RecordingSpec("worker-test", "worker test", (("heatviz", {"scene_id": "none"}),))
    worker = LoggingProcess(lambda: _Recorder(spec))
    for step in range(10):
        worker.call("log_step", "p", step)
    path = tmp_path / "rows.rrd"
    path.write_bytes(worker.close())
    assert rows_of(path, "/p/speed", "Scalars:scalars") == [(s, [s * 0.5]) for s in range(10)]
    assert sorted(images_of(path, "/p/image")) == list(range(10))


class _Recorder:
    """Rows through a ColumnBuffer on the recording of `spec`, opened in the child."""

    def __init__(self, spec: RecordingSpec) -> None:
        self.rec, self.stream = spec.open()
        self.rows = ColumnBuffer(self.rec, flush_every_steps=4)

    def log_step(self, planner: str, step: int) -> None:
        time_at(self.rows, step, 0.1)
        log_scalar(self.rows, f"{planner}/speed", step * 0.5)
        log_pixels(self.rows, f"{planner}/image", rr.Image, np.full((2, 3), step, np.uint8))
        self.rows.maybe_flush()

    def close(self) -> bytes:
        self.rows.flush()
        data = self.stream.read(flush=True)
        self.rec.disconnect()
        return data
