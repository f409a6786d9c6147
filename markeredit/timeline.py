"""A track over a whole clip, in frame order: both ways from a keyframe, re-anchored at fixes.

The track starts at the keyframe and runs backward to frame 0, then forward to the end. The
frames before the keyframe and their states wait on disk (``DiskArray``), so memory does not
grow with the clip, and every frame comes out in order.

Where the marker's placement is known, corners given by hand, the track takes it exactly. At
the keyframe it starts from it, both ways. At a fix (a frame the user corrected), the track is
re-locked from the fix for ``TrackerConfig.relock_frames`` frames each way and blended into the
track around it, with a weight that falls smoothly from 1 at the fix to 0 at the window's end:
no jump where the re-locked track meets the rest, and no frame further from every fix changes.
"""
from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from nm_core.correspondence import Matcher
from nm_core.geometry import apply_homography, marker_corners

from .diskarray import DiskArray
from .tracker import MarkerTracker, TrackerConfig, TrackState, smoother, track_many
from .video import VideoError, read_frames


@dataclass(frozen=True)
class Keys:
    """Where a track is anchored. keyframe: the frame it starts from; placed: per marker, its
    marker->frame homography ``(3, 3)`` there when known, else None (found by matching);
    fixes: per marker, frame index -> its homography in the frames the user corrected."""

    keyframe: int = 0
    placed: tuple[np.ndarray | None, ...] = ()
    fixes: tuple[dict[int, np.ndarray], ...] = ()

    @staticmethod
    def of(keyframe: int = 0, placed: Sequence[np.ndarray | None] = (),
           fixes: Sequence[dict[int, np.ndarray]] = ()) -> "Keys":
        """Keys from their parts, a fix at the keyframe taken as the placement there."""
        placed = list(placed) + [None] * (len(fixes) - len(placed))
        fixes = [dict(f) for f in fixes]
        for k, f in enumerate(fixes):
            if keyframe in f:
                placed[k] = f.pop(keyframe)
        return Keys(keyframe, tuple(placed), tuple(fixes))

    def placed_at(self, k: int) -> np.ndarray | None:
        return self.placed[k] if k < len(self.placed) else None

    def fixes_of(self, k: int) -> dict[int, np.ndarray]:
        return self.fixes[k] if k < len(self.fixes) else {}

    @property
    def fixed(self) -> bool:
        return any(self.fixes)


def frames_before(video, keyframe: int, folder: Path, stack: contextlib.ExitStack
                  ) -> tuple[np.ndarray, DiskArray | None]:
    """Decode ``video`` up to frame ``keyframe``: that frame ``(H, W, 3)``, and the frames
    before it in a ``DiskArray`` in ``folder`` (None when there are none), closed with
    ``stack``."""
    key, before = None, None
    # closed here, not when collected: an interrupt while the decoder stops must land
    with contextlib.closing(read_frames(video)) as frames:
        for i, frame in enumerate(frames):
            if i == keyframe:
                key = frame.copy()
                break
            if before is None:
                before = stack.enter_context(DiskArray(folder / "before.raw", frame.shape, np.uint8))
            before[i] = frame
    if key is None:
        raise VideoError(f"{video}: could not decode frame {keyframe}")
    return key, before


class StateStore:
    """Track states of frames ``0 .. frames-1``: dense maps and confidences on disk, the rest
    in memory."""

    def __init__(self, folder: Path, marker_hws: Sequence[tuple[int, int]], frames: int, name: str):
        self.maps = [DiskArray(folder / f"{name}-map{k}.raw", (*hw, 2), np.float32) for k, hw in enumerate(marker_hws)]
        self.confs = [DiskArray(folder / f"{name}-conf{k}.raw", hw, np.float32) for k, hw in enumerate(marker_hws)]
        self.rest: list[list[TrackState] | None] = [None] * frames

    def __setitem__(self, i: int, states: Sequence[TrackState]) -> None:
        for k, s in enumerate(states):
            if s.map is not None:
                self.maps[k][i] = s.map
            if s.confidence is not None:
                self.confs[k][i] = s.confidence
        self.rest[i] = [replace(s, map=() if s.map is not None else None,
                                confidence=() if s.confidence is not None else None) for s in states]

    def __getitem__(self, i: int) -> list[TrackState]:
        return [replace(s, map=None if s.map is None else self.maps[k][i].copy(),
                        confidence=None if s.confidence is None else self.confs[k][i].copy())
                for k, s in enumerate(self.rest[i])]

    def close(self) -> None:
        for a in (*self.maps, *self.confs):
            a.close()


