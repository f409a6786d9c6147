"""``markeredit ar``: a 3-D model standing on the marker in every frame of a video, filmed by
the camera solved from the marker's track (``camera.py``).

Two passes over the video. The first tracks the marker (its states wait on disk) and solves
the camera over the whole clip. The second draws each frame: the occlusion matte and the
marker's light, measured as insert-ad measures them; a soft contact shadow on the marker's
plane under the model; the model rendered through the frame's camera (``raster.py``), lit
by the light measured on the marker, blurred over the shutter as the frame's motion is, and
kept behind what covers the marker.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nm_core.correspondence import Matcher
from nm_core.geometry import plane_homography
from nm_core.outputs import output_group

from .camera import CameraConfig, CameraFrame, CameraTrack, Sighting, solve_camera
from .composite import Layer
from .debugview import debug_frame
from .exports import MarkerFrame
from .handoff import open_exports, sighting
from .model3d import Mesh, default_model, place
from .options import RenderOptions, RunOptions
from .pipeline import RunSummary, _bar, _check_keys, _clip, _compositing, _staged, _video_out
from .raster import KEY, Rasterizer, check_gl, pixel_region
from .render import Renderer, Surface
from .timeline import Keys, StateStore
from .track import frame_record
from .tracker import Tally, TrackerConfig
from .video import atomic_video, probe, read_frames

log = logging.getLogger(__name__)

SHADOW = 0.55          # the contact shadow's darkness where the model touches the plane
SHADOW_REACH = 0.12    # how high above the plane (a share of the model's height) it still darkens
SHADOW_SIZE = 256      # the shadow map's pixels across the model's footprint
LIGHT_MEMORY = 0.35    # the weight a frame's light reading gets against the ones before
MAX_BLUR_SAMPLES = 8   # renders averaged over the shutter, at most
BLUR_STEP_PX = 1.5     # one more render each time the model moves this far while the shutter is open
KEY_TILT = 0.6         # how far (sine of the angle) the key light leans towards the brighter side
GRADIENT_SEEN = 0.08   # a brightness slope across the marker under this share is no direction


@dataclass(frozen=True)
class ARConfig:
    """How the model is placed and drawn. scale: world units per model unit (None: its widest
    side spans 40% of the marker's width); offset: moves it in the marker's world (X along the
    top edge, Y down the left edge, Z into the marker: -Z lifts it); shadow, motion_blur,
    occlusion, relight: the contact shadow, the shutter's blur, what covers the marker kept
    in front of the model, the light measured on the marker."""

    scale: float | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shadow: bool = True
    motion_blur: bool = True
    occlusion: bool = True
    relight: bool = True

    def __post_init__(self):
        if self.scale is not None and not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"the model's scale must be positive, not {self.scale}")
        if not all(math.isfinite(v) for v in self.offset):
            raise ValueError(f"the model's offset must be finite, not {self.offset}")


# ------------------------------------------------------------------------------- light

def marker_light(frame_roi: np.ndarray, coords: np.ndarray, seen: np.ndarray,
                 marker: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The light on the marker in one frame: the per-channel gain ``(3,)`` from the marker as
    printed to the frame (brightness and colour cast), and the brightness slope ``(2,)`` across
    the marker (per marker width, along its x and y: where a key light comes from), over the
    marker pixels ``seen`` ``(h, w)`` (bool) of a frame region whose ``coords`` ``(h, w, 2)`` give
    the marker coordinate each shows. None where too little of the marker is seen."""
    if seen.sum() < 200:
        return None
    c = np.nan_to_num(coords, nan=-1e4).astype(np.float32)
    printed = cv2.remap(marker, c[..., 0], c[..., 1], cv2.INTER_LINEAR)[seen].astype(np.float64)
    xy = coords[seen].astype(np.float64)
    shown = frame_roi[seen].astype(np.float64)
    ok = (printed.min(1) > 12) & (shown.max(1) < 250)     # neither black ink nor clipped highlights
    if ok.sum() < 100:
        return None
    printed, shown, xy = printed[ok], shown[ok], xy[ok]
    gain = shown.sum(0) / printed.sum(0)
    ratio = shown.sum(1) / printed.sum(1)
    hm, wm = marker.shape[:2]
    uv = np.c_[np.ones(len(xy)), xy[:, 0] / wm - 0.5, xy[:, 1] / wm - 0.5]
    coef, *_ = np.linalg.lstsq(uv, ratio, rcond=None)
    return gain, coef[1:] / max(coef[0], 1e-6)


def key_light(slope: np.ndarray) -> np.ndarray:
    """The key light's direction (towards it, in the marker's world) from the brightness slope
    across the marker: above it (-Z), leaning towards the brighter side where there is one,
    else from the default top left."""
    if np.linalg.norm(slope) < GRADIENT_SEEN:
        return np.asarray(KEY, np.float64)
    side = slope / np.linalg.norm(slope) * KEY_TILT
    return np.array([side[0], side[1], -math.sqrt(1 - KEY_TILT ** 2)])


# ------------------------------------------------------------------------------- shadow

def contact_shadow(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """The model's contact shadow on the marker's plane, computed once (the model does not
    move on the marker): a map ``(n, n)`` in [0, 1] of how much light the model keeps from the
    plane (darkest where it touches it, fading with height and blurred), and the homography
    ``(3, 3)`` from the map's pixels to the plane's world (X, Y, 1)."""
    lo, hi = mesh.positions.min(0).astype(np.float64), mesh.positions.max(0).astype(np.float64)
    span = max(hi[0] - lo[0], hi[1] - lo[1], 1e-9)
    size = 2 * SHADOW_SIZE                       # the footprint and a margin as wide around it
    px = span / SHADOW_SIZE                      # world units per map pixel
    centre = (lo[:2] + hi[:2]) / 2
    # a camera far below the plane, looking up through it: nearly orthographic
    depth = 1000.0 * span
    f = depth / px
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    R = np.diag([1.0, -1.0, -1.0])              # looking along -Z (up through the plane), x along X
    t = -R @ np.array([centre[0], centre[1], depth])
    r = Rasterizer(mesh, (size, size), samples=1)
    try:
        d = r.draw(K, R, t).full((size, size))
    finally:
        r.release()
    reach = max(SHADOW_REACH * mesh.height, 1e-9)
    dark = d.alpha * np.exp(-np.maximum(d.height, 0) / reach)
    dark = cv2.GaussianBlur(dark.astype(np.float32), (0, 0), 0.05 * SHADOW_SIZE)
    to_map = plane_homography(K, R, t)           # the plane (X, Y, 1) -> map pixels
    return np.clip(dark, 0, 1), np.linalg.inv(to_map)


# ------------------------------------------------------------------------------- motion

def _between(a: CameraFrame, b: CameraFrame, share: float) -> tuple[np.ndarray, np.ndarray]:
    """The pose ``share`` of the way from ``a`` to ``b`` (rotation along the shortest arc)."""
    rv = cv2.Rodrigues(b.R @ a.R.T)[0] * share
    return cv2.Rodrigues(rv)[0] @ a.R, a.t + (b.t - a.t) * share


def shutter_poses(frames: tuple[CameraFrame, ...], i: int, shutter: float, K: np.ndarray,
                  centre: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Poses over frame i's open shutter (``shutter``: the share of the frame interval it is
    open), centred on the frame's own: as many as the model's motion needs to look smooth."""
    f = frames[i]
    prev = frames[i - 1] if i > 0 and frames[i - 1].visible else f
    nxt = frames[i + 1] if i + 1 < len(frames) and frames[i + 1].visible else f

    def at(R, t):
        p = K @ (R @ centre + t)
        return p[:2] / p[2]

    travel = max(np.linalg.norm(at(f.R, f.t) - at(prev.R, prev.t)), np.linalg.norm(at(nxt.R, nxt.t) - at(f.R, f.t)))
    n = int(np.clip(math.ceil(travel * shutter / BLUR_STEP_PX), 1, MAX_BLUR_SAMPLES))
    if n == 1:
        return [(f.R, f.t)]
    poses = []
    for s in np.linspace(-shutter / 2, shutter / 2, n):
        poses.append(_between(f, prev, -s) if s < 0 else _between(f, nxt, s))
    return poses


# ------------------------------------------------------------------------------- the command

def _covered_frame(drawn, shape: tuple[int, int]) -> tuple[np.ndarray, tuple | None]:
    """The matte over the whole frame (1: something covers the marker), and its region, made
    whole for the model: the matte of an occluder can come in pieces (holes, bites), and a
    model seen through them would show as fragments over the occluder."""
    covered = np.zeros(shape, np.float32)
    if drawn.roi is not None and drawn.matte is not None:
        x0, y0, x1, y1 = drawn.roi
        covered[y0:y1, x0:x1] = whole(drawn.matte)
    return covered, drawn.roi


MATTE_CLOSE = 0.04     # gaps in an occluder's matte closed up to this share of the frame's width


def whole(matte: np.ndarray) -> np.ndarray:
    """``matte`` ``(h, w)`` in [0, 1] with each covered blob made one piece: gaps between its
    pieces closed (``MATTE_CLOSE``) and holes filled; soft edges kept where nothing changed."""
    hard = (matte > 0.5).astype(np.uint8)
    if not hard.any():
        return matte
    k = max(3, int(round(MATTE_CLOSE * max(matte.shape))) | 1)
    closed = cv2.morphologyEx(hard, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    outside = np.pad(1 - closed, 1, constant_values=1)
    cv2.floodFill(outside, None, (0, 0), 2)          # what the border reaches is not a hole
    filled = (outside[1:-1, 1:-1] != 2).astype(np.float32)
    return np.maximum(matte, filled)


class _Light:
    """The light read on the marker, filtered over the frames: a per-frame misreading is
    damped, a real change passes within a few frames."""

    def __init__(self):
        self.gain, self.slope = np.ones(3), np.zeros(2)
        self.seen = False

    def update(self, reading) -> None:
        if reading is None:
            return
        gain, slope = reading
        w = 1.0 if not self.seen else LIGHT_MEMORY
        self.gain = (1 - w) * self.gain + w * gain
        self.slope = (1 - w) * self.slope + w * slope
        self.seen = True


def _union(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])


def _shadow_region(Hm: np.ndarray, n: int, size: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """The frame region the shadow map (n x n pixels, through ``Hm``) covers."""
    c = np.array([[0, 0, 1], [n, 0, 1], [n, n, 1], [0, n, 1]], np.float64) @ Hm.T
    if (c[:, 2] <= 1e-12).any():
        return 0, 0, *size
    return pixel_region(c[:, :2] / c[:, 2:], size, 1)


def draw_model(frame: np.ndarray, raster: Rasterizer, cam: CameraTrack, i: int, shutter: float,
               light: _Light, covered: np.ndarray, shadow: tuple[np.ndarray, np.ndarray] | None,
               mesh: Mesh, config: ARConfig) -> np.ndarray:
    """Frame i ``(H, W, 3)`` uint8 with the model drawn on the marker (only the region the
    model and its shadow cover is touched)."""
    f = cam.frames[i]
    H, W = frame.shape[:2]
    poses = shutter_poses(cam.frames, i, shutter, cam.K, raster.centre) if config.motion_blur else [(f.R, f.t)]
    gain = light.gain if config.relight else np.ones(3)
    key = key_light(light.slope) if config.relight else np.asarray(KEY)
    draws = [raster.draw(cam.K, R, t, gain, key) for R, t in poses]
    region = None
    for d in draws:
        if d.alpha.size:
            region = _union(region, d.roi)
    if shadow is not None:
        dark, map_to_world = shadow
        Hm = plane_homography(cam.K, f.R, f.t) @ map_to_world
        region = _union(region, _shadow_region(Hm, dark.shape[0], (W, H)))
    if region is None:
        return frame
    x0, y0, x1, y1 = region
    out = frame[y0:y1, x0:x1].astype(np.float32)
    free = 1.0 - covered[y0:y1, x0:x1]       # the plane is seen where nothing covers the marker
    if shadow is not None:
        shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64)
        onframe = cv2.warpPerspective(dark, shift @ Hm, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR)
        out *= (1.0 - SHADOW * onframe * free)[..., None]
    rgb, alpha = np.zeros((*out.shape[:2], 3), np.float32), np.zeros(out.shape[:2], np.float32)
    for d in draws:
        if not d.alpha.size:
            continue
        a0, b0, a1, b1 = d.roi
        rgb[b0 - y0:b1 - y0, a0 - x0:a1 - x0] += d.rgb / len(draws)
        alpha[b0 - y0:b1 - y0, a0 - x0:a1 - x0] += d.alpha / len(draws)
    if config.occlusion:
        # What covers the marker is nearer than the marker there, and taken to be nearer than
        # the model too: a hand or a card passing in front (the matte knows nothing off the
        # marker, where the model is drawn whatever passes).
        rgb *= free[..., None]
        alpha *= free
    result = frame.copy()
    result[y0:y1, x0:x1] = np.clip(out * (1 - alpha[..., None]) + rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return result


def render_ar(video: str | os.PathLike, marker: np.ndarray, output: str | os.PathLike, matcher: Matcher,
              model: Mesh | None = None, config: ARConfig = ARConfig(), camera: CameraConfig = CameraConfig(),
              tracker: TrackerConfig = TrackerConfig(), run: RunOptions = RunOptions(), keys: Keys = Keys(),
              debug: str | os.PathLike | None = None, exports: tuple[str, ...] = (),
              render: RenderOptions = RenderOptions(relight=False, grain=False)) -> RunSummary:
    """Stand ``model`` (``model3d.Mesh`` in its own units; None: the default bevelled box) on
    ``marker`` in every frame of ``video`` where it is seen, and write ``output`` (same size,
    rate, frames and audio). camera: how the camera is solved; exports: "camera" writes the
    camera's files beside ``output`` (``exports.Exports``); debug: also a video of the track's
    outline over the output; render: how the matte and the shutter are measured (insert-ad's
    options; the matte's judge, if any, checks what it finds)."""
    info = probe(video)
    _check_keys(video, info, keys)
    hm, wm = marker.shape[:2]
    size = (camera.marker_width, camera.marker_width * hm / wm)
    mesh = place(model if model is not None else default_model(), size, config.scale, config.offset)
    ins = (video, *run.inputs)
    check_gl()       # before the clip is tracked: a machine that cannot draw says so at once
    with tempfile.TemporaryDirectory(prefix="markeredit-") as tmp, contextlib.ExitStack() as stack:
        stack.enter_context(output_group())
        out = stack.enter_context(atomic_video(output, info, inputs=ins, overwrite=run.overwrite, crf=run.crf))
        dbg = stack.enter_context(_video_out(debug, info, ins, run))
        ex = stack.enter_context(open_exports(output, exports, info.fps, (info.height, info.width), [marker], None,
                                              ins, run.overwrite, camera))
        bar = stack.enter_context(_bar(info, "ar", run, total=2 * info.frames + keys.keyframe))
        store = StateStore(Path(tmp), [(hm, wm)], info.frames, "ar")
        stack.callback(store.close)
        track = _clip(video, info, [marker], matcher, _compositing(tracker), keys, Path(tmp), stack, bar).step
        sightings, tally = [], Tally()
        for i, (_, states) in enumerate(_staged(read_frames(video), [track], run)):
            s = states[0]
            store[i] = states
            tally.add(s)
            seen = sighting(s)
            sightings.append(seen if seen is not None else Sighting(i, s.homography if s.visible else None))
            if ex is not None:
                ex.add(i, [MarkerFrame(frame_record(s, info.fps, (hm, wm)))])   # its camera: ``cam`` below
            bar.update(1)
        cam = solve_camera(sightings, info.width, info.height, info.fps, (wm, hm), camera)
        for line in cam.warnings(str(video), camera.default_fov):
            log.warning(line)
        if ex is not None:
            ex.solved[0] = cam       # the export writes this camera, not one solved again
        measure = Renderer([Surface(marker, Layer(marker, np.ones((hm, wm), np.float32)))], render)

        def measured(frames):
            """Each frame with its states and the matte and placement insert-ad would measure."""
            for i, frame in enumerate(frames):
                states = store[i]
                yield i, frame, states, measure.draw(frame, states, stack=False).drawn[0]

        def drawing(items):
            """Each frame with the model drawn in, and its debug view. The GL contexts are made,
            used and released in this step's own thread: a context is current in one thread."""
            shadow = contact_shadow(mesh) if config.shadow else None   # its context first, released
            raster = Rasterizer(mesh, (info.width, info.height))
            light = _Light()
            try:
                for i, frame, states, drawn in items:
                    result = frame
                    if cam.frames[i].visible:
                        covered, roi = _covered_frame(drawn, frame.shape[:2])
                        if roi is not None and drawn.coords is not None:
                            x0, y0, x1, y1 = roi
                            seen = (np.isfinite(drawn.coords).all(-1) & (drawn.visibility > 0.95)
                                    & (covered[y0:y1, x0:x1] < 0.5))
                            light.update(marker_light(frame[y0:y1, x0:x1], drawn.coords, seen, marker))
                        result = draw_model(frame, raster, cam, i, measure.shutters[0].share, light, covered,
                                            shadow, mesh, config)
                    view = _debug(debug_frame(result, states[0], (hm, wm), drawn=drawn), cam, i, mesh) \
                        if dbg is not None else None
                    yield result, view
            finally:
                raster.release()

        for result, view in _staged(read_frames(video), [measured, drawing], run):
            out.write(result)
            if dbg is not None:
                dbg.write(view)
            bar.update(1)
    return RunSummary(info.frames, [tally])


def _debug(view: np.ndarray, cam: CameraTrack, i: int, mesh: Mesh) -> np.ndarray:
    """The debug view: the output with the track's outline, confidence and matte
    (``debugview.debug_frame``), and the world's axes at the model's base: X red, Y green,
    up (-Z) blue."""
    img = view.copy()
    f = cam.frames[i]
    if not f.visible:
        return img
    base = mesh.positions.mean(0).astype(np.float64)
    base[2] = 0.0
    unit = 0.5 * max(float(np.ptp(mesh.positions[:, 0])), 1e-6)
    ends = base + np.array([[0, 0, 0], [unit, 0, 0], [0, unit, 0], [0, 0, -unit]])
    c = ends @ f.R.T + f.t
    if (c[:, 2] <= 1e-6).any():
        return img                           # an axis reaches behind the camera: not drawn
    p = c @ cam.K.T
    p = p[:, :2] / p[:, 2:]
    if np.abs(p).max() > 1e5:
        return img
    for k, colour in ((1, (255, 60, 60)), (2, (60, 255, 60)), (3, (80, 160, 255))):
        cv2.line(img, tuple(int(v) for v in p[0]), tuple(int(v) for v in p[k]), colour, 2, cv2.LINE_AA)
    return img

