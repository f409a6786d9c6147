"""The marker's outline in the frame: corners measured on the edges the frame shows.

A dense map is least certain at the marker's border (the flow there sees half marker, half
background) and in untextured patches, and a homography fitted to keypoints wobbles by a
fraction of a pixel from frame to frame; corners read from either inherit that. But where
the marker meets a background of another brightness, the frame shows its outline as a step.
Near each corner, each of its two edges is sampled along the normal the map predicts, the
step is located to a fraction of a pixel, a line is fitted to the located points, and the
corner is where the two lines meet. Where the outline is not clear (no contrast with the
background, the print has an edge of its own there, the corner is hidden or outside the
frame, the points do not lie on a line) the corner is left as the map says.
"""
from __future__ import annotations

import warnings

from dataclasses import dataclass

import cv2
import numpy as np

from nm_core.geometry import sample

STEP = 0.25      # frame px between the samples of a profile across the edge
OFF_MAP = 2.0    # frame px: the most a corner any output carries lies from the map's (what is drawn)


@dataclass(frozen=True)
class OutlineConfig:
    near: tuple[float, float] = (0.03, 0.3)   # the part of each edge used, shares of its length
    samples: int = 28          # points per edge
    search: float = 2.5        # frame px either side of the predicted edge searched for the step
    min_step: float = 12.0     # gray levels between marker and background: less is no outline
    print_edge: float = 8.0    # gray levels per marker px across the edge: the print's own edge
    min_points: int = 6        # located points per edge needed ...
    min_share: float = 0.6     # ... and this share of them on the fitted line
    max_rms: float = 0.2       # frame px: points scattered more than this do not make a line
    max_move: float = OFF_MAP  # frame px: a corner further than this from the map's is not trusted


