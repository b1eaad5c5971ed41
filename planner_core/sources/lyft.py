"""Lyft Level 5 logs in L5Kit's zarr layout: `lyft:<path to .zarr>#<scene index>`.

A store holds four arrays of structured rows (zarr v2; zarr 3 cannot decode their sub-array
fields, so this reads them with zarr 2.18):
- `scenes`: frame_index_interval [start, stop), host, start/end time;
- `frames`: timestamp (ns), agent_index_interval, traffic_light_faces_index_interval, the ego's
  translation (3,) and rotation matrix (3, 3) in the world frame;
- `agents`: centroid (2,), extent (length, width, height), yaw, velocity (2,), track_id and
  label_probabilities (17,) over the labels listed in the store's attributes;
- `traffic_light_faces`: face_id, traffic_light_id, status (active, inactive, unknown).

A scene's agents are filtered as L5Kit filters them (`agent_label_filter`: rows whose labels are
not likely enough a known class, mostly UNKNOWN perception clutter, are dropped) and become
tracks by track id, valid where a frame lists a kept row; each track takes the kind of the label
with the most probability mass over its kept rows. The scene's notes and `agent_filter` say how
many tracks and rows were kept and dropped. The ego comes from the frames
(yaw from the rotation matrix, speed from the positions, localisation noise smoothed: see
real_log.smoothed_ego_path) with L5Kit's ego box. The semantic map
is a separate file (`semantic_map.pb`) that these stores do not carry: without it the scene has
no lanes, drivable area or route, and traffic-light faces cannot be tied to colours or lanes, so
the light columns stay UNKNOWN; the scene's notes say so.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner_core.metrics import LOG_DIVERGENCE_M, LOG_DIVERGENCE_S
from planner_core.sources.real_log import (
    LOG_DT_S,
    AgentObservations,
    check_10hz,
    check_plausible_motion,
    existing_path,
    first_appearance_columns,
    reading,
    require,
    smoothed_ego_path,
    speed_along,
    track_velocities,
)
from planner_core.sources.scene_ids import LYFT_AGENT_THRESHOLD, SceneIdError, check_agent_threshold
from planner_core.world.scene import AgentFilter, AgentKind, EgoTrack, LightState, MapData, Scene

SOURCE = "lyft"
EGO_LENGTH_M = 4.869  # L5Kit's EGO_EXTENT_LENGTH
EGO_WIDTH_M = 1.852  # L5Kit's EGO_EXTENT_WIDTH
ARRAYS = ("scenes", "frames", "agents", "traffic_light_faces")
LABELS = (  # L5Kit's PERCEPTION_LABELS, the order of label_probabilities
    "PERCEPTION_LABEL_NOT_SET", "PERCEPTION_LABEL_UNKNOWN", "PERCEPTION_LABEL_DONTCARE", "PERCEPTION_LABEL_CAR",
    "PERCEPTION_LABEL_VAN", "PERCEPTION_LABEL_TRAM", "PERCEPTION_LABEL_BUS", "PERCEPTION_LABEL_TRUCK",
    "PERCEPTION_LABEL_EMERGENCY_VEHICLE", "PERCEPTION_LABEL_OTHER_VEHICLE", "PERCEPTION_LABEL_BICYCLE",
    "PERCEPTION_LABEL_MOTORCYCLE", "PERCEPTION_LABEL_CYCLIST", "PERCEPTION_LABEL_MOTORCYCLIST",
    "PERCEPTION_LABEL_PEDESTRIAN", "PERCEPTION_LABEL_ANIMAL", "AVRESEARCH_LABEL_DONTCARE",
)
LABEL_KINDS = {
    **{f"PERCEPTION_LABEL_{name}": AgentKind.VEHICLE
       for name in ("CAR", "VAN", "TRAM", "BUS", "TRUCK", "EMERGENCY_VEHICLE", "OTHER_VEHICLE")},
    **{f"PERCEPTION_LABEL_{name}": AgentKind.CYCLIST for name in ("BICYCLE", "MOTORCYCLE", "CYCLIST", "MOTORCYCLIST")},
    "PERCEPTION_LABEL_PEDESTRIAN": AgentKind.PEDESTRIAN,
}  # every other label (not set, unknown, don't care, animal) is AgentKind.UNKNOWN
# L5Kit's PERCEPTION_LABELS_TO_KEEP (l5kit/data/filter.py): the labels of agents of some sort
KEPT_LABELS = tuple(f"PERCEPTION_LABEL_{name}" for name in (
    "CAR", "VAN", "TRAM", "BUS", "TRUCK", "EMERGENCY_VEHICLE", "OTHER_VEHICLE", "BICYCLE", "MOTORCYCLE", "CYCLIST",
    "MOTORCYCLIST", "PEDESTRIAN", "ANIMAL"))
FILTER_RULE = ("L5Kit's filter_agents_by_labels: an agent row is kept where its label probabilities summed over "
               "CAR..ANIMAL exceed the threshold")
MAX_COORD_M = 1e6  # world coordinates beyond this are corrupt, not a city
MAX_EXTENT_M = 100.0
NO_MAP_NOTE = ("no semantic map in this Lyft store: map channels (drivable area, lanes, crosswalks, lights, route) "
               "are empty, and off-road and route metrics are unavailable (NaN); more than "
               f"{LOG_DIVERGENCE_M:g} m from the logged ego for over {LOG_DIVERGENCE_S:g} s (diverged_from_log) fails "
               "the scene instead")
NO_LIGHTS_NOTE = ("traffic-light faces are read but not drawn: their colours and the lanes they control are in the "
                  "semantic map, so light states are UNKNOWN")


class FaceStatus:
    """Columns of traffic_light_face_status, as in L5Kit's TL_FACE_LABELS."""

    ACTIVE, INACTIVE, UNKNOWN = 0, 1, 2


