"""The demo: a short example video made from the project's own assets, an ad inserted into it,
an edit propagated through it, and a contact sheet of the results.

Everything is generated here (scikit-image's bundled photos and our procedural posters);
nothing is downloaded.

    python examples/demo.py [-o out/demo] [--method sift-h]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from markeredit.video import VideoWriter, read_frames
from nm_core.images import save_image
from nm_core.synth.flyingmarkers import render
from nm_core.synth.posters import make_poster
from nm_core.synth.pool import _skimage_photos
from nm_core.synth.warps import TPS, Warp

W, H, N, FPS = 640, 480, 48, 24


def make_video(folder: Path) -> tuple[Path, Path]:
    """A poster on a wall, filmed by a slowly moving camera that passes in front of it at an
    angle; the poster sways a little (it is paper). Returns (video, poster)."""
    photos = _skimage_photos("test")
    poster = make_poster(np.random.default_rng(42), 300, 400, list(photos))
    wall = cv2.resize(photos[2], (1000, 720), interpolation=cv2.INTER_CUBIC)  # the rocket photo
    w = VideoWriter(folder / "example.mp4", W, H, FPS, crf=12)
    src = np.float32([[-0.5, -0.5], [399.5, -0.5], [399.5, 299.5], [-0.5, 299.5]])
    for i in range(N):
        t = i / (N - 1)
        x0 = int(120 + 220 * t)
        bg = np.ascontiguousarray(wall[100:100 + H, x0:x0 + W])
        cx, cy = 330 - 150 * t, 230 + 15 * np.sin(3 * t)
        s = 0.75 + 0.1 * t
        tilt = 0.25 * (t - 0.5)
        dst = (src - [200, 150]) * s
        dst[:, 1] *= 1 + tilt * np.sign(dst[:, 0])
        dst += [cx, cy]
        Hm = cv2.getPerspectiveTransform(src, dst.astype(np.float32)).astype(np.float64)
        g = np.linspace(-1, 1, 3)
        ctrl = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        bent = ctrl.copy()
        bent[[1, 4, 7], 1] += 0.04 * np.sin(2 * np.pi * t)
        img, _ = render(poster, bg, Warp(Hm, (300, 400), TPS.fit(ctrl, bent), "tps"))
        noise = np.random.default_rng(i).normal(0, 1.5, img.shape)
        w.write(np.clip(img + noise + 0.5, 0, 255).astype(np.uint8))
    w.close()
    save_image(folder / "poster.png", poster)
    return folder / "example.mp4", folder / "poster.png"


def markeredit(*args) -> None:
    r = subprocess.run([sys.executable, "-m", "markeredit", *map(str, args)])
    if r.returncode != 0:
        sys.exit(r.returncode)


def contact_sheet(videos: list[tuple[str, Path]], picks: list[int], path: Path) -> None:
    rows = []
    for label, v in videos:
        frames = [cv2.resize(f, (W // 3, H // 3), interpolation=cv2.INTER_AREA)
                  for i, f in enumerate(read_frames(v)) if i in picks]
        row = np.hstack(frames)
        bar = np.full((22, row.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.vstack([bar, row]))
    save_image(path, np.vstack(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description="markeredit demo")
    ap.add_argument("-o", "--out", default="out/demo")
    ap.add_argument("--method", default="hybrid", help="as the commands' --method (their default)")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    video, poster = make_video(out)
    ad = _skimage_photos("test")[1]                        # the coffee photo
    save_image(out / "ad.png", ad)
    markeredit("insert-ad", video, "--marker", poster, "--ad", out / "ad.png", "-o", out / "insert_ad.mp4",
               "--fit", "cover", "--method", a.method, "--overwrite", "--quiet")
    # The edit: a sticker drawn on frame 12, as a user would in an image editor.
    key = 12
    frame = next(f for i, f in enumerate(read_frames(video)) if i == key).copy()
    cv2.circle(frame, (300, 235), 34, (255, 210, 0), -1, cv2.LINE_AA)
    cv2.putText(frame, "NEW!", (266, 246), cv2.FONT_HERSHEY_DUPLEX, 0.9, (200, 0, 0), 2, cv2.LINE_AA)
    save_image(out / "edit.png", frame)
    markeredit("propagate", video, "--marker", out / "edit.png", "--keyframe", key, "-o", out / "propagate.mp4",
               "--method", a.method, "--overwrite", "--quiet")
    contact_sheet([("input", video), ("insert-ad", out / "insert_ad.mp4"), ("propagate (edit drawn on frame 12)",
                   out / "propagate.mp4")], [0, 12, 30, 47], out / "contact_sheet.png")
    print(f"demo written to {out}/: insert_ad.mp4, propagate.mp4, contact_sheet.png")


if __name__ == "__main__":
    main()
