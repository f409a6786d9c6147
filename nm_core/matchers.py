"""The registry of matchers behind ``nm_core.load_matcher``."""
from __future__ import annotations

import inspect
from typing import Protocol

import numpy as np

from .correspondence import Correspondence


class Matcher(Protocol):
    """Anything that finds a marker in an image."""

    name: str

    def match(self, marker: np.ndarray, image: np.ndarray) -> Correspondence:
        """marker ``(Hm, Wm, 3)`` and image ``(H, W, 3)``, uint8 RGB."""
        ...


METHODS = ("sift-h", "orb-h", "neural", "neural-only", "sift-h+flow", "neural+flow")


def accepts_init(matcher) -> bool:
    """Whether ``matcher.match`` takes a starting map (``init=``): its ``accepts_init``
    attribute where it has one (a wrapper, which knows its base), else its signature."""
    if hasattr(matcher, "accepts_init"):
        return bool(matcher.accepts_init)
    try:
        return "init" in inspect.signature(matcher.match).parameters
    except (TypeError, ValueError):
        return False


def default_method() -> str:
    """``"neural"`` where the package ships MarkerNet weights, else ``"sift-h"``."""
    from .neural import default_weights

    return "neural" if default_weights().is_file() else "sift-h"


def load_matcher(name: str | None = None, *, weights: str | None = None, device: str = "cpu") -> Matcher:
    """Build a matcher by name (default: ``default_method()``).

    ``"sift-h"``, ``"orb-h"``: keypoints + MAGSAC homography (the paper's SIFT+H baseline).
    ``"neural"``: MarkerNet, warm-started from SIFT+H where that finds the marker.
    ``"neural-only"``: MarkerNet alone, no classical start.
    ``"<method>+flow"``: that method's answer polished by optical flow (``polish.py``).
    weights: a MarkerNet checkpoint (default: the weights shipped in the package).
    """
    from .classical import ORB_H, SIFT_H, KeypointHomographyMatcher

    name = name or default_method()
    if name.endswith("+flow") and name[:-5] in METHODS:
        from .polish import PolishedMatcher

        return PolishedMatcher(load_matcher(name[:-5], weights=weights, device=device))
    if name == "sift-h":
        return KeypointHomographyMatcher(SIFT_H, name)
    if name == "orb-h":
        return KeypointHomographyMatcher(ORB_H, name)
    if name in ("neural", "neural-only"):
        from .neural import NeuralMatcher

        return NeuralMatcher(weights, start="sift-h" if name == "neural" else None,
                             device=device, name=name)
    raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
