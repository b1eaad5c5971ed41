"""The fresh seeds the probes run on: procedural scenes 9000-9999, in no suite and no training set."""

from __future__ import annotations

import argparse

FIRST_FRESH, STOP_FRESH = 9000, 10000


def add_seeds_argument(p: argparse.ArgumentParser, default: tuple[int, int], what: str = "seeds") -> None:
    p.add_argument("--seeds", nargs=2, type=int, default=list(default), metavar=("FIRST", "STOP"),
                   help=f"fresh {what} FIRST..STOP-1, within 9000-9999")


def fresh_seeds(p: argparse.ArgumentParser, seeds: list[int]) -> range:
    """The parsed `--seeds FIRST STOP` as a range, or the parser's one-line error."""
    first, stop = seeds
    if not FIRST_FRESH <= first < stop <= STOP_FRESH:
        p.error(f"--seeds must be fresh seeds within 9000-9999 with FIRST < STOP, got {first} {stop}")
    return range(first, stop)