@dataclass(frozen=True)
class LyftSceneInfo:
    """One scene of a store: its index, frame count, host (the car) and times in ns."""

    index: int
    num_frames: int
    host: str
    start_time_ns: int
    end_time_ns: int


@dataclass(frozen=True)
class TrafficLightFaces:
    """The traffic-light faces seen in a scene: face and light ids (F,), and per frame which
    faces are listed (`seen` (T, F) bool) and active (`active` (T, F) bool)."""

    face_ids: tuple[str, ...]
    light_ids: tuple[str, ...]
    seen: np.ndarray
    active: np.ndarray


def parse_lyft_id(rest: str) -> tuple[Path, int]:
    """'<path>#<index>' or '<path>' (index 0) -> (path, index)."""
    path, sep, index = rest.rpartition("#")
    if not sep:
        path, index = rest, "0"
    if not path:
        raise SceneIdError(f"scene id 'lyft:{rest}' names no .zarr path; expected lyft:<path to .zarr>#<scene index>")
    if not index.isdigit():
        raise SceneIdError(f"scene id 'lyft:{rest}': scene index {index!r} is not a whole number >= 0")
    return Path(path).expanduser(), int(index)


def _open(path: Path):
    import zarr  # zarr 2.18: the only version that decodes these structured dtypes

    require(path.is_dir(), path, "an L5Kit zarr store (a folder holding scenes, frames, agents, traffic_light_faces)")
    with reading(path, "a zarr v2 group"):
        group = zarr.open_group(str(path), mode="r")
        present = set(group.array_keys())
    missing = [name for name in ARRAYS if name not in present]
    require(not missing, path, f"the L5Kit arrays {', '.join(ARRAYS)}; missing {', '.join(missing)}")
    for name in ARRAYS:
        _check_codecs(group, path / name, name)
    return group


# Codecs that only decompress bytes. Any other (numcodecs' Pickle, JSON, MsgPack object codecs)
# decodes objects, and Pickle runs whatever code a crafted chunk holds: refused before any read.
SAFE_CODECS = frozenset({"blosc", "zstd", "lz4", "zlib", "gzip", "bz2", "lzma"})


