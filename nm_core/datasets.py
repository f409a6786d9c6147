"""Converters from public benchmark layouts to pair folders."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .images import ImageError, load_image
from .pairs import write_pair


def convert_oxford(src: str | os.PathLike, dst: str | os.PathLike) -> list[Path]:
    """Convert an Oxford affine-covariant sequence (``img1..img6`` and ``H1toKp``) into a pair
    folder: marker = img1, image = imgK, H.txt = H1toKp. Returns the pair subfolders."""
    s, d = Path(src), Path(dst)
    first = sorted(s.glob("img1.*"))
    if not first:
        raise ImageError(f"{s}: not an Oxford sequence (no img1.*)")
    marker = load_image(first[0])
    out = []
    for k in range(2, 7):
        img = sorted(s.glob(f"img{k}.*"))
        hfile = s / f"H1to{k}p"
        if not img or not hfile.exists():
            continue
        H = np.loadtxt(hfile).reshape(3, 3)
        pair = d / f"{s.name}_1to{k}"
        write_pair(pair, marker, load_image(img[0]), homography=H / H[2, 2])
        out.append(pair)
    if not out:
        raise ImageError(f"{s}: no imgK with H1toKp found")
    return out
