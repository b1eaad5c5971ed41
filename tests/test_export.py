"""`heatviz export`: frames drawn from a closed loop and from a saved recording, clips that decode
back (H.264 MP4 with PyAV, GIF with Pillow) with the frames, size and rate asked for, and bad
input refused in one line with no file left behind."""

from __future__ import annotations

import dataclasses
import itertools
import os
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image

from heatviz import export as ex
from heatviz.cli import main
from heatviz.palette import BEV_GOAL_COLOUR, PLAN_COLOUR
from heatviz.replay import record_to_file
from heatviz.rerun_sink import ChannelMode, SinkConfig, map_lines
from planner_core.models.registry import build_planner
from planner_core.simulation.config import SimConfig
from planner_core.sources import load_scene

SCENE = "follow-0001"
FIRST, LAST = 12, 15  # log steps; the closed loop starts at step 10
HEATVIZ = Path(sys.executable).parent / "heatviz"


@pytest.fixture(scope="module")
def scene():
    return load_scene(SCENE)


@pytest.fixture(scope="module")
def steps(scene) -> list[ex.ExportStep]:
    """Steps FIRST..LAST of the shipped M2d (heatmap, goal, modes) beside the log planner."""
    planners = [build_planner("M2d"), build_planner("log")]
    return list(ex.steps_from_scene(scene, planners, SimConfig(), FIRST, LAST, with_world=True))


@pytest.fixture(scope="module")
def frames(scene, steps) -> dict[ex.View, list[np.ndarray]]:
    world_map = map_lines(scene.map, scene)
    return {view: [ex.render_frame(view, step, SCENE, world_map) for step in steps] for view in ex.View}


