"""insert-ad on N short clips: one `markeredit` process after another (a shell loop), then
`markeredit batch --jobs J`; the wall time of each and their ratio. The outputs of the two are
checked to be the same bytes. The CPU time of each and the cores it kept busy tell a busy
machine (fewer cores free than it has) from a batch that does not spread.

A single command already runs its stages concurrently (`--jobs`), so the shell loop keeps
most of the cores busy before the batch adds anything. The same loop with each command's
stages one after another (`insert-ad --jobs 1`) is timed too: it separates what the batch's
jobs in parallel gain from what one command's pipeline had already gained.

    python benchmarks/batch.py [--clips 6] [--frames 30] [--size 640x480] [--jobs 2] [--out data/batch_bench]
"""
from __future__ import annotations

import argparse
import csv
import filecmp
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from markeredit.video import VideoWriter
from nm_core.images import save_image
from nm_core.synth.posters import make_poster

SUPERSAMPLE = 4      # rendered at 4x and area-averaged, as a camera integrates light
TARGET = 0.6         # batch / sequential on two cores with two jobs at once


def film(path: Path, poster: np.ndarray, bg: np.ndarray, frames: int, seed: int) -> None:
    """The poster sliding over ``bg`` (each clip its own drift)."""
    h, w = bg.shape[:2]
    ph, pw = poster.shape[:2]
    up = np.diag([SUPERSAMPLE, SUPERSAMPLE, 1.0])
    rng = np.random.default_rng(seed)
    dx, dy = rng.uniform(-1, 1, 2) * (0.2 * w / frames)
    writer = VideoWriter(path, w, h, 30, crf=12)
    for t in range(frames):
        pose = np.array([[0.5 * w / pw, 0.02, 0.25 * w + dx * t], [-0.02, 0.5 * h / ph, 0.25 * h + dy * t], [0, 0, 1]])
        size = (SUPERSAMPLE * w, SUPERSAMPLE * h)
        warped = cv2.warpPerspective(poster, up @ pose, size).astype(np.float32)
        cover = cv2.warpPerspective(np.ones((ph, pw), np.float32), up @ pose, size)
        warped = cv2.resize(warped, (w, h), interpolation=cv2.INTER_AREA)
        a = cv2.resize(cover, (w, h), interpolation=cv2.INTER_AREA)[..., None]
        writer.write(np.clip(bg * (1 - a) + warped + 0.5, 0, 255).astype(np.uint8))
    writer.close()


def make_clips(folder: Path, n: int, frames: int, w: int, h: int) -> list[Path]:
    poster = make_poster(np.random.default_rng(0), h, w)
    save_image(folder / "poster.png", poster)
    save_image(folder / "ad.png", make_poster(np.random.default_rng(5), h, w))
    clips = []
    for i in range(n):
        bg = cv2.GaussianBlur(make_poster(np.random.default_rng(10 + i), h, w), (0, 0), 5)
        clips.append(folder / f"clip{i}.mp4")
        film(clips[-1], poster, bg, frames, seed=i)
    return clips


def children_cpu() -> float:
    """CPU seconds of the finished child processes (and theirs) so far."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(commands: list[list[str]]) -> tuple[float, float]:
    """Wall and CPU seconds of running the commands one after another."""
    t0, c0 = time.perf_counter(), children_cpu()
    for cmd in commands:
        subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0, children_cpu() - c0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=6)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--size", default="640x480")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", default="data/batch_bench")
    a = p.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    out = Path(a.out)
    shutil.rmtree(out, ignore_errors=True)
    for d in ("media", "sequential", "stages_in_turn", "batch/out"):
        (out / d).mkdir(parents=True)
    clips = make_clips(out / "media", a.clips, a.frames, w, h)
    media = (out / "media").resolve()
    me = [sys.executable, "-m", "markeredit"]

    def insert(clip: Path, dst: Path) -> list[str]:
        return ["insert-ad", str(clip.resolve()), "--marker", str(media / "poster.png"), "--ad",
                str(media / "ad.png"), "-o", str(dst), "--quiet"]

    load = os.getloadavg()[0]
    sequential, sequential_cpu = timed([[*me, *insert(c, (out / "sequential" / f"{c.stem}_ad.mp4").resolve())]
                                        for c in clips])
    in_turn, in_turn_cpu = timed([[*me, *insert(c, (out / "stages_in_turn" / f"{c.stem}_ad.mp4").resolve()), "--jobs", "1"]
                          for c in clips])

    jobs = out / "batch" / "jobs.csv"
    with jobs.open("w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["command", "video", "output", "marker", "ad"])
        for c in clips:
            wr.writerow(["insert-ad", c.resolve(), f"out/{c.stem}_ad.mp4", media / "poster.png", media / "ad.png"])
    batch, batch_cpu = timed([[*me, "batch", str(jobs), "--jobs", str(a.jobs), "--quiet"]])

    same = all(filecmp.cmp(out / "sequential" / f"{c.stem}_ad.mp4", out / d / f"{c.stem}_ad.mp4", shallow=False)
               for c in clips for d in ("batch/out", "stages_in_turn"))
    ratio = batch / sequential
    print(f"insert-ad on {a.clips} clips of {a.frames} frames at {w}x{h}, {os.cpu_count()} cores; load average "
          f"{load:.1f} before, {os.getloadavg()[0]:.1f} after\n")
    print("| run | wall s | s per clip | CPU s | cores busy |\n|---|---:|---:|---:|---:|")
    for name, wall, cpu in (("sequential (one markeredit process after another)", sequential, sequential_cpu),
                            ("sequential, stages one after another (insert-ad --jobs 1)", in_turn, in_turn_cpu),
                            (f"markeredit batch --jobs {a.jobs}", batch, batch_cpu)):
        print(f"| {name} | {wall:.1f} | {wall / a.clips:.2f} | {cpu:.1f} | {cpu / wall:.2f} |")
    print(f"\nbatch / sequential = {ratio:.2f} (target <= {TARGET}); batch / sequential with --jobs 1 = "
          f"{batch / in_turn:.2f}; outputs identical: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
