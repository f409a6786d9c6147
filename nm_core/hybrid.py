"""The classical matcher, with MarkerNet where it doubts (method name ``"hybrid"``).

The classical path (SIFT+H and the flow polish, ``polish.py``) is exact and fast where the
frame shows the marker's keypoints and detail; in dim, noisy light it loses the marker, or
slides off it while still fitting a plausible homography. MarkerNet is robust to light but
several times slower. So every frame is matched classically first, and where that answer is
doubtful (no marker, a ``band_correlation`` with the image below ``DOUBT``, or a marker that
was flat a frame ago bent to fit) MarkerNet is
asked too, from the same start (in a video, the last good frame's map), and the answer that
shows the marker better wins. Where the classical answer is sure, it alone is used: the
network costs nothing on the frames the classical path handles, and is never loaded where
it handles them all. A print flat a frame ago that the classical answer bends is taken flat
(its homography) in any light: a fast pan blurs a flat sign into a bent map as dim light does.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from .correspondence import Correspondence, Matcher
from .geometry import homography_map, inside, is_homography_map
from .metrics import band_correlation

DOUBT = 0.6      # band correlation under which the classical answer is checked by the network
BETTER = 0.05    # ... and replaced where the network's shows the marker better by this much
AT_LEAST = 0.3   # a network answer that shows the marker less than this is no answer
BENT_BY = 0.05   # a bend of a marker flat a frame ago that shows it better by more: the network is asked
NOT_FOUND = -1.0  # the score of no answer


def score(marker: np.ndarray, image: np.ndarray, c: Correspondence) -> float:
    """``c.score``, or the band correlation of ``marker`` with ``image`` along ``c``'s map
    where it shows the marker (``NOT_FOUND`` where the marker was not found)."""
    if c.homography is None:
        return NOT_FOUND
    if c.score is not None:
        return c.score
    shown = c.visible & inside(c.map, *image.shape[:2])
    return band_correlation(marker, image, c.map, shown) if shown.any() else NOT_FOUND


class HybridMatcher:
    """``classical``, with ``network`` (built on first need) asked where it doubts."""

    accepts_init = True

    def __init__(self, classical: Matcher, network: Callable[[], Matcher], name: str = "hybrid"):
        self.classical, self._build, self.name = classical, network, name
        self._network: Matcher | None = None
        self.asked = 0     # frames the network was asked about

    @property
    def network(self) -> Matcher:
        if self._network is None:
            self._network = self._build()
        return self._network

    @staticmethod
    def _flattened(marker: np.ndarray, image: np.ndarray, c: Correspondence) -> Correspondence:
        """``c`` as its homography's map, scored."""
        flat = replace(c, map=homography_map(c.homography, *marker.shape[:2]), score=None)
        return replace(flat, score=score(marker, image, flat))

    def match(self, marker: np.ndarray, image: np.ndarray, init: np.ndarray | None = None) -> Correspondence:
        """As every matcher; ``init`` ``(Hm, Wm, 2)``: the last good frame's map, where both
        matchers start from.

        Where the marker was flat in the last frame and the classical answer bends it, the
        bend is not credited: a flat print does not bend from one frame to the next, but in
        dim light the flow can bend a map to fit its detail while the marker slides away under
        it. The answer is then its homography, and where the bend showed the marker better
        by more than ``BENT_BY``, the network is asked (a surface that starts to bend is
        followed from there by the network's map)."""
        c = self.classical.match(marker, image, init=init)
        c = replace(c, score=score(marker, image, c))
        sure = c.score >= DOUBT
        if init is not None and c.homography is not None and is_homography_map(init) \
                and not is_homography_map(c.map, c.homography):
            flat = self._flattened(marker, image, c)
            sure = sure and c.score - flat.score <= BENT_BY
            c = flat
        if sure and c.score >= DOUBT:
            return c
        self.asked += 1
        n = self.network.match(marker, image, init=init)
        t = score(marker, image, n)
        return replace(n, score=t) if t >= max(AT_LEAST, c.score + BETTER) else c
