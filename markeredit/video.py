"""Streaming video input through the ffmpeg that imageio-ffmpeg bundles: one frame at a time."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np


class VideoError(ValueError):
    """A video that cannot be read; the message names the file."""


@dataclass(frozen=True)
class VideoInfo:
    path: str
    width: int
    height: int
    fps: float
    duration: float
    frames: int          # as counted by ffmpeg (exact: it decodes the stream once)


def probe(path: str | os.PathLike) -> VideoInfo:
    """Size, frame rate and frame count of a video; raises VideoError for a bad file."""
    import imageio_ffmpeg

    p = Path(path)
    if not p.is_file():
        raise VideoError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise VideoError(f"{p}: file is empty")
    gen = imageio_ffmpeg.read_frames(str(p))
    try:
        meta = next(gen)
    except (RuntimeError, OSError, StopIteration):
        raise VideoError(f"{p}: not a readable video") from None
    finally:
        gen.close()
    try:
        n, _ = imageio_ffmpeg.count_frames_and_secs(str(p))
    except (RuntimeError, OSError):
        raise VideoError(f"{p}: not a readable video") from None
    if n == 0:
        raise VideoError(f"{p}: video has no frames")
    w, h = meta["size"]
    return VideoInfo(str(p), int(w), int(h), float(meta["fps"]), float(meta.get("duration") or 0), int(n))


def read_frames(path: str | os.PathLike) -> Iterator[np.ndarray]:
    """Yield the frames of a video as uint8 RGB ``(H, W, 3)``, decoding as it goes."""
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    try:
        meta = next(gen)
    except (RuntimeError, OSError, StopIteration):
        raise VideoError(f"{path}: not a readable video") from None
    w, h = meta["size"]
    try:
        for buf in gen:
            yield np.frombuffer(buf, np.uint8).reshape(h, w, 3)
    except RuntimeError as e:
        raise VideoError(f"{path}: decoding failed ({str(e).splitlines()[0]})") from None
    finally:
        gen.close()