def _check_codecs(group, where: Path, name: str) -> None:
    with reading(where, "the array's metadata (.zarray)"):
        array = group[name]
        codecs = ([array.compressor] if array.compressor is not None else []) + list(array.filters or [])
        ids = [codec.codec_id for codec in codecs]
        has_objects = array.dtype.hasobject
    unsafe = [i for i in ids if i not in SAFE_CODECS]
    require(not unsafe and not has_objects, where,
            f"plain numeric rows compressed with {', '.join(sorted(SAFE_CODECS))}; got "
            + (f"codec {unsafe[0]!r}" if unsafe else "an object dtype") + " (refused: it could run code)")


MAX_READ_BYTES = 1 << 29  # one read of one array (a scene's rows are a few MB); more is a corrupt header


def _rows(group, path: Path, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
    """Rows [start, stop) of array `name`, decoded: a 1-D array of structured rows."""
    with reading(path / name, f"rows {start}:{'' if stop is None else stop} of the {name} array"):
        array = group[name]
        require(len(array.shape) == 1 and array.dtype.names is not None, path / name,
                f"a 1-D array of structured rows, got shape {array.shape} of {array.dtype}")
        stop = array.shape[0] if stop is None else stop
        require(0 <= start <= stop <= array.shape[0], path / name,
                f"rows {start}:{stop} within its {array.shape[0]} rows")
        chunk_bytes = math.prod(array.chunks) * array.dtype.itemsize
        require((stop - start) * array.dtype.itemsize <= MAX_READ_BYTES and chunk_bytes <= MAX_READ_BYTES,
                path / name, f"rows and chunks of at most {MAX_READ_BYTES >> 20} MiB")
        _check_blosc_chunks(array, path / name, start, stop)
        rows = array[start:stop]
    require(rows.shape == (stop - start,), path / name, f"{stop - start} rows, decoded {rows.shape}")
    return rows


BLOSC_HEADER = struct.Struct("<BBBBIII")  # version, codec version, flags, typesize, nbytes, blocksize, cbytes


def _check_blosc_chunks(array, where: Path, start: int, stop: int) -> None:
    """The blosc chunks holding rows [start, stop) have headers that agree with their file sizes
    and the array's chunk size. c-blosc trusts the header's compressed size and reads past the end
    of a chunk whose header claims more (a segmentation fault, not an exception): checked first."""
    if array.compressor is None or array.compressor.codec_id != "blosc" or stop <= start:
        return
    rows_per_chunk = array.chunks[0]
    expected = rows_per_chunk * array.dtype.itemsize
    for i in range(start // rows_per_chunk, -(-stop // rows_per_chunk)):
        key = f"{array.path}/{i}" if array.path else str(i)
        if key not in array.store:
            continue  # a missing chunk reads as the fill value; the values are checked later
        data = array.store[key]
        require(len(data) >= BLOSC_HEADER.size, where / str(i), "a blosc chunk (a 16-byte header at least)")
        _, _, _, _, nbytes, blocksize, cbytes = BLOSC_HEADER.unpack_from(data)
        require(cbytes == len(data) and nbytes == expected and 0 < blocksize <= nbytes, where / str(i),
                f"a blosc chunk of {expected} bytes whose header matches its file of {len(data)} bytes "
                f"(header: {nbytes} bytes in {cbytes}, blocks of {blocksize})")


TEXT = "text"


def _fields(rows: np.ndarray, path: Path, spec: dict[str, tuple[int, ...] | str]) -> None:
    """The rows have each field of `spec`: numbers of that sub-shape, or TEXT (strings)."""
    got = rows.dtype.fields or {}
    missing = [n for n in spec if n not in got]
    require(not missing, path, f"fields {', '.join(spec)}; missing {', '.join(missing)}")
    for name, shape in spec.items():
        dtype = got[name][0]
        if shape == TEXT:
            require(dtype.kind in "US", path, f"field {name} as text, got {dtype}")
        else:
            require(dtype.base.kind in "iuf" and dtype.shape == shape, path,
                    f"field {name} as numbers of shape {shape}, got {dtype}")


def _scenes(group, path: Path) -> np.ndarray:
    scenes = _rows(group, path, "scenes")
    _fields(scenes, path / "scenes", {"frame_index_interval": (2,), "host": TEXT, "start_time": (), "end_time": ()})
    with reading(path / "frames", "the frames array's metadata"):
        shape = group["frames"].shape
    require(len(shape) == 1 and isinstance(shape[0], int), path / "frames", f"a 1-D array, got shape {shape}")
    frames_len = shape[0]
    iv = scenes["frame_index_interval"]
    require(bool(((iv[:, 0] >= 0) & (iv[:, 0] < iv[:, 1]) & (iv[:, 1] <= frames_len)).all()), path / "scenes",
            f"frame intervals within the {frames_len} frames")
    return scenes


def list_scenes(path: Path) -> tuple[LyftSceneInfo, ...]:
    """Every scene of the store at `path`."""
    path = Path(path)
    scenes = _scenes(_open(path), path)
    return tuple(LyftSceneInfo(i, int(s["frame_index_interval"][1] - s["frame_index_interval"][0]), str(s["host"]),
                               int(s["start_time"]), int(s["end_time"])) for i, s in enumerate(scenes))


def _frames(group, path: Path, index: int) -> tuple[np.ndarray, int]:
    scenes = _scenes(group, path)
    if not 0 <= index < len(scenes):
        raise SceneIdError(f"scene index {index} is out of range: {path} has {len(scenes)} scene(s), "
                           f"valid indices 0..{len(scenes) - 1}")
    f0, f1 = (int(v) for v in scenes[index]["frame_index_interval"])
    frames = _rows(group, path, "frames", f0, f1)
    where = path / "frames"
    _fields(frames, where, {"timestamp": (), "agent_index_interval": (2,), "traffic_light_faces_index_interval": (2,),
                            "ego_translation": (3,), "ego_rotation": (3, 3)})
    check_10hz(frames["timestamp"].astype(np.float64) * 1e-9, where)
    for name in ("agent_index_interval", "traffic_light_faces_index_interval"):
        iv = frames[name]
        require(bool((iv[:, 0] <= iv[:, 1]).all() and (iv[1:, 0] == iv[:-1, 1]).all()), where,
                f"{name} to run contiguously from frame to frame")
    t, r = frames["ego_translation"], frames["ego_rotation"]
    require(bool(np.isfinite(t).all() and (np.abs(t) < MAX_COORD_M).all()), where, "finite ego translations")
    orthonormal = np.abs(np.einsum("tij,tkj->tik", r, r) - np.eye(3)).max() if len(r) else 0.0
    require(bool(np.isfinite(r).all()) and orthonormal < 1e-3, where, "ego rotations that are rotation matrices")
    return frames, index


def _labels(group, path: Path) -> tuple[str, ...]:
    with reading(path / ".zattrs", "the store's attributes"):
        labels = tuple(group.attrs.get("labels", LABELS))
    require(len(labels) == len(LABELS) and all(isinstance(label, str) for label in labels), path / ".zattrs",
            f"{len(LABELS)} agent labels as text, got {len(labels)}")
    missing = [name for name in KEPT_LABELS if name not in labels]
    require(not missing, path / ".zattrs",
            f"agent labels including {', '.join(KEPT_LABELS)}; missing {', '.join(missing)}")
    return labels


def agent_label_filter(probabilities: np.ndarray, labels: tuple[str, ...], threshold: float) -> np.ndarray:
    """(R,) bool: the rows L5Kit keeps (filter_agents_by_labels), those whose label probabilities
    (R, len(labels)) summed over KEPT_LABELS exceed `threshold` (strictly; a negative one keeps
    every row)."""
    columns = [labels.index(name) for name in KEPT_LABELS]
    return probabilities[:, columns].sum(1) > threshold


def filter_note(summary: AgentFilter, kept_per_frame: np.ndarray, all_per_frame: np.ndarray) -> str:
    """One line saying what the label filter kept: tracks, rows, and agents a frame (T,)."""
    def spread(counts: np.ndarray) -> str:
        return f"{counts.min()}-{counts.max()} (median {np.median(counts):g})"

    return (f"agents filtered as L5Kit does (label probability of a known class > {summary.threshold:g}; "
            f"--agent-threshold -1 keeps all): kept {summary.tracks_kept} of "
            f"{summary.tracks_kept + summary.tracks_dropped} tracks, dropped {summary.tracks_dropped}; kept "
            f"{summary.rows_kept} of {summary.rows_kept + summary.rows_dropped} rows, {spread(kept_per_frame)} agents "
            f"a frame of {spread(all_per_frame)}")


def _agents(group, path: Path, frames: np.ndarray,
            threshold: float) -> tuple[AgentObservations, np.ndarray, np.ndarray, AgentFilter, str]:
    """The scene's agent rows that pass the label filter at `threshold`, each track's kind (N,)
    int8 and track ids (N,) int64, what the filter kept and the note that says so."""
    iv = frames["agent_index_interval"]
    a0, a1 = int(iv[0, 0]), int(iv[-1, 1])
    rows = _rows(group, path, "agents", a0, a1)
    where = path / "agents"
    _fields(rows, where, {"centroid": (2,), "extent": (3,), "yaw": (), "velocity": (2,), "track_id": (),
                          "label_probabilities": (len(LABELS),)})
    c, e, yaw, vel, probs = (rows[n].astype(np.float64) for n in ("centroid", "extent", "yaw", "velocity",
                                                                   "label_probabilities"))
    require(bool(np.isfinite(c).all() and (np.abs(c) < MAX_COORD_M).all()), where, "finite agent centroids")
    require(bool(np.isfinite(e).all() and (e >= 0).all() and (e < MAX_EXTENT_M).all()), where,
            f"agent extents in [0, {MAX_EXTENT_M:g}) m")
    require(bool(np.isfinite(yaw).all() and np.isfinite(vel).all()), where, "finite agent yaws and velocities")
    require(probs.shape[1:] == (len(LABELS),) and bool(((probs >= 0) & (probs <= 1 + 1e-6)).all())
            and bool((np.abs(probs.sum(1) - 1.0) < 1e-3).all()), where,
            f"{len(LABELS)} label probabilities in [0, 1] summing to 1 per agent")
    step = np.repeat(np.arange(len(frames)), iv[:, 1] - iv[:, 0])
    labels = _labels(group, path)
    keep = agent_label_filter(probs, labels, threshold)
    all_ids = rows["track_id"].astype(np.int64)
    track_ids, column = first_appearance_columns(all_ids[keep])
    n = len(track_ids)
    mass = np.zeros((n, len(LABELS)))
    np.add.at(mass, column, probs[keep])
    kinds = np.array([LABEL_KINDS.get(name, AgentKind.UNKNOWN) for name in labels], np.int8)
    agent_rows = AgentObservations(step=step[keep], column=column, x=c[keep, 0], y=c[keep, 1], yaw=yaw[keep], vx=vel[keep, 0],
                           vy=vel[keep, 1], length=e[keep, 0], width=e[keep, 1])
    summary = AgentFilter(FILTER_RULE, float(threshold), n, len(np.unique(all_ids)) - n, int(keep.sum()),
                          int((~keep).sum()))
    per_frame = np.bincount(step[keep], minlength=len(frames)), iv[:, 1] - iv[:, 0]
    return agent_rows, kinds[mass.argmax(1)], track_ids, summary, filter_note(summary, *per_frame)


def _faces(group, path: Path, frames: np.ndarray) -> TrafficLightFaces:
    iv = frames["traffic_light_faces_index_interval"]
    rows = _rows(group, path, "traffic_light_faces", int(iv[0, 0]), int(iv[-1, 1]))
    where = path / "traffic_light_faces"
    _fields(rows, where, {"face_id": TEXT, "traffic_light_id": TEXT, "traffic_light_face_status": (3,)})
    status = rows["traffic_light_face_status"].astype(np.float64)
    require(status.shape[1:] == (3,) and bool(np.isfinite(status).all() and (np.abs(status.sum(1) - 1.0) < 1e-3).all()),
            where, "3 status values (active, inactive, unknown) summing to 1 per face")
    require(bool((rows["face_id"] != "").all() and (rows["traffic_light_id"] != "").all()), where,
            "a face id and a traffic light id on every face")
    step = np.repeat(np.arange(len(frames)), iv[:, 1] - iv[:, 0])
    face_ids, column = first_appearance_columns(rows["face_id"].astype(str))
    light_of = dict(zip(rows["face_id"].astype(str).tolist(), rows["traffic_light_id"].astype(str).tolist()))
    seen = np.zeros((len(frames), len(face_ids)), bool)
    active = np.zeros_like(seen)
    seen[step, column] = True
    np.logical_or.at(active, (step, column), status.argmax(1) == FaceStatus.ACTIVE)  # a face may be listed twice
    return TrafficLightFaces(tuple(face_ids.tolist()), tuple(light_of[f] for f in face_ids), seen, active)


def read_traffic_light_faces(path: Path, index: int = 0) -> TrafficLightFaces:
    """The traffic-light faces of scene `index` of the store at `path`, and their status per frame."""
    path = Path(path)
    group = _open(path)
    frames, _ = _frames(group, path, index)
    return _faces(group, path, frames)


def ego_yaw(rotation: np.ndarray) -> np.ndarray:
    """Yaw (T,) of rotation matrices (T, 3, 3): the heading of their x axis in the x-y plane."""
    return np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0])


