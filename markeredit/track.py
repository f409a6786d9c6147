"""Per-frame marker tracks and their file formats: JSON records, corner-pin CSV, dense maps."""
from __future__ import annotations

import csv
import io
import json
import zipfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from nm_core.geometry import homography_map

from .diskarray import DiskArray
from .tracker import TrackState


@dataclass(frozen=True)
class FrameTrack:
    """The marker in one frame. homography: marker->frame (3, 3) or None when not visible;
    corners: the marker's outer corners (top-left, top-right, bottom-right, bottom-left)
    in frame pixels, or None."""

    index: int
    time: float
    visible: bool
    confidence: float
    homography: list | None
    corners: list | None


def tracks_to_json(meta: dict, names: list[str], sizes: list[list[int]],
                   tracks: list[list[FrameTrack]]) -> str:
    """The track file: ``meta`` and one track per marker, ``{"marker", "marker_size" (w, h),
    "frames": [FrameTrack, ...]}``."""
    out = [{"marker": n, "marker_size": sz, "frames": [asdict(t) for t in tr]}
           for n, sz, tr in zip(names, sizes, tracks)]
    return json.dumps({**meta, "tracks": out}, indent=1)


def tracks_to_csv(tracks: list[list[FrameTrack]]) -> str:
    """Corner pins, one row per marker and frame: marker (its index), frame, time, visible,
    then x, y of the corners top-left, top-right, bottom-right, bottom-left (empty where
    not visible)."""
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(["marker", "frame", "time", "visible", "x_tl", "y_tl", "x_tr", "y_tr", "x_br", "y_br",
                "x_bl", "y_bl"])
    for k, tr in enumerate(tracks):
        for t in tr:
            pts = [f"{v:.3f}" for c in t.corners for v in c] if t.corners else [""] * 8
            w.writerow([k, t.index, f"{t.time:.6f}", int(t.visible), *pts])
    return out.getvalue()


def frame_record(state: TrackState, fps: float, marker_hw: tuple[int, int]) -> FrameTrack:
    """The track file's record of one frame's state."""
    if not state.visible:
        return FrameTrack(state.index, state.index / fps, False, round(state.mean_confidence, 4), None, None)
    corners = state.outer_corners(marker_hw)
    return FrameTrack(state.index, state.index / fps, True, round(state.mean_confidence, 4),
                      state.homography.tolist(), corners.round(3).tolist())


def map_grid(marker_hw: tuple[int, int], stride: int) -> tuple[int, int]:
    """The saved grid of a marker's dense map: ``(ceil(Hm/stride), ceil(Wm/stride))``."""
    return -(-marker_hw[0] // stride), -(-marker_hw[1] // stride)


def map_sample(s: TrackState, marker_hw: tuple[int, int], stride: int) -> tuple[np.ndarray, np.ndarray]:
    """A state's dense map and confidence on the saved grid (``map_grid``): ``(gh, gw, 2)``
    float32 and ``(gh, gw)`` float16; NaN and 0 where the marker is not visible."""
    hm, wm = marker_hw
    grid = map_grid(marker_hw, stride)
    if not s.visible:
        return np.full((*grid, 2), np.nan, np.float32), np.zeros(grid, np.float16)
    m = s.map if s.map is not None else homography_map(s.homography, hm, wm)
    c = s.confidence if s.confidence is not None else np.ones((hm, wm))
    return m[::stride, ::stride].astype(np.float32), c[::stride, ::stride].astype(np.float16)


class MapArchive:
    """The dense maps of a track (``--maps``), kept on disk frame by frame and written as one
    ``.npz``: for marker ``k``, ``maps_k`` float32 ``(frames, gh, gw, 2)``, ``confidence_k``
    float16 ``(frames, gh, gw)``, ``marker_size_k`` (w, h); and ``stride``."""

    def __init__(self, folder: Path, marker_hws: Sequence[tuple[int, int]], stride: int):
        self.marker_hws, self.stride, self.frames = list(marker_hws), stride, 0
        self.stores = [(DiskArray(folder / f"maps{k}.raw", (*map_grid(hw, stride), 2), np.float32),
                        DiskArray(folder / f"conf{k}.raw", map_grid(hw, stride), np.float16))
                       for k, hw in enumerate(self.marker_hws)]

    def add(self, states: Sequence[TrackState]) -> None:
        """One frame: each marker's state, in order."""
        for (maps, conf), s, hw in zip(self.stores, states, self.marker_hws):
            maps[self.frames], conf[self.frames] = map_sample(s, hw, self.stride)
        self.frames += 1

    def write(self, path: Path) -> None:
        """Stream the archive into ``path`` (a temporary file the caller renames)."""
        with zipfile.ZipFile(path, "w") as z:
            for k, ((maps, conf), (hm, wm)) in enumerate(zip(self.stores, self.marker_hws)):
                for name, store in ((f"maps_{k}", maps), (f"confidence_{k}", conf)):
                    with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                        store.write_npy(f, self.frames)
                with z.open(f"marker_size_{k}.npy", "w") as f:
                    np.lib.format.write_array(f, np.array([wm, hm]))
            with z.open("stride.npy", "w") as f:
                np.lib.format.write_array(f, np.array(self.stride))

    def close(self) -> None:
        for maps, conf in self.stores:
            maps.close()
            conf.close()
