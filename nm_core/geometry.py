"""Pure geometry on correspondence maps.

Pixel convention, used everywhere in nm_core and markeredit: integer coordinates are
pixel centres, x grows to the right, y grows down (OpenCV's convention). A pixel at
row ``r`` and column ``c`` has coordinates ``(x, y) = (c, r)``; the image spans
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.

A *map* is a float array ``(Hm, Wm, 2)`` holding, for every marker pixel, the
``(x, y)`` location in the other image; ``NaN`` where unknown.
"""
from __future__ import annotations

import cv2
import numpy as np

from .correspondence import VISIBLE

# A coordinate off any image, standing for NaN where a map is sampled or resized: OpenCV's
# remap and resize would spread a NaN, and an interpolation that meets this stays off.
OFF_IMAGE = -1e4


def pixel_grid(h: int, w: int, dtype=np.float64, stride: int = 1) -> np.ndarray:
    """Coordinates of every (``stride``-th) pixel centre of an ``h x w`` grid. Returns
    ``(ceil(h / stride), ceil(w / stride), 2)`` with ``[..., 0] = x``."""
    ys, xs = np.mgrid[0:h:stride, 0:w:stride]
    return np.stack([xs, ys], axis=-1).astype(dtype)


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map points ``(..., 2)`` through a ``(3, 3)`` homography. Points at infinity become NaN."""
    pts = np.asarray(pts, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    hom = flat @ H[:, :2].T + H[:, 2]
    w = hom[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = hom[:, :2] / w
    out[np.abs(w[:, 0]) < 1e-12] = np.nan
    return out.reshape(pts.shape)


def homography_map(H: np.ndarray, h: int, w: int) -> np.ndarray:
    """Dense map ``(h, w, 2)`` float32 of a marker of size ``h x w`` through ``H``
    (as ``apply_homography`` on ``pixel_grid``, without building the grid: a video calls this
    every frame)."""
    xs, ys = np.arange(w, dtype=np.float64)[None, :], np.arange(h, dtype=np.float64)[:, None]
    den = H[2, 0] * xs + H[2, 1] * ys + H[2, 2]
    at_infinity = np.abs(den) < 1e-12
    out = np.empty((h, w, 2), np.float32)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = 1.0 / den
        out[..., 0] = (H[0, 0] * xs + H[0, 1] * ys + H[0, 2]) * inv
        out[..., 1] = (H[1, 0] * xs + H[1, 1] * ys + H[1, 2]) * inv
    out[at_infinity] = np.nan
    return out


def normalised_homography(H: np.ndarray | None) -> np.ndarray | None:
    """``H / H[2, 2]`` for a ``(3, 3)`` estimate, or None where there is none, it is not
    finite, or ``H[2, 2]`` vanishes (what OpenCV's estimators can return)."""
    if H is None or not np.isfinite(H).all() or abs(H[2, 2]) < 1e-12:
        return None
    return H / H[2, 2]


def marker_corners(H: np.ndarray, hm: int, wm: int) -> np.ndarray:
    """The four outer corners ``(4, 2)`` of an ``hm x wm`` marker (pixel edges, clockwise from
    top-left) through ``H``; NaN rows for corners at infinity."""
    return apply_homography(H, _edge_corners(hm, wm))


def map_corners(m: np.ndarray, H: np.ndarray) -> np.ndarray | None:
    """The four outer corners ``(4, 2)`` of the surface a dense map ``(hm, wm, 2)`` describes,
    or None where the map does not reach a corner. Each is extrapolated from an affine fit to
    the map over a patch near the corner (4% to 20% of the marker's smaller side in from it):
    the outermost band of a dense map is its least reliable part, and on a bent marker the
    best-fit homography ``H``'s corners are not where the marker's are."""
    hm, wm = m.shape[:2]
    side = min(hm, wm)
    lo, hi = max(1, round(0.04 * side)), max(round(0.04 * side) + 4, round(0.2 * side))
    if hi > side:
        return marker_corners(H, hm, wm)
    out = []
    for ys, xs, corner in ((slice(lo, hi), slice(lo, hi), (-0.5, -0.5)),
                           (slice(lo, hi), slice(wm - hi, wm - lo), (wm - 0.5, -0.5)),
                           (slice(hm - hi, hm - lo), slice(wm - hi, wm - lo), (wm - 0.5, hm - 0.5)),
                           (slice(hm - hi, hm - lo), slice(lo, hi), (-0.5, hm - 0.5))):
        yy, xx = np.mgrid[ys, xs]
        p = m[ys, xs].reshape(-1, 2).astype(np.float64)
        ok = np.isfinite(p).all(1)
        if ok.sum() < 10:
            return None
        A = np.stack([np.ones(yy.size), xx.ravel(), yy.ravel()], 1)
        coef = np.linalg.lstsq(A[ok], p[ok], rcond=None)[0]
        out.append(np.array([1.0, *corner]) @ coef)
    return np.array(out)


def _edge_corners(h: int, w: int) -> np.ndarray:
    return np.float64([[0, 0], [w, 0], [w, h], [0, h]]) - 0.5


def is_plausible_homography(H: np.ndarray, h: int, w: int, min_area: float = 64.0,
                            max_stretch: float = 100.0) -> bool:
    """Whether ``H`` ``(3, 3)`` can show an ``h x w`` marker: its outline maps to a convex,
    unmirrored quad of at least ``min_area`` px^2, nowhere near the horizon (the local area
    scale at the corners varies by at most ``max_stretch``). A fit to matches along a line
    or on a repeated pattern is often none of these."""
    c = _edge_corners(h, w)
    q = apply_homography(H, c)
    if not np.isfinite(q).all():
        return False
    e = np.roll(q, -1, 0) - q
    cross = e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0]
    # corner i's cross product is twice triangle (i-1, i, i+1); the four add up to 4 x area
    if not (cross > 0).all() or cross.sum() / 4 < min_area:
        return False
    # a homography's area scale at x is det(H) / d(x)^3, d its projective denominator (one
    # sign over a convex quad that does not cross the horizon)
    d = np.abs(c @ H[2, :2] + H[2, 2])
    return bool(d.max() ** 3 <= max_stretch * d.min() ** 3)


