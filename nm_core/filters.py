"""Image filters shared by the matchers and the compositor."""
from __future__ import annotations

import cv2
import numpy as np


def wide_blur(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of ``x`` ``(h, w[, c])`` float32 over ``sigma`` pixels, edges replicated.

    Wide blurs run on an area-averaged copy (cells of about ``sigma / 4`` pixels) and are
    interpolated back: the result is smooth anyway, and the cost no longer grows with the
    picture (an 8K frame's poster) or with ``sigma``."""
    f = int(sigma // 4)
    if f < 2:
        return cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    h, w = x.shape[:2]
    small = cv2.resize(x, (max(1, -(-w // f)), max(1, -(-h // f))), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma / f, borderType=cv2.BORDER_REPLICATE)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR).reshape(x.shape)


def fine_detail(img: np.ndarray, normalise: bool = True) -> np.ndarray:
    """The fine detail of an RGB image ``(h, w, 3)`` -> ``(h, w)`` float32: luma minus its blur
    (light and shading cancel); ``normalise`` also divides it by its local amplitude, so that a
    dim or low-contrast view of the marker looks like the marker."""
    g = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    d = g - cv2.GaussianBlur(g, (0, 0), 3)
    return d / (cv2.GaussianBlur(np.abs(d), (0, 0), 6) + 2.0) if normalise else d


def detail8(d: np.ndarray) -> np.ndarray:
    """Normalised fine detail ``(h, w)`` (``fine_detail``) as 8-bit levels around 128, what
    OpenCV's flows take."""
    return np.clip(d * 40 + 128, 0, 255).astype(np.uint8)


def band_pass(img: np.ndarray) -> np.ndarray:
    """Mid-frequency detail of an RGB picture's luma ``(h, w)`` float32."""
    g = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    return cv2.GaussianBlur(g, (0, 0), 1.2) - cv2.GaussianBlur(g, (0, 0), 5.0)


def guided_filter(guide: np.ndarray, src: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """Edge-preserving smoothing of ``src`` ``(h, w)`` float32 guided by a colour picture
    ``guide`` ``(h, w, 3)`` float32 in [0, 1] (He, Sun and Tang's guided filter, colour form):
    in every ``(2 radius + 1)``-square window the output is an affine function of the guide's
    colour, fitted to ``src`` by ridge regression (``eps``: the ridge, a colour variance below
    which an edge is smoothed over). So a soft mask's edge moves onto the guide's own edges.
    Returns ``(h, w)`` float32."""
    k = (2 * radius + 1, 2 * radius + 1)
    box = lambda x: cv2.boxFilter(x, -1, k, borderType=cv2.BORDER_REFLECT)
    I = [np.ascontiguousarray(guide[..., c], np.float32) for c in range(3)]
    p = src.astype(np.float32)
    mI = [box(c) for c in I]
    mp = box(p)
    cov_p = [box(c * p) - m * mp for c, m in zip(I, mI)]
    # the window's colour covariance (symmetric 3x3 per pixel) plus the ridge
    v = {(i, j): box(I[i] * I[j]) - mI[i] * mI[j] + (eps if i == j else 0.0)
         for i in range(3) for j in range(i, 3)}
    a, b, c, d, e, f = v[0, 0], v[0, 1], v[0, 2], v[1, 1], v[1, 2], v[2, 2]
    # its inverse by the adjugate (a, b, c / b, d, e / c, e, f)
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    det = a * A + b * B + c * C
    inv = ((A, B, C), (B, D, E), (C, E, F))
    coef = [(inv[i][0] * cov_p[0] + inv[i][1] * cov_p[1] + inv[i][2] * cov_p[2]) / det for i in range(3)]
    off = mp - sum(w * m for w, m in zip(coef, mI))
    return (sum(box(w) * c for w, c in zip(coef, I)) + box(off)).astype(np.float32)
