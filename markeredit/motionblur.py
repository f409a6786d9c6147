"""The motion blur a frame shows on the marker, and the marker's motion between frames."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from nm_core.geometry import apply_homography
from nm_core.synth.photometric import motion_blur

from .occlusion import CLEARLY_BETTER, channel_max
from .tracker import TrackState

# shares of the frame interval the shutter may stay open; 1/8 as well, as a short shutter (a
# bright day) read between 0 and 1/4 falls to none
SHARES = np.array([0.0, 0.125, 0.25, 0.5, 0.75, 1.0])
MEMORY = 0.9         # per reading, the weight the earlier readings keep
MIN_LENGTH = 1.5     # frame pixels: a shorter blur is none
MIN_PIXELS = 50      # pixels (of the half-size copy) a tile needs to say anything about the blur
CLEARLY = 0.02       # a longer blur must fit better by this (log units, per reading) than none
TILE = 48            # half-size pixels: a turning, zooming marker moves as one shift within a tile
ALIKE = 0.2          # ... and where no part's motion is further than this share of the fastest from
                     # the mean, the whole marker is one tile
WARM = 6             # the first frames are all read; then ...
EVERY = 3            # ... every third (a shutter changes slowly, and reading costs)


@dataclass(frozen=True, eq=False)
class Motion:
    """How the marker moved since the last frame: its centre's displacement ``shift`` ``(dx,
    dy)`` (frame pixels; the insert is blurred along it), and the marker->frame homographies
    of the last frame and this one, ``before`` and ``now`` ``(3, 3)``, from which each point's
    own displacement follows (None: every point moved by ``shift``)."""

    shift: tuple[float, float]
    before: np.ndarray | None = None
    now: np.ndarray | None = None

    def field(self, p: np.ndarray) -> np.ndarray:
        """The displacement ``(..., 2)`` of the marker points ``p`` ``(..., 2)`` (NaN where
        ``p`` is); both ends through the homographies, so that a bent map's own offset from
        its homography is not taken for motion."""
        if self.before is None or self.now is None:
            return np.where(np.isfinite(p), np.float64(self.shift), np.nan)
        return apply_homography(self.now, p) - apply_homography(self.before, p)


def anisotropy(luma: np.ndarray, angle: float, mask: np.ndarray) -> float:
    """The log of the gradient energy of ``luma`` ``(h, w)`` along ``angle`` (radians) over the
    energy across it, on the ``mask`` pixels. Motion blur along ``angle`` lowers it; defocus,
    a slight misregistration and compression act alike in every direction and leave it be,
    and the light cancels (a ratio)."""
    gx = cv2.Sobel(luma, cv2.CV_32F, 1, 0, ksize=3)[mask]
    gy = cv2.Sobel(luma, cv2.CV_32F, 0, 1, ksize=3)[mask]
    c, s = np.cos(angle), np.sin(angle)
    along, across = c * gx + s * gy, c * gy - s * gx
    return float(np.log((along @ along + 1e-3) / (across @ across + 1e-3)))


class Shutter:
    """How long the camera's shutter stays open, as a share of the frame interval, learned
    over the frames of a video: the motion blur a frame shows on the marker is that share of
    the marker's motion since the last frame (``length``).

    A frame is read by direction, on a half-size copy (blurs too short to survive it are too
    short to see) and in tiles, each along its own motion (a turning or zooming marker blurs
    each part its own way): the marker as printed, blurred along the motion by each share in
    ``SHARES``, is compared with the frame by ``anisotropy``. Comparing pixel values instead
    rewards any blur wherever the frame is soft or a pixel off (a blur along any direction
    brings a smoothed guess closer), and a sharp hand-held clip got blurs of the whole motion.
    The readings are pooled (each weighing ``MEMORY`` less than the next): a camera's exposure
    changes slowly, and one frame's few pixels say little."""

    def __init__(self, memory: float = MEMORY):
        self.memory = memory
        self.cost = np.zeros(len(SHARES))   # pooled misfit of each share
        self.weight = 0.0                   # readings pooled (decayed)
        self.frames = 0                     # frames asked about

    @property
    def share(self) -> float:
        """The share that fits the frames read so far best (0 with no reading, or none
        clearly better than 0); refined between the steps of ``SHARES``."""
        if self.weight <= 0:
            return 0.0
        c = self.cost / self.weight
        i = int(np.argmin(c))
        if c[0] - c[i] < CLEARLY:
            return 0.0
        if not 0 < i < len(c) - 1:
            return float(SHARES[i])
        # the lowest point of the parabola through the best share and its neighbours: its
        # slope, linear, is ``left`` midway between x0 and x1 and ``right`` midway between x1 and x2
        (x0, x1, x2), (c0, c1, c2) = SHARES[i - 1:i + 2], c[i - 1:i + 2]
        left, right = (c1 - c0) / (x1 - x0), (c2 - c1) / (x2 - x1)
        if right <= left:
            return float(x1)
        return float(np.clip((x0 + x1) / 2 - left * (x2 - x0) / 2 / (right - left), x0, x2))

    @property
    def due(self) -> bool:
        """Whether the next ``length`` reads its frame (else it only applies what was read)."""
        return self.frames < WARM or self.frames % EVERY == 0

    def length(self, frame: np.ndarray, expected: np.ndarray, surface: np.ndarray, usable: np.ndarray,
               motion: Motion, p: np.ndarray | None = None) -> float:
        """The motion blur (frame pixels, along ``motion.shift``) of this frame: ``frame``
        ``(h, w, 3)`` is read against the sharp ``expected`` marker there on the ``usable``
        pixels (not plainly covered) of ``surface`` ``(h, w)`` bool (where the marker's surface
        shows fully), and pooled with the frames before. p: the marker coordinates ``(h, w,
        2)`` of the region's pixels (each part's own motion follows from them, see
        ``Motion.field``; None: every part moved by ``motion.shift``)."""
        if self.due:
            self._observe(frame, expected, surface, usable, motion, p)
        self.frames += 1
        L = self.share * float(np.hypot(*motion.shift))
        return L if L >= MIN_LENGTH else 0.0

    def _observe(self, frame: np.ndarray, expected: np.ndarray, surface: np.ndarray, usable: np.ndarray,
                 motion: Motion, p: np.ndarray | None) -> None:
        h, w = surface.shape
        if min(h, w) < 8:
            return
        hh, ww = h // 2, w // 2
        half = lambda x: cv2.resize(x, (ww, hh), interpolation=cv2.INTER_AREA)
        if p is None:
            moved = np.broadcast_to(np.float64(motion.shift) / 2, (hh, ww, 2))
        else:   # each half-size pixel's motion, read at one of its 4 frame pixels
            moved = motion.field(p[:2 * hh:2, :2 * ww:2]) / 2
        surf = (half(surface.astype(np.float32)) > 0.99) & np.isfinite(moved).all(-1)
        fastest = float(np.hypot(moved[..., 0], moved[..., 1])[surf].max(initial=0.0))
        if fastest * SHARES[-1] < MIN_LENGTH / 2:
            return
        # away from the outline by half the longest blur (the expected marker is blurred with
        # the black beyond it there) and from plainly covered pixels by the filter's reach
        k = np.ones((3, 3), np.uint8)
        reach = int(np.ceil(min(fastest, TILE) * SHARES[-1] / 2)) + 1
        edge = dict(borderType=cv2.BORDER_CONSTANT, borderValue=0)   # the region's edge is an outline too
        mask = (cv2.erode(surf.astype(np.uint8), k, iterations=reach, **edge)
                & cv2.erode((half(usable.astype(np.float32)) > 0.99).astype(np.uint8), k, **edge)).astype(bool)
        if not mask.any():    # all of it near the outline or covered: nothing to read
            return
        luma = lambda x: half((x[..., 0] + x[..., 1] + x[..., 2]).astype(np.float32))   # 3 x luma: a ratio
        seen_luma, sharp_luma = luma(frame), luma(expected)
        # where the marker moves nearly as one (a pan), one tile is as good as many
        d = moved[mask]
        tile = TILE if float(np.abs(d - d.mean(0)).max(initial=0.0)) > ALIKE * fastest else max(hh, ww)
        cost, used = np.zeros(len(SHARES)), 0
        for ty in range(0, hh, tile):
            for tx in range(0, ww, tile):
                m = mask[ty:ty + tile, tx:tx + tile]
                n = int(m.sum())
                if n < MIN_PIXELS:
                    continue
                dx, dy = moved[ty:ty + tile, tx:tx + tile][m].mean(0)
                speed, angle = float(np.hypot(dx, dy)), float(np.arctan2(dy, dx))
                if speed * SHARES[-1] < MIN_LENGTH / 2:
                    continue
                pad = int(np.ceil(speed / 2)) + 2
                y0, x0 = max(ty - pad, 0), max(tx - pad, 0)
                crop = (slice(y0, ty + tile + pad), slice(x0, tx + tile + pad))
                inner = np.zeros(mask[crop].shape, bool)
                inner[ty - y0:ty - y0 + m.shape[0], tx - x0:tx - x0 + m.shape[1]] = m
                sharp = sharp_luma[crop]
                fits = [anisotropy(sharp if f * speed < MIN_LENGTH / 2 else motion_blur(sharp, f * speed, angle),
                                   angle, inner) for f in SHARES]
                cost += n * np.abs(np.array(fits) - anisotropy(seen_luma[crop], angle, inner))
                used += n
        if used:
            self.cost = self.memory * self.cost + cost / used
            self.weight = self.memory * self.weight + 1.0