def centre_scale(H: np.ndarray, h: int, w: int) -> np.float64:
    """How many target pixels one pixel of an ``h x w`` grid covers at its centre under the
    homography ``H`` ``(3, 3)``, by area (the square root of the local Jacobian's determinant);
    NaN where ``H`` sends the centre to infinity. A NumPy float64, so that arrays scaled by it
    compute in double precision."""
    c = np.float64([[w / 2, h / 2], [w / 2 + 1, h / 2], [w / 2, h / 2 + 1]])
    f = apply_homography(H, c)
    (ax, ay), (bx, by) = f[1] - f[0], f[2] - f[0]
    return np.sqrt(abs(ax * by - ay * bx))


def intrinsics(focal: float, width: int, height: int) -> np.ndarray:
    """``(3, 3)`` pinhole intrinsics: square pixels, the principal point at the frame's centre
    ``((width - 1) / 2, (height - 1) / 2)`` in the pixel-centre convention."""
    return np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]], np.float64)


def marker_to_world(marker_size: tuple[int, int], marker_width: float) -> np.ndarray:
    """``(3, 3)``: marker pixels (u, v, 1) -> world (X, Y, 1) on the marker's plane z = 0, the
    marker ``marker_width`` wide: pixel centre (u, v) is at ((u + 0.5) s, (v + 0.5) s),
    s = marker_width / marker pixels across (``marker_size`` (w, h))."""
    s = marker_width / marker_size[0]
    return np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1]], np.float64)


