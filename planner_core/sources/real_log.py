"""What the real-log adapters (lyft.py, av2.py) share: their error type, the 10 Hz time grid,
and turning per-row observations (one row per agent per frame) into `Tracks`.

Real files break in ways procedural scenes never do (truncated copies, flipped bytes, missing
chunks that a reader silently fills with zeros), so each adapter reads inside `reading(path)`,
which turns whatever the reader library raises into one `LogReadError` line naming the file,
and then checks the decoded values (`require`) before building a Scene from them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner_core.sources.scene_ids import SceneIdError
from planner_core.world.geometry import wrap_angle
from planner_core.world.scene import AgentKind, SceneError, Tracks

LOG_DT_S = 0.1  # every real log here is 10 Hz
STEP_TOLERANCE = 0.25  # a step may differ from LOG_DT_S by this fraction (sensor jitter is ~1%)
MIN_BOX_SIZE_M = 0.05  # boxes smaller than this (tiny detections) are drawn at this size
# A track or the ego moving further than this in one 0.1 s step (200 m/s) is a corrupt value, not
# motion; the real logs here move at most 8.4 m in a step (a Lyft tracking jump).
MAX_STEP_M = 20.0


class LogReadError(SceneIdError, SceneError):
    """A real log that cannot be read: a missing, truncated or corrupt file, or values that
    break its format. The message names the file and what was expected, on one line."""


def one_line(text: object) -> str:
    return " ".join(str(text).split())


def require(condition: bool, path: Path | str, expected: str) -> None:
    """Raise LogReadError('<path>: expected <expected>') unless `condition`."""
    if not condition:
        raise LogReadError(f"{path}: expected {expected}")


@contextlib.contextmanager
def reading(path: Path | str, what: str) -> Iterator[None]:
    """Turn any exception of a reader library inside the block into a LogReadError naming
    `path` and `what` the file should have held."""
    try:
        yield
    except LogReadError:
        raise
    except Exception as err:  # noqa: BLE001 - the boundary: readers raise anything on bad bytes
        detail = one_line(err) or type(err).__name__
        raise LogReadError(f"{path}: cannot read {what} ({type(err).__name__}: {detail[:200]})") from None


def existing_path(path: Path, scene_id: str) -> Path:
    if not path.exists():
        raise SceneIdError(f"scene id {scene_id!r}: {path} does not exist")
    return path


def check_10hz(timestamps_s: np.ndarray, path: Path | str) -> None:
    """Timestamps (T,) seconds must rise by LOG_DT_S (within STEP_TOLERANCE) at every step."""
    require(timestamps_s.ndim == 1 and len(timestamps_s) >= 2, path, "at least 2 frames")
    steps = np.diff(timestamps_s)
    worst = float(np.abs(steps - LOG_DT_S).max()) if len(steps) else 0.0
    require(bool(np.isfinite(steps).all()) and worst <= STEP_TOLERANCE * LOG_DT_S, path,
            f"frames every {LOG_DT_S} s (10 Hz), got steps from {steps.min():.4g} to {steps.max():.4g} s")


def check_plausible_motion(x: np.ndarray, y: np.ndarray, valid: np.ndarray, path: Path | str, what: str) -> None:
    """Positions (T, ...) with validity (T, ...) must not move more than MAX_STEP_M between two
    valid consecutive steps: a flipped bit in a coordinate that stays finite shows up here."""
    both = valid[1:] & valid[:-1]
    step = np.hypot(np.diff(x, axis=0), np.diff(y, axis=0))[both]
    worst = float(step.max()) if step.size else 0.0
    require(worst <= MAX_STEP_M, path, f"{what} moving at most {MAX_STEP_M:g} m per 0.1 s step, got {worst:.1f} m")


def speed_along(x: np.ndarray, y: np.ndarray, dt: float) -> np.ndarray:
    """Speed (T,) of a path (T,) sampled every dt: central differences, one-sided at the ends."""
    if len(x) < 2:
        return np.zeros(len(x))
    return np.hypot(np.gradient(x, dt), np.gradient(y, dt))


def track_velocities(x: np.ndarray, y: np.ndarray, valid: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocities (T, N) of tracks (T, N) from their positions: central differences where both
    neighbouring steps are valid, one-sided where one is, 0 where the track is seen once."""
    vx, vy = np.zeros_like(x), np.zeros_like(y)
    prev = np.zeros_like(valid)
    nxt = np.zeros_like(valid)
    prev[1:] = valid[1:] & valid[:-1]
    nxt[:-1] = valid[:-1] & valid[1:]
    for out, p in ((vx, x), (vy, y)):
        back = np.zeros_like(p)
        fwd = np.zeros_like(p)
        back[1:] = (p[1:] - p[:-1]) / dt
        fwd[:-1] = (p[1:] - p[:-1]) / dt
        both = prev & nxt
        out[both] = 0.5 * (back[both] + fwd[both])
        out[prev & ~nxt] = back[prev & ~nxt]
        out[nxt & ~prev] = fwd[nxt & ~prev]
    return vx, vy


