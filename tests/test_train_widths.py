"""Training at the small widths, on one and two threads: a few real optimiser steps each, and the
encoder's strided 1x1 projections against a float64 reference. Each runs in its own process, so
that memory corruption in a native kernel (uxlfoundation/oneDNN#6035: a strided 1x1 convolution
over fewer than 8 channels in channels-last memory, i.e. width 4) fails the test instead of
killing the test run, and a kernel that hangs is stopped by the timeout."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from planner_core.training.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
WIDTHS = (4, 8, 16)
STEPS = 3

TRAIN_PROBE = """
import json, sys, torch
from planner_core.training.train import TrainConfig, train
folder, cache, widths, steps = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), int(sys.argv[4])
for width in widths:
    train("M2d", TrainConfig(width=width, train_scenes=2, val_scenes=0, step_stride=40, batch_size=8,
                             max_steps=steps, out=f"{folder}/w{width}.safetensors", cache_dir=cache, workers=1,
                             progress=False))
print(json.dumps({"threads": torch.get_num_threads()}))
"""

# Each stage's projection as the encoder runs it on a 128-pixel raster (stage input w, 2w, 4w
# channels at 32, 16, 8 pixels; one odd size), in channels-last memory and float32, against a
# stride-2 1x1 convolution and batch norm in float64: its output, and the gradients of its input
# and weights for a fixed upstream gradient (no ReLU, so no kink can flip a gradient).
PROJECTION_PROBE = """
import json, sys, torch
import torch.nn.functional as F
from planner_core.models.resnet import BasicBlock

def run(projection, x, upstream, memory_format):
    projection.zero_grad(set_to_none=True)
    projection.to(memory_format=memory_format)
    x = x.contiguous(memory_format=memory_format).requires_grad_()
    out = projection(x)
    out.backward(upstream.contiguous(memory_format=memory_format))
    return out.detach(), x.grad, projection[0].weight.grad

def relative(a, b):
    return float((a.double() - b).abs().max() / b.abs().max())

errors = {}
for width in json.loads(sys.argv[1]):
    for in_ch, size in ((width, 32), (2 * width, 16), (4 * width, 8), (width, 17)):
        torch.manual_seed(in_ch * size)
        projection = BasicBlock(in_ch, 2 * in_ch, stride=2).shortcut
        x = torch.rand(8, in_ch, size, size)
        weight = projection[0].weight.detach().double().requires_grad_()
        x64 = x.double().requires_grad_()
        expected = F.batch_norm(F.conv2d(x64, weight, stride=2), None, None, training=True)
        upstream = torch.randn(expected.shape)
        expected.backward(upstream.double())
        out, x_grad, w_grad = run(projection, x, upstream, torch.channels_last)
        errors[f"width {width}: {in_ch} channels at {size} px"] = max(
            relative(out, expected.detach()), relative(x_grad, x64.grad), relative(w_grad, weight.grad))
print(json.dumps(errors))
"""


def run_probe(script: str, *args: str, threads: int) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS=str(threads), OMP_WAIT_POLICY="PASSIVE")
    return subprocess.run([sys.executable, "-X", "faulthandler", "-c", script, *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def sample_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("samples")  # rendered by the first run, read by the others


@pytest.mark.parametrize("threads", [1, 2])
def test_training_steps_at_widths_4_8_16(tmp_path, sample_cache, threads):
    done = run_probe(TRAIN_PROBE, str(tmp_path), str(sample_cache), json.dumps(WIDTHS), str(STEPS), threads=threads)
    assert done.returncode == 0, f"exit {done.returncode}:\n{done.stderr[-3000:]}"
    assert json.loads(done.stdout.splitlines()[-1]) == {"threads": threads}
    for width in WIDTHS:
        network, info = load_checkpoint(tmp_path / f"w{width}.safetensors", "M2d")
        assert network.config.encoder.width == width and info.training.steps == STEPS
        assert not info.training.interrupted
        assert all(bool(torch.isfinite(p).all()) for p in network.state_dict().values())


@pytest.mark.parametrize("threads", [1, 2])
def test_the_projections_are_strided_1x1_convolutions_gradients_included(threads):
    """Without a crash, the broken kernel can still return wrong gradients (as it does where
    AVX-512 is used); widths 2 to 16 cover fewer channels than either block size."""
    widths = (2, 4, 6, 8, 12, 16)
    done = run_probe(PROJECTION_PROBE, json.dumps(widths), threads=threads)
    assert done.returncode == 0, f"exit {done.returncode}:\n{done.stderr[-3000:]}"
    errors = json.loads(done.stdout.splitlines()[-1])
    assert len(errors) == 4 * len(widths)
    assert all(e < 1e-4 for e in errors.values()), {k: e for k, e in errors.items() if not e < 1e-4}
