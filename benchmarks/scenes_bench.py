"""Procedural scene generation: wall time per scene, per family."""

from __future__ import annotations

import statistics
import time

from planner_core.sources.synthetic.families import Family
from planner_core.sources.synthetic.world import make_scene


def measure_scene_generation(seeds: range) -> list[dict]:
    """Median and max wall time (ms) of make_scene over `seeds`, for each family."""
    rows = []
    for family in Family:
        make_scene(family, seeds[0])  # warm-up
        times = []
        for seed in seeds:
            started = time.perf_counter()
            scene = make_scene(family, seed)
            times.append(1e3 * (time.perf_counter() - started))
        rows.append({"family": family.value, "scenes": len(seeds), "agents_last": scene.agents.num_agents,
                     "median_ms": statistics.median(times), "max_ms": max(times)})
    return rows