@dataclass(frozen=True)
class AgentObservations:
    """Per-row agent observations of a log, R rows: step (R,) int64 in [0, T), column (R,) int64
    in [0, N) (the track), and x, y, yaw, vx, vy, length, width (R,) float64."""

    step: np.ndarray
    column: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray

    def to_tracks(self, num_steps: int, kind: np.ndarray, track_ids: np.ndarray, path: Path | str) -> Tracks:
        """Tracks (T, N) with validity where a row exists; each (step, track) at most once."""
        n = len(track_ids)
        flat = self.step * n + self.column
        require(len(np.unique(flat)) == len(flat), path, "each track at most once per frame")
        valid = np.zeros((num_steps, n), bool)
        valid[self.step, self.column] = True
        arrays = {}
        for name in Tracks.FLOAT_FIELDS:
            values = np.asarray(getattr(self, name), np.float64)
            if name == "yaw":
                values = wrap_angle(values)
            if name in ("length", "width"):
                values = np.maximum(values, MIN_BOX_SIZE_M)
            grid = np.zeros((num_steps, n))
            grid[self.step, self.column] = values
            arrays[name] = grid
        check_plausible_motion(arrays["x"], arrays["y"], valid, path, "agents")
        return Tracks(**arrays, valid=valid, kind=np.asarray(kind, np.int8), track_ids=np.asarray(track_ids, np.int64))


def first_appearance_columns(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Track keys (R,) (any hashable dtype) -> (unique keys (N,) in order of first appearance,
    column (R,) of each row)."""
    unique, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return unique[order], rank[inverse.reshape(-1)]


def integer_track_ids(names: np.ndarray) -> np.ndarray:
    """(N,) int64 ids for track names: the names themselves where all are non-negative whole
    numbers (Lyft, AV2 scenarios), else 0..N-1 in the given order (AV2 sensor-log uuids)."""
    text = [str(v) for v in names]
    if all(t.isdigit() and len(t) < 19 for t in text):
        ids = np.array([int(t) for t in text], np.int64)
        if len(np.unique(ids)) == len(ids):
            return ids
    return np.arange(len(text), dtype=np.int64)


def majority_kind(column: np.ndarray, row_kind: np.ndarray, num_tracks: int) -> np.ndarray:
    """(N,) int8: each track's most frequent AgentKind over its rows (a track keeps one kind)."""
    counts = np.zeros((num_tracks, len(AgentKind)), np.int64)
    np.add.at(counts, (column, row_kind.astype(np.int64)), 1)
    return counts.argmax(1).astype(np.int8)


EGO_SMOOTHING_STEPS = 5  # 0.5 s


def smoothed(values: np.ndarray, steps: int = EGO_SMOOTHING_STEPS) -> np.ndarray:
    """Centred moving average (T,) over `steps` (odd) samples; the ends are mirrored through the
    end values (point reflection), so the first and last samples stay as they are and a straight
    line stays straight."""
    half = steps // 2
    if half == 0 or len(values) <= half:
        return values.copy()
    padded = np.concatenate([2 * values[0] - values[half:0:-1], values, 2 * values[-1] - values[-2:-half - 2:-1]])
    out = np.convolve(padded, np.ones(steps) / steps, mode="valid")
    out[0], out[-1] = values[0], values[-1]
    return out


def smoothed_ego_path(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A logged ego path (T,) with its localisation noise smoothed out (EGO_SMOOTHING_STEPS).

    Real ego poses jitter by a few centimetres and hundredths of a radian from step to step,
    which at 1 m a step is more curvature change than the simulator's kinematic ego may make
    (sim.KinematicLimits: steering rate, heading slip), so the `log` planner could not retrace
    its own log and drifted into other agents. Smoothing moves no pose by more than about 5 cm
    on the Lyft scene and keeps the first and last poses exactly."""
    return smoothed(x), smoothed(y), wrap_angle(smoothed(np.unwrap(yaw)))
