"""`heatviz inspect`'s figure: a PNG of the documented size, written whole or not at all."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from handmade import straight_scene
from heatviz.inspect import INSPECT_SIZE_PX, InspectError, draw_inspect, inspect_figure, inspect_targets
from planner_core.targets import TARGET_CONFIGS, TargetError

SCENE = straight_scene(ego_speed=10.0, agents=[(-10.0, 0.0, 0.0, 10.0), (15.0, 3.5, 0.0, 6.0)])


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's signature and IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def test_inspect_writes_a_png_of_the_expected_size(tmp_path):
    out = inspect_figure(SCENE, 40, tmp_path / "frame.png")
    assert out == tmp_path / "frame.png"
    assert out.stat().st_size > 50_000  # ten panels of pixels, not an empty canvas
    assert png_size(out) == INSPECT_SIZE_PX
    assert [p.name for p in tmp_path.iterdir()] == ["frame.png"]  # no temporary file left behind


def test_inspect_shows_every_configuration_in_the_raster_frame():
    raster, targets = inspect_targets(SCENE, 40)
    assert set(targets) == set(TARGET_CONFIGS)
    for tg in targets.values():
        assert tg.shape == raster.shape and tg.t == 40
    assert list(targets["M2d"].followers) == [0] and list(targets["M2d"].negative_agents) == [1]


def test_each_panel_shows_its_own_array():
    raster, targets = inspect_targets(SCENE, 40)
    figure = draw_inspect(SCENE, 40, raster, targets)

    def shown(title_start: str) -> np.ndarray:
        (ax,) = [ax for ax in figure.axes if ax.get_title().startswith(title_start)]
        return np.asarray(ax.images[0].get_array())

    for name, tg in targets.items():
        np.testing.assert_array_equal(shown(f"{name} target  ·"), tg.heatmap)
    assert not np.array_equal(targets["M2a"].heatmap, targets["M2d"].heatmap)  # so the check above tells them apart
    main = targets["M2d"]
    np.testing.assert_array_equal(shown("raster composite"), raster.composite())
    np.testing.assert_array_equal(shown("M2d positive kernel"), main.positive)
    np.testing.assert_array_equal(shown("M2d negative kernels"), main.negative)
    np.testing.assert_array_equal(shown("M2d road mask"), main.road_mask)
    np.testing.assert_array_equal(shown("M2d loss weight"), main.loss_weight)


def test_a_bad_frame_leaves_nothing_written(tmp_path):
    with pytest.raises(TargetError, match=r"valid frames are 0\.\.160"):
        inspect_figure(SCENE, 170, tmp_path / "frame.png")
    assert list(tmp_path.iterdir()) == []


def test_bad_paths_raise_clear_errors(tmp_path):
    with pytest.raises(InspectError, match=r"ending in \.png"):
        inspect_figure(SCENE, 40, tmp_path / "frame.jpg")
    with pytest.raises(InspectError, match="does not exist"):
        inspect_figure(SCENE, 40, tmp_path / "missing" / "frame.png")
    assert list(tmp_path.iterdir()) == []


def test_a_failure_while_writing_keeps_the_old_file_and_no_partial_one(tmp_path, monkeypatch):
    out = tmp_path / "frame.png"
    out.write_bytes(b"the previous figure")

    def broken_savefig(self, path, **kwargs):
        Path(path).write_bytes(b"half a png")
        raise RuntimeError("disk full")

    monkeypatch.setattr("matplotlib.figure.Figure.savefig", broken_savefig)
    with pytest.raises(RuntimeError, match="disk full"):
        inspect_figure(SCENE, 40, out)
    assert out.read_bytes() == b"the previous figure"
    assert [p.name for p in tmp_path.iterdir()] == ["frame.png"]
