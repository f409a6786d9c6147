"""Library entry points of markeredit: track, insert-ad and propagate, on a video or a photo.

Every video function streams: frames are decoded, processed and encoded one at a time. All of
a call's output files land together, or none (``nm_core.outputs.output_group``).
"""
from __future__ import annotations

import contextlib
import itertools
import logging
import os
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from nm_core.correspondence import Matcher
from nm_core.images import save_image
from nm_core.outputs import atomic_output, output_group

from .anchors import Anchor, Rectified, marker_from_corners
from .composite import Layer, fit_ad
from .debugview import debug_frame
from .edits import Edit, edit_box, edit_surfaces
from .handoff import ReportData, export_frame, open_exports
from .regioncheck import RegionCheck
from .report import write_report
from .options import RenderOptions, TrackFiles, RunOptions
from .render import Rendered, Renderer, Surface
from .stages import pipelined
from .track import FrameTrack, MapArchive, frame_record, tracks_to_csv, tracks_to_json
from .timeline import ClipTracker, Keys, frames_before
from .tracker import MarkerTracker, Tally, TrackerConfig, TrackState
from .video import VideoError, VideoInfo, atomic_video, probe, read_frames

log = logging.getLogger(__name__)


def frame_at(video: str | os.PathLike, index: int) -> np.ndarray:
    """Frame ``index`` of ``video`` ``(H, W, 3)`` uint8 RGB (decoding the frames before it)."""
    # closed here, not when collected: an interrupt while the decoder stops must land
    with contextlib.closing(read_frames(video)) as frames:
        frame = next(itertools.islice(frames, index, None), None)
    if frame is None:
        raise VideoError(f"{video}: could not decode frame {index}")
    return frame


def markers_from_corners(frame: np.ndarray, quads: Sequence[np.ndarray],
                         sizes: Sequence[tuple[int, int] | None] = ()) -> list[Rectified]:
    """Markers taken from a frame ``(H, W, 3)``: what it shows inside each quadrilateral of
    corners ``(4, 2)``, rectified (``anchors.marker_from_corners``; ``sizes``: each one's
    ``(w, h)``, None or missing for the size its sides give)."""
    sizes = list(sizes) + [None] * (len(quads) - len(sizes))
    return [marker_from_corners(frame, q, sz) for q, sz in zip(quads, sizes)]


@contextlib.contextmanager
def landing_with(pictures: Sequence[tuple[str | os.PathLike, np.ndarray]], run: RunOptions = RunOptions()):
    """A block whose outputs land together with these pictures (markers taken from corners,
    say), or, if it fails, none of them."""
    with output_group():
        for path, picture in pictures:
            with atomic_output(path, inputs=run.inputs, overwrite=run.overwrite) as t:
                save_image(t, picture)
        yield


@dataclass(frozen=True)
class RunSummary:
    """What a command did: frames processed and, per marker, what its track did (``Tally``)."""

    frames: int
    tallies: list[Tally]

    @property
    def visible(self) -> list[int]:
        """Per marker, the frames where it was seen."""
        return [t.seen for t in self.tallies]



def _write_tracks(files: TrackFiles, meta: dict, names: list[str], markers: Sequence[np.ndarray],
                  tracks: list[list[FrameTrack]], inputs: tuple, overwrite: bool) -> None:
    """The track file and the optional corner pins."""
    sizes = [[m.shape[1], m.shape[0]] for m in markers]
    with atomic_output(files.track, inputs=inputs, overwrite=overwrite) as t:
        t.write_text(tracks_to_json(meta, names, sizes, tracks))
    if files.csv:
        with atomic_output(files.csv, inputs=inputs, overwrite=overwrite) as t:
            t.write_text(tracks_to_csv(tracks))


def _video_out(path, info: VideoInfo, inputs: tuple, run: RunOptions):
    """An atomic_video for ``path``, or a null context when it is None."""
    if path is None:
        return contextlib.nullcontext(None)
    return atomic_video(path, info, inputs=inputs, overwrite=run.overwrite, crf=run.crf)


