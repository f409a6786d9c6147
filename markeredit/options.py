"""What the entry points take besides their inputs: how to render, what to write, and how."""
from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .camera import CameraConfig

if TYPE_CHECKING:
    from .occlusion import Judge


def cores() -> int:
    """The cores this process may run on (fewer than the machine's under a CPU affinity mask)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


@dataclass(frozen=True)
class RenderOptions:
    """How a layer is put into a frame so that it looks filmed, not pasted.

    planar: through the homography only, ignoring the dense map's bends; relight: the layer
    takes the light the frame shows on the marker; occlusion: what covers the marker stays in
    front; motion_blur: the layer blurs as the marker does; grain: the frame's noise is added;
    judge: a second opinion on what the occlusion matte finds covered (``occlusion.Judge``,
    such as MarkerNet), or None for the matte alone.
    """

    planar: bool = False
    relight: bool = True
    occlusion: bool = True
    motion_blur: bool = True
    grain: bool = False
    judge: Judge | None = None


PASTE = RenderOptions(planar=True, relight=False, occlusion=False, motion_blur=False)   # exactly as drawn


@dataclass(frozen=True)
class RunOptions:
    """How a command runs and writes. overwrite: replace existing outputs (never an input);
    crf: the H.264 quality of video outputs (0 lossless .. 51); progress: show a progress
    bar; inputs: files the outputs must never replace (besides the video); jobs: 2 or more
    runs a video command's decoding, tracking, compositing and encoding as concurrent stages
    (each step keeps its own threads: more than 2 changes nothing), 1 one step after another,
    None as many as this process may run on (``cores``). The output is the same either way."""

    overwrite: bool = False
    crf: int = 18
    progress: bool = False
    inputs: tuple[str | os.PathLike, ...] = ()
    jobs: int | None = None
    on_progress: Callable[[int, int], None] | None = None   # (steps done, steps in all), as the bar moves

    def __post_init__(self):
        if self.jobs is not None and self.jobs < 1:
            raise ValueError(f"jobs must be at least 1, not {self.jobs}")

    @property
    def threads(self) -> int:
        """``jobs``, resolved."""
        return self.jobs or cores()


@dataclass(frozen=True)
class TrackFiles:
    """The files of a track. track: the JSON track file; csv: corner pins; maps: the dense
    maps (``.npz``) on a grid of every ``stride``-th marker pixel; debug: the debug view (a
    video, or a picture for a photo); exports: formats for compositing apps
    (``exports.FORMATS``), written beside the track file and named after it; report: the
    HTML track report; camera: how the "camera" export is solved."""

    track: str | os.PathLike
    csv: str | os.PathLike | None = None
    maps: str | os.PathLike | None = None
    stride: int = 8
    debug: str | os.PathLike | None = None
    exports: tuple[str, ...] = ()
    report: str | os.PathLike | None = None
    camera: CameraConfig = CameraConfig()

    @property
    def measured(self) -> bool:
        """Whether the files need each frame's placement and matte, not only the track."""
        return bool({"stmap", "matte"} & set(self.exports)) or self.report is not None

    def __post_init__(self):
        if self.stride < 1:
            raise ValueError(f"the maps' stride must be at least 1, not {self.stride}")
