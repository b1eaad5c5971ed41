"""Where the real driving logs are (docs/design.md, "Real data"): `$HEATVIZ_SHARED_DATA`, default
`../shared/data` beside the repository. Without them a test is skipped, unless
HEATVIZ_REQUIRE_DATA is set to 1, true, yes or on (any case; CI sets 1), where their absence
fails it. 0, false, no, off or empty skip; any other value fails the test, never a silent skip."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RERUN = REPO / ".venv" / "bin" / "rerun"


REQUIRE_DATA_VARIABLE = "HEATVIZ_REQUIRE_DATA"
_YES, _NO = ("1", "true", "yes", "on"), ("", "0", "false", "no", "off")


def data_required() -> bool:
    """Whether HEATVIZ_REQUIRE_DATA asks for the real data; fails the test on a value that is
    neither a yes nor a no."""
    raw = os.environ.get(REQUIRE_DATA_VARIABLE, "")
    value = raw.strip().lower()
    if value not in _YES + _NO:
        pytest.fail(f"{REQUIRE_DATA_VARIABLE}={raw!r} is neither yes ({', '.join(_YES)}) nor no "
                    f"({', '.join(v for v in _NO if v)} or empty)", pytrace=False)
    return value in _YES


def shared_data() -> Path:
    return Path(os.environ.get("HEATVIZ_SHARED_DATA", REPO.parent / "shared" / "data")).resolve()


def real_data(relative: str) -> Path:
    """The path `relative` under the shared data folder; skips (or fails when data_required())
    when it is not there."""
    required = data_required()
    path = shared_data() / relative
    if not path.exists():
        message = f"real data {path} not found (set HEATVIZ_SHARED_DATA to the folder holding lyft/ and av2/)"
        if required:
            pytest.fail(message)
        pytest.skip(message)
    return path


def rerun_executable() -> str:
    """The `rerun` CLI of this environment (the venv's, else the one on PATH)."""
    import sys

    for candidate in (Path(sys.executable).parent / "rerun", RERUN):
        if candidate.exists():
            return str(candidate)
    found = shutil.which("rerun")
    assert found, "the rerun executable (from rerun-sdk) is not installed"
    return found


def corrupt_copy(source: Path, tmp_path: Path, relative: str, how: str) -> Path:
    """A copy of the log `source` (a file or folder) in tmp_path with its file `relative`
    damaged: 'truncate' keeps the first half, 'flip_head' inverts the first 16 bytes,
    'flip_middle' overwrites 16 bytes in the middle with 0xff, 'delete' removes the file."""
    copy = tmp_path / source.name
    shutil.copytree(source, copy) if source.is_dir() else shutil.copy(source, copy)
    target = copy / relative if relative else copy
    data = bytearray(target.read_bytes())
    if how == "truncate":
        target.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "flip_head":
        data[:16] = bytes(b ^ 0xFF for b in data[:16])
        target.write_bytes(bytes(data))
    elif how == "flip_middle":
        middle = len(data) // 2
        data[middle:middle + 16] = b"\xff" * 16
        target.write_bytes(bytes(data))
    elif how == "delete":
        target.unlink()
    else:
        raise ValueError(f"unknown damage {how!r}")
    return copy


def isolated_vehicle(scene, steps=range(10, 200), window_m: float = 4.0) -> tuple[int, int]:
    """(t, j): the first vehicle in view at step t (seen from the logged ego) with no other
    agent's box within `window_m` of its own, so its pixels are its alone."""
    import numpy as np

    from planner_core.bev.frame import BevConfig
    from planner_core.world.scene import AgentKind

    a = scene.agents
    radius = np.hypot(a.length, a.width) / 2
    for t in steps:
        frame = BevConfig().frame(scene.ego.pose(t))
        here = np.flatnonzero(a.valid[t])
        centres = np.stack([a.x[t, here], a.y[t, here]], -1)
        px = frame.world_to_pixel(centres)
        for i in np.flatnonzero(a.kind[here] == AgentKind.VEHICLE):
            if not ((px[i] > 15).all() and (px[i] < 113).all()):
                continue
            gap = np.linalg.norm(centres - centres[i], axis=-1) - radius[t, here] - radius[t, here[i]]
            ego_gap = np.hypot(*(centres[i] - scene.ego.pose(t)[:2])) - radius[t, here[i]] - 3.0
            if np.delete(gap, i).min(initial=np.inf) > window_m and ego_gap > window_m:
                return int(t), int(here[i])
    raise AssertionError(f"no isolated vehicle in view in {scene.id}")


def assert_box_drawn(scene, t: int, j: int) -> None:
    """The raster at step t draws agent j's box where the BevFrame puts it: its centre pixel
    covered, its drawn area its true area, the drawn mass centred on its centre."""
    import numpy as np
    import pytest

    from planner_core.bev.raster import Rasterizer
    from planner_core.world.scene import EgoState

    a = scene.agents
    raster = Rasterizer(scene).rasterize(t, EgoState.from_log(scene.ego, t, 10))
    pixel_m = raster.frame.config.pixel_size_m
    row, col = raster.frame.world_to_pixel(np.array([a.x[t, j], a.y[t, j]]))
    image = raster.channel("agents_t0").astype(float)
    assert image[round(row), round(col)] > 200  # the box's centre pixel is covered
    reach = int(np.ceil(np.hypot(a.length[t, j], a.width[t, j]) / 2 / pixel_m)) + 2
    r0, c0 = int(row) - reach, int(col) - reach
    window = image[r0:r0 + 2 * reach + 2, c0:c0 + 2 * reach + 2]
    rows, cols = np.mgrid[r0:r0 + window.shape[0], c0:c0 + window.shape[1]]
    mass = window.sum()
    assert mass / 255 * pixel_m ** 2 == pytest.approx(a.length[t, j] * a.width[t, j], rel=0.15)  # m^2
    assert (rows * window).sum() / mass == pytest.approx(row, abs=0.5)
    assert (cols * window).sum() / mass == pytest.approx(col, abs=0.5)
