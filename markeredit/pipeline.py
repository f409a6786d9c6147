"""Library entry points of markeredit; the CLI only parses arguments and reports.

Every function streams: frames are decoded, processed and encoded one at a time.
"""
from __future__ import annotations

import contextlib
import itertools
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from collections.abc import Iterator, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from .composite import Layer, composite, debug_frame, fit_ad, marker_motion
from .occlusion import OcclusionMatte, is_grey
from .track import FrameTrack, marker_corners
from .tracker import MarkerTracker, TrackerConfig, TrackState, track_many
from .video import VideoError, atomic_video, probe, read_frames
from nm_core.outputs import output_group


class DiskArray:
    """Fixed-shape records in a file, written and read with pread/pwrite.

    A memory map would do the same, but its touched pages count as the process's resident
    memory, which would then grow with the video's length.
    """

    def __init__(self, path: Path, shape: tuple[int, ...], dtype):
        self.shape, self.dtype = tuple(shape), np.dtype(dtype)
        self.size = int(np.prod(self.shape)) * self.dtype.itemsize
        self.path = str(path)
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)

    def __setitem__(self, i: int, a: np.ndarray) -> None:
        data = np.ascontiguousarray(a, dtype=self.dtype).tobytes()
        try:
            n = os.pwrite(self.fd, data, i * self.size)
        except OSError as e:
            raise OSError(e.errno, f"writing temporary data failed ({e.strerror})", self.path) from None
        if n != len(data):
            raise OSError(28, "writing temporary data failed (short write; is the disk full?)", self.path)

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
    """What a command did: frames processed and, per marker, the frames where it was seen."""

    frames: int
    visible: list[int]


def _record(state: TrackState, fps: float, marker_hw) -> FrameTrack:
    if not state.visible:
        return FrameTrack(state.index, state.index / fps, False, round(state.mean_confidence, 4), None, None)
    hm, wm = marker_hw
    corners = state.corners if state.corners is not None else marker_corners(state.homography, hm, wm)
    return FrameTrack(state.index, state.index / fps, True, round(state.mean_confidence, 4),
                      state.homography.tolist(), corners.round(3).tolist())