def _decoded_mp4(path: Path) -> tuple[list[np.ndarray], dict]:
    """The pictures of an MP4's video stream, and its codec, pixel format, size and rate."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        pictures = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        codec = stream.codec_context
        return pictures, {"codec": codec.name, "pix_fmt": codec.pix_fmt, "size": (codec.width, codec.height),
                          "rate": stream.average_rate}


def _assert_distinct_pictures(pictures: list[np.ndarray]) -> None:
    for picture in pictures:
        assert picture.std() > 20  # not blank: road, agents, lines and text on a dark ground
    for a, b in itertools.pairwise(pictures):
        assert np.abs(a.astype(int) - b.astype(int)).mean() > 0.05  # the world moves, the header's step changes


def test_steps_are_log_steps_of_the_closed_loop(steps):
    assert [s.t for s in steps] == list(range(FIRST, LAST + 1))
    assert [s.time_s for s in steps] == pytest.approx([0.1 * t for t in range(FIRST, LAST + 1)])
    m2d, log = steps[0].bev
    assert (m2d.planner, log.planner) == ("M2d", "log")
    assert m2d.heatmap_rgba is not None and m2d.goal_uv is not None and len(m2d.modes_uv)
    assert log.heatmap_rgba is None and log.plan_uv is not None
    assert m2d.composite.shape == (128, 128, 3)
    assert [e.planner for e in steps[0].world.egos] == ["M2d", "log"] and len(steps[0].world.agents.centres)


def test_frames_have_even_sizes_per_view(frames):
    header = ex.HEADER_PX
    bev_side = 128 * ex.BEV_SCALE
    assert frames[ex.View.BEV][0].shape == (header + bev_side, bev_side, 3)
    assert frames[ex.View.COMPARE][0].shape == (header + bev_side, 2 * bev_side + ex.GAP_PX, 3)
    assert frames[ex.View.WORLD][0].shape == (header + ex.WORLD_SIZE_PX, ex.WORLD_SIZE_PX, 3)
    for pictures in frames.values():
        assert all(p.dtype == np.uint8 and p.shape[0] % 2 == 0 and p.shape[1] % 2 == 0 for p in pictures)
        _assert_distinct_pictures(pictures)


def test_the_bev_frame_draws_the_sinks_layers(steps, frames):
    """The plan's pixels carry the plan colour, the goal's the goal colour, and the heatmap
    changes the raster where it is hot."""
    layers = steps[0].bev[0]
    picture = frames[ex.View.BEV][0][ex.HEADER_PX:]
    s = ex.BEV_SCALE
    col, row = np.round((layers.plan_uv[len(layers.plan_uv) // 2] + 0.5) * s - 0.5).astype(int)
    assert tuple(picture[row, col]) == pytest.approx(PLAN_COLOUR, abs=40)
    col, row = np.round((layers.goal_uv + 0.5) * s - 0.5).astype(int)
    assert tuple(picture[row, col]) == BEV_GOAL_COLOUR
    bare = ex.bev_picture(dataclasses.replace(layers, heatmap_rgba=None, plan_uv=None, log_future_uv=None,
                                                  goal_uv=None, modes_uv=np.zeros((0, 2)), heatmap_range=None))
    assert np.array_equal(bare, np.kron(layers.composite, np.ones((s, s, 1), np.uint8)))
    hot = layers.heatmap_rgba[..., 3] > 200
    with_heat = ex.bev_picture(dataclasses.replace(layers, plan_uv=None, log_future_uv=None, goal_uv=None,
                                                       modes_uv=np.zeros((0, 2))))
    changed = np.abs(with_heat.astype(int) - bare.astype(int)).sum(-1)[::s, ::s] > 0
    assert changed[hot].mean() > 0.9


def test_the_bev_frame_has_the_heatmaps_colour_bar_over_the_range_it_shows(scene, steps, frames):
    """The bar spans the values of the goal region the overlay shows, in the overlay's viridis:
    its left end is the colour of the region's minimum, its right end that of its maximum."""
    from heatviz.export.frames import COLOUR_BAR_ORIGIN, COLOUR_BAR_PX, colour_bar
    from heatviz.palette import viridis_rgb

    sim_steps = ex.steps_from_scene(scene, [build_planner("M2d")], SimConfig(), FIRST, FIRST, with_world=False)
    record_layers = next(iter(sim_steps)).bev[0]
    layers = steps[0].bev[0]
    low, high = layers.heatmap_range
    assert (low, high) == pytest.approx(record_layers.heatmap_range)
    assert 0.0 <= low < high <= 1.0
    shown = layers.heatmap_rgba[..., 3] > 0  # the overlay is clear outside the region
    assert shown.any() and not shown.all()
    bar = colour_bar(low, high)
    assert bar.shape == (COLOUR_BAR_PX[1], COLOUR_BAR_PX[0], 3)
    assert tuple(bar[0, 0]) == tuple(viridis_rgb(np.array([[low]]))[0, 0])
    assert tuple(bar[0, -1]) == tuple(viridis_rgb(np.array([[high]]))[0, 0])
    x, y = COLOUR_BAR_ORIGIN
    picture = frames[ex.View.BEV][0][ex.HEADER_PX:]
    assert np.array_equal(picture[y:y + COLOUR_BAR_PX[1], x:x + COLOUR_BAR_PX[0]], bar)
    no_bar = ex.bev_picture(dataclasses.replace(layers, heatmap_range=None))
    assert not np.array_equal(no_bar[y:y + COLOUR_BAR_PX[1], x:x + COLOUR_BAR_PX[0]], bar)


def test_mp4_decodes_to_the_frames_asked_for(frames, tmp_path):
    out = tmp_path / "clip.mp4"
    info = ex.write_clip(iter(frames[ex.View.BEV]), out, fps=10)
    pictures, stream = _decoded_mp4(out)
    height, width = frames[ex.View.BEV][0].shape[:2]
    assert (info.frames, info.width, info.height, info.fps) == (LAST - FIRST + 1, width, height, 10)
    assert len(pictures) == LAST - FIRST + 1
    assert stream == {"codec": "h264", "pix_fmt": "yuv420p", "size": (width, height), "rate": 10}
    assert all(p.shape == (height, width, 3) for p in pictures)
    _assert_distinct_pictures(pictures)
    for picture, frame in zip(pictures, frames[ex.View.BEV]):  # lossy, but the same picture
        assert np.abs(picture.astype(int) - frame.astype(int)).mean() < 6
    assert os.listdir(tmp_path) == ["clip.mp4"]  # no temporary file left beside it
    assert f"{out}: 4 frames at 10 fps" in info.line() and f"{width}x{height} px" in info.line()


def test_mp4_with_another_rate_and_the_world_view(frames, tmp_path):
    out = tmp_path / "world.mp4"
    ex.write_clip(iter(frames[ex.View.WORLD]), out, fps=25)
    pictures, stream = _decoded_mp4(out)
    assert len(pictures) == LAST - FIRST + 1 and stream["rate"] == 25
    assert pictures[0].shape == frames[ex.View.WORLD][0].shape


