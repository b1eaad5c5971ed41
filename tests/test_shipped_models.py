"""The checkpoints shipped in planner_core/weights: size, loading, outputs, open-loop quality."""

import numpy as np
import pytest

from planner_core import simulation as sim
from planner_core.bev.raster import RasterConfig, Rasterizer
from planner_core.bev.targets import TARGET_CONFIGS
from planner_core.models.base import Observation
from planner_core.models.goal_selection import GoalSelection
from planner_core.models.learned import Rasterizers, raster_config_for
from planner_core.models.registry import ARCHIVED_IDS, WEIGHTS_DIR, build_planner
from planner_core.sources import load_scene
from planner_core.training.checkpoint import load_checkpoint, read_info
from planner_core.training.openloop import openloop_figures, peak_figures
from planner_core.training.samples import SampleSpec, build_samples, scene_refs
from planner_core.training.train import TrainConfig
from planner_core.world.geometry import world_to_local
from planner_core.world.scene import EgoState

SHIPPED = ("M0", "M1", "M2a", "M2b", "M2c", "M2d", "M3")
HEATMAP_MODELS = ("M2a", "M2b", "M2c", "M2d", "M3")
HELD_OUT_FIRST_SEED = 9000  # training used seeds from 1000 on; validation the next 30


def test_shipped_files_fit_the_size_budget():
    sizes = {m: (WEIGHTS_DIR / f"{m}.safetensors").stat().st_size for m in SHIPPED}
    assert all(size <= 5_000_000 for size in sizes.values()), sizes
    total = sum(p.stat().st_size for p in WEIGHTS_DIR.glob("*.safetensors") if ".interrupted" not in p.name)
    assert total <= 36_000_000


@pytest.mark.parametrize("model_id", SHIPPED)
def test_shipped_planner_loads_and_gives_a_plan(model_id):
    info = read_info(WEIGHTS_DIR / f"{model_id}.safetensors")
    assert info.model_id == model_id
    planner = build_planner(model_id)
    scene = load_scene("intersection-0003")
    planner.reset(scene)
    ego = EgoState.from_log(scene.ego, 60, 10)
    raster = Rasterizer(scene, raster_config_for(planner, RasterConfig())).rasterize(60, ego)
    plan = planner.plan(Observation(scene=scene, t=60, ego=ego, raster=raster))
    if model_id in HEATMAP_MODELS:
        assert plan.heatmap.shape == (128, 128) and plan.heatmap.min() >= 0.0 and plan.heatmap.max() <= 1.0
    else:
        assert plan.heatmap is None
    if model_id == "M1":
        assert plan.extras["cost_map"].shape == (128, 128) and np.isfinite(plan.extras["cost_map"]).all()
    assert plan.waypoints.shape == (20, 3) and np.isfinite(plan.waypoints).all()


def test_archived_checkpoints_load_under_their_own_name():
    for archived, model_id in ARCHIVED_IDS.items():
        planner = build_planner(archived)
        assert planner.name == archived and planner.info.model_id == model_id


def test_shipped_m2d_plans_faster_to_the_same_goal_from_a_faster_start():
    """The second stage takes the ego's speed: one raster, one goal 20 m ahead, three speeds. The
    raster's ego history still shows the logged speed (7.6 m/s), which the network reads too, so
    the first step moves less than the speeds alone say (0.8 m between 4 and 12 m/s); the
    checkpoint before the speed input gave the same plan at every speed."""
    planner = build_planner("M2d")
    scene = load_scene(f"follow-{HELD_OUT_FIRST_SEED:04d}")
    planner.reset(scene)
    ego = EgoState.from_log(scene.ego, 60, 10)
    raster = Rasterizer(scene, raster_config_for(planner, RasterConfig())).rasterize(60, ego)
    bev = planner.info.raster_config.bev
    goal_px = np.array([bev.ego_row, bev.ego_col + 20.0 / bev.pixel_size_m])
    first_step = [float(np.hypot(*planner.waypoints_for_goal(raster, goal_px, v)[0, :2])) for v in (4.0, 8.0, 12.0)]
    assert first_step[0] < first_step[1] < first_step[2], first_step
    assert first_step[2] - first_step[0] > 0.1


@pytest.mark.parametrize("model_id", ["M2d", "M3"])
def test_shipped_heatmap_planner_finds_the_goal_and_reaches_it_open_loop(model_id):
    network, info = load_checkpoint(WEIGHTS_DIR / f"{model_id}.safetensors", model_id)
    spec = SampleSpec(raster=info.raster_config, target=TARGET_CONFIGS[model_id], step_stride=10)  # its own raster
    samples = build_samples(scene_refs(HELD_OUT_FIRST_SEED, 5), spec)
    figures = openloop_figures(network, samples)
    assert figures.num_samples >= 60
    assert figures.goal_error_median_m < 2.0
    assert figures.last_to_goal_median_m < 1.5
    peaks = peak_figures(network, samples)  # a goal peak well above the road's plateau
    assert peaks.maximum >= peaks.at_goal > peaks.on_road + 0.2 and 0.3 < peaks.on_road < 0.7