def plane_homography(K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(3, 3)``: the world plane z = 0, (X, Y, 1), -> pixels of the camera ``K [R | t]``
    (``x_cam = R @ X + t``): ``K [r1 r2 t]``."""
    return K @ np.column_stack([R[:, 0], R[:, 1], t])


def scale_matrix(sx: float, sy: float) -> np.ndarray:
    """Homography that resizes an image by ``(sx, sy)`` under the pixel-centre convention.

    ``x' = (x + 0.5) * sx - 0.5``: pixel edges, not centres, scale.
    """
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def resize_map(m: np.ndarray, h: int, w: int) -> np.ndarray:
    """Resample a map ``(hm, wm, 2)`` onto a marker grid of ``h x w`` (values unchanged).

    Only the sampling grid changes; the stored image coordinates are not rescaled.
    """
    return cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


def inside(m: np.ndarray, h: int, w: int) -> np.ndarray:
    """Boolean ``(...)``: whether points ``(..., 2)`` fall inside an ``h x w`` image."""
    x, y = m[..., 0], m[..., 1]
    with np.errstate(invalid="ignore"):
        return (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)


def sample(img: np.ndarray, m: np.ndarray, border_value=0) -> np.ndarray:
    """Bilinearly sample ``img`` ``(H, W[, C])`` at the points of map ``m`` ``(h, w, 2)``.

    NaN points read ``border_value``. Returns ``(h, w[, C])`` in ``img``'s dtype.
    """
    mx = np.nan_to_num(m[..., 0], nan=OFF_IMAGE).astype(np.float32)
    my = np.nan_to_num(m[..., 1], nan=OFF_IMAGE).astype(np.float32)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=border_value)


def fit_homography(m: np.ndarray, weight: np.ndarray | None = None, stride: int = 4,
                   thresh: float = 3.0, robust: bool = True) -> np.ndarray | None:
    """Best-fit marker->image homography of a dense map: robust (MAGSAC), or with
    ``robust=False`` least squares over all usable pixels (smooth in the map: a bent
    surface's fit does not jump between inlier sets from frame to frame).

    m: ``(h, w, 2)`` map; weight: ``(h, w)`` confidence, pixels below ``VISIBLE`` are ignored.
    Returns ``(3, 3)`` float64 or None when fewer than 8 usable pixels remain.
    """
    grid = pixel_grid(*m.shape[:2], stride=stride).reshape(-1, 2)
    dst = m[::stride, ::stride].reshape(-1, 2).astype(np.float64)
    ok = np.isfinite(dst).all(axis=1)
    if weight is not None:
        ok &= weight[::stride, ::stride].reshape(-1) >= VISIBLE
    if ok.sum() < 8:
        return None
    if robust:
        H, _ = cv2.findHomography(grid[ok], dst[ok], cv2.USAC_MAGSAC, thresh, maxIters=2000,
                                  confidence=0.999)
    else:
        H, _ = cv2.findHomography(grid[ok], dst[ok], 0)
    return normalised_homography(H)


def is_homography_map(m: np.ndarray, H: np.ndarray | None = None, tol: float = 0.01) -> bool:
    """Whether a map ``(Hm, Wm, 2)`` is the homography ``H``'s (default: its own best fit),
    to ``tol`` px on a coarse grid."""
    H = fit_homography(m, robust=False, stride=8) if H is None else H
    if H is None:
        return False
    grid = pixel_grid(*m.shape[:2], stride=8)
    d = np.abs(apply_homography(H, grid) - m[::8, ::8])
    return bool(np.nanmax(d, initial=0.0) < tol)


def map_jacobian(m: np.ndarray) -> np.ndarray:
    """Per-pixel Jacobian ``(h, w, 2, 2)`` of a map by central differences.

    ``J[..., i, j] = d m_i / d x_j`` with ``x_0 = x`` (columns) and ``x_1 = y`` (rows).
    """
    J = np.empty(m.shape[:2] + (2, 2), np.float32)
    for i in range(2):
        gy, gx = np.gradient(m[..., i].astype(np.float32))
        J[..., i, 0] = gx
        J[..., i, 1] = gy
    return J


def invert_map(m: np.ndarray, shape: tuple[int, int], init_h: np.ndarray | None = None,
               iters: int = 8, tol: float = 0.5, outside: float = 0.0) -> np.ndarray:
    """Invert a marker->image map into an image->marker map by Newton's method.

    m: ``(hm, wm, 2)`` map, smooth and locally invertible where finite.
    shape: ``(H, W)`` of the image. init_h: ``(3, 3)`` marker->image homography for the
    starting guess (fitted from ``m`` when None).
    Returns ``(H, W, 2)`` float32 marker coordinates; NaN where no marker point lands
    within ``tol`` pixels. outside: also keep points up to this many marker pixels (at most 1)
    beyond the marker's outline (the map extended linearly), for an anti-aliased edge.
    """
    hm, wm = m.shape[:2]
    H, W = shape
    if init_h is None:
        init_h = fit_homography(m)
    out = np.full((H, W, 2), np.nan, np.float32)
    if init_h is None:
        return out
    q = pixel_grid(H, W, np.float32)
    p = homography_map(np.linalg.inv(init_h), H, W)
    # A linearly extrapolated border ring keeps the map exact out to the marker's pixel
    # edges (-0.5) and Newton steps defined beyond; sampling is shifted by that ring.
    mp = pad_linear(m.astype(np.float32))
    J = map_jacobian(mp).reshape(hm + 2, wm + 2, 4)
    for _ in range(iters):
        f = sample_replicate(mp, p + 1)
        j = sample_replicate(J, p + 1).reshape(H, W, 2, 2)
        r = q - f
        det = j[..., 0, 0] * j[..., 1, 1] - j[..., 0, 1] * j[..., 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (j[..., 1, 1] * r[..., 0] - j[..., 0, 1] * r[..., 1]) / det
            dy = (-j[..., 1, 0] * r[..., 0] + j[..., 0, 0] * r[..., 1]) / det
        step = np.stack([dx, dy], -1)
        step = np.clip(np.nan_to_num(step, nan=0.0), -50, 50)
        p = p + step
    f = sample_replicate(mp, p + 1)
    err = np.linalg.norm(f - q, axis=-1)
    ok = np.isfinite(err) & (err < tol) & inside(p + outside, hm + 2 * outside, wm + 2 * outside)
    out[ok] = p[ok]
    return out


def pad_linear(m: np.ndarray) -> np.ndarray:
    """Pad ``(h, w, C)`` by one pixel on every side with linear extrapolation."""
    p = np.pad(m, ((1, 1), (1, 1), (0, 0)), mode="edge")
    p[0] = 2 * p[1] - p[2]
    p[-1] = 2 * p[-2] - p[-3]
    p[:, 0] = 2 * p[:, 1] - p[:, 2]
    p[:, -1] = 2 * p[:, -2] - p[:, -3]
    return p


def sample_replicate(img: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Bilinear sample of a float ``img`` ``(h, w, C)`` at ``p`` ``(H, W, 2)``, edges replicated."""
    px = np.nan_to_num(p[..., 0], nan=OFF_IMAGE).astype(np.float32)
    py = np.nan_to_num(p[..., 1], nan=OFF_IMAGE).astype(np.float32)
    out = cv2.remap(img, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(p.shape[:2] + img.shape[2:])


def warp_marker(marker: np.ndarray, m: np.ndarray, shape: tuple[int, int],
                confidence: np.ndarray | None = None,
                init_h: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render the marker into the image frame along a map.

    marker: ``(hm, wm, 3)`` uint8; m: ``(hm, wm, 2)`` map; shape: ``(H, W)`` of the image.
    confidence: ``(hm, wm)``; image pixels whose marker point has confidence below ``VISIBLE``
    are left uncovered. init_h: starting homography for the inversion (see invert_map).
    Returns ``(warped (H, W, 3) uint8, covered (H, W) bool)``.
    """
    inv = invert_map(m, shape, init_h=init_h)
    if confidence is not None:
        vis = sample(confidence.astype(np.float32), inv) >= VISIBLE
        inv[~vis] = np.nan
    covered = np.isfinite(inv).all(-1)
    warped = sample(marker, inv)
    warped[~covered] = 0
    return warped, covered


def rectify(image: np.ndarray, M: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Sample ``image`` ``(H, W[, C])`` on an ``size = (h, w)`` grid through ``M``.

    M: ``(3, 3)`` homography from the grid's pixels to the image's (for MarkerNet: the
    working marker grid to the image, so that the result looks like the marker up to what
    ``M`` got wrong). Where the grid samples the image more coarsely than its pixels, the
    image is blurred first so that the result does not alias. Outside the image reads 0.
    Returns ``(h, w[, C])`` in ``image``'s dtype.
    """
    h, w = size
    shrink = centre_scale(M, h, w)       # image pixels per grid pixel, at the centre
    if np.isfinite(shrink) and shrink > 1.0:
        image = cv2.GaussianBlur(image, (0, 0), 0.5 * np.sqrt(shrink ** 2 - 1))
    return cv2.warpPerspective(image, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
