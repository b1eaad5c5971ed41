"""Fixtures shared by the test modules."""

import pytest

from tests.processes import Sessions


@pytest.fixture
def sessions():
    """Start servers through `sessions.popen(...)`: whatever the test's outcome, their process
    groups are killed after it (after its own checks that nothing is left listening)."""
    tracked = Sessions()
    yield tracked
    tracked.reap()
