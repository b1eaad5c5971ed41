"""How the debugger's GUI writes numbers: a fixed number of decimals, nothing that reads as noise
(`6.81e-16` for a zero distance, `-0.00`), and points in metres beside their pixels."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

MISSING = "n/a"  # None or NaN: the value is undefined at this step


def format_number(value: float | None, decimals: int = 2, sign: bool = False) -> str:
    """`value` with `decimals` places: anything that rounds to zero is `0.00` (no `-0.00`, no
    `6.81e-16`), whole numbers given as ints stay whole, None and NaN read `n/a`, infinities
    `inf` / `-inf`. `sign` writes a `+` before positive values (offsets)."""
    if value is None:
        return MISSING
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return f"{int(value):+d}" if sign and value > 0 else str(int(value))
    number = float(value)
    if math.isnan(number):
        return MISSING
    if math.isinf(number):
        return ("+inf" if sign else "inf") if number > 0 else "-inf"
    text = f"{number:.{decimals}f}"
    if float(text) == 0.0:
        return f"{0.0:.{decimals}f}"
    return f"+{text}" if sign and number > 0 else text


def format_point(point: Sequence[float] | np.ndarray, decimals: int = 1) -> str:
    """A pair as `(a, b)`, each with format_number."""
    a, b = (float(v) for v in np.asarray(point, dtype=float).reshape(2))
    return f"({format_number(a, decimals)}, {format_number(b, decimals)})"


def format_goal(goal_m: Sequence[float] | np.ndarray, goal_px: Sequence[float] | np.ndarray | None = None) -> str:
    """A goal in the ego frame (x forward, y left, metres), with its raster pixel (row, col)
    beside it when given: `(12.5, -1.0) m ahead/left, pixel (66, 57)`."""
    text = f"{format_point(goal_m, 1)} m ahead/left"
    if goal_px is not None:
        row, col = (float(v) for v in np.asarray(goal_px, dtype=float).reshape(2))
        text += f", pixel ({format_number(round(row), 0)}, {format_number(round(col), 0)})"
    return text
