"""Ensembles of heatmap networks: the mean heatmap and plan, float16 checkpoints that load as
float32, members checked for one recipe, and `heatviz train --members` training and reusing them."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from planner_core.bev.raster import RasterConfig, channel_names
from planner_core.models.ensemble import HeatmapEnsemble, mean_plan
from planner_core.models.heatmap import HeatmapPlanner
from planner_core.models.resnet import ModelConfigError
from planner_core.models.zoo import build_network, default_model_config
from planner_core.training.checkpoint import CheckpointError, load_checkpoint, read_info, save_checkpoint
from planner_core.training.ensemble import combine, ensemble_info
from planner_core.training.ensemble import main as ensemble_main
from planner_core.training.train import TrainConfigError, main, train_members
from tests.test_checkpoint import make_info
from tests.test_train import tiny_config

CHANNELS = channel_names(RasterConfig())


def networks(count: int, width: int = 8) -> list[HeatmapPlanner]:
    out = []
    for seed in range(count):
        torch.manual_seed(seed)
        out.append(build_network(default_model_config("M2d", len(CHANNELS), width=width)).eval())
    return out


def saved_members(tmp_path, count=2, **training_changes):
    paths = []
    for i, net in enumerate(networks(count)):
        info = make_info("M2d", net)
        info = dataclasses.replace(info, training=dataclasses.replace(info.training, seed=i, **training_changes))
        paths.append(save_checkpoint(tmp_path / f"member{i}.safetensors", net, info))
    return paths


def test_the_ensemble_chooses_from_the_mean_heatmap_and_averages_the_plans():
    a, b = networks(2)
    ensemble = HeatmapEnsemble.of([a, b])
    x, speed = torch.rand(2, len(CHANNELS), 128, 128), torch.tensor([3.0, 9.0])
    heatmap, embedding = ensemble.encode(x)
    (ha, ea), (hb, eb) = a.encode(x), b.encode(x)
    assert torch.allclose(heatmap, (ha + hb) / 2) and embedding.shape == (2, 2, ea.shape[-1])
    out = ensemble.infer(x, speed=speed)
    scores = ensemble.search_scores(heatmap).flatten(1)
    assert torch.equal(out.goal_px[:, 0] * 128 + out.goal_px[:, 1], scores.argmax(1).to(out.goal_px))
    wa, wb = a.waypoints_for_goal(ea, out.goal_m, speed), b.waypoints_for_goal(eb, out.goal_m, speed)
    assert torch.allclose(out.waypoints[..., :2], (wa[..., :2] + wb[..., :2]) / 2, atol=1e-6)


def test_headings_are_averaged_on_the_circle():
    plans = torch.tensor([[[0.0, 2.0, 3.1]], [[2.0, 4.0, -3.1]]])  # (M=2, 1, 3)
    mean = mean_plan(plans)[0]
    assert mean[:2].tolist() == [1.0, 3.0]
    assert abs(abs(float(mean[2])) - math.pi) < 1e-6  # not 0, the arithmetic mean
    assert float(mean_plan(torch.tensor([[[0, 0, 0.2]], [[0, 0, 0.4]]]))[0, 2]) == pytest.approx(0.3)


def test_members_and_single_networks_are_kept_apart():
    config = networks(1)[0].config
    with pytest.raises(ModelConfigError, match="a HeatmapPlanner is one network; 2 members make a HeatmapEnsemble"):
        HeatmapPlanner(dataclasses.replace(config, members=2))
    with pytest.raises(ModelConfigError, match="an ensemble needs at least 2 members, got 1"):
        HeatmapEnsemble(config)
    assert isinstance(build_network(dataclasses.replace(config, members=3)), HeatmapEnsemble)
    with pytest.raises(ModelConfigError, match="share one architecture"):
        HeatmapEnsemble.of([networks(1)[0], networks(1, width=4)[0]])
    with pytest.raises(ModelConfigError, match="not trained as one"):
        HeatmapEnsemble.of(networks(2))(torch.rand(1, len(CHANNELS), 128, 128), torch.zeros(1, 2))


def test_an_ensemble_checkpoint_is_float16_on_disk_and_loads_as_float32(tmp_path):
    paths = saved_members(tmp_path)
    out = combine(paths, tmp_path / "M2d.safetensors")  # the members' records hold no validation scenes' samples
    network, info = load_checkpoint(out, "M2d")
    assert isinstance(network, HeatmapEnsemble) and info.architecture.members == 2
    assert info.weights_dtype == "float16" and next(network.parameters()).dtype == torch.float32
    member_bytes = [read_info(p).weights_bytes for p in paths]
    assert info.weights_bytes < 0.55 * sum(member_bytes)  # two networks in about the size of one
    assert [m.seed for m in info.training.members] == [0, 1]
    assert [m.weights_sha256 for m in info.training.members] == [read_info(p).weights_sha256 for p in paths]
    assert info.training.steps == sum(read_info(p).training.steps for p in paths)
    exact = HeatmapEnsemble.of([load_checkpoint(p)[0] for p in paths])
    x, speed = torch.rand(1, len(CHANNELS), 128, 128), torch.tensor([6.0])
    assert float((network.infer(x, speed=speed).heatmap - exact.infer(x, speed=speed).heatmap).abs().max()) < 1e-3


def test_members_must_be_one_recipe(tmp_path, capsys):
    first = saved_members(tmp_path / "a")[0]
    other_lr = saved_members(tmp_path / "b", lr=3e-4)[1]
    with pytest.raises(CheckpointError, match=r"one recipe but for their seeds and targets; training\.lr differs"):
        combine([first, other_lr], tmp_path / "M2d.safetensors")
    interrupted = saved_members(tmp_path / "c", interrupted=True)[1]
    with pytest.raises(CheckpointError, match="an interrupted training"):
        combine([first, interrupted], tmp_path / "M2d.safetensors")
    with pytest.raises(CheckpointError, match="at least 2 checkpoints, got 1"):
        ensemble_info([read_info(first)], None)
    from planner_core.models.goal_selection import GoalSelection

    blurred = dataclasses.replace(read_info(first), goal_selection=GoalSelection(blur_sigma_px=1.0))
    with pytest.raises(CheckpointError, match="must name one goal rule; argmax and argmax after blur 1 px differ"):
        ensemble_info([read_info(first), blurred], None)
    assert ensemble_info([blurred, blurred], None).goal_selection == GoalSelection(blur_sigma_px=1.0)  # kept
    assert ensemble_main([str(first), str(other_lr), "--out", str(tmp_path / "M2d.safetensors")]) == 2
    assert capsys.readouterr().err == ("ensemble: error: ensemble members must share one recipe but for their seeds "
                                       "and targets; training.lr differs\n")
    assert not (tmp_path / "M2d.safetensors").exists()  # nothing half-written


def test_train_members_trains_each_seed_once_and_reuses_it(tmp_path, capsys):
    config = tiny_config(tmp_path, seed=5)
    path = train_members("M2d", config, 2)
    printed = capsys.readouterr().out
    info = read_info(path)
    assert [m.seed for m in info.training.members] == [5, 6] and info.training.seed == 5
    assert info.validation is not None and info.validation.num_samples > 0
    member_files = sorted((tmp_path / "cache" / "members").glob("M2d-*-seed*.safetensors"))
    assert [p.name.rsplit("-", 1)[1] for p in member_files] == ["seed5.safetensors", "seed6.safetensors"]
    assert printed.count("training mix") == 2
    again = train_members("M2d", config, 2)  # both members are there: nothing is trained again
    assert "trained before" in capsys.readouterr().out and read_info(again).training.members == info.training.members


def test_members_flag_errors_are_one_line(tmp_path, capsys):
    assert main(["M0", "--members", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err == "heatviz train: error: --members: M0 has no heatmap; ensembles are of M2a-M2d and M3\n"
    assert main(["M2d", "--members", "0", "--no-progress"]) == 2
    assert capsys.readouterr().err == ("heatviz train: error: --members must be at least 2 (1 is the single network), "
                                       "got 0\n")
    with pytest.raises(TrainConfigError, match="--members must be at least 2"):
        train_members("M2d", tiny_config(tmp_path), 1)
