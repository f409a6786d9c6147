"""Where FlyingMarkers takes its markers and backgrounds from.

A pool is either a folder of the user's images or a built-in set that works offline:
the sample photos bundled with scikit-image plus procedurally generated posters. The
built-in pool comes in two disjoint halves, ``builtin:train`` and ``builtin:test``, so
that test sets never show the network a photo or poster it trained on.
"""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..images import ImageError, is_image, load_image, to_rgb8
from .posters import make_poster

# chelsea and cat are the same photo: only one is used.
_PHOTOS = {
    "train": ("camera", "brick", "cell", "clock", "coins", "colorwheel", "grass", "gravel",
              "hubble_deep_field", "logo", "moon", "retina", "text", "page"),
    "test": ("astronaut", "coffee", "rocket", "chelsea", "immunohistochemistry"),
}


@lru_cache(maxsize=2)
def _skimage_photos(split: str) -> tuple[np.ndarray, ...]:
    import skimage.data

    out = []
    for name in _PHOTOS[split]:
        img = to_rgb8(getattr(skimage.data, name)())
        if min(img.shape[:2]) < 256:  # small samples are upscaled to poster size
            s = 256 / min(img.shape[:2])
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)
        out.append(img)
    return tuple(out)


class ImagePool:
    """Random images for markers and backgrounds.

    source: a folder of images, or ``"builtin:train"`` / ``"builtin:test"``.
    """

    def __init__(self, source: str | os.PathLike = "builtin:test"):
        self.source = str(source)
        if self.source.startswith("builtin:"):
            split = self.source.split(":", 1)[1]
            if split not in _PHOTOS:
                raise ValueError(f"unknown built-in pool {self.source!r}; use builtin:train or builtin:test")
            self.split = split
            self.photos = list(_skimage_photos(split))
            self.files: list[Path] = []
        else:
            folder = Path(source)
            if not folder.is_dir():
                raise ImageError(f"{folder}: image folder does not exist")
            self.split = None
            self.files = sorted(p for p in folder.rglob("*") if is_image(p))
            if not self.files:
                raise ImageError(f"{folder}: no images found")
            self.photos = []

    def _photo(self, rng: np.random.Generator, exclude: int = -1) -> tuple[np.ndarray, int]:
        """A random photo and its index, never the one at ``exclude`` (where there are others)."""
        n = len(self.files) or len(self.photos)
        if 0 <= exclude < n and n > 1:
            i = int(rng.integers(0, n - 1))
            i += i >= exclude
        else:
            i = int(rng.integers(0, n))
        return (load_image(self.files[i]) if self.files else self.photos[i]), i

    def marker(self, rng: np.random.Generator, h: int, w: int) -> tuple[np.ndarray, int]:
        """A marker ``(h, w, 3)`` and the index of the photo it was cut from (-1: a poster,
        half of the built-in pool's markers)."""
        if not self.files and rng.random() < 0.5:
            # Posters are seeded from the pair's stream; the split offsets keep halves apart.
            seed = int(rng.integers(0, 2**31)) * 2 + (self.split == "test")
            return make_poster(np.random.default_rng(seed), h, w, self.photos), -1
        photo, i = self._photo(rng)
        return random_crop(rng, photo, h, w), i

    def background(self, rng: np.random.Generator, h: int, w: int, exclude: int = -1) -> np.ndarray:
        """A background ``(h, w, 3)``, mostly photos, never cut from the photo ``exclude``:
        another view of the marker's own photo behind it would show the marker twice, and
        the truth would then be one of two equally good answers."""
        if not self.files and rng.random() < 0.3:
            seed = int(rng.integers(0, 2**31)) * 2 + (self.split == "test")
            return make_poster(np.random.default_rng(seed), h, w, self.photos)
        return random_crop(rng, self._photo(rng, exclude)[0], h, w)


def random_crop(rng: np.random.Generator, img: np.ndarray, h: int, w: int) -> np.ndarray:
    """A random crop of ``img`` with the aspect of ``h x w``, resized to it, maybe mirrored."""
    H, W = img.shape[:2]
    aspect = w / h
    ch = int(H * rng.uniform(0.6, 1.0))
    cw = int(round(ch * aspect))
    if cw > W:
        cw = W
        ch = int(round(cw / aspect))
    y0 = int(rng.integers(0, H - ch + 1))
    x0 = int(rng.integers(0, W - cw + 1))
    crop = img[y0:y0 + ch, x0:x0 + cw]
    interp = cv2.INTER_AREA if ch > h else cv2.INTER_CUBIC
    out = cv2.resize(crop, (w, h), interpolation=interp)
    if rng.random() < 0.5:
        out = out[:, ::-1]
    return np.ascontiguousarray(out)
