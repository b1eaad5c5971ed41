"""How many threads batch-1 inference gets: all cores but one."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch


def spare_core_threads() -> int:
    return max(1, (os.cpu_count() or 2) - 1)


@contextlib.contextmanager
def inference_threads(count: int | None = None) -> Iterator[None]:
    """Run batch-1 inference on all cores but one (or `count`): a torch pool that spans every
    core stalls whenever another thread is busy (Rerun's encoders, a viewer, another job): on 2
    loaded cores M2d takes about 150 ms a step instead of 17."""
    before = torch.get_num_threads()
    torch.set_num_threads(count or spare_core_threads())
    try:
        yield
    finally:
        torch.set_num_threads(before)
