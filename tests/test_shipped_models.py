"""The checkpoints shipped in planner_core/weights: size, loading, outputs, open-loop quality."""

import numpy as np
import pytest

from planner_core.checkpoint import load_checkpoint, read_info
from planner_core.evaluate_openloop import openloop_figures, peak_figures
from planner_core.models.base import Observation
from planner_core.models.registry import WEIGHTS_DIR, build_planner
from planner_core.raster import RasterConfig, Rasterizer
from planner_core.samples import SampleSpec, build_samples, scene_refs
from planner_core.scene import EgoState
from planner_core.sources import load_scene
from planner_core.targets import TARGET_CONFIGS

SHIPPED = ("M0", "M1", "M2a", "M2b", "M2c", "M2d")
HEATMAP_MODELS = ("M2a", "M2b", "M2c", "M2d")
HELD_OUT_FIRST_SEED = 9000  # training used seeds from 1000 on; validation the next 30


def test_shipped_files_fit_the_size_budget():
    sizes = {m: (WEIGHTS_DIR / f"{m}.safetensors").stat().st_size for m in SHIPPED}
    assert all(size <= 5_000_000 for size in sizes.values()), sizes
    total = sum(p.stat().st_size for p in WEIGHTS_DIR.glob("*.safetensors") if ".interrupted" not in p.name)
    assert total <= 30_000_000


@pytest.mark.parametrize("model_id", SHIPPED)
def test_shipped_planner_loads_and_gives_a_plan(model_id):
    info = read_info(WEIGHTS_DIR / f"{model_id}.safetensors")
    assert info.model_id == model_id
    planner = build_planner(model_id)
    scene = load_scene("intersection-0003")
    planner.reset(scene)
    ego = EgoState.from_log(scene.ego, 60, 10)
    raster = Rasterizer(scene, RasterConfig()).rasterize(60, ego)
    plan = planner.plan(Observation(scene=scene, t=60, ego=ego, raster=raster))
    if model_id in HEATMAP_MODELS:
        assert plan.heatmap.shape == (128, 128) and plan.heatmap.min() >= 0.0 and plan.heatmap.max() <= 1.0
    else:
        assert plan.heatmap is None
    if model_id == "M1":
        assert plan.extras["cost_map"].shape == (128, 128) and np.isfinite(plan.extras["cost_map"]).all()
    assert plan.waypoints.shape == (20, 3) and np.isfinite(plan.waypoints).all()


def test_shipped_m2d_finds_the_goal_and_reaches_it_open_loop():
    network, _ = load_checkpoint(WEIGHTS_DIR / "M2d.safetensors", "M2d")
    samples = build_samples(scene_refs(HELD_OUT_FIRST_SEED, 5), SampleSpec(target=TARGET_CONFIGS["M2d"],
                                                                           step_stride=10))
    figures = openloop_figures(network, samples)
    assert figures.num_samples >= 60
    assert figures.goal_error_median_m < 2.0
    assert figures.last_to_goal_median_m < 1.5
    peaks = peak_figures(network, samples)  # a goal peak well above the road's plateau
    assert peaks.maximum >= peaks.at_goal > peaks.on_road + 0.2 and 0.3 < peaks.on_road < 0.7


@pytest.mark.parametrize("model_id", [m for m in SHIPPED if m not in HEATMAP_MODELS])
def test_shipped_baselines_follow_the_log_open_loop(model_id):
    network, _ = load_checkpoint(WEIGHTS_DIR / f"{model_id}.safetensors", model_id)
    samples = build_samples(scene_refs(HELD_OUT_FIRST_SEED, 5), SampleSpec(target=None, step_stride=10))
    figures = openloop_figures(network, samples)
    assert figures.goal_error_median_m < 2.0 and figures.fde_m < 3.0
    assert figures.last_to_goal_median_m is None
