"""`markeredit ar` on real clips: does the model stay put on the surface?

    python benchmarks/ar_real.py --data ../shared/data/videos [--out data/ar_real] [--sheet docs/ar_real.png]

For each known clip (the marker given by its corners in frame 0, placed by eye): the camera
`track --export camera` solves, and `ar` with the default box. Per clip: the focal length (and
whether the clip told it), the camera's fit to the dense map (reprojection RMSE, median and
95th percentile of the frames), *slide*: how far the corners of the model's base, drawn through
the camera, are from where the track's own homography puts those points of the marker (median
and worst frame, px), *jitter*: how much that gap changes from one frame to the next (median
and worst, px), and `ar`'s speed (frames per second, start-up included). ``--sheet`` writes a
contact sheet of four frames of each output.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np

from ar_speed import timed     # a markeredit command, timed
from markeredit.model3d import FOOTPRINT

# The marker's outer corners in frame 0 (top-left, top-right, bottom-right, bottom-left), by eye.
CORNERS = {
    "bank_window_720p.mp4": "444,176,740,180,736,566,440,570",
    "bruegel.mp4": "185,188,520,158,525,408,208,443",
    "street_sign_720p.mp4": "432,216,741,211,741,700,432,700",
}


def slide(track: Path) -> dict:
    cam = json.loads(track.with_name(track.stem + ".camera.json").read_text())
    frames = json.loads(track.read_text())["tracks"][0]["frames"]
    K = np.array(cam["K"])
    (wm, hm), w = cam["marker_size"], cam["marker_width"]
    h = w * hm / wm
    half = FOOTPRINT * w / 2                   # the default box's base: a square at the centre
    base = np.array([[w / 2 - half, h / 2 - half], [w / 2 + half, h / 2 - half], [w / 2 + half, h / 2 + half],
                     [w / 2 - half, h / 2 + half]])
    uv = base / (w / wm) - 0.5                 # those points in marker pixels
    gaps, deltas, prev = [], [], None
    for f, t in zip(cam["frames"], frames):
        if not (f["visible"] and t["visible"]):
            prev = None
            continue
        p = (np.c_[base, np.zeros(4)] @ np.array(f["R"]).T + f["t"]) @ K.T
        drawn = p[:, :2] / p[:, 2:]
        q = np.c_[uv, np.ones(4)] @ np.array(t["homography"]).T
        gap = drawn - q[:, :2] / q[:, 2:]
        gaps.append(float(np.linalg.norm(gap, axis=1).max()))
        if prev is not None:
            deltas.append(float(np.linalg.norm(gap - prev, axis=1).max()))
        prev = gap
    rmse = [f["rmse"] for f in cam["frames"] if f["visible"]]
    return {"focal": cam["K"][0][0], "source": cam["focal_source"], "rmse_med": float(np.median(rmse)),
            "rmse_p95": float(np.percentile(rmse, 95)), "slide_med": float(np.median(gaps)),
            "slide_max": float(np.max(gaps)), "jitter_med": float(np.median(deltas)),
            "jitter_max": float(np.max(deltas))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="the folder of test footage")
    ap.add_argument("--out", default="data/ar_real")
    ap.add_argument("--sheet", help="also write a contact sheet of the outputs here")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, tiles = [], []
    for name, corners in CORNERS.items():
        video = Path(a.data) / name
        if not video.is_file():
            print(f"{name}: not in {a.data}, left out")
            continue
        stem = video.stem
        timed("track", video, f"--corners={corners}", "--keyframe", "0", "-o", out / f"{stem}.json", "--export",
              "camera", "--overwrite", "--quiet")
        s = slide(out / f"{stem}.json")
        secs = timed("ar", video, f"--corners={corners}", "--keyframe", "0", "-o", out / f"{stem}_ar.mp4",
                     "--overwrite", "--quiet")
        frames = [f for f in iio.imiter(out / f"{stem}_ar.mp4")]
        s["fps"], s["name"], s["frames"] = len(frames) / secs, name, len(frames)
        rows.append(s)
        print(f"{name}: {s}", flush=True)
        pick = np.linspace(0, len(frames) - 1, 4).round().astype(int)
        row = [cv2.resize(frames[i], (320, round(320 * frames[i].shape[0] / frames[i].shape[1])),
                          interpolation=cv2.INTER_AREA) for i in pick]
        for img, i in zip(row, pick):
            cv2.putText(img, f"{stem} #{i}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        tall = max(r.shape[0] for r in row)
        tiles.append(np.concatenate([np.pad(r, ((0, tall - r.shape[0]), (0, 0), (0, 0))) for r in row], 1))
    print("\n| clip | frames | focal (px) | camera fit RMSE, median / 95th pct (px) | slide, median / worst (px) | "
          "jitter, median / worst (px) | ar fps |")
    print("|---|---|---|---|---|---|---|")
    for s in rows:
        print(f"| {s['name']} | {s['frames']} | {s['focal']:.0f} ({s['source']}) | {s['rmse_med']:.2f} / "
              f"{s['rmse_p95']:.2f} | {s['slide_med']:.2f} / {s['slide_max']:.2f} | {s['jitter_med']:.2f} / "
              f"{s['jitter_max']:.2f} | {s['fps']:.1f} |")
    if a.sheet and tiles:
        iio.imwrite(a.sheet, np.concatenate(tiles, 0))


if __name__ == "__main__":
    main()
