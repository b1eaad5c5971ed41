"""The ego speed channel (RasterConfig.ego_speed): the ego's current speed on every pixel, so that
a heatmap trained with its past dropped out (--history-dropout) still knows how fast it goes."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from planner_core.bev.raster import (EGO_PAST_PREFIX, EGO_SPEED_CHANNEL, SPEED_LIMIT_CHANNEL, RasterConfig,
                                     RasterError, Rasterizer, channel_names, ego_speed_code)
from planner_core.bev.targets import TARGET_CONFIGS
from planner_core.sources import load_scene
from planner_core.sources.synthetic.families import Family
from planner_core.training.samples import AugmentConfig, SampleSpec, SceneRef, _spec_json, cache_key, render_scene, \
    scene_refs
from planner_core.world.scene import EgoState

WITH_SPEED = RasterConfig(ego_speed=True)


def _ego(scene, t: int, speed: float | None = None) -> EgoState:
    ego = EgoState.from_log(scene.ego, t, WITH_SPEED.history_steps)
    return ego if speed is None else dataclasses.replace(ego, speed=speed)


def test_the_channel_holds_the_egos_speed_on_every_pixel_and_nothing_else_moves():
    scene = load_scene("follow-1000")
    ego = _ego(scene, 20)
    with_speed = Rasterizer(scene, WITH_SPEED).rasterize(20, ego)
    default = Rasterizer(scene, RasterConfig()).rasterize(20, ego)
    assert channel_names(WITH_SPEED) == channel_names(RasterConfig()) + (EGO_SPEED_CHANNEL,)
    assert channel_names(RasterConfig(speed_limit=True, ego_speed=True))[-2:] == (SPEED_LIMIT_CHANNEL, EGO_SPEED_CHANNEL)
    np.testing.assert_array_equal(with_speed.data[:-1], default.data)
    plane = with_speed.channel(EGO_SPEED_CHANNEL)
    assert 5.0 < ego.speed < 20.0 and (plane == round(255 * ego.speed / 20.0)).all()
    faster = Rasterizer(scene, WITH_SPEED).rasterize(20, _ego(scene, 20, ego.speed + 3.0))
    assert (faster.channel(EGO_SPEED_CHANNEL) == round(255 * (ego.speed + 3.0) / 20.0)).all()
    assert (ego_speed_code(0.0), ego_speed_code(10.0), ego_speed_code(25.0)) == (0, 128, 255)
    with pytest.raises(RasterError, match="ego_speed must be true or false, got 'yes'"):
        RasterConfig(ego_speed="yes")


def test_history_dropout_keeps_the_speed_and_the_cache_key_is_unchanged_without_the_channel():
    ref = SceneRef(Family.FOLLOW, 1000)
    spec = SampleSpec(target=TARGET_CONFIGS["M3"], step_stride=20, seed=3, raster=WITH_SPEED)
    dropped = render_scene(ref, dataclasses.replace(spec, augment=AugmentConfig(history_dropout_prob=1.0)))
    names = channel_names(WITH_SPEED)
    past = [i for i, name in enumerate(names) if name.startswith(EGO_PAST_PREFIX)]
    assert not dropped["raster"][:, past].any()
    speeds = dropped["raster"][:, names.index(EGO_SPEED_CHANNEL)]
    np.testing.assert_array_equal(speeds[:, 0, 0], [ego_speed_code(s) for s in dropped["speed"]])
    assert (speeds == speeds[:, :1, :1]).all()
    refs = scene_refs(1000, 2)
    assert "ego_speed" not in json.loads(_spec_json(SampleSpec(), refs))["spec"]["raster"]
    assert cache_key(SampleSpec(raster=WITH_SPEED), refs) != cache_key(SampleSpec(), refs)


def test_a_checkpoint_trained_with_the_channel_replays_and_drives(tmp_path: Path):
    from planner_core.models.learned import LearnedPlanner, Rasterizers
    from planner_core.models.registry import check_displayable
    from planner_core.simulation import loop
    from planner_core.simulation.config import SimConfig
    from planner_core.training.checkpoint import read_info
    from planner_core.training.dagger import NO_DAGGER
    from planner_core.training.train import build_parser, config_from_args, train
    from tests.test_train import tiny_config

    assert config_from_args(build_parser().parse_args(["M3", "--ego-speed", "--history-dropout", "0.5"])).raster.ego_speed
    assert not config_from_args(build_parser().parse_args(["M3"])).raster.ego_speed
    path = train("M3", tiny_config(tmp_path, out=str(tmp_path / "M3.safetensors"), raster=WITH_SPEED, dagger=NO_DAGGER))
    info = read_info(path)
    assert info.raster_config.ego_speed and info.raster_channels[-1] == EGO_SPEED_CHANNEL
    check_displayable(info, path)
    planner = LearnedPlanner.from_checkpoint(path)
    scene = load_scene("nudge-9990")
    rasterizer = Rasterizers(scene).for_planner(planner)
    records = list(loop.run(scene, planner, rasterizer, SimConfig(num_steps=3, with_metrics=False)))
    assert len(records) == 3 and all(np.isfinite(r.plan.waypoints).all() for r in records)
    for record in records:
        plane = record.raster.channel(EGO_SPEED_CHANNEL)
        assert (plane == ego_speed_code(record.ego.speed)).all()
