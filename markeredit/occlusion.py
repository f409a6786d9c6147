"""The occlusion matte: what stands in front of the marker stays in front of the insert.

Where the frame disagrees with the marker as it should look there (the printed marker,
warped and relit by the frame's own light), something covers it. What a real camera does to
an uncovered surface must not count:

- light: beyond the compositor's smooth light and tone curve, white added to every channel
  alike is a highlight, not an occluder (a finer shading model would also explain away a
  dark hand as a shadow);
- blur: the compositor gives the marker the motion blur the frame shows; the frame is
  compared with it sharp and under the defocus the frame shows (chosen once per frame), and,
  where the frame is motion-blurred at all, with half and one and a half of that blur and none
  (a turning or bending surface blurs unevenly); the closest counts;
- misregistration: blobs that one small shift of the marker explains are dropped;
- noise and compression: the tolerance grows with the marker's local contrast, specks are
  dropped, and a less certain track is judged more leniently.

What is left must also behave like a real occluder (in a video): it comes in over the
marker's outline (or the frame's edge) and persists, moving on from where it was; a blob that
appears in the middle of the surface and blinks out again is dropped. Where a second opinion
is given (``Judge``: MarkerNet's visibility head), a blob it sees none of covered is dropped (in
a sharp frame, only blobs that do not reach the outline are asked about). When unsure, the edit
shows: a missed fingertip is a small flaw, an eaten edit a ruined shot. The matte's holes are
filled (an occluder that happens to look like the marker under it), and it is kept stable by
hysteresis: a marker pixel covered in the last frame needs less evidence to stay covered, so
the border does not flicker, and nothing trails a moving occluder (no averaging over frames).
"""
from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from nm_core.correspondence import VISIBLE
from nm_core.filters import guided_filter
from nm_core.geometry import sample


@dataclass(frozen=True)
class OcclusionConfig:
    noise: float = 14.0     # frame-vs-marker difference (8-bit levels) that is still the marker
    edge: float = 0.35      # extra tolerance per level of the marker's local contrast
    low: float = 1.0        # matte ramps from low to high times the tolerance ...
    high: float = 2.0
    keep: float = 0.6       # ... scaled by this where the last frame was covered (hysteresis)
    cell: int = 4           # marker pixels per cell of the matte remembered between frames
    slack: int = 0          # frame pixels of misregistration tolerated (more misses occluders)
    min_area: int = 40      # covered blobs smaller than this (frame pixels) are noise
    shift: int = 4          # a blob that the marker shifted by up to this many pixels explains ...
    explained: float = 0.7  # ... over this share of it is misregistration, not an occluder
    blurs: tuple[float, ...] = (1.0, 2.0)   # defocus (Gaussian sigmas, frame px) the frame may show
    rim: int = 6            # frame pixels inside the outline (or the frame's edge) an occluder enters by
    persist: float = 0.1    # share of a blob over last frame's matte that makes it the same occluder
    join: int = 8           # frame pixels between a blob and a kept one that make it part of it
    unsure: float = 0.4     # track confidence below which the tolerance doubles (linearly from 1)
    confirm: float = 0.05   # share of a covered blob the judge must see hidden for it to stay
    refine: int = 4         # frame pixels the matte's edge may move onto the frame's own edges (0: not)
    refine_eps: float = 2e-3   # colour variance (in [0, 1] units) below which an edge is not one
    dimmest: float = 0.25   # the light level (share of full) down to which ``noise`` shrinks with it
    noisy: float = 3.0      # sensor noise (levels, std) from which a dim frame is judged smoothed ...
    smooth: float = 1.5     # ... over this many frame pixels (Gaussian sigma)
    above_noise: float = 3.0   # the tolerance is at least this many times the (smoothed) noise


@dataclass(frozen=True)
class Blurs:
    """The blurs besides the expected marker's own that an uncovered marker may show in a
    frame, as the matte must forgive them: ``variants``, the expected marker under each
    ``(h, w, 3)``; ``strong``: the frame is blurred enough that every blob found is asked
    about (see ``OcclusionMatte._confirmed``)."""

    variants: tuple[np.ndarray, ...] = ()
    strong: bool = True


