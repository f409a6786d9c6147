"""The temporal model: warm starts, re-acquisition, smoothing without lag, fading.

Each frame starts from the previous frame's correspondence when the marker was visible (the
network refines it, SIFT searches a window around it, the polish may start from it); when confidence falls (the marker
leaves and re-enters, a cut) the tracker re-acquires from scratch. The tracker's raw states
are then smoothed by ``Smoother``: fixed-lag Savitzky-Golay smoothing of the four corners,
which does not lag behind motion because the fit is centred (the output is a few frames
behind the input, the content is not). The smoothing is applied to the dense map as the
homography that moves the raw corners to the smoothed ones, so bends survive it; a bent
marker's corners, measured on its outline (``outline.py``), move with the map. Where the
smoothing would show the marker worse in the frame than the measurement (a hand-held camera's
shake), the frame keeps its measurement.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from nm_core import Correspondence
from nm_core.correspondence import VISIBLE, Matcher
from nm_core.geometry import (apply_homography, homography_map, inside, is_homography_map, map_corners,
                              marker_corners)
from nm_core.metrics import band_correlation

from .outline import OFF_MAP, Outline
from .warpmap import untangle


# An insert's opacity follows the track's mean confidence: gone at VISIBLE and below, full
# from FULLY_SHOWN up, linear between.
FULLY_SHOWN = 0.8


@dataclass(frozen=True)
class TrackerConfig:
    min_visible: float = 0.02       # share of marker pixels visible (confidence >= VISIBLE) to count as seen
    reacquire_below: float = 0.4    # mean confidence under which a warm start is retried cold
    smooth_radius: int = 3          # frames before and after that a frame's corners are fitted to
    smooth_degree: int = 2          # degree of that fit: exact for constant acceleration
    outline: bool = True            # measure the corners on the marker's outline (outline.py)
    fade_seconds: float = 0.2       # inserts fade in over this time after (re)acquisition
    smooth: bool = True
    remember_seconds: float = 1.0   # after a loss, the last seen map is where a search starts for this long
    relock_frames: int = 12         # a fix re-anchors the track this many frames before and after it


@dataclass(frozen=True)
class TrackState:
    """The marker in one frame.

    map ``(Hm, Wm, 2)`` and confidence ``(Hm, Wm)`` after smoothing; homography ``(3, 3)``
    (smoothed) or None; visible; alpha in [0, 1], the opacity an insert gets (fades);
    mean_confidence over the visible pixels; reacquired: whether the marker was not followed from
    the last frame here (found from scratch, or from the last frame it was seen in);
    corners ``(4, 2)``: the marker's outer corners in the frame (measured on its outline where
    the frame shows it, see ``outline.py``; smoothed), or None (then the homography's);
    exact: a known placement (a keyframe's or a fix's corners), which smoothing keeps as it is.
    """

    index: int
    map: np.ndarray | None = None         # None where the homography says all (a planar match)
    confidence: np.ndarray | None = None
    homography: np.ndarray | None = None
    visible: bool = False
    alpha: float = 0.0
    mean_confidence: float = 0.0
    reacquired: bool = False
    corners: np.ndarray | None = None
    exact: bool = False

    def outer_corners(self, marker_hw: tuple[int, int]) -> np.ndarray:
        """The marker's outer corners ``(4, 2)`` in the frame: the surface's own where measured
        (``corners``), else the homography's. For a visible state."""
        return self.corners if self.corners is not None else marker_corners(self.homography, *marker_hw)

    @staticmethod
    def placed(index: int, homography: np.ndarray) -> "TrackState":
        """The marker exactly where ``homography`` puts it, fully shown: a known placement,
        not a tracked one (an edit's keyframe, corners given by hand)."""
        return TrackState(index, homography=homography / homography[2, 2], visible=True, alpha=1.0,
                          mean_confidence=1.0, exact=True)


@dataclass
class Tally:
    """What a user must check of one marker's track: frames it was ``seen`` in, times it was
    ``refound`` after being lost, and frames seen but ``doubtful`` (mean confidence under
    ``FULLY_SHOWN``: an insert there is faded)."""

    seen: int = 0
    refound: int = 0
    doubtful: int = 0
    _was_lost: bool = field(default=False, init=False, repr=False, compare=False)

    @staticmethod
    def of(states: Sequence[TrackState]) -> Tally:
        """The tally of one marker's states, in frame order."""
        t = Tally()
        for s in states:
            t.add(s)
        return t

    def add(self, s: TrackState) -> None:
        """Count the next frame's state."""
        if not s.visible:
            self._was_lost = self.seen > 0   # a marker that comes into view later was not lost
            return
        self.seen += 1
        self.refound += self._was_lost
        self.doubtful += s.mean_confidence < FULLY_SHOWN
        self._was_lost = False


def _fit_centre(t: np.ndarray, y: np.ndarray, degree: int) -> np.ndarray:
    """Value at t = 0 of the least-squares polynomial through ``(t, y)``; y ``(n, d)``."""
    d = min(degree, len(t) - 1)
    A = np.vander(t.astype(np.float64), d + 1, increasing=True)
    return np.linalg.lstsq(A, y, rcond=None)[0][0]


SMOOTH_CHECKED = 0.25   # frame pixels: a smoothing that moves a corner further is checked ...
SMOOTH_WORSE = 0.03     # ... and undone where it shows the marker worse by this (band correlation)
CORNER_SLACK = 1.5      # frame pixels: the most a bent marker's smoothed bend strays from the frame's own


def _clamp(v: np.ndarray, most: float) -> np.ndarray:
    """Vectors ``(n, 2)`` shortened to at most ``most`` long."""
    return v * np.minimum(1.0, most / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9))


