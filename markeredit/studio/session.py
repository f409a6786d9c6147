"""What the studio's page works on: one video, its frames, a track that runs in the background,
previews of insert-ad and propagate on one frame, and exports of the CLI's files.

Every long piece of work runs in a thread of its own (``Job``) that the page polls; one job
runs at a time, and a new track replaces a running one.
"""
from __future__ import annotations

import os
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np


from ..anchors import marker_from_corners
from ..composite import fit_ad
from ..options import RenderOptions, RunOptions, TrackFiles
from ..render import Renderer, Surface
from ..timeline import Keys
from ..tracker import TrackState
from ..video import probe, read_frames
from .project import Project

JPEG_QUALITY = 90
MAX_PICTURE_SIDE = 8192          # pixels: an uploaded picture larger than this is refused
EXPORTS = ("ae", "nuke", "stmap")


@dataclass
class Job:
    """A piece of work in the background: what it is, how far it got, and how it ended."""

    kind: str
    total: int
    done: int = 0
    finished: bool = False
    error: str | None = None
    files: list[str] = field(default_factory=list)
    cancelled: threading.Event = field(default_factory=threading.Event)
    track: dict[int, dict | None] = field(default_factory=dict)   # a track job's frames so far

    def view(self) -> dict:
        return {"kind": self.kind, "total": self.total, "done": self.done, "finished": self.finished,
                "error": self.error, "files": self.files}


class Cancelled(Exception):
    """Raised inside a job's thread when a newer job replaces it."""


class Exists(Exception):
    """An export would replace files: ``names``."""

    def __init__(self, names: list[str]):
        super().__init__(f"the export would replace {len(names)} files: {', '.join(names[:4])}"
                         + (" ..." if len(names) > 4 else ""))
        self.names = names


