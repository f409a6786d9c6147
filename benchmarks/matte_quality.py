"""The occlusion matte against the truth: IoU and boundary error on renders with occluders.

    python benchmarks/matte_quality.py [--clips 8] [--frames 60] [--first 0] [--out data/matte_quality]
                                       [--method M] [--sheet FILE.png]

Renders ``--clips`` random clips of ``stress.py``'s dim-occluder condition (its seeds: a skin-
coloured blob crossing a poster in falling light) and the video benchmark's occluded variant (a
textured pole and a hand), runs ``markeredit track --export matte`` on each, and compares every
frame's matte (covered where above 0.5) with the occluder's true footprint on the poster:

- IoU, over the frames where the truth covers at least ``MIN_TRUE`` pixels;
- boundary error: the mean distance (px) from each boundary pixel of the matte to the truth's
  boundary and back, averaged both ways (the same frames);
- false frames: frames where nothing covers the poster and the matte covers ``MIN_TRUE`` or more.

Per clip the mean and the worst frame; over all clips the mean and the worst clip. ``--sheet``:
each clip's most covered frame, brightened, the matte in magenta and the truth's outline in green.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

import stress
import video_benchmark as vb
from nm_core.images import save_image
from nm_core.synth.pool import ImagePool

MIN_TRUE = 50      # pixels of occluder on the poster for a frame to be scored


def boundary(mask: np.ndarray) -> np.ndarray:
    """The pixels of ``mask`` ``(H, W)`` bool with a neighbour (of 8) outside it."""
    m = mask.astype(np.uint8)
    return m.astype(bool) & ~cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE).astype(bool)


def boundary_error(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean symmetric distance (px) between the boundaries of two masks."""
    bp, bt = boundary(pred), boundary(truth)
    if not bp.any() or not bt.any():
        return float("inf")
    to = lambda b: cv2.distanceTransform((~b).astype(np.uint8), cv2.DIST_L2, 5)
    return 0.5 * (float(to(bt)[bp].mean()) + float(to(bp)[bt].mean()))


def score(folder: Path, track: Path) -> dict:
    truth = np.load(folder / "occluded.npy", mmap_mode="r")
    ious, errs, false = [], [], 0
    for i in range(len(truth)):
        f = track.parent / f"{track.stem}_matte.{i + 1:04d}.png"   # numbered from 1, as compositing apps do
        m = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        pred = (m.astype(np.float32) / 65535.0 > 0.5) if m is not None else np.zeros(truth.shape[1:], bool)
        t = np.asarray(truth[i])
        if t.sum() >= MIN_TRUE:
            ious.append(float((pred & t).sum() / max((pred | t).sum(), 1)))
            errs.append(boundary_error(pred, t))
        elif pred.sum() >= MIN_TRUE:
            false += 1
    return {"iou": ious, "err": errs, "false": false}


def sheet_tile(folder: Path, track: Path, width: int = 240) -> np.ndarray:
    """The clip's frame where the occluder covers most of the poster, brightened to a mean of
    128 (the dim frames are hard to see), with the matte in magenta over it and the truth's
    outline in green, ``width`` pixels wide."""
    import imageio.v2 as imageio

    truth = np.load(folder / "occluded.npy", mmap_mode="r")
    i = int(np.argmax(np.asarray(truth).reshape(len(truth), -1).sum(1)))
    with imageio.get_reader(str(folder / "video.mp4")) as r:
        frame = r.get_data(i).astype(np.float32)
    f = np.clip(frame * (128.0 / max(float(frame.mean()), 1.0)), 0, 255)
    m = cv2.imread(str(track.parent / f"{track.stem}_matte.{i + 1:04d}.png"), cv2.IMREAD_UNCHANGED)
    a = (m.astype(np.float32) / 65535.0)[..., None] * 0.6 if m is not None else 0.0
    f = (f * (1 - a) + np.float32([255, 0, 255]) * a).astype(np.uint8)
    outline, _ = cv2.findContours(np.asarray(truth[i]).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(f, outline, -1, (0, 255, 0), 2)
    cv2.putText(f, f"{folder.name} #{i}", (8, 30), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 0), 2)
    return cv2.resize(f, (width, round(f.shape[0] * width / f.shape[1])), interpolation=cv2.INTER_AREA)