class Judge(Protocol):
    """A second opinion on what covers the marker (``nm_core.NeuralMatcher`` is one: its
    visibility head, trained on occluders pasted over markers)."""

    def visibility(self, marker: np.ndarray, image: np.ndarray, m: np.ndarray) -> np.ndarray:
        """How visible ``(Hm, Wm)`` in [0, 1] each pixel of ``marker`` is in ``image``,
        where the map ``m`` ``(Hm, Wm, 2)`` puts it."""


class NetworkJudge:
    """MarkerNet as the matte's second opinion (a ``Judge``), loaded when first asked, so
    that footage in which the matte finds nothing to check never loads torch or the weights.
    weights: a MarkerNet checkpoint (default: the shipped weights); device: where it runs."""

    def __init__(self, weights: str | os.PathLike | None = None, device: str = "cpu"):
        if weights is not None and not os.path.isfile(weights):   # said now, not mid-video
            raise ValueError(f"{weights}: no such weights file")
        self.weights, self.device = weights, device
        self._network = None

    def visibility(self, marker: np.ndarray, image: np.ndarray, m: np.ndarray) -> np.ndarray:
        if self._network is None:
            from nm_core.neural import NeuralMatcher   # torch loads only when a check is needed

            self._network = NeuralMatcher(self.weights, device=self.device, name="occlusion check")
        return self._network.visibility(marker, image, m)


def channel_max(a: np.ndarray) -> np.ndarray:
    """The largest of the 3 channels of ``a`` ``(..., 3)`` -> ``(...)`` (several times faster
    than ``a.max(-1)``, which reduces along the contiguous axis)."""
    return np.maximum(np.maximum(a[..., 0], a[..., 1]), a[..., 2])


def channel_min(a: np.ndarray) -> np.ndarray:
    """The smallest of the 3 channels of ``a`` ``(..., 3)`` -> ``(...)`` (as ``channel_max``)."""
    return np.minimum(np.minimum(a[..., 0], a[..., 1]), a[..., 2])


def finite_points(p: np.ndarray) -> np.ndarray:
    """Where both coordinates of points ``(..., 2)`` are finite -> ``(...)`` bool (as
    ``channel_max``: faster than ``np.isfinite(p).all(-1)``)."""
    return np.isfinite(p[..., 0]) & np.isfinite(p[..., 1])


CLEARLY_BETTER = 0.97   # a blur is taken only if it leaves less than this share of the error
SATURATED = 250.0   # a channel this bright may be clipped by the sensor
HIGHLIGHT_SMOOTH = 2.0   # frame pixels over which a highlight's added light is smooth
HIGHLIGHT_FLOOR = 150.0  # a highlight's every channel is at least this bright (it is near white)


def highlight_misfit(frame: np.ndarray, expected: np.ndarray, noise: float | np.ndarray) -> np.ndarray:
    """How far ``frame`` ``(h, w, 3)`` is from ``expected`` plus a highlight ``(h, w)``: a
    specular highlight adds the light's white to every channel alike, smoothly over the
    surface. The added light is read as the smoothed least lift over the channels (sensor-clipped
    channels left out); what it leaves is the misfit, and ``inf`` where nothing was added
    (beyond the ``noise``) or the frame is not near white. An occluder adds its own colour and takes the print's texture
    away, which no smooth white lift explains."""
    r = frame - expected
    free = frame < SATURATED
    lift = channel_min(np.where(free, r, np.inf))
    lift = np.where(free[..., 0] | free[..., 1] | free[..., 2], lift, channel_max(r))
    lift = cv2.GaussianBlur(np.maximum(lift, 0).astype(np.float32), (0, 0), HIGHLIGHT_SMOOTH)
    misfit = channel_max(np.where(free, np.abs(r - lift[..., None]), 0))
    bright = channel_min(frame) >= HIGHLIGHT_FLOOR
    return np.where((lift > noise) & bright, misfit, np.inf).astype(np.float32)


NOISE_SAMPLES = 20_000   # residual pixels the frame's noise is read from ...
FLAT_PRINT = 10.0        # ... where the print's 3x3 contrast is under this many levels (its edges
NOISE_FROM = 500         # misregistered are no noise), if there are this many such pixels


def print_contrast(expected: np.ndarray) -> np.ndarray:
    """The print's local contrast ``(h, w)``: the range of ``expected`` ``(h, w, 3)``'s luma
    over 3x3 pixels."""
    luma = (expected[..., 0] + expected[..., 1] + expected[..., 2]) / 3   # (a last-axis mean is several times slower)
    return cv2.dilate(luma, np.ones((3, 3))) - cv2.erode(luma, np.ones((3, 3)))