class Session:
    """The studio's state for one video (``project``, saved at ``project_path``)."""

    def __init__(self, video: Path, project_path: Path, scratch: Path, matcher_factory):
        """scratch: a temporary folder for the decoded frames; matcher_factory: the method's
        name -> a matcher (``nm_core.load_matcher``)."""
        self.video, self.project_path, self.scratch = video, project_path, scratch
        self.folder = project_path.parent
        self.info = probe(video)
        self.load_matcher = matcher_factory
        self.project = Project.load(project_path) if project_path.is_file() else \
            Project(video=os.path.relpath(video.resolve(), self.folder.resolve()))
        self.lock = threading.Lock()
        self.job: Job | None = None
        self.worker: threading.Thread | None = None
        self.track: dict[int, dict | None] = {}   # frame -> {"corners", "homography"}, None where lost
        self.marker: np.ndarray | None = None
        self.decoded = 0
        (scratch / "frames").mkdir()
        self.stop = threading.Event()
        self.decoder = threading.Thread(target=self._decode, daemon=True, name="studio-decode")
        self.decoder.start()

    # --- frames ---------------------------------------------------------------------------

    def _decode(self) -> None:
        """Every frame as a JPEG in the scratch folder, so that the page scrubs at once."""
        frames = read_frames(self.video)
        try:
            for i, f in enumerate(frames):
                if self.stop.is_set():
                    return
                ok, data = cv2.imencode(".jpg", f[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                path = self.scratch / "frames" / f"{i:06d}.jpg"
                path.with_suffix(".part").write_bytes(data.tobytes())
                path.with_suffix(".part").rename(path)
                self.decoded = i + 1
        finally:
            frames.close()

    def frame_jpeg(self, i: int) -> bytes | None:
        """Frame ``i`` as JPEG bytes, or None while it is not decoded yet; LookupError for a
        frame the video does not have."""
        if not 0 <= i < self.info.frames:
            raise LookupError(f"no frame {i}: the video has {self.info.frames}")
        path = self.scratch / "frames" / f"{i:06d}.jpg"
        return path.read_bytes() if path.is_file() else None

    def frame(self, i: int) -> np.ndarray | None:
        data = self.frame_jpeg(i)
        return None if data is None else cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]

    # --- the track ------------------------------------------------------------------------

    def _keys(self, marker_hw: tuple[int, int], placed: np.ndarray) -> Keys:
        fixes = {a.index: a.homography(marker_hw) for a in self.project.anchors()}
        return Keys.of(self.project.keyframe, [placed], [fixes] if fixes else [])

    def start_track(self, keyframe: int, corners, fixes: list[dict]) -> Job:
        """Track from ``corners`` in ``keyframe``, with ``fixes`` (``[{"frame", "corners"}]``),
        in the background; a running job is stopped first. Nothing changes when the request
        is refused."""
        from ..pipeline import frame_at, track_states

        project = Project(**{**self.project.__dict__, "keyframe": keyframe, "corners": corners, "fixes": fixes})
        project.check("the track")
        if project.corners is None:
            raise ValueError("place the marker's 4 corners on the keyframe first")
        if not keyframe < self.info.frames:
            raise ValueError(f"keyframe {keyframe} is outside the video's {self.info.frames} frames")
        for f in fixes:
            if not f["frame"] < self.info.frames:
                raise ValueError(f"the fix at frame {f['frame']} is outside the video's {self.info.frames} frames")
            if f["frame"] == keyframe:
                raise ValueError(f"frame {keyframe} is the keyframe: move its corners there instead of fixing it")
        taken = marker_from_corners(frame_at(self.video, keyframe), np.array(corners, np.float64))
        matcher = self.load_matcher(project.method)
        self.cancel()
        job = Job("track", self.info.frames)
        self.job, self.track, self.project, self.marker = job, job.track, project, taken.marker
        keys = self._keys(taken.marker.shape[:2], taken.homography)
        hm, wm = taken.marker.shape[:2]

        def record(i: int, states: list[TrackState]) -> None:
            if job.cancelled.is_set():
                raise Cancelled
            s = states[0]
            job.track[i] = None if not s.visible else {"corners": np.round(s.outer_corners((hm, wm)), 3).tolist(),
                                                       "homography": s.homography.tolist()}
            job.done += 1

        def work() -> None:
            states = track_states(self.video, [taken.marker], matcher, keys=keys, on_back=record)
            try:
                for i, st in enumerate(states):
                    if i not in job.track:
                        record(i, st)
            finally:
                states.close()

        return self._run(job, "studio-track", work)

    def _run(self, job: Job, name: str, work) -> Job:
        """``work()`` for ``job`` in a thread of its own: an error becomes the job's (the page
        shows it, the server goes on); a newer job's ``Cancelled`` ends it quietly."""
        def run() -> None:
            try:
                work()
            except Cancelled:
                pass
            except Exception as e:   # noqa: BLE001 - shown on the page, the server goes on
                job.error = str(e).splitlines()[0] if str(e) else type(e).__name__
            finally:
                job.finished = True

        self.worker = threading.Thread(target=run, daemon=True, name=name)
        self.worker.start()
        return job

    def cancel(self) -> None:
        """Stop a running job and wait for its thread."""
        if self.job is not None and not self.job.finished:
            self.job.cancelled.set()
        if self.worker is not None:
            self.worker.join(timeout=120)

    # --- pictures -------------------------------------------------------------------------

    def set_picture(self, kind: str, name: str, data: bytes) -> str:
        """An uploaded ad or edit: checked and saved in the project's folder; its file name."""
        picture = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
        if picture is None or picture.ndim not in (2, 3):
            raise ValueError(f"{name}: not a picture (PNG, JPEG, TIFF, BMP or WebP)")
        if max(picture.shape[:2]) > MAX_PICTURE_SIDE:
            raise ValueError(f"{name}: the picture is larger than {MAX_PICTURE_SIDE} pixels a side")
        if kind == "edit" and picture.shape[:2] != (self.info.height, self.info.width):
            raise ValueError(f"{name}: an edit must be the frame's size, {self.info.width}x{self.info.height}, "
                             f"not {picture.shape[1]}x{picture.shape[0]}")
        target = self.folder / f"{self.video.stem}.{kind}.png"
        ok, png = cv2.imencode(".png", picture)      # as decoded: the edit keeps its alpha
        part = target.with_name(f".{target.name}.part")
        part.write_bytes(png.tobytes())
        part.replace(target)
        setattr(self.project, kind, target.name)
        return target.name

    def _picture(self, kind: str) -> np.ndarray | None:
        from nm_core.images import load_layer

        name = getattr(self.project, kind)
        if name is None:
            return None
        rgb, alpha = load_layer(self.folder / name)
        return rgb if kind == "ad" else np.dstack([rgb, (alpha if alpha is not None else np.ones(rgb.shape[:2]))])

    def preview(self, kind: str, i: int) -> bytes:
        """Frame ``i`` with the ad in place of the marker (``insert``) or the edit carried to it
        (``propagate``), as the track puts them: JPEG bytes."""
        frame = self.frame(i)
        if frame is None:
            raise LookupError(f"frame {i} is not decoded yet")
        placed = self.track.get(i)
        if placed is None or self.marker is None:
            raise LookupError(f"frame {i} has no track: track first")
        H = np.array(placed["homography"])
        if kind == "insert":
            ad = self._picture("ad")
            if ad is None:
                raise LookupError("load an ad first")
            hm, wm = self.marker.shape[:2]
            surface = Surface(self.marker, fit_ad(ad, hm, wm, "stretch"))
            state = TrackState(i, homography=H, visible=True, alpha=1.0, mean_confidence=1.0)
            out = Renderer([surface], RenderOptions(occlusion=False, motion_blur=False), still=True).draw(frame, [state]).frame
        else:
            edit = self._picture("edit")
            key = self.track.get(self.project.keyframe)
            if edit is None or key is None:
                raise LookupError("load an edit of the keyframe first")
            # the edit moves as the marker's plane does from the keyframe to this frame
            M = H @ np.linalg.inv(np.array(key["homography"]))
            h, w = frame.shape[:2]
            rgba = cv2.warpPerspective(edit.astype(np.float32), M, (w, h), flags=cv2.INTER_LINEAR)
            key_frame = self.frame(self.project.keyframe)
            changed = np.abs(edit[..., :3].astype(np.float32) - key_frame.astype(np.float32)).max(-1) > 12
            a = cv2.warpPerspective((changed * edit[..., 3]).astype(np.float32), M, (w, h))[..., None]
            out = np.clip(frame * (1 - a) + rgba[..., :3] * a + 0.5, 0, 255).astype(np.uint8)
        ok, data = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        return data.tobytes()

    # --- exports --------------------------------------------------------------------------

    def start_export(self, replace: bool = False) -> Job:
        """The CLI's files of the current track in the project's folder, in the background:
        the track file, After Effects, Nuke and STMap exports, the report, and the insert-ad
        video when an ad is loaded. ``Exists`` unless ``replace`` where such files are there."""
        from ..pipeline import frame_at, insert_ad, save_track

        if self.marker is None or self.project.corners is None:
            raise ValueError("track first")
        if self.job is not None and not self.job.finished:
            raise ValueError("a job is running: wait for it to end")
        stem = self.video.stem
        there = [n for n in self._outputs() if n.startswith((f"{stem}.track", f"{stem}.report.", f"{stem}.insert."))]
        if there and not replace:
            raise Exists(there)
        track_file = self.folder / f"{stem}.track.json"
        ad = self._picture("ad")
        one = self.info.frames + self.project.keyframe      # a pass: the backward frames, then all
        taken = marker_from_corners(frame_at(self.video, self.project.keyframe), np.array(self.project.corners))
        keys = self._keys(taken.marker.shape[:2], taken.homography)
        matcher = self.load_matcher(self.project.method)
        # the job last: a request refused above leaves no job that never ends
        job = Job("export", one * (2 if ad is not None else 1))
        self.job = job
        base = job.done

        def progress(done: int, total: int) -> None:
            job.done = base + done

        def work() -> None:
            nonlocal base
            self.save_project()
            run_opts = RunOptions(overwrite=True, inputs=(self.video,), on_progress=progress)
            meta = {"video": str(self.video), "method": matcher.name, "fps": self.info.fps,
                    "size": [self.info.width, self.info.height], "keyframe": self.project.keyframe,
                    "corners": [self.project.corners], "fixes": self.project.fixes}
            files = TrackFiles(track_file, exports=EXPORTS, report=self.folder / f"{stem}.report.html")
            save_track(self.video, [taken.marker], matcher, files, meta, names=["corners"], run=run_opts,
                       keys=keys)
            job.files = self._outputs()
            if ad is not None:
                base = job.done
                insert_ad(self.video, [taken.marker], [ad], self.folder / f"{stem}.insert.mp4", matcher,
                          run=run_opts, keys=keys)
            job.files = self._outputs()
            job.done = job.total

        return self._run(job, "studio-export", work)

    def _outputs(self) -> list[str]:
        """The project's files in its folder (the video aside), an image sequence by its first."""
        names = sorted(p.name for p in self.folder.iterdir()
                       if p.name.startswith(f"{self.video.stem}.") and p.name != self.video.name
                       and p.is_file() and not p.is_symlink())
        return [n for n in names if not re.search(r"\.(?!0*1\.)\d{4,}\.\w+$", n)]

    def save_project(self) -> None:
        self.project.save(self.project_path)

    def close(self) -> None:
        """Stop the decoding and a running job, and wait for their threads: native code left
        running while the interpreter exits aborts it."""
        self.stop.set()
        self.cancel()
        self.decoder.join(timeout=30)
