"""The light a frame shows on the marker: a smooth gain (shading, colour cast) and a tone
curve (the camera's response), measured against the marker as printed."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from nm_core.filters import wide_blur

from .occlusion import channel_max


def shading(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray, sigma: float,
            frame_blur: np.ndarray | None = None) -> np.ndarray:
    """The light on the marker: the smooth per-channel ratio of the frame to the marker as
    printed, ``(h, w, 3)``. Normalised convolution over the covered pixels keeps the
    background out; the ratio is blurred over ``sigma`` pixels so that texture cancels and
    only shading and colour cast remain. frame_blur: the frame's half of it
    (``covered_blur(frame_roi, covered, sigma)``) where the caller has it already."""
    num = covered_blur(frame_roi, covered, sigma) if frame_blur is None else frame_blur
    gain = (num + 1.0) / (covered_blur(marker_roi, covered, sigma) + 1.0)
    return np.clip(gain, 0.02, 4.0)


def covered_blur(img: np.ndarray, covered: np.ndarray, sigma: float) -> np.ndarray:
    """``img`` ``(h, w, 3)`` on the ``covered`` pixels, 0 elsewhere, blurred over ``sigma``."""
    return wide_blur(img * covered.astype(np.float32)[..., None], sigma)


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


def tone_curve(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """The camera's tone response, per channel a power law ``255 (v / 255) ** gamma`` as
    ``(3, 256)`` lookup tables (the scale is the gain's business). A gain alone cannot say
    that a camera lifts the dark inks of a print more than its white paper (or that the
    marker is a grey scan of a coloured object); a curve can. One exponent per channel, fitted
    to the medians of 16 level bins (an occluder over part of the marker does not bend it),
    so that the curve cannot absorb the shading the gain is there for."""
    levels = np.arange(256, dtype=np.float32)
    lut = np.empty((3, 256), np.float32)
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
        gamma = 1.0
        if good.sum() >= 3 and np.ptp(np.log(x[good])) > 0.5:
            lx, ly, wt = np.log(x[good] / 255), np.log(y[good]), n[use][good].astype(np.float64)
            A = np.stack([lx, np.ones_like(lx)], 1) * np.sqrt(wt)[:, None]
            gamma = float(np.clip(np.linalg.lstsq(A, ly * np.sqrt(wt), rcond=None)[0][0], 0.4, 2.5))
        lut[c] = 255.0 * (levels / 255.0) ** gamma
    return lut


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


SAMPLES = 20_000     # pixels the tone curve and the model choice are read from
REDUCED_FROM = 12.0  # a light smoother than this (sigma, px) has its curve chosen on a half-size copy


def estimate_light(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray,
                   sigma: float, curve: bool | None = None, rounds: int = 2,
                   margin: float = 0.85) -> Light:
    """Fit ``Light`` on the ``covered`` pixels: the smooth gain alone (a linear camera), and
    the gain with a tone curve (alternating the curve given the gain and the gain given the
    curve). With ``curve=None`` the curve is kept only if it explains the frame clearly better
    (its median error on the marker's flat pixels below ``margin`` times the gain's alone);
    True or False imposes it; the gain alone (``curve=False``) is always measured at full size.

    Where the light is smooth (``sigma`` of ``REDUCED_FROM`` or more), the tone curve and the
    model are chosen on a half-size copy of the pictures: it varies over ``sigma`` pixels, and
    a quarter of the pixels say as much about it. The gain is then measured at full size under
    that curve: a half-size pixel that the covered area's edge crosses is neither covered nor
    not, and leaving those out shifted the gain along the edge."""
    if curve is not False and sigma >= REDUCED_FROM and min(covered.shape) >= 32:
        h, w = covered.shape
        half = lambda x: cv2.resize(x, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        tone = _estimate(half(frame_roi), half(marker_roi), half(covered.astype(np.float32)) > 0.99,
                         sigma / 2, curve, rounds, margin).tone
        return Light(shading(frame_roi, marker_roi if tone is None else apply_tone(marker_roi, tone),
                             covered, sigma), tone)
    return _estimate(frame_roi, marker_roi, covered, sigma, curve, rounds, margin)


def _estimate(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray, sigma: float,
              curve: bool | None, rounds: int, margin: float) -> Light:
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
        tone = tone_curve(f_s / np.maximum(gain[ys, xs][None], 1e-3), m_s, ok)
        gain = shading(frame_roi, apply_tone(marker_roi, tone), covered, sigma, frame_blur)
    curved = Light(gain, tone)
    if curve:
        return curved
    err = lambda L: float(np.median(np.abs(f_s[0] - Light(L.gain[ys, xs], L.tone)(m_s[0]))))
    return curved if err(curved) < margin * err(linear) else linear
