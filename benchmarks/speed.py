"""Frames per second of each markeredit command at 640x480 and 1280x720 (and 640x480 with the
poster bending, where the dense path runs), beside the floor: ffmpeg alone decoding and
re-encoding the same video; each command one step after another (--jobs 1) and as concurrent
stages (--jobs N, default the machine's cores), with the ratio between them. Then where the
time goes, per step. With ``--baseline DIR`` (a checkout of another version, e.g. made by
``git worktree add DIR <commit>``) each command is also run with that checkout's code, in the
same run, and the ratio of the two printed.

    python benchmarks/speed.py [--frames 60] [--method sift-h+flow] [--jobs N] [--out data/speed]
                               [--baseline DIR]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import imageio_ffmpeg
import numpy as np

import nm_core
from markeredit.composite import fit_ad
from markeredit.render import Renderer, Surface
from markeredit.tracker import MarkerTracker
from markeredit.video import VideoWriter, read_frames
from nm_core.synth.flyingmarkers import render
from nm_core.synth.pool import _skimage_photos
from nm_core.synth.posters import make_poster
from nm_core.synth.warps import TPS, Warp


def make_video(path: Path, w: int, h: int, n: int, bent: bool = False) -> np.ndarray:
    """A poster drifting over a photo (bent in and out when ``bent``); returns the poster."""
    photos = _skimage_photos("test")
    poster = make_poster(np.random.default_rng(3), 300, 400, list(photos))
    bg = cv2.resize(photos[2], (w, h), interpolation=cv2.INTER_CUBIC)
    wr = VideoWriter(path, w, h, 30, crf=12)
    src = np.float32([[-0.5, -0.5], [399.5, -0.5], [399.5, 299.5], [-0.5, 299.5]])
    for i in range(n):
        s = 0.5 * h / 300 * (1 + 0.1 * np.sin(i / 9))
        dst = (src - [200, 150]) * s + [w / 2 + 0.15 * w * np.sin(i / 15), h / 2]
        Hm = cv2.getPerspectiveTransform(src, dst.astype(np.float32)).astype(np.float64)
        bend = None
        if bent:   # the middle column bulges, as in the video benchmark's bending variant
            g = np.linspace(-1, 1, 3)
            src3 = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
            dst3 = src3.copy()
            dst3[[1, 4, 7], 0] += 0.12 * np.sin(i / 6)
            bend = TPS.fit(src3, dst3)
        img, _ = render(poster, bg, Warp(Hm, (300, 400), bend, "tps"))
        wr.write(img)
    wr.close()
    return poster


def timed(cmd: list[str], code: Path | None = None) -> float:
    """Seconds ``cmd`` takes; ``code``: a checkout whose packages it runs instead of these (run
    from there: ``python -m`` looks in the working folder first)."""
    env = None if code is None else {**os.environ, "PYTHONPATH": str(code)}
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=code)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no message"])[-1]
        what = " ".join(Path(c).name for c in cmd[:4])
        sys.exit(f"speed.py: {what} ... failed{f' with {code}' if code else ''}: {last}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--method", default="sift-h+flow")
    ap.add_argument("--out", default="data/speed")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 2, help="threads of the staged runs")
    ap.add_argument("--baseline", help="a checkout of another version: each command is also timed with its code")
    a = ap.parse_args()
    base = None
    if a.baseline:
        base = Path(a.baseline).resolve()
        if not (base / "markeredit" / "__init__.py").is_file():
            sys.exit(f"speed.py: {a.baseline}: not a markeredit checkout (no markeredit/__init__.py)")
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    ff = imageio_ffmpeg.get_ffmpeg_exe()
    me = [sys.executable, "-m", "markeredit"]
    print(f"{a.frames} frames, method {a.method}; fps (ratio to the ffmpeg floor); --jobs 1 / --jobs {a.jobs} "
          "(ratio of the two)")
    print("| size | ffmpeg decode + encode | track | insert-ad | propagate |")
    print("|---|---|---|---|---|")
    stages, against = {}, []
    for w, h, bent in ((640, 480, False), (1280, 720, False), (640, 480, True)):
        size = f"{w}x{h}" + (" bent" if bent else "")
        v = out / f"in_{w}x{h}{'_bent' if bent else ''}.mp4"
        poster = make_video(v, w, h, a.frames, bent)
        nm_core.save_image(out / "poster.png", poster)
        nm_core.save_image(out / "ad.png", _skimage_photos("test")[1])
        key = next(iter(read_frames(v))).copy()
        cv2.circle(key, (w // 2, h // 2), h // 12, (255, 0, 0), -1)
        nm_core.save_image(out / f"edit_{w}.png", key)
        floor = timed([ff, "-y", "-loglevel", "error", "-i", str(v), "-c:v", "libx264", "-crf", "18",
                       str(out / "floor.mp4")])
        common = ["--method", a.method, "--overwrite", "--quiet"]
        runs = {"track": ["track", str(v), "--marker", str(out / "poster.png"), "-o", str(out / "t.json")],
                "insert-ad": ["insert-ad", str(v), "--marker", str(out / "poster.png"), "--ad", str(out / "ad.png"),
                              "-o", str(out / "ins.mp4")],
                "propagate": ["propagate", str(v), "--marker", str(out / f"edit_{w}.png"), "-o", str(out / "prop.mp4")]}
        cells, vs = [], []
        for args in runs.values():
            one, staged = (timed(me + args + common + ["--jobs", str(j)]) for j in (1, a.jobs))
            cells.append(f"{a.frames / one:.1f} ({floor / one:.2f}) / {a.frames / staged:.1f} ({floor / staged:.2f})"
                         f" ({one / staged:.2f}x)")
            if base is not None:
                old = timed(me + args + common + ["--jobs", str(a.jobs)], base)
                vs.append(f"{a.frames / staged:.1f} / {a.frames / old:.1f} ({old / staged:.2f}x)")
        print(f"| {size} | {a.frames / floor:.1f} (1.00) | " + " | ".join(cells) + " |")
        against.append(f"| {size} | " + " | ".join(vs) + " |")
        # Where the time of insert-ad goes, stage by stage, in this process.
        m = nm_core.load_matcher(a.method)
        tracker = MarkerTracker(m, poster, 30)
        layer = fit_ad(_skimage_photos("test")[1], 300, 400, "stretch")
        t = dict.fromkeys(("decode", "match + track", "composite", "encode"), 0.0)
        wr = VideoWriter(out / "stage.mp4", w, h, 30)
        renderer = Renderer([Surface(poster, layer)])
        t0 = time.perf_counter()
        for frame in read_frames(v):
            t1 = time.perf_counter()
            t["decode"] += t1 - t0
            s = tracker.update(frame)
            t2 = time.perf_counter()
            t["match + track"] += t2 - t1
            # as insert-ad does by default: relit, occlusion matte, motion blur
            o = renderer.draw(frame, [s]).frame
            t3 = time.perf_counter()
            t["composite"] += t3 - t2
            wr.write(o)
            t0 = time.perf_counter()
            t["encode"] += t0 - t3
        wr.close()
        stages[size] = t
    if base is not None:
        print(f"\nagainst the baseline {base}, --jobs {a.jobs}: fps of this checkout / the baseline's (ratio)")
        print("| size | track | insert-ad | propagate |")
        print("|---|---|---|---|")
        print("\n".join(against))
    print("\nwhere insert-ad's time goes (ms per frame)")
    print("| size | " + " | ".join(next(iter(stages.values()))) + " |")
    print("|---|" + "---|" * len(next(iter(stages.values()))))
    for size, t in stages.items():
        print(f"| {size} | " + " | ".join(f"{1000 * v / a.frames:.1f}" for v in t.values()) + " |")


if __name__ == "__main__":
    main()
