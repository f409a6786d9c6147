"""The temporal model: warm starts, re-acquisition, smoothing without lag, fading.

Each frame starts from the previous frame's correspondence when the matcher accepts a
start (the neural ones do) and the marker was visible; when confidence falls (the marker
leaves and re-enters, a cut) the tracker re-acquires from scratch. The marker's four corners
are smoothed by an adaptive constant-velocity filter (CornerFilter): small residuals against
the predicted motion are jitter and are damped, large ones are real changes and are followed
at once, so a still marker does not shake and a moving one does not lag. The smoothing is
applied to the dense map as the homography that moves the raw corners to the smoothed ones,
so bends survive it.
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass

import cv2
import numpy as np

from nm_core import Correspondence
from nm_core.geometry import apply_homography

from .track import marker_corners


@dataclass(frozen=True)
class TrackerConfig:
    min_visible: float = 0.02       # share of marker pixels with confidence >= 0.5 to count as seen
    reacquire_below: float = 0.4    # mean confidence under which a warm start is retried cold
    corner_noise: float = 0.5       # pixels of corner jitter the filter smooths away
    min_gain: float = 0.25          # the filter's gain for residuals well inside the noise
    velocity_gain: float = 0.3      # how fast the filter's velocity follows a change
    fade_seconds: float = 0.2       # inserts fade in over this time after (re)acquisition
    smooth: bool = True


@dataclass(frozen=True)
class TrackState:
    """The marker in one frame.

    map ``(Hm, Wm, 2)`` and confidence ``(Hm, Wm)`` after smoothing; homography ``(3, 3)``
    (smoothed) or None; visible; alpha in [0, 1], the opacity an insert gets (fades);
    mean_confidence over the visible pixels; reacquired: whether this frame started cold.
    """

    index: int
    map: np.ndarray | None          # None where the homography says all (a planar match)
    confidence: np.ndarray | None
    homography: np.ndarray | None
    visible: bool
    alpha: float
    mean_confidence: float
    reacquired: bool


class CornerFilter:
    """An adaptive alpha-beta (g-h) filter with a constant-velocity model, per coordinate.

    Each frame the corners are predicted from their velocity; the measurement corrects the
    prediction by a gain that grows with the size of the surprise: residuals below
    ``noise`` pixels (jitter) are mostly ignored, residuals of several ``noise`` are taken
    whole (a real change of motion). Constant motion is followed without lag, which a plain
    low-pass filter cannot do.
    """

    def __init__(self, noise: float, min_gain: float, velocity_gain: float):
        self.noise, self.min_gain, self.velocity_gain = noise, min_gain, velocity_gain
        self.x = self.v = None

    def reset(self) -> None:
        self.x = self.v = None

    def __call__(self, z: np.ndarray) -> np.ndarray:
        if self.x is None:
            self.x = z.copy()
            return z
        if self.v is None:
            self.v, self.x = z - self.x, z.copy()
            return z
        pred = self.x + self.v
        r = z - pred
        gain = np.clip(np.abs(r) / (3 * self.noise), self.min_gain, 1.0)
        self.x = pred + gain * r
        self.v = self.v + self.velocity_gain * gain * r
        return self.x.copy()


def _is_planar(c: Correspondence, tol: float = 0.01) -> bool:
    """Whether the dense map is the homography's own (classical matchers), on a coarse grid."""
    from nm_core.geometry import pixel_grid

    grid = pixel_grid(*c.map.shape[:2])[::8, ::8]
    d = np.abs(apply_homography(c.homography, grid) - c.map[::8, ::8])
    return bool(np.nanmax(d, initial=0.0) < tol)


def _accepts_init(matcher) -> bool:
    try:
        return "init" in inspect.signature(matcher.match).parameters
    except (TypeError, ValueError):
        return False


class MarkerTracker:
    """Follow one marker through frames given in order (forward or backward)."""

    def __init__(self, matcher, marker: np.ndarray, fps: float, config: TrackerConfig = TrackerConfig(),
                 shown: bool = False):
        """shown: the marker is known to be in the first frame (a crop of it), so an insert
        starts fully opaque instead of fading in."""
        self.matcher, self.marker, self.cfg = matcher, marker, config
        self.fps = fps
        self.warm = _accepts_init(matcher)
        self.filter = CornerFilter(config.corner_noise, config.min_gain, config.velocity_gain)
        self.prev: Correspondence | None = None
        self.alpha = 1.0 if shown else 0.0
        self.index = -1

    def _seen(self, c: Correspondence) -> tuple[bool, float]:
        vis = c.confidence >= 0.5
        share = float(vis.mean())
        mean = float(c.confidence[vis].mean()) if vis.any() else 0.0
        return c.homography is not None and share >= self.cfg.min_visible, mean

    def update(self, frame: np.ndarray) -> TrackState:
        """Track the marker into the next frame."""
        self.index += 1
        # re-acquisition: the marker was lost in the last frame, or the warm start failed
        reacquired = self.prev is None
        c = None
        if self.warm and self.prev is not None:
            c = self.matcher.match(self.marker, frame, init=self.prev.map)
            seen, mean = self._seen(c)
            reacquired = not (seen and mean >= self.cfg.reacquire_below)
        if c is None or reacquired:
            c = self.matcher.match(self.marker, frame)
        seen, mean = self._seen(c)
        if not seen:
            self.prev = None
            self.filter.reset()
            self.alpha = 0.0
            return TrackState(self.index, None, None, None, False, 0.0, mean, reacquired)
        if reacquired and self.prev is None:
            self.filter.reset()
        self.prev = c
        hm, wm = self.marker.shape[:2]
        H, m = c.homography, c.map
        if _is_planar(c):
            m = None  # nothing beyond the homography: compositing can skip the dense inversion
        if self.cfg.smooth:
            raw = marker_corners(H, hm, wm)
            smooth = self.filter(raw.reshape(-1)).reshape(4, 2)
            D = cv2.getPerspectiveTransform(raw.astype(np.float32), smooth.astype(np.float32))
            H = D @ H
            if m is not None:
                m = apply_homography(D, m).astype(np.float32)
        step = 1.0 / max(self.cfg.fade_seconds * self.fps, 1.0)
        # confidence of 0.5 and below fades an insert out; 0.8 and above shows it fully
        target = float(np.clip((mean - 0.5) / 0.3, 0.0, 1.0)) if mean < 0.8 else 1.0
        # the video's first frame starts at full strength: there is nothing to pop from
        self.alpha = target if self.index == 0 else min(target, self.alpha + step)
        return TrackState(self.index, m, c.confidence, H / H[2, 2], True, self.alpha, mean, reacquired)
