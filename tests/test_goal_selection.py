"""The heatmap models' goal selection: the argmax (default) and its blur, reachability and
hysteresis options."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from planner_core.bev.raster import RasterConfig, channel_names
from planner_core.models.goal_selection import (
    ARGMAX,
    GoalSelection,
    GoalSelectionError,
    gaussian_blur,
    keep_previous,
    reach_band_m,
    subpixel_peak,
)
from planner_core.models.heatmap import PixelGrid
from planner_core.models.learned import LearnedPlanner, PlannerInputError
from planner_core.models.zoo import build_network, default_model_config

CHANNELS = channel_names(RasterConfig())


def _net(model_id: str = "M2d"):
    torch.manual_seed(0)
    return build_network(default_model_config(model_id, len(CHANNELS), width=8)).eval()


def test_the_default_is_the_papers_argmax():
    assert ARGMAX.is_argmax and ARGMAX.describe() == "argmax"
    assert GoalSelection(blur_sigma_px=2.0, hysteresis=0.1).describe() == "argmax after blur 2 px, hysteresis 0.1"


def test_blur_keeps_a_flat_map_and_prefers_a_broad_hill_to_a_lone_spike():
    flat = torch.full((1, 32, 32), 0.4)
    assert torch.allclose(gaussian_blur(flat, 2.0), flat)
    assert torch.equal(gaussian_blur(flat, 0.0), flat)
    heat = torch.zeros(1, 32, 32)
    heat[0, 5, 5] = 0.9  # a lone spike
    rows, cols = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    heat[0] += 0.7 * torch.exp(-((rows - 20) ** 2 + (cols - 22) ** 2) / (2 * 3.0**2))  # a broad hill
    assert divmod(int(heat.flatten().argmax()), 32) == (5, 5)
    assert divmod(int(gaussian_blur(heat, 2.0).flatten().argmax()), 32) == (20, 22)


@pytest.mark.parametrize("speed, near, far", [
    (15.0, 30.0 - 12.0 - 3.0, 30.0 + 4.0 + 3.0),  # brakes 6 m/s2 for 2 s, or accelerates 2 m/s2; 3 m margin
    (10.0, 100.0 / 12.0 - 3.0, 20.0 + 4.0 + 3.0),  # stops within 2 s: v^2 / 2b
    (3.0, 0.0, 6.0 + 4.0 + 3.0),  # stops within 0.5 s: 0.75 m, less the margin
    (0.0, 0.0, 7.0),
])
def test_the_reach_band_by_hand(speed, near, far):
    assert reach_band_m(speed, 3.0) == pytest.approx((near, far))


def test_reachable_goals_lie_in_the_band_and_an_empty_band_is_ignored():
    net = _net()
    heat = torch.rand(2, 128, 128)
    dist = net.pixel_distance_m
    scores = net.selection_scores(heat, torch.tensor([10.0, 0.0]), GoalSelection(reachable=True))
    plain = net.selection_scores(heat, None, ARGMAX)
    inside = torch.isfinite(scores)
    assert inside.any(dim=(1, 2)).all()
    assert (dist[inside[0]] >= 100.0 / 12.0 - 3.0 - 1e-5).all() and (dist[inside[0]] <= 27.0 + 1e-5).all()
    assert (dist[inside[1]] <= 7.0 + 1e-5).all()
    assert torch.equal(scores[inside], plain[inside])
    # a band far beyond the search box leaves nothing there: the plain scores stand
    far = net.selection_scores(heat, torch.tensor([60.0, 60.0]), GoalSelection(reachable=True))
    assert torch.equal(far, plain)
    with pytest.raises(Exception, match="needs the ego's speed"):
        net.selection_scores(heat, None, GoalSelection(reachable=True))


def test_hysteresis_keeps_last_goal_while_it_is_nearly_as_good():
    scores = torch.zeros(3, 8, 8)
    scores[:, 2, 2] = 1.0  # the best
    scores[0, 5, 5] = 0.95  # last goal, 5% short: kept at 0.1
    scores[1, 5, 5] = 0.8  # 20% short: not kept
    best = torch.tensor([[2, 2]] * 3)
    previous = torch.tensor([[5.0, 5.0], [5.0, 5.0], [np.nan, np.nan]])
    out = keep_previous(scores, best, previous, 0.1)
    assert out.tolist() == [[5, 5], [2, 2], [2, 2]]
    assert torch.equal(keep_previous(scores, best, previous, 0.0), best)


def test_subpixel_peak_is_the_vertex_of_the_parabola_through_the_argmax_and_its_neighbours():
    heatmap = torch.zeros(3, 7, 7)
    rows, cols = torch.meshgrid(torch.arange(7.0), torch.arange(7.0), indexing="ij")
    heatmap[0] = 1.0 - 0.1 * ((rows - 3.3) ** 2 + (cols - 2.8) ** 2)  # a paraboloid peaked at (3.3, 2.8)
    heatmap[1, 3, 3] = 1.0  # a lone spike: the neighbours are equal, the peak stays on the pixel
    heatmap[2, 0, 4], heatmap[2, 0, 5] = 1.0, 0.9  # on the top edge: the row is kept, the column refined
    goals = torch.tensor([[3, 3], [3, 3], [0, 4]])
    out = subpixel_peak(heatmap, goals)
    assert out[0].tolist() == pytest.approx([3.3, 2.8], abs=1e-5)
    assert out[1].tolist() == [3.0, 3.0]
    assert out[2, 0] == 0.0 and 4.0 < out[2, 1] <= 4.5
    kept = torch.zeros(1, 5, 5)  # a goal hysteresis kept beside a higher pixel: moved half a pixel at most
    kept[0, 2, 2], kept[0, 2, 3] = 0.5, 0.9
    assert subpixel_peak(kept, torch.tensor([[2, 2]]))[0].tolist() == [2.0, 2.5]


def test_a_planner_with_subpixel_goals_plans_to_the_refined_goal():
    from planner_core.bev.raster import Rasterizer
    from planner_core.models.base import Observation
    from planner_core.sources import load_scene
    from planner_core.world.scene import EgoState

    scene = load_scene("follow-1003")
    ego = EgoState.from_log(scene.ego, 20, 10)
    raster = Rasterizer(scene).rasterize(20, ego)
    plain = LearnedPlanner(_net(), "M2d", CHANNELS).plan(Observation(scene, 20, ego, raster))
    selection = GoalSelection(subpixel=True)
    assert not selection.is_argmax and selection.describe() == "argmax, refined to a sub-pixel peak"
    refined = LearnedPlanner(_net(), "M2d", CHANNELS, goal_selection=selection).plan(
        Observation(scene, 20, ego, raster))
    assert np.abs(refined.goal_px - plain.goal_px).max() <= 0.5
    grid = PixelGrid.of(RasterConfig().bev)  # the second stage planned to the refined goal, in metres
    assert refined.goal_m == pytest.approx(grid.to_metres(torch.tensor(refined.goal_px)).numpy(), abs=1e-5)


def test_a_planner_with_hysteresis_carries_its_goal_in_the_world_and_forgets_it_on_reset():
    from planner_core.bev.raster import Rasterizer
    from planner_core.models.base import Observation
    from planner_core.sources import load_scene
    from planner_core.world.scene import EgoState

    scene = load_scene("follow-1003")
    planner = LearnedPlanner(_net(), "M2d", CHANNELS, goal_selection=GoalSelection(hysteresis=0.5))
    rasterizer = Rasterizer(scene)
    planner.reset(scene)
    goals = []
    for t in (20, 21):
        ego = EgoState.from_log(scene.ego, t, 10)
        plan = planner.plan(Observation(scene, t, ego, rasterizer.rasterize(t, ego)))
        goals.append(rasterizer.rasterize(t, ego).frame.pixel_to_world(plan.goal_px))
    assert planner._previous_goal_world is not None
    planner.reset(scene)
    assert planner._previous_goal_world is None
    assert np.hypot(*(goals[1] - goals[0])) < 1.0  # held within a pixel's rounding in the world


def test_options_are_refused_where_there_is_no_heatmap_and_bad_values_are_named():
    with pytest.raises(PlannerInputError, match="heatmap models M2a-M2d and M3 only"):
        LearnedPlanner(_net("M0"), "M0", CHANNELS, goal_selection=GoalSelection(blur_sigma_px=2.0))
    for kwargs, word in (({"blur_sigma_px": -1.0}, "blur"), ({"hysteresis": 1.0}, "hysteresis"),
                         ({"reach_margin_m": float("nan")}, "margin")):
        with pytest.raises(GoalSelectionError, match=word):
            GoalSelection(**kwargs)


def test_the_command_line_names_a_bad_goal_option_in_one_line():
    out = subprocess.run([sys.executable, "-m", "planner_core.evaluation", "--models", "M2d", "--scenes", "follow-0000",
                          "--goal-hysteresis", "1.5", "--out", "/nonexistent/never-written"],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == ["heatviz eval: error: goal hysteresis must be in [0, 1), got 1.5"]


def _saved_heatmap_checkpoint(tmp_path, model_id: str, goal_selection: GoalSelection):
    import dataclasses

    from planner_core.training.checkpoint import save_checkpoint
    from tests.test_checkpoint import make_info

    net = _net(model_id)
    info = dataclasses.replace(make_info(model_id, net), goal_selection=goal_selection)
    return save_checkpoint(tmp_path / f"{model_id}.safetensors", net, info)


def test_a_checkpoint_names_its_own_goal_rule_and_a_caller_may_name_another(tmp_path):
    import json

    from planner_core.training.checkpoint import read_info, sidecar_path

    blurred = GoalSelection(blur_sigma_px=1.0)
    path = _saved_heatmap_checkpoint(tmp_path, "M2d", blurred)
    assert read_info(path).goal_selection == blurred  # the sidecar round trip
    assert LearnedPlanner.from_checkpoint(path).goal_selection == blurred  # no rule given: the checkpoint's
    assert LearnedPlanner.from_checkpoint(path, goal_selection=ARGMAX).goal_selection == ARGMAX  # the caller's wins
    sidecar = json.loads(sidecar_path(path).read_text())
    del sidecar["goal_selection"]  # a sidecar from before the field existed
    sidecar_path(path).write_text(json.dumps(sidecar))
    assert read_info(path).goal_selection == ARGMAX and LearnedPlanner.from_checkpoint(path).goal_selection == ARGMAX


def test_a_checkpoint_without_a_heatmap_cannot_name_a_goal_rule():
    import dataclasses

    from planner_core.training.checkpoint import CheckpointError
    from tests.test_checkpoint import make_info

    info = make_info("M0", _net("M0"))
    with pytest.raises(CheckpointError, match="model M0 has no heatmap, so its goal selection must be the argmax"):
        dataclasses.replace(info, goal_selection=GoalSelection(blur_sigma_px=1.0))


def test_no_goal_flag_means_each_checkpoints_own_rule_and_blur_0_forces_the_argmax():
    import argparse

    from planner_core.runtime.command_line import add_driving_flags, goal_selection_of

    parser = argparse.ArgumentParser()
    add_driving_flags(parser)
    assert goal_selection_of(parser.parse_args([])) is None
    assert goal_selection_of(parser.parse_args(["--goal-blur", "0"])) == ARGMAX
    assert goal_selection_of(parser.parse_args(["--goal-subpixel"])) == GoalSelection(subpixel=True)
    assert goal_selection_of(parser.parse_args(["--goal-blur", "1", "--goal-hysteresis", "0.2"])) == \
        GoalSelection(blur_sigma_px=1.0, hysteresis=0.2)


def test_cached_results_are_keyed_by_the_rule_each_model_drove_with():
    import dataclasses

    from planner_core import simulation as sim
    from planner_core.evaluation import job_settings
    from planner_core.evaluation.jobs import Job

    job = Job("follow-0000", ("paper-50",), ("M2d", "M3"), False, 0, sim.AgentsMode.LOG, None)
    own = {"M2d": ARGMAX, "M3": GoalSelection(blur_sigma_px=1.0)}
    assert job_settings(job, "M2d", {}, own)["goal_selection"] == dataclasses.asdict(ARGMAX)
    assert job_settings(job, "M3", {}, own)["goal_selection"]["blur_sigma_px"] == 1.0
    assert job_settings(job, "M3", {})["goal_selection"] == dataclasses.asdict(ARGMAX)  # no sidecar rule known
    given = dataclasses.replace(job, goal_selection=ARGMAX)  # --goal-blur 0: every model on the argmax
    assert job_settings(given, "M3", {}, own)["goal_selection"] == dataclasses.asdict(ARGMAX)


def test_the_report_and_its_replay_commands_name_the_rule_the_run_used():
    from planner_core.evaluation.jobs import EvalConfig
    from planner_core.evaluation.report import goal_rules, replay_flags

    own = {"M2d": ARGMAX, "M3": GoalSelection(blur_sigma_px=1.0)}
    assert goal_rules(None, ("M2d", "M3"), own) == "each checkpoint's own (M2d argmax, M3 argmax after blur 1 px)"
    assert goal_rules(ARGMAX, ("M3",), own) == "argmax"
    config = EvalConfig(models=("M3",), out_dir="/tmp/never-written")
    assert config.goal_selection is None and replay_flags(config, "M3") == []  # replay, too, uses M3's own rule
    forced = EvalConfig(models=("M3",), out_dir="/tmp/never-written", goal_selection=ARGMAX)
    assert replay_flags(forced, "M3") == ["--goal-blur", "0"]


def test_training_writes_each_models_own_goal_rule():
    from planner_core.training.train import TrainConfig, TrainConfigError, build_parser, config_from_args, train

    assert TrainConfig().goal_selection_of("M3") == GoalSelection(blur_sigma_px=1.0, subpixel=True)
    assert TrainConfig().goal_selection_of("M2d") == ARGMAX  # the paper's models keep the paper's argmax
    given = config_from_args(build_parser().parse_args(["M3", "--goal-blur", "0"]))
    assert given.goal_selection_of("M3") == ARGMAX
    with pytest.raises(TrainConfigError, match="--goal-blur is for the heatmap models"):
        train("M1", TrainConfig(goal_selection=GoalSelection(blur_sigma_px=1.0)))
