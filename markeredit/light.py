"""The light a frame shows on the marker: a smooth gain (shading, colour cast) and a tone
curve (the camera's response), measured against the marker as printed."""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from nm_core.filters import wide_blur

from .occlusion import SATURATED, channel_max


def shading(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray, sigma: float,
            frame_blur: np.ndarray | None = None) -> np.ndarray:
    """The light on the marker: the smooth per-channel ratio of the frame to the marker as
    printed, ``(h, w, 3)``. Normalised convolution over the covered pixels (``(h, w)``, or
    ``(h, w, 3)`` per channel) keeps the background out; the ratio is blurred over ``sigma``
    pixels so that texture cancels and only shading and colour cast remain. frame_blur: the frame's half of it
    (``covered_blur(frame_roi, covered, sigma)``) where the caller has it already."""
    num = covered_blur(frame_roi, covered, sigma) if frame_blur is None else frame_blur
    gain = (num + 1.0) / (covered_blur(marker_roi, covered, sigma) + 1.0)
    return np.clip(gain, 0.02, 4.0)


def covered_blur(img: np.ndarray, covered: np.ndarray, sigma: float) -> np.ndarray:
    """``img`` ``(h, w, 3)`` on the ``covered`` pixels ``(h, w)`` (or, per channel,
    ``(h, w, 3)``), 0 elsewhere, blurred over ``sigma``."""
    c = covered.astype(np.float32)
    return wide_blur(img * (c if c.ndim == 3 else c[..., None]), sigma)


CAST_SMOOTH = 4.0    # the judged light's colour varies this many times more slowly than its level
PRIOR_LEVELS = 20.0  # print contrast (levels, in full light) below which the local gain leans on the slow light's
GAIN_RANGE = (0.5, 2.0)   # the local gain's bounds, relative to the slow light's
UNCLIPPED_SHARE = 0.25    # the share of the marker that must be unclipped to read the light there alone


@dataclass(frozen=True)
class Judged:
    """The marker as it should look in the frame, to judge what covers it: ``expected``
    ``(h, w, 3)``, and the light's ``level`` ``(h, w)`` there (the share of full light)."""

    expected: np.ndarray
    level: np.ndarray


def judged_light(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray,
                 sigma: float) -> Judged:
    """The light a frame shows on the marker, modelled so that it cannot take an occluder for
    light: its colour varies slowly (over ``CAST_SMOOTH * sigma``), and, over ``sigma``, a grey
    gain and a grey offset fit the frame to the marker so lit, pooled over the channels.

    A gain per channel over ``sigma`` (``shading``, right for the insert's colours) explains a
    hand as wide as ``sigma`` as a patch of coloured light. Light does not do that: it changes
    colour slowly, and over a short distance only its level and, where a highlight comes or
    goes, a white offset. The local gain is bounded to ``GAIN_RANGE`` times the slow light's
    (a flat occluder over a textured print is not the print in no light), and where the print
    is nearly flat it leans on the slow light's (``PRIOR_LEVELS``), the offset taking the rest.
    marker_roi: the marker as printed, through the light's tone curve where it has one."""
    m = marker_roi.astype(np.float32)
    # a clipped channel says only that the light is at least so bright: each channel is read
    # where it is not (unless too little of the marker is)
    use = covered[..., None] & (frame_roi < SATURATED)
    if use.sum() < UNCLIPPED_SHARE * 3 * covered.sum():
        use = np.repeat(covered[..., None], 3, -1)
    slow = shading(frame_roi, m, use, CAST_SMOOTH * sigma)
    q = slow * m
    c = use.astype(np.float32)
    pooled = lambda x: wide_blur((x * c).sum(-1), sigma)   # over the channels, then the neighbourhood
    n = np.maximum(wide_blur(c.sum(-1), sigma), 1e-6)
    mq, mf = pooled(q) / n, pooled(frame_roi) / n
    var = pooled(q * q) / n - mq * mq
    cov = pooled(q * frame_roi) / n - mq * mf
    level = (slow[..., 0] + slow[..., 1] + slow[..., 2]) / 3
    prior = (PRIOR_LEVELS * np.minimum(level, 1.0)) ** 2
    gain = np.clip((np.maximum(cov, 0) + prior) / (np.maximum(var, 0) + prior), *GAIN_RANGE)
    offset = mf - gain * mq
    return Judged((gain[..., None] * q + offset[..., None]).astype(np.float32), (gain * level).astype(np.float32))