def test_gif_round_trip(frames, tmp_path):
    out = tmp_path / "clip.gif"
    info = ex.write_clip(iter(frames[ex.View.COMPARE]), out, fps=10)
    height, width = frames[ex.View.COMPARE][0].shape[:2]
    with Image.open(out) as gif:
        assert (gif.n_frames, gif.size) == (LAST - FIRST + 1, (width, height))
        pictures = []
        for k in range(gif.n_frames):
            gif.seek(k)
            assert gif.info["duration"] == 100
            pictures.append(np.asarray(gif.convert("RGB")))
    assert info.frames == len(pictures)
    _assert_distinct_pictures(pictures)
    for picture, frame in zip(pictures, frames[ex.View.COMPARE]):  # 256 colours a frame
        assert np.abs(picture.astype(int) - frame.astype(int)).mean() < 6


def test_a_gif_reports_the_rate_it_plays_at(frames, tmp_path):
    """GIF counts frame delays in hundredths of a second: 30 fps plays at 100 / 3."""
    info = ex.write_clip(iter(frames[ex.View.BEV][:2]), tmp_path / "fast.gif", fps=30)
    assert info.fps == pytest.approx(100 / 3) and "2 frames at 33.33 fps" in info.line()
    with Image.open(tmp_path / "fast.gif") as gif:
        assert gif.info["duration"] == 30


def test_odd_frames_are_padded_to_even_sizes():
    odd = np.full((5, 7, 3), 200, np.uint8)
    even = ex.even_sized(odd)
    assert even.shape == (6, 8, 3) and np.array_equal(even[:5, :7], odd)
    assert ex.even_sized(even) is even


def test_a_recording_exports_the_same_pictures_as_its_closed_loop(scene, steps, frames, tmp_path):
    path = tmp_path / "replay.rrd"
    planners = [build_planner("M2d"), build_planner("log")]
    record_to_file(scene, planners, path, SimConfig(num_steps=LAST - 10 + 1), SinkConfig(ChannelMode.COMPOSITE),
                   progress=False, flags={"compare": "M2d log"})
    info, recorded = ex.read_recording(path)
    assert (info.scene_id, info.planners, info.steps, info.dt) == (SCENE, ("M2d", "log"), tuple(range(10, LAST + 1)),
                                                                   pytest.approx(0.1))
    for step in steps:  # the colour bar's range travels in the recording (legend/heatmap/range)
        assert recorded[step.t].bev[0].heatmap_range == pytest.approx(step.bev[0].heatmap_range)
        assert recorded[step.t].bev[1].heatmap_range is None
    for view in ex.View:
        for step, expected in zip(steps, frames[view]):
            picture = ex.render_frame(view, recorded[step.t], info.scene_id, info.map)
            assert picture.shape == expected.shape
            differs = np.abs(picture.astype(int) - expected.astype(int)).max(-1) > 8
            assert differs.mean() < 0.01, view  # float32 positions move an anti-aliased edge at most
    clip = ex.export_recording(path, ex.View.BEV, tmp_path / "bev.gif", first=FIRST, progress=False)
    assert (clip.frames, clip.fps) == (LAST - FIRST + 1, pytest.approx(10))
    with pytest.raises(ex.ExportError, match="holds no planner M0; it holds M2d, log"):
        ex.export_recording(path, ex.View.BEV, tmp_path / "x.mp4", planners=["M0"])


def test_a_failure_while_encoding_leaves_no_file(frames, tmp_path):
    def failing():
        yield frames[ex.View.BEV][0]
        raise RuntimeError("the closed loop broke")

    for name in ("clip.mp4", "clip.gif"):
        with pytest.raises(RuntimeError, match="broke"):
            ex.write_clip(failing(), tmp_path / name, fps=10)
    with pytest.raises(ex.ExportError, match="no frames"):
        ex.write_clip(iter(()), tmp_path / "empty.mp4", fps=10)
    assert os.listdir(tmp_path) == []


