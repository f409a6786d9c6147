"""Reading and writing images as uint8 RGB arrays, whatever their stored format."""
from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from typing import Any
from pathlib import Path

import cv2
import numpy as np


IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"})


def is_image(path: str | os.PathLike) -> bool:
    """Whether a path names a still image by its suffix (rather than a video)."""
    return Path(path).suffix.lower() in IMAGE_SUFFIXES


class ImageError(ValueError):
    """An image file that cannot be read or written; the message names the file."""


WRITABLE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm"})


def check_image_output(path: str | os.PathLike, what: str = "output") -> None:
    """Refuse an image output whose suffix names no format an RGB picture is written in,
    before any work."""
    p = Path(path)
    if p.suffix.lower() not in WRITABLE_SUFFIXES:
        got = f"suffix {p.suffix!r}" if p.suffix else "no suffix"
        raise ImageError(f"{p}: a picture {what} needs one of {', '.join(sorted(WRITABLE_SUFFIXES))} ({got})")


def _check_readable(p: Path) -> None:
    if p.is_dir():
        raise ImageError(f"{p}: is a folder, not an image")
    if not p.is_file():
        raise ImageError(f"{p}: no such file")


def to_rgb8(img: np.ndarray) -> np.ndarray:
    """Convert grayscale, RGBA, 16-bit or float images ``(H, W[, C])`` to uint8 RGB ``(H, W, 3)``.

    RGBA is composited over black (transparent marker areas carry no texture).
    """
    a = np.asarray(img)
    if a.dtype == np.uint16:
        a = (a.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif a.dtype == bool:
        a = a.astype(np.uint8) * 255
    elif np.issubdtype(a.dtype, np.floating):
        scale = 255.0 if a.max(initial=0) <= 1.0 else 1.0
        a = np.clip(a * scale + 0.5, 0, 255).astype(np.uint8)
    elif a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    elif a.ndim == 3 and a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    elif a.ndim == 3 and a.shape[2] == 4:
        alpha = a[..., 3:4].astype(np.float32) / 255.0
        a = (a[..., :3].astype(np.float32) * alpha + 0.5).astype(np.uint8)
    elif a.ndim == 3 and a.shape[2] == 2:  # gray + alpha
        alpha = a[..., 1:2].astype(np.float32) / 255.0
        a = np.repeat((a[..., :1].astype(np.float32) * alpha + 0.5).astype(np.uint8), 3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ImageError(f"unsupported image shape {img.shape}")
    return np.ascontiguousarray(a)


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file into uint8 RGB ``(H, W, 3)``; raises ImageError naming the file."""
    p = Path(path)
    _check_readable(p)
    data = np.fromfile(p, dtype=np.uint8)
    if data.size == 0:
        raise ImageError(f"{p}: file is empty")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageError(f"{p}: not a readable image")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return to_rgb8(img)


def load_layer(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read an image as ``(rgb uint8 (H, W, 3), alpha float32 (H, W) in [0, 1] or None)``;
    alpha is returned only for images that carry one."""
    p = Path(path)
    _check_readable(p)
    img = cv2.imdecode(np.fromfile(p, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if p.stat().st_size else None
    if img is None:
        raise ImageError(f"{p}: not a readable image")
    if img.ndim == 3 and img.shape[2] == 4:
        a = img[..., 3].astype(np.float32) / (65535.0 if img.dtype == np.uint16 else 255.0)
        rgb = to_rgb8(cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB))
        return rgb, a
    return load_image(p), None


def save_image(path: str | os.PathLike, img: np.ndarray) -> None:
    """Write a uint8 RGB ``(H, W, 3)`` or gray ``(H, W)`` image; the format follows the suffix."""
    p = Path(path)
    a = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(p.suffix or ".png", a)
    if not ok:
        raise ImageError(f"{p}: cannot encode an image with suffix {p.suffix!r}")
    try:
        buf.tofile(p)
    except OSError as e:
        raise OSError(e.errno, f"writing failed ({e.strerror or e})", str(p)) from None


REMEMBERED = 8   # per-marker results a cache keeps (a video asks for the same every frame)


def remembered(cache: dict, key, make: Callable[[], Any]) -> Any:
    """``cache[key]``, made by ``make()`` when missing; the cache keeps the last
    ``REMEMBERED`` keys made."""
    if key not in cache:
        if len(cache) >= REMEMBERED:
            cache.pop(next(iter(cache)))
        cache[key] = make()
    return cache[key]


def content_key(img: np.ndarray) -> bytes:
    """A short key of an array's content and shape: what caches of per-marker work (its
    keypoints, once per video) are keyed by."""
    return hashlib.blake2b(np.ascontiguousarray(img).data, digest_size=16).digest() \
        + bytes(str(img.shape), "ascii")