TONE_BINS = 16


def _bin_medians(values: np.ndarray, bounds: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Medians of the runs ``values[bounds[i]:bounds[i + 1]]`` for ``i`` in ``use`` (each run
    in any order), as float64: the mean of the two middle values of an even run."""
    out = np.empty(len(use))
    for j, i in enumerate(use):
        run = values[bounds[i]:bounds[i + 1]]
        k = ((len(run) - 1) // 2, len(run) // 2)
        mid = np.partition(run, k)
        out[j] = 0.5 * (float(mid[k[0]]) + float(mid[k[1]]))
    return out


def tone_gammas(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """The camera's tone response, per channel the exponent of a power law
    ``255 (v / 255) ** gamma`` (the scale is the gain's business), ``(3,)``, NaN for a channel
    whose levels do not say (too few, or too narrow a range of them). A gain alone cannot say
    that a camera lifts the dark inks of a print more than its white paper (or that the
    marker is a grey scan of a coloured object); a curve can. One exponent per channel, fitted
    to the medians of 16 level bins (an occluder over part of the marker does not bend it),
    so that the curve cannot absorb the shading the gain is there for."""
    out = np.full(3, np.nan)
    for c in range(3):
        m, f = marker_roi[..., c][covered], frame_roi[..., c][covered]
        b = np.clip((m * (TONE_BINS / 256.0)).astype(np.int64), 0, TONE_BINS - 1)
        n = np.bincount(b, minlength=TONE_BINS)
        bounds = np.concatenate([[0], np.cumsum(n)])
        use = np.flatnonzero(n >= max(20, m.size // 2000))
        # both grouped bin by bin: a stable order of the 8-bit bin indices is a radix sort
        # (a full sort of f's floats, as the medians could also be read, costs ten times more)
        order = np.argsort(b.astype(np.uint8), kind="stable")
        x = _bin_medians(m[order], bounds, use)
        y = _bin_medians(f[order], bounds, use)
        good = (x >= 8) & (y >= 1)
        if good.sum() >= 3 and np.ptp(np.log(x[good])) > 0.5:
            lx, ly, wt = np.log(x[good] / 255), np.log(y[good]), n[use][good].astype(np.float64)
            A = np.stack([lx, np.ones_like(lx)], 1) * np.sqrt(wt)[:, None]
            out[c] = float(np.clip(np.linalg.lstsq(A, ly * np.sqrt(wt), rcond=None)[0][0], 0.4, 2.5))
    return out


def power_curves(gammas: np.ndarray) -> np.ndarray:
    """``(3, 256)`` lookup tables of ``255 (v / 255) ** gamma`` for each channel's exponent."""
    levels = np.arange(256, dtype=np.float64)
    return (255.0 * (levels[None] / 255.0) ** np.asarray(gammas, np.float64)[:, None]).astype(np.float32)


def tone_curve(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """``tone_gammas`` as ``(3, 256)`` lookup tables, linear where a channel does not say."""
    return power_curves(np.nan_to_num(tone_gammas(frame_roi, marker_roi, covered), nan=1.0))


def apply_tone(img: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """``img`` ``(..., 3)`` through the per-channel ``(3, 256)`` tone curves, with linear
    interpolation between levels; float32. A uint8 picture is a plain lookup."""
    if img.dtype == np.uint8:
        table = np.ascontiguousarray(lut.T.reshape(1, 256, 3), dtype=np.float32)
        return cv2.LUT(np.ascontiguousarray(img).reshape(-1, 1, 3), table).reshape(img.shape)
    x = np.clip(img, 0, 255).astype(np.float32)
    i = np.minimum(x.astype(np.int32), 254)
    t = x - i
    i += np.int32([0, 256, 512])          # one gather over all channels of the flat tables
    flat = lut.reshape(-1)
    return flat[i] * (1 - t) + flat[i + 1] * t


@dataclass(frozen=True)
class Light:
    """The light the frame shows on the marker: ``frame ~ gain * tone(marker)``, with the
    smooth ``gain`` ``(h, w, 3)`` (shading, colour cast) and the global per-channel ``tone``
    curves ``(3, 256)`` (the camera's response), or None for a linear camera."""

    gain: np.ndarray
    tone: np.ndarray | None

    def __call__(self, img: np.ndarray) -> np.ndarray:
        """``img`` ``(h, w, 3)`` as it would look under this light."""
        return self.gain * (img if self.tone is None else apply_tone(img, self.tone))


CURVE_MARGIN = 0.85  # the tone curve is taken where its error is below this share of the gain's alone
SWITCH_AFTER = 3     # frames in a row another reading must hold before a video's light takes it
GAMMA_STEP = 0.08    # a change of a channel's exponent from one frame to the next larger than this is a jump


@dataclass
class LightMemory:
    """What the frames before chose for one surface's light: with a tone curve or without.

    Where the two explain the frame about equally well, a choice made afresh each frame
    flips between them, and the insert's colour with it (a red that changes by a tenth on
    alternate frames while the frame itself is steady). A video's light therefore keeps its
    model until the other wins clearly (the curve's error under ``CURVE_MARGIN`` of the gain's
    alone, or the gain alone no worse than the curve) for ``SWITCH_AFTER`` frames in a row: a
    real change of light passes within a few frames, a misreading in one frame never does."""

    curved: bool | None = None
    against: int = 0       # frames in a row the other model has won clearly
    gammas: np.ndarray | None = None    # the tone curve's exponents the frames before settled on
    jumps: np.ndarray = field(default_factory=lambda: np.zeros(3, int))   # frames in a row each jumped

    def choose(self, ratio: float) -> bool:
        """Whether this frame's light has the tone curve, given the curve's error over the
        gain's alone (``ratio``)."""
        if self.curved is None:
            self.curved = ratio < CURVE_MARGIN
            return self.curved
        other = ratio >= 1.0 if self.curved else ratio < CURVE_MARGIN
        self.against = self.against + 1 if other else 0
        if self.against >= SWITCH_AFTER:
            self.curved, self.against = not self.curved, 0
        return self.curved

    def _held(self, gammas: np.ndarray) -> np.ndarray:
        """Which channels of this frame's exponents are not taken: unmeasured, or a jump that
        has not yet lasted ``SWITCH_AFTER`` frames."""
        if self.gammas is None:
            return ~np.isfinite(gammas)
        jump = np.abs(gammas - self.gammas) > GAMMA_STEP
        return ~np.isfinite(gammas) | (jump & (self.jumps + 1 < SWITCH_AFTER))

    def fill(self, gammas: np.ndarray) -> np.ndarray:
        """This frame's exponents ``(3,)`` (NaN: not measured), as the light uses them: where a
        channel is not measured (a print's red spans too few levels in some frames and not in
        others), or jumps, the exponent the frames before settled on (1 where none has)."""
        last = self.gammas if self.gammas is not None else np.ones(3)
        return np.where(self._held(gammas), last, gammas)

    def remember(self, gammas: np.ndarray) -> None:
        """Settle this frame's measured exponents ``(3,)`` (after ``fill``)."""
        held = self._held(gammas)
        if self.gammas is None:
            self.gammas = np.where(held, 1.0, gammas)
            return
        # a held jump counts on; anything taken, or not measured, starts the count again
        jump = np.isfinite(gammas) & (np.abs(gammas - self.gammas) > GAMMA_STEP)
        self.jumps = np.where(jump & held, self.jumps + 1, 0)
        self.gammas = np.where(held, self.gammas, gammas)

    def reset(self) -> None:
        """Forget the choice (the surface was lost: the light may be another when it returns)."""
        self.curved, self.against, self.gammas = None, 0, None
        self.jumps = np.zeros(3, int)


SAMPLES = 20_000     # pixels the tone curve and the model choice are read from
REDUCED_FROM = 12.0  # a light smoother than this (sigma, px) has its curve chosen on a half-size copy


def estimate_light(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray,
                   sigma: float, curve: bool | None = None, rounds: int = 2,
                   memory: LightMemory | None = None) -> Light:
    """Fit ``Light`` on the ``covered`` pixels: the smooth gain alone (a linear camera), and
    the gain with a tone curve (alternating the curve given the gain and the gain given the
    curve). With ``curve=None`` the curve is kept only if it explains the frame clearly better
    (its median error on the marker's flat pixels below ``CURVE_MARGIN`` times the gain's
    alone), or, with ``memory``, as the frames before chose (``LightMemory``); True or False
    imposes it; the gain alone (``curve=False``) is always measured at full size.

    Where the light is smooth (``sigma`` of ``REDUCED_FROM`` or more), the tone curve and the
    model are chosen on a half-size copy of the pictures: it varies over ``sigma`` pixels, and
    a quarter of the pixels say as much about it. The gain is then measured at full size under
    that curve: a half-size pixel that the covered area's edge crosses is neither covered nor
    not, and leaving those out shifted the gain along the edge."""
    if curve is not False and sigma >= REDUCED_FROM and min(covered.shape) >= 32:
        h, w = covered.shape
        half = lambda x: cv2.resize(x, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        tone = _estimate(half(frame_roi), half(marker_roi), half(covered.astype(np.float32)) > 0.99,
                         sigma / 2, curve, rounds, memory).tone
        return Light(shading(frame_roi, marker_roi if tone is None else apply_tone(marker_roi, tone),
                             covered, sigma), tone)
    return _estimate(frame_roi, marker_roi, covered, sigma, curve, rounds, memory)


def _estimate(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray, sigma: float,
              curve: bool | None, rounds: int, memory: LightMemory | None) -> Light:
    frame_blur = covered_blur(frame_roi, covered, sigma)   # the same in every fit below
    linear = Light(shading(frame_roi, marker_roi, covered, sigma, frame_blur), None)
    if curve is False:
        return linear
    # The curve is read where the marker is locally flat: there blur and a slight
    # misregistration leave the frame's value alone (elsewhere they flatten the curve).
    k = np.ones((7, 7), np.uint8)
    flat = covered & (channel_max(cv2.dilate(marker_roi, k) - cv2.erode(marker_roi, k)) < 16)
    flat = flat if flat.sum() >= 200 else covered
    # a regular subsample is as good as every pixel for 16 bins, and a fraction of the cost
    ys, xs = np.nonzero(flat)
    step = max(1, len(ys) // SAMPLES)
    ys, xs = ys[::step], xs[::step]
    f_s, m_s = frame_roi[ys, xs][None], marker_roi[ys, xs][None]
    ok = np.ones(f_s.shape[:2], bool)
    gain = linear.gain
    for _ in range(rounds):
        gammas = tone_gammas(f_s / np.maximum(gain[ys, xs][None], 1e-3), m_s, ok)
        tone = power_curves(memory.fill(gammas) if memory is not None else np.nan_to_num(gammas, nan=1.0))
        gain = shading(frame_roi, apply_tone(marker_roi, tone), covered, sigma, frame_blur)
    curved = Light(gain, tone)
    if memory is not None:
        memory.remember(gammas)
    if curve:
        return curved
    err = lambda L: float(np.median(np.abs(f_s[0] - Light(L.gain[ys, xs], L.tone)(m_s[0]))))
    ratio = err(curved) / max(err(linear), 1e-6)
    return curved if (memory.choose(ratio) if memory is not None else ratio < CURVE_MARGIN) else linear
