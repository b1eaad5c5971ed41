"""What every scene source shares: the error a bad scene id raises, the real-data prefixes and
the Lyft agent filter's threshold. The sources depend on this module rather than on the package
that dispatches to them, so that no import runs in a circle."""

from __future__ import annotations

import math


class SceneIdError(ValueError):
    """A scene id that names no scene; the message says what would be valid."""


REAL_DATA_PREFIXES = ("lyft", "av2")
# L5Kit's default filter_agents_threshold: a Lyft agent row is kept where its label probabilities
# over the known classes sum above it (sources/lyft.py, agent_label_filter)
LYFT_AGENT_THRESHOLD = 0.5
AGENT_THRESHOLD_RANGE = (-1.0, 1.0)  # probabilities sum to 1: -1 keeps every agent row


def check_agent_threshold(threshold: float) -> float:
    """`threshold` if it is a number in AGENT_THRESHOLD_RANGE, else a ValueError saying so."""
    low, high = AGENT_THRESHOLD_RANGE
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or math.isnan(threshold) \
            or not low <= threshold <= high:
        raise ValueError(f"agent threshold must be a number in [{low:g}, {high:g}] (-1 keeps every agent), "
                         f"got {threshold!r}")
    return float(threshold)
