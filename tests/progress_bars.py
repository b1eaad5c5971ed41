"""Reading a subprocess's tqdm progress bar, to interrupt it at a known point."""

from __future__ import annotations

import os
import re
import subprocess
import time


def read_until_done(proc: subprocess.Popen, at_least: int, total: int, timeout_s: float = 240.0) -> str:
    """Read `proc`'s stderr until a progress bar shows `at_least` of `total` done (or the stream
    ends, or `timeout_s` passes); returns what was read."""
    pattern = re.compile(rb"\| *(\d+)/" + str(total).encode() + rb" ")
    seen, deadline = b"", time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        chunk = os.read(proc.stderr.fileno(), 4096)
        if not chunk:
            break
        seen += chunk
        done = [int(m) for m in pattern.findall(seen)]
        if done and max(done) >= at_least:
            break
    return seen.decode(errors="replace")
