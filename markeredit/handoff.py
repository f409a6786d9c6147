"""What the commands hand to other tools, gathered frame by frame as they run: the exports
(``exports.py``) fed from the render step, and the track report's per-frame measures."""
from __future__ import annotations

import contextlib
import heapq
import os
from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np

from .camera import CameraConfig, Sighting
from .composite import Composited
from .exports import Exports, MarkerFrame
from .report import THUMB_WIDTH, corner_gap
from .track import FrameTrack
from .tracker import TrackState

WORST_SHOWN = 6   # frames the report shows as thumbnails
LOST = 1000.0     # a lost marker's badness: worse than anything a found one can show


def badness(track: FrameTrack, marker_hw: tuple[int, int], coverage: float,
            before: Sequence[np.ndarray | None]) -> float:
    """How much a frame's track of one marker deserves a look, in about pixels: its corners'
    jerk (the second difference from the two frames ``before``, oldest first), how far they
    are from the homography's (``report.corner_gap``), and 100 per unit of doubt
    (1 - confidence) and of matte coverage; ``LOST`` where the marker was not found."""
    if not track.visible or track.corners is None:
        return LOST
    c = np.asarray(track.corners, np.float64)
    score = 100.0 * (1.0 - track.confidence) + 100.0 * coverage + corner_gap(track, marker_hw)
    if all(b is not None for b in before):
        score += float(np.linalg.norm(c - 2 * before[1] + before[0], axis=-1).max())
    return score


def open_exports(base: str | os.PathLike, formats: Sequence[str], fps: float, frame_hw: tuple[int, int],
                 markers: Sequence[np.ndarray], names: Sequence[str] | None, inputs: tuple,
                 overwrite: bool, camera: CameraConfig = CameraConfig()):
    """An ``Exports`` beside ``base`` for ``formats`` (a null context when there are none);
    ``camera``: how the camera export is solved."""
    if not formats:
        return contextlib.nullcontext(None)
    return Exports(base, formats, fps, frame_hw[::-1], [m.shape[1::-1] for m in markers],
                   names=names, overwrite=overwrite, inputs=inputs, camera=camera, pictures=markers)


def marker_frame(track: FrameTrack, drawn: Composited | None, frame_hw: tuple[int, int]) -> MarkerFrame:
    """One marker's export record of a frame: its track record and, where it was drawn, its
    marker coordinates, visibility and matte over the whole frame (NaN, 0, 0 elsewhere)."""
    if drawn is None:
        return MarkerFrame(track)
    H, W = frame_hw
    coords = np.full((H, W, 2), np.nan, np.float32)
    alpha, matte = np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)
    if drawn.roi is not None:
        x0, y0, x1, y1 = drawn.roi
        coords[y0:y1, x0:x1] = drawn.coords
        alpha[y0:y1, x0:x1] = drawn.visibility
        if drawn.matte is not None:
            matte[y0:y1, x0:x1] = drawn.matte
    return MarkerFrame(track, coords, alpha, matte)


def export_frame(ex: Exports, index: int, tracks: Sequence[FrameTrack], drawn: Sequence[Composited] | None,
                 frame_hw: tuple[int, int], states: Sequence[TrackState] | None = None) -> None:
    """Frame ``index`` into the exports: each marker's track record and, where the formats
    need a whole frame (STMaps, mattes), what was drawn for it (``marker_frame``); for the
    camera, the dense map's confident points of each state (``sighting``)."""
    dense = drawn is not None and bool({"stmap", "matte"} & ex.formats)
    records = [marker_frame(t, drawn[k] if dense else None, frame_hw) for k, t in enumerate(tracks)]
    if states is not None and "camera" in ex.formats:
        records = [replace(r, sighting=sighting(s)) for r, s in zip(records, states)]
    ex.add(index, records)


CAMERA_GRID = 24         # dense points per marker side that the camera is fitted to
CAMERA_CONFIDENT = 0.5   # the map's confidence those points need


def sighting(state: TrackState) -> Sighting | None:
    """The camera export's view of one state: a grid of its dense map's confident points, None
    where it has no map (then the homography stands for it) or is not visible."""
    if not state.visible or state.map is None or state.confidence is None:
        return None
    hm, wm = state.map.shape[:2]
    ys = np.linspace(0, hm - 1, CAMERA_GRID).round().astype(int)
    xs = np.linspace(0, wm - 1, CAMERA_GRID).round().astype(int)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    frame_pts = state.map[yy, xx].reshape(-1, 2).astype(np.float64)
    keep = (state.confidence[yy, xx].ravel() >= CAMERA_CONFIDENT) & np.isfinite(frame_pts).all(-1)
    if keep.sum() < CAMERA_GRID:
        return None
    marker_pts = np.stack([xx.ravel(), yy.ravel()], -1).astype(np.float64)
    return Sighting(state.index, state.homography, marker_pts[keep], frame_pts[keep])


def matte_coverage(drawn: Composited) -> float:
    """The share of the marker's pixels in the frame that the matte says are covered (0 where
    nothing was measured)."""
    if drawn.roi is None or drawn.matte is None:
        return 0.0
    on = np.isfinite(drawn.coords).all(-1)
    return float(drawn.matte[on].mean()) if on.any() else 0.0


class ReportData:
    """What the track report needs beyond the track itself: each marker's matte coverage per
    frame, and thumbnails of the worst frames (``badness``, of the marker that looks worst),
    kept small as they come."""

    def __init__(self, marker_hws: Sequence[tuple[int, int]]):
        self.marker_hws = list(marker_hws)
        self.coverage: list[list[float]] = [[] for _ in self.marker_hws]
        self._corners: list[list[np.ndarray | None]] = [[None, None] for _ in self.marker_hws]
        self._worst: list[tuple[float, int, np.ndarray]] = []   # a heap of the worst frames, best on top

    def add(self, index: int, tracks: Sequence[FrameTrack], drawn: Sequence[Composited] | None,
            view: np.ndarray) -> None:
        """Frame ``index``: each marker's record and what was drawn, and the picture to show
        of it (the debug view)."""
        scores = []
        for k, t in enumerate(tracks):
            cov = matte_coverage(drawn[k]) if drawn is not None else 0.0
            self.coverage[k].append(cov)
            scores.append(badness(t, self.marker_hws[k], cov, self._corners[k]))
            now = np.asarray(t.corners, np.float64) if t.visible and t.corners is not None else None
            self._corners[k] = [self._corners[k][1], now]
        score = max(scores)
        if len(self._worst) < WORST_SHOWN or score > self._worst[0][0]:
            h, w = view.shape[:2]
            small = cv2.resize(view, (THUMB_WIDTH, max(1, round(h * THUMB_WIDTH / w))), interpolation=cv2.INTER_AREA)
            item = (score, -index, small)   # on a tie, the earlier frame is kept
            if len(self._worst) < WORST_SHOWN:
                heapq.heappush(self._worst, item)
            else:
                heapq.heapreplace(self._worst, item)

    def thumbnails(self) -> list[tuple[int, np.ndarray]]:
        """``(frame index, picture)`` of the worst frames, in frame order."""
        return sorted((-i, img) for _, i, img in self._worst)