@pytest.mark.parametrize("model_id", [m for m in SHIPPED if m not in HEATMAP_MODELS])
def test_shipped_baselines_follow_the_log_open_loop(model_id):
    network, info = load_checkpoint(WEIGHTS_DIR / f"{model_id}.safetensors", model_id)  # in its own raster
    samples = build_samples(scene_refs(HELD_OUT_FIRST_SEED, 5), SampleSpec(raster=info.raster_config, target=None,
                                                                           step_stride=10))
    figures = openloop_figures(network, samples)
    assert figures.goal_error_median_m < 2.0 and figures.fde_m < 3.0
    assert figures.last_to_goal_median_m is None


HARD_HELD_OUT = [("M2d", f"nudge-{HELD_OUT_FIRST_SEED:04d}"), ("M2d", f"slowlead-{HELD_OUT_FIRST_SEED:04d}"),
                 ("M2d", f"intersection-{HELD_OUT_FIRST_SEED + 8:04d}"), ("M3", f"nudge-{HELD_OUT_FIRST_SEED:04d}"),
                 ("M3", f"slowlead-{HELD_OUT_FIRST_SEED:04d}"), ("M3", f"intersection-{HELD_OUT_FIRST_SEED + 11:04d}")]


@pytest.mark.parametrize(("model_id", "scene_id"), HARD_HELD_OUT)
def test_shipped_heatmap_planners_drive_held_out_scenes_of_the_hard_families(model_id, scene_id):
    """Closed loop under the shared tracker, on scenes no suite holds and training never saw: past
    a parked car, past a slow leader, and a red light (intersection-9008's log stops at it;
    intersection-9011's slows to 2.2 m/s for one and then turns, where M2d's argmax goal drifts
    to the side of its lane and leaves the road; M3 drives by its own goal rule, a 1-px blur and the sub-pixel peak)."""
    planner = build_planner(model_id)
    scene = load_scene(scene_id)
    run = sim.run_scene(scene, planner, sim.SimConfig(), Rasterizers(scene).for_planner(planner))
    assert run.result.passed, run.result.failures
    r = run.rollout
    if scene_id.startswith("slowlead"):
        leader = 0  # the slow leader is the layout's first vehicle
        t_end = int(r.t[-1])
        ahead = world_to_local((r.x[-1], r.y[-1], r.yaw[-1]),
                               np.array([[scene.agents.x[t_end, leader], scene.agents.y[t_end, leader]]]))[0, 0]
        assert ahead < 0.0, "the ego ends behind the slow leader"
    if scene_id == f"intersection-{HELD_OUT_FIRST_SEED + 8:04d}":
        # the log stops at the red; M2d slows to a crawl there (0.56 m/s) and does not cross at red
        assert scene.ego.speed.min() < 0.1 and r.speed.min() < 1.0
    if scene_id == f"intersection-{HELD_OUT_FIRST_SEED + 3:04d}":
        assert scene.ego.speed.min() < 1.1 and run.result.num_red_lights == 0


def test_shipped_m3_records_its_target_and_its_expert_relabelling_rounds():
    info = read_info(WEIGHTS_DIR / "M3.safetensors")
    assert info.training.target is None  # M3's own target: TARGET_CONFIGS["M3"]
    assert TARGET_CONFIGS["M3"].stop_at_red and TARGET_CONFIGS["M3"].swept_negatives
    record = info.training.dagger
    assert record is not None and len(record.rounds) == record.config.rounds == 6
    for done in record.rounds:
        assert done.states > 1000 and done.expert_refusals == 0 and done.steps == record.config.steps_per_round
        assert all(1000 <= seed < 9000 for seed in done.scene_seeds)  # training seeds only
    # each continuation took the next training scenes; the last four rounds drew their states weighted
    assert [done.scene_seeds[0] for done in record.rounds] == [1000 + 60 * i for i in range(6)]
    assert [done.weighted for done in record.rounds] == [False, False, True, True, True, True]
    assert info.training.sampling.pull_away_weight == 3.0
    # the last two rounds ran on the checkpoint of the four before (`--init-from ... --epochs 0`)
    assert info.training.init_from is not None and info.training.epochs == 0
    assert info.training.steps == 2 * record.config.steps_per_round
    # its goal rule, chosen on the fresh scenes (README, "M3": the goal rule), is the training default
    assert info.goal_selection == GoalSelection(blur_sigma_px=1.0, subpixel=True) == TrainConfig().goal_selection_of("M3")
