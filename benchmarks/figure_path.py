"""The PNG path a probe draws to, checked when its arguments are parsed: a probe that drives for a
minute must not find out only at its last line that it cannot write its picture."""

from __future__ import annotations

import argparse
from pathlib import Path


def checked_figure_path(p: argparse.ArgumentParser, flag: str, path: str | Path) -> Path:
    """`path` as a Path if it ends in .png and its folder exists, else the parser's one-line error."""
    path = Path(path).expanduser()
    if path.suffix.lower() != ".png":
        p.error(f"{flag} {path}: the picture is a PNG, give a path ending in .png")
    if not path.parent.is_dir():
        p.error(f"{flag} {path}: folder {str(path.parent)!r} does not exist; create it or choose another")
    return path