def fitted_length(frame: np.ndarray, expected: np.ndarray, usable: np.ndarray,
                  shift: tuple[float, float]) -> float:
    """The blur (frame pixels) along ``shift`` (the marker's displacement since the last
    frame) whose blur of the sharp ``expected`` marker ``(h, w, 3)`` brings it closest to
    ``frame``'s values on the ``usable`` pixels: each share in ``SHARES`` of the
    displacement, 0 unless a longer blur fits clearly better. What the occlusion matte must
    forgive: it also takes a soft frame or a pixel's misregistration for blur, which is right
    for judging cover (when unsure, the edit shows) and wrong for the insert (see ``Shutter``)."""
    speed = float(np.hypot(*shift))
    angle = float(np.arctan2(shift[1], shift[0]))
    inner = cv2.erode(usable.astype(np.uint8), np.ones((3, 3), np.uint8),
                      iterations=int(np.ceil(speed / 2)) + 1).astype(bool)
    if speed < MIN_LENGTH or inner.sum() < 50:
        return 0.0
    best, best_err = 0.0, float(channel_max(np.abs(frame - expected))[inner].mean())
    for f in SHARES[1:]:
        L = f * speed
        if L < MIN_LENGTH:
            continue
        err = float(channel_max(np.abs(frame - motion_blur(expected, L, angle)))[inner].mean())
        if err < CLEARLY_BETTER * best_err:
            best, best_err = L, err
    return best


def marker_motion(prev: TrackState | None, state: TrackState, marker_hw: tuple[int, int]) -> Motion | None:
    """How the marker moved from ``prev`` to ``state`` (consecutive frames), or None when
    either is not visible."""
    if prev is None or not prev.visible or not state.visible:
        return None
    c = np.array([[marker_hw[1] / 2 - 0.5, marker_hw[0] / 2 - 0.5]])
    d = apply_homography(state.homography, c)[0] - apply_homography(prev.homography, c)[0]
    return Motion((float(d[0]), float(d[1])), prev.homography, state.homography) if np.isfinite(d).all() else None