class Outline:
    """Corner measurement for one marker (its gradients computed once)."""

    def __init__(self, marker: np.ndarray, config: OutlineConfig = OutlineConfig()):
        g = cv2.cvtColor(marker, cv2.COLOR_RGB2GRAY).astype(np.float32)
        # the print's own step across a horizontal (top, bottom) and a vertical edge
        self.grad_y = np.abs(cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)) / 8
        self.grad_x = np.abs(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)) / 8
        self.hw = marker.shape[:2]
        self.cfg = config

    def corners(self, frame: np.ndarray, m: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """The corners ``(4, 2)`` (top-left, top-right, bottom-right, bottom-left, frame px)
        of the marker whose dense map into ``frame`` ``(H, W, 3)`` is ``m`` ``(hm, wm, 2)``:
        each measured on the outline where it is clear, else the given ``corners``."""
        gray = cv2.GaussianBlur(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY).astype(np.float32), (0, 0), 0.7)
        out = np.array(corners, np.float64)
        for k in range(4):
            lines = [self._edge_line(gray, m, k, along) for along in ("x", "y")]
            if lines[0] is None or lines[1] is None:
                continue
            (c1, d1), (c2, d2) = lines
            A = np.stack([d1, -d2], 1)
            if abs(np.linalg.det(A)) < 0.2:          # nearly parallel in the frame: ill-posed
                continue
            a = np.linalg.solve(A, c2 - c1)[0]
            x = c1 + a * d1
            if np.linalg.norm(x - out[k]) <= self.cfg.max_move:
                out[k] = x
        return out

    def _edge_line(self, gray: np.ndarray, m: np.ndarray, corner: int, along: str):
        """The frame line ``(point, direction)`` of one edge near one corner, or None."""
        cfg = self.cfg
        pts = self._edge_points(gray, m, corner, along)
        if len(pts) < cfg.min_points:
            return None
        keep = np.ones(len(pts), bool)
        for _ in range(3):
            c = pts[keep].mean(0)
            d = np.linalg.svd(pts[keep] - c)[2][0]
            res = np.abs((pts - c) @ np.array([-d[1], d[0]]))
            new = res < max(0.4, 2.5 * float(np.median(res[keep])))
            if (new == keep).all():
                break
            keep = new
            if keep.sum() < cfg.min_points:
                return None
        rms = float(np.sqrt((res[keep] ** 2).mean()))
        if keep.sum() < max(cfg.min_points, cfg.min_share * len(pts)) or rms > cfg.max_rms:
            return None
        return c, d

    def _edge_points(self, gray: np.ndarray, m: np.ndarray, corner: int, along: str) -> np.ndarray:
        """Frame points ``(n, 2)`` where the step across one edge near one corner is."""
        cfg = self.cfg
        hm, wm = self.hw
        cx = (-0.5, wm - 0.5, wm - 0.5, -0.5)[corner]
        cy = (-0.5, -0.5, hm - 0.5, hm - 0.5)[corner]
        s = np.linspace(*cfg.near, cfg.samples) * (wm if along == "x" else hm)
        if along == "x":      # the top or bottom edge, walked from the corner
            x, y = cx + (1 if cx < 0 else -1) * s, np.full_like(s, cy)
            ox, oy, grad = 0.0, (1.0 if cy > 0 else -1.0), self.grad_y
        else:
            x, y = np.full_like(s, cx), cy + (1 if cy < 0 else -1) * s
            ox, oy, grad = (1.0 if cx > 0 else -1.0), 0.0, self.grad_x
        p = _outline_point(m, x, y)
        n = p - _outline_point(m, x - 2 * ox, y - 2 * oy)       # outward, in the frame
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        inside = np.stack([np.stack([np.clip(x - k * ox, 0, wm - 1), np.clip(y - k * oy, 0, hm - 1)], -1)
                           for k in (0.5, 1.5, 2.5, 3.5)], 1)
        plain = sample(grad, inside.astype(np.float32)).max(1) < cfg.print_edge
        t = np.arange(-cfg.search - 2.5, cfg.search + 2.5 + STEP / 2, STEP)
        prof = sample(gray, (p[:, None, :] + t[None, :, None] * n[:, None, :]).astype(np.float32),
                      border_value=np.nan)
        g = np.abs(np.gradient(prof, STEP, axis=1))
        g[:, np.abs(t) > cfg.search] = 0
        k = np.argmax(np.nan_to_num(g), axis=1)
        # The step to a fraction of a pixel by its area: the ideal step between the levels on
        # either side with the same integral over 3 px around the peak (blur does not bias
        # it, and it is far less noisy than the gradient's own peak).
        r = np.arange(len(t))[None, :] - k[:, None]
        w1, w2 = round(1.5 / STEP), round(2.5 / STEP)
        rows = np.arange(len(k))
        with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # a profile off the frame: all NaN
            lin = np.nanmean(np.where((r < -w1) & (r >= -w2), prof, np.nan), axis=1)
            lout = np.nanmean(np.where((r > w1) & (r <= w2), prof, np.nan), axis=1)
            v = np.where(np.abs(r) <= w1, (prof - lout[:, None]) / (lin - lout)[:, None], 0.0)
            area = np.nansum(v, axis=1) - 0.5 * (v[rows, np.maximum(k - w1, 0)]
                                                 + v[rows, np.minimum(k + w1, len(t) - 1)])
        off = t[k] - 1.5 + area * STEP
        ok = plain & np.isfinite(prof).all(1) & (np.abs(lin - lout) >= cfg.min_step) & (np.abs(off - t[k]) < 1.0)
        return (p + off[:, None] * n)[ok]


def _outline_point(m: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Frame positions ``(n, 2)`` float64 of marker points on or inside its outline (the
    outline is on pixel edges, e.g. ``y = -0.5``): points off the pixel grid's span are
    extrapolated from the map ``m`` ``(hm, wm, 2)``'s outer pixels by half a pixel."""
    hm, wm = m.shape[:2]
    xc, yc = np.clip(x, 0, wm - 1), np.clip(y, 0, hm - 1)
    x1 = np.clip(xc + np.sign(xc - x), 0, wm - 1)          # one pixel further in, across the edge
    y1 = np.clip(yc + np.sign(yc - y), 0, hm - 1)
    p0 = sample(m, np.stack([xc, yc], -1)[None].astype(np.float32))[0].astype(np.float64)
    p1 = sample(m, np.stack([x1, y1], -1)[None].astype(np.float32))[0].astype(np.float64)
    return p0 + (p0 - p1) * np.hypot(xc - x, yc - y)[:, None] / np.maximum(np.hypot(x1 - xc, y1 - yc), 1e-9)[:, None]
