"""Fixtures shared by the test modules."""

import os
import signal

import pytest

from planner_core.runtime.progress import INTERVAL_ENV
from tests.processes import Sessions

# Off a terminal a progress bar draws a line every few seconds; the tests that read a command's
# bar to stop it at a known step (progress_bars.py) need every update, in this process and in
# the commands it starts.
os.environ.setdefault(INTERVAL_ENV, "0")


@pytest.fixture
def sessions():
    """Start servers through `sessions.popen(...)`: whatever the test's outcome, their process
    groups are killed after it (after its own checks that nothing is left listening)."""
    tracked = Sessions()
    yield tracked
    tracked.reap()


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def ignored_by_this_process() -> set[int]:
    """The signals this process ignores, as the kernel has them (a library's own sigaction is
    not seen by signal.getsignal)."""
    with open("/proc/self/status") as f:
        mask = int(next(line for line in f if line.startswith("SigIgn:")).split()[1], 16)
    return {sig for sig in STOP_SIGNALS if mask >> (sig - 1) & 1}


# A shell that starts pytest in the background without job control (`pytest &` in a script) makes
# it ignore Ctrl-C, and every command a test starts would inherit that: the tests that press
# Ctrl-C on a server or a replay need it delivered.
if signal.SIGINT in ignored_by_this_process():
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def _stop_signals_left_as_they_were(request):
    """A test that leaves Ctrl-C or SIGTERM ignored in this process would make every command a
    later test starts ignore them too (an ignored signal is inherited across exec): restore both
    after each test, and fail the test that left one ignored."""
    before = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
    ignored_before = ignored_by_this_process()
    yield
    ignored = ignored_by_this_process() - ignored_before
    for sig, handler in before.items():
        signal.signal(sig, handler)
    assert not ignored, f"{request.node.nodeid} left {', '.join(signal.Signals(s).name for s in ignored)} ignored"
