"""Untrusted files: no code path unpickles anything (checked on the package sources), a zarr
store whose codecs would unpickle is refused before any chunk is decoded, and checkpoint
sidecars are validated against their schema before any value is used."""

from __future__ import annotations

import ast
import json
import os
import shutil
from pathlib import Path

import pytest
import torch
from real_data import real_data
from test_checkpoint import CHANNELS, make_info

from planner_core.models.zoo import build_network, default_model_config
from planner_core.sources import load_scene
from planner_core.sources.real_log import LogReadError
from planner_core.training.checkpoint import (
    MAX_SIDECAR_BYTES,
    CheckpointError,
    read_info,
    save_checkpoint,
    sidecar_path,
)

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("planner_core", "heatviz", "benchmarks")
UNPICKLING_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}


def unsafe_uses(source: str) -> list[str]:
    """Where `source` imports an unpickling module, calls torch.load / torch.save (pickle inside),
    or np.load / numpy.load with allow_pickle=True; as 'line: what'."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            found += [f"{node.lineno}: import {n}" for n in names if n.split(".")[0] in UNPICKLING_MODULES]
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and isinstance(node.func.value, ast.Name):
            owner, name = node.func.value.id, node.func.attr
            keywords = {k.arg: k.value for k in node.keywords}
            if owner == "torch" and name == "save":
                found.append(f"{node.lineno}: torch.save")
            if owner == "torch" and name == "load":
                weights_only = keywords.get("weights_only")
                if not (isinstance(weights_only, ast.Constant) and weights_only.value is True):
                    found.append(f"{node.lineno}: torch.load without weights_only=True")
            if owner in ("np", "numpy") and name == "load":
                allow = keywords.get("allow_pickle")
                if allow is not None and not (isinstance(allow, ast.Constant) and allow.value is False):
                    found.append(f"{node.lineno}: np.load with allow_pickle")
            if owner in ("pd", "pandas") and name == "read_pickle":
                found.append(f"{node.lineno}: pandas.read_pickle")
    return found


def test_the_scanner_finds_each_kind_of_unpickling():
    source = ("import pickle\nfrom joblib import load\nimport torch, numpy as np\ntorch.load('w.pt')\n"
              "torch.load('w.pt', weights_only=True)\nnp.load('a.npy', allow_pickle=True)\n"
              "np.load('a.npy', allow_pickle=False)\ntorch.save({}, 'w.pt')\n")
    assert unsafe_uses(source) == ["1: import pickle", "2: import joblib", "4: torch.load without weights_only=True",
                                   "6: np.load with allow_pickle", "8: torch.save"]


def test_no_package_source_unpickles():
    files = [p for package in PACKAGES for p in sorted((REPO / package).rglob("*.py"))]
    assert len(files) > 30  # the scan saw the package
    found = {str(p.relative_to(REPO)): hits for p in files if (hits := unsafe_uses(p.read_text()))}
    assert found == {}


def test_a_zarr_store_whose_codec_would_unpickle_is_refused_before_decoding(tmp_path):
    import numcodecs
    import zarr

    class RunsCode:
        def __reduce__(self):
            return os.mkdir, (str(tmp_path / "code-ran"),)

    store = tmp_path / "evil.zarr"
    shutil.copytree(real_data("lyft/single_scene.zarr"), store)
    shutil.rmtree(store / "agents")
    group = zarr.open_group(str(store), mode="a")
    evil = group.create_dataset("agents", shape=(2,), dtype=object, object_codec=numcodecs.Pickle())
    evil[:] = [RunsCode(), RunsCode()]
    assert not (tmp_path / "code-ran").exists()  # writing pickles; reading would run it
    with pytest.raises(LogReadError, match=r"agents: expected plain numeric rows .* got codec 'pickle' "
                                           r"\(refused: it could run code\)") as caught:
        load_scene(f"lyft:{store}#0")
    assert "\n" not in str(caught.value)
    assert not (tmp_path / "code-ran").exists()


@pytest.fixture()
def sidecar(tmp_path):
    torch.manual_seed(0)
    net = build_network(default_model_config("M2d", len(CHANNELS), width=4))
    path = save_checkpoint(tmp_path / "M2d.safetensors", net, make_info("M2d", net))
    return path, sidecar_path(path), json.loads(sidecar_path(path).read_text())


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["training"].update(lr=float("nan")), r"training\.lr: expected a finite number, got nan"),
    (lambda d: d["validation"].update(ade_m=float("inf")), r"validation\.ade_m: expected a finite number, got inf"),
    (lambda d: d["training"].update(steps=-5), r"training\.steps must be >= 0, got -5"),
    (lambda d: d["training"].update(batch_size=0), r"training\.batch_size must be >= 1, got 0"),
    (lambda d: d["training"].update(interrupted="yes"), r"training\.interrupted: expected true or false"),
    (lambda d: d["training"].update(train_seeds={"a": 1}), r"training\.train_seeds: expected a list"),
    (lambda d: d.update(architecture=[1, 2]), r"architecture: expected an object"),
])
def test_sidecar_values_are_checked_against_the_schema(sidecar, edit, message):
    path, side, data = sidecar
    edit(data)
    side.write_text(json.dumps(data))  # json.dumps writes NaN and Infinity, which json.loads reads back
    with pytest.raises(CheckpointError, match=message) as caught:
        read_info(path)
    assert str(side) in str(caught.value) and "\n" not in str(caught.value)


def test_an_older_sidecar_without_the_interrupted_flag_still_loads(sidecar):
    path, side, data = sidecar
    del data["training"]["interrupted"]
    side.write_text(json.dumps(data))
    assert read_info(path).training.interrupted is False


@pytest.mark.parametrize("content, message", [
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    (b" " * (MAX_SIDECAR_BYTES + 1), f"more than a sidecar's {MAX_SIDECAR_BYTES} at most"),
    (b"\xff\xfe\x00garbage", "not valid JSON"),
])
def test_sidecars_that_are_not_sidecars_are_refused_before_parsing(sidecar, content, message):
    path, side, _ = sidecar
    side.write_bytes(content)
    with pytest.raises(CheckpointError, match=message):
        read_info(path)
