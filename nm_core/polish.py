"""Dense polish: a classical refinement of any map by optical flow on the rectified marker.

The image is pulled back onto the marker along the map; DIS optical flow (OpenCV) between the
marker's fine detail and the pulled-back image's gives what misalignment is left (a bend that a
homography cannot follow, a pixel of drift). The flow is smoothed, weighted by texture and by
how well it explains the image (flow is only trustworthy where there is detail, and not under an
occluder): a global cubic surface plus the local average of what it leaves, so a bend carries on
into untextured parts. It is composed with the map. In a video the last frame's polished map is
a second start. The polish is kept only where it aligns the fine detail clearly better, so an
exact homography on a flat poster is not traded for flow noise.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .correspondence import Correspondence
from .filters import wide_blur
from .geometry import apply_homography, fit_homography, inside, pixel_grid, resize_map, sample, sample_replicate
from .matchers import accepts_init


@dataclass(frozen=True)
class PolishConfig:
    passes: int = 3          # flow passes, each on the image pulled back along the last
    max_side: int = 320      # longer side of the working grid the flow is computed on
    smooth: float = 0.03     # smoothing of the residual, as a share of the working diagonal
    accept: float = 0.8      # kept only if the alignment error falls below this share of before
    min_shift: float = 0.75  # ... and it moves the map by more than this (image px, mean): below,
                             # the flow's own noise is as large as what it corrects


def fine_detail(img: np.ndarray, normalise: bool = True) -> np.ndarray:
    """The fine detail of an RGB image ``(h, w, 3)`` -> ``(h, w)`` float32: luma minus its blur
    (light and shading cancel); ``normalise`` also divides it by its local amplitude, so that a
    dim or low-contrast view of the marker looks like the marker."""
    g = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    d = g - cv2.GaussianBlur(g, (0, 0), 3)
    return d / (cv2.GaussianBlur(np.abs(d), (0, 0), 6) + 2.0) if normalise else d


def smooth_surface(values: np.ndarray, weight: np.ndarray, sigma: float, degree: int = 3) -> np.ndarray:
    """Smooth ``values`` ``(h, w, c)`` under ``weight`` ``(h, w)``: a global low-degree
    polynomial surface fitted by weighted least squares, plus the weighted local average
    (normalised convolution over ``sigma`` pixels) of what it leaves; ``(h, w, c)``.

    Where the weight vanishes (an untextured corner, the border band) the answer is then the
    surface, which carries a bend's shape into it, not the flat continuation a local
    average alone gives."""
    h, w, c = values.shape
    # the monomials x^i y^j (i + j <= degree, coordinates in [-1, 1]) are outer products of
    # powers of x and of y: fitted on every 4th pixel, evaluated everywhere as Y C X^T
    powers = lambda n: np.linspace(-1, 1, n)[:, None] ** np.arange(degree + 1)[None, :]
    X, Y = powers(w), powers(h)
    terms = [(i, j) for i in range(degree + 1) for j in range(degree + 1 - i)]
    A = np.stack([np.outer(Y[::4, j], X[::4, i]).reshape(-1) for i, j in terms], 1)
    wt = np.sqrt(weight[::4, ::4].reshape(-1, 1).astype(np.float64))
    coef = np.linalg.lstsq(A * wt, values[::4, ::4].reshape(-1, c) * wt, rcond=None)[0]
    C = np.zeros((c, degree + 1, degree + 1))
    for k, (i, j) in enumerate(terms):
        C[:, j, i] = coef[k]
    surface = np.stack([Y @ C[k] @ X.T for k in range(c)], -1).astype(np.float32)
    wt = weight.astype(np.float32)
    rest = wide_blur((values - surface) * wt[..., None], sigma).reshape(h, w, c) \
        / (wide_blur(wt, sigma)[..., None] + 1e-6)
    return surface + rest


def _to8(d: np.ndarray) -> np.ndarray:
    return np.clip(d * 40 + 128, 0, 255).astype(np.uint8)


def alignment_error(marker_detail: np.ndarray, image: np.ndarray, m: np.ndarray, valid: np.ndarray) -> float:
    """Mean absolute difference of normalised detail between the marker and the image pulled
    back along ``m`` ``(h, w, 2)``, over ``valid`` ``(h, w)``."""
    return float(np.abs(fine_detail(sample(image, m)) - marker_detail)[valid].mean())


def polish_map(marker: np.ndarray, image: np.ndarray, m: np.ndarray, valid: np.ndarray,
               config: PolishConfig = PolishConfig(), start: np.ndarray | None = None) -> np.ndarray:
    """The map ``m`` ``(Hm, Wm, 2)`` (marker -> image pixels) polished by optical flow over the
    marker pixels ``valid`` ``(Hm, Wm)``; ``m`` itself where the polish does not help.
    start: another map ``(Hm, Wm, 2)`` to polish from where it aligns better than ``m`` (in a
    video, the last frame's polished map: a homography fitted to a bend can be tens of pixels
    off at the corners, further than flow reaches, while the bend moves little in a frame)."""
    hm, wm = marker.shape[:2]
    if valid.sum() < 64:
        return m
    # Work at the marker's resolution in the image (no finer): a marker shown smaller than its
    # pixels is blurred there, and flow between a sharp and a blurred copy fits the blur.
    gy, gx = np.gradient(np.where(valid[..., None], m, np.nan), axis=(0, 1))
    shown = float(np.sqrt(np.nanmedian(np.abs(gx[..., 0] * gy[..., 1] - gx[..., 1] * gy[..., 0]))))
    s = min(1.0, config.max_side / max(hm, wm), shown if np.isfinite(shown) and shown > 0 else 1.0)
    h, w = max(8, round(hm * s)), max(8, round(wm * s))
    mk = cv2.resize(marker, (w, h), interpolation=cv2.INTER_AREA) if s < 1 else marker
    ref = fine_detail(mk)
    ms = resize_map(m, h, w)
    ok = cv2.resize(valid.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    ok &= inside(ms, *image.shape[:2])
    if ok.sum() < 64:
        return m
    # flow is unreliable along the marker's border (half the patch is outside it, and the
    # frame there mixes in the background): the residual is continued from inside, and the
    # alignment is judged inside
    b = max(6, round(0.02 * max(h, w)))
    inner = np.zeros((h, w), bool)
    inner[b:-b, b:-b] = True
    ok &= inner
    if ok.sum() < 64:
        return m
    before = alignment_error(ref, image, ms, ok)
    texture = cv2.GaussianBlur(np.abs(cv2.Laplacian(cv2.GaussianBlur(ref, (0, 0), 1), cv2.CV_32F)), (0, 0), 2)
    sigma = config.smooth * float(np.hypot(h, w))
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    grid = pixel_grid(h, w).astype(np.float32)

    def one_pass(cur: np.ndarray) -> np.ndarray:
        pulled = fine_detail(sample(image, cur))
        flow = dis.calc(_to8(ref), _to8(pulled), None)        # ref(x) ~ pulled(x + flow(x))
        q = grid + flow
        fit = np.abs(sample_replicate(pulled[..., None], q)[..., 0] - ref)
        wgt = texture * np.exp(-((fit / 0.5) ** 2)) * ok + 1e-6
        return cur + smooth_surface(sample_replicate(cur, q) - cur, wgt, sigma)

    starts = [(m, ms)]
    if start is not None:
        ss = resize_map(np.nan_to_num(start, nan=-1e4), h, w)
        if inside(ss, *image.shape[:2])[ok].all():
            starts.append((start, ss))
    # one pass from each start; the rest from the one that aligns best after it. One pass
    # also tells whether there is anything to gain (a flat poster's exact fit: no).
    tried = [(alignment_error(ref, image, c, ok), full, s0, c)
             for full, s0 in starts for c in [one_pass(s0)]]
    err, base, base_s, cur = min(tried, key=lambda t: t[0])
    if not err < config.accept * before:
        return m
    for _ in range(config.passes - 1):
        cur = one_pass(cur)
    if not alignment_error(ref, image, cur, ok) < config.accept * before:
        return m
    if float(np.linalg.norm(cur - ms, axis=-1)[ok].mean()) <= config.min_shift:
        return m
    # compose the smooth residual at full resolution: upsampling the residual (not the map)
    # keeps the border exact
    return (base + resize_map(cur - base_s, hm, wm)).astype(np.float32)


def is_homography_map(m: np.ndarray, H: np.ndarray | None = None, tol: float = 0.01) -> bool:
    """Whether a map ``(Hm, Wm, 2)`` is the homography ``H``'s (default: its own best fit),
    to ``tol`` px on a coarse grid."""
    H = fit_homography(m, robust=False, stride=8) if H is None else H
    if H is None:
        return False
    grid = pixel_grid(*m.shape[:2], stride=8)
    d = np.abs(apply_homography(H, grid) - m[::8, ::8])
    return bool(np.nanmax(d, initial=0.0) < tol)


class PolishedMatcher:
    """Any matcher followed by the dense polish (method names ``"<base>+flow"``)."""

    def __init__(self, base, config: PolishConfig = PolishConfig()):
        self.base, self.config = base, config
        self.name = f"{base.name}+flow"
        self.base_init = accepts_init(base)
        self.accepts_init = True     # the polish starts from it where it fits better

    def match(self, marker: np.ndarray, image: np.ndarray, init: np.ndarray | None = None) -> Correspondence:
        """As every matcher; ``init`` ``(Hm, Wm, 2)``: the last frame's map, handed to the base
        matcher where it takes one, and a second start for the polish."""
        c = self.base.match(marker, image, init=init) if init is not None and self.base_init \
            else self.base.match(marker, image)
        if c.homography is None:
            return c
        valid = (c.confidence >= 0.5) & np.isfinite(c.map).all(-1)
        m0 = np.nan_to_num(c.map, nan=-1e4)
        # the last frame's map is a second start only where that frame needed the polish (a
        # flat poster's frames are exact homographies: no second start, no extra cost)
        again = init if init is not None and not is_homography_map(init) else None
        m = polish_map(marker, image, m0, valid, self.config, start=again)
        if m is m0:
            return c
        m = np.where(np.isfinite(c.map), m, np.nan).astype(np.float32)
        # the homography of the surface the polished map describes: on a bend the base's fit
        # to sparse matches wobbles from frame to frame, and smoothing over time follows it
        H = fit_homography(m, c.confidence, robust=False)
        return Correspondence(m, c.confidence, H if H is not None else c.homography)
