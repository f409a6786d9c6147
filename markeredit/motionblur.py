"""The motion blur a frame shows on the marker, and the marker's motion between frames."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from nm_core.geometry import apply_homography
from nm_core.synth.photometric import motion_blur

from .tracker import TrackState

SHARES = np.linspace(0.0, 1.0, 5)   # shares of the frame interval the shutter may stay open
MEMORY = 0.9         # per frame, the weight the earlier frames' evidence keeps
MIN_LENGTH = 1.5     # frame pixels: a shorter blur is none
MIN_PIXELS = 200     # marker pixels a frame needs to say anything about the blur
CLEARLY = 0.02       # a longer blur must fit better by this (log units, per frame) than none
TILE = 96            # frame pixels: a turning, zooming marker moves as one shift within a tile


@dataclass(frozen=True)
class Motion:
    """How the marker moved since the last frame: its centre's displacement ``shift`` ``(dx,
    dy)`` (frame pixels; the insert is blurred along it), and the last frame's marker->frame
    homography ``before`` ``(3, 3)``, from which each point's own displacement follows (None:
    every point moved by ``shift``)."""

    shift: tuple[float, float]
    before: np.ndarray | None = None

    def field(self, p: np.ndarray, origin: tuple[int, int]) -> np.ndarray:
        """The displacement ``(h, w, 2)`` of the pixels of a frame region at ``origin`` ``(x0,
        y0)`` whose marker coordinates are ``p`` ``(h, w, 2)`` (NaN off the marker)."""
        if self.before is None:
            return np.broadcast_to(np.float64(self.shift), p.shape)
        h, w = p.shape[:2]
        ys, xs = np.mgrid[origin[1]:origin[1] + h, origin[0]:origin[0] + w]
        return np.stack([xs, ys], -1) - apply_homography(self.before, p)


def anisotropy(luma: np.ndarray, angle: float, mask: np.ndarray) -> float:
    """The log of the gradient energy of ``luma`` ``(h, w)`` along ``angle`` (radians) over the
    energy across it, on the ``mask`` pixels. Motion blur along ``angle`` lowers it; defocus,
    a slight misregistration and compression act alike in every direction and leave it be,
    and the light cancels (a ratio)."""
    g = cv2.GaussianBlur(luma, (0, 0), 1.0)     # sensor noise lifts every direction alike
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)[mask]
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)[mask]
    c, s = np.cos(angle), np.sin(angle)
    along, across = c * gx + s * gy, c * gy - s * gx
    return float(np.log((along @ along + 1e-3) / (across @ across + 1e-3)))


class Shutter:
    """How long the camera's shutter stays open, as a share of the frame interval, learned
    over the frames of a video: the motion blur a frame shows on the marker is that share of
    the marker's motion since the last frame (``length``).

    Each frame is read by direction: the marker as printed, blurred along its motion by each
    share in ``SHARES``, is compared with the frame by ``anisotropy``. Comparing pixel values
    instead rewards any blur wherever the frame is soft or a pixel off (a blur along any
    direction brings a smoothed guess closer), and a sharp hand-held clip got blurs of the
    whole motion. The evidence of the frames is pooled (each weighing ``MEMORY`` less a frame
    later): a camera's exposure changes slowly, and one frame's few pixels say little."""

    def __init__(self, memory: float = MEMORY):
        self.memory = memory
        self.cost = np.zeros(len(SHARES))   # pooled misfit of each share
        self.weight = 0.0                   # frames pooled (decayed)

    @property
    def share(self) -> float:
        """The share that fits the frames seen so far best (0 with no evidence, or none
        clearly better than 0); refined between the steps of ``SHARES``."""
        if self.weight <= 0:
            return 0.0
        c = self.cost / self.weight
        i = int(np.argmin(c))
        if c[0] - c[i] < CLEARLY:
            return 0.0
        s = float(SHARES[i])
        if 0 < i < len(c) - 1:
            curv = c[i - 1] - 2 * c[i] + c[i + 1]
            if curv > 0:
                s += 0.5 * (c[i - 1] - c[i + 1]) / curv * float(SHARES[1] - SHARES[0])
        return s

    def length(self, frame: np.ndarray, expected: np.ndarray, surface: np.ndarray, usable: np.ndarray,
               motion: Motion, moved: np.ndarray | None = None) -> float:
        """The motion blur (frame pixels, along ``motion.shift``) of this frame: ``frame``
        ``(h, w, 3)`` is read against the sharp ``expected`` marker there on the ``usable``
        pixels (not plainly covered) of the marker's ``surface`` ``(h, w)`` bool, and pooled
        with the frames before. moved: each pixel's own displacement ``(h, w, 2)`` (see
        ``Motion.field``; None: all moved by ``motion.shift``): the marker is read tile by tile,
        each along its own motion, as a turning or zooming marker blurs each part its own way."""
        speed = float(np.hypot(*motion.shift))
        if moved is None:
            moved = np.broadcast_to(np.float64(motion.shift), (*surface.shape, 2))
        self._observe(frame, expected, surface, usable, moved)
        L = self.share * speed
        return L if L >= MIN_LENGTH else 0.0

    def _observe(self, frame: np.ndarray, expected: np.ndarray, surface: np.ndarray, usable: np.ndarray,
                 moved: np.ndarray) -> None:
        speeds = np.hypot(moved[..., 0], moved[..., 1])
        fastest = float(np.nanmax(np.where(surface, speeds, np.nan), initial=0.0)) if surface.any() else 0.0
        if not np.isfinite(fastest) or fastest * SHARES[-1] < MIN_LENGTH:
            return
        # away from the outline by half the longest blur (the expected marker is blurred with
        # the black beyond it there) and from plainly covered pixels by the filters' reach
        k = np.ones((3, 3), np.uint8)
        reach = int(np.ceil(min(fastest, 4 * TILE) * SHARES[-1] / 2)) + 2
        mask = (cv2.erode(surface.astype(np.uint8), k, iterations=reach)
                & cv2.erode(usable.astype(np.uint8), k, iterations=2)).astype(bool)
        if mask.sum() < MIN_PIXELS:
            return
        seen_luma, sharp_luma = frame.mean(-1, dtype=np.float32), expected.mean(-1, dtype=np.float32)
        h, w = mask.shape
        cost, used = np.zeros(len(SHARES)), 0
        for ty in range(0, h, TILE):
            for tx in range(0, w, TILE):
                m = mask[ty:ty + TILE, tx:tx + TILE]
                n = int(m.sum())
                if n < MIN_PIXELS:
                    continue
                dx, dy = moved[ty:ty + TILE, tx:tx + TILE][m].mean(0)
                speed, angle = float(np.hypot(dx, dy)), float(np.arctan2(dy, dx))
                if not np.isfinite(speed) or speed * SHARES[-1] < MIN_LENGTH:
                    continue
                pad = int(np.ceil(speed / 2)) + 4
                y0, x0 = max(ty - pad, 0), max(tx - pad, 0)
                crop = (slice(y0, ty + TILE + pad), slice(x0, tx + TILE + pad))
                inner = np.zeros(mask[crop].shape, bool)
                inner[ty - y0:ty - y0 + m.shape[0], tx - x0:tx - x0 + m.shape[1]] = m
                seen, sharp = anisotropy(seen_luma[crop], angle, inner), sharp_luma[crop]
                fits = [anisotropy(sharp if f * speed < MIN_LENGTH else motion_blur(sharp, f * speed, angle),
                                   angle, inner) for f in SHARES]
                cost += n * np.abs(np.array(fits) - seen)
                used += n
        if used:
            self.cost = self.memory * self.cost + cost / used
            self.weight = self.memory * self.weight + 1.0


def marker_motion(prev: TrackState | None, state: TrackState, marker_hw: tuple[int, int]) -> Motion | None:
    """How the marker moved from ``prev`` to ``state`` (consecutive frames), or None when
    either is not visible."""
    if prev is None or not prev.visible or not state.visible:
        return None
    c = np.array([[marker_hw[1] / 2 - 0.5, marker_hw[0] / 2 - 0.5]])
    d = apply_homography(state.homography, c)[0] - apply_homography(prev.homography, c)[0]
    return Motion((float(d[0]), float(d[1])), prev.homography) if np.isfinite(d).all() else None
