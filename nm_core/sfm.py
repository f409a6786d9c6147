"""Posed image pairs from reconstructions a user brings: COLMAP models and the MegaDepth
layout. They feed the SED loss (paper section 3.3).

Poses are world->camera, ``X_cam = R X_world + t``. Intrinsics are converted to nm_core's
pixel-centre convention (COLMAP puts the centre of the top-left pixel at (0.5, 0.5)). Lens
distortion is ignored: F is built from the pinhole part, which is what SED assumes.
"""
from __future__ import annotations

import os
import pickle
import struct
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .images import ImageError

# model id -> (name, number of parameters); the pinhole part is read from the first ones.
_COLMAP_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4),
                  3: ("RADIAL", 5), 4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8),
                  6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
                  9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12)}
_SINGLE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE",
                 "RADIAL_FISHEYE", "FOV"}


@dataclass(frozen=True)
class View:
    """One posed image: ``K`` ``(3, 3)`` in nm_core's convention, world->camera ``R``, ``t``,
    and the ids of the 3-D points it sees."""

    path: Path
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: frozenset


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """``(w, x, y, z)`` unit quaternion -> ``(3, 3)`` rotation."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def relative_pose(a: View, b: View) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` with ``X_b = R X_a + t`` for camera coordinates of views ``a`` and ``b``."""
    R = b.R @ a.R.T
    return R, b.t - R @ a.t


def _intrinsics(model: str, params) -> np.ndarray:
    if model in _SINGLE_FOCAL:
        fx = fy = params[0]
        cx, cy = params[1], params[2]
    else:
        fx, fy, cx, cy = params[:4]
    return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])


