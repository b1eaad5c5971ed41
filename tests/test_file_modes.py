"""Every file heatviz writes (inspect PNGs, .rrd recordings, evaluation reports, checkpoints)
gets the mode a plain `open` gives it: 0666 less the umask, so teammates can read what it wrote."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
import torch

from heatviz.inspect import inspect_figure
from heatviz.replay import record_to_file
from planner_core import evaluation as E
from planner_core.models.log import LogPlanner
from planner_core.models.zoo import build_network, default_model_config
from planner_core.simulation.config import SimConfig
from planner_core.training.checkpoint import save_checkpoint
from tests.handmade import straight_scene
from tests.test_checkpoint import CHANNELS, make_info

SCENE = straight_scene(agents=[(15.0, 3.5, 0.0, 6.0)])


@pytest.fixture(params=[0o022, 0o027], ids=["umask022", "umask027"])
def umask(request):
    previous = os.umask(request.param)
    yield request.param
    os.umask(previous)


def modes(folder: Path) -> dict[str, str]:
    """The permission bits of every file under `folder`, as octal strings by relative path."""
    return {str(p.relative_to(folder)): oct(stat.S_IMODE(p.stat().st_mode)) for p in sorted(folder.rglob("*"))
            if p.is_file()}


def expected(folder: Path, umask: int) -> dict[str, str]:
    return {name: oct(0o666 & ~umask) for name in modes(folder)}


def test_inspect_png(tmp_path, umask):
    inspect_figure(SCENE, 40, tmp_path / "frame.png")
    assert modes(tmp_path) == {"frame.png": oct(0o666 & ~umask)}


def test_recording(tmp_path, umask):
    record_to_file(SCENE, [LogPlanner()], tmp_path / "run.rrd", SimConfig(num_steps=3), progress=False)
    assert modes(tmp_path) == {"run.rrd": oct(0o666 & ~umask)}


def test_evaluation_reports(tmp_path, umask):
    out = tmp_path / "eval"
    E.run_evaluation(E.EvalConfig(models=("log",), out_dir=out, scene_ids=("follow-0001",), workers=1, num_steps=5,
                                  ood=False, progress=False))
    written = modes(out)
    assert {"results.csv", "report.md", "failures.png", "wall_times.png"} <= set(written)
    assert any(name.startswith("jobs/") for name in written)
    assert written == expected(out, umask)


def test_checkpoint(tmp_path, umask):
    torch.manual_seed(0)
    network = build_network(default_model_config("M0", len(CHANNELS), width=8))
    save_checkpoint(tmp_path / "M0.safetensors", network, make_info("M0", network))
    assert modes(tmp_path) == {"M0.json": oct(0o666 & ~umask), "M0.safetensors": oct(0o666 & ~umask)}
