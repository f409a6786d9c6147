"""The occlusion matte: what stands in front of the marker stays in front of the insert.

Where the frame disagrees with the marker as it should look there (the printed marker,
warped and relit by the frame's own light), something covers it. The disagreement is
measured outside the envelope of the marker's values within a couple of pixels (so that a
slightly misregistered marker is not mistaken for an occluder) against a tolerance that
grows with the marker's local contrast, turned into a soft matte, cleaned of specks and of
blobs that a small shift of the marker explains (local misregistration), holes
filled (an occluder that happens to look like the marker under it), and kept stable over time
by hysteresis: a marker pixel that was covered in the last frame needs less evidence to
stay covered, so the matte's border does not flicker, and nothing trails a moving
occluder (there is no averaging over frames).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class OcclusionConfig:
    noise: float = 14.0     # frame-vs-marker difference (8-bit levels) that is still the marker
    edge: float = 0.35      # extra tolerance per level of the marker's local contrast
    low: float = 1.0        # matte ramps from low to high times the tolerance ...
    high: float = 2.0
    keep: float = 0.6       # ... scaled by this where the last frame was covered (hysteresis)
    cell: int = 4           # marker pixels per cell of the matte remembered between frames
    slack: int = 0          # frame pixels of misregistration tolerated (more misses occluders)
    min_area: int = 40      # covered blobs smaller than this (frame pixels) are noise
    shift: int = 4          # a blob that the marker shifted by up to this many pixels explains ...
    explained: float = 0.7  # ... over this share of it is misregistration, not an occluder


def channel_max(a: np.ndarray) -> np.ndarray:
    """The largest of the 3 channels of ``a`` ``(..., 3)`` -> ``(...)`` (several times faster
    than ``a.max(-1)``, which reduces along the contiguous axis)."""
    return np.maximum(np.maximum(a[..., 0], a[..., 1]), a[..., 2])


def is_grey(picture: np.ndarray) -> bool:
    """Whether a picture ``(h, w[, 3])`` holds no colour (a grey scan)."""
    return picture.ndim == 2 or bool((picture[..., 0] == picture[..., 1]).all()
                                     and (picture[..., 1] == picture[..., 2]).all())


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill the holes of a uint8 0/1 mask ``(h, w)``: regions it encloses that do not reach
    the border. Where an occluder happens to look like the marker under it (a hand over a
    face), the disagreement has holes; occluders do not."""
    n, lab = cv2.connectedComponents((mask == 0).astype(np.uint8), connectivity=4)
    edge = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    hole = np.ones(n, bool)
    hole[edge] = False
    out = mask.copy()
    out[hole[lab] & (mask == 0)] = 1
    return out


