"""Streaming video input through the ffmpeg that imageio-ffmpeg bundles: one frame at a time."""
from __future__ import annotations

import contextlib
import os
import re
import subprocess
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np

from nm_core.outputs import held_signals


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
    audio: bool          # whether the file has an audio stream

    @property
    def rate(self) -> Fraction:
        """The frame rate as a fraction, NTSC rates snapped to their exact value."""
        for num, den in ((24000, 1001), (30000, 1001), (60000, 1001)):
            if abs(self.fps - num / den) < 2e-3:
                return Fraction(num, den)
        return Fraction(self.fps).limit_denominator(1001)


def _streams(path: str) -> tuple[bool, bool]:
    """Whether the file has ``(a video stream, an audio stream)``, from ffmpeg's report."""
    import imageio_ffmpeg

    with held_signals():
        r = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", path],
                           capture_output=True, text=True, errors="replace")
    has = lambda kind: re.search(rf"Stream #\S+.*: {kind}:", r.stderr) is not None
    return has("Video"), has("Audio")


def probe(path: str | os.PathLike) -> VideoInfo:
    """Size, frame rate and frame count of a video; raises VideoError for a bad file."""
    import imageio_ffmpeg

    p = Path(path)
    if not p.is_file():
        raise VideoError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise VideoError(f"{p}: file is empty")
    video, audio = _streams(str(p))
    if not video:
        raise VideoError(f"{p}: not a readable video (no video stream)")
    gen = imageio_ffmpeg.read_frames(str(p))
    try:
        with held_signals():
            meta = next(gen)
    except (RuntimeError, OSError, StopIteration):
        raise VideoError(f"{p}: not a readable video") from None
    finally:
        gen.close()
    try:
        with held_signals():
            n, _ = imageio_ffmpeg.count_frames_and_secs(str(p))
    except (RuntimeError, OSError):
        raise VideoError(f"{p}: not a readable video") from None
    if n == 0:
        raise VideoError(f"{p}: video has no frames")
    w, h = meta["size"]
    return VideoInfo(str(p), int(w), int(h), float(meta["fps"]), float(meta.get("duration") or 0),
                     int(n), audio)


def read_frames(path: str | os.PathLike) -> Iterator[np.ndarray]:
    """Yield the frames of a video as uint8 RGB ``(H, W, 3)``, decoding as it goes."""
    import imageio_ffmpeg

    # passthrough: every decoded frame once (a variable-rate file would otherwise be resampled
    # to a constant rate, dropping or repeating frames)
    gen = imageio_ffmpeg.read_frames(str(path), output_params=["-fps_mode", "passthrough"])
    try:
        try:
            with held_signals():
                meta = next(gen)
        except (RuntimeError, OSError, StopIteration):
            raise VideoError(f"{path}: not a readable video") from None
        w, h = meta["size"]
        for buf in gen:
            yield np.frombuffer(buf, np.uint8).reshape(h, w, 3)
    except RuntimeError as e:
        raise VideoError(f"{path}: decoding failed ({str(e).splitlines()[0]})") from None
    finally:
        gen.close()


class VideoWriter:
    """Encode frames one at a time into ``path`` (H.264 by default), copying the audio track
    of ``audio_from`` unchanged. Use ``atomic_video`` for the safe-output behaviour."""

    def __init__(self, path: str | os.PathLike, width: int, height: int, rate: Fraction,
                 audio_from: str | None = None, crf: int = 18, codec: str = "libx264"):
        import imageio_ffmpeg

        # 4:2:0 needs even sides; odd sizes keep their exact size with 4:4:4 instead.
        pix = "yuv420p" if width % 2 == 0 and height % 2 == 0 else "yuv444p"
        self._gen = imageio_ffmpeg.write_frames(
            str(path), (width, height), fps=rate, codec=codec, pix_fmt_out=pix, quality=None,
            macro_block_size=1, ffmpeg_log_level="error", output_params=["-crf", str(crf)],
            audio_path=audio_from, audio_codec="copy" if audio_from else None)
        try:
            with held_signals():   # an interrupt lands after the encoder is ours to stop
                self._gen.send(None)
        except BaseException:
            self._gen.close()
            raise
        self.size = (height, width)
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        """Append one uint8 RGB frame ``(H, W, 3)``."""
        if frame.shape[:2] != self.size:
            raise ValueError(f"frame of size {frame.shape[:2]} does not match the video {self.size}")
        self._gen.send(np.ascontiguousarray(frame, dtype=np.uint8))
        self.frames += 1

    def close(self) -> None:
        self._gen.close()


def verify_written(tmp: str | os.PathLike, frames: int, path: str | os.PathLike) -> None:
    """Raise VideoError naming ``path`` unless the encoded file ``tmp`` holds ``frames``
    frames."""
    import imageio_ffmpeg

    try:
        with held_signals():
            n, _ = imageio_ffmpeg.count_frames_and_secs(str(tmp))
    except (RuntimeError, OSError):
        n = None
    if n != frames:
        got = "an unreadable file" if n is None else f"{n} of {frames} frames"
        raise VideoError(f"{path}: writing the video failed ({got} written; is the disk full?)")


@contextlib.contextmanager
def atomic_video(path: str | os.PathLike, like: VideoInfo, *, inputs: tuple = (), overwrite: bool = False,
                 crf: int = 18) -> Iterator[VideoWriter]:
    """A VideoWriter with the size, rate and audio of ``like``, writing to a temporary file
    beside ``path`` that replaces it only when every frame was written."""
    from nm_core.outputs import atomic_output

    with atomic_output(path, inputs=inputs, overwrite=overwrite) as tmp:
        w = VideoWriter(tmp, like.width, like.height, like.rate,
                        audio_from=like.path if like.audio else None, crf=crf)
        try:
            yield w
        finally:
            w.close()
        # ffmpeg does not always report a failed write (a full disk): check what landed.
        verify_written(tmp, w.frames, path)
