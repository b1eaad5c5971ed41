"""`heatviz export`: a replay's steps as a video clip (H.264 MP4 or GIF), drawn with OpenCV.

Three stages, each a pure function of the one before, each a module of this package:
  1. what a step shows (ExportStep; layers.py, recording.py): per planner the BEV layers the Rerun sink logs
     (raster composite, heatmap overlay, plan, log future, goal, top-k modes; BevLayers) and the
     world-frame layers (agents, lights, egos, plans; WorldLayers), from a closed loop
     (steps_from_scene, through rerun_sink's own helpers) or read back from a saved .rrd
     (read_recording);
  2. a frame (H, W, 3) uint8 RGB of even size (frames.py): render_frame for --view bev (one planner's
     BEV), compare (several side by side, each labelled) or world (top-down, north up,
     following the first planner's ego);
  3. the clip (clip.py): encode_mp4 (PyAV, libx264, yuv420p, +faststart, so browsers play it) or
     encode_gif (Pillow), written by write_clip to a temporary file beside the output and moved
     into place only when complete, so a failure leaves no file.

Steps are log steps, as the replay's events and Rerun's `frame` timeline name them: a built-in
scene's closed loop runs from step 10 to step 160 (151 steps, 15 s at 10 Hz). A clip that
starts after the first step still simulates the steps before it, unseen. This module holds the
command: the planners a view draws, the checks made before anything runs, and the progress bar.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from heatviz.export.clip import FORMATS, ClipInfo, check_fps, check_output, encode_gif, encode_mp4, write_clip
from heatviz.export.frames import (
    BEV_SCALE,
    GAP_PX,
    HEADER_PX,
    WORLD_SIZE_PX,
    WORLD_SPAN_M,
    bev_picture,
    even_sized,
    render_bev,
    render_compare,
    render_frame,
    render_world,
)
from heatviz.export.layers import (
    BevLayers,
    EgoLayers,
    ExportError,
    ExportStep,
    View,
    WorldBoxes,
    WorldLayers,
    bev_layers,
    check_steps,
    scene_step_range,
    steps_from_scene,
    world_layers,
)
from heatviz.export.recording import Recording, RecordingError, RecordingInfo, read_recording
from heatviz.rerun_sink import map_lines
from planner_core.runtime.progress import progress_bar
from planner_core.world.scene import Scene

__all__ = [
    "BEV_SCALE", "FORMATS", "GAP_PX", "HEADER_PX", "WORLD_SIZE_PX", "WORLD_SPAN_M", "BevLayers", "ClipInfo",
    "EgoLayers", "ExportError", "ExportStep", "Recording", "RecordingError", "RecordingInfo", "View", "WorldBoxes",
    "WorldLayers", "bev_layers", "bev_picture", "check_fps", "check_output", "check_steps", "choose_planners",
    "encode_gif", "encode_mp4", "even_sized", "export_recording", "export_scene", "frames_of", "read_recording",
    "render_bev", "render_compare", "render_frame", "render_world", "scene_step_range", "steps_from_scene",
    "world_layers", "write_clip",
]


def frames_of(steps: Iterable[ExportStep], view: View, scene_id: str, total: int,
              world_map: dict[str, list[np.ndarray]] | None = None, progress: bool = True,
              first: int | None = None) -> Iterator[np.ndarray]:
    """The rendered frames of `steps` with a progress bar over the `total` frames; until the step
    `first` arrives (the closed loop simulating its way there), the bar says so."""
    bar = progress_bar(total=total, unit="frame", desc=f"export {scene_id}", disable=not progress, leave=False)
    if first is not None:
        bar.set_postfix_str(f"simulating to step {first}")
    try:
        for step in steps:
            bar.set_postfix_str(f"step {step.t}", refresh=False)
            yield render_frame(view, step, scene_id, world_map)
            bar.update()
    finally:
        bar.close()


def choose_planners(view: View, given: Sequence[str] | None, recorded: Sequence[str] | None = None,
                    default: str = "M2d") -> tuple[str, ...]:
    """The planners a clip draws: `given` (--models), else those `recorded` (a recording's, the
    first one for --view bev), else `default`. --view bev draws one, compare two or more."""
    names = tuple(given) if given else tuple(recorded) if recorded else (default,)
    if len(set(names)) != len(names):
        raise ExportError(f"--models names a planner twice: {' '.join(names)}")
    if view is View.BEV:
        if given and len(names) > 1:
            raise ExportError(f"--view bev draws one planner's BEV, got --models {' '.join(names)}; "
                              "--view compare puts several side by side, --view world draws them all")
        return names[:1]
    if view is View.COMPARE and len(names) < 2:
        where = (f"the recording holds only {names[0]}" if recorded and not given
                 else f"got {names[0]}: pass --models with two or more, e.g. --models M0 M2d")
        raise ExportError(f"--view compare puts two or more planners' BEVs side by side; {where} "
                          "(--view bev draws one)")
    return names


def export_scene(scene: Scene, planners: Sequence, sim_config, view: View, out: Path, first: int | None = None,
                 last: int | None = None, fps: float | None = None, progress: bool = True) -> ClipInfo:
    """Run the planners' closed loops on `scene` and write steps first..last (default: all) of
    `view` to `out`; everything is checked before the loop runs."""
    check_output(out)
    start = sim_config.start_step
    first, last = check_steps(first, last, scene_step_range(scene, start), f"the closed loop of {scene.id}")
    fps = check_fps(fps if fps is not None else 1.0 / scene.dt)
    steps = steps_from_scene(scene, planners, sim_config, first, last, with_world=view is View.WORLD)
    world_map = map_lines(scene.map, scene) if view is View.WORLD else None
    frames = frames_of(steps, view, scene.id, last - first + 1, world_map, progress,
                       first if first > start else None)
    return write_clip(frames, out, fps)


def export_recording(path: Path, view: View, out: Path, planners: Sequence[str] | None = None,
                     first: int | None = None, last: int | None = None, fps: float | None = None,
                     progress: bool = True) -> ClipInfo:
    """Write steps first..last (default: all) of a saved replay (.rrd) in `view` to `out`."""
    check_output(out)
    if fps is not None:
        check_fps(fps)
    world = view is View.WORLD
    recording = Recording(path, with_bev=not world, with_world=world)
    info = recording.info(choose_planners(view, planners, recording.planners))
    first, last = check_steps(first, last, (info.steps[0], info.steps[-1]), f"the recording {str(path)!r}")
    shown = [t for t in info.steps if first <= t <= last]
    steps = (recording.step(info, t, world) for t in shown)
    frames = frames_of(steps, view, info.scene_id, len(shown), info.map if world else None, progress)
    return write_clip(frames, out, fps if fps is not None else 1.0 / info.dt)
