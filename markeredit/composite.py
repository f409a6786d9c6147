"""Rendering a layer that lives in marker coordinates into a frame.

A *layer* is an RGB picture ``(Hm, Wm, 3)`` with an alpha ``(Hm, Wm)`` in [0, 1], on the
marker's pixel grid: the ad fitted into the marker's rectangle, or a propagated edit.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from nm_core.geometry import (centre_scale, homography_map, inside, invert_map, marker_corners,
                              sample_replicate)
from nm_core.synth.photometric import motion_blur

from .light import Light, LightMemory, apply_tone, estimate_light, judged_light
from .motionblur import MIN_LENGTH, Motion, Shutter, fitted_length
from .occlusion import Blurs, Judge, OcclusionMatte, channel_max, finite_points
from .tracker import TrackState
from .warpmap import untangle

Roi = tuple[int, int, int, int]   # a frame rectangle x0, y0, x1, y1 (x1, y1 excluded)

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
    if fit == "cover":   # the ad fills the marker: no edge of it falls inside, however it rounds
        return Layer(rgb, np.ones((hm, wm), np.float32))
    alpha = cv2.warpAffine(np.ones((ha, wa), np.float32), A, (wm, hm), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return Layer(rgb, alpha)


def _roi(m: np.ndarray | None, homography: np.ndarray, hm: int, wm: int, H: int, W: int,
         pad: int = 4) -> Roi | None:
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
                  planar: bool, pad: int = 4, outside: float = 0.0) -> tuple[Roi, np.ndarray] | None:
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
        at = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1.0]])   # ROI pixels -> frame pixels
        p = homography_map(np.linalg.inv(state.homography) @ at, y1 - y0, x1 - x0)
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


@dataclass(frozen=True)
class Composited:
    """A frame with a layer drawn in, and how it was drawn.

    frame: the result ``(H, W, 3)`` uint8. Where the layer was drawn (else all None): roi,
    the frame rectangle it touched; coords ``(y1-y0, x1-x0, 2)``, the marker coordinate each
    of its pixels shows (NaN off the marker); opacity ``(y1-y0, x1-x0)`` in [0, 1], the
    layer's final weight per pixel (outline coverage, confidence, matte, fade), so that
    ``frame = before * (1 - opacity) + layer * opacity`` away from the outline's relit
    band; visibility ``(y1-y0, x1-x0)`` in [0, 1], the same without the layer's own alpha
    and motion blur: how much of each pixel is the marker's surface, seen (an STMap's alpha);
    matte ``(y1-y0, x1-x0)``, what covers the marker (1: covered), where a matte was computed.
    """

    frame: np.ndarray
    roi: Roi | None = None
    coords: np.ndarray | None = None
    opacity: np.ndarray | None = None
    visibility: np.ndarray | None = None
    matte: np.ndarray | None = None


# Frame pixels of motion blur from which every blob the matte finds needs the judge's
# confirmation: blur is what it most often takes for cover (a fast pan). In a sharp frame only
# blobs away from the outline are asked about: what crosses it there is plainly in front, and
# the network finds less of a sharp occluder than the matte, so asking it would drop some.
CHECKED_BLUR = 1.5

# The light's smoothness (sigma, px) from which a pixel's margin around what is plainly not the
# marker is left out of it: an occluder's soft edge is part occluder without being plainly so,
# and a light this smooth loses nothing to the margin (a finer light, under a small edit, would
# lose much of what there is to read, and misread the edit's surface as covered).
MARGIN_FROM = 12.0

# The light level (share of the marker as printed, the median over the layer) under which the
# matte judges the surface under ``judged_light``: there a gain per channel takes an occluder
# for light. (In full light the occluder is plainly unlike the print and kept out of the light,
# and a gain per channel follows what a fold of coloured fabric reflects onto itself.)
DIM_LIGHT = 0.6


def _under_gain(roi: np.ndarray, seen: np.ndarray, mask: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The marker ``seen`` ``(h, w, 3)`` under the gain alone measured on the ``mask`` pixels
    ``(h, w)`` of ``roi``, and those of them that are not plainly something else."""
    view = estimate_light(roi, seen, mask, sigma, curve=False)(seen)
    return view, mask & ~(channel_max(np.abs(roi - view)) > PLAINLY_NOT_MARKER)


def _light(roi: np.ndarray, seen: np.ndarray, covered: np.ndarray, clean: np.ndarray, sigma: float,
           memory: LightMemory | None = None) -> Light:
    """The light on the ``covered`` pixels ``(h, w)`` of ``roi``, read on those of them that are
    ``clean`` (not plainly something else) and, where the light is smooth, away from the rim
    of what is plainly something else (an occluder's soft edge is part occluder without being
    plainly so); on what there is where that leaves nothing."""
    lit = clean
    if sigma >= MARGIN_FROM:
        near = cv2.dilate((covered & ~clean).view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)
        lit = clean & ~near
    return estimate_light(roi, seen, next((m for m in (lit, clean) if m.any()), covered), sigma, memory=memory)