class ClipTracker:
    """Several markers through a whole video, both ways from ``keys.keyframe``.

    ``backward`` runs first: it tracks back from the keyframe to frame 0 over the frames
    before it, kept on disk (``frames_before``). ``step`` then takes the video's
    frames from frame 0 and yields ``(frame, [each marker's state])`` for every one, in order:
    the frames before the keyframe with their stored states, the rest tracked as they come.
    """

    def __init__(self, markers: Sequence[np.ndarray], matcher: Matcher, fps: float, folder: Path,
                 config: TrackerConfig = TrackerConfig(), keys: Keys = Keys(), shown: bool = False):
        self.markers, self.matcher, self.fps, self.cfg, self.keys = list(markers), matcher, fps, config, keys
        self.shown, self.folder = shown, folder
        self.store: StateStore | None = None
        self.stack = contextlib.ExitStack()

    def _trackers(self, start: int, step: int) -> list[MarkerTracker]:
        k0 = self.keys.keyframe
        return [MarkerTracker(self.matcher, m, self.fps, self.cfg, shown=self.shown, start=start, step=step,
                              placed={k0: self.keys.placed_at(k)} if self.keys.placed_at(k) is not None else None)
                for k, m in enumerate(self.markers)]

    def backward(self, key: np.ndarray, before: DiskArray | None, on_frame=lambda i, states: None) -> None:
        """Track from the keyframe ``key`` back to frame 0 over ``before`` (``frames_before``),
        calling ``on_frame(index, states)`` with each frame's states as they are found."""
        k0 = self.keys.keyframe
        if not k0:
            return
        self.store = StateStore(self.folder, [m.shape[:2] for m in self.markers], k0, "before")
        self.stack.callback(self.store.close)
        # the keyframe goes in first, as the others' past; its own state is the forward pass's
        frames = itertools.chain([(k0, key)], ((i, before[i]) for i in range(k0 - 1, -1, -1)))
        for i, states in track_many(frames, self._trackers(k0, -1), self.cfg):
            if i != k0:
                self.store[i] = states
                on_frame(i, states)

    def step(self, frames: Iterator[np.ndarray]) -> Iterator[tuple[np.ndarray, list[TrackState]]]:
        """Every frame of the video from frame 0, with each marker's state, in order."""
        k0 = self.keys.keyframe
        if k0 and self.store is None:
            raise RuntimeError("ClipTracker.backward must run before step")

        def base() -> Iterator[tuple[np.ndarray, list[TrackState]]]:
            for i, frame in enumerate(itertools.islice(frames, k0)):
                yield frame, self.store[i]
            yield from track_many(((f, f) for f in frames), self._trackers(k0, 1), self.cfg)

        if not self.keys.fixed:
            return base()
        return relocked(base(), self.markers, self.matcher, self.fps, self.cfg, self.keys)

    def close(self) -> None:
        self.stack.close()


def relock_weight(distance: int, window: int) -> float:
    """How much of a fix's re-locked track a frame ``distance`` frames from it takes: 1 at the
    fix, falling as a half cosine to 0 at ``window`` frames and beyond."""
    if distance >= window:
        return 0.0
    return 0.5 * (1.0 + np.cos(np.pi * distance / window))


def _blend(picks: list[tuple[float, TrackState]], base: TrackState, marker_hw: tuple[int, int]) -> TrackState:
    """One state from several of the same frame, weighted: their corners averaged, the map of
    the heaviest moved with its homography onto the average. The frame's own state ``base``
    where none of them sees the marker."""
    picks = [(w, s) for w, s in picks if w > 0 and s.visible]
    if len(picks) <= 1:
        return picks[0][1] if picks else base
    total = sum(w for w, _ in picks)
    best = max(picks, key=lambda p: p[0])[1]

    def mean(f) -> np.ndarray:
        return sum(w * f(s) for w, s in picks) / total

    Hc = mean(lambda s: marker_corners(s.homography, *marker_hw))
    D = cv2.getPerspectiveTransform(marker_corners(best.homography, *marker_hw).astype(np.float32),
                                    Hc.astype(np.float32))
    H = D @ best.homography
    corners = mean(lambda s: s.outer_corners(marker_hw))
    return replace(best, homography=H / H[2, 2],
                   map=None if best.map is None else apply_homography(D, best.map).astype(np.float32),
                   corners=corners, alpha=float(mean(lambda s: s.alpha)),
                   mean_confidence=float(mean(lambda s: s.mean_confidence)), exact=False)


