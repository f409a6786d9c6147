"""Per-frame marker tracks and their file formats (JSON records, corner-pin CSV)."""
from __future__ import annotations

import csv
import io
import json
from dataclasses import asdict, dataclass

import numpy as np

from nm_core.geometry import apply_homography, homography_map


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


def marker_corners(H: np.ndarray, hm: int, wm: int) -> np.ndarray:
    """The four outer corners ``(4, 2)`` of an ``hm x wm`` marker (pixel edges) through ``H``."""
    c = np.float64([[0, 0], [wm, 0], [wm, hm], [0, hm]]) - 0.5
    return apply_homography(H, c)


def map_corners(m: np.ndarray, H: np.ndarray) -> np.ndarray | None:
    """The four outer corners ``(4, 2)`` of the surface a dense map ``(hm, wm, 2)`` describes:
    the best-fit homography ``H``'s corners moved by the map's mean departure from ``H`` over a
    small patch at each corner (robust to the map's per-pixel noise), or None where the map
    does not reach a corner. On a bent marker these are where its corners really are, which a
    best-fit homography's are not."""
    hm, wm = m.shape[:2]
    k = max(2, min(hm, wm) // 40)
    d = m - homography_map(H, hm, wm)
    patches = (d[:k, :k], d[:k, -k:], d[-k:, -k:], d[-k:, :k])
    off = np.stack([p.reshape(-1, 2).mean(0) for p in patches])
    return marker_corners(H, hm, wm) + off if np.isfinite(off).all() else None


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
