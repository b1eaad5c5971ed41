import numpy as np
import pytest

from planner_core.bev.raster import RasterConfig, Rasterizer
from planner_core.bev.targets import TARGET_CONFIGS, build_target_from_raster
from planner_core.models.base import PlanOutput
from planner_core.models.plan_diagnostics import count_modes, diagnose, goal_region, heatmap_entropy, search_mask
from planner_core.world.scene import EgoState
from tests.handmade import straight_scene


def blob(shape, centre, sigma=2.0, peak=1.0):
    rows, cols = np.mgrid[: shape[0], : shape[1]]
    return (peak * np.exp(-((rows - centre[0]) ** 2 + (cols - centre[1]) ** 2) / (2 * sigma**2))).astype(np.float32)


@pytest.fixture(scope="module")
def step():
    scene = straight_scene(agents=[(25.0, 3.5, 0.0, 10.0)])  # one car in the left lane
    t = 40
    raster = Rasterizer(scene, RasterConfig()).rasterize(t, EgoState.from_log(scene.ego, t, 10))
    target = build_target_from_raster(scene, t, raster, TARGET_CONFIGS["M2d"])
    return scene, raster, target


def test_modes_and_entropy_on_hand_made_heatmaps():
    one = blob((128, 128), (64, 70))
    two = np.maximum(one, blob((128, 128), (30, 100), peak=0.8))
    assert count_modes(one) == 1 and count_modes(two) == 2
    assert count_modes(np.maximum(one, blob((128, 128), (30, 100), peak=0.3))) == 1  # below half the peak
    assert count_modes(np.zeros((128, 128), np.float32)) == 0
    assert count_modes(np.full((16, 16), 0.7, np.float32)) == 1  # a plateau is one mode
    assert heatmap_entropy(np.ones((8, 8), np.float32)) == pytest.approx(np.log(64))
    assert heatmap_entropy(np.zeros((8, 8), np.float32)) is None
    assert heatmap_entropy(two) > heatmap_entropy(one)


def test_perfect_heatmap_plan_has_zero_loss_and_no_goal_error(step):
    scene, raster, target = step
    goal_m = target.goal_ego_m
    waypoints = np.zeros((20, 3))
    waypoints[:, 0] = np.linspace(goal_m[0] / 20, goal_m[0], 20)
    waypoints[:, 1] = np.linspace(goal_m[1] / 20, goal_m[1], 20)
    plan = PlanOutput(waypoints=waypoints, heatmap=target.heatmap.copy(), goal_px=target.goal_px, goal_m=goal_m,
                      inference_s=0.004)
    d = diagnose(plan, raster, target)
    assert d.target_loss == pytest.approx(0.0)
    assert d.goal_error_m == pytest.approx(0.0, abs=1e-9)
    assert d.heatmap_at_logged_goal == pytest.approx(1.0)
    assert d.heatmap_max == pytest.approx(1.0)
    assert d.last_waypoint_to_goal_m == pytest.approx(0.0, abs=1e-9)
    assert d.mass_off_road == pytest.approx(0.0)  # the target is zero off the road
    assert 0.0 < d.mass_on_agents < 0.2  # the car's own cells carry only its negative kernel
    assert d.inference_ms == pytest.approx(4.0)


def test_mass_off_road_and_on_agents_and_goal_error(step):
    scene, raster, target = step
    road = raster.channel("drivable_area") >= 128
    agents = raster.channel("agents_t0") >= 128
    off = np.where(road, 0.0, 1.0).astype(np.float32)
    d = diagnose(PlanOutput(waypoints=np.zeros((20, 3)), heatmap=off), raster, target)
    assert d.mass_off_road == pytest.approx(1.0) and d.mass_on_agents == pytest.approx(0.0)
    on_car = agents.astype(np.float32)
    d = diagnose(PlanOutput(waypoints=np.zeros((20, 3)), heatmap=on_car, goal_m=target.goal_ego_m + [3.0, 4.0]),
                 raster, target)
    assert d.mass_on_agents == pytest.approx(1.0)
    assert d.goal_error_m == pytest.approx(5.0)
    assert d.last_waypoint_to_goal_m == pytest.approx(np.hypot(*(target.goal_ego_m + [3.0, 4.0])))


