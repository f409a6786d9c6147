"""What every matcher is and returns: the ``Matcher`` protocol and ``Correspondence``."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

VISIBLE = 0.5   # a marker pixel with at least this confidence counts as visible


@dataclass(frozen=True)
class Correspondence:
    """Where every marker pixel lies in the image.

    map:        float32 ``(Hm, Wm, 2)``, ``(x, y)`` image pixel of each marker pixel
                (pixel centres at integers, x right, y down); NaN where unknown.
    confidence: float32 ``(Hm, Wm)`` in ``[0, 1]``; 0 where the marker is not visible.
    homography: float64 ``(3, 3)`` best-fit marker->image homography, or None.
    score:      how well the image shows the marker along the map (``metrics.band_correlation``,
                near 0 where it is not there, 1 at best), where the matcher measured it; else None.
    """

    map: np.ndarray
    confidence: np.ndarray
    homography: np.ndarray | None
    score: float | None = None

    @staticmethod
    def failed(hm: int, wm: int) -> "Correspondence":
        """The answer when the marker is not found: all NaN, confidence 0."""
        return Correspondence(np.full((hm, wm, 2), np.nan, np.float32),
                              np.zeros((hm, wm), np.float32), None)

    @property
    def found(self) -> bool:
        """Whether any marker pixel was located."""
        return bool((self.confidence > 0).any())

    @property
    def visible(self) -> np.ndarray:
        """``(Hm, Wm)`` bool: the marker pixels the matcher says are visible."""
        return self.confidence >= VISIBLE


class Matcher(Protocol):
    """Anything that finds a marker in an image.

    name: the method's name (``nm_core.METHODS``). accepts_init: whether ``match`` takes a
    starting map, ``init`` ``(Hm, Wm, 2)`` (in a video: the last frame's map); a matcher
    that does not may be called without it only.
    """

    name: str
    accepts_init: bool

    def match(self, marker: np.ndarray, image: np.ndarray, init: np.ndarray | None = None) -> Correspondence:
        """marker ``(Hm, Wm, 3)`` and image ``(H, W, 3)``, uint8 RGB."""
        ...
