"""Pictures of a correspondence: the warped marker and a colour-coded grid."""
from __future__ import annotations

import cv2
import numpy as np

from .correspondence import Correspondence
from .geometry import apply_homography, pixel_grid, warp_marker


def grid_texture(h: int, w: int, step: int = 32) -> np.ndarray:
    """A marker-sized ``(h, w, 3)`` picture coloured by position, with grid lines every ``step``."""
    g = pixel_grid(h, w, np.float32)
    hue = (g[..., 0] / max(w - 1, 1) * 150).astype(np.uint8)
    val = (120 + g[..., 1] / max(h - 1, 1) * 135).astype(np.uint8)
    hsv = np.stack([hue, np.full_like(hue, 200), val], -1)
    img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    img[::step] = 255
    img[:, ::step] = 255
    return img


def visualize(marker: np.ndarray, image: np.ndarray, c: Correspondence) -> np.ndarray:
    """Two panels side by side, ``(H, 2W, 3)``: the marker warped onto the image (half
    transparent), and the colour-coded grid of the correspondence over the dimmed image."""
    shape = image.shape[:2]
    hm, wm = marker.shape[:2]
    warped, cov = warp_marker(marker, c.map, shape, c.confidence, c.homography)
    left = image.copy()
    left[cov] = (0.5 * image[cov] + 0.5 * warped[cov]).astype(np.uint8)
    grid, gcov = warp_marker(grid_texture(hm, wm), c.map, shape, c.confidence, c.homography)
    right = (image * 0.35).astype(np.uint8)
    right[gcov] = grid[gcov]
    if c.homography is not None:
        corners = np.float64([[0, 0], [wm, 0], [wm, hm], [0, hm]]) - 0.5
        q = apply_homography(c.homography, corners)
        if np.isfinite(q).all():
            cv2.polylines(left, [np.round(q).astype(np.int32)], True, (255, 40, 40), 2, cv2.LINE_AA)
    if not c.found:
        cv2.putText(left, "marker not found", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.9,
                    (255, 60, 60), 2, cv2.LINE_AA)
    return np.hstack([left, right])