class _Bar(tqdm):
    """tqdm's bar that also reports to ``RunOptions.on_progress``."""

    def __init__(self, *args, hook=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.hook, self.done = hook, 0

    def update(self, n=1):
        self.done += n
        if self.hook is not None:
            self.hook(self.done, self.total)
        return super().update(n)


def _bar(info: VideoInfo, desc: str, run: RunOptions, total: int | None = None) -> tqdm:
    return _Bar(total=info.frames if total is None else total, desc=desc, unit="frame",
                disable=not run.progress, hook=run.on_progress)


def _staged(source: Iterator, steps: list, run: RunOptions) -> Iterator:
    """The steps over the source, as concurrent stages (``stages.pipelined``) when the run
    has threads for them, else one after another: the same items either way."""
    if run.threads >= 2:
        return pipelined(source, steps)
    for step in steps:
        source = step(source)
    return source


def _check_keys(video, info: VideoInfo, keys: Keys) -> None:
    if not 0 <= keys.keyframe < info.frames:
        raise VideoError(f"{video}: keyframe {keys.keyframe} is outside its {info.frames} frames")
    for fixes in keys.fixes:
        for i in fixes:
            if not 0 <= i < info.frames:
                raise VideoError(f"{video}: the fix at frame {i} is outside its {info.frames} frames")


def _clip(video, info: VideoInfo, markers: Sequence[np.ndarray], matcher: Matcher, config: TrackerConfig,
          keys: Keys, folder: Path, stack: contextlib.ExitStack, bar: tqdm, shown: bool = False,
          decoded: tuple | None = None, on_back=lambda i, states: None) -> ClipTracker:
    """The whole clip's tracker, its backward pass from the keyframe done (``bar`` counting
    its frames, ``on_back(index, states)`` called with each): its ``step`` is the tracking
    step, frames in, ``(frame, [each marker's smoothed state])`` out, in order. decoded:
    ``timeline.frames_before``'s answer, where the caller has it already."""
    clip = ClipTracker(markers, matcher, info.fps, folder, config, keys, shown=shown)
    stack.callback(clip.close)

    def back(i: int, states: list[TrackState]) -> None:
        bar.update(1)
        on_back(i, states)

    if keys.keyframe:
        key, before = decoded or frames_before(video, keys.keyframe, folder, stack)
        clip.backward(key, before, back)
    return clip


def _write_rendered(items: Iterator[tuple[list[TrackState], Rendered]], out, dbg, ex, bar: tqdm,
                    markers: Sequence[np.ndarray], fps: float) -> None:
    """The end of insert-ad's and propagate's stages: each rendered frame encoded, its debug
    view and exports written."""
    for i, (states, r) in enumerate(items):
        out.write(r.frame)
        if dbg is not None:
            dbg.write(r.view)
        if ex is not None:
            export_frame(ex, i, [frame_record(s, fps, m.shape[:2]) for s, m in zip(states, markers)], r.drawn,
                         r.frame.shape[:2])
        bar.update(1)


def track_states(video: str | os.PathLike, markers: Sequence[np.ndarray], matcher: Matcher,
                 config: TrackerConfig = TrackerConfig(), progress: bool = False, keys: Keys = Keys(),
                 on_back=lambda i, states: None) -> Iterator[list[TrackState]]:
    """Yield, for every frame of ``video`` in order, each marker's state (one frame in memory at
    a time). keys: as ``save_track``'s; the frames before the keyframe are tracked first,
    backward, ``on_back(index, states)`` called with each as it is found."""
    info = probe(video)
    _check_keys(video, info, keys)
    with tempfile.TemporaryDirectory(prefix="markeredit-") as tmp, contextlib.ExitStack() as stack:
        bar = stack.enter_context(tqdm(total=info.frames + keys.keyframe, desc="track", unit="frame",
                                       disable=not progress))
        clip = _clip(video, info, markers, matcher, config, keys, Path(tmp), stack, bar, on_back=on_back)
        frames = stack.enter_context(contextlib.closing(read_frames(video)))
        for _, states in clip.step(frames):
            bar.update(1)
            yield states


def track_video(video: str | os.PathLike, markers: Sequence[np.ndarray], matcher: Matcher,
                config: TrackerConfig = TrackerConfig(), progress: bool = False) -> Iterator[list[FrameTrack]]:
    """Yield, for every frame of ``video``, one FrameTrack per marker."""
    fps = probe(video).fps
    for states in track_states(video, markers, matcher, config, progress):
        yield [frame_record(s, fps, m.shape[:2]) for s, m in zip(states, markers)]


def save_track(video: str | os.PathLike, markers: Sequence[np.ndarray], matcher: Matcher, files: TrackFiles,
               meta: dict, names: Sequence[str] | None = None, config: TrackerConfig = TrackerConfig(),
               run: RunOptions = RunOptions(), keys: Keys = Keys()) -> RunSummary:
    """Track every marker through ``video`` and write ``files``: the track file (one track per
    marker) and, where asked, corner pins, the dense maps (``track.MapArchive``, kept on disk
    frame by frame so memory does not grow with the video), the debug view, the exports and
    the report. STMaps, mattes and the report measure each frame as insert-ad would draw it
    (``_measuring``), so an STMap warps an ad exactly as insert-ad places it. keys: where the
    track starts and what is placed by hand (``timeline.Keys``)."""
    info = probe(video)
    _check_keys(video, info, keys)
    names = list(names or [f"marker {k}" for k in range(len(markers))])
    ins = (video, *run.inputs)
    tracks: list[list[FrameTrack]] = [[] for _ in markers]
    with tempfile.TemporaryDirectory(prefix="markeredit-") as tmp, contextlib.ExitStack() as stack:
        stack.enter_context(output_group())
        dbg = stack.enter_context(_video_out(files.debug, info, ins, run))
        ex = stack.enter_context(open_exports(files.track, files.exports, info.fps, (info.height, info.width),
                                              markers, names, ins, run.overwrite, files.camera))
        maps = MapArchive(Path(tmp), [m.shape[:2] for m in markers], files.stride) if files.maps else None
        if maps is not None:
            stack.callback(maps.close)
        bar = stack.enter_context(_bar(info, "track", run, total=info.frames + keys.keyframe))
        measure = _measuring(markers, files, dbg is not None)
        report = ReportData([m.shape[:2] for m in markers]) if files.report else None
        track = _clip(video, info, markers, matcher, config, keys, Path(tmp), stack, bar).step

        def draw(items) -> Iterator[tuple[np.ndarray, list[TrackState], Rendered | None]]:
            for frame, states in items:
                yield frame, states, measure.draw(frame, states, stack=False) if measure is not None else None

        tallies = [Tally() for _ in markers]
        for i, (frame, states, measured) in enumerate(_staged(read_frames(video), [track, draw], run)):
            for t, s in zip(tallies, states):
                t.add(s)
            records = [frame_record(s, info.fps, m.shape[:2]) for s, m in zip(states, markers)]
            for k, rec in enumerate(records):
                tracks[k].append(rec)
            if maps is not None:
                maps.add(states)
            view = measured.view if measured is not None else _debug_view(frame, states, markers) if dbg else None
            if dbg is not None:
                dbg.write(view)
            if ex is not None:
                export_frame(ex, i, records, measured.drawn if measured else None, frame.shape[:2], states)
            if report is not None:
                report.add(i, records, measured.drawn, view)
            bar.update(1)
        _write_tracks(files, meta, names, markers, tracks, ins, run.overwrite)
        if maps is not None:
            with atomic_output(files.maps, inputs=ins, overwrite=run.overwrite) as t:
                maps.write(t)
        if report is not None:
            write_report(files.report, tracks, info.fps, (info.width, info.height),
                         [m.shape[1::-1] for m in markers], names, report.coverage, report.thumbnails(),
                         overwrite=run.overwrite, inputs=ins)
    return RunSummary(len(tracks[0]), tallies)


def _debug_view(frame: np.ndarray, states: Sequence[TrackState], markers: Sequence[np.ndarray]) -> np.ndarray:
    view = frame
    for k, (s, m) in enumerate(zip(states, markers)):
        view = debug_frame(view, s, m.shape[:2], row=k)
    return view


def _measuring(markers: Sequence[np.ndarray], files: TrackFiles, debug: bool, still: bool = False) -> Renderer | None:
    """Where the track's files need each frame's placement and matte: a renderer that draws
    each marker over itself as insert-ad would draw an ad (default options), to measure them.
    still: one photo (see ``Renderer``)."""
    if not files.measured:
        return None
    surfaces = [Surface(m, Layer(m, np.ones(m.shape[:2], np.float32))) for m in markers]
    return Renderer(surfaces, RenderOptions(), still=still, debug=debug or files.report is not None)


def _photo_states(image: np.ndarray, markers: Sequence[np.ndarray], matcher: Matcher,
                  placed: Sequence[np.ndarray | None]) -> list[TrackState]:
    placed = list(placed) + [None] * (len(markers) - len(placed))
    return [MarkerTracker(matcher, m, 1.0, placed={0: h} if h is not None else None).update(image)
            for m, h in zip(markers, placed)]


def save_track_image(image: np.ndarray, markers: Sequence[np.ndarray], matcher: Matcher, files: TrackFiles,
                     meta: dict, names: Sequence[str] | None = None,
                     run: RunOptions = RunOptions(), placed: Sequence[np.ndarray | None] = ()) -> RunSummary:
    """track on one photo: the same files as ``save_track``, with one frame (the debug view a
    picture). ``run.inputs`` should name the photo. placed: per marker, its marker->photo
    homography where known (corners given), else None (found by matching)."""
    names = list(names or [f"marker {k}" for k in range(len(markers))])
    states = _photo_states(image, markers, matcher, placed)
    tracks = [[frame_record(s, 1.0, m.shape[:2])] for s, m in zip(states, markers)]
    measure = _measuring(markers, files, files.debug is not None, still=True)
    measured = measure.draw(image, states, stack=False) if measure is not None else None
    with tempfile.TemporaryDirectory(prefix="markeredit-") as tmp, output_group(), \
            open_exports(files.track, files.exports, 1.0, image.shape[:2], markers, names, run.inputs,
                         run.overwrite, files.camera) as ex:
        if ex is not None:
            export_frame(ex, 0, [tr[0] for tr in tracks], measured.drawn if measured else None, image.shape[:2],
                         states)
        _write_tracks(files, meta, names, markers, tracks, run.inputs, run.overwrite)
        if files.maps:
            maps = MapArchive(Path(tmp), [m.shape[:2] for m in markers], files.stride)
            try:
                maps.add(states)
                with atomic_output(files.maps, inputs=run.inputs, overwrite=run.overwrite) as t:
                    maps.write(t)
            finally:
                maps.close()
        view = measured.view if measured is not None else _debug_view(image, states, markers)
        if files.debug:
            with atomic_output(files.debug, inputs=run.inputs, overwrite=run.overwrite) as t:
                save_image(t, view)
        if files.report:
            report = ReportData([m.shape[:2] for m in markers])
            report.add(0, [tr[0] for tr in tracks], measured.drawn, view)
            write_report(files.report, tracks, 1.0, image.shape[1::-1], [m.shape[1::-1] for m in markers],
                         names, report.coverage, report.thumbnails(), overwrite=run.overwrite,
                         inputs=run.inputs)
    return RunSummary(1, [Tally.of([s]) for s in states])


def _ad_surfaces(markers: Sequence[np.ndarray], ads: Sequence[np.ndarray], fit: str) -> list[Surface]:
    if len(markers) != len(ads) or not markers:
        raise ValueError(f"give one ad per marker ({len(markers)} markers, {len(ads)} ads)")
    return [Surface(m, fit_ad(ad, *m.shape[:2], fit)) for m, ad in zip(markers, ads)]


def _compositing(config: TrackerConfig) -> TrackerConfig:
    # composited through the map and homography: the corners measured on the outline are for
    # track files only, and would cost every bent frame a few ms
    return replace(config, outline=False)


def insert_ad(video: str | os.PathLike, markers: Sequence[np.ndarray], ads: Sequence[np.ndarray],
              output: str | os.PathLike, matcher: Matcher, fit: str = "stretch",
              render: RenderOptions = RenderOptions(), config: TrackerConfig = TrackerConfig(),
              run: RunOptions = RunOptions(), debug: str | os.PathLike | None = None,
              exports: Sequence[str] = (), keys: Keys = Keys()) -> RunSummary:
    """Replace each marker by its ad (``composite.fit_ad``'s ``fit``) in every frame where it
    is visible, markers and ads in pairs, each marker with its own tracker; other frames pass
    through untouched. The output keeps the size, rate, frame count and audio of the input.
    debug: also write the debug view (``debugview.debug_frame``) to this video. exports:
    formats for compositing apps (``exports.FORMATS``) of what was drawn, beside ``output``
    and named after it. keys: as ``save_track``'s."""
    surfaces = _ad_surfaces(markers, ads, fit)
    info = probe(video)
    _check_keys(video, info, keys)
    ins = (video, *run.inputs)
    renderer = Renderer(surfaces, render, debug=debug is not None)
    with tempfile.TemporaryDirectory(prefix="markeredit-") as tmp, contextlib.ExitStack() as stack, \
            output_group(), atomic_video(output, info, inputs=ins, overwrite=run.overwrite, crf=run.crf) as out, \
            _video_out(debug, info, ins, run) as dbg, \
            _bar(info, "insert-ad", run, total=info.frames + keys.keyframe) as bar, \
            open_exports(output, exports, info.fps, (info.height, info.width), markers, None, ins,
                         run.overwrite) as ex:
        track = _clip(video, info, markers, matcher, _compositing(config), keys, Path(tmp), stack, bar).step

        def draw(items) -> Iterator[tuple[list[TrackState], Rendered]]:
            for frame, states in items:
                yield states, renderer.draw(frame, states)

        _write_rendered(_staged(read_frames(video), [track, draw], run), out, dbg, ex, bar, markers, info.fps)
    return RunSummary(renderer.frames, renderer.tallies)


@dataclass(frozen=True)
class PhotoResult:
    """insert-ad on a photo: the photo with the ads ``(H, W, 3)``, each marker's state in it,
    and the debug view (None unless asked for)."""

    image: np.ndarray
    states: list[TrackState]
    view: np.ndarray | None


def insert_ad_image(image: np.ndarray, markers: Sequence[np.ndarray], ads: Sequence[np.ndarray],
                    matcher: Matcher, fit: str = "stretch", render: RenderOptions = RenderOptions(),
                    debug: bool = False, placed: Sequence[np.ndarray | None] = ()) -> PhotoResult:
    """insert-ad on one photo (``render.motion_blur`` does not apply: one photo has no motion).
    placed: as ``save_track_image``'s."""
    surfaces = _ad_surfaces(markers, ads, fit)
    states = _photo_states(image, markers, matcher, placed)
    r = Renderer(surfaces, render, still=True, debug=debug).draw(image, states)
    return PhotoResult(r.frame, states, r.view)


def save_insert_ad_image(image: np.ndarray, markers: Sequence[np.ndarray], ads: Sequence[np.ndarray],
                         output: str | os.PathLike, matcher: Matcher, fit: str = "stretch",
                         render: RenderOptions = RenderOptions(), debug: str | os.PathLike | None = None,
                         run: RunOptions = RunOptions(), placed: Sequence[np.ndarray | None] = ()) -> PhotoResult:
    """insert-ad on one photo, written to ``output`` (and the debug view to ``debug``), both
    landing together or neither. ``run.inputs`` should name the photo. placed: as
    ``save_track_image``'s."""
    r = insert_ad_image(image, markers, ads, matcher, fit, render, debug=debug is not None, placed=placed)
    with output_group():
        with atomic_output(output, inputs=run.inputs, overwrite=run.overwrite) as t:
            save_image(t, r.image)
        if debug is not None:
            with atomic_output(debug, inputs=run.inputs, overwrite=run.overwrite) as t:
                save_image(t, r.view)
    return r


def propagate(video: str | os.PathLike, edits: Sequence[Edit], output: str | os.PathLike, matcher: Matcher,
              keyframe: int = 0, render: RenderOptions = RenderOptions(), config: TrackerConfig = TrackerConfig(),
              run: RunOptions = RunOptions(), debug: str | os.PathLike | None = None,
              exports: Sequence[str] = (), fixes: Sequence[Sequence[Anchor]] = ()) -> RunSummary:
    """Carry edits drawn on frame ``keyframe`` to every other frame, following the surface.

    Each edit is tracked on its own surface (``edits.Edit.region`` or ``corners``). The edit
    darkens and takes colour casts as the surface under it does, and stays behind what covers
    it, both measured against the keyframe; on the keyframe itself it goes in exactly as drawn.
    Tracking runs backward from the keyframe, then forward from it while the output is
    encoded in order (``timeline.ClipTracker``). exports: as insert-ad's, for each edit's
    surface. fixes: per edit, the surface's corners in frames the user corrected (the
    corners of its ``region`` or ``corners`` there; ``timeline.Keys``).
    """
    info = probe(video)
    if not edits:
        raise ValueError("give at least one edit")
    _check_keys(video, info, Keys(keyframe, fixes=tuple({a.index: None for a in f} for f in fixes)))
    tracking = _compositing(config)
    ins = (video, *run.inputs)
    with tempfile.TemporaryDirectory(prefix="markeredit-") as tmp, contextlib.ExitStack() as stack:
        bar = stack.enter_context(_bar(info, "propagate", run, total=info.frames + keyframe))
        # the keyframe first, for the edits' surfaces: the backward pass needs their markers
        key, before = frames_before(video, keyframe, Path(tmp), stack)
        surfaces, places = edit_surfaces(edits, key)
        markers = [s.marker for s in surfaces]
        keys = Keys(keyframe, tuple(places), tuple({a.index: a.homography(m.shape[:2]) for a in f}
                                                   for f, m in zip(fixes, markers)))
        # a region the user did not give may hold more than the edit's surface: watched
        checks = [RegionCheck(s.marker, edit_box(s.layer.alpha)) if e.region is None and e.corners is None else None
                  for e, s in zip(edits, surfaces)]
        track = _clip(video, info, markers, matcher, tracking, keys, Path(tmp), stack, bar, shown=True,
                      decoded=(key, before)).step
        renderer = Renderer(surfaces, render, debug=debug is not None)
        with output_group(), atomic_video(output, info, inputs=ins, overwrite=run.overwrite, crf=run.crf) as out, \
                _video_out(debug, info, ins, run) as dbg, \
                open_exports(output, exports, info.fps, (info.height, info.width), markers, None, ins,
                             run.overwrite) as ex:
            def draw(items) -> Iterator[tuple[list[TrackState], Rendered]]:
                for i, (frame, states) in enumerate(items):
                    for check, s in zip(checks, states):
                        if check is not None and i != keyframe:
                            check.add(frame, s)
                    # on the keyframe the edit goes in exactly as drawn
                    yield states, renderer.draw(frame, states, exact=i == keyframe)

            _write_rendered(_staged(read_frames(video), [track, draw], run), out, dbg, ex, bar, markers, info.fps)
    for e, check, (x, y) in zip(edits, checks, ((p[0, 2], p[1, 2]) for p in places)):
        if check is not None and check.holds_more:
            h, w = check.detail.shape
            log.warning(f"{e.name or 'the edit'}: the surface it was tracked on (the edit's box grown, "
                        f"{x:.0f},{y:.0f},{w},{h}) holds more than the edit's own: in {check.apart} of "
                        f"{check.seen} frames part of it moved apart from the rest, and the edit may slide "
                        "with it; give the surface with --corners (or --region)")
    return RunSummary(renderer.frames, renderer.tallies)
