"""markeredit on the real footage of ../shared/data, as a new user would run it.

    python benchmarks/real_footage.py [--shared ../shared/data] [--out data/real_footage]

bruegel.mp4 (a framed print filmed hand-held): the marker is the print cropped from frame 0,
the ad a book cover, the edit a circle and a word drawn on frame 0; runs track (sift-h and the
default sift-h+flow), insert-ad and propagate, and prints what was found and how steady the
corners are (RMS of their second difference over time: there is no ground truth). The book
photo (cover/cv_desk.png, marker cover/cv_cover.jpg): insert-ad, and the light model fitted
there (the tone exponents per channel, and how much more the camera lifts the dark inks than
the paper). Outputs (videos, contact sheets) go to --out for looking at.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from markeredit.composite import estimate_light, marker_coords
from markeredit.tracker import TrackState
from markeredit.video import read_frames
from nm_core.geometry import sample
from nm_core.images import load_image, save_image

CROP = (190, 165, 330, 275)   # x, y, w, h of the print in bruegel's frame 0 (axis-aligned)


def cli(*args) -> None:
    subprocess.run([sys.executable, "-m", "markeredit", *map(str, args), "--overwrite", "--quiet"], check=True)


def corners(track: Path) -> np.ndarray:
    frames = json.loads(track.read_text())["tracks"][0]["frames"]
    return np.array([f["corners"] if f["visible"] else np.full((4, 2), np.nan) for f in frames])


def steadiness(c: np.ndarray) -> float:
    d2 = np.diff(c, 2, axis=0)
    return float(np.sqrt(np.nanmean((d2 ** 2).sum(-1))))


def sheet(video: Path, picks: list[int], out: Path) -> None:
    fr = [f.copy() for i, f in enumerate(read_frames(video)) if i in picks]
    save_image(out, np.concatenate([np.concatenate(fr[i:i + 2], 1) for i in range(0, len(fr), 2)], 0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default="../shared/data")
    ap.add_argument("--out", default="data/real_footage")
    a = ap.parse_args()
    shared, out = Path(a.shared), Path(a.out)
    if not (shared / "videos" / "bruegel.mp4").exists():
        sys.exit(f"no {shared}/videos/bruegel.mp4: nothing to run")
    out.mkdir(parents=True, exist_ok=True)

    video = shared / "videos" / "bruegel.mp4"
    first = next(iter(read_frames(video))).copy()
    x, y, w, h = CROP
    save_image(out / "print.png", first[y:y + h, x:x + w])
    edit = first.copy()
    cv2.circle(edit, (360, 300), 40, (255, 0, 0), 5)
    cv2.putText(edit, "HELLO", (230, 240), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (255, 255, 0), 3)
    save_image(out / "edit.png", edit)
    print(f"bruegel.mp4, marker: the print cropped from frame 0 at x {x}-{x + w}, y {y}-{y + h}")
    print("| method | frames with the print | corner steadiness (px) |")
    print("|---|---|---|")
    tracks = {}
    for method in ("sift-h", "sift-h+flow"):
        t = out / f"track_{method}.json"
        cli("track", video, "--marker", out / "print.png", "-o", t, "--method", method,
            "--debug", out / f"track_{method}_debug.mp4")
        tracks[method] = corners(t)
        seen = int(np.isfinite(tracks[method]).all((1, 2)).sum())
        print(f"| {method} | {seen} of {len(tracks[method])} | {steadiness(tracks[method]):.3f} |")
    diff = np.abs(tracks["sift-h"] - tracks["sift-h+flow"]).max((1, 2))
    print(f"sift-h+flow against sift-h: corners differ by {np.nanmax(diff):.2f} px at most, "
          f"in {int((diff > 0.1).sum())} frames by more than 0.1 px (the polish kept)")
    cli("insert-ad", video, "--marker", out / "print.png", "--ad", shared / "cover" / "hp_cover.jpg",
        "-o", out / "insert.mp4", "--debug", out / "insert_debug.mp4")
    cli("propagate", video, "--marker", out / "edit.png", "-o", out / "propagate.mp4")
    for name in ("insert", "propagate"):
        sheet(out / f"{name}.mp4", [0, 20, 40, 61], out / f"{name}_sheet.png")

    desk, cover = shared / "cover" / "cv_desk.png", shared / "cover" / "cv_cover.jpg"
    cli("insert-ad", desk, "--marker", cover, "--ad", shared / "cover" / "hp_cover.jpg",
        "-o", out / "desk_insert.png", "--debug", out / "desk_debug.png")
    cli("track", desk, "--marker", cover, "-o", out / "desk.json")
    H = np.array(json.loads((out / "desk.json").read_text())["tracks"][0]["frames"][0]["homography"])
    frame, marker = load_image(desk).astype(np.float32), load_image(cover)
    (x0, y0, x1, y1), p = marker_coords(TrackState(0, None, None, H, True, 1, 1, False),
                                        marker.shape[:2], frame.shape[:2], True)
    seen = sample(marker.astype(np.float32), p)
    covered = np.isfinite(p).all(-1)
    roi = frame[y0:y1, x0:x1]
    light = estimate_light(roi, seen, covered, max(3.0, 0.04 * float(np.hypot(*covered.shape))))
    if light.tone is None:
        print("book photo: the light model kept the gain alone (a linear camera)")
    else:
        gam = np.log(light.tone[:, 128] / 255.0) / np.log(128 / 255.0)
        lift = (light.tone[:, 40] / 40.0) / (light.tone[:, 220] / 220.0)
        print(f"book photo: tone exponents R/G/B {gam[0]:.2f} / {gam[1]:.2f} / {gam[2]:.2f}; the camera "
              f"lifts a dark ink (level 40) {lift.mean():.2f} times as much as the paper (level 220)")
    print(f"outputs in {out}")


if __name__ == "__main__":
    main()
