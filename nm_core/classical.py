"""Classical baselines: keypoints, ratio test and a robust homography (the paper's SIFT+H)."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .correspondence import Correspondence
from .geometry import apply_homography, homography_map, inside, is_plausible_homography, normalised_homography
from .images import content_key, remembered


@dataclass(frozen=True)
class KeypointConfig:
    """Settings of a keypoint + homography matcher."""

    detector: str = "sift"          # "sift" or "orb"
    max_features: int = 8000
    ratio: float = 0.8              # Lowe's ratio test
    ransac_thresh: float = 3.0      # MAGSAC inlier threshold, pixels
    min_matches: int = 4            # below this the matcher gives up
    min_inliers: int = 8            # a homography from fewer inliers is nearly always wrong
    refits: int = 3                 # fits tried: one that cannot show the marker is set aside
                                    # with its inliers, and the rest fitted again
    guide_radius: float = 5.0       # guided matching: image keypoints this close (px) to where
                                    # the first fit puts a marker keypoint compete for it (0: off)
    max_pixels: int = 8_500_000     # larger pictures (beyond 4K UHD) are detected on a reduced copy
    search_margin: float = 0.15     # with a hint (last frame's map), keypoints are detected only
                                    # this share of the marker's extent (+ 32 px) around it


SIFT_H = KeypointConfig(detector="sift")
ORB_H = KeypointConfig(detector="orb", max_features=5000)


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def search_window(hint: np.ndarray, height: int, width: int, margin: float,
                  align: int = 16) -> tuple[int, int, int, int] | None:
    """The image rectangle ``(x0, y0, x1, y1)`` to look for the marker in, given where it was:
    the bounding box of the finite points of the map ``hint`` ``(Hm, Wm, 2)`` grown by ``margin`` times its
    larger side plus 32 px, clipped to the ``height x width`` image. Its origin is a multiple
    of ``align`` so that the detector's pyramid samples the same grid from frame to frame (a
    window that moves by odd pixels would shift the coarse octaves' keypoints). None when the
    hint has no finite point or the window would be most of the image anyway."""
    # every 4th point and the far edges: the box of a smooth map at a fraction of the cost
    pts = np.concatenate([hint[::4, ::4].reshape(-1, 2), hint[-1], hint[:, -1]])
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        return None
    lo, hi = pts.min(0), pts.max(0)
    grow = margin * float((hi - lo).max()) + 32.0
    x0, y0 = (np.floor((lo - grow) / align) * align).astype(int)
    x1, y1 = np.ceil(hi + grow).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x1 - x0 < 32 or y1 - y0 < 32 or (x1 - x0) * (y1 - y0) > 0.8 * width * height:
        return None
    return int(x0), int(y0), int(x1), int(y1)


def _near_pairs(q: np.ndarray, k: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs ``(i, j)`` with ``|q_i - k_j| < radius``, for points ``q`` ``(N, 2)``
    (NaN rows match nothing) and ``k`` ``(M, 2)``: ``k`` is bucketed into cells of side
    ``radius`` and each ``q_i`` looks only at the 3 x 3 cells round its own."""
    ok = np.isfinite(q).all(1)
    qi = np.flatnonzero(ok)
    lo = np.minimum(k.min(0), 0.0) if len(k) else np.zeros(2)
    cell_k = np.floor((k - lo) / radius).astype(np.int64)
    cell_q = np.floor((q[qi] - lo) / radius).astype(np.int64)
    ncol = int(cell_k[:, 0].max(initial=0)) + 3
    key_k = cell_k[:, 1] * ncol + cell_k[:, 0]
    order = np.argsort(key_k, kind="stable")
    sorted_keys = key_k[order]
    rows, cols = [], []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            cx, cy = cell_q[:, 0] + dx, cell_q[:, 1] + dy
            inb = (cx >= 0) & (cx < ncol) & (cy >= 0)
            key = np.where(inb, cy * ncol + cx, -1)
            a = np.searchsorted(sorted_keys, key, "left")
            b = np.where(inb, np.searchsorted(sorted_keys, key, "right"), a)
            n = b - a
            r = np.repeat(qi, n)
            # the j-th candidate of each query: its run's start plus its place in the run
            run = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
            rows.append(r)
            cols.append(order[np.repeat(a, n) + run])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    close = ((q[rows] - k[cols]) ** 2).sum(1) < radius * radius
    return rows[close], cols[close]


