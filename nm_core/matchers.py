"""The registry of matchers behind ``nm_core.load_matcher``."""
from __future__ import annotations

from typing import Protocol

import numpy as np

from .correspondence import Correspondence


class Matcher(Protocol):
    """Anything that finds a marker in an image."""

    name: str

    def match(self, marker: np.ndarray, image: np.ndarray) -> Correspondence:
        """marker ``(Hm, Wm, 3)`` and image ``(H, W, 3)``, uint8 RGB."""
        ...


METHODS = ("sift-h", "orb-h")


def load_matcher(name: str = "sift-h", **kwargs) -> Matcher:
    """Build a matcher by name. Names: ``"sift-h"``, ``"orb-h"``."""
    from .classical import ORB_H, SIFT_H, KeypointHomographyMatcher

    if name == "sift-h":
        return KeypointHomographyMatcher(SIFT_H, name)
    if name == "orb-h":
        return KeypointHomographyMatcher(ORB_H, name)
    raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
