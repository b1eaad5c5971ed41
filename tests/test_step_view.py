"""The step view (heatviz.step_view): each layer checked and converted once, and what the Rerun
sink's exported frames and the viser scene draw is what it holds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from heatviz.export.layers import bev_layers
from heatviz.step_view import step_view
from heatviz.viser_scene import scene_step
from planner_core import simulation as sim
from planner_core.bev.raster import RasterConfig
from planner_core.bev.targets import target_config
from planner_core.models.learned import Rasterizers
from planner_core.models.registry import build_planner
from planner_core.sources import load_scene
from planner_core.world.geometry import local_to_world

SCENE = "nudge-0003"


@pytest.fixture(scope="module")
def records():
    scene = load_scene(SCENE)
    planner = build_planner("M2d")
    rasterizer = Rasterizers(scene, RasterConfig()).for_planner(planner)
    return scene, list(sim.run(scene, planner, rasterizer, sim.SimConfig(num_steps=4), target_config("M2d")))


def test_the_view_holds_the_plan_goal_and_heatmap_of_its_record(records):
    scene, recs = records
    for record in recs:
        view = step_view(scene, record)
        plan = record.plan
        np.testing.assert_allclose(view.plan_world[0], [record.ego.x, record.ego.y])
        np.testing.assert_allclose(view.plan_world[1:], local_to_world(record.ego.pose, plan.waypoints[:, :2]))
        np.testing.assert_allclose(view.log_future_world[0], [scene.ego.x[record.t], scene.ego.y[record.t]])
        assert view.heatmap is plan.heatmap or np.array_equal(view.heatmap, plan.heatmap)
        assert view.goal_region.shape == view.heatmap.shape and view.goal_region.any()
        row, col = np.round(plan.goal_px).astype(int)
        assert view.goal_value == pytest.approx(float(plan.heatmap[row, col]))
        assert view.modes_px.shape == (len(plan.topk_goals_px), 2) and view.cost_map is None
        assert view.diagnostics.heatmap_max == pytest.approx(float(plan.heatmap[view.goal_region].max()))


def test_a_heatmap_that_cannot_be_drawn_is_none_everywhere_it_is_used(records):
    scene, recs = records
    record = recs[0]
    broken = dataclasses.replace(record, plan=dataclasses.replace(record.plan, heatmap=np.full((128, 128), np.nan,
                                                                                                np.float32)))
    view = step_view(scene, broken)
    assert view.heatmap is None and view.goal_region is None and view.goal_value is None
    assert view.goal_px is not None  # the goal is the plan's, drawn without a heatmap value
    origin = np.array([scene.ego.x[0], scene.ego.y[0]])
    assert scene_step(scene, broken, origin, RasterConfig().bev).heatmap is None
    assert bev_layers(scene, "M2d", broken).heatmap_rgba is None


def test_the_viewers_draw_the_views_plan_and_goal(records):
    scene, recs = records
    record = recs[-1]
    view = step_view(scene, record)
    origin = np.array([scene.ego.x[0], scene.ego.y[0]])
    shown = scene_step(scene, record, origin, RasterConfig().bev)
    np.testing.assert_allclose(shown.plan[:, :2], view.plan_world - origin)
    np.testing.assert_allclose(shown.goal[:2], view.frame.pixel_to_world(view.goal_px) - origin)
    assert shown.goal_value == view.goal_value
    layers = bev_layers(scene, "M2d", record)
    np.testing.assert_allclose(layers.plan_uv, view.frame.world_to_uv(view.plan_world))
    np.testing.assert_allclose(layers.goal_uv, view.goal_px[::-1])
