"""Training samples from procedural scenes: augmentation, rendering and the on-disk cache.

A sample is one step t of a scene: the raster seen from the (possibly perturbed) ego, rendered
in a frame turned by a rotation noise, the logged 2 s future as 20 waypoints in that raster's
frame ("raster metres", see planner_core.models.heatmap), the logged goal's pixel, the ego's
speed, its turn class, whether it is an interaction, an overtake or a red-light frame
(planner_core.training.hard_cases, of the logged scene at t), and for the heatmap models the ground-truth heatmap of their
TargetConfig. Augmentation follows the method (docs/design.md): rotation noise uniform in
(-max, max) via the Rasterizer's rotation_offset_rad; with probability p a ChauffeurNet-style
pose perturbation (the current pose shifted sideways and turned, the future re-interpolated to
the fixed logged end point 2 s ahead, the past blended back into the log); and turn classes
(heading change over 2 s beyond 0.4 rad) that the training sampler weights (planner_core.training.sampling).

Augmentation is drawn once per sample when the cache is built (seeded, so the same spec gives
the same cache): epochs after the first read the cache and never re-simulate or re-render.

Cache: one folder per (spec, scenes) hash holding one .npy array per field (memory-mapped when
read; no pickle) and a manifest.json written last, whose presence marks the cache complete.
Caches whose specs differ only in the target share one raster.npy (a hard link).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner_core.bev.raster import SPEED_LIMIT_CHANNEL, RasterConfig, Rasterizer, channel_names
from planner_core.bev.targets import TargetBuilder, TargetConfig, road_mask_of
from planner_core.models.base import NUM_WAYPOINTS
from planner_core.models.log import log_future_world, world_poses_to_ego
from planner_core.simulation.perturb import HistoryRule, shift_ego
from planner_core.sources.synthetic.families import Family
from planner_core.sources.synthetic.suites import TRAIN_SEEDS, scene_id
from planner_core.training.hard_cases import is_interaction, is_overtake, is_red_light
from planner_core.training.speedup import ROLL_IN_DECEL_MPS2, ROLL_IN_SPEED_MPS, roll_in, speed_up
from planner_core.world.geometry import box_corners, boxes_overlap, wrap_angle
from planner_core.world.json_values import to_json_value
from planner_core.world.scene import EgoState, Scene

TURN_THRESHOLD_RAD = 0.4
FIRST_STEP = 10  # a full second of raster history
MIN_PERTURB_TRAVEL_M = 3.0  # a nearly standing ego's future cannot be re-interpolated sensibly
CACHE_VERSION = 3  # 2: interaction and overtake flags; 3: red-light flags, training scenes driven by late-overtaking experts


class SampleError(ValueError):
    """A sample specification or cache that cannot be served."""


class TurnClass:
    STRAIGHT, LEFT, RIGHT = 0, 1, 2
    NAMES = ("straight", "left", "right")


@dataclass(frozen=True)
class AugmentConfig:
    """turn_balance: the training sampler weights its draws (turn classes against going straight,
    capped, and hard cases up; TrainConfig.sampling, planner_core.training.sampling), else it draws every
    sample once an epoch; rotation_max_rad: rotation noise U(-max, max) of the rendering frame;
    perturb_prob: chance of a pose perturbation, shifting the ego sideways by
    U(-perturb_lateral_m, perturb_lateral_m) and turning it by
    U(-perturb_heading_rad, perturb_heading_rad); perturb_history: what the shift does to the
    ego's past (planner_core.simulation.perturb.HistoryRule): FADE, it has just drifted off its
    log; RIGID, it has been driving there, as an out-of-distribution start and as a closed loop
    that drifted parallel to its log; speedup_prob: chance of a speed perturbation
    (planner_core.training.speedup): the ego's past drawn as if it had come in U(1, speedup_max)
    times faster, the label still the logged goal; slowdown_prob: chance of the same drawn
    U(slowdown_min, 1) times slower (a share of its own, beside speedup_prob); roll_in_prob:
    chance that a standing ego is drawn rolling in at a low speed and braking onto its logged
    pose (speedup.roll_in); history_dropout_prob: chance that the raster shows none of the ego's
    past (the past-motion dropout of ChauffeurNet: the goal must then be read off the scene;
    the speed input and the label stay); speed_limit_dropout_prob: chance that a raster with a
    speed limit channel shows it empty, as a map without limits does (the real logs'), so that a
    model trained with the channel still drives there."""

    turn_balance: bool = False
    rotation_max_rad: float = 0.0
    perturb_prob: float = 0.0
    perturb_lateral_m: float = 1.0
    perturb_heading_rad: float = 0.25
    perturb_history: HistoryRule = HistoryRule.FADE
    speedup_prob: float = 0.0
    speedup_max: float = 1.5
    slowdown_prob: float = 0.0
    slowdown_min: float = 0.6
    roll_in_prob: float = 0.0
    history_dropout_prob: float = 0.0
    speed_limit_dropout_prob: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.turn_balance, bool):
            raise SampleError(f"turn_balance must be true or false, got {self.turn_balance!r}")
        if not 0.0 <= self.rotation_max_rad <= np.pi:
            raise SampleError(f"rotation_max_rad must lie in [0, pi], got {self.rotation_max_rad!r}")
        if not 0.0 <= self.perturb_prob <= 1.0:
            raise SampleError(f"perturb_prob must lie in [0, 1], got {self.perturb_prob!r}")
        if not (0.0 <= self.perturb_lateral_m <= 5.0 and 0.0 <= self.perturb_heading_rad <= np.pi / 2):
            raise SampleError("perturb_lateral_m must lie in [0, 5] m and perturb_heading_rad in [0, pi/2]")
        if not isinstance(self.perturb_history, HistoryRule):
            raise SampleError(f"perturb_history must be one of {[r.value for r in HistoryRule]}, "
                              f"got {self.perturb_history!r}")
        if not 0.0 <= self.speedup_prob <= 1.0:
            raise SampleError(f"speedup_prob must lie in [0, 1], got {self.speedup_prob!r}")
        if not 1.0 < self.speedup_max <= 3.0:
            raise SampleError(f"speedup_max must lie in (1, 3], got {self.speedup_max!r}")
        if not (0.0 <= self.slowdown_prob <= 1.0 and self.speedup_prob + self.slowdown_prob <= 1.0):
            raise SampleError(f"slowdown_prob must lie in [0, 1 - speedup_prob], got {self.slowdown_prob!r}")
        if not 0.3 <= self.slowdown_min < 1.0:
            raise SampleError(f"slowdown_min must lie in [0.3, 1), got {self.slowdown_min!r}")
        if not 0.0 <= self.roll_in_prob <= 1.0:
            raise SampleError(f"roll_in_prob must lie in [0, 1], got {self.roll_in_prob!r}")
        if not 0.0 <= self.history_dropout_prob <= 1.0:
            raise SampleError(f"history_dropout_prob must lie in [0, 1], got {self.history_dropout_prob!r}")
        if not 0.0 <= self.speed_limit_dropout_prob <= 1.0:
            raise SampleError(f"speed_limit_dropout_prob must lie in [0, 1], got {self.speed_limit_dropout_prob!r}")


NO_AUGMENTATION = AugmentConfig()
# Perturbing half the samples by up to 1.5 m (`heatviz train M2d --perturb 0.5 --perturb-lateral-m
# 1.5`) was measured and not kept: M2d steered back a little more often (benchmarks/recovery.py:
# 41% -> 45% of shifted starts) and passed more perturbed starts (74% -> 79%), but drifted out of
# the overtaking lane in slowlead scenes (paper-50 FLEX 16 -> 14/18, 60 fresh scenes 51 -> 49).
METHOD_AUGMENTATION = AugmentConfig(turn_balance=True, rotation_max_rad=float(np.pi / 6), perturb_prob=0.1)


@dataclass(frozen=True)
class SceneRef:
    family: Family
    seed: int

    def __post_init__(self) -> None:
        if self.seed not in TRAIN_SEEDS:
            raise SampleError(f"training scenes must use seeds {TRAIN_SEEDS.start}-{TRAIN_SEEDS.stop - 1} "
                              f"(disjoint from the evaluation suites), got {self.seed}")

    @property
    def id(self) -> str:
        return scene_id(self.family, self.seed)


def scene_refs(first_seed: int, count: int) -> tuple[SceneRef, ...]:
    """`count` scenes from `first_seed` on, families cycling in Family order."""
    families = tuple(Family)
    return tuple(SceneRef(families[i % len(families)], first_seed + i) for i in range(count))


@dataclass(frozen=True)
class SampleSpec:
    """What each sample holds: the raster, the heatmap target (None: no heatmap), the steps
    FIRST_STEP, FIRST_STEP + step_stride, ... that keep a 2 s future, augmentation and its seed."""

    raster: RasterConfig = field(default_factory=RasterConfig)
    target: TargetConfig | None = None
    augment: AugmentConfig = NO_AUGMENTATION
    step_stride: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.step_stride, int) or self.step_stride < 1:
            raise SampleError(f"step_stride must be a positive integer, got {self.step_stride!r}")

    def steps(self, num_steps: int) -> np.ndarray:
        return np.arange(FIRST_STEP, num_steps - NUM_WAYPOINTS, self.step_stride)


# --- augmentation ----------------------------------------------------------------------------------


def turn_class(scene: Scene, t: int) -> int:
    """The logged heading change over the 2 s horizon: LEFT beyond +0.4 rad, RIGHT below -0.4."""
    change = float(wrap_angle(scene.ego.yaw[t + NUM_WAYPOINTS] - scene.ego.yaw[t]))
    return TurnClass.LEFT if change > TURN_THRESHOLD_RAD else TurnClass.RIGHT if change < -TURN_THRESHOLD_RAD \
        else TurnClass.STRAIGHT


def perturb_pose(current: np.ndarray, future: np.ndarray, history: np.ndarray, lateral_m: float,
                 heading_rad: float, history_rule: HistoryRule = HistoryRule.FADE,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """ChauffeurNet-style perturbation. current (3,), future (20, 3) and history (H, 3) world
    poses (history row k = k + 1 steps ago). The current pose moves `lateral_m` to its left and
    turns by `heading_rad`, its past by `history_rule` (planner_core.simulation.perturb.shift_ego;
    FADE: the ego has just drifted off its log); the future becomes a cubic Hermite curve from there to the fixed
    last logged pose (tangents along both headings, scaled by the chord), sampled at the log's
    own fractions of travelled distance (so the speed profile is kept), headings along the
    curve. Returns (current, future, history) perturbed, or None when the ego travels less than
    MIN_PERTURB_TRAVEL_M in the 2 s."""
    path = np.concatenate([current[None, :2], future[:, :2]])
    travelled = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    if travelled[-1] < MIN_PERTURB_TRAVEL_M:
        return None
    moved = shift_ego(EgoState(float(current[0]), float(current[1]), float(current[2]), 0.0, np.asarray(history),
                               np.ones(len(history), bool)), lateral_m, heading_rad, history_rule)
    start, start_yaw = np.array([moved.x, moved.y]), moved.yaw
    end, end_yaw = future[-1, :2], future[-1, 2]
    chord = float(np.hypot(*(end - start)))
    m0 = chord * np.array([np.cos(start_yaw), np.sin(start_yaw)])
    m1 = chord * np.array([np.cos(end_yaw), np.sin(end_yaw)])
    u = (travelled[1:] / travelled[-1])[:, None]  # (20, 1)
    xy = (2 * u**3 - 3 * u**2 + 1) * start + (u**3 - 2 * u**2 + u) * m0 + (-2 * u**3 + 3 * u**2) * end \
        + (u**3 - u**2) * m1
    d = (6 * u**2 - 6 * u) * start + (3 * u**2 - 4 * u + 1) * m0 + (-6 * u**2 + 6 * u) * end + (3 * u**2 - 2 * u) * m1
    new_future = np.concatenate([xy, np.arctan2(d[:, 1], d[:, 0])[:, None]], -1)
    new_future[-1] = future[-1]
    return np.array([moved.x, moved.y, moved.yaw]), new_future, moved.history


def _speed_factor(aug: AugmentConfig, rng: np.random.Generator) -> float | None:
    """The speed perturbation's factor for one sample (above 1 faster, below 1 slower), or None."""
    if not (aug.speedup_prob or aug.slowdown_prob):
        return None
    share = rng.random()
    if share < aug.speedup_prob:
        return float(rng.uniform(1.0, aug.speedup_max))
    if share < aug.speedup_prob + aug.slowdown_prob:
        return float(rng.uniform(aug.slowdown_min, 1.0))
    return None


def _rolled_in(scene: Scene, t: int, future: np.ndarray, ego: EgoState, speed: float,
               decel: float) -> tuple[EgoState, np.ndarray] | None:
    """The standing ego at step t rolled in (speedup.roll_in), or None where it is not standing or
    its moved box would overlap an agent's at t."""
    log = scene.ego
    track = np.stack([log.x[:t + 1], log.y[:t + 1], log.yaw[:t + 1]], -1)
    rolled = roll_in(track, future, len(ego.history), speed, decel, scene.dt)
    if rolled is None:
        return None
    current, history, future = rolled
    agents = scene.agents
    valid = agents.valid[t]
    if valid.any():
        theirs = box_corners(agents.x[t, valid], agents.y[t, valid], agents.yaw[t, valid], agents.length[t, valid],
                             agents.width[t, valid])
        if boxes_overlap(box_corners(*current, log.length, log.width)[None], theirs).any():
            return None
    return EgoState(float(current[0]), float(current[1]), float(current[2]), speed, history, ego.history_valid), future


# --- rendering --------------------------------------------------------------------------------------


def render_scene(ref: SceneRef, spec: SampleSpec, scene: Scene | None = None) -> dict[str, np.ndarray]:
    """The samples of one scene: arrays with a leading sample axis (see SampleSet for fields).
    Deterministic in (ref, spec)."""
    from planner_core.sources import load_scene

    scene = load_scene(ref.id) if scene is None else scene
    steps = spec.steps(scene.num_steps)
    rng = np.random.default_rng([spec.seed, list(Family).index(ref.family), ref.seed])
    rasterizer = Rasterizer(scene, spec.raster)
    builder = TargetBuilder(scene) if spec.target is not None else None
    aug = spec.augment
    out: dict[str, list] = {k: [] for k in ("raster", "heatmap", "waypoints", "goal_px", "speed", "rotation",
                                            "turn", "interaction", "overtake", "red_light", "perturbed", "t")}
    for t in steps:
        t = int(t)
        ego = EgoState.from_log(scene.ego, t, spec.raster.history_steps)
        future, _ = log_future_world(scene, t)
        rotation = float(rng.uniform(-aug.rotation_max_rad, aug.rotation_max_rad)) if aug.rotation_max_rad else 0.0
        perturbed = False
        if aug.perturb_prob and rng.random() < aug.perturb_prob:
            lateral = rng.uniform(-aug.perturb_lateral_m, aug.perturb_lateral_m)
            heading = rng.uniform(-aug.perturb_heading_rad, aug.perturb_heading_rad)
            moved = perturb_pose(np.array(ego.pose), future, ego.history, lateral, heading, aug.perturb_history)
            if moved is not None:
                current, future, history = moved
                ego = EgoState(float(current[0]), float(current[1]), float(current[2]), ego.speed, history,
                               ego.history_valid)
                perturbed = True
        factor = _speed_factor(aug, rng)
        if factor is not None:
            retimed = speed_up(np.array(ego.pose), ego.history, future, ego.speed, factor, scene.dt)
            if retimed is not None and ego.history_valid.all():
                history, future, speed = retimed
                ego = EgoState(ego.x, ego.y, ego.yaw, speed, history, ego.history_valid)
                perturbed = True
        if aug.roll_in_prob and not perturbed and ego.history_valid.all() and rng.random() < aug.roll_in_prob:
            rolled = _rolled_in(scene, t, future, ego, float(rng.uniform(*ROLL_IN_SPEED_MPS)),
                                float(rng.uniform(*ROLL_IN_DECEL_MPS2)))
            if rolled is not None:
                ego, future = rolled
                perturbed = True
        if aug.history_dropout_prob and rng.random() < aug.history_dropout_prob:
            ego = dataclasses.replace(ego, history_valid=np.zeros_like(ego.history_valid))
        raster = rasterizer.rasterize(t, ego, rotation)
        if spec.raster.speed_limit and aug.speed_limit_dropout_prob and rng.random() < aug.speed_limit_dropout_prob:
            raster.data[raster.channel_names.index(SPEED_LIMIT_CHANNEL)] = 0
        frame = raster.frame
        out["raster"].append(raster.data)
        out["waypoints"].append(world_poses_to_ego((ego.x, ego.y, frame.frame_yaw), future).astype(np.float32))
        out["goal_px"].append(frame.world_to_pixel(future[-1, :2]).astype(np.float32))
        out["speed"].append(np.float32(ego.speed))
        out["rotation"].append(np.float32(rotation))
        out["turn"].append(np.int8(turn_class(scene, t)))
        out["interaction"].append(is_interaction(scene, t))
        out["overtake"].append(is_overtake(scene, t))
        out["red_light"].append(is_red_light(scene, t))
        out["perturbed"].append(perturbed)
        out["t"].append(np.int16(t))
        if builder is not None:
            road = None if scene.map.is_empty else road_mask_of(raster)
            out["heatmap"].append(builder.build(t, frame, road, spec.target).heatmap)
    arrays = {k: np.stack(v) for k, v in out.items() if v}
    arrays["scene"] = np.full(len(steps), ref.seed, np.int32)
    return arrays


# --- the cache and the sample set ------------------------------------------------------------------


FIELDS = ("raster", "heatmap", "waypoints", "goal_px", "speed", "rotation", "turn", "interaction", "overtake",
          "red_light", "perturbed", "t", "scene")


# Augmentations added after caches existed, by the share that switches each on: while it is 0
# its fields stay out of the cache key, so caches rendered before them stay valid.
_LATER_AUGMENTATIONS = {
    "speedup_prob": ("speedup_prob", "speedup_max"),
    "slowdown_prob": ("slowdown_prob", "slowdown_min"),
    "roll_in_prob": ("roll_in_prob",),
    "history_dropout_prob": ("history_dropout_prob",),
    "speed_limit_dropout_prob": ("speed_limit_dropout_prob",),
}


def _spec_json(spec: SampleSpec, refs: tuple[SceneRef, ...]) -> str:
    spec_value = to_json_value(spec)
    for option in ("speed_limit", "ego_speed"):  # raster options added after caches existed, as above
        if not getattr(spec.raster, option):
            del spec_value["raster"][option]
    for switch, names in _LATER_AUGMENTATIONS.items():
        if not getattr(spec.augment, switch):
            for name in names:
                del spec_value["augment"][name]
    return json.dumps({"version": CACHE_VERSION, "spec": spec_value,
                       "scenes": [r.id for r in refs]}, sort_keys=True)


def cache_key(spec: SampleSpec, refs: tuple[SceneRef, ...]) -> str:
    return hashlib.sha256(_spec_json(spec, refs).encode()).hexdigest()[:20]


@dataclass(frozen=True)
class SampleSet:
    """Samples as arrays (memory-mapped when they come from the cache), N along axis 0:
    raster (N, C, H, W) uint8; heatmap (N, H, W) float32 or None; waypoints (N, 20, 3) float32
    in raster metres; goal_px (N, 2) float32 (row, col) of the logged goal; speed (N,),
    rotation (N,) float32; turn (N,) int8 (TurnClass); interaction, overtake, red_light (N,) bool
    (the logged frame's hard cases, planner_core.training.hard_cases); perturbed (N,) bool (a
    pose or a speed perturbation); t (N,) int16 the scene step; scene (N,) int32 the scene seed."""

    spec: SampleSpec
    refs: tuple[SceneRef, ...]
    raster: np.ndarray
    heatmap: np.ndarray | None
    waypoints: np.ndarray
    goal_px: np.ndarray
    speed: np.ndarray
    rotation: np.ndarray
    turn: np.ndarray
    interaction: np.ndarray
    overtake: np.ndarray
    red_light: np.ndarray
    perturbed: np.ndarray
    t: np.ndarray
    scene: np.ndarray

    def __len__(self) -> int:
        return len(self.raster)

    @property
    def channel_names(self) -> tuple[str, ...]:
        return channel_names(self.spec.raster)

    def turn_counts(self) -> np.ndarray:
        """(3,) samples per TurnClass."""
        return np.bincount(self.turn.astype(np.int64), minlength=3)


def _build_arrays(refs: tuple[SceneRef, ...], spec: SampleSpec, workers: int, progress: bool):
    from planner_core.runtime.progress import progress_bar

    bar = progress_bar(total=len(refs), desc="rendering samples", unit="scene", disable=not progress)
    if workers <= 1 or len(refs) <= 1:
        for ref in refs:
            yield render_scene(ref, spec)
            bar.update()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # fork: the workers need no torch and the caller's main module is not re-imported
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        with ProcessPoolExecutor(workers, mp_context=mp.get_context(method)) as pool:
            for arrays in pool.map(render_scene, refs, [spec] * len(refs), chunksize=1):
                yield arrays
                bar.update()
    bar.close()


DEFAULT_CACHE_DIR = Path("~/.cache/heatviz/samples")  # heatviz train's sample cache


def build_samples(refs: tuple[SceneRef, ...], spec: SampleSpec, cache_dir: str | os.PathLike | None = None,
                  workers: int = 1, progress: bool = False) -> SampleSet:
    """The samples of `refs` under `spec`: read from the cache under `cache_dir` when it holds
    them, else rendered (in `workers` processes) and, with a cache_dir, written there first.
    Without a cache_dir the samples are rendered into memory."""
    if not refs:
        raise SampleError("no scenes to draw samples from")
    if cache_dir is None:
        parts = list(_build_arrays(refs, spec, workers, progress))
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        return _sample_set(spec, refs, arrays)
    folder = Path(cache_dir).expanduser() / cache_key(spec, refs)
    if not (folder / "manifest.json").is_file():
        _write_cache(folder, refs, spec, workers, progress)
    return load_cache(folder, spec, refs)


def _sample_set(spec: SampleSpec, refs: tuple[SceneRef, ...], arrays: dict[str, np.ndarray]) -> SampleSet:
    return SampleSet(spec=spec, refs=refs, **{k: arrays.get(k) for k in FIELDS})


def raster_key(spec: SampleSpec, refs: tuple[SceneRef, ...]) -> str:
    """What the rasters of a cache depend on: everything but the target configuration."""
    return cache_key(dataclasses.replace(spec, target=None), refs)


def _raster_key_of_manifest(manifest: dict) -> str:
    """raster_key of the spec a cache manifest records (its "key" is the full spec's JSON)."""
    key = json.loads(manifest["key"])
    key["spec"]["target"] = None
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def _cache_with_same_rasters(cache_dir: Path, key: str) -> Path | None:
    """A complete cache folder under `cache_dir` whose rasters are those of raster key `key`."""
    for manifest_path in sorted(cache_dir.glob("*/manifest.json")):
        try:
            manifest = json.loads(manifest_path.read_text())
            if _raster_key_of_manifest(manifest) == key and (manifest_path.parent / "raster.npy").is_file():
                return manifest_path.parent
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return None


def _write_cache(folder: Path, refs: tuple[SceneRef, ...], spec: SampleSpec, workers: int, progress: bool) -> None:
    """Render and store the samples. Models whose specs differ only in their target (M0, M1
    and M2d; M2a-M2c) get identical rasters, by far the largest array: when a cache of the same
    rasters exists, its raster.npy is hard-linked instead of written again."""
    tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shared = _cache_with_same_rasters(folder.parent, raster_key(spec, refs))
    chunks: dict[str, list[Path]] = {}
    for i, arrays in enumerate(_build_arrays(refs, spec, workers, progress)):
        if shared is not None:
            arrays.pop("raster")
        for k, v in arrays.items():  # one small file per scene and field, joined below
            p = tmp / f"{k}.{i:05d}.npy"
            np.save(p, v, allow_pickle=False)
            chunks.setdefault(k, []).append(p)
    counts = {}
    for k, paths in chunks.items():
        parts = [np.load(p, mmap_mode="r", allow_pickle=False) for p in paths]
        total = sum(len(a) for a in parts)
        out = np.lib.format.open_memmap(tmp / f"{k}.npy", mode="w+", dtype=parts[0].dtype,
                                        shape=(total,) + parts[0].shape[1:])
        start = 0
        for a in parts:
            out[start:start + len(a)] = a
            start += len(a)
        out.flush()
        del out, parts
        for p in paths:
            p.unlink()
        counts[k] = total
    if shared is not None:
        try:
            os.link(shared / "raster.npy", tmp / "raster.npy")
        except OSError:  # no hard links here (another file system): copy
            shutil.copyfile(shared / "raster.npy", tmp / "raster.npy")
        counts["raster"] = counts["t"]
    (tmp / "manifest.json").write_text(json.dumps({"key": _spec_json(spec, refs), "counts": counts}))
    try:
        os.replace(tmp, folder)
    except OSError:  # another process finished the same cache first
        shutil.rmtree(tmp, ignore_errors=True)


def load_cache(folder: Path, spec: SampleSpec, refs: tuple[SceneRef, ...]) -> SampleSet:
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
        if manifest["key"] != _spec_json(spec, refs):
            raise SampleError(f"sample cache {folder} was built for another specification; delete it")
        arrays = {k: np.load(folder / f"{k}.npy", mmap_mode="r", allow_pickle=False) for k in manifest["counts"]}
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as e:
        if isinstance(e, SampleError):
            raise
        raise SampleError(f"sample cache {folder} is incomplete or damaged ({' '.join(str(e).split())}); "
                          "delete it to rebuild") from None
    return _sample_set(spec, refs, arrays)


def with_spec(spec: SampleSpec, **changes) -> SampleSpec:
    return dataclasses.replace(spec, **changes)
