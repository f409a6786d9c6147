"""A flat marker filmed by a moving pinhole camera with known intrinsics and poses: the ground
truth that a camera solved from a track is measured against.

The camera follows a smooth random path around the marker: it tilts away from facing it,
circles it, moves closer and further and rolls a little, while aiming at a point that wanders
over the marker. Poses follow ``markeredit.camera``'s convention: ``x_cam = R @ X + t``, the
world the marker's plane z = 0 (X along its top edge, Y down its left edge), the marker
``width`` units wide, the camera on the z < 0 side looking at its face.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import intrinsics, marker_to_world, plane_homography


@dataclass(frozen=True)
class CameraPathConfig:
    """frames of ``size`` (w, h); focal: px, drawn from this range; tilt: the largest angle (deg)
    between the camera's view and the marker's normal; fill: how much of the frame width the
    marker spans, facing the camera; speed: how fast the path moves (1: a slow hand-held
    move)."""

    frames: int = 60
    size: tuple[int, int] = (640, 480)
    focal: tuple[float, float] = (500.0, 1500.0)
    tilt: float = 55.0
    fill: float = 0.5
    speed: float = 1.0
    roll: float = 8.0


@dataclass(frozen=True)
class CameraPath:
    """K ``(3, 3)`` and per frame R ``(F, 3, 3)``, t ``(F, 3)``; the marker ``width`` wide and
    ``aspect`` (h / w) tall."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: float
    aspect: float

    def homography(self, k: int, marker_size: tuple[int, int]) -> np.ndarray:
        """Frame k's marker-pixel -> frame-pixel homography for a marker picture of
        ``marker_size`` (w, h), pixel centres at integer coordinates."""
        return homography_at(self.K, self.R[k], self.t[k], marker_size, self.width)


def homography_at(K: np.ndarray, R: np.ndarray, t: np.ndarray, marker_size: tuple[int, int],
                  width: float) -> np.ndarray:
    """The homography a pose gives marker pixels: pixel centre (u, v) is at world
    ((u + 0.5) s, (v + 0.5) s, 0) with s = width / marker pixels across."""
    H = plane_homography(K, R, t) @ marker_to_world(marker_size, width)
    return H / H[2, 2]


def _wave(rng: np.random.Generator, n: int, speed: float, parts: int = 3) -> np.ndarray:
    """A smooth random signal in [-1, 1] over n frames: a few sinusoids of random phase."""
    x = np.arange(n, dtype=np.float64)
    out = np.zeros(n)
    for _ in range(parts):
        freq = rng.uniform(0.3, 1.2) * speed * 2 * math.pi / 60.0
        out += rng.uniform(0.5, 1.0) * np.sin(freq * x + rng.uniform(0, 2 * math.pi))
    return out / max(np.abs(out).max(), 1e-9)


def _look_at(C: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """World -> camera rotation of a camera at C looking at target, the marker's top up."""
    z = target - C
    z /= np.linalg.norm(z)
    up = np.array([0.0, -1.0, 0.0])          # the marker's top (Y runs down it)
    x = np.cross(-up, z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])                   # rows: the camera's axes in the world
    c, s = math.cos(roll), math.sin(roll)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R


def camera_path(seed: int, aspect: float, config: CameraPathConfig = CameraPathConfig(),
                width: float = 1.0) -> CameraPath:
    """A random camera path over ``config.frames`` frames around a marker ``width`` wide and
    ``aspect`` (h / w) tall."""
    rng = np.random.default_rng(seed)
    w, h = config.size
    n = config.frames
    f = math.exp(rng.uniform(math.log(config.focal[0]), math.log(config.focal[1])))
    K = intrinsics(f, w, h)
    centre = np.array([width / 2, width * aspect / 2, 0.0])
    distance = f * width / (config.fill * w)
    tilt = np.radians(config.tilt) * (0.55 + 0.45 * _wave(rng, n, config.speed))
    azimuth = rng.uniform(0, 2 * math.pi) + 1.5 * _wave(rng, n, config.speed)
    dist = distance * (1 + 0.2 * _wave(rng, n, config.speed))
    roll = np.radians(config.roll) * _wave(rng, n, config.speed)
    aim = 0.15 * width * np.stack([_wave(rng, n, config.speed), _wave(rng, n, config.speed)], -1)
    Rs, ts = [], []
    for k in range(n):
        d = np.array([math.sin(tilt[k]) * math.cos(azimuth[k]), math.sin(tilt[k]) * math.sin(azimuth[k]),
                      -math.cos(tilt[k])])
        C = centre + dist[k] * d
        R = _look_at(C, centre + np.array([aim[k, 0], aim[k, 1], 0.0]), roll[k])
        Rs.append(R)
        ts.append(-R @ C)
    return CameraPath(K, np.array(Rs), np.array(ts), width, aspect)
