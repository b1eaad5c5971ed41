"""Checkpoints: weights in safetensors (never pickle) and a JSON sidecar that says what they are.

`<name>.safetensors` holds the tensors; `<name>.json` beside it holds a `CheckpointInfo`: model id,
architecture configuration, the raster (channel names and configuration) the model was trained
on, training data (seeds, counts), steps, validation figures, code version, and the weights'
SHA-256. Loading validates the sidecar against the schema of these dataclasses (no missing or
unknown keys, every value of its declared type), checks the weights' hash (so a truncated or
edited weights file is refused before it is parsed), then loads the tensors strictly into a
freshly built network. Every failure is one line naming the file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import typing
from dataclasses import dataclass
from pathlib import Path

from planner_core.bev.raster import RasterConfig
from planner_core.bev.targets import TargetConfig
from planner_core.models.goal_selection import ARGMAX, GoalSelection
from planner_core.models.zoo import (
    CONFIG_TYPES,
    MODEL_IDS,
    ModelConfig,
    ModelKind,
    Network,
    build_network,
    kind_of_config,
    model_kind,
)
from planner_core.training.dagger import DaggerRecord
from planner_core.training.goal_jitter import GoalJitter
from planner_core.training.samples import AugmentConfig
from planner_core.training.sampling import SampleMix, SamplingConfig
from planner_core.world.json_values import SchemaError, from_json_value, to_json_value

FORMAT = "heatviz-checkpoint/1"
WEIGHTS_SUFFIX = ".safetensors"
SIDECAR_SUFFIX = ".json"
WEIGHTS_DTYPES = ("float32", "float16")  # float16 halves an ensemble's file (planner_core.training.ensemble)
MAX_SIDECAR_BYTES = 1 << 20  # a sidecar is a few kB; anything far larger is not one (and is not parsed)


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, tampered with, or for another model."""


class RasterChannelError(ValueError):
    """A raster whose channels are not the ones the model was trained on."""


@dataclass(frozen=True)
class OpenLoopFigures:
    """Open-loop figures on held-out samples, metres. goal error: the model's goal (M2: the
    heatmap argmax; M0, M1: the plan's last waypoint) to the logged goal; ADE/FDE: the waypoints
    to the log; last_to_goal: M2's last waypoint to the goal it was given (None otherwise)."""

    num_samples: int
    goal_error_median_m: float
    goal_error_mean_m: float
    ade_m: float
    fde_m: float
    last_to_goal_median_m: float | None


@dataclass(frozen=True)
class MemberRecord:
    """One network of an ensemble (planner_core.models.ensemble): the checkpoint it was taken
    from (its weights' SHA-256, float32), its training seed, steps and wall time, its own
    validation figures, and its heatmap target where it is not the model's TARGET_CONFIGS entry."""

    weights_sha256: str
    seed: int
    steps: int
    wall_time_s: float
    validation: OpenLoopFigures | None
    target: TargetConfig | None = None


