"""The one result type every matcher returns."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Correspondence:
    """Where every marker pixel lies in the image.

    map:        float32 ``(Hm, Wm, 2)``, ``(x, y)`` image pixel of each marker pixel
                (pixel centres at integers, x right, y down); NaN where unknown.
    confidence: float32 ``(Hm, Wm)`` in ``[0, 1]``; 0 where the marker is not visible.
    homography: float64 ``(3, 3)`` best-fit marker->image homography, or None.
    """

    map: np.ndarray
    confidence: np.ndarray
    homography: np.ndarray | None

    @staticmethod
    def failed(hm: int, wm: int) -> "Correspondence":
        """The answer when the marker is not found: all NaN, confidence 0."""
        return Correspondence(np.full((hm, wm, 2), np.nan, np.float32),
                              np.zeros((hm, wm), np.float32), None)

    @property
    def found(self) -> bool:
        """Whether any marker pixel was located."""
        return bool((self.confidence > 0).any())
