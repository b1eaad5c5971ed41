"""Progress bars for every long loop (training, sample rendering, evaluation, replays,
benchmarks): tqdm as usual on a terminal; on a pipe or a file (a CI log, `2> log.txt`), one
plain newline-terminated line every few seconds instead of one endless line of carriage returns.
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Iterable
from typing import IO

from tqdm import tqdm

NON_TTY_INTERVAL_S = 5.0  # seconds between two progress lines when stderr is not a terminal
INTERVAL_ENV = "HEATVIZ_PROGRESS_INTERVAL_S"  # overrides NON_TTY_INTERVAL_S (the tests set 0)


class LineWriter:
    """A file for tqdm that turns each status it draws (`\\r` + text + padding) into one line
    ending in `\\n`; blank redraws and a repeat of the line just written are dropped."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream
        self._last = None

    def write(self, text: str) -> int:
        for part in re.split(r"[\r\n]", text):
            line = part.rstrip()
            if line and line != self._last:
                self.stream.write(line + "\n")
                self._last = line
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False


def non_tty_interval_s() -> float:
    """The seconds between progress lines off a terminal: $HEATVIZ_PROGRESS_INTERVAL_S when it is
    a number >= 0, else NON_TTY_INTERVAL_S."""
    try:
        value = float(os.environ.get(INTERVAL_ENV, ""))
    except ValueError:
        return NON_TTY_INTERVAL_S
    return value if value >= 0 else NON_TTY_INTERVAL_S


def progress_bar(iterable: Iterable | None = None, *, disable: bool = False, stream: IO[str] | None = None,
                 **kwargs) -> tqdm:
    """tqdm(iterable, **kwargs) on `stream` (default: sys.stderr). When the stream is a terminal
    this is tqdm unchanged; otherwise it draws at most one line per non_tty_interval_s(), each
    ending in a newline (LineWriter), and keeps the last line when the bar closes (leave=True:
    there is nothing to clear in a log). `disable=True` (--no-progress) draws nothing."""
    stream = sys.stderr if stream is None else stream
    if not disable and not _is_terminal(stream):
        interval = non_tty_interval_s()
        kwargs.update(file=LineWriter(stream), mininterval=interval, maxinterval=max(interval, 10.0),
                      leave=True, dynamic_ncols=False)
    else:
        kwargs.setdefault("file", stream)
    return tqdm(iterable, disable=disable, **kwargs)
