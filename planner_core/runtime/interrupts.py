"""Ctrl-C and SIGTERM for the long commands (`train`, `eval`): both stop a run the same way, as a
KeyboardInterrupt, so that what the run has done so far is kept; while that is being written, a
second signal is ignored rather than leaving a half-written file."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

EXIT_INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for Ctrl-C

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _on_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()  # signal handlers live there


def sigterm_raises_keyboard_interrupt() -> None:
    """From now on SIGTERM stops the process the way Ctrl-C does (a KeyboardInterrupt)."""

    def handler(signum, frame):
        raise KeyboardInterrupt

    if _on_main_thread():
        signal.signal(signal.SIGTERM, handler)


@contextlib.contextmanager
def stop_signals_ignored() -> Iterator[None]:
    """Ignore SIGINT and SIGTERM inside the block (the last files of an interrupted run are being
    written); the previous handlers come back afterwards."""
    if not _on_main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def stop_signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM inside the block (one optimiser step: the weights are never half
    updated); a signal that came in raises KeyboardInterrupt when the block is done."""
    if not _on_main_thread():
        yield
        return
    received: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: received.append(signum)) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if received:
        raise KeyboardInterrupt


def ignore_stop_signals() -> None:
    """For worker processes: leave Ctrl-C (sent to the whole process group) to the parent, which
    stops the workers itself."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