def relocked(items: Iterator[tuple[np.ndarray, list[TrackState]]], markers: Sequence[np.ndarray],
             matcher: Matcher, fps: float, config: TrackerConfig, keys: Keys
             ) -> Iterator[tuple[np.ndarray, list[TrackState]]]:
    """``items``, every frame in order with each marker's state, re-anchored at ``keys.fixes``.

    For each fix, the marker is tracked from it forward and backward for ``relock_frames``
    frames (never past the next fix or the placed keyframe), each re-locked run smoothed with
    the fix in it, and every frame in the window takes ``relock_weight`` of it, over the
    window or the gap to that next anchor if it is nearer, so that it reaches 0 there. Frames wait here only while a
    fix ahead may still reach them: at most ``relock_frames`` and the smoothing's lag.
    """
    W = config.relock_frames
    fixes = [keys.fixes_of(k) for k in range(len(markers))]
    # a re-locked run stops at the next fix or at the keyframe's placement, both exact
    order = [sorted(set(f) | ({keys.keyframe} if keys.placed_at(k) is not None else set()))
             for k, f in enumerate(fixes)]
    fwd: list[dict[int, TrackState]] = [{} for _ in markers]     # re-locked forward from the last fix
    bwd: list[dict[int, TrackState]] = [{} for _ in markers]     # re-locked backward from the next fix
    running: list = [None] * len(markers)                         # (fix, tracker, smoother) forward
    pending: list[tuple[int, np.ndarray, list[TrackState]]] = []
    i = -1

    def fix_before(k: int, j: int) -> int | None:
        """The last anchor (fix or placed keyframe) of marker k at or before frame j."""
        at = [f for f in order[k] if f <= j]
        return at[-1] if at else None

    def fix_after(k: int, j: int) -> int | None:
        at = [f for f in order[k] if f > j]
        return at[0] if at else None

    def tracker(k: int, f: int, step: int) -> MarkerTracker:
        return MarkerTracker(matcher, markers[k], fps, config, shown=True, start=f, step=step)

    fixed: list[dict[int, TrackState]] = [{} for _ in markers]   # fix -> the state placed there

    def placed(k: int, f: int, b: TrackState) -> TrackState:
        """The marker at fix f: the fix's corners exactly; where the track saw a bend there
        (``b``, the frame's own state), that bend moved onto the fix's corners, so that the
        re-locked frames follow on from a bent surface, not a flat one."""
        hw = markers[k].shape[:2]
        target = marker_corners(fixes[k][f], *hw)
        if not b.visible or b.map is None:
            return TrackState.placed(f, fixes[k][f])
        D = cv2.getPerspectiveTransform(b.outer_corners(hw).astype(np.float32), target.astype(np.float32))
        H = D @ b.homography
        return TrackState(f, apply_homography(D, b.map).astype(np.float32), b.confidence, H / H[2, 2],
                          visible=True, alpha=1.0, mean_confidence=1.0, corners=target, exact=True)

    carry: list[dict[int, np.ndarray]] = [{} for _ in markers]   # fix -> its correction, marker pixels

    def correction(k: int, f: int, frame: np.ndarray) -> np.ndarray:
        """How far the fix puts the marker's corners from where the frame itself shows them,
        followed from the fix, in marker pixels (through the frame's homography): the user's
        correction of what the image says, carried into the re-locked frames around it so
        that they meet the fix without a jump. ``(4, 2)`` offsets of the outer corners."""
        probe = MarkerTracker(matcher, markers[k], fps, config, shown=True, start=f)
        probe.seed(fixed[k][f].homography, fixed[k][f].map)
        s = probe.update(frame)
        hw = markers[k].shape[:2]
        if not s.visible:
            return np.zeros((4, 2))
        back = np.linalg.inv(s.homography)
        return apply_homography(back, marker_corners(fixes[k][f], *hw)) - apply_homography(back, s.outer_corners(hw))

    def carried(k: int, f: int, s: TrackState, weight: float) -> TrackState:
        """A re-locked state moved by ``weight`` of fix f's correction."""
        if not s.visible or weight <= 0 or not np.abs(carry[k][f]).max() > 1e-6:
            return s
        hw = markers[k].shape[:2]
        now = s.outer_corners(hw)
        back = np.linalg.inv(s.homography)
        to = apply_homography(s.homography, apply_homography(back, now) + weight * carry[k][f])
        D = cv2.getPerspectiveTransform(now.astype(np.float32), to.astype(np.float32))
        H = D @ s.homography
        return replace(s, homography=H / H[2, 2], corners=to if s.corners is not None else None,
                       map=None if s.map is None else apply_homography(D, s.map).astype(np.float32))

    def finish(k: int) -> None:
        if running[k] is not None:
            for j, s in running[k][2].flush():
                fwd[k][j] = s
            running[k] = None

    def relocked_from(k: int, f: int | None) -> bool:
        return f is not None and f in fixes[k]

    def ready(j: int) -> bool:
        for k in range(len(markers)):
            if j in order[k]:
                continue
            p, n = fix_before(k, j), fix_after(k, j)
            if relocked_from(k, p) and j - p < W and j not in fwd[k]:
                return False
            if relocked_from(k, n) and n - j < W and i < n:
                return False
        return True

    def final(j: int, frame: np.ndarray, states: list[TrackState]) -> list[TrackState]:
        out = []
        for k, b in enumerate(states):
            if j in fixes[k]:
                out.append(fixed[k][j])
                continue
            if b.exact:           # the keyframe's placement
                out.append(b)
                continue
            p, n = fix_before(k, j), fix_after(k, j)
            # between two anchors nearer than the window, each fades out by the other
            span = min(W, n - p) if p is not None and n is not None else W
            wf = relock_weight(j - p, span) if relocked_from(k, p) else 0.0
            wb = relock_weight(n - j, span) if relocked_from(k, n) else 0.0
            if wf == 0.0 and wb == 0.0:
                out.append(b)
                continue
            picks = [((1 - wf) * (1 - wb), b)]
            if wf > 0:
                picks.append((wf, carried(k, p, fwd[k].pop(j), wf)))
            if wb > 0:
                picks.append((wb, carried(k, n, bwd[k].pop(j), wb)))
            out.append(_blend(picks, b, markers[k].shape[:2]))
        return out

    for frame, states in items:
        i += 1
        for k in range(len(markers)):
            if i in order[k]:
                finish(k)
            if i in fixes[k]:
                fixed[k][i] = placed(k, i, states[k])
                carry[k][i] = correction(k, i, frame)
                # backward from the fix, over the frames waiting here, never past the last fix
                p = fix_before(k, i - 1)
                stop = max(i - W + 1, p + 1 if p is not None else 0)
                back = [(j, fr) for j, fr, _ in reversed(pending) if j >= stop]
                t = tracker(k, i, -1)
                sm = smoother(t, config)
                for j, fr in [(i, frame), *back]:
                    for jj, s in sm.push(j, t.place(fixed[k][i]) if j == i else t.update(fr), fr):
                        if jj != i:
                            bwd[k][jj] = s
                for jj, s in sm.flush():
                    if jj != i:
                        bwd[k][jj] = s
                t = tracker(k, i, 1)
                running[k] = (i, t, smoother(t, config))
            if running[k] is not None:
                f, t, sm = running[k]
                if i - f < W:
                    for j, s in sm.push(i, t.place(fixed[k][f]) if i == f else t.update(frame), frame):
                        if j != f:
                            fwd[k][j] = s
                if i - f >= W - 1:
                    finish(k)
        pending.append((i, frame, states))
        while pending and ready(pending[0][0]):
            j, fr, st = pending.pop(0)
            yield fr, final(j, fr, st)
    for k in range(len(markers)):
        finish(k)
    i = 1 << 62   # the stream has ended: no fix is ahead
    while pending:
        j, fr, st = pending.pop(0)
        yield fr, final(j, fr, st)
