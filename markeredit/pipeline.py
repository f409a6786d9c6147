"""Library entry points of markeredit; the CLI only parses arguments and reports."""
from __future__ import annotations

import os
from typing import Iterator

import numpy as np

from .track import FrameTrack, frame_record
from .video import VideoInfo, probe, read_frames


def track_video(video: str | os.PathLike, marker: np.ndarray, matcher,
                progress: bool = True) -> Iterator[FrameTrack]:
    """Yield one FrameTrack per frame of ``video``, streaming (one frame in memory).

    Each frame is matched on its own by ``matcher`` (an nm_core Matcher).
    """
    from tqdm import tqdm

    info: VideoInfo = probe(video)
    frames = read_frames(video)
    for i, frame in enumerate(tqdm(frames, total=info.frames, desc="track", unit="frame",
                                   disable=not progress)):
        yield frame_record(i, info.fps, matcher.match(marker, frame), marker.shape)
