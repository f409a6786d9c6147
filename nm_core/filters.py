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
