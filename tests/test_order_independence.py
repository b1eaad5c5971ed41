"""A planner's closed-loop result is its own: the same whatever ran before it in the process, in
the same evaluation (any order, any number of workers, either backend), or beside it in a replay.

The raster of a pose is a pure function of (scene, pose, time, config) (tests/test_raster.py
pins that directly); these tests pin it end to end, where any other state shared between the
planners of one run (a cache, a generator, thread settings) would show too.
"""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest

from planner_core import evaluation as E
from planner_core import simulation as sim
from planner_core.models.base import NUM_WAYPOINTS, Observation, PlanOutput
from planner_core.models.registry import build_planner
from planner_core.sources import load_scene
from planner_core.world.geometry import offset_polyline
from planner_core.world.scene import EgoTrack, Lane, MapData, Route

SCENES = ("follow-0003", "nudge-0004")
STEPS = 25


def _config(out_dir, models, workers=1, backend=E.Backend.PROCESS):
    return E.EvalConfig(models=models, out_dir=out_dir, scene_ids=SCENES, workers=workers, num_steps=STEPS,
                        ood=False, progress=False, backend=backend)


def _model_results(out_dir, model):
    """The model's rows (wall times left out) and its per-scene JSON, by scene."""
    with open(out_dir / "results.csv") as f:
        rows = [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f) if r["model"] == model]
    details = {p.stem: json.loads(p.read_text()) for p in sorted((out_dir / "scenes" / model).rglob("*.json"))}
    for detail in details.values():
        detail.pop("wall_s", None)
    return sorted(rows, key=lambda r: r["scene_id"]), details


@pytest.fixture(scope="module")
def m0_alone(tmp_path_factory):
    out = E.run_evaluation(_config(tmp_path_factory.mktemp("alone"), ("M0",)))
    rows, details = _model_results(out, "M0")
    assert len(rows) == len(SCENES) and all(r["steps"] == str(STEPS) for r in rows)
    return rows, details


@pytest.mark.parametrize("models, workers", [(("M1", "M0"), 1), (("M0", "M1"), 1), (("M1", "M0"), 2),
                                             (("M0", "M1"), 2)])
def test_m0_evaluated_beside_m1_gets_the_result_it_gets_alone(m0_alone, tmp_path, models, workers):
    out = E.run_evaluation(_config(tmp_path, models, workers))
    assert _model_results(out, "M0") == m0_alone


def test_m0_evaluated_beside_m1_on_ray_gets_the_result_it_gets_alone(m0_alone, tmp_path):
    import ray

    try:
        out = E.run_evaluation(_config(tmp_path, ("M1", "M0"), backend=E.Backend.RAY))
    finally:
        ray.shutdown()
    assert _model_results(out, "M0") == m0_alone


class Racer:
    """Races down the road, 10 m a step under the ideal ego model: whatever a rasterizer caches
    around where an ego has been, the planners after this one start far from it."""

    name = "racer"

    def reset(self, scene) -> None:
        pass

    def plan(self, obs: Observation) -> PlanOutput:
        k = np.arange(1, NUM_WAYPOINTS + 1, dtype=np.float64)
        waypoints = np.stack([10.0 * k, np.zeros_like(k), np.zeros_like(k)], -1)
        return PlanOutput(waypoints=waypoints, speeds=np.full(NUM_WAYPOINTS, 100.0))


def _long_road_scene():
    """Two lanes winding over 6 km (a map far larger than the view), the ego driving lane 1 at a
    speed that puts it between the map cache's pixels."""
    from handmade import straight_scene

    x = np.linspace(-3000.0, 3000.0, 2401)
    centre = np.stack([x, 20.0 * np.sin(x / 150.0)], -1)
    lanes = tuple(Lane(id=i + 1, centreline=offset_polyline(centre, 3.5 * i),
                       left_boundary=offset_polyline(centre, 3.5 * i + 1.75),
                       right_boundary=offset_polyline(centre, 3.5 * i - 1.75),
                       left_neighbour=2 if i == 0 else None, right_neighbour=1 if i == 1 else None) for i in range(2))
    drivable = np.concatenate([lanes[1].left_boundary, lanes[0].right_boundary[::-1]])
    scene = straight_scene(num_steps=80)
    s = 9.7 * np.arange(scene.num_steps) * scene.dt  # arc length; the road is gentle, x ~ s
    ego = EgoTrack(x=s, y=20.0 * np.sin(s / 150.0), yaw=np.arctan(20.0 / 150.0 * np.cos(s / 150.0)),
                   speed=np.full(scene.num_steps, 9.7))
    return dataclasses.replace(scene, map=MapData(lanes=lanes, drivable_areas=(drivable,)), ego=ego,
                               route=Route(lane_ids=(1,), polyline=lanes[0].centreline))


def _recorded_run(scene, planners, config):
    """Each planner's (t, pose, raster, plan waypoints) per step and its verdict, as a replay
    drives them: one rasterizer per raster configuration for the scene, the planners one after
    another."""
    from heatviz.replay import Rasterizers

    rasterizers = Rasterizers(scene)
    out = {}
    for planner in planners:
        judged = sim.JudgedRun(scene, planner, rasterizers.for_planner(planner), config)
        steps = [(r.t, r.ego.pose, r.raster.data.copy(), r.plan.waypoints.copy()) for r in judged]
        out[planner.name] = (steps, E.result_json(judged.result))
    return out


@pytest.mark.parametrize("scene_id, ego_model, before", [
    ("long-road", sim.EgoModel.IDEAL, "racer"),  # the racer takes the ego far from anything cached
    ("lanechange-0002", sim.EgoModel.TRACKER, "M1"),  # as replays drive
])
def test_a_replay_gives_a_planner_the_same_run_beside_others_as_alone(scene_id, ego_model, before):
    scene = _long_road_scene() if scene_id == "long-road" else load_scene(scene_id)
    config = sim.SimConfig(num_steps=20, ego_model=ego_model)
    alone = _recorded_run(scene, [build_planner("M0")], config)["M0"]
    beside = _recorded_run(scene, [Racer() if before == "racer" else build_planner(before), build_planner("M0")],
                           config)
    if before == "racer":
        last = beside["racer"][0][-1][1]
        assert np.hypot(last[0] - scene.ego.x[-1], last[1] - scene.ego.y[-1]) > 100.0
    steps_alone, verdict_alone = alone
    steps_beside, verdict_beside = beside["M0"]
    assert [step[:2] for step in steps_beside] == [step[:2] for step in steps_alone]  # (t, pose)
    for (t, _, raster, plan), (_, _, raster_alone, plan_alone) in zip(steps_beside, steps_alone):
        assert np.array_equal(raster, raster_alone), f"step {t}: the raster depends on the planners before"
        assert np.array_equal(plan, plan_alone), f"step {t}"
    assert verdict_beside == verdict_alone


def test_replay_compare_gives_each_planner_its_result_under_planner():
    from heatviz.replay import run_replay

    scene = load_scene("nudge-0004")
    config = sim.SimConfig(num_steps=20)
    alone = run_replay(scene, [build_planner("M0")], None, config, progress=False).verdicts
    both = run_replay(scene, [build_planner("M1"), build_planner("M0")], None, config, progress=False).verdicts
    m1_alone = run_replay(scene, [build_planner("M1")], None, config, progress=False).verdicts
    assert E.result_json(both["M0"]) == E.result_json(alone["M0"])
    assert E.result_json(both["M1"]) == E.result_json(m1_alone["M1"])
