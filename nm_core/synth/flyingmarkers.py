"""FlyingMarkers pairs: a marker warped into a background, with dense ground truth.

Each pair is drawn from its own random stream ``default_rng([seed, index])``, so a set
is reproducible and any pair can be regenerated alone.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..geometry import inside, pixel_grid, sample, sample_replicate
from .photometric import PHOTOMETRIC, PhotometricConfig, add_occluders, apply_photometric
from .pool import ImagePool
from .warps import Warp, WarpConfig, random_warp


@dataclass(frozen=True)
class SynthConfig:
    """What a FlyingMarkers pair looks like. Sizes are ``(height, width)``."""

    image_size: tuple[int, int] = (480, 640)
    marker_size: tuple[int, int] = (480, 640)
    warp: WarpConfig = field(default_factory=WarpConfig)
    photometric: PhotometricConfig = field(default_factory=lambda: PHOTOMETRIC["default"])


PRESETS = {name: SynthConfig(photometric=p) for name, p in PHOTOMETRIC.items()}


@dataclass(frozen=True)
class Pair:
    """One marker-image pair with its truth.

    marker ``(hm, wm, 3)``, image ``(H, W, 3)``, image_ref ``(H, W, 3)`` (same view, no
    photometric change) uint8 RGB; map ``(hm, wm, 2)`` float32; valid ``(hm, wm)`` bool
    (inside the image and not occluded); homography ``(3, 3)`` or None for bent markers.
    """

    marker: np.ndarray
    image: np.ndarray
    image_ref: np.ndarray
    map: np.ndarray
    valid: np.ndarray
    homography: np.ndarray | None
    kind: str


def _inverse_dense(warp: Warp, h: int, w: int, stride: int = 4) -> np.ndarray:
    """Image->marker map ``(h, w, 2)``; bends are inverted on a coarse grid and interpolated
    (their inverse is smooth, so the error is far below a hundredth of a pixel)."""
    if warp.bend is None:
        return warp.inverse(pixel_grid(h, w)).astype(np.float32)
    gh, gw = (h - 1) // stride + 2, (w - 1) // stride + 2
    coarse = warp.inverse(pixel_grid(gh, gw) * stride).astype(np.float32)
    q = pixel_grid(h, w, np.float32) / stride
    return cv2.remap(coarse, q[..., 0], q[..., 1], cv2.INTER_LINEAR)


def _prefilter(marker: np.ndarray, warp: Warp) -> np.ndarray:
    """Blur a marker that the warp shrinks, so that rendering it does not alias."""
    hm, wm = marker.shape[:2]
    c = np.array([[wm / 2, hm / 2], [wm / 2 + 1, hm / 2], [wm / 2, hm / 2 + 1]])
    f = warp.forward(c)
    (ax, ay), (bx, by) = f[1] - f[0], f[2] - f[0]
    scale = np.sqrt(abs(ax * by - ay * bx))
    if not np.isfinite(scale) or scale >= 1:
        return marker
    sigma = 0.5 * np.sqrt(1 / scale ** 2 - 1)
    return cv2.GaussianBlur(marker, (0, 0), sigma)


def render(marker: np.ndarray, background: np.ndarray, warp: Warp) -> tuple[np.ndarray, np.ndarray]:
    """Composite the warped marker over the background with anti-aliased edges.

    Returns ``(image (H, W, 3) uint8, marker alpha (H, W) float32)``.
    """
    H, W = background.shape[:2]
    hm, wm = marker.shape[:2]
    inv = _inverse_dense(warp, H, W)
    alpha = sample(np.ones((hm, wm), np.float32), inv)
    # colours with the edges replicated: alpha alone fades the outline (sampled with black
    # outside, the outline would be darkened twice, and its 50% level pulled inwards)
    fg = sample_replicate(_prefilter(marker, warp), inv).astype(np.float32)
    a = alpha[..., None]
    img = background.astype(np.float32) * (1 - a) + fg * a
    return np.clip(img + 0.5, 0, 255).astype(np.uint8), alpha


def make_pair(pool: ImagePool, cfg: SynthConfig, seed: int, index: int) -> Pair:
    """Draw pair ``index`` of the set ``seed``."""
    rng = np.random.default_rng([seed, index])
    (H, W), (hm, wm) = cfg.image_size, cfg.marker_size
    marker, source = pool.marker(rng, hm, wm)
    background = pool.background(rng, H, W, exclude=source)
    warp = random_warp(rng, cfg.warp, (hm, wm), (H, W))
    image_ref, alpha = render(marker, background, warp)
    gt = warp.forward(pixel_grid(hm, wm)).astype(np.float32)
    image_ref, occ = add_occluders(rng, image_ref, alpha > 0.5, cfg.photometric,
                                   pool.photos or [background])
    image = apply_photometric(rng, image_ref, cfg.photometric)
    valid = inside(gt, H, W) & np.isfinite(gt).all(-1)
    valid &= sample(occ, gt) < 0.5
    Hm = None if warp.bend is not None else warp.H / warp.H[2, 2]
    return Pair(marker, image, image_ref, gt, valid, Hm, warp.kind)


def config_for(photometric: str = "default", size: tuple[int, int] = (480, 640),
               marker_size: tuple[int, int] | None = None) -> SynthConfig:
    """A SynthConfig from a photometric preset name and sizes ``(h, w)``."""
    if photometric not in PHOTOMETRIC:
        raise ValueError(f"unknown photometric preset {photometric!r}; choose from {', '.join(PHOTOMETRIC)}")
    return replace(PRESETS[photometric], image_size=tuple(size),
                   marker_size=tuple(marker_size or size))
