"""Random marker->image transforms with exact forward and inverse (affine, homography, TPS).

Every warp is ``F = H o D``: a global marker->image homography ``H`` after an optional
thin-plate-spline bend ``D`` that acts in the marker's own normalised coordinates
(``[-1, 1]`` over the pixel edges). ``D`` is identity for the affine and homography kinds.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import apply_homography, is_plausible_homography


def _tps_kernel(r2: np.ndarray) -> np.ndarray:
    """TPS radial basis ``U(r) = r^2 log r^2`` on squared distances (0 at r = 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r2 > 0, r2 * np.log(r2), 0.0)


@dataclass(frozen=True)
class TPS:
    """A thin-plate spline ``R^2 -> R^2`` through control points.

    ctrl: ``(K, 2)`` source control points; weights: ``(K, 2)``; affine: ``(3, 2)``.
    """

    ctrl: np.ndarray
    weights: np.ndarray
    affine: np.ndarray

    @staticmethod
    def fit(src: np.ndarray, dst: np.ndarray) -> "TPS":
        """The interpolating spline taking ``src`` ``(K, 2)`` to ``dst`` ``(K, 2)``."""
        k = len(src)
        d2 = ((src[:, None] - src[None]) ** 2).sum(-1)
        P = np.hstack([np.ones((k, 1)), src])
        L = np.zeros((k + 3, k + 3))
        L[:k, :k] = _tps_kernel(d2)
        L[:k, k:] = P
        L[k:, :k] = P.T
        rhs = np.zeros((k + 3, 2))
        rhs[:k] = dst
        sol = np.linalg.solve(L, rhs)
        return TPS(src.copy(), sol[:k], sol[k:])

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Evaluate at points ``(N, 2)``."""
        d2 = ((p[:, None] - self.ctrl[None]) ** 2).sum(-1)
        return self.affine[0] + p @ self.affine[1:] + _tps_kernel(d2) @ self.weights

    def jacobian(self, p: np.ndarray) -> np.ndarray:
        """Jacobian ``(N, 2, 2)``, ``J[n, i, j] = d out_i / d p_j``."""
        diff = p[:, None] - self.ctrl[None]                     # (N, K, 2)
        d2 = (diff ** 2).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.where(d2 > 0, 2.0 * (np.log(d2) + 1.0), 0.0)  # dU/d(r^2) * 2
        # d U / d p_j = g * diff_j ; J_ij = sum_k w_ki * g_k * diff_kj
        J = np.einsum("nk,ki,nkj->nij", g, self.weights, diff)
        return J + self.affine[1:].T[None]


@dataclass(frozen=True)
class Warp:
    """Marker->image transform ``F = H o D`` for a marker of ``size = (hm, wm)``."""

    H: np.ndarray
    size: tuple[int, int]
    bend: TPS | None = None
    kind: str = "homography"

    def _norm(self, p: np.ndarray) -> np.ndarray:
        hm, wm = self.size
        return (p + 0.5) / np.array([wm, hm]) * 2.0 - 1.0

    def _denorm(self, n: np.ndarray) -> np.ndarray:
        hm, wm = self.size
        return (n + 1.0) / 2.0 * np.array([wm, hm]) - 0.5

    def forward(self, p: np.ndarray) -> np.ndarray:
        """Marker points ``(..., 2)`` to image points ``(..., 2)``."""
        flat = p.reshape(-1, 2).astype(np.float64)
        if self.bend is not None:
            flat = self._denorm(self.bend(self._norm(flat)))
        return apply_homography(self.H, flat).reshape(p.shape)

    def inverse(self, q: np.ndarray, iters: int = 8) -> np.ndarray:
        """Image points ``(..., 2)`` to marker points by Newton's method on the bend; NaN
        where it does not converge to 1e-3 px."""
        u = apply_homography(np.linalg.inv(self.H), q.reshape(-1, 2))
        if self.bend is None:
            return u.reshape(q.shape)
        un = self._norm(u)
        n = un.copy()
        for _ in range(iters):
            r = self.bend(n) - un
            J = self.bend.jacobian(n)
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                dx = (J[:, 1, 1] * r[:, 0] - J[:, 0, 1] * r[:, 1]) / det
                dy = (-J[:, 1, 0] * r[:, 0] + J[:, 0, 0] * r[:, 1]) / det
            n = n - np.clip(np.nan_to_num(np.stack([dx, dy], 1)), -0.5, 0.5)
        p = self._denorm(n)
        err = np.linalg.norm(self._denorm(self.bend(n)) - self._denorm(un), axis=1)
        p[~(err < 1e-3)] = np.nan
        return p.reshape(q.shape)


@dataclass(frozen=True)
class WarpConfig:
    """Ranges of the random transforms (paper section 3.2 where it gives them).

    The paper's shear range of +-pi/2 is degenerate at its ends (infinite shear); we
    sample +-pi/6. ``fill`` sets the marker's size in the image before the random scale.
    """

    kinds: tuple[str, ...] = ("affine", "homography", "tps")
    rotation: float = np.pi / 3
    shear: float = np.pi / 6
    scale: tuple[float, float] = (0.75, 1.25)
    fill: float = 0.7
    shift: float = 0.15           # centre offset, fraction of the image size
    corner_jitter: float = 0.2    # homography: corner offsets, fraction of the marker's size
    tps_grid: int = 3             # bend control points per side
    tps_strength: float = 0.15    # bend displacement, normalised marker units


def _placement(rng, cfg: WarpConfig, msize, isize) -> tuple[float, np.ndarray]:
    (hm, wm), (H, W) = msize, isize
    s = cfg.fill * min(W / wm, H / hm) * rng.uniform(*cfg.scale)
    centre = np.array([W, H]) / 2.0 - 0.5 + rng.uniform(-cfg.shift, cfg.shift, 2) * [W, H]
    return s, centre


def _affine(rng, cfg: WarpConfig, msize, isize) -> np.ndarray:
    hm, wm = msize
    s, centre = _placement(rng, cfg, msize, isize)
    a = rng.uniform(-cfg.rotation, cfg.rotation)
    sh = np.tan(rng.uniform(-cfg.shear, cfg.shear))
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    A = R @ np.array([[1.0, sh], [0.0, 1.0]]) * s
    c = np.array([wm, hm]) / 2.0 - 0.5
    M = np.eye(3)
    M[:2, :2] = A
    M[:2, 2] = centre - A @ c
    return M


def _homography(rng, cfg: WarpConfig, msize, isize) -> np.ndarray:
    hm, wm = msize
    s, centre = _placement(rng, cfg, msize, isize)
    a = rng.uniform(-cfg.rotation, cfg.rotation) / 2
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    src = np.float64([[-0.5, -0.5], [wm - 0.5, -0.5], [wm - 0.5, hm - 0.5], [-0.5, hm - 0.5]])
    rel = (src - (np.array([wm, hm]) / 2.0 - 0.5)) * s
    jitter = rng.uniform(-cfg.corner_jitter, cfg.corner_jitter, (4, 2)) * s * np.array([wm, hm])
    dst = (rel + jitter) @ R.T + centre
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))


def _bend(rng, cfg: WarpConfig) -> TPS:
    g = np.linspace(-1, 1, cfg.tps_grid)
    src = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    dst = src + rng.uniform(-cfg.tps_strength, cfg.tps_strength, src.shape)
    return TPS.fit(src, dst)


def _bend_ok(t: TPS) -> bool:
    """No folds: the Jacobian stays well conditioned over the marker."""
    g = np.linspace(-1, 1, 17)
    p = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    J = t.jacobian(p)
    det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
    return bool(det.min() > 0.4)


def random_warp(rng: np.random.Generator, cfg: WarpConfig, marker_size: tuple[int, int],
                image_size: tuple[int, int]) -> Warp:
    """Draw a warp of a random kind in ``cfg.kinds``; sizes are ``(h, w)``."""
    kind = cfg.kinds[int(rng.integers(0, len(cfg.kinds)))]
    for _ in range(100):
        H = (_affine if kind == "affine" else _homography)(rng, cfg, marker_size, image_size)
        if not is_plausible_homography(H, *marker_size, min_area=0.0, max_stretch=np.inf):
            continue
        bend = None
        if kind == "tps":
            bend = _bend(rng, cfg)
            if not _bend_ok(bend):
                continue
        return Warp(H, tuple(marker_size), bend, kind)
    raise RuntimeError("could not draw a valid warp; the WarpConfig ranges are too wide")
