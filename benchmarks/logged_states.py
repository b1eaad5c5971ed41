"""Open-loop probes put the ego on its log and let a model plan there: the states and plans they
share (benchmarks.plan_speed, benchmarks.goal_reach)."""

from __future__ import annotations

from collections.abc import Iterator


def plans_on_the_log(planner, families: list[str], seeds: range, every: int, ahead_steps: int) -> Iterator[tuple]:
    """Yield (scene, t, raster, plan) at every `every`-th logged step of each procedural scene
    `<family>-<seed>` that has a full past and `ahead_steps` of log after it, with the ego on its
    log and `planner` reset at each step, so that no plan depends on the one before."""
    from planner_core.models.base import Observation
    from planner_core.models.learned import Rasterizers
    from planner_core.sources import load_scene
    from planner_core.world.scene import EgoState

    for family in families:
        for seed in seeds:
            scene = load_scene(f"{family}-{seed:04d}")
            rasterizer = Rasterizers(scene).for_planner(planner)
            history = rasterizer.config.history_steps
            for t in range(history, scene.num_steps - ahead_steps, every):
                ego = EgoState.from_log(scene.ego, t, history, scene.dt)
                planner.reset(scene)
                raster = rasterizer.rasterize(t, ego)
                yield scene, t, raster, planner.plan(Observation(scene, t, ego, raster))