def test_plans_without_heatmap_or_with_nan_give_none_not_errors(step):
    scene, raster, target = step
    d = diagnose(PlanOutput(waypoints=np.zeros((20, 3))), raster, target)
    assert d.heatmap_max is None and d.heatmap_modes is None and d.target_loss is None and d.goal_error_m is None
    nan = np.full((128, 128), np.nan, np.float32)
    d = diagnose(PlanOutput(waypoints=np.full((20, 3), np.nan), heatmap=nan, goal_m=np.array([1.0, 0.0])),
                 raster, target)
    assert d.heatmap_max is None and d.mass_off_road is None and d.last_waypoint_to_goal_m is None


def test_heatmap_figures_count_only_the_road_inside_the_searched_box(step):
    """A bright band outside the search box (never supervised) and one peak on the lane inside it:
    one mode, the peak's height as the maximum, and the box's mass alone in the shares."""
    scene, raster, target = step
    road = raster.channel("drivable_area") >= 128
    rows, cols = np.nonzero(road)
    peak_px = (int(np.median(rows)), int(np.median(cols)))
    h = blob((128, 128), peak_px, peak=0.8)
    band = np.zeros((128, 128), np.float32)
    band[:, :8] = 1.0  # a checkerboard-like band along the left edge, outside the box
    band[::2, :8] = 0.3
    box = (peak_px[0] - 20, 16, peak_px[0] + 20, 112)
    plan = PlanOutput(waypoints=np.zeros((20, 3)), heatmap=np.maximum(h, band), search_box=box)
    d = diagnose(plan, raster, target)
    assert d.heatmap_modes == 1
    assert d.heatmap_max == pytest.approx(0.8, abs=1e-3)
    mask = np.zeros((128, 128), bool)
    mask[box[0]:box[2], box[1]:box[3]] = True
    expect_off = float(h[mask & ~road].sum(dtype=np.float64) / h[mask].sum(dtype=np.float64))
    assert d.mass_off_road == pytest.approx(expect_off)
    whole = diagnose(PlanOutput(waypoints=np.zeros((20, 3)), heatmap=np.maximum(h, band)), raster, target)
    assert whole.heatmap_modes > 1 and whole.heatmap_max == pytest.approx(1.0)  # no box: the whole image counts
    region = goal_region(plan, raster)
    assert region.sum() == (mask & road).sum() and not region[:, :8].any()


def test_goal_region_is_the_box_alone_without_a_raster_and_none_without_a_heatmap():
    plan = PlanOutput(waypoints=np.zeros((20, 3)), heatmap=np.ones((32, 32), np.float32), search_box=(4, 2, 10, 30))
    region = goal_region(plan, shape=(32, 32))
    assert region.sum() == 6 * 28 and region[4, 2] and not region[10, 2] and not region[4, 30]
    assert goal_region(PlanOutput(waypoints=np.zeros((20, 3))), shape=(32, 32)) is None
    assert search_mask(PlanOutput(waypoints=np.zeros((20, 3))), (4, 4)).all()


def test_a_heatmap_planner_names_the_box_its_argmax_searched(step):
    from planner_core.models.base import Observation
    from planner_core.models.learned import raster_config_for
    from planner_core.models.registry import build_planner

    scene = step[0]
    planner = build_planner("M2d")
    ego = EgoState.from_log(scene.ego, 40, 10)
    raster = Rasterizer(scene, raster_config_for(planner, RasterConfig())).rasterize(40, ego)
    plan = planner.plan(Observation(scene, 40, ego, raster))
    assert plan.search_box == tuple(planner.network.config.goal_search_box)
    r0, c0, r1, c1 = plan.search_box
    assert r0 <= plan.goal_px[0] < r1 and c0 <= plan.goal_px[1] < c1
