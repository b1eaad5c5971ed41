"""Child processes that tests start and must not leave behind: a server test that fails (or a
command that leaks its own children) would otherwise keep a Rerun or viser server running, and
busy, for the rest of the run."""

from __future__ import annotations

import os
import signal
import subprocess


class Sessions:
    """Processes started each in a new session (so that the whole tree can be killed at once);
    `reap()` kills what is left of every one of their sessions."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen] = []

    def popen(self, args, **kwargs) -> subprocess.Popen:
        proc = subprocess.Popen(args, start_new_session=True, **kwargs)
        self.started.append(proc)
        return proc

    def reap(self) -> None:
        for proc in self.started:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            if proc.poll() is None:
                proc.wait()
        self.started.clear()
