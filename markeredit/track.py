"""Per-frame marker tracks and their file formats (JSON records, corner-pin CSV)."""
from __future__ import annotations

import csv
import io
import json
from dataclasses import asdict, dataclass

import numpy as np

from nm_core.geometry import marker_corners  # noqa: F401 (part of this module's API)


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


def map_corners(m: np.ndarray, H: np.ndarray) -> np.ndarray | None:
    """The four outer corners ``(4, 2)`` of the surface a dense map ``(hm, wm, 2)`` describes,
    or None where the map does not reach a corner. Each is extrapolated from an affine fit to
    the map over a patch near the corner (4% to 20% of the marker's smaller side in from it):
    the outermost band of a dense map is its least reliable part, and on a bent marker the
    best-fit homography ``H``'s corners are not where the marker's are."""
    hm, wm = m.shape[:2]
    side = min(hm, wm)
    lo, hi = max(1, round(0.04 * side)), max(round(0.04 * side) + 4, round(0.2 * side))
    if hi > side:
        return marker_corners(H, hm, wm)
    out = []
    for ys, xs, corner in ((slice(lo, hi), slice(lo, hi), (-0.5, -0.5)),
                           (slice(lo, hi), slice(wm - hi, wm - lo), (wm - 0.5, -0.5)),
                           (slice(hm - hi, hm - lo), slice(wm - hi, wm - lo), (wm - 0.5, hm - 0.5)),
                           (slice(hm - hi, hm - lo), slice(lo, hi), (-0.5, hm - 0.5))):
        yy, xx = np.mgrid[ys, xs]
        p = m[ys, xs].reshape(-1, 2).astype(np.float64)
        ok = np.isfinite(p).all(1)
        if ok.sum() < 10:
            return None
        A = np.stack([np.ones(yy.size), xx.ravel(), yy.ravel()], 1)
        coef = np.linalg.lstsq(A[ok], p[ok], rcond=None)[0]
        out.append(np.array([1.0, *corner]) @ coef)
    return np.array(out)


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
