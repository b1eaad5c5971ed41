"""The speed limit input: the scene's limit, its raster channel, its dropout in the logged and
the relabelled samples, the command line, and a checkpoint trained on it driving with and
without a limit."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from planner_core.bev.raster import SPEED_LIMIT_CHANNEL, RasterConfig, Rasterizer, channel_names, speed_limit_code
from planner_core.bev.targets import TARGET_CONFIGS
from planner_core.sources import load_scene
from planner_core.sources.synthetic.families import Family
from planner_core.training.relabel import relabel_scene
from planner_core.training.samples import AugmentConfig, SampleSpec, SceneRef, _spec_json, cache_key, render_scene, \
    scene_refs
from planner_core.world.scene import EgoState, SceneError
from tests.handmade import StopPlanner

WITH_LIMIT = RasterConfig(speed_limit=True)


def _raster(scene, config: RasterConfig, t: int = 20):
    return Rasterizer(scene, config).rasterize(t, EgoState.from_log(scene.ego, t, config.history_steps))


def test_procedural_scenes_carry_the_limit_their_traffic_was_drawn_with():
    for family in Family:
        scene = load_scene(f"{family.value}-1000")
        assert 8.0 <= scene.speed_limit_mps <= 15.0
        assert scene.ego.speed.max() <= scene.speed_limit_mps * 1.06  # the expert drives at most about the limit
    assert load_scene("follow-1000").speed_limit_mps != load_scene("follow-1001").speed_limit_mps


def test_a_scene_refuses_a_limit_that_is_not_a_positive_speed():
    scene = load_scene("follow-1000")
    for bad in (0.0, -3.0, float("nan"), float("inf")):
        with pytest.raises(SceneError, match="speed_limit_mps must be positive and finite or None"):
            scene.replace(speed_limit_mps=bad)
    assert scene.replace(speed_limit_mps=None).speed_limit_mps is None


def test_the_channel_is_the_drivable_area_at_the_scenes_limit():
    scene = load_scene("follow-1000")
    with_limit, default = _raster(scene, WITH_LIMIT), _raster(scene, RasterConfig())
    assert channel_names(WITH_LIMIT) == channel_names(RasterConfig()) + (SPEED_LIMIT_CHANNEL,)
    assert SPEED_LIMIT_CHANNEL not in default.channel_names
    np.testing.assert_array_equal(with_limit.data[:-1], default.data)  # every other channel as before
    drivable, limit = with_limit.channel("drivable_area"), with_limit.channel(SPEED_LIMIT_CHANNEL)
    code = round(255 * scene.speed_limit_mps / 20.0)
    assert limit.max() == code and (limit[drivable == 255] == code).all()
    assert (limit[drivable == 0] == 0).all()
    np.testing.assert_array_equal(limit, (drivable.astype(int) * code // 255).astype(np.uint8))
    faster = _raster(scene.replace(speed_limit_mps=scene.speed_limit_mps + 4.0), WITH_LIMIT)
    assert faster.channel(SPEED_LIMIT_CHANNEL).max() == round(255 * (scene.speed_limit_mps + 4.0) / 20.0)


def test_a_map_without_limits_draws_the_channel_empty():
    scene = load_scene("follow-1000").replace(speed_limit_mps=None)
    raster = _raster(scene, WITH_LIMIT)
    assert raster.channel("drivable_area").max() == 255 and raster.channel(SPEED_LIMIT_CHANNEL).max() == 0
    assert (speed_limit_code(None), speed_limit_code(10.0), speed_limit_code(50.0), speed_limit_code(0.01)) == \
        (0, 128, 255, 1)


def test_dropout_blanks_only_the_speed_limit_channel_of_the_logged_samples():
    ref = SceneRef(Family.FOLLOW, 1000)
    spec = SampleSpec(target=TARGET_CONFIGS["M3"], step_stride=10, seed=3, raster=WITH_LIMIT)
    kept = render_scene(ref, spec)
    dropped = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(speed_limit_dropout_prob=1.0)))
    assert kept["raster"][:, -1].any(axis=(1, 2)).all()
    assert not dropped["raster"][:, -1].any()
    np.testing.assert_array_equal(dropped["raster"][:, :-1], kept["raster"][:, :-1])
    for name in ("heatmap", "waypoints", "goal_px", "speed", "perturbed"):
        np.testing.assert_array_equal(dropped[name], kept[name])
    half = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(speed_limit_dropout_prob=0.5)))
    blank = ~half["raster"][:, -1].any(axis=(1, 2))
    assert 0 < blank.sum() < len(blank)
    with pytest.raises(Exception, match=r"speed_limit_dropout_prob must lie in \[0, 1\], got 2"):
        AugmentConfig(speed_limit_dropout_prob=2)


def test_caches_without_the_channel_keep_their_keys():
    refs = scene_refs(1000, 2)
    plain = json.loads(_spec_json(SampleSpec(), refs))["spec"]
    assert "speed_limit" not in plain["raster"] and "speed_limit_dropout_prob" not in plain["augment"]
    assert json.loads(_spec_json(SampleSpec(raster=WITH_LIMIT), refs))["spec"]["raster"]["speed_limit"] is True
    assert cache_key(SampleSpec(raster=WITH_LIMIT), refs) != cache_key(SampleSpec(), refs)


def test_relabelled_states_drop_the_channel_as_the_logged_samples_do():
    ref = scene_refs(1000, 1)[0]
    spec = SampleSpec(target=TARGET_CONFIGS["M3"], raster=WITH_LIMIT)
    kept = relabel_scene(StopPlanner(), ref, spec, 20, None)[0]
    dropped = relabel_scene(StopPlanner(), ref, dataclasses.replace(
        spec, augment=AugmentConfig(speed_limit_dropout_prob=1.0)), 20, None)[0]
    assert len(kept["t"]) >= 3 and (kept["raster"][:, -1].max(axis=(1, 2)) > 0).all()
    assert not dropped["raster"][:, -1].any()
    np.testing.assert_array_equal(dropped["raster"][:, :-1], kept["raster"][:, :-1])
    np.testing.assert_array_equal(dropped["waypoints"], kept["waypoints"])


def test_the_command_line_draws_the_channel_and_its_dropout(capsys, tmp_path):
    from planner_core.training.train import build_parser, config_from_args, main

    config = config_from_args(build_parser().parse_args(["M3", "--speed-limit", "--speed-limit-dropout", "0.25"]))
    assert config.raster.speed_limit and not config.raster.junction_lights
    assert config.augment.speed_limit_dropout_prob == 0.25 and config.augment.turn_balance
    assert not config_from_args(build_parser().parse_args(["M3"])).raster.speed_limit
    out = tmp_path / "M3.safetensors"
    assert main(["M3", "--speed-limit-dropout", "0.25", "--out", str(out), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == \
        "heatviz train: error: --speed-limit-dropout blanks the speed limit channel: give --speed-limit too"
    assert not out.exists()


def test_a_checkpoint_trained_with_the_channel_drives_with_and_without_a_limit(tmp_path: Path):
    from planner_core.models.learned import LearnedPlanner, Rasterizers
    from planner_core.models.registry import check_displayable
    from planner_core.simulation import loop
    from planner_core.simulation.config import SimConfig
    from planner_core.training.checkpoint import CheckpointError, read_info
    from planner_core.training.dagger import NO_DAGGER
    from planner_core.training.train import train
    from tests.test_train import tiny_config

    path = train("M3", tiny_config(tmp_path, out=str(tmp_path / "M3.safetensors"), raster=WITH_LIMIT, dagger=NO_DAGGER))
    info = read_info(path)
    assert info.raster_config.speed_limit and info.raster_channels[-1] == SPEED_LIMIT_CHANNEL
    check_displayable(info, path)  # the channels replays show, and the limit for the model alone
    with pytest.raises(CheckpointError, match="other channels than the 30 channels heatviz renders"):
        check_displayable(SimpleNamespace(raster_channels=info.raster_channels[:-2] + (SPEED_LIMIT_CHANNEL,),
                                          raster_config=info.raster_config, model_id="M3"), path)
    planner = LearnedPlanner.from_checkpoint(path)
    scene = load_scene("nudge-9990")
    for case in (scene, scene.replace(speed_limit_mps=None)):
        rasterizer = Rasterizers(case).for_planner(planner)
        assert rasterizer.channel_names[-1] == SPEED_LIMIT_CHANNEL
        records = list(loop.run(case, planner, rasterizer, SimConfig(num_steps=3, with_metrics=False)))
        assert len(records) == 3 and all(np.isfinite(r.plan.waypoints).all() for r in records)
        assert (records[0].raster.channel(SPEED_LIMIT_CHANNEL).max() > 0) == (case.speed_limit_mps is not None)