@dataclass(frozen=True)
class TrainingRecord:
    """Where the weights came from. Seeds are the procedural scenes' (all in TRAIN_SEEDS);
    families cycle through planner_core.sources.synthetic.families.Family in order."""

    train_seeds: tuple[int, ...]
    val_seeds: tuple[int, ...]
    num_train_samples: int
    num_val_samples: int
    step_stride: int
    steps: int
    epochs: int
    batch_size: int
    lr: float
    world_size: int
    wall_time_s: float
    samples_per_s: float
    augmentation: AugmentConfig
    interrupted: bool = False  # stopped by Ctrl-C / SIGTERM after `steps` steps, before the planned end
    # the sampler's draw weights (planner_core.training.sampling); None: every sample drawn once an epoch, or
    # a checkpoint from before issue 17, whose turn_balance equalised the turn classes uncapped
    sampling: SamplingConfig | None = None
    mix: SampleMix | None = None  # the expected mix of an epoch's draws; None before issue 17
    goal_jitter: GoalJitter | None = None  # the second stage's off-log goals (heatmap models); None: logged goals only
    lr_schedule: str = "constant"  # planner_core.training.train.LR_SCHEDULES; lr is the peak of a cosine
    dagger: DaggerRecord | None = None  # expert relabelling rounds after the epochs; None: none
    init_from: str | None = None  # the sha256 of the weights training started from; None: a fresh network
    target: TargetConfig | None = None  # the heatmap target trained on when not the model's TARGET_CONFIGS entry
    seed: int = 0  # the training run's seed (initial weights, sample draws, augmentation)
    # an ensemble's members, each trained by this record's recipe with its own seed; empty: one network.
    # The record's own figures (steps, wall time) are then the members' summed
    members: tuple[MemberRecord, ...] = ()

    def __post_init__(self) -> None:
        counts = {name: getattr(self, name) for name in ("num_train_samples", "num_val_samples", "steps", "epochs")}
        low = [name for name, value in counts.items() if value < 0]
        if low:
            raise CheckpointError(f"training.{low[0]} must be >= 0, got {counts[low[0]]}")
        for name in ("step_stride", "batch_size", "world_size"):
            if getattr(self, name) < 1:
                raise CheckpointError(f"training.{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0 or self.wall_time_s < 0 or self.samples_per_s < 0:
            raise CheckpointError("training.lr must be > 0 and its wall time and rate >= 0")


@dataclass(frozen=True)
class CheckpointInfo:
    format: str
    model_id: str
    model_kind: ModelKind
    architecture: ModelConfig
    raster_channels: tuple[str, ...]
    raster_config: RasterConfig
    training: TrainingRecord
    validation: OpenLoopFigures | None
    code_version: str
    weights_sha256: str
    weights_bytes: int
    weights_dtype: str = "float32"  # what the tensors are stored in; they load as float32 either way
    # how the model picks its goal from its heatmap unless the caller names a rule (--goal-* flags);
    # absent: the paper's argmax, as for every checkpoint before the field existed
    goal_selection: GoalSelection = ARGMAX

    def __post_init__(self) -> None:
        if not isinstance(self.goal_selection, GoalSelection):
            raise CheckpointError(f"goal_selection must be a GoalSelection, got {self.goal_selection!r}")
        if not self.goal_selection.is_argmax and self.model_kind is not ModelKind.HEATMAP:
            raise CheckpointError(f"model {self.model_id} has no heatmap, so its goal selection must be the argmax, "
                                  f"got {self.goal_selection.describe()}")
        if self.weights_dtype not in WEIGHTS_DTYPES:
            raise CheckpointError(f"weights_dtype must be one of {', '.join(WEIGHTS_DTYPES)}, got {self.weights_dtype!r}")
        if self.format != FORMAT:
            raise CheckpointError(f"format {self.format!r} is not {FORMAT!r}")
        if self.model_id not in MODEL_IDS:
            raise CheckpointError(f"model id {self.model_id!r} is not one of {', '.join(MODEL_IDS)}")
        if model_kind(self.model_id) is not self.model_kind or kind_of_config(self.architecture) is not self.model_kind:
            raise CheckpointError(f"model {self.model_id} is a {model_kind(self.model_id).value} model, "
                                  f"but the sidecar says {self.model_kind.value} / {type(self.architecture).__name__}")
        if self.architecture.encoder.in_channels != len(self.raster_channels):
            raise CheckpointError(f"architecture takes {self.architecture.encoder.in_channels} channels but "
                                  f"{len(self.raster_channels)} raster channels are listed")


def info_to_json(info: CheckpointInfo) -> dict:
    return to_json_value(info)


def info_from_json(data) -> CheckpointInfo:
    """Validate and convert a parsed sidecar. The architecture's type follows model_kind."""
    if not isinstance(data, dict):
        raise SchemaError("sidecar: expected an object")
    kind = from_json_value(ModelKind, data.get("model_kind"), "sidecar.model_kind")
    hints = dict(typing.get_type_hints(CheckpointInfo))
    hints["architecture"] = CONFIG_TYPES[kind]
    fields = [f.name for f in dataclasses.fields(CheckpointInfo)]
    optional = {f.name for f in dataclasses.fields(CheckpointInfo) if f.default is not dataclasses.MISSING}
    unknown = sorted(set(data) - set(fields))
    missing = sorted(set(fields) - set(data) - optional)
    if unknown:
        raise SchemaError(f"sidecar: unknown key {unknown[0]!r}")
    if missing:
        raise SchemaError(f"sidecar: missing key {missing[0]!r}")
    kwargs = {name: from_json_value(hints[name], data[name], f"sidecar.{name}") for name in fields if name in data}
    return CheckpointInfo(**kwargs)


# --- files ----------------------------------------------------------------------------------------


def sidecar_path(weights_path: str | os.PathLike) -> Path:
    return Path(weights_path).with_suffix(SIDECAR_SUFFIX)


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def code_version() -> str:
    """The package version and, inside a git checkout, the commit (with +dirty for local edits)."""
    try:
        from importlib.metadata import version

        text = f"heatviz {version('heatviz')}"
    except Exception:  # noqa: BLE001 - any failure to find the version means "not installed"
        text = "heatviz (not installed)"
    root = Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], check=False,
                             capture_output=True,
                             text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               check=False, capture_output=True, text=True, timeout=5).stdout.strip()
        if sha:
            text += f" git {sha}" + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return text


