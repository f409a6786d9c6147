"""The camera solved from a marker's track: one focal length for the clip, told from how the
marker's outline foreshortens over the frames (planar self-calibration), and in every frame the
camera's pose relative to the marker's plane, fitted to the dense map's confident points.

Convention (docs/formats.md, "Camera"): ``x_cam = R @ X + t``; the camera looks along +z with
x right and y down (OpenCV). The world is the marker's plane z = 0, X along its top edge, Y down
its left edge, the origin at its top-left outer corner, in units that make the marker
``marker_width`` wide: marker pixel centre (u, v) is at ((u + 0.5) s, (v + 0.5) s, 0) with
s = marker_width / marker pixels across. Frame pixels have integer centres (``nm_core.geometry``),
so the principal point of a W x H frame is ((W - 1) / 2, (H - 1) / 2).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from nm_core.geometry import apply_homography, intrinsics, marker_to_world

DEFAULT_FOV_DEG = 60.0       # across the frame, where the clip cannot tell the focal length
FOCAL_RANGE = (0.25, 12.0)   # the focal lengths searched, in frame widths (about 90 to 5 degrees across)
FOCAL_GRID = 33              # focal lengths tried over FOCAL_RANGE before the golden-section search
FOCAL_PROBE = 1.3            # a focal length this far off ...
FOCAL_EVIDENCE_PX = 0.1      # ... must add this much error (px) to the fit for the clip to tell it,
FOCAL_EVIDENCE_SHARE = 0.5   # and at least this share of the fit's own error (a loose fit tells less)
MIN_CALIBRATION_FRAMES = 3   # fewer views of the marker do not tell a focal length
LOOSE_FIT_PX = 1.0           # a camera that fits the marker's points worse than this says so
CALIBRATION_FRAMES = 60      # the frames with the most perspective that calibrate the focal length
OUTLIER_SHARE = 0.1          # the worst-fitting calibration frames left out (bad tracks)
SMOOTH_RADIUS = 2            # frames each side of the zero-lag pose filter (a local quadratic)
SMOOTH_SLACK_PX = 0.1        # the filter may not move a frame's fit further than this from its points
LM = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 1e-10)


@dataclass(frozen=True)
class CameraConfig:
    """How the camera is solved. focal: the focal length in pixels when known, else None (told
    from the clip); marker_width: the marker's width in world units; default_fov: the field of
    view across the frame (degrees) used where the clip cannot tell the focal length; smooth:
    filter the poses over time (a local quadratic, so it does not lag)."""

    focal: float | None = None
    marker_width: float = 1.0
    default_fov: float = DEFAULT_FOV_DEG
    smooth: bool = True

    def __post_init__(self):
        if self.focal is not None and not (math.isfinite(self.focal) and self.focal > 0):
            raise ValueError(f"the focal length must be a positive number of pixels, not {self.focal}")
        if not (math.isfinite(self.marker_width) and self.marker_width > 0):
            raise ValueError(f"the marker width must be positive, not {self.marker_width}")
        if not 1.0 <= self.default_fov <= 170.0:
            raise ValueError(f"the field of view must be 1 to 170 degrees, not {self.default_fov}")


@dataclass(frozen=True)
class Sighting:
    """What one frame shows of the marker. homography: marker pixels -> frame pixels ``(3, 3)``,
    None where the marker was not found; marker_pts, frame_pts ``(N, 2)``: corresponding points
    of the dense map (marker pixels, frame pixels), None to use the homography's own."""

    index: int
    homography: np.ndarray | None
    marker_pts: np.ndarray | None = None
    frame_pts: np.ndarray | None = None


@dataclass(frozen=True)
class CameraFrame:
    """The camera in one frame: ``R`` ``(3, 3)`` and ``t`` ``(3,)`` with ``x_cam = R @ X + t``,
    and the RMSE (px) of the marker's points reprojected through it; None where not visible."""

    index: int
    visible: bool
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    rmse: float | None = None


