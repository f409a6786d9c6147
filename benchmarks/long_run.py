"""A long run: tens of thousands of low-resolution frames through `markeredit insert-ad`,
sampling the process's resident memory as it goes (it must stay flat) and keeping the
progress bar's last line (frames, rate and ETA).

    python benchmarks/long_run.py [--frames 20000] [--size 160x120] [--method sift-h]

Prints a table of RSS at 10%, 50% and 100% of the run and the progress bar's last line.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from markeredit.video import VideoWriter
from nm_core.images import save_image
from nm_core.synth.posters import make_poster


def make_video(path: Path, n: int, w: int, h: int, poster: np.ndarray) -> None:
    bg = cv2.GaussianBlur(make_poster(np.random.default_rng(9), h, w), (0, 0), 2)
    hm, wm = poster.shape[:2]
    s = 0.6 * min(w / wm, h / hm)
    out = VideoWriter(path, w, h, 30, crf=20)
    for i in range(n):
        M = np.array([[s, 0.02, w * (0.2 + 0.1 * np.sin(i / 50))], [-0.02, s, h * (0.2 + 0.1 * np.cos(i / 40))],
                      [0, 0, 1]])
        f = bg.copy()
        warped = cv2.warpPerspective(poster, M, (w, h), flags=cv2.INTER_AREA)
        mask = cv2.warpPerspective(np.ones((hm, wm), np.uint8), M, (w, h)) > 0
        f[mask] = warped[mask]
        out.write(f)
    out.close()


def rss_mb(pid: int) -> float | None:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    m = re.search(r"VmRSS:\s+(\d+) kB", text)
    return int(m.group(1)) / 1024 if m else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--method", default="sift-h+flow")
    ap.add_argument("--out", default="data/long_run")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    poster = make_poster(np.random.default_rng(4), 120, 160)
    save_image(out / "poster.png", poster)
    save_image(out / "ad.png", make_poster(np.random.default_rng(5), 120, 160))
    video = out / f"long_{a.frames}.mp4"
    if not video.exists():
        make_video(video, a.frames, w, h, poster)
    cmd = [sys.executable, "-m", "markeredit", "insert-ad", str(video), "--marker", str(out / "poster.png"),
           "--ad", str(out / "ad.png"), "-o", str(out / "out.mp4"), "--method", a.method, "--overwrite"]
    t0 = time.time()
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, bufsize=1)
    samples, bar = [], ""
    import threading

    def read_bar():
        nonlocal bar
        buf = ""
        while ch := p.stderr.read(1):
            if ch in "\r\n":
                if buf.strip():
                    bar = buf.strip()
                buf = ""
            else:
                buf += ch

    th = threading.Thread(target=read_bar, daemon=True)
    th.start()
    while p.poll() is None:
        m = re.search(r"(\d+)/(\d+)", bar)
        r = rss_mb(p.pid)
        if m and r:
            samples.append((int(m.group(1)) / int(m.group(2)), r))
        time.sleep(0.5)
    th.join(timeout=5)
    secs = time.time() - t0
    if p.returncode not in (0, 3):
        raise SystemExit(f"insert-ad failed ({p.returncode}): {bar}")
    print(f"{a.frames} frames at {w}x{h}, insert-ad --method {a.method}: {secs:.0f} s, "
          f"{a.frames / secs:.0f} fps")
    print("| progress | resident memory (MB) |")
    print("|---|---|")
    for q in (0.1, 0.5, 1.0):
        near = [r for f, r in samples if f <= q + 1e-9]
        if near:
            print(f"| {int(q * 100)}% | {max(near):.0f} |")
    print(f"progress bar at the end: `{bar}`")


if __name__ == "__main__":
    main()