def _on_surface(corners: np.ndarray, m: np.ndarray | None, H: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """``corners`` ``(4, 2)`` moved to within ``OFF_MAP`` of the corners of the surface the map
    ``m`` (None: the homography ``H``) draws."""
    surface = map_corners(m, H) if m is not None else None
    surface = marker_corners(H, *hw) if surface is None else surface
    return surface + _clamp(corners - surface, OFF_MAP)


class Smoother:
    """Fixed-lag smoothing of the marker's corners (Savitzky-Golay, in a stream).

    A frame's corners are replaced by the value of a low-degree polynomial fitted to the
    corners of the ``radius`` frames before and after it (within the same visible run), so the
    output is ``radius`` frames behind the input. A centred fit does not lag behind motion
    (it is exact for motion of its degree) while averaging the measurement noise away.

    A hand-held camera's shake is motion that no low-degree fit follows: smoothed away, it
    leaves the track pixels off the marker. So where the frames are pushed
    with the states and the smoothing moves a corner by more than ``SMOOTH_CHECKED`` px, the
    smoothed placement is kept only if it shows the marker (``band_correlation``) about as well
    as the measured one; else the frame keeps its measurement.
    """

    def __init__(self, marker_hw: tuple[int, int], radius: int = 3, degree: int = 2,
                 marker: np.ndarray | None = None):
        """marker: the marker as printed ``(Hm, Wm, 3)``, to check the smoothing against the
        frames (None: not checked)."""
        self.hw, self.radius, self.degree, self.marker = marker_hw, radius, degree, marker
        self.buf: list = []      # (payload, state, frame) awaiting their future neighbours
        self.past: list = []     # the last ``radius`` emitted raw states, as past context

    def _smooth(self, i: int, window: list[TrackState], frame: np.ndarray | None) -> TrackState:
        s = window[i]
        if not s.visible or self.radius == 0 or s.exact:
            return s
        hm, wm = self.hw
        corners = [marker_corners(w.homography, hm, wm) if w.visible else None for w in window]
        lo = i
        while lo > 0 and self._joined(corners[lo - 1], corners[lo], window[lo]):
            lo -= 1
        hi = i
        while hi < len(window) - 1 and self._joined(corners[hi], corners[hi + 1], window[hi + 1]):
            hi += 1
        if hi - lo < 2:
            return s
        pts = np.stack([c.reshape(-1) for c in corners[lo:hi + 1]])
        t = np.arange(lo, hi + 1) - i
        smooth = _fit_centre(t, pts, self.degree).reshape(4, 2)
        raw = pts[i - lo].reshape(4, 2)
        D = cv2.getPerspectiveTransform(raw.astype(np.float32), smooth.astype(np.float32))
        H = D @ s.homography
        m = None if s.map is None else apply_homography(D, s.map).astype(np.float32)
        # A bent marker's corners: where the map puts them, moved as the map is, plus their bend
        # (the offset from the homography's corners) smoothed over the same frames, within
        # CORNER_SLACK of this frame's: a folding print's bend changes by tens of pixels between
        # frames, and a pin smoothed past that leaves the surface every other output draws.
        bends = np.stack([(w.corners - c if w.corners is not None else np.zeros((4, 2))).reshape(-1)
                          for w, c in zip(window[lo:hi + 1], corners[lo:hi + 1])])
        change = _clamp(_fit_centre(t, bends, self.degree).reshape(4, 2) - bends[i - lo].reshape(4, 2), CORNER_SLACK)
        own = s.corners if s.corners is not None else raw
        H = H / H[2, 2]
        out = replace(s, homography=H, map=m, corners=_on_surface(apply_homography(D, own) + change, m, H, self.hw))
        checked = frame is not None and self.marker is not None \
            and float(np.linalg.norm(smooth - raw, axis=1).max()) > SMOOTH_CHECKED
        if checked and self._shows(s, frame) > self._shows(out, frame) + SMOOTH_WORSE:
            return s
        return out

    def _shows(self, s: TrackState, frame: np.ndarray) -> float:
        """How well ``s`` places the marker on ``frame``: the band correlation along its map."""
        hm, wm = self.hw
        m = s.map if s.map is not None else homography_map(s.homography, hm, wm)
        valid = inside(m, *frame.shape[:2])
        if s.confidence is not None:
            valid &= s.confidence >= VISIBLE
        return band_correlation(self.marker, frame, m, valid) if valid.any() else -1.0

    @staticmethod
    def _joined(a, b, later: TrackState) -> bool:
        """Whether two consecutive frames belong to one run: both seen, no re-acquisition
        between them, and no jump (a cut) of more than a fifth of the marker's size."""
        if a is None or b is None or later.reacquired:
            return False
        size = np.linalg.norm(a[2] - a[0])
        return float(np.abs(b - a).max()) < max(30.0, 0.2 * size)

    def push(self, payload, state: TrackState, frame: np.ndarray | None = None) -> list:
        """Add the next frame's raw state (and the frame, to check the smoothing against);
        returns the ``(payload, smoothed state)`` pairs that are now final (one per call once
        the lag is filled)."""
        self.buf.append((payload, state, frame))
        if len(self.buf) <= self.radius:
            return []
        return [self._emit()]

    def _emit(self):
        window = self.past + [st for _, st, _ in self.buf]
        i = len(self.past)
        payload, raw, frame = self.buf.pop(0)
        out = (payload, self._smooth(i, window[: i + 1 + self.radius], frame))
        self.past = (self.past + [raw])[-self.radius:] if self.radius else []
        return out

    def flush(self) -> list:
        """The remaining pairs at the end of the stream."""
        out = []
        while self.buf:
            out.append(self._emit())
        return out


def smoother(tracker: "MarkerTracker", config: "TrackerConfig") -> Smoother:
    """The smoothing of one tracker's states, as ``config`` asks."""
    r = config.smooth_radius if config.smooth else 0
    return Smoother(tracker.marker.shape[:2], r, config.smooth_degree, tracker.marker)


def track_many(items, trackers: list["MarkerTracker"], config: "TrackerConfig"):
    """Several markers through one stream: ``items`` yields ``(payload, frame)``; yields
    ``(payload, [smoothed state of each tracker])`` in order. All smoothers share the same
    fixed lag, so their outputs stay aligned frame by frame."""
    sms = [smoother(t, config) for t in trackers]

    def aligned(outs):
        for got in zip(*outs):
            yield got[0][0], [s for _, s in got]

    for payload, frame in items:
        yield from aligned([sm.push(payload, t.update(frame), frame) for sm, t in zip(sms, trackers)])
    yield from aligned([sm.flush() for sm in sms])


class MarkerTracker:
    """Follow one marker through frames given in order (forward or backward)."""

    def __init__(self, matcher: Matcher, marker: np.ndarray, fps: float, config: TrackerConfig = TrackerConfig(),
                 shown: bool = False, start: int = 0, step: int = 1,
                 placed: dict[int, np.ndarray] | None = None):
        """shown: the marker is known to be in the first frame (a crop of it), so an insert
        starts fully opaque instead of fading in. start, step: the first frame's index and
        the next one's offset (-1: backward). placed: frame index -> the marker's known
        marker->frame homography there, taken as it is, and followed on from."""
        self.matcher, self.marker, self.cfg = matcher, marker, config
        self.fps = fps
        self.warm = matcher.accepts_init
        self.prev: Correspondence | None = None
        self.last: tuple[int, Correspondence] | None = None   # the last frame seen, and its answer
        self.alpha = 1.0 if shown else 0.0
        self.index, self.step, self.first = start - step, step, True
        self.placed = placed or {}
        self.outline = Outline(marker) if config.outline else None

    def _seen(self, c: Correspondence) -> tuple[bool, float]:
        vis = c.visible
        share = float(vis.mean())
        mean = float(c.confidence[vis].mean()) if vis.any() else 0.0
        return c.homography is not None and share >= self.cfg.min_visible, mean

    def _sure(self, c: Correspondence) -> bool:
        seen, mean = self._seen(c)
        return seen and mean >= self.cfg.reacquire_below

    def _recent(self) -> bool:
        """Whether the marker was last seen within ``remember_seconds``."""
        return self.last is not None and abs(self.index - self.last[0]) <= self.cfg.remember_seconds * self.fps

    def _place(self, H: np.ndarray) -> TrackState:
        self.seed(H)
        return TrackState.placed(self.index, H)

    def seed(self, H: np.ndarray, m: np.ndarray | None = None) -> None:
        """Follow on from the known placement ``H`` ``(3, 3)`` (and dense map ``m``, a bent
        marker's; None: the homography's) of the marker in the frame just before the next one,
        as if it had been tracked there."""
        hm, wm = self.marker.shape[:2]
        m = homography_map(H, hm, wm) if m is None else m
        c = Correspondence(m.astype(np.float32), np.ones((hm, wm), np.float32), H)
        self.prev, self.last, self.alpha = c, (self.index, c), 1.0

    def place(self, s: TrackState) -> TrackState:
        """The next frame's state is known (a fix's, with the bend the track saw there): take
        it as it is, and follow on from it."""
        self.index += self.step
        self.first = False
        self.seed(s.homography, s.map)
        return replace(s, index=self.index)

    def update(self, frame: np.ndarray) -> TrackState:
        """Track the marker into the next frame."""
        self.index += self.step
        first, self.first = self.first, False
        if self.index in self.placed:
            return self._place(self.placed[self.index])
        # re-acquisition: the marker was lost in the last frame, or the warm start failed
        reacquired, sure = self.prev is None, False
        if self.warm and self.prev is not None:
            c = self.matcher.match(self.marker, frame, init=self.prev.map)
            sure = self._sure(c)
            reacquired = not sure
        elif self.warm and self._recent():
            # lost a moment ago: the marker is most likely still near where it was last seen
            c = self.matcher.match(self.marker, frame, init=self.last[1].map)
            sure = self._sure(c)
        if not sure:
            c = self.matcher.match(self.marker, frame)
        seen, mean = self._seen(c)
        if not seen:
            self.prev = None
            self.alpha = 0.0
            return TrackState(self.index, mean_confidence=mean, reacquired=reacquired)
        self.prev = c
        self.last = (self.index, c)
        hm, wm = self.marker.shape[:2]
        H, m = c.homography, c.map
        planar = is_homography_map(c.map, c.homography)
        if planar:
            m = None  # nothing beyond the homography: compositing can skip the dense inversion
        else:
            m = untangle(c.map, H)   # no folds or runaway stretches in what is drawn or exported
        # An exact homography's corners come from its fit to the whole marker, which the
        # outline's few dozen points do not beat once smoothed over time; a bent marker's are
        # extrapolated from the map's least certain part, and there the outline is better.
        corners = marker_corners(H, hm, wm) if planar else map_corners(m, H)
        if corners is None:
            corners = marker_corners(H, hm, wm)
        elif not planar and self.outline is not None:
            corners = self.outline.corners(frame, m, corners)
        fade = 1.0 / max(self.cfg.fade_seconds * self.fps, 1.0)
        target = float(np.clip((mean - VISIBLE) / (FULLY_SHOWN - VISIBLE), 0.0, 1.0))
        # the first frame tracked starts at full strength: there is nothing to pop from
        self.alpha = target if first else min(target, self.alpha + fade)
        return TrackState(self.index, m, c.confidence, H / H[2, 2], visible=True, alpha=self.alpha,
                          mean_confidence=mean, reacquired=reacquired, corners=corners)