class OcclusionMatte:
    """The matte of one marker through a video; call once per frame, in order."""

    def __init__(self, marker_hw: tuple[int, int], config: OcclusionConfig = OcclusionConfig(),
                 grey: bool = False):
        """grey: the marker is a grey picture (see ``is_grey``); it says nothing of colour, so
        cover is judged by luma alone."""
        self.cfg, self.grey = config, grey
        c = config.cell
        self.grid = (-(-marker_hw[0] // c), -(-marker_hw[1] // c))
        self.prev = np.zeros(self.grid, np.float32)   # last matte, in marker cells
        self.last: tuple[tuple[int, int, int, int], np.ndarray] | None = None  # (roi, matte) for --debug

    def reset(self) -> None:
        self.prev[:] = 0
        self.last = None

    def _drop_misfits(self, core: np.ndarray, frame: np.ndarray, expected: np.ndarray,
                      tol: np.ndarray) -> np.ndarray:
        """Remove the blobs of ``core`` ``(h, w)`` uint8 that one shift of the expected marker
        (up to ``shift`` pixels, the same for the whole blob) explains: a locally misregistered
        marker moves as a piece, an occluder is not the marker under any shift."""
        r = self.cfg.shift
        if r <= 0 or not core.any():
            return core
        n, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        h, w = core.shape
        pad = cv2.copyMakeBorder(expected, r, r, r, r, cv2.BORDER_REPLICATE)
        for k in range(1, n):
            x, y, bw, bh = stats[k, :4]
            blob = lab[y:y + bh, x:x + bw] == k
            f = frame[y:y + bh, x:x + bw][blob]
            t = tol[y:y + bh, x:x + bw][blob]
            best = 0.0
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    e = pad[y + r + dy:y + r + dy + bh, x + r + dx:x + r + dx + bw][blob]
                    share = float((channel_max(np.abs(f - e)) < self.cfg.low * t).mean())
                    best = max(best, share)
            if best >= self.cfg.explained:
                core[lab == k] = 0
        return core

    def __call__(self, roi: tuple[int, int, int, int], frame: np.ndarray, expected: np.ndarray,
                 p: np.ndarray) -> np.ndarray:
        """frame, expected: ``(h, w, 3)`` float32 ROI of the frame and the relit marker there;
        p: ``(h, w, 2)`` marker coordinates of the ROI's pixels (NaN off the marker).
        Returns the matte ``(h, w)`` float32: 1 where the marker is covered."""
        cfg = self.cfg
        if self.grey:
            frame = np.repeat(frame.mean(-1, keepdims=True), 3, -1)
            expected = np.repeat(expected.mean(-1, keepdims=True), 3, -1)
        on = np.isfinite(p).all(-1)
        # The frame must leave the envelope of the marker's values within a few pixels to
        # count as covered: a misregistered marker stays inside it, an occluder does not.
        k = np.ones((2 * cfg.slack + 1, 2 * cfg.slack + 1), np.uint8)
        lo, hi = cv2.erode(expected, k), cv2.dilate(expected, k)
        off = channel_max(np.maximum(np.maximum(lo - frame, frame - hi), 0))
        luma = expected.mean(-1)
        contrast = cv2.dilate(luma, np.ones((3, 3))) - cv2.erode(luma, np.ones((3, 3)))
        tol = cfg.noise + cfg.edge * contrast
        score = off / tol
        cells = np.floor(np.nan_to_num(p, nan=0.0) / cfg.cell).astype(np.int64)
        cy = np.clip(cells[..., 1], 0, self.grid[0] - 1)
        cx = np.clip(cells[..., 0], 0, self.grid[1] - 1)
        was = np.where(on, self.prev[cy, cx], 0.0) > 0.5
        lo = np.where(was, cfg.low * cfg.keep, cfg.low)
        hi = np.where(was, cfg.high * cfg.keep, cfg.high)
        m = np.clip((score - lo) / (hi - lo), 0, 1) * on
        # Specks: open the hard core, drop small blobs, then soften by a pixel.
        # (opened by 5x5: thin misfits along the marker's fine lines go, occluders stay)
        core = cv2.morphologyEx((m > 0.5).astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
        small = np.zeros(n, bool)
        small[1:] = stats[1:, cv2.CC_STAT_AREA] < cfg.min_area
        core[small[lab]] = 0
        core = self._drop_misfits(core, frame, expected, tol)
        core = cv2.morphologyEx(core, cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
        core = fill_holes(core)
        keep = cv2.dilate(core, np.ones((5, 5), np.uint8)).astype(bool)
        m = np.maximum(np.where(keep, m, 0), core)
        m = (cv2.GaussianBlur(m.astype(np.float32), (0, 0), 0.8) * on).astype(np.float32)
        # Remember it per marker cell (mean over the frame pixels that fall in each cell).
        idx = (cy * self.grid[1] + cx)[on]
        size = self.grid[0] * self.grid[1]
        cnt = np.bincount(idx, minlength=size)
        tot = np.bincount(idx, weights=m[on], minlength=size)
        seen = cnt > 0
        prev = self.prev.reshape(-1)
        prev[seen] = tot[seen] / cnt[seen]
        prev[~seen] = 0
        self.last = (roi, m)
        return m
