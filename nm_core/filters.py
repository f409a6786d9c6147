"""Image filters shared by the polish and the compositor."""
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
