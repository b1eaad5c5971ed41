"""Frames to a clip file: encode_mp4 (PyAV: H.264 in MP4, yuv420p, index up front, which browsers
play) or encode_gif (Pillow), and write_clip, which writes through a temporary file beside the
output and moves it into place only when complete, so a failure or an interrupt leaves no file."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from heatviz.export.layers import ExportError

FORMATS = {".mp4": "H.264 MP4", ".gif": "GIF"}
MAX_FPS = 120.0
_CRF = 20  # libx264 quality (lower is better; 18-23 look alike on these flat pictures)


@dataclass(frozen=True)
class ClipInfo:
    path: Path
    frames: int
    fps: float
    width: int
    height: int
    size_bytes: int
    format: str

    def line(self) -> str:
        return (f"wrote {self.path}: {self.frames} frames at {self.fps:.4g} fps ({self.frames / self.fps:.1f} s), "
                f"{self.width}x{self.height} px, {self.format}, {self.size_bytes / 1e6:.2f} MB")


def check_fps(fps: float) -> float:
    if not (np.isfinite(fps) and 0 < fps <= MAX_FPS):
        raise ExportError(f"--fps must be a frame rate in (0, {MAX_FPS:g}], got {fps:g}")
    return float(fps)


def check_output(out: Path) -> str:
    """The clip's format (a FORMATS key) from `out`'s extension, checked before anything runs:
    a known extension, an existing folder, not a folder itself, and not a read-only file."""
    suffix = out.suffix.lower()
    if out.is_dir():
        raise ExportError(f"--out {str(out)!r} is a folder; give a file name in it ending in {' or '.join(FORMATS)}")
    if suffix not in FORMATS:
        valid = " or ".join(f"{ext} ({name})" for ext, name in FORMATS.items())
        raise ExportError(f"cannot tell the clip's format from {str(out)!r}: --out must end in {valid}")
    if not out.parent.is_dir():
        raise ExportError(f"cannot write {str(out)!r}: folder {str(out.parent)!r} does not exist")
    if out.exists() or out.is_symlink():
        if not out.is_file():
            raise ExportError(f"cannot write {str(out)!r}: it exists and is not a regular file")
        if not out.stat().st_mode & 0o222 or not os.access(out, os.W_OK):
            raise ExportError(f"cannot write {str(out)!r}: it exists and is read-only; remove it, make it "
                              "writable, or choose another --out")
    return suffix


def _open_partial(out: Path) -> Path:
    """An empty temporary file beside `out`, created now (a real write: permission bits say little
    to root or on read-only mounts) and with open()'s mode, so the clip gets it too."""
    partial = out.with_name(f".{out.name}.{uuid.uuid4().hex[:12]}.partial")
    try:
        with open(partial, "xb"):
            pass
    except OSError as exc:
        raise ExportError(f"cannot write {str(out)!r}: folder {str(out.parent)!r} is not writable "
                          f"({exc.strerror}); choose another --out") from None
    return partial


def _h264_encoder() -> str:
    """libx264, which PyAV's wheels ship; else whichever H.264 encoder this FFmpeg build has."""
    import av

    for name in ("libx264", "libopenh264", "h264"):
        try:
            av.codec.Codec(name, "w")
            return name
        except ValueError:  # UnknownCodecError
            continue
    raise ExportError("this PyAV build has no H.264 encoder: install PyAV's wheel (pip install 'av>=12') "
                      "or write a .gif")


def encode_mp4(frames: Iterable[np.ndarray], path: Path, fps: float) -> tuple[int, int, int]:
    """H.264 (libx264, yuv420p) in MP4 with its index up front (+faststart): what browsers play.
    Frames (H, W, 3) uint8 RGB, all one even size. Returns (frames, width, height)."""
    import av

    count, size = 0, None
    with av.open(str(path), mode="w", format="mp4", container_options={"movflags": "+faststart"}) as container:
        stream = None
        for frame in frames:
            if stream is None:
                size = frame.shape[1], frame.shape[0]
                stream = container.add_stream(_h264_encoder(), rate=Fraction(fps).limit_denominator(1001))
                stream.width, stream.height = size
                stream.pix_fmt = "yuv420p"
                if stream.codec_context.name == "libx264":
                    stream.options = {"crf": str(_CRF), "preset": "veryfast"}
            if (frame.shape[1], frame.shape[0]) != size:
                raise ValueError(f"frame {count} is {frame.shape[1]}x{frame.shape[0]}, the clip {size[0]}x{size[1]}")
            video_frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            container.mux(stream.encode(video_frame))
            count += 1
        if stream is None:
            raise ExportError("no frames to write")
        container.mux(stream.encode())
    return count, size[0], size[1]


def encode_gif(frames: Iterable[np.ndarray], path: Path, fps: float) -> tuple[int, int, int]:
    """An endlessly looping GIF through Pillow, each frame on its own 256-colour palette; GIF
    times frames in hundredths of a second, so the rate is rounded to that."""
    from PIL import Image

    count, size = 0, None

    def pictures() -> Iterator[Image.Image]:
        nonlocal count
        for frame in frames:
            if (frame.shape[1], frame.shape[0]) != size:
                raise ValueError(f"frame {count} is {frame.shape[1]}x{frame.shape[0]}, the clip {size[0]}x{size[1]}")
            count += 1
            yield Image.fromarray(np.ascontiguousarray(frame), "RGB").quantize(256, dither=Image.Dither.NONE)

    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ExportError("no frames to write")
    size = first.shape[1], first.shape[0]
    frames = _chain(first, frames)
    images = pictures()
    head = next(images)
    duration_ms = 10 * gif_centiseconds(fps)
    head.save(path, format="GIF", save_all=True, append_images=images, duration=duration_ms, loop=0,
              optimize=False)
    return count, size[0], size[1]


def gif_centiseconds(fps: float) -> int:
    """A GIF frame's delay for `fps`: GIF counts in hundredths of a second."""
    return max(1, round(100 / fps))


def _chain(first, rest):
    yield first
    yield from rest


ENCODERS = {".mp4": encode_mp4, ".gif": encode_gif}


def write_clip(frames: Iterable[np.ndarray], out: Path, fps: float) -> ClipInfo:
    """Encode `frames` to `out` (format by extension) through a temporary file beside it, moved
    into place only when complete: on any failure or interrupt, no file is left."""
    suffix = check_output(out)
    fps = check_fps(fps)
    partial = _open_partial(out)
    try:
        count, width, height = ENCODERS[suffix](frames, partial, fps)
        os.replace(partial, out)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    rate = 100 / gif_centiseconds(fps) if suffix == ".gif" else fps  # the rate the clip plays at
    return ClipInfo(path=out, frames=count, fps=rate, width=width, height=height, size_bytes=out.stat().st_size,
                    format=FORMATS[suffix])
