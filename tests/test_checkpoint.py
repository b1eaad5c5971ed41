"""Checkpoints: safetensors weights and a validated JSON sidecar; every failure is one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from planner_core.bev.raster import RasterConfig, Rasterizer, channel_names
from planner_core.models import registry
from planner_core.models.learned import LearnedPlanner
from planner_core.models.zoo import ModelKind, build_network, default_model_config
from planner_core.sources import load_scene
from planner_core.training.checkpoint import (
    FORMAT,
    CheckpointError,
    CheckpointInfo,
    OpenLoopFigures,
    RasterChannelError,
    TrainingRecord,
    load_checkpoint,
    read_info,
    save_checkpoint,
    sidecar_path,
)
from planner_core.training.samples import METHOD_AUGMENTATION
from planner_core.world.scene import EgoState

CHANNELS = channel_names(RasterConfig())


def make_info(model_id: str, network) -> CheckpointInfo:
    return CheckpointInfo(
        format=FORMAT, model_id=model_id, model_kind=ModelKind.HEATMAP if model_id.startswith("M2") else
        ModelKind.REGRESSION, architecture=network.config, raster_channels=CHANNELS, raster_config=RasterConfig(),
        training=TrainingRecord(train_seeds=(1000, 1001), val_seeds=(1002,), num_train_samples=10, num_val_samples=5,
                                step_stride=5, steps=3, epochs=1, batch_size=4, lr=1e-4, world_size=1,
                                wall_time_s=1.0, samples_per_s=12.0, augmentation=METHOD_AUGMENTATION),
        validation=OpenLoopFigures(5, 1.0, 1.5, 0.5, 1.0, 0.2), code_version="test", weights_sha256="",
        weights_bytes=0,
    )


@pytest.fixture()
def saved(tmp_path):
    torch.manual_seed(0)
    net = build_network(default_model_config("M2d", len(CHANNELS), width=8)).eval()
    path = save_checkpoint(tmp_path / "M2d.safetensors", net, make_info("M2d", net))
    return path, net


def test_round_trip_gives_the_same_outputs(saved):
    path, net = saved
    loaded, info = load_checkpoint(path, "M2d")
    x = torch.rand(1, len(CHANNELS), 128, 128)
    v = torch.full((len(x),), 7.0)
    assert torch.equal(loaded.infer(x, speed=v).heatmap, net.infer(x, speed=v).heatmap)
    assert torch.equal(loaded.infer(x, speed=v).waypoints, net.infer(x, speed=v).waypoints)
    assert info.architecture == net.config and info.raster_channels == CHANNELS
    assert info.training.augmentation == METHOD_AUGMENTATION and info.validation.ade_m == 0.5
    assert info.weights_bytes == path.stat().st_size and len(info.weights_sha256) == 64


def test_weights_are_safetensors_not_pickle(saved):
    path, _ = saved
    raw = path.read_bytes()
    header_len = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + header_len])
    assert header["__metadata__"]["format"] == FORMAT
    assert b"\x80\x04" not in raw[:2] and not raw.startswith(b"PK")  # neither a pickle nor torch's zip format


def test_missing_files_name_the_file(saved):
    path, _ = saved
    sidecar_path(path).unlink()
    with pytest.raises(CheckpointError, match=r"M2d\.json: sidecar not found"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match=r"nothing\.safetensors: weights file not found"):
        load_checkpoint(path.with_name("nothing.safetensors"))


def test_truncated_weights(saved):
    path, _ = saved
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=r"M2d\.safetensors: weights file is 1000 bytes") as e:
        load_checkpoint(path)
    assert "\n" not in str(e.value)


def test_tampered_weights(saved):
    path, _ = saved
    raw = bytearray(path.read_bytes())
    raw[-10] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=r"M2d\.safetensors: weights do not match the sidecar's SHA-256"):
        load_checkpoint(path)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("training"), "missing key 'training'"),
    (lambda d: d.update(extra=1), "unknown key 'extra'"),
    (lambda d: d["architecture"]["encoder"].update(width="16"), r"architecture\.encoder\.width: expected an integer"),
    (lambda d: d.update(model_kind="cost_map"), "sidecar does not match the schema"),
    (lambda d: d.update(model_id="M9"), "model id 'M9' is not one of"),
    (lambda d: d["raster_channels"].pop(), "30 channels but 29 raster channels"),
])
def test_tampered_sidecar(saved, edit, message):
    path, _ = saved
    side = sidecar_path(path)
    data = json.loads(side.read_text())
    edit(data)
    side.write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match=message) as e:
        load_checkpoint(path)
    assert str(side) in str(e.value) and "\n" not in str(e.value)


def test_truncated_sidecar(saved):
    path, _ = saved
    side = sidecar_path(path)
    side.write_text(side.read_text()[:200])
    with pytest.raises(CheckpointError, match=r"M2d\.json: sidecar is not valid JSON"):
        read_info(path)


def test_wrong_model(saved):
    path, _ = saved
    with pytest.raises(CheckpointError, match="holds model M2d, not M0"):
        load_checkpoint(path, "M0")


def test_weights_of_another_architecture(tmp_path):
    small = build_network(default_model_config("M2d", len(CHANNELS), width=8))
    large = build_network(default_model_config("M2d", len(CHANNELS), width=16))
    path = save_checkpoint(tmp_path / "M2d.safetensors", small, make_info("M2d", large))
    with pytest.raises(CheckpointError, match="weights do not fit the M2d architecture"):
        load_checkpoint(path)


def test_wrong_raster_channels(saved):
    path, _ = saved
    planner = LearnedPlanner.from_checkpoint(path)
    scene = load_scene("follow-1003")
    raster = Rasterizer(scene, RasterConfig(history_steps=2)).rasterize(20, EgoState.from_log(scene.ego, 20, 2))
    with pytest.raises(RasterChannelError, match=r"expects raster channels \[agents_t0, agents_t-1, .*route\], got"):
        planner.waypoints_for_goal(raster, np.array([64.0, 60.0]), 5.0)


def test_registry_ids_and_missing_shipped_weights(tmp_path, monkeypatch):
    with pytest.raises(registry.UnknownPlannerError, match="valid planners: log, expert, M0, M1, M2a, M2b, M2c, M2d"):
        registry.build_planner("M7")
    monkeypatch.setattr(registry, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(CheckpointError, match=r"M1\.safetensors: not found; train it with `heatviz train M1`"):
        registry.build_planner("M1")


def test_registry_loads_weights_it_finds(saved, monkeypatch):
    path, _ = saved
    monkeypatch.setattr(registry, "WEIGHTS_DIR", Path(path).parent)
    planner = registry.build_planner("M2d")
    assert isinstance(planner, LearnedPlanner) and planner.name == "M2d" and planner.has_heatmap
