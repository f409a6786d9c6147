"""Library entry points of markeredit; the CLI only parses arguments and reports.

Every function streams: frames are decoded, processed and encoded one at a time.
"""
from __future__ import annotations

import contextlib
import itertools
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from tqdm import tqdm

from .composite import Layer, composite, debug_frame, fit_ad
from .track import FrameTrack, marker_corners
from .tracker import MarkerTracker, TrackerConfig, TrackState, smoothed
from .video import VideoError, atomic_video, probe, read_frames


class DiskArray:
    """Fixed-shape records in a file, written and read with pread/pwrite.

    A memory map would do the same, but its touched pages count as the process's resident
    memory, which would then grow with the video's length.
    """

    def __init__(self, path: Path, shape: tuple[int, ...], dtype):
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)
        self.size = int(np.prod(self.shape)) * self.dtype.itemsize
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)

    def __setitem__(self, i: int, a: np.ndarray) -> None:
        os.pwrite(self.fd, np.ascontiguousarray(a, dtype=self.dtype).tobytes(), i * self.size)

    def __getitem__(self, i: int) -> np.ndarray:
        return np.frombuffer(os.pread(self.fd, self.size, i * self.size), self.dtype).reshape(self.shape)

    def close(self) -> None:
        os.close(self.fd)

    def __enter__(self) -> "DiskArray":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write_npy(self, f, n: int) -> None:
        """Stream the first ``n`` records into an open file as one ``.npy`` array."""
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                  "shape": (n, *self.shape)}
        np.lib.format.write_array_header_2_0(f, header)
        for i in range(n):
            f.write(self[i].tobytes())


@dataclass(frozen=True)
class RunSummary:
    """What a command did: frames processed and the frames where the marker was seen."""

    frames: int
    visible: int


def _record(state: TrackState, fps: float, marker_hw) -> FrameTrack:
    if not state.visible:
        return FrameTrack(state.index, state.index / fps, False, round(state.mean_confidence, 4), None, None)
    hm, wm = marker_hw
    return FrameTrack(state.index, state.index / fps, True, round(state.mean_confidence, 4),
                      state.homography.tolist(), marker_corners(state.homography, hm, wm).round(3).tolist())


def track_states(video: str | os.PathLike, marker: np.ndarray, matcher,
                 config: TrackerConfig = TrackerConfig(), progress: bool = True) -> Iterator[TrackState]:
    """Yield the tracker's state in every frame of ``video`` (one frame in memory at a time)."""
    info = probe(video)
    tracker = MarkerTracker(matcher, marker, info.fps, config)
    frames = tqdm(read_frames(video), total=info.frames, desc="track", unit="frame", disable=not progress)
    for _, s in smoothed(((None, tracker.update(f)) for f in frames), marker.shape[:2], config):
        yield s


def track_video(video: str | os.PathLike, marker: np.ndarray, matcher,
                config: TrackerConfig = TrackerConfig(), progress: bool = True) -> Iterator[FrameTrack]:
    """Yield one FrameTrack per frame of ``video``."""
    fps = probe(video).fps
    for s in track_states(video, marker, matcher, config, progress):
        yield _record(s, fps, marker.shape[:2])


