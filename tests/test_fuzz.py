"""Fuzzing every reader of untrusted files with hypothesis: the real Lyft zarr store (chunks and
metadata), the Argoverse 2 feather and parquet tables and map JSON, and a checkpoint sidecar are
mutated in a temporary copy (bytes flipped, overwritten, cut, inserted or deleted; for JSON also
values replaced, removed or retyped in the parsed tree), then read through the same entry point
as `heatviz replay` (load_scene; read_info and load_checkpoint). Each mutant must give a valid
scene or checkpoint, or the reader's one-line error (LogReadError / SceneIdError,
CheckpointError), never another exception.

The budget is fixed and small by default (fixed seed, FUZZ_EXAMPLES mutants per target, the file
well under a minute); set HEATVIZ_FUZZ_EXAMPLES (e.g. 2000) for a longer run on demand. Each
test prints its outcome counts (pytest -s shows them)."""

from __future__ import annotations

import collections
import json
import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from real_data import real_data
from test_checkpoint import CHANNELS, make_info

from planner_core.models.zoo import build_network, default_model_config
from planner_core.sources import SceneIdError, load_scene
from planner_core.training.checkpoint import (
    CheckpointError,
    CheckpointInfo,
    load_checkpoint,
    read_info,
    save_checkpoint,
    sidecar_path,
)
from planner_core.world.scene import Scene

FUZZ_EXAMPLES = int(os.environ.get("HEATVIZ_FUZZ_EXAMPLES", "12"))
FUZZ = settings(max_examples=FUZZ_EXAMPLES, derandomize=True, deadline=None, database=None, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
LYFT = "lyft/single_scene.zarr"
SENSOR = "av2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SCENARIO = "av2/forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
LYFT_CHUNKS = ("agents/0", "agents/1", "frames/0", "scenes/0", "traffic_light_faces/0")
LYFT_METADATA = ("agents/.zarray", "frames/.zarray", "scenes/.zarray", "traffic_light_faces/.zarray", ".zattrs",
                 ".zgroup")
SENSOR_TABLES = ("annotations.feather", "city_SE3_egovehicle.feather")

# --- mutations --------------------------------------------------------------------------------


@st.composite
def byte_mutation(draw, data: bytes) -> bytes:
    """`data` with one random edit: bits flipped, a span overwritten, zeroed, deleted or
    inserted, or the end cut off."""
    n = len(data)
    at = draw(st.integers(0, max(n - 1, 0)))
    span = draw(st.integers(1, 64))
    kind = draw(st.sampled_from(["flip", "overwrite", "zero", "delete", "insert", "truncate"]))
    if kind == "flip":
        mask = draw(st.integers(1, 255))
        return data[:at] + bytes([data[at] ^ mask]) + data[at + 1:]
    if kind == "overwrite":
        return data[:at] + draw(st.binary(min_size=span, max_size=span)) + data[at + span:]
    if kind == "zero":
        return data[:at] + bytes(span) + data[at + span:]
    if kind == "delete":
        return data[:at] + data[at + span:]
    if kind == "insert":
        return data[:at] + draw(st.binary(min_size=1, max_size=span)) + data[at:]
    return data[:at]


JSON_SCALARS = (st.none() | st.booleans() | st.integers(-(2 ** 70), 2 ** 70)
                | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12))
JSON_VALUES = st.recursive(JSON_SCALARS, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=8)


def _containers(value, path=()):
    """Every (path, container) in a parsed JSON tree, the root first."""
    if isinstance(value, (dict, list)):
        yield path, value
        items = value.items() if isinstance(value, dict) else enumerate(value)
        for key, child in items:
            yield from _containers(child, (*path, key))


@st.composite
def json_mutation(draw, data: bytes) -> bytes:
    """The parsed JSON `data` with one value replaced (by a random value, or its number as text),
    removed, or a key added; written back as JSON (NaN and Infinity included, as Python writes
    them)."""
    tree = json.loads(data)
    containers = list(_containers(tree))
    _, container = draw(st.sampled_from(containers))
    keys = list(container.keys()) if isinstance(container, dict) else list(range(len(container)))
    kind = draw(st.sampled_from(["replace", "retype", "remove", "add"] if keys else ["add"]))
    if kind == "add":
        if isinstance(container, dict):
            container[draw(st.text(max_size=8))] = draw(JSON_VALUES)
        else:
            container.append(draw(JSON_VALUES))
    else:
        key = draw(st.sampled_from(keys))
        if kind == "remove":
            del container[key]
        elif kind == "retype":
            old = container[key]
            container[key] = str(old) if not isinstance(old, str) else draw(JSON_SCALARS)
        else:
            container[key] = draw(JSON_VALUES)
    return json.dumps(tree).encode()


