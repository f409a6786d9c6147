"""Edits drawn on a keyframe: what the user drew, and the surface around it that carries it."""
from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from nm_core.geometry import rectify

from .anchors import marker_from_corners
from .composite import Layer
from .render import Surface

log = logging.getLogger(__name__)

EDIT_SEEN = 0.05   # a layer pixel this opaque or more is part of the edit


@dataclass(frozen=True)
class Edit:
    """One edit: the edited keyframe ``rgb`` ``(H, W, 3)`` uint8 with ``alpha`` None (what
    changed is the edit), or an RGBA layer of the frame's size; ``region`` ``(x, y, w, h)``,
    the surface it is tracked on (None: around the edit, ``default_region``), or ``corners``
    ``(4, 2)`` (top-left, top-right, bottom-right, bottom-left), the surface's outline in the
    keyframe, rectified (``anchors.marker_from_corners``); ``name`` (its file) for the messages."""

    rgb: np.ndarray
    alpha: np.ndarray | None = None
    region: tuple[int, int, int, int] | None = None
    name: str | os.PathLike | None = None
    corners: np.ndarray | None = None


def edit_layer(edit: np.ndarray, keyframe: np.ndarray, edit_alpha: np.ndarray | None = None,
               threshold: int = 12, name: str | os.PathLike | None = None,
               noise_sigma: float = 3.0, noise_level: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """What the user drew on the keyframe: ``(rgb (H, W, 3), alpha (H, W) float32)``.

    With an RGBA layer its alpha is used; otherwise the pixels that differ from the keyframe
    by more than ``threshold`` (any channel, lightly smoothed), near a change that survives a low-pass of
    the difference: codec noise (a JPEG of the keyframe, its subsampled colour) is small,
    high-frequency and everywhere, and averages out under a Gaussian of ``noise_sigma``
    px, where a drawn edit, coherent, stays above ``noise_level``. Cleaned of specks and
    feathered. ``name`` (the edit's file) is for the messages.
    """
    who = f"{name}: " if name else ""
    if edit.shape != keyframe.shape:
        raise ValueError(f"{who}the edit is {edit.shape[1]}x{edit.shape[0]} but the keyframe is "
                         f"{keyframe.shape[1]}x{keyframe.shape[0]}")
    if edit_alpha is not None:
        return edit, edit_alpha.astype(np.float32)
    signed = edit.astype(np.float32) - keyframe.astype(np.float32)
    coherent = np.abs(cv2.GaussianBlur(signed, (0, 0), noise_sigma)).max(-1) > noise_level
    near = cv2.dilate(coherent.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    # the edit's own outline, lightly smoothed: the codec's specks beside it fall below
    diff = (np.abs(cv2.GaussianBlur(signed, (0, 0), 1.0)).max(-1) > threshold) & near.astype(bool)
    mask = cv2.morphologyEx(diff.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    if not mask.any():
        noise = " beyond compression noise" if (np.abs(signed).max(-1) > threshold).any() else ""
        raise ValueError(f"{who}the edit does not change the keyframe{noise} (nothing to propagate)")
    alpha = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 0.8)
    return edit, np.clip(alpha * 1.5, 0, 1)


def edit_box(alpha: np.ndarray) -> tuple[int, int, int, int]:
    """``(x, y, w, h)``: the bounding box of what an edit's layer ``alpha`` ``(H, W)`` draws."""
    ys, xs = np.nonzero(alpha > EDIT_SEEN)
    if len(xs) == 0:
        raise ValueError("the edit does not change the keyframe (nothing to propagate)")
    return int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)


def default_region(alpha: np.ndarray, margin: float = 0.6, min_side: int = 96) -> tuple[int, int, int, int]:
    """``(x, y, w, h)``: the edit's bounding box grown by ``margin`` of its size on every side
    (at least ``min_side`` pixels), clipped to the frame: enough surface around the edit to
    track."""
    x0, y0, w0, h0 = edit_box(alpha)
    H, W = alpha.shape
    x1, y1 = x0 + w0, y0 + h0
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    w = min(max((x1 - x0) * (1 + 2 * margin), min_side), W)
    h = min(max((y1 - y0) * (1 + 2 * margin), min_side), H)
    x = int(np.clip(round(cx - w / 2), 0, W - w))
    y = int(np.clip(round(cy - h / 2), 0, H - h))
    return x, y, int(w), int(h)


def edit_surfaces(edits: Sequence[Edit], key: np.ndarray) -> tuple[list[Surface], list[np.ndarray]]:
    """Each edit's surface on the keyframe ``key`` ``(H, W, 3)``: the marker (the keyframe's
    crop of its region) and the layer drawn on it; and where the crop sits in the keyframe,
    a homography ``(3, 3)``."""
    H, W = key.shape[:2]
    surfaces, places = [], []
    for k, e in enumerate(edits):
        name = e.name or f"edit {k}"
        rgb, alpha = edit_layer(e.rgb, key, e.alpha, name=name)
        if not (alpha > EDIT_SEEN).any():
            raise ValueError(f"{name}: the edit's layer is transparent everywhere (nothing to propagate)")
        if e.corners is not None:
            surface, place = _on_corners(key, rgb, alpha, e.corners, name)
            surfaces.append(surface)
            places.append(place)
            continue
        x, y, w, h = e.region or default_region(alpha)
        if w < 8 or h < 8 or x < 0 or y < 0 or x + w > W or y + h > H:
            raise ValueError(f"region {x},{y},{w},{h} is not inside the {W}x{H} frame")
        crop = lambda a: np.ascontiguousarray(a[y:y + h, x:x + w])
        surfaces.append(Surface(crop(key), Layer(crop(rgb), crop(alpha))))
        places.append(np.array([[1.0, 0, x], [0, 1, y], [0, 0, 1]]))
    return surfaces, places


CUT_WARNED = 0.02   # share of an edit outside its --corners that is worth a warning


def _on_corners(key: np.ndarray, rgb: np.ndarray, alpha: np.ndarray, corners: np.ndarray,
                name) -> tuple[Surface, np.ndarray]:
    """The surface inside ``corners`` on the keyframe with the edit on it, both rectified, and
    its marker->keyframe homography ``(3, 3)``."""
    try:
        taken = marker_from_corners(key, corners)
    except ValueError as e:
        raise ValueError(f"{name}: --corners: {e}") from None
    hw = taken.marker.shape[:2]
    layer = Layer(rectify(rgb, taken.homography, hw), rectify(alpha, taken.homography, hw))
    inside_quad = cv2.fillConvexPoly(np.zeros(alpha.shape, np.uint8), np.round(corners).astype(np.int32), 1)
    drawn = float(alpha.sum())
    cut = float(alpha[inside_quad == 0].sum()) / max(drawn, 1e-9)
    if cut > CUT_WARNED:
        log.warning(f"{name}: {cut:.0%} of the edit lies outside --corners; it is cut at the surface's outline")
    return Surface(taken.marker, layer), taken.homography