def save_track(video: str | os.PathLike, marker: np.ndarray, matcher, output: str | os.PathLike,
               meta: dict, csv: str | os.PathLike | None = None, maps: str | os.PathLike | None = None,
               stride: int = 8, overwrite: bool = False, config: TrackerConfig = TrackerConfig(),
               progress: bool = True, inputs: tuple = ()) -> RunSummary:
    """Track and write the track file, and optionally corner pins (CSV) and the dense maps.

    maps: an ``.npz`` with ``maps`` float32 ``(frames, ceil(Hm/stride), ceil(Wm/stride), 2)``
    (frame pixels of the marker pixels ``(stride*j, stride*i)``, NaN where not visible),
    ``confidence`` float16 of the same grid, ``stride`` and ``marker_size`` (w, h). Written
    frame by frame to disk, so memory does not grow with the video.
    """
    import zipfile

    from nm_core.geometry import homography_map
    from nm_core.outputs import atomic_output

    from .track import tracks_to_csv, tracks_to_json

    info = probe(video)
    hm, wm = marker.shape[:2]
    gh, gw = -(-hm // stride), -(-wm // stride)
    ins = (video, *inputs)
    tracks = []
    with tempfile.TemporaryDirectory(prefix="markeredit-") as tmp, contextlib.ExitStack() as stack:
        mm = cm = None
        if maps:
            mm = stack.enter_context(DiskArray(Path(tmp) / "maps.raw", (gh, gw, 2), np.float32))
            cm = stack.enter_context(DiskArray(Path(tmp) / "conf.raw", (gh, gw), np.float16))
        for s in track_states(video, marker, matcher, config, progress):
            tracks.append(_record(s, info.fps, (hm, wm)))
            if mm is not None and s.index < info.frames:
                if s.visible:
                    m = s.map if s.map is not None else homography_map(s.homography, hm, wm)
                    mm[s.index] = m[::stride, ::stride]
                    cm[s.index] = (s.confidence[::stride, ::stride] if s.confidence is not None
                                   else np.ones((gh, gw)))
                else:
                    mm[s.index] = np.full((gh, gw, 2), np.nan)
                    cm[s.index] = np.zeros((gh, gw))
        with atomic_output(output, inputs=ins, overwrite=overwrite) as t:
            t.write_text(tracks_to_json(meta, tracks))
        if csv:
            with atomic_output(csv, inputs=ins, overwrite=overwrite) as t:
                t.write_text(tracks_to_csv(tracks))
        if maps:
            with atomic_output(maps, inputs=ins, overwrite=overwrite) as t, zipfile.ZipFile(t, "w") as z:
                for name, store in (("maps", mm), ("confidence", cm)):
                    with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                        store.write_npy(f, info.frames)
                for name, arr in (("stride", np.array(stride)), ("marker_size", np.array([wm, hm]))):
                    with z.open(f"{name}.npy", "w") as f:
                        np.lib.format.write_array(f, arr)
    return RunSummary(len(tracks), sum(t.visible for t in tracks))


def _debug_writer(debug, info, inputs, overwrite, crf):
    """An atomic_video for the debug view, or a null context when none is asked for."""
    if debug is None:
        return contextlib.nullcontext(None)
    return atomic_video(debug, info, inputs=inputs, overwrite=overwrite, crf=crf)


def insert_ad(video: str | os.PathLike, marker: np.ndarray, ad: np.ndarray, output: str | os.PathLike,
              matcher, fit: str = "stretch", planar: bool = False, relight: bool = True, crf: int = 18,
              overwrite: bool = False,
              config: TrackerConfig = TrackerConfig(), progress: bool = True,
              inputs: tuple = (), debug: str | os.PathLike | None = None) -> RunSummary:
    """Replace the marker by the ad in every frame where it is visible; other frames pass
    through untouched. The output keeps the size, rate, frame count and audio of the input.
    debug: also write the debug view (see composite.debug_frame) to this video."""
    info = probe(video)
    layer = fit_ad(ad, *marker.shape[:2], fit)
    tracker = MarkerTracker(matcher, marker, info.fps, config)
    seen = n = 0
    ins = (video, *inputs)
    with atomic_video(output, info, inputs=ins, overwrite=overwrite, crf=crf) as w, \
            _debug_writer(debug, info, ins, overwrite, crf) as dbg:
        frames = tqdm(read_frames(video), total=info.frames, desc="insert-ad", unit="frame", disable=not progress)
        for frame, s in smoothed(((f, tracker.update(f)) for f in frames), marker.shape[:2], config):
            seen += s.visible
            n += 1
            w.write(composite(frame, layer, s, planar, marker=marker if relight else None))
            if dbg is not None:
                dbg.write(debug_frame(frame, s, marker.shape[:2], planar))
    return RunSummary(n, seen)


def insert_ad_image(image: np.ndarray, marker: np.ndarray, ad: np.ndarray, matcher, fit: str = "stretch",
                    planar: bool = False, relight: bool = True) -> tuple[np.ndarray, TrackState]:
    """insert-ad on one photo: ``(the photo with the ad, the marker's state in it)``."""
    s = MarkerTracker(matcher, marker, 1.0).update(image)
    layer = fit_ad(ad, *marker.shape[:2], fit)
    return composite(image, layer, s, planar, marker=marker if relight else None), s


def edit_layer(edit: np.ndarray, keyframe: np.ndarray, edit_alpha: np.ndarray | None = None,
               threshold: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """What the user drew on the keyframe: ``(rgb (H, W, 3), alpha (H, W) float32)``.

    With an RGBA layer its alpha is used; otherwise the pixels that differ from the keyframe
    by more than ``threshold`` (any channel), cleaned of compression specks and feathered.
    """
    if edit.shape != keyframe.shape:
        raise ValueError(f"the edit is {edit.shape[1]}x{edit.shape[0]} but the keyframe is "
                         f"{keyframe.shape[1]}x{keyframe.shape[0]}")
    if edit_alpha is not None:
        return edit, edit_alpha.astype(np.float32)
    diff = np.abs(edit.astype(np.int16) - keyframe.astype(np.int16)).max(-1) > threshold
    mask = cv2.morphologyEx(diff.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    alpha = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 0.8)
    return edit, np.clip(alpha * 1.5, 0, 1)


def default_region(alpha: np.ndarray, margin: float = 0.6, min_side: int = 96) -> tuple[int, int, int, int]:
    """``(x, y, w, h)``: the edit's bounding box grown by ``margin`` of its size on every side
    (at least ``min_side`` pixels), clipped to the frame: enough surface around the edit to
    track."""
    ys, xs = np.nonzero(alpha > 0.05)
    if len(xs) == 0:
        raise ValueError("the edit does not change the keyframe (nothing to propagate)")
    H, W = alpha.shape
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    w = min(max((x1 - x0) * (1 + 2 * margin), min_side), W)
    h = min(max((y1 - y0) * (1 + 2 * margin), min_side), H)
    x = int(np.clip(round(cx - w / 2), 0, W - w))
    y = int(np.clip(round(cy - h / 2), 0, H - h))
    return x, y, int(w), int(h)


def propagate(video: str | os.PathLike, edit: np.ndarray, output: str | os.PathLike, matcher,
              keyframe: int = 0, edit_alpha: np.ndarray | None = None,
              region: tuple[int, int, int, int] | None = None, planar: bool = False, crf: int = 18,
              overwrite: bool = False, config: TrackerConfig = TrackerConfig(), progress: bool = True,
              inputs: tuple = (), debug: str | os.PathLike | None = None) -> RunSummary:
    """Carry an edit drawn on frame ``keyframe`` to every other frame, following the surface.

    Tracking runs forward from the keyframe and backward from it. The backward pass reads
    its frames from a temporary file on disk (a memory map), never from memory, then the
    output is encoded in order in a second decoding pass.
    """
    info = probe(video)
    if not 0 <= keyframe < info.frames:
        raise VideoError(f"{video}: keyframe {keyframe} is outside its {info.frames} frames")
    H, W = info.height, info.width
    with tempfile.TemporaryDirectory(prefix="markeredit-") as tmp, contextlib.ExitStack() as stack:
        before = None
        key = None
        if keyframe > 0:
            before = stack.enter_context(DiskArray(Path(tmp) / "before.raw", (H, W, 3), np.uint8))
        for i, frame in enumerate(read_frames(video)):
            if i < keyframe:
                before[i] = frame
            else:
                key = frame.copy()
                break
        if key is None:
            raise VideoError(f"{video}: could not decode frame {keyframe}")
        rgb, alpha = edit_layer(edit, key, edit_alpha)
        x, y, w, h = region or default_region(alpha)
        if w < 8 or h < 8 or x < 0 or y < 0 or x + w > W or y + h > H:
            raise ValueError(f"region {x},{y},{w},{h} is not inside the {W}x{H} frame")
        marker = np.ascontiguousarray(key[y:y + h, x:x + w])
        layer = Layer(np.ascontiguousarray(rgb[y:y + h, x:x + w]), np.ascontiguousarray(alpha[y:y + h, x:x + w]))
        bar = tqdm(total=info.frames + keyframe, desc="propagate", unit="frame", disable=not progress)
        # Backward: keyframe-1 .. 0, states kept on disk by their homography and map.
        back_states: dict[int, TrackState] = {}
        if keyframe > 0:
            maps = stack.enter_context(DiskArray(Path(tmp) / "maps.raw", (h, w, 2), np.float32))
            dense = np.zeros(keyframe, bool)
            tracker = MarkerTracker(matcher, marker, info.fps, config, shown=True)
            tracker.update(key)
            raw = ((i, tracker.update(before[i])) for i in range(keyframe - 1, -1, -1))
            for i, s in smoothed(raw, (h, w), config):
                dense[i] = s.map is not None
                if dense[i]:
                    maps[i] = s.map
                back_states[i] = TrackState(i, None, None, s.homography, s.visible, s.alpha,
                                            s.mean_confidence, s.reacquired)
                bar.update(1)
        # Forward, encoding every frame in order.
        tracker = MarkerTracker(matcher, marker, info.fps, config, shown=True)
        seen = n = 0
        ins = (video, *inputs)
        with atomic_video(output, info, inputs=ins, overwrite=overwrite, crf=crf) as wr, \
                _debug_writer(debug, info, ins, overwrite, crf) as dbg:
            frames = enumerate(read_frames(video))

            def back():  # already smoothed in their own pass
                if keyframe == 0:
                    return
                for i, frame in frames:
                    b = back_states[i]
                    yield (i, frame), TrackState(i, maps[i].copy() if dense[i] else None, None,
                                                 b.homography, b.visible, b.alpha, b.mean_confidence,
                                                 b.reacquired)
                    if i == keyframe - 1:
                        return

            def forward():
                for i, frame in frames:
                    yield (i, frame), tracker.update(frame)

            for (i, frame), s in itertools.chain(back(), smoothed(forward(), (h, w), config)):
                if i == keyframe:  # the keyframe itself gets the edit exactly as drawn
                    s = TrackState(i, None, None, np.array([[1.0, 0, x], [0, 1, y], [0, 0, 1]]),
                                   True, 1.0, 1.0, False)
                seen += s.visible
                n += 1
                wr.write(composite(frame, layer, s, planar or i == keyframe))
                if dbg is not None:
                    dbg.write(debug_frame(frame, s, (h, w), planar or i == keyframe))
                bar.update(1)
        bar.close()
    return RunSummary(n, seen)