def _map_sample(s: TrackState, marker_hw: tuple[int, int], stride: int) -> tuple[np.ndarray, np.ndarray]:
    """A state's dense map and confidence on the saved grid: ``(ceil(Hm/stride), ceil(Wm/stride),
    2)`` float32 and ``(...)`` float16; NaN and 0 where the marker is not visible."""
    from nm_core.geometry import homography_map

    hm, wm = marker_hw
    grid = (-(-hm // stride), -(-wm // stride))
    if not s.visible:
        return np.full((*grid, 2), np.nan, np.float32), np.zeros(grid, np.float16)
    m = s.map if s.map is not None else homography_map(s.homography, hm, wm)
    c = s.confidence if s.confidence is not None else np.ones((hm, wm))
    return m[::stride, ::stride].astype(np.float32), c[::stride, ::stride].astype(np.float16)


def _write_tracks(output, csv, meta: dict, names: list[str], markers: Sequence[np.ndarray],
                  tracks: list[list[FrameTrack]], inputs: tuple, overwrite: bool) -> list[list[int]]:
    """Write the track file and the optional corner pins; returns the markers' sizes (w, h)."""
    from nm_core.outputs import atomic_output

    from .track import tracks_to_csv, tracks_to_json

    sizes = [[m.shape[1], m.shape[0]] for m in markers]
    with atomic_output(output, inputs=inputs, overwrite=overwrite) as t:
        t.write_text(tracks_to_json(meta, names, sizes, tracks))
    if csv:
        with atomic_output(csv, inputs=inputs, overwrite=overwrite) as t:
            t.write_text(tracks_to_csv(tracks))
    return sizes


def track_states(video: str | os.PathLike, markers: Sequence[np.ndarray], matcher,
                 config: TrackerConfig = TrackerConfig(), progress: bool = True) -> Iterator[list[TrackState]]:
    """Yield, for every frame of ``video``, each marker's state (one frame in memory at a time)."""
    info = probe(video)
    trackers = [MarkerTracker(matcher, m, info.fps, config) for m in markers]
    frames = tqdm(read_frames(video), total=info.frames, desc="track", unit="frame", disable=not progress)
    for _, states in track_many(((None, f) for f in frames), trackers, config):
        yield states


def track_video(video: str | os.PathLike, markers: Sequence[np.ndarray], matcher,
                config: TrackerConfig = TrackerConfig(), progress: bool = True) -> Iterator[list[FrameTrack]]:
    """Yield, for every frame of ``video``, one FrameTrack per marker."""
    fps = probe(video).fps
    for states in track_states(video, markers, matcher, config, progress):
        yield [_record(s, fps, m.shape[:2]) for s, m in zip(states, markers)]


def save_track(video: str | os.PathLike, markers: Sequence[np.ndarray], matcher, output: str | os.PathLike,
               meta: dict, names: Sequence[str] | None = None, csv: str | os.PathLike | None = None,
               maps: str | os.PathLike | None = None, stride: int = 8, overwrite: bool = False,
               config: TrackerConfig = TrackerConfig(), progress: bool = True,
               inputs: tuple = (), debug: str | os.PathLike | None = None, crf: int = 18) -> RunSummary:
    """Track every marker and write the track file (one track per marker), and optionally
    corner pins (CSV), the dense maps and the debug view (a video, see composite.debug_frame).

    maps: an ``.npz`` holding, for marker ``k``, ``maps_k`` float32 ``(frames, ceil(Hm/stride),
    ceil(Wm/stride), 2)`` (frame pixels of the marker pixels ``(stride*j, stride*i)``, NaN
    where not visible), ``confidence_k`` float16 of the same grid and ``marker_size_k``
    (w, h); and ``stride``. Written frame by frame to disk, so memory does not grow with the
    video.
    """
    import zipfile

    from nm_core.outputs import atomic_output

    if stride < 1:
        raise ValueError(f"the maps' stride must be at least 1, not {stride}")
    info = probe(video)
    names = list(names or [f"marker {k}" for k in range(len(markers))])
    grids = [(-(-m.shape[0] // stride), -(-m.shape[1] // stride)) for m in markers]
    ins = (video, *inputs)
    tracks: list[list[FrameTrack]] = [[] for _ in markers]
    with tempfile.TemporaryDirectory(prefix="markeredit-") as tmp, contextlib.ExitStack() as stack:
        stack.enter_context(output_group())     # all the files land together, or none
        dbg = stack.enter_context(_debug_writer(debug, info, ins, overwrite, crf))
        stores = []
        if maps:
            stores = [(stack.enter_context(DiskArray(Path(tmp) / f"maps{k}.raw", (gh, gw, 2), np.float32)),
                       stack.enter_context(DiskArray(Path(tmp) / f"conf{k}.raw", (gh, gw), np.float16)))
                      for k, (gh, gw) in enumerate(grids)]
        trackers = [MarkerTracker(matcher, m, info.fps, config) for m in markers]
        frames = tqdm(read_frames(video), total=info.frames, desc="track", unit="frame", disable=not progress)
        for frame, states in track_many(((f, f) for f in frames), trackers, config):
            view = frame
            for k, (s, marker) in enumerate(zip(states, markers)):
                hm, wm = marker.shape[:2]
                tracks[k].append(_record(s, info.fps, (hm, wm)))
                if stores and s.index < info.frames:
                    stores[k][0][s.index], stores[k][1][s.index] = _map_sample(s, (hm, wm), stride)
                if dbg is not None:
                    view = debug_frame(view, s, (hm, wm), row=k)
            if dbg is not None:
                dbg.write(view)
        sizes = _write_tracks(output, csv, meta, names, markers, tracks, ins, overwrite)
        if maps:
            with atomic_output(maps, inputs=ins, overwrite=overwrite) as t, zipfile.ZipFile(t, "w") as z:
                for k, (mm, cm) in enumerate(stores):
                    for name, store in ((f"maps_{k}", mm), (f"confidence_{k}", cm)):
                        with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                            store.write_npy(f, info.frames)
                    with z.open(f"marker_size_{k}.npy", "w") as f:
                        np.lib.format.write_array(f, np.array(sizes[k]))
                with z.open("stride.npy", "w") as f:
                    np.lib.format.write_array(f, np.array(stride))
    return RunSummary(len(tracks[0]), [sum(t.visible for t in tr) for tr in tracks])


def save_track_image(image: np.ndarray, markers: Sequence[np.ndarray], matcher, output: str | os.PathLike,
                     meta: dict, names: Sequence[str] | None = None, csv: str | os.PathLike | None = None,
                     maps: str | os.PathLike | None = None, stride: int = 8, overwrite: bool = False,
                     inputs: tuple = (), debug: str | os.PathLike | None = None) -> RunSummary:
    """track on one photo: the same files as ``save_track``, with one frame (the debug view a
    picture)."""
    if stride < 1:
        raise ValueError(f"the maps' stride must be at least 1, not {stride}")
    names = list(names or [f"marker {k}" for k in range(len(markers))])
    states = [MarkerTracker(matcher, m, 1.0).update(image) for m in markers]
    tracks = [[_record(s, 1.0, m.shape[:2])] for s, m in zip(states, markers)]
    with output_group():     # all the files land together, or none
        _write_track_image(image, markers, states, tracks, output, meta, names, csv, maps, stride,
                           overwrite, inputs, debug)
    return RunSummary(1, [int(s.visible) for s in states])


def _write_track_image(image, markers, states, tracks, output, meta, names, csv, maps, stride,
                       overwrite, inputs, debug) -> None:
    from nm_core.images import save_image
    from nm_core.outputs import atomic_output

    sizes = _write_tracks(output, csv, meta, names, markers, tracks, inputs, overwrite)
    if maps:
        arrays = {"stride": np.array(stride)}
        for k, (s, m) in enumerate(zip(states, markers)):
            grid, conf = _map_sample(s, m.shape[:2], stride)
            arrays[f"maps_{k}"], arrays[f"confidence_{k}"] = grid[None], conf[None]
            arrays[f"marker_size_{k}"] = np.array(sizes[k])
        with atomic_output(maps, inputs=inputs, overwrite=overwrite) as t, open(t, "wb") as f:
            np.savez(f, **arrays)
    if debug:
        view = image
        for k, (s, m) in enumerate(zip(states, markers)):
            view = debug_frame(view, s, m.shape[:2], row=k)
        with atomic_output(debug, inputs=inputs, overwrite=overwrite) as t:
            save_image(t, view)


def _debug_writer(debug, info, inputs, overwrite, crf):
    """An atomic_video for the debug view, or a null context when none is asked for."""
    if debug is None:
        return contextlib.nullcontext(None)
    return atomic_video(debug, info, inputs=inputs, overwrite=overwrite, crf=crf)


def insert_ad(video: str | os.PathLike, markers: Sequence[np.ndarray], ads: Sequence[np.ndarray],
              output: str | os.PathLike, matcher, fit: str = "stretch", planar: bool = False,
              relight: bool = True, occlusion: bool = True, motion_blur: bool = True, grain: bool = False,
              crf: int = 18, overwrite: bool = False,
              config: TrackerConfig = TrackerConfig(), progress: bool = True,
              inputs: tuple = (), debug: str | os.PathLike | None = None) -> RunSummary:
    """Replace each marker by its ad in every frame where it is visible (markers and ads in
    pairs, each marker with its own tracker); other frames pass through untouched. The
    output keeps the size, rate, frame count and audio of the input.
    relight: the ad takes the marker's light; occlusion: what covers the marker stays in
    front; motion_blur: the ad blurs as the marker does; grain: the frame's noise is added to
    the ad. debug: also write the debug view (see composite.debug_frame) to this video."""
    if len(markers) != len(ads) or not markers:
        raise ValueError(f"give one ad per marker ({len(markers)} markers, {len(ads)} ads)")
    info = probe(video)
    layers = [fit_ad(ad, *m.shape[:2], fit) for m, ad in zip(markers, ads)]
    # composited through the map and homography: the corners measured on the outline are
    # for track files only, and would cost every bent frame a few ms here
    trackers = [MarkerTracker(matcher, m, info.fps, replace(config, outline=False)) for m in markers]
    occs = [OcclusionMatte(m.shape[:2], grey=is_grey(m)) if occlusion else None for m in markers]
    seen, n = [0] * len(markers), 0
    last: list[TrackState | None] = [None] * len(markers)
    ins = (video, *inputs)
    with output_group(), atomic_video(output, info, inputs=ins, overwrite=overwrite, crf=crf) as w, \
            _debug_writer(debug, info, ins, overwrite, crf) as dbg:
        frames = tqdm(read_frames(video), total=info.frames, desc="insert-ad", unit="frame", disable=not progress)
        for frame, states in track_many(((f, f) for f in frames), trackers, config):
            n += 1
            out, view = frame, frame
            for k, s in enumerate(states):
                seen[k] += s.visible
                mv = marker_motion(last[k], s, markers[k].shape[:2]) if motion_blur else None
                last[k] = s
                out = composite(out, layers[k], s, planar, marker=markers[k], relight=relight,
                                occlusion=occs[k], motion=mv, grain=grain)
                if dbg is not None:
                    view = debug_frame(view, s, markers[k].shape[:2], planar, occs[k], row=k)
            w.write(out)
            if dbg is not None:
                dbg.write(view)
    return RunSummary(n, seen)


def insert_ad_image(image: np.ndarray, markers: Sequence[np.ndarray], ads: Sequence[np.ndarray], matcher,
                    fit: str = "stretch", planar: bool = False, relight: bool = True,
                    occlusion: bool = True, grain: bool = False,
                    debug: bool = False) -> tuple[np.ndarray, list[TrackState], np.ndarray | None]:
    """insert-ad on one photo: ``(the photo with the ads, each marker's state in it, the
    debug view or None unless ``debug``)``."""
    if len(markers) != len(ads) or not markers:
        raise ValueError(f"give one ad per marker ({len(markers)} markers, {len(ads)} ads)")
    out, view, states = image, image if debug else None, []
    for marker, ad in zip(markers, ads):
        s = MarkerTracker(matcher, marker, 1.0).update(image)
        occ = OcclusionMatte(marker.shape[:2], grey=is_grey(marker), still=True) if occlusion else None
        out = composite(out, fit_ad(ad, *marker.shape[:2], fit), s, planar, marker=marker,
                        relight=relight, occlusion=occ, grain=grain)
        if debug:
            view = debug_frame(view, s, marker.shape[:2], planar, occ, row=len(states))
        states.append(s)
    return out, states, view


def edit_layer(edit: np.ndarray, keyframe: np.ndarray, edit_alpha: np.ndarray | None = None,
               threshold: int = 12, name: str | os.PathLike | None = None,
               noise_sigma: float = 3.0, noise_level: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """What the user drew on the keyframe: ``(rgb (H, W, 3), alpha (H, W) float32)``.

    With an RGBA layer its alpha is used; otherwise the pixels that differ from the keyframe
    by more than ``threshold`` (any channel, lightly smoothed), near a change that survives a low-pass of
    the difference: codec noise (a JPEG of the keyframe, its subsampled colour) is small,
    high-frequency and everywhere, and averages out under a Gaussian of ``noise_sigma``
    px, where a drawn edit, coherent, stays above ``noise_level``. Cleaned of specks and
    feathered. ``name`` (the edit's file) is for the messages.
    """
    who = f"{name}: " if name else ""
    if edit.shape != keyframe.shape:
        raise ValueError(f"{who}the edit is {edit.shape[1]}x{edit.shape[0]} but the keyframe is "
                         f"{keyframe.shape[1]}x{keyframe.shape[0]}")
    if edit_alpha is not None:
        return edit, edit_alpha.astype(np.float32)
    signed = edit.astype(np.float32) - keyframe.astype(np.float32)
    coherent = np.abs(cv2.GaussianBlur(signed, (0, 0), noise_sigma)).max(-1) > noise_level
    near = cv2.dilate(coherent.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    # the edit's own outline, lightly smoothed: the codec's specks beside it fall below
    diff = (np.abs(cv2.GaussianBlur(signed, (0, 0), 1.0)).max(-1) > threshold) & near.astype(bool)
    mask = cv2.morphologyEx(diff.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    if not mask.any():
        noise = " beyond compression noise" if (np.abs(signed).max(-1) > threshold).any() else ""
        raise ValueError(f"{who}the edit does not change the keyframe{noise} (nothing to propagate)")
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


def propagate(video: str | os.PathLike, edits: Sequence[tuple[np.ndarray, np.ndarray | None]],
              output: str | os.PathLike, matcher, keyframe: int = 0,
              regions: Sequence[tuple[int, int, int, int] | None] | None = None, planar: bool = False,
              relight: bool = True, occlusion: bool = True, motion_blur: bool = True, grain: bool = False,
              crf: int = 18, overwrite: bool = False, config: TrackerConfig = TrackerConfig(),
              progress: bool = True, inputs: tuple = (),
              debug: str | os.PathLike | None = None) -> RunSummary:
    """Carry edits drawn on frame ``keyframe`` to every other frame, following the surface.

    edits: ``(rgb, alpha)`` pairs, each the edited keyframe (alpha None: what changed is the
    edit) or an RGBA layer of the frame's size; each is tracked on its own surface, the
    ``regions`` (``x, y, w, h``; None: around the edit). The edit darkens and takes colour
    casts as the surface under it does (``relight``), and stays behind what covers the
    surface (``occlusion``), both measured against the keyframe. Tracking runs forward from
    the keyframe and backward from it. The backward pass reads its frames from a temporary
    file on disk, never from memory, then the output is encoded in order in a second
    decoding pass.
    """
    info = probe(video)
    if not 0 <= keyframe < info.frames:
        raise VideoError(f"{video}: keyframe {keyframe} is outside its {info.frames} frames")
    tracking = replace(config, outline=False)     # no outline corners: see insert_ad
    regions = list(regions or [None] * len(edits))
    if len(regions) != len(edits) or not edits:
        raise ValueError(f"give one region per edit, or none ({len(edits)} edits, {len(regions)} regions)")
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
        markers, layers, places = [], [], []
        for k, ((edit, edit_alpha), region) in enumerate(zip(edits, regions)):
            name = inputs[k] if k < len(inputs) else f"edit {k}"
            rgb, alpha = edit_layer(edit, key, edit_alpha, name=name)
            if not (alpha > 0.05).any():
                raise ValueError(f"{name}: the edit's layer is transparent everywhere (nothing to propagate)")
            x, y, w, h = region or default_region(alpha)
            if w < 8 or h < 8 or x < 0 or y < 0 or x + w > W or y + h > H:
                raise ValueError(f"region {x},{y},{w},{h} is not inside the {W}x{H} frame")
            markers.append(np.ascontiguousarray(key[y:y + h, x:x + w]))
            layers.append(Layer(np.ascontiguousarray(rgb[y:y + h, x:x + w]),
                                np.ascontiguousarray(alpha[y:y + h, x:x + w])))
            places.append(np.array([[1.0, 0, x], [0, 1, y], [0, 0, 1]]))
        K = len(markers)
        bar = tqdm(total=info.frames + keyframe, desc="propagate", unit="frame", disable=not progress)
        # Backward: keyframe-1 .. 0, states kept on disk by their homography and map.
        back_states: dict[int, list[TrackState]] = {}
        if keyframe > 0:
            maps = [stack.enter_context(DiskArray(Path(tmp) / f"maps{k}.raw", (*m.shape[:2], 2), np.float32))
                    for k, m in enumerate(markers)]
            dense = np.zeros((keyframe, K), bool)
            trackers = [MarkerTracker(matcher, m, info.fps, tracking, shown=True) for m in markers]
            for t in trackers:
                t.update(key)
            items = ((i, before[i]) for i in range(keyframe - 1, -1, -1))
            for i, states in track_many(items, trackers, config):
                back_states[i] = []
                for k, s in enumerate(states):
                    dense[i, k] = s.map is not None
                    if dense[i, k]:
                        maps[k][i] = s.map
                    back_states[i].append(TrackState(i, None, None, s.homography, s.visible, s.alpha,
                                                     s.mean_confidence, s.reacquired))
                bar.update(1)
        # Forward, encoding every frame in order.
        trackers = [MarkerTracker(matcher, m, info.fps, tracking, shown=True) for m in markers]
        occs = [OcclusionMatte(m.shape[:2], grey=is_grey(m)) if occlusion else None for m in markers]
        seen, n = [0] * K, 0
        last: list[TrackState | None] = [None] * K
        ins = (video, *inputs)
        with output_group(), atomic_video(output, info, inputs=ins, overwrite=overwrite, crf=crf) as wr, \
                _debug_writer(debug, info, ins, overwrite, crf) as dbg:
            frames = enumerate(read_frames(video))

            def back():  # already smoothed in their own pass
                if keyframe == 0:
                    return
                for i, frame in frames:
                    yield (i, frame), [TrackState(i, maps[k][i].copy() if dense[i, k] else None, None,
                                                  b.homography, b.visible, b.alpha, b.mean_confidence,
                                                  b.reacquired) for k, b in enumerate(back_states.pop(i))]
                    if i == keyframe - 1:
                        return

            forward = track_many(((f, f) for f in (fr for _, fr in frames)), trackers, config)
            forward = (((keyframe + j, frame), states) for j, (frame, states) in enumerate(forward))
            for (i, frame), states in itertools.chain(back(), forward):
                key_pass = i == keyframe   # the keyframe itself gets the edits exactly as drawn
                out, view = frame, frame
                for k, s in enumerate(states):
                    if key_pass:
                        s = TrackState(i, None, None, places[k], True, 1.0, 1.0, False)
                    seen[k] += s.visible
                    mv = marker_motion(last[k], s, markers[k].shape[:2]) if motion_blur else None
                    last[k] = s
                    out = composite(out, layers[k], s, planar or key_pass, marker=markers[k],
                                    relight=relight and not key_pass,
                                    occlusion=None if key_pass else occs[k],
                                    motion=None if key_pass else mv, grain=grain and not key_pass)
                    if dbg is not None:
                        view = debug_frame(view, s, markers[k].shape[:2], planar or key_pass,
                                           None if key_pass else occs[k], row=k)
                wr.write(out)
                if dbg is not None:
                    dbg.write(view)
                n += 1
                bar.update(1)
        bar.close()
    return RunSummary(n, seen)
