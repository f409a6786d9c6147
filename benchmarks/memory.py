"""Peak memory of markeredit commands on a short and a long 720p video: streaming means it
must not grow with the length, from frame 0 or from a keyframe in the middle (half the video
then goes through the backward pass, kept on disk).

    python benchmarks/memory.py [--frames 100,1000] [--method orb-h]

Peak RSS is that of the largest process of each run (the Python process; ffmpeg's are flat),
measured by running each command under its own parent.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from markeredit.video import VideoWriter
from nm_core.images import save_image
from nm_core.synth.posters import make_poster

W, H = 1280, 720
PEAK = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:], capture_output=True); "
        "print(r.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")


def make_video(path: Path, n: int, poster: np.ndarray) -> None:
    bg = cv2.GaussianBlur(make_poster(np.random.default_rng(9), H, W), (0, 0), 3)
    w = VideoWriter(path, W, H, 30, crf=23)
    hm, wm = poster.shape[:2]
    for i in range(n):
        M = np.array([[0.9, 0.05, 300 + 200 * np.sin(i / 40)], [-0.05, 0.9, 150 + 50 * np.cos(i / 30)], [0, 0, 1]])
        f = bg.copy()
        warped = cv2.warpPerspective(poster, M, (W, H))
        mask = cv2.warpPerspective(np.ones((hm, wm), np.uint8), M, (W, H)) > 0
        f[mask] = warped[mask]
        w.write(f)
    w.close()


def peak_mb(cmd: list[str]) -> float:
    out = subprocess.run([sys.executable, "-c", PEAK, *cmd], capture_output=True, text=True, check=True).stdout
    rc, kb = out.split()
    if rc not in ("0", "3"):
        raise RuntimeError(f"{cmd[3]} failed with exit code {rc}")
    return int(kb) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="100,1000")
    ap.add_argument("--method", default="orb-h")
    ap.add_argument("--out", default="data/memory")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    poster = make_poster(np.random.default_rng(4), 400, 560)
    save_image(out / "poster.png", poster)
    save_image(out / "ad.png", make_poster(np.random.default_rng(5), 400, 560))
    me = [sys.executable, "-m", "markeredit"]
    common = ["--method", a.method, "--overwrite", "--quiet"]
    print(f"peak RSS (MB), {W}x{H}, method {a.method}")
    print("| frames | track | insert-ad | track from the middle | insert-ad from the middle | propagate from the middle |")
    print("|---|---|---|---|---|---|")
    for n in (int(v) for v in a.frames.split(",")):
        v = out / f"clip_{n}.mp4"
        make_video(v, n, poster)
        key = out / "edit.png"
        t = peak_mb(me + ["track", str(v), "--marker", str(out / "poster.png"), "-o", str(out / "t.json")] + common)
        i = peak_mb(me + ["insert-ad", str(v), "--marker", str(out / "poster.png"), "--ad", str(out / "ad.png"),
                          "-o", str(out / "i.mp4")] + common)
        mid = ["--keyframe", str(n // 2)]
        tm = peak_mb(me + ["track", str(v), "--marker", str(out / "poster.png"), "-o", str(out / "t.json")] + mid + common)
        im = peak_mb(me + ["insert-ad", str(v), "--marker", str(out / "poster.png"), "--ad", str(out / "ad.png"),
                           "-o", str(out / "i.mp4")] + mid + common)
        subprocess.run([sys.executable, "-c", f"import imageio.v3 as i; import nm_core, cv2; f=i.imread('{v}', index={n // 2}).copy(); "
                                f"cv2.circle(f, (640, 360), 30, (255, 0, 0), -1); nm_core.save_image('{key}', f)"], check=True)
        p = peak_mb(me + ["propagate", str(v), "--marker", str(key), "--keyframe", str(n // 2), "-o", str(out / "p.mp4")] + common)
        print(f"| {n} | {t:.0f} | {i:.0f} | {tm:.0f} | {im:.0f} | {p:.0f} |")


if __name__ == "__main__":
    main()
