"""Classical baselines: keypoints, ratio test and a robust homography (the paper's SIFT+H)."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from .correspondence import Correspondence
from .geometry import homography_map, inside


@dataclass(frozen=True)
class KeypointConfig:
    """Settings of a keypoint + homography matcher."""

    detector: str = "sift"          # "sift" or "orb"
    max_features: int = 8000
    ratio: float = 0.8              # Lowe's ratio test
    ransac_thresh: float = 3.0      # MAGSAC inlier threshold, pixels
    min_matches: int = 4            # below this the matcher gives up
    min_inliers: int = 8            # a homography from fewer inliers is nearly always wrong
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


class KeypointHomographyMatcher:
    """Detect, describe, match with the ratio test, fit a homography with MAGSAC."""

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
        self._cache_key, self._cache = None, None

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
        """Keypoints of the marker, cached: a video matches the same marker in every frame."""
        key = hashlib.blake2b(np.ascontiguousarray(marker).data, digest_size=16).digest() + bytes(str(marker.shape), "ascii")
        if self._cache_key != key:
            self._cache = self._features(marker)
            self._cache_key = key
        return self._cache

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
        if len(good) < c.min_matches:
            return None
        src = k1[[g.queryIdx for g in good]]
        dst = k2[[g.trainIdx for g in good]]
        H, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, c.ransac_thresh,
                                     maxIters=10000, confidence=0.999)
        if H is None or mask is None or int(mask.sum()) < c.min_inliers:
            return None
        if not np.isfinite(H).all() or abs(H[2, 2]) < 1e-12:
            return None
        H = H / H[2, 2]
        if np.linalg.det(H[:2, :2]) <= 0:  # a mirrored marker is a wrong fit
            return None
        return H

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
