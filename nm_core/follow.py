"""Following a flat marker from one video frame to the next without keypoint detection.

The image is pulled back onto the marker's working grid along the last frame's homography,
and the marker's corner points are followed into it by pyramidal Lucas-Kanade flow on
light-normalised fine detail (``fine_detail``), forwards and back. Where the points agree
with one homography, the marker is flat and that homography is the correction: each frame is
measured against the marker itself, not against the last frame, so errors do not pile up
from frame to frame. Where they do not agree (a bend, an occluder over much of it, a
marker that moved beyond the flow's reach), there is no answer and the caller detects
keypoints as usual. It costs a pull-back and a few hundred points' flow where SIFT would
describe the whole window.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .filters import detail8, fine_detail
from .geometry import apply_homography, centre_scale, inside, normalised_homography, rectify, scale_matrix
from .images import content_key, remembered


@dataclass(frozen=True)
class FollowConfig:
    max_side: int = 320        # longer side of the working grid (no finer than the marker is shown)
    points: int = 400          # corner points of the marker followed
    window: int = 21           # Lucas-Kanade window, working px
    levels: int = 3            # pyramid levels (on fine detail the reach is about 20 working px)
    round_trip: float = 0.3    # a point followed back must land this close to where it started
    inlier: float = 0.5        # working px from the points' homography that counts as agreeing
                               # (at 1 px, bends of a pixel were taken for flat and the edit misfit)
    min_points: int = 40       # fewer followed points: no answer
    min_agree: float = 0.8     # share of the followed points that must agree with one homography
    min_followed: float = 0.6  # share of all points that must be followed
    again: float = 0.25        # a correction that turns or scales a corner more than this (working
                               # px, beyond its shift) is followed once more: one pass under-shoots a turn
    passes: int = 3            # at most this many passes


@dataclass(frozen=True)
class _MarkerPoints:
    detail: np.ndarray   # the working-size marker's fine detail, uint8 (h, w)
    points: np.ndarray   # its corner points (n, 1, 2) float32, away from the border


_CACHE: dict[tuple, _MarkerPoints] = {}   # the last few markers and sizes (a video asks every frame)


def _marker_points(marker: np.ndarray, h: int, w: int, config: FollowConfig) -> _MarkerPoints:
    def make() -> _MarkerPoints:
        mk = cv2.resize(marker, (w, h), interpolation=cv2.INTER_AREA) if (h, w) != marker.shape[:2] else marker
        # the border band mixes in the background once pulled back: no points there
        b = config.window // 2 + 2
        mask = np.zeros((h, w), np.uint8)
        mask[b:-b, b:-b] = 1
        gray = cv2.cvtColor(mk, cv2.COLOR_RGB2GRAY)
        pts = cv2.goodFeaturesToTrack(gray, config.points, 0.01, max(4.0, max(h, w) / 50), mask=mask)
        return _MarkerPoints(detail8(fine_detail(mk)), np.zeros((0, 1, 2), np.float32) if pts is None else pts)
    return remembered(_CACHE, (content_key(marker), h, w, config.points, config.window), make)


def working_size(hm: int, wm: int, H: np.ndarray, max_side: int) -> tuple[int, int]:
    """The marker's working grid ``(h, w)`` under ``H``: at most ``max_side`` long and no finer
    than the marker is shown at its centre, in steps of about 12% (so that a zooming video
    reuses the same marker points)."""
    shown = centre_scale(H, hm, wm)
    s = min(1.0, max_side / max(hm, wm), shown if np.isfinite(shown) and shown > 0 else 1.0)
    s = min(1.0, 2.0 ** (np.round(np.log2(s) * 6) / 6))
    return max(16, round(hm * s)), max(16, round(wm * s))


def follow(marker: np.ndarray, image: np.ndarray, H: np.ndarray,
           config: FollowConfig = FollowConfig()) -> np.ndarray | None:
    """The marker->image homography ``(3, 3)`` of a flat ``marker`` ``(Hm, Wm, 3)`` in
    ``image`` ``(H, W, 3)``, near where the last frame's homography ``H`` ``(3, 3)`` put it;
    None where the followed points do not agree on one (see the module's docstring)."""
    hm, wm = marker.shape[:2]
    h, w = working_size(hm, wm, H, config.max_side)
    mp = _marker_points(marker, h, w, config)
    if len(mp.points) < config.min_points:
        return None
    S = scale_matrix(w / wm, h / hm)
    got = _followed(mp, image, H @ np.linalg.inv(S), config)
    if got is None:
        return None
    M, moved = got
    for _ in range(config.passes - 1):
        if moved <= config.again:
            break
        more = _followed(mp, image, M, config)
        if more is None:
            break
        M, moved = more
    out = M @ S
    return out / out[2, 2]


def _followed(mp: _MarkerPoints, image: np.ndarray, M: np.ndarray,
              config: FollowConfig) -> tuple[np.ndarray, float] | None:
    """One pass: the marker's points followed into ``image`` pulled back through ``M`` ``(3,
    3)`` (working grid -> image); the corrected working grid -> image homography and how far
    the correction moves the grid's corners beyond its mean shift (working px), or None."""
    h, w = mp.detail.shape
    pulled = detail8(fine_detail(rectify(image, M, (h, w))))
    lk = dict(winSize=(config.window, config.window), maxLevel=config.levels,
              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    p0 = mp.points
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(mp.detail, pulled, p0, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(pulled, mp.detail, p1, None, **lk)
    src, dst = p0.reshape(-1, 2).astype(np.float64), p1.reshape(-1, 2).astype(np.float64)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) \
        & (np.linalg.norm(back.reshape(-1, 2) - p0.reshape(-1, 2), axis=1) < config.round_trip) \
        & inside(apply_homography(M, dst), *image.shape[:2])
    n = int(ok.sum())
    if n < max(config.min_points, config.min_followed * len(src)):
        return None
    src, dst = src[ok], dst[ok]
    G, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, config.inlier, maxIters=2000, confidence=0.999)
    G = normalised_homography(G)
    if G is None or mask is None:
        return None
    agree = np.linalg.norm(apply_homography(G, src) - dst, axis=1) < config.inlier
    if agree.sum() < max(config.min_points, config.min_agree * n):
        return None
    # the least-squares fit to the agreeing points (MAGSAC's weighted model sits off it)
    G = normalised_homography(cv2.findHomography(src[agree], dst[agree], 0)[0])
    if G is None:
        return None
    corners = np.float64([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    d = apply_homography(G, corners) - corners
    return M @ G, float(np.abs(d - d.mean(0)).max())