def load_lyft_scene(path: Path, index: int = 0, scene_id: str | None = None,
                    agent_threshold: float = LYFT_AGENT_THRESHOLD) -> Scene:
    """Scene `index` of the store at `path` as a Scene (see the module docstring), its agents
    filtered by label at `agent_threshold` (in [-1, 1]; -1 keeps every agent)."""
    check_agent_threshold(agent_threshold)
    path = Path(path)
    scene_id = scene_id or f"lyft:{path}#{index}"
    existing_path(path, scene_id)
    group = _open(path)
    frames, index = _frames(group, path, index)
    rows, kind, track_ids, agent_filter, filter_line = _agents(group, path, frames, agent_threshold)
    num_steps = len(frames)
    tracks = rows.to_tracks(num_steps, kind, track_ids, path / "agents")
    # many stores leave velocity at exactly (0, 0); those rows take the velocity of the track's motion
    vx, vy = track_velocities(tracks.x, tracks.y, tracks.valid, LOG_DT_S)
    unset = (tracks.vx == 0.0) & (tracks.vy == 0.0)
    tracks = dataclasses.replace(tracks, vx=np.where(unset, vx, tracks.vx), vy=np.where(unset, vy, tracks.vy))
    translation = frames["ego_translation"]
    check_plausible_motion(translation[:, 0], translation[:, 1], np.ones(num_steps, bool), path / "frames", "the ego")
    x, y, yaw = smoothed_ego_path(translation[:, 0], translation[:, 1], ego_yaw(frames["ego_rotation"]))
    ego = EgoTrack(x, y, yaw, speed_along(x, y, LOG_DT_S), EGO_LENGTH_M, EGO_WIDTH_M)
    lights = sorted(set(_faces(group, path, frames).light_ids))  # one UNKNOWN column per light
    light_states = np.full((num_steps, len(lights)), LightState.UNKNOWN, np.int8)
    notes = (NO_MAP_NOTE,) + ((NO_LIGHTS_NOTE,) if lights else ()) + (filter_line,)
    return Scene(scene_id, SOURCE, None, LOG_DT_S, MapData(), tracks, ego, None, light_states, notes, agent_filter)