def _f(stat, values: list, digits: int = 2) -> str:
    """A statistic of the finite values, or "-" where there are none (no matte to measure)."""
    v = [x for x in values if np.isfinite(x)]
    return f"{stat(v):.{digits}f}" if v else "-"


def done(folder: Path, frames: int) -> bool:
    """Whether a clip of ``frames`` frames is fully rendered in ``folder`` (poster.png comes last)."""
    return (folder / "poster.png").is_file() and len(np.load(folder / "occluded.npy", mmap_mode="r")) == frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=8, help="random dim-occluder clips to render")
    ap.add_argument("--frames", type=int, default=60, help="frames per clip")
    ap.add_argument("--first", type=int, default=0,
                    help="the first clip's number (its seed); other numbers give clips to develop on, "
                         "kept apart from the reported ones")
    ap.add_argument("--out", default="data/matte_quality", help="where the renders and mattes go")
    ap.add_argument("--method", default=None, help="markeredit --method (default: the CLI's default)")
    ap.add_argument("--sheet", default=None, help="a contact sheet (PNG) of each clip's most covered frame")
    a = ap.parse_args()
    out = Path(a.out)
    pool = ImagePool("builtin:test")
    folders = []
    for k in range(a.first, a.first + a.clips):
        d = out / f"dim-occluder{k}"
        if not done(d, a.frames):
            stress.render_clip("dim-occluder", stress.draw("dim-occluder", k, pool), a.frames, d)
        folders.append(d)
    d = out / "occluded"
    if not done(d, a.frames):
        poster, ad, backdrop, texture = vb.scene()
        vb.render_pair(next(v for v in vb.VARIANTS if v.name == "occluded"), a.frames, d, poster, ad, backdrop, texture)
        save_image(d / "poster.png", poster)
    folders.append(d)
    print("| clip | IoU mean | IoU worst frame | boundary error mean (px) | worst frame | false frames |")
    print("|---|---|---|---|---|---|")
    rows = []
    for d in folders:
        for old in d.glob("track_matte.*.png"):
            old.unlink()
        extra = ["--method", a.method] if a.method else []
        r = subprocess.run([sys.executable, "-m", "markeredit", "track", str(d / "video.mp4"), "--marker",
                            str(d / "poster.png"), "-o", str(d / "track.json"), "--export", "matte", "--quiet", "--overwrite",
                            *extra], capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"{d}: {r.stderr.strip()}")
        s = score(d, d / "track.json")
        rows.append(s)
        print(f"| {d.name} | {_f(np.mean, s['iou'], 3)} | {_f(np.min, s['iou'], 3)} | {_f(np.mean, s['err'])} | "
              f"{_f(np.max, s['err'])} | {s['false']} |", flush=True)
    if a.sheet:
        tiles = [sheet_tile(d, d / "track.json") for d in folders]
        tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % 3)
        grid = np.concatenate([np.concatenate(tiles[k:k + 3], 1) for k in range(0, len(tiles), 3)], 0)
        save_image(a.sheet, grid)
    iou = [np.mean(s["iou"]) for s in rows if s["iou"]]
    every = lambda key: [x for s in rows for x in s[key]]
    print(f"| all {len(rows)} clips | {_f(np.mean, iou, 3)} (worst clip {_f(np.min, iou, 3)}) | "
          f"{_f(np.min, every('iou'), 3)} | {_f(np.mean, every('err'))} (frames with a matte) | "
          f"{_f(np.max, every('err'))} | {sum(s['false'] for s in rows)} |")


if __name__ == "__main__":
    main()