def test_planner_choice_per_view():
    assert ex.choose_planners(ex.View.BEV, None) == ("M2d",)
    assert ex.choose_planners(ex.View.BEV, None, recorded=("M0", "M2d")) == ("M0",)
    assert ex.choose_planners(ex.View.COMPARE, None, recorded=("M0", "M2d")) == ("M0", "M2d")
    assert ex.choose_planners(ex.View.WORLD, ["M2d"]) == ("M2d",)
    with pytest.raises(ex.ExportError, match="--view bev draws one planner's BEV, got --models M0 M2d"):
        ex.choose_planners(ex.View.BEV, ["M0", "M2d"])
    with pytest.raises(ex.ExportError, match="two or more planners.*e.g. --models M0 M2d"):
        ex.choose_planners(ex.View.COMPARE, ["M2d"])
    with pytest.raises(ex.ExportError, match="names a planner twice"):
        ex.choose_planners(ex.View.WORLD, ["M2d", "M2d"])


def _export(capsys, *args: str) -> tuple[int, str]:
    """`heatviz export ARGS` in this process: exit status and stderr."""
    try:
        code = main(["export", *args, "--no-progress"])
    except SystemExit as exit_:  # argparse's own errors
        code = exit_.code
    return code, capsys.readouterr().err


READ_ONLY = "taken.mp4"


@pytest.mark.parametrize("args, message", [
    (["--view", "top"], ("argument --view: invalid choice: 'top'", "bev", "world", "compare")),
    (["--from", "5"], "--from 5 is outside the closed loop of follow-0001: steps are log steps 10..160"),
    (["--to", "161"], "--to 161 is outside the closed loop of follow-0001: steps are log steps 10..160"),
    (["--from", "40", "--to", "30"], "--from 40 is after --to 30; give --from <= --to, within steps 10..160"),
    (["--out", "{tmp}/clip.avi"], "--out must end in .mp4 (H.264 MP4) or .gif (GIF)"),
    (["--out", "{tmp}/missing/clip.mp4"], "folder '{tmp}/missing' does not exist"),
    (["--out", "{tmp}/" + READ_ONLY], "it exists and is read-only"),
    (["--out", "{tmp}"], "is a folder; give a file name in it ending in .mp4 or .gif"),
    (["--fps", "0"], "--fps must be a frame rate in (0, 120], got 0"),
    (["--view", "compare"], "--view compare puts two or more planners' BEVs side by side"),
])
def test_bad_input_is_one_line_naming_what_is_valid_and_leaves_no_file(capsys, tmp_path, args, message):
    taken = tmp_path / READ_ONLY
    taken.write_bytes(b"keep")
    taken.chmod(0o444)
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "clip.mp4")]
    code, err = _export(capsys, SCENE, "--models", "log", *args)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("heatviz export: error: "), err
    for part in (message,) if isinstance(message, str) else message:
        assert part.replace("{tmp}", str(tmp_path)) in lines[0]
    assert sorted(os.listdir(tmp_path)) == [READ_ONLY] and taken.read_bytes() == b"keep"


def test_a_recording_that_is_missing_or_not_one_is_refused(capsys, tmp_path):
    code, err = _export(capsys, str(tmp_path / "gone.rrd"), "--out", str(tmp_path / "clip.mp4"))
    assert code == 1 and err.strip() == f"heatviz export: error: recording '{tmp_path}/gone.rrd' does not exist"
    (tmp_path / "junk.rrd").write_bytes(b"not a recording")
    code, err = _export(capsys, str(tmp_path / "junk.rrd"), "--out", str(tmp_path / "clip.mp4"))
    assert code == 1 and "is not a readable Rerun recording (.rrd)" in err and len(err.strip().splitlines()) == 1
    assert sorted(os.listdir(tmp_path)) == ["junk.rrd"]


def test_the_console_script_writes_a_clip_and_says_what_it_wrote(tmp_path):
    out = tmp_path / "clip.mp4"
    proc = subprocess.run([str(HEATVIZ), "export", SCENE, "--models", "log", "--from", "20", "--to", "22",
                           "--out", str(out), "--no-progress"], check=False, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1].startswith(f"wrote {out}: 3 frames at 10 fps (0.3 s), 512x540 px, "
                                                           "H.264 MP4, ")
    pictures, _ = _decoded_mp4(out)
    assert len(pictures) == 3 and pictures[0].shape == (540, 512, 3)
    assert os.listdir(tmp_path) == ["clip.mp4"]