@dataclass(frozen=True)
class CameraTrack:
    """A clip's camera relative to one marker. K ``(3, 3)``: the intrinsics, one for the clip;
    focal_source: "given", "estimated" (from the clip) or "default" (``default_fov``: the clip
    has too little perspective to tell); marker_size: (w, h) in marker pixels."""

    width: int
    height: int
    fps: float
    K: np.ndarray
    focal_source: str
    marker_size: tuple[int, int]
    marker_width: float
    frames: tuple[CameraFrame, ...]

    @property
    def focal(self) -> float:
        return float(self.K[0, 0])

    def warnings(self, name: str, default_fov: float) -> list[str]:
        """What a user must know of this camera, one line each: no frame to solve it in, a
        focal length the clip could not tell, a loose fit."""
        seen = [f.rmse for f in self.frames if f.visible]
        if not seen:
            return [f"{name}: the marker was not found in any frame: no camera"]
        out = []
        if self.focal_source == "default":
            out.append(f"{name}: too little perspective in the clip to tell the focal length; the camera has a "
                       f"{default_fov:g} degree field of view across the frame (--focal sets it)")
        fit = float(np.median(seen))
        if fit > LOOSE_FIT_PX:
            out.append(f"{name}: the camera fits the marker only to {fit:.1f} px (median frame): the marker may "
                       f"not be flat, or its corners placed loosely")
        return out

    def project(self, frame: CameraFrame, X: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` in ``frame``'s pixels ``(N, 2)``."""
        return project(self.K, frame.R, frame.t, X)

    def corners(self) -> np.ndarray:
        """The marker's outer corners in world units ``(4, 3)``: top-left, top-right,
        bottom-right, bottom-left."""
        w = self.marker_width
        h = w * self.marker_size[1] / self.marker_size[0]
        return np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], np.float64)


def focal_from_fov(fov_deg: float, width: int) -> float:
    """The focal length (px) that gives a field of view of ``fov_deg`` across ``width`` pixels."""
    return width / 2 / math.tan(math.radians(fov_deg) / 2)


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` through the camera ``K [R | t]``: pixels ``(N, 2)``."""
    c = np.asarray(X, np.float64) @ R.T + t
    p = c @ K.T
    return p[:, :2] / p[:, 2:3]


def pose_from_homography(H: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pose ``(R, t)`` whose plane z = 0 maps to the frame as ``H`` (world (X, Y, 1) -> frame
    pixels) does: ``K^-1 H`` is ``[r1 r2 t]`` up to scale, the marker in front of the camera."""
    B = np.linalg.solve(K, H)
    if B[2, 2] < 0:
        B = -B
    scale = 2.0 / (np.linalg.norm(B[:, 0]) + np.linalg.norm(B[:, 1]))
    r1, r2 = B[:, 0] * scale, B[:, 1] * scale
    U, _, Vt = np.linalg.svd(np.stack([r1, r2, np.cross(r1, r2)], axis=1))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    return R, B[:, 2] * scale


def refine_pose(K: np.ndarray, R: np.ndarray, t: np.ndarray, X: np.ndarray,
                x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R, t)`` refined to minimise the reprojection error of world points ``X (N, 3)`` seen
    at pixels ``x (N, 2)`` (Levenberg-Marquardt), and that error's RMSE (px)."""
    rvec, _ = cv2.Rodrigues(R)
    rvec, tvec = cv2.solvePnPRefineLM(X.astype(np.float64), x.astype(np.float64), K, None, rvec,
                                      t.reshape(3, 1).astype(np.float64).copy(), LM)
    R, t = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return R, t, rmse(project(K, R, t, X), x)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


@dataclass(frozen=True)
class _View:
    """A sighting in world units: H world -> frame, and the points it is fitted to."""

    index: int
    H: np.ndarray
    X: np.ndarray      # (N, 3)
    x: np.ndarray      # (N, 2)


HOMOGRAPHY_POINTS = 8   # per side, where a sighting has no dense points


def _views(sightings: Sequence[Sighting], marker_size: tuple[int, int], marker_width: float) -> list[_View]:
    A = marker_to_world(marker_size, marker_width)
    views = []
    for s in sightings:
        if s.homography is None:
            continue
        H = np.asarray(s.homography, np.float64) @ np.linalg.inv(A)
        if s.marker_pts is not None and len(s.marker_pts) >= 4:
            uv, x = np.asarray(s.marker_pts, np.float64), np.asarray(s.frame_pts, np.float64)
        else:
            wm, hm = marker_size
            g = np.stack(np.meshgrid(np.linspace(-0.5, wm - 0.5, HOMOGRAPHY_POINTS),
                                     np.linspace(-0.5, hm - 0.5, HOMOGRAPHY_POINTS)), -1).reshape(-1, 2)
            uv, x = g, apply_homography(np.asarray(s.homography, np.float64), g)
        XY = np.c_[uv, np.ones(len(uv))] @ A.T
        views.append(_View(s.index, H, np.c_[XY[:, :2], np.zeros(len(uv))], x))
    return views


def _fit(K: np.ndarray, v: _View) -> tuple[np.ndarray, np.ndarray, float]:
    R, t = pose_from_homography(v.H, K)
    return refine_pose(K, R, t, v.X, v.x)


def _tilt(K: np.ndarray, v: _View) -> float:
    """How far the marker's plane turns from facing the camera (radians): the perspective a
    frame shows, which is what tells the focal length."""
    R, _ = pose_from_homography(v.H, K)
    return float(np.arccos(np.clip(abs(R[2, 2]), 0.0, 1.0)))


def _cost(focal: float, width: int, height: int, views: Sequence[_View]) -> float:
    """The calibration frames' mean squared reprojection error with this focal length, the
    worst ``OUTLIER_SHARE`` left out."""
    K = intrinsics(focal, width, height)
    errs = np.sort([_fit(K, v)[2] ** 2 for v in views])
    keep = max(1, int(round(len(errs) * (1 - OUTLIER_SHARE))))
    return float(errs[:keep].mean())


def estimate_focal(views: Sequence[_View], width: int, height: int) -> tuple[float, bool]:
    """The focal length (px) that best explains the calibration frames, and whether the clip
    tells it: a focal ``FOCAL_PROBE`` times longer or shorter must fit visibly worse
    (``FOCAL_EVIDENCE_PX``, and ``FOCAL_EVIDENCE_SHARE`` of the best fit's own error), which
    takes a marker seen at an angle in at least ``MIN_CALIBRATION_FRAMES`` frames."""
    K0 = intrinsics(width, width, height)
    ranked = sorted(views, key=lambda v: -_tilt(K0, v))[:CALIBRATION_FRAMES]
    if len(ranked) < MIN_CALIBRATION_FRAMES:
        return float(width), False
    logs = np.linspace(math.log(FOCAL_RANGE[0] * width), math.log(FOCAL_RANGE[1] * width), FOCAL_GRID)
    costs = [_cost(math.exp(g), width, height, ranked) for g in logs]
    k = int(np.argmin(costs))
    lo, hi = logs[max(k - 1, 0)], logs[min(k + 1, len(logs) - 1)]
    gr = (math.sqrt(5) - 1) / 2
    a, b = hi - gr * (hi - lo), lo + gr * (hi - lo)
    fa, fb = _cost(math.exp(a), width, height, ranked), _cost(math.exp(b), width, height, ranked)
    while hi - lo > 1e-5:
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - gr * (hi - lo)
            fa = _cost(math.exp(a), width, height, ranked)
        else:
            lo, a, fa = a, b, fb
            b = lo + gr * (hi - lo)
            fb = _cost(math.exp(b), width, height, ranked)
    focal = math.exp((lo + hi) / 2)
    # the error a focal length FOCAL_PROBE off adds to the noise, as a distance: what the
    # perspective shows of the focal length, whatever the noise
    best = _cost(focal, width, height, ranked)
    excess = math.sqrt(max(0.0, min(_cost(focal * FOCAL_PROBE, width, height, ranked),
                                    _cost(focal / FOCAL_PROBE, width, height, ranked)) - best))
    at_edge = k in (0, len(logs) - 1)
    return focal, excess >= max(FOCAL_EVIDENCE_PX, FOCAL_EVIDENCE_SHARE * math.sqrt(best)) and not at_edge


def _smoothed(frames: list[CameraFrame], views: dict[int, _View], K: np.ndarray) -> list[CameraFrame]:
    """Each visible frame's pose from a local quadratic fit over ``SMOOTH_RADIUS`` frames each
    side (translations as they are, rotations in the tangent space of the frame's own): noise
    is averaged out and a steady motion, even an accelerating one, passes without lag. Runs
    of visible frames are filtered apart; their ends fit the frames there are."""
    out = list(frames)
    for i, f in enumerate(frames):
        if not f.visible:
            continue
        near = [j for j in range(i - SMOOTH_RADIUS, i + SMOOTH_RADIUS + 1)
                if 0 <= j < len(frames) and frames[j].visible and frames[j].index - f.index == j - i]
        near = _run(near, i)
        if len(near) < 4:
            continue
        dt = np.array([frames[j].index - f.index for j in near], np.float64)
        design = np.stack([np.ones_like(dt), dt, dt ** 2], axis=1)
        rot = np.array([cv2.Rodrigues(frames[j].R @ f.R.T)[0].ravel() for j in near])
        tr = np.array([frames[j].t for j in near])
        coef_r, *_ = np.linalg.lstsq(design, rot, rcond=None)
        coef_t, *_ = np.linalg.lstsq(design, tr, rcond=None)
        R = cv2.Rodrigues(coef_r[0].reshape(3, 1))[0] @ f.R
        t = coef_t[0]
        v = views[f.index]
        err = rmse(project(K, R, t, v.X), v.x)
        if err <= f.rmse + SMOOTH_SLACK_PX:     # not across a cut or a jerk the frames show
            out[i] = CameraFrame(f.index, True, R, t, err)
    return out


def _run(near: list[int], i: int) -> list[int]:
    """The contiguous stretch of ``near`` (sorted list indices) that holds ``i``."""
    lo = hi = near.index(i)
    while lo > 0 and near[lo - 1] == near[lo] - 1:
        lo -= 1
    while hi < len(near) - 1 and near[hi + 1] == near[hi] + 1:
        hi += 1
    return near[lo:hi + 1]


def solve_camera(sightings: Sequence[Sighting], width: int, height: int, fps: float,
                 marker_size: tuple[int, int], config: CameraConfig = CameraConfig()) -> CameraTrack:
    """The clip's camera relative to one marker, from every frame's sighting (in frame order).
    marker_size: (w, h) in marker pixels."""
    views = _views(sightings, marker_size, config.marker_width)
    if config.focal is not None:
        focal, source = config.focal, "given"
    else:
        focal, told = estimate_focal(views, width, height)
        if told:
            source = "estimated"
        else:
            focal, source = focal_from_fov(config.default_fov, width), "default"
    K = intrinsics(focal, width, height)
    by_index = {v.index: v for v in views}
    frames = []
    for s in sightings:
        v = by_index.get(s.index)
        if v is None:
            frames.append(CameraFrame(s.index, False))
            continue
        R, t, err = _fit(K, v)
        frames.append(CameraFrame(s.index, True, R, t, err))
    if config.smooth:
        frames = _smoothed(frames, by_index, K)
    return CameraTrack(width, height, fps, K, source, tuple(marker_size), config.marker_width, tuple(frames))
