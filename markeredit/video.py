"""Streaming video input through the ffmpeg that imageio-ffmpeg bundles: one frame at a time."""
from __future__ import annotations

import contextlib
import functools
import os
import re
import subprocess
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np

from nm_core.outputs import FULL, held_signals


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


def _streams(path: str) -> tuple[bool, bool, bool]:
    """Whether the file has ``(a video stream, an audio stream, a readable container)``,
    from ffmpeg's report."""
    import imageio_ffmpeg

    with held_signals():
        r = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", path],
                           capture_output=True, text=True, errors="replace")
    has = lambda kind: re.search(rf"Stream #\S+.*: {kind}:", r.stderr) is not None
    return has("Video"), has("Audio"), re.search(r"^Input #0", r.stderr, re.M) is not None


def probe(path: str | os.PathLike) -> VideoInfo:
    """Size, frame rate and frame count of a video; raises VideoError for a bad file.

    Remembered for a file unchanged since (same inode, size, modification and status-change
    times; the last catches a rewrite whose modification time was put back, as ``cp -p`` does):
    a command asks several times, and each asking runs ffmpeg three times."""
    p = Path(path)
    if not p.exists():
        raise VideoError(f"{p}: no such file")
    if p.is_dir():
        raise VideoError(f"{p}: is a folder, not a video")
    st = p.stat()
    if st.st_size == 0:
        raise VideoError(f"{p}: file is empty")
    return _probe(str(p), os.path.abspath(p), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


@functools.lru_cache(maxsize=16)
def _probe(name: str, *unchanged) -> VideoInfo:
    """``probe`` of the existing, non-empty file ``name``; ``unchanged`` keys the cache only."""
    import imageio_ffmpeg

    p = Path(name)
    video, audio, container = _streams(str(p))
    if not video and container and not audio:
        raise VideoError(f"{p}: video has no frames (the file holds no stream)")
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


VIDEO_SUFFIXES = frozenset({".mp4", ".mov", ".mkv", ".m4v"})   # containers that take H.264 and AAC


def check_video_output(path: str | os.PathLike, what: str = "output") -> None:
    """Refuse a video output whose suffix picks no container H.264 goes in, before any work."""
    p = Path(path)
    if p.suffix.lower() not in VIDEO_SUFFIXES:
        got = f"suffix {p.suffix!r}" if p.suffix else "no suffix"
        raise VideoError(f"{p}: a video {what} needs one of {', '.join(sorted(VIDEO_SUFFIXES))} "
                         f"({got})")


def check_crf(crf: int) -> None:
    if not 0 <= crf <= 51:
        raise ValueError(f"--crf {crf} is outside H.264's 0 (lossless) to 51 range")


class VideoWriter:
    """Encode frames one at a time into ``path`` (H.264 by default), copying the audio track
    of ``audio_from`` unchanged. Use ``atomic_video`` for the safe-output behaviour.

    ffmpeg's messages are kept (not shown) and the last of them is reported, with ``name``
    (the output as the user knows it), if the encoder fails."""

    def __init__(self, path: str | os.PathLike, width: int, height: int, rate: Fraction,
                 audio_from: str | None = None, crf: int = 18, codec: str = "libx264",
                 name: str | os.PathLike | None = None):
        import tempfile

        import imageio_ffmpeg

        check_crf(crf)
        self.name = str(name or path)
        # 4:2:0 needs even sides; odd sizes keep their exact size with 4:4:4 instead.
        pix = "yuv420p" if width % 2 == 0 and height % 2 == 0 else "yuv444p"
        cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-f", "rawvideo", "-vcodec", "rawvideo",
               "-s", f"{width}x{height}", "-pix_fmt", "rgb24", "-r", str(rate), "-i", "-"]
        cmd += ["-i", str(audio_from), "-map", "0:v:0", "-map", "1:a:0", "-acodec", "copy"] \
            if audio_from else ["-an"]
        cmd += ["-vcodec", codec, "-pix_fmt", pix, "-crf", str(crf), "-v", "error", str(path)]
        self._log = tempfile.TemporaryFile()
        try:
            with held_signals():   # an interrupt lands after the encoder is ours to stop
                # its own process group: Ctrl-C in the terminal is ours to handle, not ffmpeg's
                self._p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                           stderr=self._log, start_new_session=True)
        except BaseException:
            self._log.close()
            raise
        self.size = (height, width)
        self.frames = 0
        self._closed = False

    def last_message(self) -> str:
        """ffmpeg's last line of output, or '' when it said nothing."""
        self._log.seek(0)
        lines = [l.strip() for l in self._log.read().decode("utf-8", "replace").splitlines() if l.strip()]
        return lines[-1] if lines else ""

    def _failed(self) -> VideoError:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._p.wait(timeout=10)
        said, rc = self.last_message(), self._p.returncode
        if not said and rc is not None and rc < 0:
            import signal

            said = f"ffmpeg stopped by {signal.Signals(-rc).name}"
        elif not said:
            said = f"ffmpeg exit status {rc}"
        return VideoError(f"{self.name}: writing the video failed, the encoder stopped ({said})")

    def write(self, frame: np.ndarray) -> None:
        """Append one uint8 RGB frame ``(H, W, 3)``."""
        if frame.shape[:2] != self.size:
            raise ValueError(f"frame of size {frame.shape[:2]} does not match the video {self.size}")
        try:
            self._p.stdin.write(np.ascontiguousarray(frame, dtype=np.uint8).data)
        except OSError as e:
            if e.errno in FULL:
                raise
            raise self._failed() from None
        self.frames += 1

    def close(self, abort: bool = False) -> None:
        """Finish the file (wait for the encoder), or with ``abort`` stop the encoder at once.
        Raises VideoError naming the output if the encoder failed."""
        if self._closed:
            return
        self._closed = True
        try:
            if abort:
                self._p.kill()
                with contextlib.suppress(OSError):
                    self._p.stdin.close()
                self._p.wait()
                return
            try:
                self._p.stdin.close()
            except OSError:
                pass
            try:
                self._p.wait()
            except BaseException:
                self._p.kill()
                self._p.wait()
                raise
            if self._p.returncode != 0:
                raise self._failed()
        finally:
            self._log.close()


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

    check_video_output(path)
    with atomic_output(path, inputs=inputs, overwrite=overwrite) as tmp:
        w = None
        try:
            # an interrupt lands once the encoder is ours to stop: an encoder left running
            # would write the file again after its removal
            with held_signals():
                w = VideoWriter(tmp, like.width, like.height, like.rate,
                                audio_from=like.path if like.audio else None, crf=crf, name=path)
            yield w
        except BaseException:
            if w is not None:
                w.close(abort=True)
            raise
        w.close()
        # ffmpeg does not always report a failed write (a full disk): check what landed.
        verify_written(tmp, w.frames, path)
