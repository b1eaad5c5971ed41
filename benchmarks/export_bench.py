"""`heatviz export`: the time to turn one scene's closed loop into a BEV clip, split into the closed
loop itself (the baseline, measured in the same run), drawing the frames, and encoding them
(H.264 MP4 and GIF); medians over repeated runs after a warm-up.

    python -m benchmarks.export_bench [--scene follow-0000] [--planner M2d] [--repeats 3] [--frames 151]

The figures: the bare closed loop (the export's own lockstep loop, nothing drawn) in s; drawing
in ms a frame; encoding in ms a frame; the whole export (loop, drawing, encoding, the file) in s;
and the ratios export / bare loop and MP4 encoding / drawing.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from heatviz import export as ex
from planner_core import simulation as sim
from planner_core.models.registry import build_planner
from planner_core.world.scene import Scene


def _timed(work) -> tuple[float, object]:
    started = time.perf_counter()
    result = work()
    return time.perf_counter() - started, result


def measure_export(scene: Scene, planner_id: str = "M2d", repeats: int = 3, frames: int | None = None) -> dict:
    """Medians over `repeats` runs (after one warm-up) of exporting `frames` BEV frames (default:
    the whole closed loop, 151 for built-in scenes) of `scene` with `planner_id`."""
    config = sim.SimConfig()
    first, last = ex.scene_step_range(scene, config.start_step)
    last = last if frames is None else min(last, first + frames - 1)
    count = last - first + 1

    def steps() -> list[ex.ExportStep]:
        return list(ex.steps_from_scene(scene, [build_planner(planner_id)], config, first, last, with_world=False))

    def render(recorded: list[ex.ExportStep]) -> list:
        return [ex.render_frame(ex.View.BEV, step, scene.id) for step in recorded]

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        recorded = steps()  # warm-up: weights, raster caches, encoder
        pictures = render(recorded)
        ex.write_clip(iter(pictures), folder / "warm.mp4", 10)
        loop, draw, mp4, gif, whole, sizes = [], [], [], [], [], {}
        for _ in range(repeats):
            loop.append(_timed(steps)[0])
            seconds, pictures = _timed(lambda: render(recorded))
            draw.append(seconds)
            for name, times in (("clip.mp4", mp4), ("clip.gif", gif)):
                seconds, info = _timed(lambda name=name, pictures=pictures: ex.write_clip(iter(pictures),
                                                                                           folder / name, 10))
                times.append(seconds)
                sizes[name] = info.size_bytes
            seconds, info = _timed(lambda: ex.export_scene(scene, [build_planner(planner_id)], config, ex.View.BEV,
                                                           folder / "whole.mp4", first, last, progress=False))
            whole.append(seconds)
    loop_s, draw_s, mp4_s, gif_s, whole_s = map(statistics.median, (loop, draw, mp4, gif, whole))
    return {
        "scene": scene.id,
        "planner": planner_id,
        "frames": count,
        "frame_size": f"{pictures[0].shape[1]}x{pictures[0].shape[0]}",
        "repeats": repeats,
        "bare_loop_s_median": loop_s,
        "draw_ms_per_frame_median": 1e3 * draw_s / count,
        "encode_mp4_ms_per_frame_median": 1e3 * mp4_s / count,
        "encode_gif_ms_per_frame_median": 1e3 * gif_s / count,
        "export_mp4_s_median": whole_s,
        "export_mp4_s_min": min(whole),
        "export_mp4_s_max": max(whole),
        "export_over_bare_loop_ratio": whole_s / loop_s,
        "encode_mp4_over_draw_ratio": mp4_s / draw_s,
        "mp4_bytes": sizes["clip.mp4"],
        "gif_bytes": sizes["clip.gif"],
    }


def table(result: dict) -> str:
    r = result
    return "\n".join([
        (f"export of {r['frames']} BEV frames ({r['frame_size']} px), {r['scene']} · {r['planner']}, "
         f"medians of {r['repeats']}:"),
        f"  bare closed loop        {r['bare_loop_s_median']:.2f} s (baseline)",
        f"  drawing                 {r['draw_ms_per_frame_median']:.2f} ms/frame",
        (f"  encoding, H.264 MP4     {r['encode_mp4_ms_per_frame_median']:.2f} ms/frame "
         f"({r['mp4_bytes'] / 1e6:.2f} MB), {r['encode_mp4_over_draw_ratio']:.2f} x drawing"),
        f"  encoding, GIF           {r['encode_gif_ms_per_frame_median']:.2f} ms/frame ({r['gif_bytes'] / 1e6:.2f} MB)",
        (f"  whole export to MP4     {r['export_mp4_s_median']:.2f} s (min {r['export_mp4_s_min']:.2f}, "
         f"max {r['export_mp4_s_max']:.2f}), {r['export_over_bare_loop_ratio']:.2f} x the bare loop"),
    ])


def main(argv: list[str] | None = None) -> int:
    from planner_core.sources import load_scene

    parser = argparse.ArgumentParser(prog="python -m benchmarks.export_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="follow-0000")
    parser.add_argument("--planner", default="M2d")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--frames", type=int, default=None, help="frames from the first step (default: all, 151)")
    parser.add_argument("--out", type=Path, default=None, help="also write the figures here as JSON")
    args = parser.parse_args(argv)
    result = measure_export(load_scene(args.scene), args.planner, max(1, args.repeats), args.frames)
    print(table(result))
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
