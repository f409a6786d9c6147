"""Procedurally generated poster-like images: gradients, shapes, text and textures."""
from __future__ import annotations

import cv2
import numpy as np

_FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
          cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_PLAIN, cv2.FONT_HERSHEY_SCRIPT_SIMPLEX)
_WORDS = ("SALE", "OPEN", "NEW", "CONCERT", "MARKET", "FESTIVAL", "2026", "CAFE", "BOOK",
          "SUMMER", "CITY", "MUSIC", "ART", "50%", "TODAY", "LIVE", "EXPO", "FILM", "TOUR")


def _color(rng: np.random.Generator) -> tuple[int, int, int]:
    return tuple(int(v) for v in rng.integers(0, 256, 3))


def _gradient(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    c0 = np.array(_color(rng), np.float32)
    c1 = np.array(_color(rng), np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    if rng.random() < 0.5:
        a = rng.uniform(0, np.pi)
        t = (xs * np.cos(a) + ys * np.sin(a))
    else:
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        t = np.hypot(xs - cx, ys - cy)
    t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    return c0 * (1 - t[..., None]) + c1 * t[..., None]


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Stripes, checks or band-limited noise, as an RGB float image."""
    kind = rng.integers(0, 3)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    if kind == 0:
        a, period = rng.uniform(0, np.pi), rng.uniform(4, 40)
        t = (np.sin((xs * np.cos(a) + ys * np.sin(a)) * 2 * np.pi / period) > 0).astype(np.float32)
    elif kind == 1:
        s = rng.uniform(6, 40)
        t = ((np.floor(xs / s) + np.floor(ys / s)) % 2).astype(np.float32)
    else:
        small = rng.random((max(2, h // 8), max(2, w // 8))).astype(np.float32)
        t = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    c0 = np.array(_color(rng), np.float32)
    c1 = np.array(_color(rng), np.float32)
    return c0 * (1 - t[..., None]) + c1 * t[..., None]


def make_poster(rng: np.random.Generator, h: int = 480, w: int = 640,
                photos: list[np.ndarray] | None = None) -> np.ndarray:
    """A random poster ``(h, w, 3)`` uint8 RGB: background, shapes, text, an optional photo."""
    img = (_gradient(rng, h, w) if rng.random() < 0.6 else _texture(rng, h, w))
    img = np.ascontiguousarray(np.clip(img, 0, 255).astype(np.uint8))
    scale = min(h, w)
    for _ in range(int(rng.integers(3, 12))):
        kind = rng.integers(0, 5)
        col = _color(rng)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        size = int(rng.uniform(0.03, 0.3) * scale)
        thick = -1 if rng.random() < 0.6 else int(rng.integers(1, 8))
        if kind == 0:
            cv2.rectangle(img, (x, y), (x + size, y + int(size * rng.uniform(0.3, 2))), col, thick)
        elif kind == 1:
            cv2.circle(img, (x, y), size // 2 + 1, col, thick, cv2.LINE_AA)
        elif kind == 2:
            pts = rng.integers(-size, size + 1, (int(rng.integers(3, 7)), 2)) + [x, y]
            cv2.fillPoly(img, [pts.astype(np.int32)], col, cv2.LINE_AA)
        elif kind == 3:
            x2, y2 = int(rng.integers(0, w)), int(rng.integers(0, h))
            cv2.line(img, (x, y), (x2, y2), col, int(rng.integers(1, 10)), cv2.LINE_AA)
        else:
            tw, th = int(rng.uniform(0.15, 0.5) * w), int(rng.uniform(0.15, 0.5) * h)
            patch = np.clip(_texture(rng, th, tw), 0, 255).astype(np.uint8)
            x0, y0 = min(x, w - tw), min(y, h - th)
            img[y0:y0 + th, x0:x0 + tw] = patch
    if photos and rng.random() < 0.5:
        ph = photos[int(rng.integers(0, len(photos)))]
        tw, th = int(rng.uniform(0.3, 0.6) * w), int(rng.uniform(0.3, 0.6) * h)
        x0, y0 = int(rng.integers(0, w - tw + 1)), int(rng.integers(0, h - th + 1))
        img[y0:y0 + th, x0:x0 + tw] = cv2.resize(ph, (tw, th), interpolation=cv2.INTER_AREA)
    for _ in range(int(rng.integers(1, 5))):
        text = " ".join(rng.choice(_WORDS, int(rng.integers(1, 3))))
        font = _FONTS[int(rng.integers(0, len(_FONTS)))]
        fs = rng.uniform(0.6, 3.0) * scale / 480
        th = int(rng.integers(1, 6))
        (tw, tht), _ = cv2.getTextSize(text, font, fs, th)
        x = int(rng.integers(0, max(1, w - tw)))
        y = int(rng.integers(tht, max(tht + 1, h)))
        cv2.putText(img, text, (x, y), font, fs, _color(rng), th, cv2.LINE_AA)
    return img
