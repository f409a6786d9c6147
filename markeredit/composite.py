"""Rendering a layer that lives in marker coordinates into a frame.

A *layer* is an RGB picture ``(Hm, Wm, 3)`` with an alpha ``(Hm, Wm)`` in [0, 1], on the
marker's pixel grid: the ad fitted into the marker's rectangle, or a propagated edit.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from nm_core.geometry import apply_homography, inside, invert_map, pixel_grid, sample, sample_replicate
from nm_core.filters import wide_blur
from nm_core.synth.photometric import motion_blur

from .occlusion import CLEARLY_BETTER, OcclusionMatte, channel_max
from .tracker import TrackState
from .track import marker_corners
from .warpmap import untangle

FITS = ("stretch", "contain", "cover")
PLAINLY_NOT_MARKER = 42.0   # 8-bit levels off the relit marker: surely something else (an occluder)


@dataclass(frozen=True)
class Layer:
    """rgb ``(Hm, Wm, 3)`` uint8, alpha ``(Hm, Wm)`` float32 in [0, 1]."""

    rgb: np.ndarray
    alpha: np.ndarray


def fit_ad(ad: np.ndarray, hm: int, wm: int, fit: str = "stretch") -> Layer:
    """The ad fitted into an ``hm x wm`` marker rectangle.

    stretch: fills it, aspect ignored; contain: the whole ad fits inside (the marker shows
    in the bars); cover: fills it, the ad's overflow cropped.
    """
    if fit not in FITS:
        raise ValueError(f"unknown fit {fit!r}; choose from {', '.join(FITS)}")
    ha, wa = ad.shape[:2]
    if fit == "stretch":
        interp = cv2.INTER_AREA if ha > hm else cv2.INTER_CUBIC
        return Layer(cv2.resize(ad, (wm, hm), interpolation=interp), np.ones((hm, wm), np.float32))
    s = (min if fit == "contain" else max)(wm / wa, hm / ha)
    # The ad's pixel grid mapped centred into the marker's.
    A = np.array([[s, 0, (wm - wa * s) / 2 + 0.5 * s - 0.5], [0, s, (hm - ha * s) / 2 + 0.5 * s - 0.5]])
    src = ad if s >= 1 else cv2.GaussianBlur(ad, (0, 0), 0.5 * np.sqrt(1 / s ** 2 - 1))
    rgb = cv2.warpAffine(src, A, (wm, hm), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    alpha = cv2.warpAffine(np.ones((ha, wa), np.float32), A, (wm, hm), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return Layer(rgb, alpha)


def _roi(m: np.ndarray | None, homography: np.ndarray, hm: int, wm: int, H: int, W: int, pad: int = 4):
    """The frame rectangle ``(x0, y0, x1, y1)`` that the marker can cover, or None: from the
    dense map ``m`` when given, else from the homography's corners."""
    if m is not None:
        pts = np.concatenate([m[::4, ::4].reshape(-1, 2), m[-1, :], m[:, -1]])
    else:
        pts = marker_corners(homography, hm, wm)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        return None
    x0, y0 = np.floor(pts.min(0)).astype(int) - pad
    x1, y1 = np.ceil(pts.max(0)).astype(int) + pad
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    return None if x0 >= x1 or y0 >= y1 else (x0, y0, x1, y1)


def marker_coords(state: TrackState, marker_hw: tuple[int, int], frame_hw: tuple[int, int],
                  planar: bool, pad: int = 4, outside: float = 0.0) -> tuple[tuple[int, int, int, int], np.ndarray] | None:
    """For the frame pixels the marker covers: their marker coordinates.

    Returns ``(roi, coords (y1-y0, x1-x0, 2))`` with NaN where the marker is absent, or None.
    planar: use the homography only, ignoring the dense map's bends. outside: also the pixels
    up to this many marker pixels (at most 1) beyond the outline, which it partly covers.
    The dense map is drawn through with its folds and runaway stretches repaired (see
    ``warpmap.untangle``): nothing lands off the surface.
    """
    hm, wm = marker_hw
    H, W = frame_hw
    planar = planar or state.map is None
    m = None if planar else untangle(state.map, state.homography)
    roi = _roi(m, state.homography, hm, wm, H, W, pad)
    if roi is None:
        return None
    x0, y0, x1, y1 = roi
    if planar:
        q = pixel_grid(y1 - y0, x1 - x0) + [x0, y0]
        p = apply_homography(np.linalg.inv(state.homography), q).astype(np.float32)
        p[~inside(p + outside, hm + 2 * outside, wm + 2 * outside)] = np.nan
    else:
        # Shift the map into the ROI's frame so that only the ROI is inverted.
        shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
        p = invert_map(m - np.float32([x0, y0]), (y1 - y0, x1 - x0),
                       init_h=shift @ state.homography, outside=outside)
    return roi, p


