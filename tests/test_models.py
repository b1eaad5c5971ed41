"""The learned planners' networks (M0, M1, M2a-M2d) and their Planner adapter."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from planner_core.bev.frame import BevConfig
from planner_core.bev.raster import RasterConfig, Rasterizer, channel_names
from planner_core.bev.targets import TARGET_CONFIGS
from planner_core.models.base import NUM_WAYPOINTS, PlanOutput
from planner_core.models.costmap import LatticeConfig, lattice, rotate_poses
from planner_core.models.heatmap import HeatmapPlannerConfig, PixelGrid, _window_max, nms_topk
from planner_core.models.learned import LearnedPlanner, PlannerInputError
from planner_core.models.resnet import ModelConfigError
from planner_core.models.unet import OutputUpsampling, output_head
from planner_core.models.zoo import (
    MODEL_IDS,
    ModelKind,
    UnknownModelError,
    build_network,
    default_model_config,
    model_kind,
    parameter_count,
)
from planner_core.simulation.config import SimConfig
from planner_core.simulation.loop import run
from planner_core.sources import load_scene
from planner_core.training.batches import make_batch
from planner_core.training.samples import SampleSpec, render_scene, scene_refs
from planner_core.training.train import Objective
from planner_core.world.json_values import SchemaError, from_json_value, to_json_value

WIDTH = 8
CHANNELS = len(channel_names(RasterConfig()))


def network(model_id: str, seed: int = 0):
    torch.manual_seed(seed)
    net = build_network(default_model_config(model_id, CHANNELS, width=WIDTH)).eval()
    return net.to(memory_format=torch.channels_last)


@pytest.fixture(scope="module")
def scene():
    return load_scene("follow-1003")


@pytest.fixture(scope="module")
def batch8():
    """8 real samples of one training scene with the M2d target."""
    ref = scene_refs(1000, 1)[0]
    samples = render_scene(ref, SampleSpec(target=TARGET_CONFIGS["M2d"], step_stride=19))
    from planner_core.training.samples import _sample_set

    s = _sample_set(SampleSpec(target=TARGET_CONFIGS["M2d"], step_stride=19), (ref,), samples)
    assert len(s) == 8
    return s


@pytest.mark.parametrize("model_id", MODEL_IDS)
def test_shapes_and_value_ranges(model_id):
    net = network(model_id)
    x = torch.rand(2, CHANNELS, 128, 128)
    kind = model_kind(model_id)
    speed = torch.tensor([5.0, 0.0])
    if kind is ModelKind.HEATMAP:
        out = net.infer(x, speed=speed)
        assert out.heatmap.shape == (2, 128, 128)
        assert float(out.heatmap.min()) >= 0.0 and float(out.heatmap.max()) <= 1.0
        assert out.waypoints.shape == (2, NUM_WAYPOINTS, 3)
        r0, c0, r1, c1 = net.config.goal_search_box
        assert ((out.goal_px[:, 0] >= r0) & (out.goal_px[:, 0] < r1) & (out.goal_px[:, 1] >= c0)
                & (out.goal_px[:, 1] < c1)).all()
        assert torch.allclose(out.goal_m, net.grid.to_metres(out.goal_px))
        assert out.topk_px.shape == (2, net.config.top_k, 2)
        assert (out.topk_scores[:, :-1] >= out.topk_scores[:, 1:]).all()
    elif kind is ModelKind.COST_MAP:
        out = net.infer(x, torch.tensor([5.0, 0.0]))
        assert out.cost_map.shape == (2, 128, 128)
        assert out.costs.shape == (2, net.config.lattice.num_candidates)
        assert net.config.lattice.num_candidates >= 64
        assert torch.allclose(out.costs.min(1).values, -out.topk_scores[:, 0])
        assert out.waypoints.shape == (2, NUM_WAYPOINTS, 3) and (out.speeds >= 0).all()
    else:
        out = net.infer(x, speed)
        assert out.shape == (2, NUM_WAYPOINTS, 3)
        assert torch.isfinite(out).all()
    if kind is not ModelKind.COST_MAP:  # M0 and the second stage take the speed, and need it
        with pytest.raises(ModelConfigError, match="takes the ego's speed"):
            net.infer(x)
        with pytest.raises(ModelConfigError, match=r"one value per batch row \(2\), got 3"):
            net.infer(x, speed=torch.tensor([1.0, 2.0, 3.0]))


def test_the_speed_reaches_the_second_stage_and_old_configs_do_without():
    torch.manual_seed(0)
    net = network("M2d")
    x = torch.rand(1, CHANNELS, 128, 128)
    goal = torch.tensor([[60.0, 70.0]])
    slow, fast = (net.infer(x, goal, torch.tensor([v])).waypoints for v in (2.0, 12.0))
    assert not torch.allclose(slow, fast)  # the speed changes the plan to the same goal
    old = build_network(dataclasses.replace(net.config, speed_input=False)).eval()
    assert old.waypoint_mlp[0].in_features == net.waypoint_mlp[0].in_features - 1
    assert old.infer(x, goal).waypoints.shape == (1, NUM_WAYPOINTS, 3)  # no speed needed
    m0 = build_network(dataclasses.replace(network("M0").config, speed_input=False))
    assert m0.head[0].in_features == net.config.encoder.embedding_dim


@pytest.mark.parametrize("upsampling", list(OutputUpsampling))
def test_the_output_head_keeps_a_flat_input_flat_unless_it_shuffles_pixels(upsampling):
    torch.manual_seed(0)
    head = output_head(8, 1, upsampling).eval()
    with torch.no_grad():
        out = head(torch.ones(1, 8, 16, 16))[0, 0, 2:-2, 2:-2]  # away from the conv's zero padding
    assert out.shape == (28, 28)
    phases = torch.stack([out[r::2, c::2].mean() for r in (0, 1) for c in (0, 1)])  # the 2x2 block's pixels
    if upsampling is OutputUpsampling.BILINEAR:
        assert float(out.max() - out.min()) < 1e-6  # one set of weights for every output pixel
    else:
        assert float(phases.max() - phases.min()) > 1e-3  # each pixel of a block has weights of its own


def test_the_heatmap_head_is_recorded_and_a_sidecar_without_it_means_pixel_shuffle():
    shipped = default_model_config("M2d", CHANNELS, width=WIDTH)
    assert shipped.output_upsampling is OutputUpsampling.PIXEL_SHUFFLE  # the shipped models' head
    config = default_model_config("M2d", CHANNELS, width=WIDTH, output_upsampling=OutputUpsampling.BILINEAR)
    assert not any(isinstance(m, torch.nn.PixelShuffle) for m in build_network(config).modules())
    data = to_json_value(config)
    assert data["output_upsampling"] == "bilinear"
    assert from_json_value(HeatmapPlannerConfig, data, "architecture") == config
    del data["output_upsampling"]  # a sidecar written before the field
    old = from_json_value(HeatmapPlannerConfig, data, "architecture")
    assert old.output_upsampling is OutputUpsampling.PIXEL_SHUFFLE
    assert any(isinstance(m, torch.nn.PixelShuffle) for m in build_network(old).modules())
    with pytest.raises(SchemaError, match="'nearest' is not one of \\['bilinear', 'pixel_shuffle'\\]"):
        from_json_value(HeatmapPlannerConfig, {**data, "output_upsampling": "nearest"}, "architecture")


def test_parameter_counts_scale_with_width():
    small = parameter_count(build_network(default_model_config("M2d", CHANNELS, width=8)))
    large = parameter_count(build_network(default_model_config("M2d", CHANNELS, width=16)))
    assert 3.0 < large / small < 4.1  # about (16 / 8)^2, less the width-independent parts
    with pytest.raises(ModelConfigError, match="width"):
        default_model_config("M2d", CHANNELS, width=7)


def test_unknown_model_lists_valid_ids():
    with pytest.raises(UnknownModelError, match="valid models: M0, M1, M2a, M2b, M2c, M2d, M3"):
        default_model_config("M4", CHANNELS)


def test_deterministic_for_a_fixed_seed():
    x = torch.rand(1, CHANNELS, 128, 128)
    a, b, c = network("M2d", 3), network("M2d", 3), network("M2d", 4)
    v = torch.zeros(len(x))
    assert torch.equal(a.infer(x, speed=v).heatmap, b.infer(x, speed=v).heatmap)
    assert torch.equal(a.infer(x, speed=v).waypoints, b.infer(x, speed=v).waypoints)
    assert not torch.equal(a.infer(x, speed=v).heatmap, c.infer(x, speed=v).heatmap)


def test_pixel_grid_matches_bev_frame():
    bev = BevConfig()
    frame = bev.frame((3.0, -2.0, 0.7))
    grid = PixelGrid.of(bev)
    pixels = np.array([[64.0, 32.0], [10.5, 100.25], [120.0, 3.0]])
    ego = frame.pixel_to_ego(pixels)
    np.testing.assert_allclose(grid.to_metres(torch.from_numpy(pixels)).numpy(), ego, atol=1e-9)
    np.testing.assert_allclose(grid.to_pixels(torch.from_numpy(ego)).numpy(), pixels, atol=1e-9)


def test_nms_topk_finds_separate_peaks():
    heat = torch.zeros(1, 32, 32)
    heat[0, 5, 5], heat[0, 5, 6], heat[0, 20, 25] = 0.9, 0.8, 0.7  # (5, 6) sits inside (5, 5)'s radius
    px, scores = nms_topk(heat, 2, radius_px=2)
    assert px[0].tolist() == [[5, 5], [20, 25]]
    assert scores[0].tolist() == pytest.approx([0.9, 0.7])


@pytest.mark.parametrize("radius", [0, 1, 4, 9])
def test_nms_window_max_equals_a_square_max_pool(radius):
    """The separable shift-max nms_topk uses is max_pool2d's square window, value for value,
    with -inf (outside the search region) and ties."""
    gen = torch.Generator().manual_seed(radius)
    heat = torch.rand(3, 40, 57, generator=gen).round(decimals=1)  # many ties
    heat[1, :, :7] = -torch.inf
    expected = torch.nn.functional.max_pool2d(heat[:, None], 2 * radius + 1, 1, radius)[:, 0]
    pooled = _window_max(_window_max(heat, radius, -2), radius, -1)
    assert torch.equal(pooled, expected)


def test_lattice_kinematics():
    config = LatticeConfig()
    speed = torch.tensor([10.0, 0.0])
    poses, speeds = lattice(speed, config)
    assert poses.shape == (2, config.num_candidates, NUM_WAYPOINTS, 3) and config.num_candidates >= 64
    assert (speeds >= 0).all() and (speeds <= config.max_speed_mps).all()
    straight = config.accelerations_mps2.index(0.0) * config.num_shapes + config.curvatures_per_m.index(0.0)
    t = torch.arange(1, 21) * 0.1
    torch.testing.assert_close(poses[0, straight, :, 0], 10.0 * t)
    torch.testing.assert_close(poses[0, straight, :, 1:], torch.zeros(20, 2))
    assert torch.allclose(poses[1, straight], torch.zeros(20, 3))  # standing, no acceleration: stays put
    # every candidate's heading follows its path's direction
    step = poses[0, :, 1:, :2] - poses[0, :, :-1, :2]
    heading = torch.atan2(step[..., 1], step[..., 0])
    mid = 0.5 * (poses[0, :, 1:, 2] + poses[0, :, :-1, 2])
    moving = step.norm(dim=-1) > 0.05
    assert (torch.remainder(heading - mid + np.pi, 2 * np.pi) - np.pi)[moving].abs().max() < 0.05
    turned = rotate_poses(poses[:1], torch.tensor([0.3]))
    np.testing.assert_allclose(turned[..., :2].norm(dim=-1), poses[:1, ..., :2].norm(dim=-1), atol=1e-5)
    with pytest.raises(ModelConfigError, match="at least 64"):
        LatticeConfig(accelerations_mps2=(0.0,))


@pytest.mark.parametrize("model_id", ["M0", "M1", "M2d"])
def test_overfits_a_batch_of_eight(model_id, batch8):
    torch.manual_seed(0)
    net = build_network(default_model_config(model_id, CHANNELS, width=WIDTH)).train()
    net = net.to(memory_format=torch.channels_last)  # the batch's layout; mixed layouts are slow on CPUs
    objective = Objective.of(model_id, RasterConfig(), waypoint_weight=0.1)
    batch = make_batch(batch8, np.arange(8), torch.device("cpu"))
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        loss, _ = objective.loss(net, batch)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    assert min(losses[-5:]) < losses[0] / 10, losses


@pytest.mark.parametrize("model_id", ["M0", "M1", "M2d"])
def test_learned_planner_drives_closed_loop(model_id, scene):
    planner = LearnedPlanner(network(model_id), model_id, channel_names(RasterConfig()))
    records = list(run(scene, planner, Rasterizer(scene), SimConfig(num_steps=3)))
    assert len(records) == 3
    for record in records:
        plan = record.plan
        assert isinstance(plan, PlanOutput) and np.isfinite(plan.waypoints).all()
        np.testing.assert_allclose(plan.goal_m, record.raster.frame.pixel_to_ego(plan.goal_px), atol=1e-6)
        if model_id == "M2d":
            assert plan.heatmap.shape == (128, 128) and plan.heatmap.dtype == np.float32
            assert 0.0 <= plan.heatmap.min() and plan.heatmap.max() <= 1.0
            assert plan.topk_goals_px.shape == (5, 2)
        if model_id == "M1":
            assert plan.extras["cost_map"].shape == (128, 128) and plan.speeds.shape == (20,)
        assert plan.inference_s > 0


def test_waypoints_for_goal_and_rotated_rasters(scene):
    planner = LearnedPlanner(network("M2d"), "M2d", channel_names(RasterConfig()))
    rasterizer = Rasterizer(scene)
    from planner_core.world.scene import EgoState

    ego = EgoState.from_log(scene.ego, 40, 10)
    raster = rasterizer.rasterize(40, ego)
    goal_px = np.array([60.0, 80.0])
    plan = planner.plan_for_goal(raster, goal_px, ego.speed)
    np.testing.assert_allclose(plan.goal_px, goal_px)
    np.testing.assert_allclose(plan.goal_m, raster.frame.pixel_to_ego(goal_px))
    assert planner.waypoints_for_goal(raster, goal_px, ego.speed).shape == (20, 3)
    # the same picture turned: the ego-frame plan of the goal's world point turns back with it
    turned = rasterizer.rasterize(40, ego, rotation_offset_rad=0.4)
    world = raster.frame.pixel_to_world(goal_px)
    plan_turned = planner.plan_for_goal(turned, turned.frame.world_to_pixel(world), ego.speed)
    np.testing.assert_allclose(plan_turned.goal_m, plan.goal_m, atol=1e-6)
    with pytest.raises(PlannerInputError, match="only the heatmap models"):
        LearnedPlanner(network("M0"), "M0", channel_names(RasterConfig())).plan_for_goal(raster, goal_px, 5.0)
    with pytest.raises(PlannerInputError, match="row, col"):
        planner.plan_for_goal(raster, np.array([1.0, np.nan]), 5.0)