def any_mutation(data: bytes) -> st.SearchStrategy[bytes]:
    return json_mutation(data) | byte_mutation(data)


# --- the harness ------------------------------------------------------------------------------


def fuzz(copy_root: Path, files: tuple[str, ...], mutate: Callable[[bytes], st.SearchStrategy[bytes]],
         read: Callable[[], object], clean: tuple[type[Exception], ...], valid: type) -> collections.Counter:
    """Mutate one of `files` (relative to `copy_root`) per example, call `read`, put the file back.
    Outcomes: 'valid' (read returned a `valid`) or 'clean error' (one of `clean`, one line,
    naming a file under copy_root); anything else fails the test. Returns the outcome counts."""
    originals = {name: (copy_root / name).read_bytes() for name in files}
    outcomes: collections.Counter = collections.Counter()

    @FUZZ
    @given(st.data())
    def one(data):
        name = data.draw(st.sampled_from(files), label="file")
        mutant = data.draw(mutate(originals[name]), label="mutant")
        (copy_root / name).write_bytes(mutant)
        try:
            result = read()
        except clean as err:
            message = str(err)
            assert "\n" not in message and str(copy_root) in message, message
            outcomes["clean error"] += 1
        else:
            assert isinstance(result, valid)
            outcomes["valid"] += 1
        finally:
            (copy_root / name).write_bytes(originals[name])

    one()
    return outcomes


def copied(relative: str, tmp_path_factory) -> Path:
    source = real_data(relative)
    target = tmp_path_factory.mktemp("fuzz") / source.name
    shutil.copytree(source, target)
    for path in target.rglob("*"):
        path.chmod(0o644 if path.is_file() else 0o755)  # the shared copy is read-only
    return target


def report(name: str, outcomes: collections.Counter) -> None:
    print(f"\nfuzz {name}: {sum(outcomes.values())} mutants, {outcomes['clean error']} clean errors, "
          f"{outcomes['valid']} valid")
    assert sum(outcomes.values()) > 0


SCENE_ERRORS = (SceneIdError,)  # LogReadError is a SceneIdError


# --- the readers ------------------------------------------------------------------------------


SCENE_TARGETS = {  # name -> (log, files (glob patterns under the log), mutation)
    "lyft zarr chunks": (LYFT, LYFT_CHUNKS, byte_mutation),
    "lyft zarr metadata": (LYFT, LYFT_METADATA, any_mutation),
    "av2 feather tables": (SENSOR, SENSOR_TABLES, byte_mutation),
    "av2 parquet scenario": (SCENARIO, ("scenario_*.parquet",), byte_mutation),
    "av2 map json": (SCENARIO, ("log_map_archive_*.json",), any_mutation),
}


@pytest.mark.parametrize("target", list(SCENE_TARGETS))
def test_scene_readers(target, tmp_path_factory):
    log, patterns, mutate = SCENE_TARGETS[target]
    root = copied(log, tmp_path_factory)
    files = tuple(str(p.relative_to(root)) for pattern in patterns for p in sorted(root.glob(pattern)))
    assert len(files) == len(patterns)
    scene_id = f"lyft:{root}#0" if log == LYFT else f"av2:{root}"
    report(target, fuzz(root, files, mutate, lambda: load_scene(scene_id), SCENE_ERRORS, Scene))


def saved_checkpoint(tmp_path_factory) -> Path:
    """A small M2d checkpoint (width 4) in a folder of its own; its weights path."""
    torch.manual_seed(0)
    network = build_network(default_model_config("M2d", len(CHANNELS), width=4))
    folder = tmp_path_factory.mktemp("fuzz-checkpoint")
    return save_checkpoint(folder / "M2d.safetensors", network, make_info("M2d", network))


def test_checkpoint_sidecar(tmp_path_factory):
    weights = saved_checkpoint(tmp_path_factory)

    def read():
        info = read_info(weights)
        _, again = load_checkpoint(weights)
        assert again == info and all(math.isfinite(p) for p in (info.training.lr, info.training.wall_time_s))
        return info

    report("checkpoint sidecar", fuzz(weights.parent, (sidecar_path(weights).name,), any_mutation, read,
                                      (CheckpointError,), CheckpointInfo))


def test_checkpoint_weights(tmp_path_factory):
    """The weights file too: the sidecar's hash refuses any changed byte before safetensors parses it."""
    weights = saved_checkpoint(tmp_path_factory)
    report("checkpoint weights", fuzz(weights.parent, (weights.name,), byte_mutation,
                                      lambda: load_checkpoint(weights)[1], (CheckpointError,), CheckpointInfo))
