"""Losses against hand-computed values on tiny examples, their gradients, and their invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from handmade import straight_scene
from hypothesis import given, settings
from hypothesis import strategies as st

from planner_core.bev.frame import BevConfig
from planner_core.bev.targets import TARGET_CONFIGS, build_target
from planner_core.training.losses import (
    LossShapeError,
    heatmap_l2_loss,
    max_margin_loss,
    relaxed_hourglass_loss,
    waypoint_l2_loss,
)

PRED = torch.tensor([[[0.5, 1.0], [0.0, 0.2]]], dtype=torch.float64)
TARGET = torch.tensor([[[0.5, 0.5], [1.0, 0.0]]], dtype=torch.float64)
# squared errors 0, 0.25, 1, 0.04; relaxed weights 0.6, 0.6, 1, 1


def test_relaxed_hourglass_on_a_tiny_example():
    pred = PRED.clone().requires_grad_(True)
    loss = relaxed_hourglass_loss(pred, TARGET)
    assert loss.item() == pytest.approx((0.6 * 0 + 0.6 * 0.25 + 1.0 + 0.04) / 4)
    loss.backward()
    expected = 2 * torch.tensor([[[0.6 * 0, 0.6 * 0.5], [1.0 * -1.0, 1.0 * 0.2]]], dtype=torch.float64) / 4
    assert torch.isfinite(pred.grad).all()
    torch.testing.assert_close(pred.grad, expected)


def test_relaxed_hourglass_averages_over_the_region_count():
    region = torch.tensor([[[True, True], [False, True]]])
    loss = relaxed_hourglass_loss(PRED, TARGET, region)
    assert loss.item() == pytest.approx((0.6 * 0.25 + 0.04) / 3)
    float_region = torch.tensor([[[1.0, 1.0], [0.0, 1.0]]], dtype=torch.float64)
    assert relaxed_hourglass_loss(PRED, TARGET, float_region).item() == pytest.approx(loss.item())
    assert relaxed_hourglass_loss(PRED, TARGET, torch.zeros_like(region)).item() == 0.0  # empty region


def test_relaxed_weight_is_a_parameter_and_1_gives_l2():
    assert relaxed_hourglass_loss(PRED, TARGET, relaxed_weight=1.0).item() == pytest.approx(
        heatmap_l2_loss(PRED, TARGET).item())


def test_heatmap_l2_on_a_tiny_example():
    pred = PRED.clone().requires_grad_(True)
    loss = heatmap_l2_loss(pred, TARGET, torch.tensor([[[False, True], [True, True]]]))
    assert loss.item() == pytest.approx((0.25 + 1.0 + 0.04) / 3)
    loss.backward()
    torch.testing.assert_close(pred.grad, 2 * torch.tensor([[[0.0, 0.5], [-1.0, 0.2]]], dtype=torch.float64) / 3)


def test_batch_pools_every_region_pixel():
    pred = torch.stack([PRED[0], torch.zeros(2, 2, dtype=torch.float64)])
    target = torch.stack([TARGET[0], torch.ones(2, 2, dtype=torch.float64)])
    region = torch.tensor([[[True, True], [True, True]], [[True, False], [False, False]]])
    # sample 0: weighted sum 1.19 over 4 pixels; sample 1: one pixel, error 1
    assert relaxed_hourglass_loss(pred, target, region).item() == pytest.approx((1.19 + 1.0) / 5)


def test_hourglass_on_a_built_target_relaxes_only_the_base_pixels():
    scene = straight_scene(ego_speed=10.0, agents=[(30.0, 3.5, 0.0, 5.0)])
    bev = BevConfig()
    tg = build_target(scene, 0, bev.frame(scene.ego.pose(0)), np.ones(bev.shape, bool), TARGET_CONFIGS["M2d"])
    target = torch.from_numpy(tg.heatmap)[None]
    pred = torch.zeros_like(target)
    region = torch.from_numpy(tg.patch_mask)[None]
    expected = (tg.loss_weight * tg.heatmap**2 * tg.patch_mask).sum() / tg.patch_mask.sum()
    assert relaxed_hourglass_loss(pred, target, region).item() == pytest.approx(float(expected), rel=1e-5)


def test_waypoint_l2_on_a_tiny_example_wraps_yaw():
    pred = torch.tensor([[[1.0, 2.0, 3.1], [0.0, 0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    target = torch.tensor([[[0.0, 0.0, -3.1], [3.0, 4.0, 0.5]]], dtype=torch.float64)
    dyaw = 6.2 - 2 * math.pi  # 3.1 - (-3.1), wrapped
    expected = ((1 + 4 + 2.0 * dyaw**2) + (9 + 16 + 2.0 * 0.25)) / 2
    loss = waypoint_l2_loss(pred, target, yaw_weight=2.0)
    assert loss.item() == pytest.approx(expected)
    loss.backward()
    assert torch.isfinite(pred.grad).all()
    torch.testing.assert_close(pred.grad[0, 0], torch.tensor([1.0, 2.0, 2.0 * dyaw], dtype=torch.float64))
    masked = waypoint_l2_loss(pred, target, yaw_weight=2.0, valid=torch.tensor([[False, True]]))
    assert masked.item() == pytest.approx(9 + 16 + 2.0 * 0.25)


def test_max_margin_on_a_tiny_example():
    costs = torch.tensor([[1.0, 2.0, 0.5], [0.0, 3.0, 4.0]], dtype=torch.float64, requires_grad=True)
    margins = torch.tensor([[0.0, 0.5, 1.0], [0.0, 1.0, 1.0]], dtype=torch.float64)
    expert = torch.tensor([0, 0])
    # sample 0: max(1 - 1 + 0, 1 - 2 + 0.5, 1 - 0.5 + 1) = 1.5; sample 1: max(0, -2, -3) = 0
    loss = max_margin_loss(costs, margins, expert_index=expert)
    assert loss.item() == pytest.approx(0.75)
    loss.backward()
    assert torch.isfinite(costs.grad).all()
    torch.testing.assert_close(costs.grad, torch.tensor([[0.5, 0.0, -0.5], [0.0, 0.0, 0.0]], dtype=torch.float64))
    by_cost = max_margin_loss(costs.detach(), margins, expert_cost=torch.tensor([1.0, 0.0], dtype=torch.float64))
    assert by_cost.item() == pytest.approx(0.75)


def test_bad_shapes_raise_clear_errors():
    with pytest.raises(LossShapeError, match="shapes must match"):
        relaxed_hourglass_loss(torch.zeros(1, 4, 4), torch.zeros(1, 4, 5))
    with pytest.raises(LossShapeError, match=r"\(B, T, 3\)"):
        waypoint_l2_loss(torch.zeros(1, 20, 2), torch.zeros(1, 20, 2))
    with pytest.raises(LossShapeError, match="exactly one of expert_index"):
        max_margin_loss(torch.zeros(2, 3), torch.zeros(2, 3))
    with pytest.raises(LossShapeError, match=r"expert_index must lie in \[0, 3\)"):
        max_margin_loss(torch.zeros(2, 3), torch.zeros(2, 3), expert_index=torch.tensor([0, 3]))
    with pytest.raises(LossShapeError, match="expert_cost must be shaped"):
        max_margin_loss(torch.zeros(2, 3), torch.zeros(2, 3), expert_cost=torch.zeros(3))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), batch=st.integers(1, 3), k=st.integers(1, 6))
def test_invariants(seed, batch, k):
    g = torch.Generator().manual_seed(seed)
    pred = torch.rand(batch, 5, 6, generator=g, requires_grad=True)
    target = torch.where(torch.rand(batch, 5, 6, generator=g) < 0.5, torch.full((batch, 5, 6), 0.5),
                         torch.rand(batch, 5, 6, generator=g))
    region = torch.rand(batch, 5, 6, generator=g) < 0.7
    hourglass, l2 = relaxed_hourglass_loss(pred, target, region), heatmap_l2_loss(pred, target, region)
    assert 0.0 <= hourglass.item() <= l2.item() + 1e-7  # relaxing only lowers weights
    hourglass.backward()
    assert torch.isfinite(pred.grad).all() and (pred.grad[~region] == 0).all()
    assert relaxed_hourglass_loss(target, target, region).item() == 0.0

    costs = torch.randn(batch, k, generator=g, requires_grad=True)
    margins = torch.rand(batch, k, generator=g)
    expert = torch.randint(0, k, (batch,), generator=g)
    margins[torch.arange(batch), expert] = 0.0
    loss = max_margin_loss(costs, margins, expert_index=expert)
    assert loss.item() >= 0.0
    loss.backward()
    assert torch.isfinite(costs.grad).all()
    shifted = max_margin_loss(costs.detach() + 3.0, margins, expert_index=expert)
    assert shifted.item() == pytest.approx(loss.item(), abs=1e-5)  # only cost differences matter