def second_distances(knn: list, n: int) -> np.ndarray:
    """Each query's distance to its second-nearest descriptor, from ``knnMatch(..., k=2)``'s
    answer for ``n`` queries; ``(n,)``, -1 where it has none."""
    second = np.full(n, -1.0)
    for p in knn:
        if len(p) == 2:
            second[p[1].queryIdx] = p[1].distance
    return second


def guided_matches(k1: np.ndarray, d1: np.ndarray, k2: np.ndarray, d2: np.ndarray, predicted: np.ndarray,
                   radius: float, ratio: float, limit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Matches between keypoints ``k1`` ``(N, 2)`` and ``k2`` ``(M, 2)`` guided by where a first
    fit puts the ``k1`` points, ``predicted`` ``(N, 2)``: each ``k1`` point takes the
    descriptor-nearest of the ``k2`` points within ``radius`` px of its prediction, when that
    is nearer than ``ratio`` times the second
    there and no farther than ``limit`` ``(N,)`` (its second-nearest descriptor anywhere: a
    lone candidate must still be one of the two best). Descriptors ``d1`` ``(N, D)``, ``d2``
    ``(M, D)``: float (L2) or packed bits uint8 (Hamming). Returns the matched points
    ``(src (n, 2), dst (n, 2))``.

    The global ratio test drops a match whenever the marker repeats a detail anywhere; near
    its predicted place the repeat is usually absent, so the inliers come to cover the whole
    marker, not only its most distinctive part, and the far side of the fit stops drifting."""
    rows, cols = _near_pairs(predicted, k2, radius)
    if len(rows) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    if d1.dtype == np.uint8:
        dist = np.unpackbits(d1[rows] ^ d2[cols], axis=1).sum(1).astype(np.float64)
    else:
        dist = np.linalg.norm(d1[rows].astype(np.float32) - d2[cols].astype(np.float32), axis=1)
    order = np.lexsort((dist, rows))                  # by keypoint, then by distance
    rows, cols, dist = rows[order], cols[order], dist[order]
    first = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    has_second = np.r_[first[1:], len(rows)] - first > 1
    second = np.where(has_second, dist[np.minimum(first + 1, len(dist) - 1)], np.inf)
    keep = first[(dist[first] < ratio * second) & (dist[first] <= limit[rows[first]])]
    return k1[rows[keep]], k2[cols[keep]]


class KeypointHomographyMatcher:
    """Detect, describe, match with the ratio test, fit a homography with MAGSAC."""

    accepts_init = True    # a starting map narrows the search to a window around it

    def __init__(self, config: KeypointConfig, name: str):
        self.config = config
        self.name = name
        if config.detector == "sift":
            self._det = cv2.SIFT_create(nfeatures=config.max_features)
            self._norm = cv2.NORM_L2
        elif config.detector == "orb":
            self._det = cv2.ORB_create(nfeatures=config.max_features)
            self._norm = cv2.NORM_HAMMING
        else:
            raise ValueError(f"unknown detector {config.detector!r}")
        self._marker_cache: dict = {}    # several markers can share one matcher

    def _features(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Keypoint positions ``(n, 2)`` in ``img``'s pixels and their descriptors. Pictures over
        ``max_pixels`` are detected on an area-averaged copy (an 8K frame would cost SIFT
        gigabytes and a minute) and the positions scaled back."""
        g = _gray(img)
        s = min(1.0, float(np.sqrt(self.config.max_pixels / g.size)))
        if s < 1.0:
            g = cv2.resize(g, (max(1, round(g.shape[1] * s)), max(1, round(g.shape[0] * s))),
                           interpolation=cv2.INTER_AREA)
        kps, desc = self._det.detectAndCompute(g, None)
        pts = np.float64([k.pt for k in kps]).reshape(-1, 2)
        if s < 1.0:
            pts = (pts + 0.5) * np.array([img.shape[1] / g.shape[1], img.shape[0] / g.shape[0]]) - 0.5
        return pts, desc

    def _marker_features(self, marker: np.ndarray):
        """Keypoints of the marker, cached: a video matches the same markers in every frame."""
        return remembered(self._marker_cache, content_key(marker), lambda: self._features(marker))

    def estimate_homography(self, marker: np.ndarray, image: np.ndarray,
                            window: tuple[int, int, int, int] | None = None) -> np.ndarray | None:
        """Marker->image homography ``(3, 3)``, or None when matching fails. ``window``
        ``(x0, y0, x1, y1)``: look only there (the keypoints of the rest are not computed)."""
        c = self.config
        k1, d1 = self._marker_features(marker)
        if window is None:
            k2, d2 = self._features(image)
        else:
            x0, y0, x1, y1 = window
            k2, d2 = self._features(image[y0:y1, x0:x1])
            k2 = k2 + [x0, y0]
        if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
            return None
        pairs = cv2.BFMatcher(self._norm).knnMatch(d1, d2, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < c.ratio * p[1].distance]
        src = k1[[g.queryIdx for g in good]].reshape(-1, 2)
        dst = k2[[g.trainIdx for g in good]].reshape(-1, 2)
        hm, wm = marker.shape[:2]
        H, n = self._fit(src, dst, hm, wm)
        if H is None:
            return None
        if c.guide_radius > 0:
            g_src, g_dst = guided_matches(k1, d1, k2, d2, apply_homography(H, k1), c.guide_radius,
                                          c.ratio, second_distances(pairs, len(k1)))
            if len(g_src) > n:
                H2, n2 = self._fit(g_src, g_dst, hm, wm)
                if H2 is not None and n2 > n:
                    H, src, dst = H2, g_src, g_dst
        # MAGSAC++ returns its weighted model, which on a few dozen inliers can sit a pixel or
        # more from their least-squares fit at the marker's far side
        sel = np.linalg.norm(apply_homography(H, src) - dst, axis=1) < 0.5 * c.ransac_thresh
        if sel.sum() >= c.min_inliers:
            H3 = normalised_homography(cv2.findHomography(src[sel], dst[sel], 0)[0])
            if H3 is not None and is_plausible_homography(H3, hm, wm):
                H = H3
        return H

    def _fit(self, src: np.ndarray, dst: np.ndarray, hm: int, wm: int) -> tuple[np.ndarray | None, int]:
        """MAGSAC homography ``(3, 3)`` from matched points ``(n, 2)`` and its inlier count;
        ``(None, 0)`` when none can show the ``hm x wm`` marker (see ``refits``)."""
        c = self.config
        for _ in range(c.refits):
            if len(src) < max(c.min_matches, c.min_inliers):
                break
            H, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, c.ransac_thresh,
                                         maxIters=10000, confidence=0.999)
            H = normalised_homography(H)
            if H is None or mask is None or int(mask.sum()) < c.min_inliers:
                break
            inl = mask.ravel().astype(bool)
            if is_plausible_homography(H, hm, wm):
                return H, int(inl.sum())
            src, dst = src[~inl], dst[~inl]
        return None, 0

    def match(self, marker: np.ndarray, image: np.ndarray, init: np.ndarray | None = None) -> Correspondence:
        """Correspondence of every marker pixel; all NaN with confidence 0 on failure.
        ``init`` ``(Hm, Wm, 2)``: where the marker was (the last frame's map), used only to
        narrow the search to a window around it (see ``search_window``); a marker that left
        the window is not found, and a tracker then searches the whole image."""
        hm, wm = marker.shape[:2]
        window = None if init is None else search_window(init, *image.shape[:2], self.config.search_margin)
        H = self.estimate_homography(marker, image, window)
        if H is None:
            return Correspondence.failed(hm, wm)
        m = homography_map(H, hm, wm)
        conf = inside(m, *image.shape[:2]).astype(np.float32)
        return Correspondence(m, conf, H)
