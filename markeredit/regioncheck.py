"""Whether the region an edit is tracked on holds more than the surface the edit lives on.

propagate's default region is the edit's box grown on every side. Where it takes in things that
move apart from the edit's surface (the trees behind a sign), the track follows one of them,
and the edit may slide off its surface while every frame still counts as tracked. Each frame,
the region's detail (the keyframe's) is correlated with the frame pulled back along the track,
over the edit's own box (the core) and over the rest (the rim): where the two disagree by
``APART``, part of the region moved apart from the rest.
"""
from __future__ import annotations

import numpy as np

from nm_core.correspondence import VISIBLE
from nm_core.filters import band_pass
from nm_core.geometry import homography_map, inside, sample

from .tracker import TrackState

APART = 0.3          # band correlation by which the core and the rim differ in a frame ...
APART_SHARE = 0.15   # ... in this share of the frames seen: the region holds more than one surface
MIN_DETAIL = 1.5     # levels: a zone whose detail is fainter than this is not judged (a plain wall)
MIN_PIXELS = 400     # nor one with fewer pixels in view


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0


class RegionCheck:
    """Frame by frame, whether the rim of a region moves with its core (see the module)."""

    def __init__(self, marker: np.ndarray, core: tuple[int, int, int, int]):
        """marker: the region as cropped from the keyframe ``(h, w, 3)``; core: ``(x, y, w, h)``
        of the edit's own box inside it."""
        self.detail = band_pass(marker)
        x, y, w, h = core
        self.core = np.zeros(marker.shape[:2], bool)
        self.core[y:y + h, x:x + w] = True
        self.seen = self.apart = 0

    def add(self, frame: np.ndarray, s: TrackState) -> None:
        """One frame ``(H, W, 3)`` and the region's state in it."""
        if not s.visible:
            return
        hm, wm = self.detail.shape
        m = s.map if s.map is not None else homography_map(s.homography, hm, wm)
        valid = inside(m, *frame.shape[:2])
        if s.confidence is not None:
            valid &= s.confidence >= VISIBLE
        zones = (self.core & valid, ~self.core & valid)
        if any(z.sum() < MIN_PIXELS or self.detail[z].std() < MIN_DETAIL for z in zones):
            return
        pulled = band_pass(sample(frame, m))
        core, rim = (_correlation(self.detail[z], pulled[z]) for z in zones)
        self.seen += 1
        self.apart += abs(core - rim) > APART

    @property
    def holds_more(self) -> bool:
        """Whether the region held more than one surface in ``APART_SHARE`` of its frames."""
        return self.seen > 0 and self.apart > APART_SHARE * self.seen