def composite(frame: np.ndarray, layer: Layer, state: TrackState, planar: bool = False,
              edge_px: float = 1.0, marker: np.ndarray | None = None, relight: bool = True,
              occlusion: OcclusionMatte | None = None, motion: Motion | None = None,
              grain: bool = False, judge: Judge | None = None, shutter: Shutter | None = None,
              light_memory: LightMemory | None = None) -> Composited:
    """The frame with the layer drawn over the tracked marker, opacity ``state.alpha``.

    Minified layers are pre-filtered for their scale (no aliasing); the layer's boundary is
    feathered over about ``edge_px`` frame pixels. With ``marker`` (the picture as printed):
    if ``relight``, the layer takes the spatially varying gain and colour cast that the frame
    shows on the marker (see ``shading``); with ``occlusion``, whatever covers the marker
    stays in front of the layer (see ``occlusion.OcclusionMatte``); with ``motion`` (how the
    marker moved since the last frame), the layer gets the motion
    blur the frame shows on the marker (``shutter``: what the frames before said of the
    camera's shutter, see ``motionblur.Shutter``; None: this frame alone); with ``grain``, the frame's
    noise, measured on the marker, is added to the layer; ``judge`` gives the matte a second
    opinion (see ``occlusion.Judge``): on every blob in frames blurred by ``CHECKED_BLUR`` or
    more, else on those inside the surface; ``light_memory``: what the frames before chose for
    the light (see ``light.LightMemory``; None: this frame alone).
    """
    if not state.visible or state.alpha <= 0:
        if occlusion is not None:
            occlusion.reset()
        if light_memory is not None:
            light_memory.reset()   # lost: the light may be another when it is found again
        return Composited(frame)
    hm, wm = layer.alpha.shape
    pad = 4 + int(np.ceil(np.hypot(*motion.shift))) if motion is not None else 4
    # the pixels the outline crosses, inside and out, are what an anti-aliased edge is made of
    got = marker_coords(state, (hm, wm), frame.shape[:2], planar, pad, outside=1.0)
    if got is None:
        return Composited(frame)
    (x0, y0, x1, y1), p = got
    on = finite_points(p)
    # marker pixels per frame pixel, from the homography at the marker's centre
    scale = centre_scale(state.homography, hm, wm)
    # colours (and alpha) read with the layer's edges replicated: the feather alone fades the
    # outline (black read from outside would darken it a second time: a dark fringe)
    col = sample_replicate(prefilter(layer.rgb, scale), p).astype(np.float32)
    a = np.where(on, sample_replicate(layer.alpha.astype(np.float32), p), 0.0)
    # The outline's coverage of each pixel: the signed distance to it in frame pixels, 1/2 on
    # the outline itself, over about edge_px pixels (a box filter's coverage for 1).
    border = np.minimum.reduce([p[..., 0] + 0.5, wm - 0.5 - p[..., 0], p[..., 1] + 0.5, hm - 0.5 - p[..., 1]])
    feather = np.clip(0.5 + np.nan_to_num(border, nan=-np.inf) * scale / max(edge_px, 1e-6), 0, 1)
    a = a * feather
    shows = np.where(on, feather, 0.0)   # how much of each pixel is the marker's visible surface
    conf = None
    if state.confidence is not None and state.map is not None and not planar:
        conf = np.where(on, sample_replicate(state.confidence.astype(np.float32), p), 0.0)
        trust = np.clip(conf * 2 - 0.5, 0, 1)
        a = a * trust
        shows = shows * trust
    out = frame.copy()
    roi = out[y0:y1, x0:x1].astype(np.float32)
    matte, expected = None, None
    noise = 0.0
    if marker is not None and (relight or occlusion is not None or motion is not None or grain):
        seen = sample_replicate(prefilter(marker, scale), p)   # uint8: the tone curve is a lookup
        seen[~on] = 0
        # the light is read under the layer: elsewhere on the surface a hand that is not
        # plainly unlike the print would bias the smooth gain the edit takes
        covered = (a > 0.99) & on
        if covered.any():
            sigma = max(3.0, 0.04 * float(np.hypot(*covered.shape)))
            # The gain alone finds what is plainly not the marker; the light, tone curve and
            # all, is then measured on the rest (and the matte against it).
            _, clean = _under_gain(roi, seen, covered, sigma)
            light = _light(roi, seen, covered, clean, sigma, light_memory)
            expected = light(seen)
            surface = shows > 0.99
            beyond = bool((surface & ~covered).any())   # the layer covers part of the surface
            on_surface = _under_gain(roi, seen, surface, sigma) if beyond and (
                occlusion is not None or motion is not None and (shutter is None or shutter.due)) else None
            judged, level = expected, None
            dim = occlusion is not None and float(np.median(
                ((light.gain[..., 0] + light.gain[..., 1] + light.gain[..., 2]) / 3)[covered])) < DIM_LIGHT
            if dim:
                # In dim light an occluder is never plainly unlike the print, so the light is
                # read over it too, and a gain per channel takes a hand for a patch of light:
                # the matte judges the surface under a light that cannot (``judged_light``),
                # read on all of the surface not plainly something else, away from its rim
                # (an occluder's soft edge is part occluder without being plainly so).
                lit = on_surface[1] if beyond else clean
                lit = lit & ~cv2.dilate((surface & ~lit).view(np.uint8), np.ones((5, 5), np.uint8)).view(bool)
                j = judged_light(roi, seen if light.tone is None else apply_tone(seen, light.tone),
                                 lit if lit.any() else surface, sigma)
                judged, level = j.expected, j.level
            elif occlusion is not None and beyond:
                # The matte judges the whole surface, and the layer's light, extrapolated far
                # beyond a small edit, tends to none (a dimmed surface read as covered): beyond
                # the layer, it is judged under the light measured on all of the surface.
                whole = _light(roi, seen, surface, on_surface[1], sigma)(seen)
                judged = np.where(covered[..., None], expected, whole)
            L, blurs = 0.0, lambda: Blurs((), strong=False)    # a still or unmoving marker: sharp
            if motion is not None:
                shutter = shutter or Shutter()
                view, usable = expected, clean
                if shutter.due and beyond:
                    # The layer covers part of the surface (an edit, an ad's bars): the
                    # shutter is the camera's, read on all of it (under a small edit, too few
                    # pixels say anything) against the gain measured there (the layer's light,
                    # extrapolated beyond it, misread a steady print as blurred by its whole
                    # motion). A ratio of gradient energies barely needs the tone curve: with
                    # it, a gamma between print and frame is read no better.
                    view, usable = on_surface
                L = shutter.length(roi, view, surface, usable, motion, p)
                angle = float(np.arctan2(motion.shift[1], motion.shift[0]))
                sharp = judged
                if occlusion is not None:
                    # What the matte forgives is the blur that best explains the frame's values,
                    # softness and misregistration included, and half and one and a half of it
                    # (a turning or bending surface blurs unevenly), and none; only asked for
                    # when something may cover the marker.
                    def blurs() -> Blurs:
                        F = fitted_length(roi, sharp, clean, motion.shift)
                        lengths = {0.0, *(f * F for f in (0.5, 1.0, 1.5) if f * F >= MIN_LENGTH)} - {L}
                        return Blurs(tuple(sharp if n == 0 else motion_blur(sharp, n, angle) for n in sorted(lengths)),
                                     max(F, L) >= CHECKED_BLUR)
                if L > 0:
                    blurred = motion_blur(expected, L, angle)
                    judged = blurred if judged is expected else motion_blur(judged, L, angle)
                    expected = blurred
                    # premultiplied, so the outline blurs without dark fringes
                    ab = motion_blur(a, L, angle)
                    col = motion_blur(col * a[..., None], L, angle) / np.maximum(ab, 1e-4)[..., None]
                    light = Light(motion_blur(light.gain, L, angle), light.tone)
                    a = ab
            if occlusion is not None:
                # judged on the marker itself: the pixels beyond its outline are half background
                second = None
                if judge is not None:   # the map is built only if the matte has something to ask
                    second = lambda: judge.visibility(marker, frame, state.map if state.map is not None
                                                      else homography_map(state.homography, hm, wm))
                matte = occlusion(roi, judged, np.where((border >= 0)[..., None], p, np.nan),
                                  confidence=conf, blurs=blurs, judge=second, level=level)
            if relight:
                col = light(col)
            if grain:
                r = (roi - expected).mean(-1)
                hp = (r - cv2.GaussianBlur(r, (0, 0), 1.5))[clean]
                noise = 1.4826 * float(np.median(np.abs(hp - np.median(hp)))) * 1.25 if hp.size > 50 else 0.0
    if matte is not None:
        a = a * (1 - matte)
        shows = shows * (1 - matte)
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
    return Composited(out, (x0, y0, x1, y1), p, a[..., 0], (shows * state.alpha).astype(np.float32), matte)


