"""Training: augmentation, samples and their cache, the sampler, the loop, DDP and the CLI."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from planner_core.bev.raster import channel_names
from planner_core.bev.targets import TARGET_CONFIGS
from planner_core.sources.synthetic.families import Family
from planner_core.training import samples as samples_module
from planner_core.training.checkpoint import load_checkpoint, read_info
from planner_core.simulation.perturb import HistoryRule
from planner_core.training.samples import (
    METHOD_AUGMENTATION,
    AugmentConfig,
    SampleError,
    SampleSpec,
    SceneRef,
    TurnClass,
    build_samples,
    perturb_pose,
    render_scene,
    scene_refs,
)
from planner_core.training.sampling import EQUALISED_SAMPLING, HARD_CASE_SAMPLING, draw_weights
from planner_core.training.train import (
    LR_FLOOR,
    TrainConfig,
    TrainConfigError,
    augmentation_from_args,
    build_parser,
    epoch_indices,
    learning_rate,
    main,
    train,
)
from planner_core.world.geometry import wrap_angle

ROOT = Path(__file__).resolve().parents[1]


def straight_track(speed: float, yaw: float = 0.3):
    t = np.arange(-10, 21) * 0.1
    d = np.array([np.cos(yaw), np.sin(yaw)])
    poses = np.concatenate([speed * t[:, None] * d, np.full((len(t), 1), yaw)], -1)
    return poses[10], poses[11:], poses[:10][::-1]  # current, future (20), history (10, newest first)


def test_perturbation_keeps_the_end_point_and_moves_the_start():
    current, future, history = straight_track(10.0)
    moved = perturb_pose(current, future, history, lateral_m=1.0, heading_rad=0.2)
    assert moved is not None
    start, new_future, new_history = moved
    left = np.array([-np.sin(0.3), np.cos(0.3)])
    np.testing.assert_allclose(start[:2], current[:2] + left)
    assert start[2] == pytest.approx(0.5)
    np.testing.assert_allclose(new_future[-1], future[-1])
    steps = np.hypot(*np.diff(np.concatenate([start[None, :2], new_future[:, :2]]), axis=0).T)
    assert steps.min() > 0.5 and steps.max() < 1.6  # about the logged 1 m per step, no jumps
    assert abs(wrap_angle(new_future[0, 2] - 0.5)) < 0.15  # leaves along the perturbed heading
    np.testing.assert_allclose(new_history[-1], history[-1])  # the past blends back into the log
    assert perturb_pose(*straight_track(0.5), lateral_m=1.0, heading_rad=0.2) is None  # nearly standing


def test_a_rigid_perturbation_moves_the_whole_past_with_the_ego():
    current, future, history = straight_track(10.0)
    start, new_future, new_history = perturb_pose(current, future, history, lateral_m=1.0, heading_rad=0.2,
                                                  history_rule=HistoryRule.RIGID)
    left = np.array([-np.sin(0.3), np.cos(0.3)])
    np.testing.assert_allclose(start[:2], current[:2] + left)
    np.testing.assert_allclose(new_history[:, :2], history[:, :2] + left)  # every past pose moved alike
    np.testing.assert_allclose(new_history[:, 2], history[:, 2] + 0.2)
    np.testing.assert_allclose(new_future[-1], future[-1])  # the label still returns to the log
    faded = perturb_pose(current, future, history, lateral_m=1.0, heading_rad=0.2)[2]
    assert np.hypot(*(new_history[-1, :2] - history[-1, :2])) > 0.9 > np.hypot(*(faded[-1, :2] - history[-1, :2]))


def test_the_perturbation_history_rule_is_checked_and_given_by_a_flag():
    with pytest.raises(SampleError, match="perturb_history must be one of \\['rigid', 'fade'\\], got 'rigid'"):
        AugmentConfig(perturb_history="rigid")
    args = build_parser().parse_args(["M2d", "--perturb-history", "rigid"])
    augment = augmentation_from_args(args)
    assert augment.perturb_history is HistoryRule.RIGID
    assert augment.perturb_prob == METHOD_AUGMENTATION.perturb_prob  # the rest is the model's recipe
    assert augmentation_from_args(build_parser().parse_args(["M2d"])) is None


def test_rendered_samples_take_the_history_rule_of_their_augmentation():
    ref = SceneRef(Family.FOLLOW, 1000)
    spec = SampleSpec(augment=AugmentConfig(perturb_prob=1.0), step_stride=40, seed=3)
    faded = render_scene(ref, spec)
    rigid = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(perturb_prob=1.0,
                                                                             perturb_history=HistoryRule.RIGID)))
    assert faded["perturbed"].all() and rigid["perturbed"].all()
    np.testing.assert_array_equal(rigid["waypoints"], faded["waypoints"])  # the same shift, the same label
    ego_past = [i for i, name in enumerate(channel_names(spec.raster)) if name.startswith("ego_t-")]
    others = [i for i in range(rigid["raster"].shape[1]) if i not in ego_past]
    assert (rigid["raster"][:, ego_past] != faded["raster"][:, ego_past]).any()  # only the ego's past differs
    np.testing.assert_array_equal(rigid["raster"][:, others], faded["raster"][:, others])


def test_samples_are_consistent_and_deterministic():
    ref = SceneRef(Family.INTERSECTION, 1004)
    spec = SampleSpec(target=TARGET_CONFIGS["M2d"], augment=METHOD_AUGMENTATION, step_stride=15, seed=3)
    a, b = render_scene(ref, spec), render_scene(ref, spec)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    n = len(a["t"])
    assert a["raster"].shape == (n, 30, 128, 128) and a["heatmap"].shape == (n, 128, 128)
    assert np.all(np.abs(a["rotation"]) <= np.pi / 6) and np.any(a["rotation"] != 0)
    # the last waypoint is the logged goal, in the raster frame (x along +col, y along -row)
    goal = a["goal_px"]
    np.testing.assert_allclose(a["waypoints"][:, -1, 0], (goal[:, 1] - 32) * 0.5, atol=1e-3)
    np.testing.assert_allclose(a["waypoints"][:, -1, 1], (64 - goal[:, 0]) * 0.5, atol=1e-3)
    peak = a["heatmap"].reshape(n, -1).argmax(1)
    off = np.abs(np.stack([peak // 128, peak % 128], -1) - goal).max(1)
    inside = (goal[:, 0] > 0) & (goal[:, 0] < 127) & (goal[:, 1] > 0) & (goal[:, 1] < 127)
    # the peak is at the goal, unless another agent's negative kernel reaches it and lowers its
    # side of the goal kernel: then the peak moves off it, by less than the kernel's core (1 m)
    rows, cols = np.clip(np.round(goal).astype(int), 0, 127).T
    at_goal = a["heatmap"][np.arange(n), rows, cols]
    lowered = at_goal < 1.0 - 1e-3
    assert np.all(off[inside & ~lowered] <= 1.0)
    assert np.all(off[inside & lowered] <= 2.0) and lowered.mean() < 0.25
    assert set(np.unique(a["turn"])) <= {TurnClass.STRAIGHT, TurnClass.LEFT, TurnClass.RIGHT}


def test_training_seeds_only():
    with pytest.raises(SampleError, match="1000-9999"):
        SceneRef(Family.FOLLOW, 7)
    with pytest.raises(TrainConfigError, match="leave the training seeds"):
        TrainConfig(first_seed=9990, train_scenes=20)


def test_cache_is_read_back_without_rendering(tmp_path, monkeypatch):
    refs = scene_refs(1000, 2)
    spec = SampleSpec(step_stride=40)
    first = build_samples(refs, spec, tmp_path)

    def fail(*args, **kwargs):
        raise AssertionError("rendered again")

    monkeypatch.setattr(samples_module, "render_scene", fail)
    again = build_samples(refs, spec, tmp_path)
    assert isinstance(again.raster, np.memmap) and again.heatmap is None
    np.testing.assert_array_equal(np.asarray(again.raster), np.asarray(first.raster))
    np.testing.assert_array_equal(again.waypoints, first.waypoints)
    assert not list(tmp_path.glob("**/*.pkl"))


def test_caches_that_differ_only_in_target_share_one_raster_file(tmp_path):
    refs = scene_refs(1000, 2)
    base = SampleSpec(step_stride=40, augment=METHOD_AUGMENTATION)  # rotation noise and perturbation drawn
    heatmap = build_samples(refs, dataclasses.replace(base, target=TARGET_CONFIGS["M2d"]), tmp_path)
    plain = build_samples(refs, base, tmp_path)  # e.g. M0: no heatmap, same rasters
    folders = sorted(p.parent for p in tmp_path.glob("*/manifest.json"))
    assert len(folders) == 2
    inodes = {(f / "raster.npy").stat().st_ino for f in folders}
    assert len(inodes) == 1  # one file on disk, linked from both caches
    np.testing.assert_array_equal(np.asarray(plain.raster), np.asarray(heatmap.raster))
    fresh = build_samples(refs, base)  # rendered in memory, no cache
    np.testing.assert_array_equal(np.asarray(plain.raster), fresh.raster)
    np.testing.assert_array_equal(plain.waypoints, fresh.waypoints)
    assert plain.heatmap is None and heatmap.heatmap is not None


def test_weighted_epochs_split_over_ranks():
    class Fake:
        turn = np.array([TurnClass.STRAIGHT] * 960 + [TurnClass.LEFT] * 20 + [TurnClass.RIGHT] * 20, np.int8)

        def __len__(self):
            return len(self.turn)

    fake = Fake()
    none = np.zeros(1000, bool)
    for sampling, expected in ((EQUALISED_SAMPLING, [1 / 3] * 3), (HARD_CASE_SAMPLING, np.array([960, 80, 80]) / 1120)):
        weights = draw_weights(fake.turn, none, none, none, sampling)
        drawn = np.concatenate([epoch_indices(fake, weights, seed=0, epoch=e, rank=0, world=1) for e in range(20)])
        share = np.bincount(fake.turn[drawn], minlength=3) / len(drawn)
        np.testing.assert_allclose(share, expected, atol=0.01)
    plain = epoch_indices(fake, None, seed=0, epoch=0, rank=0, world=1)
    assert sorted(plain) == list(range(1000))
    r0, r1 = (epoch_indices(fake, None, 0, 0, r, 2) for r in (0, 1))
    assert len(r0) == len(r1) == 500 and not set(r0) & set(r1)
    assert not np.array_equal(epoch_indices(fake, None, 0, 1, 0, 1), plain)  # a new draw each epoch
    w0, w1 = (epoch_indices(fake, weights, 0, 0, r, 2) for r in (0, 1))
    assert len(w0) == len(w1) == 500


def tiny_config(tmp_path: Path, **changes) -> TrainConfig:
    settings = dict(width=8, train_scenes=2, val_scenes=1, step_stride=40, epochs=1, batch_size=4, max_steps=2,
                    out=str(tmp_path / "M2d.safetensors"), cache_dir=str(tmp_path / "cache"), workers=1,
                    progress=False)
    settings.update(changes)
    return TrainConfig(**settings)


def test_train_writes_a_loadable_checkpoint(tmp_path, capsys):
    path = train("M2d", tiny_config(tmp_path))
    printed = capsys.readouterr().out
    network, info = load_checkpoint(path, "M2d")
    assert info.training.steps == 2 and info.training.world_size == 1
    assert info.training.train_seeds == (1000, 1001) and info.training.val_seeds == (1002,)
    assert info.training.augmentation == METHOD_AUGMENTATION
    mix = info.training.mix  # the mix of the draws: printed at the start, kept in the sidecar
    assert info.training.sampling == HARD_CASE_SAMPLING and mix.num_samples == info.training.num_train_samples
    assert [p.samples for p in mix.families] == [4, 4, 0, 0, 0]  # follow-1000 and lanechange-1001, 4 steps each
    assert printed.startswith("M2d training mix (8 samples;") and "family    follow" in printed
    assert info.validation.num_samples == info.training.num_val_samples > 0
    assert info.validation.last_to_goal_median_m is not None
    assert path.stat().st_size < 5e6


def test_torchrun_two_processes(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "planner_core.training.train", "M0", "--width", "8", "--train-scenes", "2", "--val-scenes", "1",
           "--step-stride", "40", "--batch-size", "2", "--max-steps", "3", "--workers", "1", "--no-progress",
           "--out", str(tmp_path / "M0.safetensors"), "--cache-dir", str(tmp_path / "cache")]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    info = read_info(tmp_path / "M0.safetensors")
    assert info.training.world_size == 2 and info.training.steps == 3
    assert done.stdout.count("wrote ") == 1  # rank 0 alone writes and reports


def test_cli_rejects_bad_settings(capsys):
    assert main(["M2d", "--train-scenes", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("heatviz train: error: train_scenes must be an integer >= 1") and err.count("\n") == 1
    with pytest.raises(SystemExit):
        main(["M9"])


def test_cosine_schedule_runs_from_the_peak_to_its_floor():
    lrs = [learning_rate(2e-4, "cosine", step, 101) for step in range(101)]
    assert lrs[0] == pytest.approx(2e-4) and lrs[-1] == pytest.approx(LR_FLOOR * 2e-4)
    assert lrs[50] == pytest.approx(2e-4 * (LR_FLOOR + (1 - LR_FLOOR) / 2))  # half way down at the middle
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    assert {learning_rate(2e-4, "constant", step, 101) for step in (0, 50, 100)} == {2e-4}


def test_the_schedule_reaches_the_optimiser_and_the_sidecar(tmp_path, monkeypatch):
    seen = []
    step = torch.optim.Adam.step

    def recording_step(self, *args, **kwargs):
        seen.append(self.param_groups[0]["lr"])
        return step(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.Adam, "step", recording_step)
    path = train("M2d", tiny_config(tmp_path, lr=3e-4, lr_schedule="cosine"))
    assert seen == pytest.approx([3e-4, LR_FLOOR * 3e-4])  # two steps: the peak, then the floor
    assert read_info(path).training.lr_schedule == "cosine" and read_info(path).training.lr == 3e-4
    with pytest.raises(TrainConfigError, match="lr_schedule must be one of constant, cosine, got 'step'"):
        tiny_config(tmp_path, lr_schedule="step")


def test_the_heatmap_head_is_a_flag_and_the_checkpoint_records_it(tmp_path):
    from planner_core.models.unet import OutputUpsampling
    from planner_core.training.train import config_from_args

    assert config_from_args(build_parser().parse_args(["M2d"])).output_upsampling is OutputUpsampling.PIXEL_SHUFFLE
    args = build_parser().parse_args(["M2d", "--output-upsampling", "bilinear"])
    assert config_from_args(args).output_upsampling is OutputUpsampling.BILINEAR
    path = train("M2d", tiny_config(tmp_path, output_upsampling=OutputUpsampling.BILINEAR))
    network, info = load_checkpoint(path, "M2d")
    assert info.architecture.output_upsampling is OutputUpsampling.BILINEAR
    assert not any(isinstance(m, torch.nn.PixelShuffle) for m in network.modules())
    with pytest.raises(TrainConfigError, match="output_upsampling must be one of \\['bilinear', 'pixel_shuffle'\\]"):
        tiny_config(tmp_path, output_upsampling="bilinear")
    with pytest.raises(TrainConfigError, match="--output-upsampling bilinear is for the heatmap models .*; M1 has no heatmap"):
        train("M1", tiny_config(tmp_path, output_upsampling=OutputUpsampling.BILINEAR))


def test_ego_length_negatives_is_a_target_flag_the_sidecar_records(tmp_path, capsys):
    from planner_core.training.train import config_from_args, main

    assert config_from_args(build_parser().parse_args(["M2d"])).target is None  # the paper's target
    given = config_from_args(build_parser().parse_args(["M2d", "--ego-length-negatives"])).target
    assert given == dataclasses.replace(TARGET_CONFIGS["M2d"], ego_length_negatives=True)
    assert config_from_args(build_parser().parse_args(["M2d", "--no-ego-length-negatives"])).target is None
    m3 = config_from_args(build_parser().parse_args(["M3", "--ego-length-negatives"])).target  # with the swept ones
    assert m3 == dataclasses.replace(TARGET_CONFIGS["M3"], ego_length_negatives=True) and m3.swept_negatives
    path = train("M2d", tiny_config(tmp_path, target=given))
    assert read_info(path).training.target.ego_length_negatives
    for argv, message in ((["M2b", "--ego-length-negatives"], "M2b's target: stop_at_red, swept_negatives and "
                                                              "ego_length_negatives need the road_and_agents"),
                          (["M0", "--ego-length-negatives"], "M0 has no heatmap target")):
        assert main(argv + ["--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("heatviz train: error: ") and message in err[0], err


def test_a_network_without_a_goal_peak_is_warned_about():
    import dataclasses

    from planner_core.training.checkpoint import OpenLoopFigures
    from planner_core.training.train import goal_warning

    learned = OpenLoopFigures(930, 0.96, 1.07, 0.47, 1.08, 0.02)
    assert goal_warning(learned) is None
    lost = dataclasses.replace(learned, goal_error_median_m=4.89)
    assert goal_warning(lost).startswith("the held-out goal error is 4.9 m (above 3 m)")
    assert "--seed" in goal_warning(lost) and "\n" not in goal_warning(lost)