def sensor_noise(frame: np.ndarray, expected: np.ndarray, on: np.ndarray,
                 contrast: np.ndarray | None = None) -> float:
    """The frame's noise (8-bit levels, standard deviation per channel) over the marker pixels
    ``on`` ``(h, w)``: the robust spread (MAD) of the fine detail of ``frame`` minus
    ``expected`` ``(h, w, 3)``, read where the print is flat (``FLAT_PRINT``; its edges,
    slightly misregistered, are no noise), which occluders and misfit light barely touch.
    contrast: ``print_contrast(expected)`` where the caller has it."""
    contrast = print_contrast(expected) if contrast is None else contrast
    flat = on & (contrast < FLAT_PRINT)
    r = (frame - expected).mean(-1, dtype=np.float32)
    hp = (r - cv2.GaussianBlur(r, (0, 0), 1.5))[flat if flat.sum() >= NOISE_FROM else on]
    if hp.size < 50:
        return 0.0
    hp = hp[::max(1, hp.size // NOISE_SAMPLES)]
    # the mean of 3 channels' noise has 1/sqrt(3) of one channel's; the blur's residual keeps
    # about 0.95 of white noise
    return 1.4826 * float(np.median(np.abs(hp - np.median(hp)))) * np.sqrt(3.0) / 0.95


def is_grey(picture: np.ndarray) -> bool:
    """Whether a picture ``(h, w[, 3])`` holds no colour (a grey scan)."""
    return picture.ndim == 2 or bool((picture[..., 0] == picture[..., 1]).all()
                                     and (picture[..., 1] == picture[..., 2]).all())


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the holes of a uint8 0/1 mask ``(h, w)``: regions it encloses that do not reach
    the border. Where an occluder happens to look like the marker under it (a hand over a
    face), the disagreement has holes; occluders do not."""
    n, lab = cv2.connectedComponents((mask == 0).astype(np.uint8), connectivity=4)
    edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    hole = np.ones(n, bool)
    hole[edge] = False
    out = mask.copy()
    out[hole[lab] & (mask == 0)] = 1
    return out


class OcclusionMatte:
    """The matte of one marker through a video; call once per frame, in order."""

    def __init__(self, marker_hw: tuple[int, int], config: OcclusionConfig = OcclusionConfig(),
                 grey: bool = False, still: bool = False):
        """grey: the marker is a grey picture (see ``is_grey``); it says nothing of colour, so
        cover is judged by luma alone. still: one photo, not a video: nothing is known of how
        an occluder came in, so everything plainly not the marker covers it (as in a video's
        first frame)."""
        self.cfg, self.grey, self.still = config, grey, still
        c = config.cell
        self.grid = (-(-marker_hw[0] // c), -(-marker_hw[1] // c))
        self.prev = np.zeros(self.grid, np.float32)   # last matte, in marker cells
        self.coming = np.zeros(self.grid, bool)       # last frame's blobs at the outline, in cells
        self.fresh = True                             # no frame seen since the start or a reset

    def reset(self) -> None:
        self.prev[:] = 0
        self.coming[:] = False
        self.fresh = True

    def _drop_misfits(self, core: np.ndarray, frame: np.ndarray, expected: np.ndarray,
                      tol: np.ndarray) -> np.ndarray:
        """Remove the blobs of ``core`` ``(h, w)`` uint8 that one shift of the expected marker
        (up to ``shift`` pixels, the same for the whole blob) explains: a locally misregistered
        marker moves as a piece, an occluder is not the marker under any shift."""
        r = self.cfg.shift
        if r <= 0 or not core.any():
            return core
        n, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        h, w = core.shape
        pad = cv2.copyMakeBorder(expected, r, r, r, r, cv2.BORDER_REPLICATE)
        for k in range(1, n):
            x, y, bw, bh = stats[k, :4]
            blob = lab[y:y + bh, x:x + bw] == k
            f = frame[y:y + bh, x:x + bw][blob]
            t = tol[y:y + bh, x:x + bw][blob]
            best = 0.0
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    e = pad[y + r + dy:y + r + dy + bh, x + r + dx:x + r + dx + bw][blob]
                    share = float((channel_max(np.abs(f - e)) < self.cfg.low * t).mean())
                    best = max(best, share)
            if best >= self.cfg.explained:
                core[lab == k] = 0
        return core

    def _defocus(self, frame: np.ndarray, expected: np.ndarray, on: np.ndarray) -> tuple[np.ndarray, ...]:
        """The marker under the defocus the frame shows, if it shows one: of the Gaussian
        blurs ``cfg.blurs``, the one that brings ``expected`` clearly closest to the frame over
        the marker (a global choice, as the camera's focus is: a per-pixel choice of blur would
        also smooth the print into a flat occluder's colour)."""
        if not self.cfg.blurs or on.sum() < 50:
            return ()
        err = lambda e: float(channel_max(np.abs(frame - e))[on].mean())
        best, best_err = None, err(expected)
        for s in self.cfg.blurs:
            e = cv2.GaussianBlur(expected, (0, 0), s)
            d = err(e)
            if d < CLEARLY_BETTER * best_err:
                best, best_err = e, d
        return () if best is None else (best,)

    def _rim(self, on: np.ndarray) -> np.ndarray:
        """The marker pixels of ``on`` ``(h, w)`` within ``rim`` pixels of its outline (or of
        the frame's edge, where the marker runs off it): where an occluder comes in."""
        r = self.cfg.rim
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        inner = cv2.erode(on.astype(np.uint8), disk, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        return on & ~inner.astype(bool)

    def _entered(self, core: np.ndarray, on: np.ndarray, was: np.ndarray,
                 seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The blobs of ``core`` ``(h, w)`` uint8 that a real occluder makes, and those that
        may be one coming in (bool, remembered for the next frame).

        Anything in front of the marker comes in over its outline (or the frame's edge, where
        the marker runs off it) and stays: a blob at the outline is kept once it was there in
        the last frame too (``seen``: last frame's blobs at the outline), so a blink of glare
        or a fold there is not; a blob over the last frame's matte (``was``) is the occluder
        that came in, moved on; a blob next to a kept one is part of it, cut in two where it
        crosses print of its own colour. What appears in the middle of an uncovered surface
        is what the camera does to it: blur, glare, a fold."""
        if not core.any():
            return core, np.zeros(core.shape, bool)
        rim = self._rim(on)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        touches = np.bincount(lab[rim], minlength=n) > 0
        touches[0] = False
        again = np.bincount(lab[seen | was], minlength=n) > 0
        over = np.bincount(lab[was], minlength=n)
        keep = (touches & again) | (over >= self.cfg.persist * stats[:, cv2.CC_STAT_AREA])
        keep[0] = False
        # a piece of the same occluder, cut off where it crosses print of its own colour
        near = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * self.cfg.join + 1, 2 * self.cfg.join + 1))
        for _ in range(n):
            reach = cv2.dilate(keep[lab].astype(np.uint8), near).astype(bool)
            grown = keep | (np.bincount(lab[reach], minlength=n) > 0)
            grown[0] = False
            if (grown == keep).all():
                break
            keep = grown
        return keep[lab].astype(np.uint8), touches[lab]

    def _confirmed(self, core: np.ndarray, on: np.ndarray, p: np.ndarray,
                   judge: Callable[[], np.ndarray], every: bool) -> np.ndarray:
        """The blobs of ``core`` ``(h, w)`` uint8 that the judge also sees covered: at least
        ``confirm`` of each (pieces within ``join`` pixels counted as one occluder) below
        ``VISIBLE`` in the judge's visibility ``(Hm, Wm)``, read at the marker coordinates
        ``p``. every: each blob is asked about (a blurred frame); else only those away from the
        outline (``rim``), as what crosses it in a sharp frame is plainly something in front.

        The network finds under half of a real occluder's pixels, so it cannot draw the
        matte; but where it sees none of a blob covered, the blob is what the camera did to an
        uncovered print (a fast pan's blur can leave a fifth of a sign unlike its print; the
        network sees none of it covered, ``benchmarks/visibility.py``)."""
        near = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * self.cfg.join + 1, 2 * self.cfg.join + 1))
        n, lab = cv2.connectedComponents(cv2.dilate(core, near), connectivity=8)
        lab = np.where(core > 0, lab, 0)
        asked = np.ones(n, bool)
        if not every:
            asked = np.bincount(lab[self._rim(on)], minlength=n) == 0
        asked[0] = False
        if not asked.any():
            return core
        hidden = sample(judge().astype(np.float32), p, border_value=1.0) < VISIBLE
        area = np.bincount(lab.ravel(), minlength=n)
        keep = ~asked | (np.bincount(lab[hidden], minlength=n) >= self.cfg.confirm * np.maximum(area, 1))
        keep[0] = False
        return keep[lab].astype(np.uint8)

    def _nothing_covers(self, score: np.ndarray, on: np.ndarray) -> bool:
        """Whether the sharp marker's misfit ``score`` ``(h, w)`` (before the blurs, the
        highlight test and the track's confidence, which can only lower it) leaves no pixel
        that could end in the matte's core: none over the lowest threshold a pixel can have
        (a covered one's), once opened as the core is. Most frames of most footage: the
        rest of the matte's tests are then skipped, with the same result."""
        cfg = self.cfg
        least = 0.5 * (cfg.low + cfg.high) * min(1.0, cfg.keep)
        cand = ((score > least) & on).astype(np.uint8)
        return not cand.any() or not cv2.morphologyEx(cand, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)).any()

    def _clear(self, on: np.ndarray) -> np.ndarray:
        """The matte of a frame where nothing covers the marker (all 0), remembered as such."""
        self.fresh = False
        self.prev[:] = 0
        self.coming[:] = False
        return np.zeros(on.shape, np.float32)

    def __call__(self, frame: np.ndarray, expected: np.ndarray,
                 p: np.ndarray, confidence: np.ndarray | None = None,
                 blurs: Callable[[], Blurs] | None = None,
                 judge: Callable[[], np.ndarray] | None = None,
                 level: np.ndarray | None = None) -> np.ndarray:
        """frame, expected: ``(h, w, 3)`` float32 ROI of the frame and the relit marker there;
        p: ``(h, w, 2)`` marker coordinates of the ROI's pixels (NaN off the marker);
        confidence: ``(h, w)`` the track's confidence there (less sure: more tolerant);
        blurs: the other blurs of ``expected`` the frame may show here and there (``Blurs``; a
        motion-blurred frame's surface blurs unevenly as it turns or bends), asked for only
        when something may cover the marker (None: none, and every blob is asked about);
        judge: the marker's visibility ``(Hm, Wm)`` from a second opinion (see ``Judge``),
        asked for only when something is found to cover the marker;
        level: ``(h, w)`` the light's level there in a dim frame (the expected marker's share of
        the marker as printed; None: not dim): in dim light an occluder differs from the print
        by a fraction of what it does in full light, and so does everything the tolerance's
        floor forgives but the sensor's noise, which is measured in the frame (and, where it is
        ``noisy``, judged smoothed).
        Returns the matte ``(h, w)`` float32: 1 where the marker is covered."""
        cfg = self.cfg
        # a camera's sensor clips: a print lit beyond full scale shows as white, not covered
        expected = np.minimum(expected, 255.0)
        if self.grey:
            grey = lambda x: np.repeat(x.mean(-1, keepdims=True), 3, -1)
            frame, expected = grey(frame), grey(expected)
        on = finite_points(p)
        contrast = print_contrast(expected)   # it excuses misregistration (smoothed or not)
        floor, smoothed = cfg.noise, False
        if level is not None:
            # In dim light the floor falls with the light, down to the noise as measured: a
            # noisy frame (a camera's gain) is compared smoothed, where an occluder's residual
            # stays and the noise's falls.
            noise = sensor_noise(frame, expected, on, contrast)
            smoothed = noise >= cfg.noisy
            if smoothed:
                soften = lambda x: cv2.GaussianBlur(x, (0, 0), cfg.smooth)
                frame, expected = soften(frame), soften(expected)
                noise /= 2.0 * np.sqrt(np.pi) * cfg.smooth   # white noise under a Gaussian
            floor = np.maximum(cfg.noise * np.clip(level, cfg.dimmest, 1.0), cfg.above_noise * noise)
        sharp = expected
        # The frame must leave the envelope of the marker's values within a few pixels to
        # count as covered: a misregistered marker stays inside it, an occluder does not;
        # and it must be unlike the marker under any blur the camera may have given it.
        k = np.ones((2 * cfg.slack + 1, 2 * cfg.slack + 1), np.uint8)
        def off_by(e: np.ndarray) -> np.ndarray:
            lo, hi = (cv2.erode(e, k), cv2.dilate(e, k)) if cfg.slack else (e, e)
            return channel_max(np.maximum(np.maximum(lo - frame, frame - hi), 0))

        off = off_by(sharp)
        tol = floor + cfg.edge * contrast
        if self._nothing_covers(off / tol, on):
            return self._clear(on)
        other = blurs() if blurs is not None else Blurs()
        variants = tuple(np.minimum(v, 255.0) for v in other.variants)
        variants = tuple(grey(v) for v in variants) if self.grey else variants
        variants = tuple(soften(v) for v in variants) if smoothed else variants
        for e in (*self._defocus(frame, sharp, on), *variants):
            off = np.minimum(off, off_by(e))
        # a highlight's white is judged against the noise alone: the print's contrast
        # excuses misregistration, not colour
        off = np.minimum(off, highlight_misfit(frame, sharp, floor) * (tol / floor))
        if confidence is not None:
            tol = tol * (2.0 - np.clip(np.nan_to_num(confidence) / cfg.unsure, 0, 1))
        score = off / tol
        cells = np.floor(np.nan_to_num(p, nan=0.0) / cfg.cell).astype(np.int64)
        cy = np.clip(cells[..., 1], 0, self.grid[0] - 1)
        cx = np.clip(cells[..., 0], 0, self.grid[1] - 1)
        was = np.where(on, self.prev[cy, cx], 0.0) > 0.5
        lo = np.where(was, cfg.low * cfg.keep, cfg.low)
        hi = np.where(was, cfg.high * cfg.keep, cfg.high)
        m = np.clip((score - lo) / (hi - lo), 0, 1) * on
        # Specks: open the hard core, drop small blobs, then soften by a pixel.
        # (opened by 5x5: thin misfits along the marker's fine lines go, occluders stay)
        core = cv2.morphologyEx((m > 0.5).astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        small = np.zeros(n, bool)
        small[1:] = stats[1:, cv2.CC_STAT_AREA] < cfg.min_area
        core[small[lab]] = 0
        core = self._drop_misfits(core, frame, sharp, tol)
        # With no history (one photo, the first frame of a track) nothing is known of how an
        # occluder came in: everything plainly not the marker covers it, and what persists
        # stays covered.
        coming = np.zeros(core.shape, bool)
        if not (self.still or self.fresh):
            core, coming = self._entered(core, on, was, on & self.coming[cy, cx])
        self.fresh = False
        if judge is not None and core.any():
            core = self._confirmed(core, on, p, judge, other.strong)
        core = cv2.morphologyEx(core, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
        core = fill_holes(core)
        keep = cv2.dilate(core, np.ones((5, 5), np.uint8)).astype(bool)
        m = np.maximum(np.where(keep, m, 0), core)
        if cfg.refine and core.any():
            # The evidence comes in blocks of the residual, not along the occluder's edge: near
            # the edge, the matte is refitted to the frame's colours (guided filter), so that it
            # follows the occluder's own outline; away from it nothing changes.
            k = np.ones((2 * cfg.refine + 1, 2 * cfg.refine + 1), np.uint8)
            band = (cv2.dilate(core, k) > 0) & (cv2.erode(core, k) == 0)
            fitted = guided_filter(frame / 255.0, m.astype(np.float32), cfg.refine, cfg.refine_eps)
            m = np.where(band, np.clip(fitted, 0, 1), m)
        m = (cv2.GaussianBlur(m.astype(np.float32), (0, 0), 0.8) * on).astype(np.float32)
        # Remember it per marker cell (mean over the frame pixels that fall in each cell).
        idx = (cy * self.grid[1] + cx)[on]
        size = self.grid[0] * self.grid[1]
        cnt = np.bincount(idx, minlength=size)
        tot = np.bincount(idx, weights=m[on], minlength=size)
        seen = cnt > 0
        prev = self.prev.reshape(-1)
        prev[seen] = tot[seen] / cnt[seen]
        prev[~seen] = 0
        self.coming[:] = False
        self.coming.reshape(-1)[np.bincount(idx, weights=coming[on], minlength=size) > 0] = True
        return m
