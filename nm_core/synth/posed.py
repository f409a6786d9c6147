"""Synthetic posed pairs for the SED loss: a textured piecewise-planar scene seen by two
known cameras under different lighting.

The scene is a back wall filling the view and a few tilted textured panels in front of it.
Each view is ray-cast exactly (nearest plane along each pixel's ray), so the pair also
carries the dense truth, which tests use to check that SED vanishes on it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import pixel_grid, sample
from .photometric import PHOTOMETRIC, apply_photometric
from .pool import ImagePool


@dataclass(frozen=True)
class Plane:
    """``n . X = d`` in camera-1 coordinates; texture axes ``u``, ``v`` (unit, in the plane)
    from ``origin``, ``extent = (width, height)`` in scene units, and its texture."""

    n: np.ndarray
    d: float
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    extent: tuple[float, float]
    texture: np.ndarray


@dataclass(frozen=True)
class PosedPair:
    """Two views ``(H, W, 3)`` uint8, intrinsics ``K1``, ``K2`` ``(3, 3)``, the relative pose
    ``X2 = R X1 + t``, and the truth: ``map`` ``(H, W, 2)`` of view-1 pixels into view 2
    with ``valid`` ``(H, W)`` (seen in both views)."""

    image1: np.ndarray
    image2: np.ndarray
    K1: np.ndarray
    K2: np.ndarray
    R: np.ndarray
    t: np.ndarray
    map: np.ndarray
    valid: np.ndarray


def _rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = rng.uniform(-max_angle, max_angle)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _panel(rng, texture, depth, tilt) -> Plane:
    R = _rotation(rng, tilt)
    n = R @ np.array([0.0, 0.0, -1.0])
    centre = np.array([rng.uniform(-0.4, 0.4) * depth, rng.uniform(-0.3, 0.3) * depth, depth])
    u, v = R @ np.array([1.0, 0, 0]), R @ np.array([0, 1.0, 0])
    w = rng.uniform(0.3, 0.7) * depth
    h = w * texture.shape[0] / texture.shape[1]
    origin = centre - u * w / 2 - v * h / 2
    return Plane(n, float(n @ centre), origin, u, v, (w, h), texture)


def _raycast(planes: list[Plane], K: np.ndarray, R: np.ndarray, t: np.ndarray, h: int, w: int):
    """Per pixel of a camera ``X_c = R X_1 + t``: the nearest plane's index, and the
    camera-1 point hit. Returns ``(index (h, w) int, points (h, w, 3))`` with -1 for none."""
    rays = pixel_grid(h, w) @ np.linalg.inv(K)[:, :2].T + np.linalg.inv(K)[:, 2]  # (h, w, 3)
    cam = -R.T @ t                                  # camera centre in camera-1 coordinates
    dirs = rays @ R                                 # R^T r, ray directions in camera 1
    best = np.full((h, w), np.inf)
    idx = np.full((h, w), -1)
    pts = np.zeros((h, w, 3))
    for k, p in enumerate(planes):
        denom = dirs @ p.n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (p.d - cam @ p.n) / denom
        X = cam + lam[..., None] * dirs
        a = (X - p.origin) @ p.u
        b = (X - p.origin) @ p.v
        hit = (lam > 1e-6) & (a >= 0) & (a <= p.extent[0]) & (b >= 0) & (b <= p.extent[1])
        hit &= lam < best
        best[hit] = lam[hit]
        idx[hit] = k
        pts[hit] = X[hit]
    return idx, pts


def _shade(planes: list[Plane], idx: np.ndarray, pts: np.ndarray) -> np.ndarray:
    out = np.zeros(idx.shape + (3,), np.uint8)
    for k, p in enumerate(planes):
        m = idx == k
        if not m.any():
            continue
        th, tw = p.texture.shape[:2]
        a = (pts - p.origin) @ p.u / p.extent[0] * tw - 0.5
        b = (pts - p.origin) @ p.v / p.extent[1] * th - 0.5
        out[m] = sample(p.texture, np.stack([a, b], -1).astype(np.float32))[m]
    return out


def make_posed_pair(pool: ImagePool, seed: int, index: int, size: tuple[int, int] = (192, 256),
                    photometric: str = "harsh", max_rotation: float = np.deg2rad(12),
                    panels: int = 3) -> PosedPair:
    """Draw posed pair ``index`` of set ``seed``; view 2 is lit and exposed differently."""
    rng = np.random.default_rng([seed, index, 7])
    h, w = size
    f = rng.uniform(0.8, 1.3) * w
    K = np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])
    wall_depth = rng.uniform(4, 7)
    wall_tex = pool.background(rng, 480, 640)
    span = wall_depth * w / f * 1.6
    wall = Plane(np.array([0, 0, -1.0]), -wall_depth, np.array([-span / 2, -span * 0.375, wall_depth]),
                 np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (span, span * 0.75), wall_tex)
    planes = [wall] + [_panel(rng, pool.marker(rng, 240, 320)[0], rng.uniform(2, wall_depth - 0.5),
                              np.deg2rad(50)) for _ in range(int(rng.integers(1, panels + 1)))]
    R = _rotation(rng, max_rotation)
    t = rng.normal(size=3) * np.array([1, 0.5, 0.5]) * rng.uniform(0.1, 0.25) * wall_depth
    idx1, pts1 = _raycast(planes, K, np.eye(3), np.zeros(3), h, w)
    idx2, pts2 = _raycast(planes, K, R, t, h, w)
    img1, img2 = _shade(planes, idx1, pts1), _shade(planes, idx2, pts2)
    img2 = apply_photometric(rng, img2, PHOTOMETRIC[photometric])
    # Truth: project view-1 points into view 2; visible where view 2 sees the same point.
    X2 = pts1 @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = X2 @ K.T
        m = (proj[..., :2] / proj[..., 2:]).astype(np.float32)
    m[idx1 < 0] = np.nan
    seen = np.round(np.nan_to_num(m, nan=-1)).astype(int)
    inb = (seen[..., 0] >= 0) & (seen[..., 0] < w) & (seen[..., 1] >= 0) & (seen[..., 1] < h)
    valid = inb & (idx1 >= 0)
    sx, sy = np.clip(seen[..., 0], 0, w - 1), np.clip(seen[..., 1], 0, h - 1)
    valid &= idx2[sy, sx] == idx1
    return PosedPair(img1, img2, K, K.copy(), R, t, m, valid)
