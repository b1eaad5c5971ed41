"""`heatviz inspect`'s figure: a PNG of the documented size, written whole or not at all."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from matplotlib.patches import Circle, Polygon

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


def test_the_positive_panel_rings_the_core_the_adaptive_sigma_kept_clear():
    """A car in the next lane alongside the goal (64, 72) at t + 2 s, its box from y = 2.4 m, so
    its nearest pixel centre is 5 px above the goal: sigma 4, whose 1-sigma disc misses it."""
    scene = straight_scene(ego_speed=10.0, agents=[(0.0, 3.4, 0.0, 10.0)])
    raster, targets = inspect_targets(scene, 0)
    figure = draw_inspect(scene, 0, raster, targets)

    def panel(title_start: str):
        (ax,) = [ax for ax in figure.axes if ax.get_title().startswith(title_start)]
        return ax

    positive = panel("M2d positive kernel")
    title = positive.get_title().replace("\n", " ")
    assert "σ = 4 px: largest of 1, 2, 3, 4, 5 whose 1σ core (ring) holds no agent's box" in title
    (ring,) = [p for p in positive.patches if isinstance(p, Circle)]
    assert ring.center == pytest.approx((72.0, 64.0)) and ring.radius == 4.0  # (col, row)
    assert len([p for p in positive.patches if isinstance(p, Polygon)]) == 1  # the car's box beside it
    assert positive.get_xlim() == (72 - 18.5, 72 + 18.5)  # zoomed on the goal
    negative = panel("M2d negative kernels")
    assert "1 on the box, σ = 1 m outside; 1 in view of 1" in negative.get_title().replace("\n", " ")
    np.testing.assert_array_equal(negative.images[0].get_array(), targets["M2d"].negative)
    assert targets["M2d"].negative[px_of(raster, 20.0, 3.4)] == 1.0  # the car's centre at t + 2 s


def px_of(raster, x: float, y: float) -> tuple[int, int]:
    row, col = np.floor(raster.frame.ego_to_pixel(np.array([x, y])) + 0.5).astype(int)
    return int(row), int(col)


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
