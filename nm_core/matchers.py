"""The registry of matchers behind ``nm_core.load_matcher``: method names to builders."""
from __future__ import annotations

import os
from collections.abc import Callable

from .classical import ORB_H, SIFT_H, KeypointHomographyMatcher
from .correspondence import Matcher
from .polish import PolishedMatcher

FLOW = "+flow"   # a method name's suffix: that method's answer polished by optical flow


def default_method() -> str:
    """``"neural"`` where the package ships MarkerNet weights, else ``"sift-h"``."""
    from .neural import default_weights   # torch loads only when a network is asked for

    return "neural" if default_weights().is_file() else "sift-h"


def _neural(start: bool, name: str) -> Callable[..., Matcher]:
    def build(weights: str | None, device: str) -> Matcher:
        from .neural import NeuralMatcher   # torch loads only when a network is asked for

        return NeuralMatcher(weights, start=KeypointHomographyMatcher(SIFT_H, "sift-h") if start else None,
                             device=device, name=name)
    return build


def _hybrid(weights: str | None, device: str) -> Matcher:
    from .hybrid import HybridMatcher

    if weights is not None and not os.path.isfile(weights):   # said now, not mid-video
        raise ValueError(f"{weights}: no such weights file")
    return HybridMatcher(PolishedMatcher(KeypointHomographyMatcher(SIFT_H, "sift-h")),
                         lambda: _neural(True, "neural")(weights, device))


# name -> builder(weights, device); "<name>+flow" wraps any of them in the polish
BUILDERS: dict[str, Callable[[str | None, str], Matcher]] = {
    "sift-h": lambda weights, device: KeypointHomographyMatcher(SIFT_H, "sift-h"),
    "orb-h": lambda weights, device: KeypointHomographyMatcher(ORB_H, "orb-h"),
    "neural": _neural(True, "neural"),
    "neural-only": _neural(False, "neural-only"),
    "hybrid": _hybrid,
}
METHODS = ("sift-h", "orb-h", "neural", "neural-only", "sift-h+flow", "neural+flow", "hybrid")


def uses_network(name: str) -> bool:
    """Whether the method runs MarkerNet (and so needs torch, the weights and a device)."""
    return "neural" in name or name.removesuffix(FLOW) == "hybrid"


def load_matcher(name: str | None = None, *, weights: str | None = None, device: str = "cpu") -> Matcher:
    """Build a matcher by name (default: ``default_method()``).

    ``"sift-h"``, ``"orb-h"``: keypoints + MAGSAC homography (the paper's SIFT+H baseline).
    ``"neural"``: MarkerNet, warm-started from SIFT+H where that finds the marker.
    ``"neural-only"``: MarkerNet alone, no classical start.
    ``"<method>+flow"``: that method's answer polished by optical flow (``polish.py``).
    ``"hybrid"``: ``"sift-h+flow"``, with ``"neural"`` asked where it doubts (``hybrid.py``).
    weights: a MarkerNet checkpoint (default: the weights shipped in the package).
    """
    name = name or default_method()
    base = name.removesuffix(FLOW)
    if base not in BUILDERS or name == "hybrid" + FLOW:   # the hybrid's classical path is polished
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    matcher = BUILDERS[base](weights, device)
    return PolishedMatcher(matcher) if name.endswith(FLOW) else matcher
