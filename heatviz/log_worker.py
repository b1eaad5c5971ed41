"""Logging in a process of its own.

Turning a StepRecord into Rerun rows (the raster channels, the heatmap layers and their colour
bars, the ground truth, forty scalars) is Python work of a few milliseconds a step, about as
much as the simulation step itself, and it ran on the simulation's core. `LoggingProcess` forks a
child that does it on the other core: the replay's loop only queues each record, the child
builds the rows into a ColumnBuffer whose flushes come back through a queue as Arrow columns, and
a thread of this process sends them to the recording stream, which stays this process's (so
every viewer and file sink works as before). The recording is the same as an in-process one's:
the same rows at the same times, cut into the same chunks.

The child ignores Ctrl-C: an interrupted replay closes it like a finished one, so what was
recorded is flushed. An error in the child is raised here, with its traceback, at the next call.
A fork copies only the forking thread, so the child must not resize the thread pools this
process had started: `pyarrow.set_cpu_count` there waits for ever on threads it does not have.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import queue
import signal
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import pyarrow as pa
import rerun as rr

from heatviz.rerun_columns import ColumnBuffer, DescribedArray, component_batches

QUEUED_STEPS = 64  # records in flight before the replay's loop waits for the child


class LoggingProcessError(RuntimeError):
    """The logging process failed; the message holds its traceback."""


Spec = tuple[str, str | None, str | None]  # a ComponentDescriptor as (component, archetype, component_type)


def _spec(descriptor) -> Spec:
    return descriptor.component, descriptor.archetype, descriptor.component_type


def _descriptor(spec: Spec) -> rr.ComponentDescriptor:
    component, archetype, component_type = spec
    return rr.ComponentDescriptor(component, archetype=archetype, component_type=component_type)


@dataclass(frozen=True)
class _TimeArrow:
    """A timeline column as `rr.send_columns` reads one."""

    name: str
    array: pa.Array

    def timeline_name(self) -> str:
        return self.name

    def as_arrow_array(self) -> pa.Array:
        return self.array


class _QueueOut:
    """What a ColumnBuffer in the child writes to: its flushes and static rows, as picklable Arrow
    arrays on the results queue."""

    def __init__(self, results) -> None:
        self.results = results

    def send_columns(self, entity: str, indexes, columns) -> None:
        self.results.put(("columns", entity, [(t.timeline_name(), t.as_arrow_array()) for t in indexes],
                          [(_spec(c.component_descriptor()), c.as_arrow_array()) for c in columns]))

    def log(self, entity: str, *archetypes, static: bool = False) -> None:
        if not static:
            raise ValueError("the logging process sends temporal rows as columns only")
        self.results.put(("static", entity, [(_spec(b.component_descriptor()), b.as_arrow_array())
                                             for b in component_batches(archetypes)]))


def send_message(rec: rr.RecordingStream, message: tuple) -> None:
    """One message of the child's results queue, sent to `rec`."""
    kind, entity, *payload = message
    if kind == "columns":
        indexes, columns = payload
        rr.send_columns(entity, indexes=[_TimeArrow(name, array) for name, array in indexes],
                        columns=[DescribedArray(_descriptor(spec), array) for spec, array in columns], recording=rec)
    elif kind == "static":
        (batches,) = payload
        rec.log(entity, [DescribedArray(_descriptor(spec), array) for spec, array in batches], static=True)
    else:
        raise LoggingProcessError(f"unknown message {kind!r} from the logging process")


@contextlib.contextmanager
def _ctrl_c_ignored():
    """SIGINT ignored while the block runs (from the main thread only, where Python handles it)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _child_main(make_logger: Callable[[ColumnBuffer], object], steps, results, flush_every_steps: int) -> None:
    """The child: build the step logger on a ColumnBuffer that writes to `results`, feed it every
    queued (planner, record), flush at the end (None) and say done, or say what went wrong."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop, and closes us
    try:
        rows = ColumnBuffer(_QueueOut(results), flush_every_steps=flush_every_steps)
        logger = make_logger(rows)
        while (item := steps.get()) is not None:
            logger.log_step(*item)
        rows.flush()
        results.put(("done", ""))
    except BaseException:  # noqa: BLE001 - everything goes back to the parent, which raises it
        results.put(("error", traceback.format_exc()))


class LoggingProcess:
    """`make_logger(rows)` (a StepLogger over a ColumnBuffer) run in a forked child; `log_step`
    queues a record for it, `close` waits until everything it logged is in `rec`."""

    def __init__(self, rec: rr.RecordingStream, make_logger: Callable[[ColumnBuffer], object],
                 flush_every_steps: int = 32) -> None:
        context = multiprocessing.get_context("fork")
        self.rec = rec
        self._steps = context.Queue(QUEUED_STEPS)
        self._results = context.Queue()
        self._error: str | None = None
        self._process = context.Process(target=_child_main, name="heatviz-logging", daemon=True,
                                        args=(make_logger, self._steps, self._results, flush_every_steps))
        with _ctrl_c_ignored():  # the child is born ignoring it: no window before its handler is set
            self._process.start()
        self._done = threading.Event()
        self._receiver = threading.Thread(target=self._receive, name="heatviz-logging-receiver", daemon=True)
        self._receiver.start()
        self._closed = False

    def _receive(self) -> None:
        try:
            while True:
                try:
                    message = self._results.get(timeout=0.5)
                except queue.Empty:
                    if not self._process.is_alive():
                        self._error = self._error or f"the logging process died (exit code {self._process.exitcode})"
                        return
                    continue
                if message[0] == "done":
                    return
                if message[0] == "error":
                    self._error = message[1]
                    return
                send_message(self.rec, message)
        except BaseException:  # noqa: BLE001 - raised in the caller's thread by _check
            self._error = traceback.format_exc()
        finally:
            self._done.set()

    def _check(self) -> None:
        if self._error is not None:
            raise LoggingProcessError(f"the logging process failed:\n{self._error}")

    def log_step(self, planner: str, record) -> None:
        self._check()
        while True:
            try:
                self._steps.put((planner, record), timeout=0.5)
                return
            except queue.Full:
                self._check()
                if self._done.is_set():
                    raise LoggingProcessError("the logging process stopped before the replay ended")

    def discard(self) -> None:
        """Stop the child without waiting for what it has not logged (the replay failed)."""
        self._closed = True
        if self._process.is_alive():
            self._process.kill()
        self._process.join(timeout=5.0)
        self._steps.cancel_join_thread()
        self._steps.close()
        self._results.close()

    def close(self) -> None:
        """Everything queued logged and in `rec`, the child gone. Raises LoggingProcessError."""
        if self._closed:
            return
        self._closed = True
        while not self._done.is_set():
            try:
                self._steps.put(None, timeout=0.5)
                break
            except queue.Full:
                continue
        self._receiver.join()
        self._process.join(timeout=5.0)
        if self._process.is_alive():
            self._process.kill()
        self._steps.close()
        self._results.close()
        self._check()
