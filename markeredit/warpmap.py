"""The dense map as the compositor draws through it: folds and runaway stretches repaired.

A dense map ``(Hm, Wm, 2)`` (marker pixel -> frame pixel) from flow or a network can fold
over itself or stretch a few marker pixels across the frame, mostly at a corner the flow
extrapolated. Drawn as it is, the insert's texture smears out of the surface as a streak
across the background. Where the map's local area change leaves a band around the
homography's, or turns over, the map's offset from the homography is filled in from the
sound surroundings (normalised convolution, widening until it reaches), so a bend carries on
smoothly and the outline stays on the surface.
"""
from __future__ import annotations

import cv2
import numpy as np

from nm_core.geometry import homography_map, map_jacobian

STRETCH = 4.0      # a map cell whose area differs from the homography's by this factor is broken
GROW = 3           # marker pixels around a broken cell repaired with it
FILL_SIGMAS = (4.0, 12.0, 36.0)   # widening blurs that fill the repaired offsets from the rest


def area_ratio(m: np.ndarray, H: np.ndarray) -> np.ndarray:
    """Local area of the map ``(h, w, 2)`` over the homography's at every marker pixel ``(h, w)``
    (negative where the map turns over; NaN where either is undefined)."""
    def det(x: np.ndarray) -> np.ndarray:
        J = map_jacobian(x)
        return J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]

    with np.errstate(divide="ignore", invalid="ignore"):
        return det(m) / det(homography_map(H, *m.shape[:2]))


def broken_cells(m: np.ndarray, H: np.ndarray, stretch: float = STRETCH) -> np.ndarray:
    """Where the map ``(h, w, 2)`` folds or stretches away from the homography ``H``: ``(h, w)``
    bool (NaN counts as sound: the map's holes are not drawn anyway)."""
    r = area_ratio(m, H)
    finite = np.isfinite(r)
    return finite & ~((r > 1.0 / stretch) & (r < stretch))


def untangle(m: np.ndarray, H: np.ndarray, stretch: float = STRETCH) -> np.ndarray:
    """The map ``(h, w, 2)`` float32 with its folds and runaway stretches repaired (see the
    module); the map itself, unchanged, where it has none."""
    bad = broken_cells(m, H, stretch)
    if not bad.any():
        return m
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * GROW + 1, 2 * GROW + 1))
    bad = cv2.dilate(bad.astype(np.uint8), k).astype(bool)
    base = homography_map(H, *m.shape[:2])
    off = np.nan_to_num(m - base)
    good = (~bad & np.isfinite(m).all(-1)).astype(np.float32)
    fill = np.zeros_like(off)
    need = bad.copy()
    for s in FILL_SIGMAS:
        num = cv2.GaussianBlur(off * good[..., None], (0, 0), s, borderType=cv2.BORDER_REPLICATE)
        den = cv2.GaussianBlur(good, (0, 0), s, borderType=cv2.BORDER_REPLICATE)
        reached = need & (den > 1e-3)
        fill[reached] = num[reached] / den[reached][:, None]
        need &= ~reached
    out = m.copy()
    out[bad] = (base + fill)[bad]
    out[bad & need] = base[bad & need]       # nothing sound near enough: the homography
    return out.astype(np.float32)