def _read_text(d: Path):
    cams = {}
    for line in (d / "cameras.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            f = line.split()
            cams[int(f[0])] = _intrinsics(f[1], [float(v) for v in f[4:]])
    images = []
    lines = [l for l in (d / "images.txt").read_text().splitlines() if not l.startswith("#")]
    for head, pts in zip(lines[0::2], lines[1::2]):
        f = head.split()
        if len(f) < 10:
            continue
        ids = [int(v) for v in pts.split()[2::3]]
        images.append((np.float64(f[1:5]), np.float64(f[5:8]), int(f[8]), f[9],
                       frozenset(i for i in ids if i >= 0)))
    return cams, images


def _read_binary(d: Path):
    cams = {}
    with open(d / "cameras.bin", "rb") as fh:
        for _ in range(struct.unpack("<Q", fh.read(8))[0]):
            cid, mid, _, _ = struct.unpack("<iiQQ", fh.read(24))
            name, n = _COLMAP_MODELS[mid]
            cams[cid] = _intrinsics(name, struct.unpack(f"<{n}d", fh.read(8 * n)))
    images = []
    with open(d / "images.bin", "rb") as fh:
        for _ in range(struct.unpack("<Q", fh.read(8))[0]):
            vals = struct.unpack("<i7di", fh.read(64))
            name = b""
            while (c := fh.read(1)) != b"\x00":
                name += c
            n = struct.unpack("<Q", fh.read(8))[0]
            pts = np.frombuffer(fh.read(24 * n), dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
            images.append((np.float64(vals[1:5]), np.float64(vals[5:8]), vals[8], name.decode(),
                           frozenset(int(i) for i in pts["id"] if i >= 0)))
    return cams, images


def read_colmap(model_dir: str | os.PathLike, image_dir: str | os.PathLike) -> list[View]:
    """Read a COLMAP model (``cameras`` and ``images``, text or binary) into views."""
    d = Path(model_dir)
    if (d / "cameras.txt").exists() and (d / "images.txt").exists():
        cams, imgs = _read_text(d)
    elif (d / "cameras.bin").exists() and (d / "images.bin").exists():
        cams, imgs = _read_binary(d)
    else:
        raise ImageError(f"{d}: not a COLMAP model (no cameras/images .txt or .bin)")
    return [View(Path(image_dir) / name, cams[cid], quat_to_rot(q), t, pts)
            for q, t, cid, name, pts in imgs]


def covisible_pairs(views: list[View], min_shared: int = 100) -> list[tuple[int, int]]:
    """Index pairs of views sharing at least ``min_shared`` 3-D points, sorted."""
    out = []
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            if len(views[i].points & views[j].points) >= min_shared:
                out.append((i, j))
    return out


# What numpy's own pickles of object arrays call: arrays, dtypes and scalars, nothing else.
_NUMPY_GLOBALS = {(m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray")
                  for n in ("_reconstruct", "scalar")} | {("numpy", "ndarray"), ("numpy", "dtype")}


class UntrustedPickle(ValueError):
    """A scene file whose object arrays call more than numpy's array builders."""


class _NumpyOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) in _NUMPY_GLOBALS:
            return super().find_class(module, name)
        raise UntrustedPickle(f"{module}.{name}")


def load_npz_safely(path: str | os.PathLike, trust: bool = False) -> dict[str, np.ndarray]:
    """Every array of an ``.npz``. Object arrays (stored as pickles) are rebuilt by an
    unpickler that admits only numpy's array, dtype and scalar builders, so a crafted file
    cannot run code; one that needs more is refused unless ``trust``, when plain unpickling
    reads it."""
    p = Path(path)
    if trust:
        with np.load(p, allow_pickle=True) as z:
            return {k: z[k] for k in z.files}
    out = {}
    try:
        with zipfile.ZipFile(p) as zf:
            for member in zf.namelist():
                if not member.endswith(".npy"):
                    continue
                with zf.open(member) as f:
                    version = np.lib.format.read_magic(f)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, fortran, dtype = read_header(f)
                    if dtype.hasobject:
                        a = _NumpyOnlyUnpickler(f).load()
                    else:
                        f.seek(0)
                        a = np.lib.format.read_array(f, allow_pickle=False)
                out[member[:-4]] = a
    except UntrustedPickle as e:
        raise UntrustedPickle(f"{p}: its object arrays call {e} when read, which could run code; "
                              "pass --trust-sfm to read it anyway if you trust the file") from None
    except (zipfile.BadZipFile, ValueError, EOFError, pickle.UnpicklingError, OSError) as e:
        raise ImageError(f"{p}: not a readable .npz scene file ({type(e).__name__}: {e})") from None
    return out


def read_megadepth(root: str | os.PathLike, min_overlap: float = 0.1,
                   trust: bool = False) -> tuple[list[View], list[tuple[int, int]]]:
    """Read MegaDepth in the layout of its common preprocessing (D2-Net / LoFTR): ``root``
    holds the images and ``scene_info/*.npz`` with ``image_paths``, ``intrinsics``
    ``(N, 3, 3)``, ``poses`` ``(N, 4, 4)`` world->camera and ``pair_infos``
    (``((i, j), overlap, ...)``). Returns all scenes' views and their pairs.

    The object arrays are read without general unpickling (see ``load_npz_safely``);
    ``trust`` allows a file that needs it."""
    r = Path(root)
    infos = sorted((r / "scene_info").glob("*.npz"))
    if not infos:
        raise ImageError(f"{r}: no scene_info/*.npz (MegaDepth layout)")
    views: list[View] = []
    pairs: list[tuple[int, int]] = []
    for f in infos:
        z = load_npz_safely(f, trust=trust)
        missing = {"image_paths", "intrinsics", "poses", "pair_infos"} - set(z)
        if missing:
            raise ImageError(f"{f}: not a MegaDepth scene file (no {', '.join(sorted(missing))})")
        base = len(views)
        for p, K, T in zip(z["image_paths"], z["intrinsics"], z["poses"]):
            K = np.array(K, np.float64) if p is not None else np.eye(3)
            # MegaDepth's intrinsics follow COLMAP's (0.5, 0.5) pixel-centre origin.
            K = K.copy()
            K[0, 2] -= 0.5
            K[1, 2] -= 0.5
            T = np.array(T, np.float64) if p is not None else np.eye(4)
            views.append(View(r / str(p), K, T[:3, :3], T[:3, 3], frozenset()))
        for info in z["pair_infos"]:
            (i, j), overlap = info[0], info[1]
            if overlap >= min_overlap and z["image_paths"][i] is not None and z["image_paths"][j] is not None:
                pairs.append((base + int(i), base + int(j)))
    return views, pairs
