"""Recording in a process of its own.

Turning a StepRecord into Rerun rows (the raster channels, the heatmap layers and their colour
bars, the ground truth, forty scalars) and encoding them is Python and Rust work of about as much
time as the simulation step itself. `LoggingProcess` forks a child that builds the recording's
writer (heatviz.recorder.RecordingWriter) and does all of it there: the replay's loop only
queues each call, and `close` returns the encoded recording. The child opens the recording
itself, so nothing of it is built, encoded or compressed in the replay's process; the recording
is the same as one written in-process: the same rows at the same times, cut into the same chunks.

The child ignores Ctrl-C: an interrupted replay closes it like a finished one, so what was
recorded is kept. An error in the child is raised here, with its traceback, at the next call.
A fork copies only the forking thread, so the child must not resize the thread pools this
process had started: `pyarrow.set_cpu_count` there waits for ever on threads it does not have.
"""

from __future__ import annotations

import multiprocessing
import queue
import signal
import threading
import traceback
from collections.abc import Callable
from typing import Protocol

import rerun as rr

QUEUED_CALLS = 64  # calls in flight before the replay's loop waits for the child


class LoggingProcessError(RuntimeError):
    """The logging process failed; the message holds its traceback."""


class Writer(Protocol):
    """What a LoggingProcess runs: methods called by name, and `close`, whose bytes come back."""

    def close(self) -> bytes: ...


def _child_main(make_writer: Callable[[], Writer], calls, results) -> None:
    """The child: build the writer, make every queued (method, args) call on it until None, then
    send back what its `close` returns, or what went wrong."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop, and closes us
    rr.cleanup_if_forked_child()  # the parent's recording streams are not ours
    try:
        writer = make_writer()
        while (call := calls.get()) is not None:
            method, args = call
            getattr(writer, method)(*args)
        results.put(("done", writer.close()))
    except BaseException:  # noqa: BLE001 - everything goes back to the parent, which raises it
        results.put(("error", traceback.format_exc()))


class LoggingProcess:
    """`make_writer()` run in a forked child: `call(method, *args)` queues a call of the writer's
    method, `close()` waits until every call is made and returns the bytes of the writer's close."""

    def __init__(self, make_writer: Callable[[], Writer]) -> None:
        context = multiprocessing.get_context("fork")
        self._calls = context.Queue(QUEUED_CALLS)
        self._results = context.Queue()
        self._outcome: tuple[str, bytes | str] | None = None
        self._process = context.Process(target=_child_main, name="heatviz-logging", daemon=True,
                                        args=(make_writer, self._calls, self._results))
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if _in_main_thread() else None
        try:  # the child is born ignoring Ctrl-C: no window before its handler is set
            self._process.start()
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        self._done = threading.Event()
        self._receiver = threading.Thread(target=self._receive, name="heatviz-logging-receiver", daemon=True)
        self._receiver.start()
        self._ended = False  # the end of the calls was queued

    def _receive(self) -> None:
        """Wait for the child's one answer (its bytes, or its error), or for its death."""
        try:
            while self._outcome is None:
                try:
                    self._outcome = self._results.get(timeout=0.5)
                except queue.Empty:
                    if not self._process.is_alive():
                        self._outcome = ("error", f"the logging process died (exit code {self._process.exitcode})")
        except BaseException:  # noqa: BLE001 - raised in the caller's thread by _check
            self._outcome = ("error", traceback.format_exc())
        finally:
            self._done.set()

    def _check(self) -> None:
        if self._outcome is not None and self._outcome[0] == "error":
            raise LoggingProcessError(f"the logging process failed:\n{self._outcome[1]}")

    def _put(self, item) -> None:
        while True:
            self._check()
            if self._done.is_set():
                raise LoggingProcessError("the logging process stopped before the replay ended")
            try:
                self._calls.put(item, timeout=0.5)
                return
            except queue.Full:
                continue

    def call(self, method: str, *args) -> None:
        """Queue `writer.method(*args)`; raises LoggingProcessError if the child has failed."""
        if self._ended:
            raise LoggingProcessError(f"call({method!r}) after close: the logging process has ended")
        self._put((method, args))

    def close(self) -> bytes:
        """Every queued call made, the child gone: the bytes its writer's close returned. Safe to
        call again (after an interrupt while waiting, say). Raises LoggingProcessError."""
        if not self._ended:
            self._put(None)
            self._ended = True
        self._receiver.join()
        self._process.join(timeout=5.0)
        if self._process.is_alive():
            self._process.kill()
        self._check()
        self._calls.close()
        self._results.close()
        return self._outcome[1]

    def discard(self) -> None:
        """Stop the child without waiting for what it has not recorded (the replay failed)."""
        self._ended = True
        if self._process.is_alive():
            self._process.kill()
        self._process.join(timeout=5.0)
        self._calls.cancel_join_thread()
        self._calls.close()
        self._results.close()


def _in_main_thread() -> bool:
    """Python handles signals in the main thread only: only there can Ctrl-C be ignored."""
    return threading.current_thread() is threading.main_thread()
