"""Pair folders: one subfolder per marker-image pair.

Files in a pair subfolder:
  marker.png, image.png      the inputs (required)
  H.txt                      3x3 marker->image homography (optional)
  map.npy, valid.png         float32 (Hm, Wm, 2) truth map and uint8 mask, 255 = valid (optional)
  image_ref.png              the same view, well lit (optional; alignment is scored against it)
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .geometry import homography_map, inside
from .images import ImageError, load_image, save_image


@dataclass(frozen=True)
class PairRecord:
    """A pair read from disk; truth fields are None when absent."""

    name: str
    marker: np.ndarray
    image: np.ndarray
    image_ref: np.ndarray | None
    map: np.ndarray | None
    valid: np.ndarray | None
    homography: np.ndarray | None


def write_pair(folder: str | os.PathLike, marker: np.ndarray, image: np.ndarray, *,
               homography: np.ndarray | None = None, map: np.ndarray | None = None,
               valid: np.ndarray | None = None, image_ref: np.ndarray | None = None) -> None:
    """Write one pair subfolder (created if missing)."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    save_image(d / "marker.png", marker)
    save_image(d / "image.png", image)
    if homography is not None:
        np.savetxt(d / "H.txt", homography)
    if map is not None:
        np.save(d / "map.npy", map.astype(np.float32))
        v = valid if valid is not None else np.isfinite(map).all(-1)
        save_image(d / "valid.png", v.astype(np.uint8) * 255)
    if image_ref is not None:
        save_image(d / "image_ref.png", image_ref)


def pair_dirs(root: str | os.PathLike) -> list[Path]:
    """The pair subfolders of ``root``, sorted; raises ImageError when there are none."""
    r = Path(root)
    if not r.is_dir():
        raise ImageError(f"{r}: pair folder does not exist")
    dirs = sorted(p for p in r.iterdir() if p.is_dir() and (p / "marker.png").exists())
    if not dirs:
        raise ImageError(f"{r}: no pairs found (expected subfolders with marker.png and image.png)")
    return dirs


def read_pair(d: str | os.PathLike) -> PairRecord:
    """Read one pair subfolder. When only ``H.txt`` is given the truth map is derived from it,
    valid where it lands inside the image."""
    d = Path(d)
    marker = load_image(d / "marker.png")
    image = load_image(d / "image.png")
    ref = load_image(d / "image_ref.png") if (d / "image_ref.png").exists() else None
    H = None
    if (d / "H.txt").exists():
        try:
            H = np.loadtxt(d / "H.txt").reshape(3, 3)
        except ValueError as e:
            raise ImageError(f"{d / 'H.txt'}: not a 3x3 matrix") from e
    m = valid = None
    if (d / "map.npy").exists():
        m = np.load(d / "map.npy")
        if m.shape != marker.shape[:2] + (2,):
            raise ImageError(f"{d / 'map.npy'}: shape {m.shape} does not match the marker "
                             f"{marker.shape[:2] + (2,)}")
        valid = (load_image(d / "valid.png")[..., 0] > 127) if (d / "valid.png").exists() \
            else np.isfinite(m).all(-1)
    elif H is not None:
        m = homography_map(H, *marker.shape[:2])
        valid = inside(m, *image.shape[:2])
    if valid is not None:
        valid = valid & inside(m, *image.shape[:2])
    return PairRecord(d.name, marker, image, ref, m, valid, H)