def prefilter(img: np.ndarray, scale: float) -> np.ndarray:
    """Blur a picture that will be shrunk by ``scale`` (< 1) just enough not to alias.

    A continuous blur, not mip levels: levels would pop from frame to frame as the marker's
    size crosses a power of two.
    """
    if scale >= 1:
        return img
    sigma = round(0.5 * float(np.sqrt(1 / scale ** 2 - 1)), 2)  # rounded: reusable across frames
    return cv2.GaussianBlur(img, (0, 0), sigma) if sigma >= 0.05 else img


def shading(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray, sigma: float) -> np.ndarray:
    """The light on the marker: the smooth per-channel ratio of the frame to the marker as
    printed, ``(h, w, 3)``. Normalised convolution over the covered pixels keeps the
    background out; the ratio is blurred over ``sigma`` pixels so that texture cancels and
    only shading and colour cast remain."""
    w = covered.astype(np.float32)[..., None]
    num = wide_blur(frame_roi * w, sigma)
    den = wide_blur(marker_roi * w, sigma)
    gain = (num + 1.0) / (den + 1.0)
    return np.clip(gain, 0.02, 4.0)


TONE_BINS = 16


def _bin_medians(values: np.ndarray, bounds: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Medians of the runs ``values[bounds[i]:bounds[i + 1]]`` for ``i`` in ``use``, each run
    sorted (as ``np.median`` of each run)."""
    lo, hi = bounds[use], bounds[use + 1]
    return 0.5 * (values[(lo + hi - 1) // 2].astype(np.float64) + values[(lo + hi) // 2])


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
        # both sorted bin by bin (the bins are ranges of m, so sorting m sorts them too):
        # each bin's median is then its middle element(s)
        x = _bin_medians(np.sort(m), bounds, use)
        y = _bin_medians(f[np.lexsort((f, b))], bounds, use)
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


SAMPLES = 20_000   # pixels the tone curve and the model choice are read from


def estimate_light(frame_roi: np.ndarray, marker_roi: np.ndarray, covered: np.ndarray,
                   sigma: float, curve: bool | None = None, rounds: int = 2,
                   margin: float = 0.85) -> Light:
    """Fit ``Light`` on the ``covered`` pixels: the smooth gain alone (a linear camera), and
    the gain with a tone curve (alternating the curve given the gain and the gain given the
    curve). With ``curve=None`` the curve is kept only if it explains the frame clearly better
    (its median error on the marker's flat pixels below ``margin`` times the gain's alone);
    True or False imposes it."""
    linear = Light(shading(frame_roi, marker_roi, covered, sigma), None)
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
        gain = shading(frame_roi, apply_tone(marker_roi, tone), covered, sigma)
    curved = Light(gain, tone)
    if curve:
        return curved
    err = lambda L: float(np.median(np.abs(f_s[0] - Light(L.gain[ys, xs], L.tone)(m_s[0]))))
    return curved if err(curved) < margin * err(linear) else linear


def blur_length(frame: np.ndarray, expected: np.ndarray, usable: np.ndarray,
                motion: tuple[float, float]) -> float:
    """How much motion blur the frame shows on the marker: the length (frame pixels) along
    ``motion`` (the marker's displacement since the last frame) whose blur of the sharp
    ``expected`` marker ``(h, w, 3)`` best matches ``frame`` on the ``usable`` pixels. Tried
    at 0, 1/4, ... 1 of the displacement (shutters from none to fully open); 0 unless a
    longer blur fits clearly better."""
    speed = float(np.hypot(*motion))
    angle = float(np.arctan2(motion[1], motion[0]))
    inner = cv2.erode(usable.astype(np.uint8), np.ones((3, 3), np.uint8),
                      iterations=int(np.ceil(speed / 2)) + 1).astype(bool)
    if speed < 1.5 or inner.sum() < 50:
        return 0.0
    best, best_err = 0.0, float(channel_max(np.abs(frame - expected))[inner].mean())
    for f in (0.25, 0.5, 0.75, 1.0):
        L = f * speed
        if L < 1.5:
            continue
        err = float(channel_max(np.abs(frame - motion_blur(expected, L, angle)))[inner].mean())
        if err < CLEARLY_BETTER * best_err:
            best, best_err = L, err
    return best


def marker_motion(prev: TrackState | None, state: TrackState, marker_hw: tuple[int, int]) -> tuple[float, float] | None:
    """The marker centre's displacement ``(dx, dy)`` in frame pixels from ``prev`` to
    ``state`` (consecutive frames), or None when either is not visible."""
    if prev is None or not prev.visible or not state.visible:
        return None
    c = np.array([[marker_hw[1] / 2 - 0.5, marker_hw[0] / 2 - 0.5]])
    d = apply_homography(state.homography, c)[0] - apply_homography(prev.homography, c)[0]
    return (float(d[0]), float(d[1])) if np.isfinite(d).all() else None


def composite(frame: np.ndarray, layer: Layer, state: TrackState, planar: bool = False,
              edge_px: float = 1.0, marker: np.ndarray | None = None, relight: bool = True,
              occlusion: OcclusionMatte | None = None, motion: tuple[float, float] | None = None,
              grain: bool = False) -> np.ndarray:
    """The frame with the layer drawn over the tracked marker, opacity ``state.alpha``.

    Minified layers are pre-filtered for their scale (no aliasing); the layer's boundary is
    feathered over about ``edge_px`` frame pixels. With ``marker`` (the picture as printed):
    if ``relight``, the layer takes the spatially varying gain and colour cast that the frame
    shows on the marker (see ``shading``); with ``occlusion``, whatever covers the marker
    stays in front of the layer (see ``occlusion.OcclusionMatte``); with ``motion`` (the
    marker's displacement in frame pixels since the last frame), the layer gets the motion
    blur the frame shows on the marker (see ``blur_length``); with ``grain``, the frame's
    noise, measured on the marker, is added to the layer.
    """
    if occlusion is not None:
        occlusion.last = None
    if not state.visible or state.alpha <= 0:
        if occlusion is not None:
            occlusion.reset()
        return frame
    hm, wm = layer.alpha.shape
    pad = 4 + int(np.ceil(np.hypot(*motion))) if motion is not None else 4
    # the pixels the outline crosses, inside and out, are what an anti-aliased edge is made of
    got = marker_coords(state, (hm, wm), frame.shape[:2], planar, pad, outside=1.0)
    if got is None:
        return frame
    (x0, y0, x1, y1), p = got
    on = np.isfinite(p).all(-1)
    # marker pixels per frame pixel, from the homography at the marker's centre
    c = np.array([[wm / 2, hm / 2], [wm / 2 + 1, hm / 2], [wm / 2, hm / 2 + 1]])
    f = apply_homography(state.homography, c)
    (ax, ay), (bx, by) = f[1] - f[0], f[2] - f[0]
    scale = np.sqrt(abs(ax * by - ay * bx))
    # colours (and alpha) read with the layer's edges replicated: the feather alone fades the
    # outline (black read from outside would darken it a second time: a dark fringe)
    col = sample_replicate(prefilter(layer.rgb, scale), p).astype(np.float32)
    a = np.where(on, sample_replicate(layer.alpha.astype(np.float32), p), 0.0)
    # The outline's coverage of each pixel: the signed distance to it in frame pixels, 1/2 on
    # the outline itself, over about edge_px pixels (a box filter's coverage for 1).
    border = np.minimum.reduce([p[..., 0] + 0.5, wm - 0.5 - p[..., 0], p[..., 1] + 0.5, hm - 0.5 - p[..., 1]])
    feather = np.clip(0.5 + np.nan_to_num(border, nan=-1e6) * scale / max(edge_px, 1e-6), 0, 1)
    a = a * feather
    conf = None
    if state.confidence is not None and state.map is not None and not planar:
        conf = np.where(on, sample_replicate(state.confidence.astype(np.float32), p), 0.0)
        a = a * np.clip(conf * 2 - 0.5, 0, 1)
    out = frame.copy()
    roi = out[y0:y1, x0:x1].astype(np.float32)
    matte, expected = None, None
    noise = 0.0
    if marker is not None and (relight or occlusion is not None or motion is not None or grain):
        seen = sample_replicate(prefilter(marker, scale), p)   # uint8: the tone curve is a lookup
        seen[~on] = 0
        covered = (a > 0.99) & on
        if covered.any():
            sigma = max(3.0, 0.04 * float(np.hypot(*covered.shape)))
            # The gain alone finds what is plainly not the marker; the light, tone curve and
            # all, is then measured on the rest (and the matte against it).
            light = estimate_light(roi, seen, covered, sigma, curve=False)
            rough = channel_max(np.abs(roi - light(seen))) > PLAINLY_NOT_MARKER
            clean = covered & ~rough
            light = estimate_light(roi, seen, clean if clean.any() else covered, sigma)
            expected = light(seen)
            variants: tuple[np.ndarray, ...] = ()
            if motion is not None:
                L = blur_length(roi, expected, clean, motion)
                angle = float(np.arctan2(motion[1], motion[0]))
                if L > 0:
                    if occlusion is not None:
                        # a turning or bending surface blurs unevenly: where the frame is blurred
                        # at all, the matte may also find it sharper or more blurred than L
                        variants = (expected, *(motion_blur(expected, f * L, angle) for f in (0.5, 1.5)
                                                if f * L >= 1.5))
                    expected = motion_blur(expected, L, angle)
                    # premultiplied, so the outline blurs without dark fringes
                    ab = motion_blur(a, L, angle)
                    col = motion_blur(col * a[..., None], L, angle) / np.maximum(ab, 1e-4)[..., None]
                    light = Light(motion_blur(light.gain, L, angle), light.tone)
                    a = ab
            if occlusion is not None:
                # judged on the marker itself: the pixels beyond its outline are half background
                matte = occlusion((x0, y0, x1, y1), roi, expected, np.where((border >= 0)[..., None], p, np.nan),
                                  confidence=conf, variants=variants)
            if relight:
                col = light(col)
            if grain:
                r = (roi - expected).mean(-1)
                hp = (r - cv2.GaussianBlur(r, (0, 0), 1.5))[clean]
                noise = 1.4826 * float(np.median(np.abs(hp - np.median(hp)))) * 1.25 if hp.size > 50 else 0.0
    if matte is not None:
        a = a * (1 - matte)
    if noise > 0:
        rng = np.random.default_rng([state.index, x0, y0])
        col = col + rng.normal(0, noise, col.shape).astype(np.float32)
    a = (a * state.alpha)[..., None]
    blend = roi * (1 - a) + col * a
    if expected is not None:
        # Where the outline covers a pixel partly, the frame there is part marker, part
        # background: replace the marker's part (the relit marker it shows) by the layer's,
        # so no rim of the marker is left around the insert.
        band = on & (feather < 1)
        blend[band] = (roi + a * (col - expected))[band]
    out[y0:y1, x0:x1] = np.clip(blend + 0.5, 0, 255).astype(np.uint8)
    return out


def debug_frame(frame: np.ndarray, state: TrackState, marker_hw: tuple[int, int], planar: bool = False,
                occlusion: OcclusionMatte | None = None, row: int = 0) -> np.ndarray:
    """The frame as the tracker saw it: the tracked outline (green, or red text when lost),
    the confidence as a heat map over the marker, the occlusion matte (magenta) and the
    frame number. row: the label's line, one per marker."""
    out = frame.copy()
    hm, wm = marker_hw
    if state.visible:
        got = marker_coords(state, marker_hw, frame.shape[:2], planar)
        if got is not None:
            (x0, y0, x1, y1), p = got
            conf = state.confidence if state.confidence is not None else np.ones(marker_hw, np.float32)
            c = sample(conf.astype(np.float32), p)
            heat = cv2.applyColorMap((np.clip(c, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
            m = np.isfinite(p).all(-1)[..., None]
            roi = out[y0:y1, x0:x1]
            out[y0:y1, x0:x1] = np.where(m, (0.6 * roi + 0.4 * heat).astype(np.uint8), roi)
        if occlusion is not None and occlusion.last is not None:
            (x0, y0, x1, y1), matte = occlusion.last
            roi = out[y0:y1, x0:x1].astype(np.float32)
            k = 0.7 * matte[..., None]
            out[y0:y1, x0:x1] = (roi * (1 - k) + np.float32([255, 0, 255]) * k).astype(np.uint8)
        pts = np.round(marker_corners(state.homography, hm, wm)).astype(np.int32)
        cv2.polylines(out, [pts], True, (0, 255, 0), 2, cv2.LINE_AA)
        label = f"#{state.index}  conf {state.mean_confidence:.2f}  alpha {state.alpha:.2f}"
        if state.reacquired:
            label += "  reacquired"
    else:
        label = f"#{state.index}  marker lost"
    if row:
        label = f"marker {row}: " + label.split("  ", 1)[-1]
    color = (255, 255, 255) if state.visible else (255, 60, 60)
    y = 22 + 20 * row
    cv2.putText(out, label, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, label, (8, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, color, 1, cv2.LINE_AA)
    return out
