"""Photometric variation and occluders that a marker must survive."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PhotometricConfig:
    """Ranges of the effects; a probability of 0 turns an effect off."""

    gain: tuple[float, float] = (1.0, 1.0)        # global lighting gain
    shading: float = 0.0                          # spatially varying gain amplitude
    gamma: tuple[float, float] = (1.0, 1.0)
    cast: float = 0.0                             # per-channel gain spread
    noise: float = 0.0                            # max Gaussian sigma, in [0, 1] units
    p_jpeg: float = 0.0
    jpeg_quality: tuple[int, int] = (40, 95)
    p_blur: float = 0.0
    blur_length: float = 0.0                      # max motion-blur length, pixels
    p_occluder: float = 0.0
    max_occluders: int = 0


PHOTOMETRIC = {
    "none": PhotometricConfig(),
    "default": PhotometricConfig(gain=(0.5, 1.3), shading=0.35, gamma=(0.75, 1.35), cast=0.12,
                                 noise=0.02, p_jpeg=0.4, p_blur=0.3, blur_length=7.0,
                                 p_occluder=0.4, max_occluders=2),
    "harsh": PhotometricConfig(gain=(0.15, 1.8), shading=0.6, gamma=(0.5, 2.0), cast=0.25,
                               noise=0.05, p_jpeg=0.6, jpeg_quality=(20, 80), p_blur=0.5,
                               blur_length=15.0, p_occluder=0.6, max_occluders=4),
}


def shading_field(rng: np.random.Generator, h: int, w: int, amplitude: float) -> np.ndarray:
    """A smooth positive gain field ``(h, w)``: a linear ramp plus a few soft light blobs."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    xs, ys = xs / w - 0.5, ys / h - 0.5
    a = rng.uniform(0, 2 * np.pi)
    f = (xs * np.cos(a) + ys * np.sin(a)) * rng.uniform(-1, 1)
    for _ in range(int(rng.integers(0, 3))):
        cx, cy = rng.uniform(-0.5, 0.5, 2)
        s = rng.uniform(0.1, 0.4)
        f += rng.uniform(-1, 1) * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * s * s))
    f = f / max(float(np.abs(f).max()), 1e-6)
    return np.exp(amplitude * f).astype(np.float32)


def motion_blur(img: np.ndarray, length: float, angle: float) -> np.ndarray:
    """Linear motion blur of ``length`` pixels at ``angle`` radians: the mean of the picture
    moved along a segment that long (a shutter open while it moved), sub-pixel exact: the
    segment is sampled 4 times a pixel and each sample shared among its 4 nearest taps."""
    n = max(2, int(np.ceil(4 * length)))
    t = ((np.arange(n) + 0.5) / n - 0.5) * length
    r = int(np.ceil(length / 2)) + 1
    x, y = r + t * np.cos(angle), r + t * np.sin(angle)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    kernel = np.zeros((2 * r + 2, 2 * r + 2), np.float64)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            np.add.at(kernel, (y0 + dy, x0 + dx), wx * wy / n)
    return cv2.filter2D(img, -1, kernel[:-1, :-1].astype(np.float32), borderType=cv2.BORDER_REFLECT)


def apply_photometric(rng: np.random.Generator, img: np.ndarray, cfg: PhotometricConfig) -> np.ndarray:
    """The image ``(H, W, 3)`` uint8 as a camera under other light would record it."""
    h, w = img.shape[:2]
    f = img.astype(np.float32) / 255.0
    f = f ** 2.2  # work in linear light
    gain = rng.uniform(*cfg.gain)
    if cfg.shading > 0:
        gain = gain * shading_field(rng, h, w, cfg.shading)[..., None]
    cast = 1.0 + rng.uniform(-cfg.cast, cfg.cast, 3).astype(np.float32)
    f = f * gain * cast
    if cfg.p_blur > 0 and rng.random() < cfg.p_blur:
        f = motion_blur(f, rng.uniform(1.0, max(cfg.blur_length, 1.0)), rng.uniform(0, np.pi))
    f = np.clip(f, 0, 1) ** (1 / 2.2)
    f = f ** rng.uniform(*cfg.gamma)
    if cfg.noise > 0:
        f = f + rng.normal(0, rng.uniform(0, cfg.noise), f.shape).astype(np.float32)
    out = np.clip(f * 255 + 0.5, 0, 255).astype(np.uint8)
    if cfg.p_jpeg > 0 and rng.random() < cfg.p_jpeg:
        q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return out


def add_occluders(rng: np.random.Generator, img: np.ndarray, region: np.ndarray,
                  cfg: PhotometricConfig, textures: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Paint random occluders over ``img``, near the marker ``region`` ``(H, W)`` bool.

    Returns ``(image, occluder alpha (H, W) float32 in [0, 1])``.
    """
    h, w = img.shape[:2]
    alpha = np.zeros((h, w), np.float32)
    if cfg.max_occluders == 0 or rng.random() >= cfg.p_occluder:
        return img, alpha
    ys, xs = np.nonzero(region)
    if len(xs) == 0:
        return img, alpha
    out = img.astype(np.float32)
    scale = np.sqrt(len(xs))
    for _ in range(int(rng.integers(1, cfg.max_occluders + 1))):
        i = int(rng.integers(0, len(xs)))
        cx, cy = int(xs[i]), int(ys[i])
        mask = np.zeros((h, w), np.uint8)
        r = rng.uniform(0.05, 0.2) * scale
        if rng.random() < 0.5:
            axes = (max(2, int(r)), max(2, int(r * rng.uniform(0.3, 1.5))))
            cv2.ellipse(mask, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, 255, -1, cv2.LINE_AA)
        else:
            n = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = r * rng.uniform(0.5, 1.5, n)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
            cv2.fillPoly(mask, [pts], 255, cv2.LINE_AA)
        a = mask.astype(np.float32) / 255.0
        if textures and rng.random() < 0.7:
            t = textures[int(rng.integers(0, len(textures)))]
            fill = cv2.resize(t, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
        else:
            fill = np.broadcast_to(rng.uniform(0, 255, 3).astype(np.float32), (h, w, 3))
        out = out * (1 - a[..., None]) + fill * a[..., None]
        alpha = np.maximum(alpha, a)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), alpha