def save_checkpoint(weights_path: str | os.PathLike, network: Network, info: CheckpointInfo) -> Path:
    """Write the network's tensors to `weights_path` (.safetensors) and the sidecar beside it;
    the sidecar's weights_sha256 and weights_bytes are filled in here. Both files are written to
    temporary names first and moved into place, the sidecar last, both by `open` (safetensors'
    own save_file creates its file 0600 whatever the umask). The floating-point tensors are
    stored in `info.weights_dtype`."""
    import torch
    from safetensors.torch import save

    path = Path(weights_path)
    if path.suffix != WEIGHTS_SUFFIX:
        raise CheckpointError(f"checkpoint {path}: the weights file must end in {WEIGHTS_SUFFIX}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    dtype = getattr(torch, info.weights_dtype)
    state = {k: v.detach().cpu().to(dtype if v.is_floating_point() else v.dtype).contiguous()
             for k, v in network.state_dict().items()}
    tmp.write_bytes(save(state, metadata={"format": FORMAT, "model_id": info.model_id}))
    info = dataclasses.replace(info, weights_sha256=sha256_of(tmp), weights_bytes=tmp.stat().st_size)
    os.replace(tmp, path)
    side = sidecar_path(path)
    side_tmp = side.with_name(side.name + ".tmp")
    side_tmp.write_text(json.dumps(info_to_json(info), indent=2) + "\n")
    os.replace(side_tmp, side)
    return path


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def read_info(weights_path: str | os.PathLike) -> CheckpointInfo:
    """The validated sidecar of a checkpoint (the weights file must exist and match its hash)."""
    path = Path(weights_path)
    side = sidecar_path(path)
    for p, what in ((path, "weights file"), (side, "sidecar")):
        if not p.is_file():
            raise CheckpointError(f"checkpoint {p}: {what} not found")
    size = side.stat().st_size
    if size > MAX_SIDECAR_BYTES:
        raise CheckpointError(f"checkpoint {side}: sidecar is {size} bytes, more than a sidecar's "
                              f"{MAX_SIDECAR_BYTES} at most (not a heatviz sidecar)")
    try:
        data = json.loads(side.read_bytes())
    except RecursionError:
        raise CheckpointError(f"checkpoint {side}: sidecar is not valid JSON (nested too deeply)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint {side}: sidecar is not valid JSON (truncated or edited?): "
                              f"{_one_line(e)}") from None
    try:
        info = info_from_json(data)
    except (SchemaError, CheckpointError, ValueError) as e:
        raise CheckpointError(f"checkpoint {side}: sidecar does not match the schema: {_one_line(e)}") from None
    size = path.stat().st_size
    if size != info.weights_bytes:
        raise CheckpointError(f"checkpoint {path}: weights file is {size} bytes, the sidecar says "
                              f"{info.weights_bytes} (truncated or replaced)")
    if sha256_of(path) != info.weights_sha256:
        raise CheckpointError(f"checkpoint {path}: weights do not match the sidecar's SHA-256 (tampered or corrupted)")
    return info


def load_checkpoint(weights_path: str | os.PathLike, model_id: str | None = None) -> tuple[Network, CheckpointInfo]:
    """The network (in eval mode, on the CPU) and sidecar of a checkpoint; with `model_id`, the
    checkpoint must hold that model."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(weights_path)
    info = read_info(path)
    if model_id is not None and info.model_id != model_id:
        raise CheckpointError(f"checkpoint {path}: holds model {info.model_id}, not {model_id}")
    try:
        state = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint {path}: weights cannot be read: {_one_line(e)}") from None
    network = build_network(info.architecture)
    try:
        network.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path}: weights do not fit the {info.model_id} architecture: "
                              f"{_one_line(e)[:300]}") from None
    network.eval()
    return network, info


def check_channels(info: CheckpointInfo, channel_names: tuple[str, ...], source: str = "checkpoint") -> None:
    """Raise RasterChannelError unless `channel_names` are exactly the channels the model was trained on."""
    if tuple(channel_names) != info.raster_channels:
        raise RasterChannelError(
            f"{info.model_id} ({source}) expects raster channels [{', '.join(info.raster_channels)}], "
            f"got [{', '.join(channel_names)}]"
        )
