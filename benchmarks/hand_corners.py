"""The street sign tracked from corners and from a keyframe mid-clip, against points placed by hand.

    python benchmarks/hand_corners.py [--data ../shared/data/videos] [--out data/hand_corners]

On ``street_sign_720p.mp4`` (1280x720, 250 frames; skipped without it), three tracks of the
sign's map panel, as a user without the sign's picture would make them:

- ``corners in frame 0``: ``--corners`` clicked on frame 0 (the panel's top corners, and two
  points on its sides just above the frame's bottom edge: the panel runs out of the frame);
- ``picture, keyframe 125``: the picture that run took (``--marker-out``) with ``--keyframe
  125``, tracked backward and forward from the middle;
- ``corners in frame 125``: corners clicked on frame 125, ``--keyframe 125``.

Each is scored against three points of the sign placed by hand in 11 frames (``POINTS``): the
outer top-left and top-right corners of the panel's dark bezel and the top-left corner of the
light street grid inside it, each located by eye on an 8x zoom and refined to the corner's
sub-pixel position (``cv2.cornerSubPix``), then checked by eye again. A run's points are
carried from its keyframe (where they are placed exactly) through its homographies; the table
gives, per frame, the largest distance from a hand-placed point, in pixels.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from nm_core.geometry import apply_homography

CLIP = "street_sign_720p.mp4"
CORNERS_0 = "432,216,741,211,741,700,432,700"
CORNERS_125 = "307.7,210.3,594.9,75.7,855,690,540,705"
# frame -> [bezel top-left, bezel top-right, grid top-left] in frame pixels; None: not visible
POINTS = {
    0: [[428.5, 213.8], [740.4, 209.7], [580.9, 316.3]],
    25: [[389.1, 273.2], [656.0, 112.0], [571.0, 287.3]],
    50: [[340.6, 307.3], [615.4, 182.6], [516.4, 345.4]],
    75: [[535.2, 224.6], [809.6, 215.7], [667.6, 314.0]],
    100: [[425.2, 201.6], [727.5, 200.5], None],              # the grid is behind a card
    125: [[307.7, 210.3], [594.9, 75.7], [492.9, 243.2]],
    150: [[320.0, 320.9], [403.8, 95.2], [448.6, 251.5]],
    175: [[439.3, 84.9], None, [557.3, 88.0]],                # the top-right is out of the frame
    200: [[678.7, 315.3], [838.8, 358.5], [735.3, 399.5]],
    225: [[745.6, 494.4], [862.0, 620.8], [753.1, 593.7]],
    249: [[721.3, 94.9], [875.3, 163.9], [768.4, 184.3]],
}


def points(i: int) -> np.ndarray:
    return np.array([p if p is not None else [np.nan, np.nan] for p in POINTS[i]], np.float64)


def track(video: Path, out: Path, *args) -> list[dict]:
    cmd = [sys.executable, "-m", "markeredit", "track", str(video), "-o", str(out), "--quiet", "--overwrite", *args]
    subprocess.run(cmd, check=True, capture_output=True)
    return json.loads(out.read_text())["tracks"][0]["frames"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="../shared/data/videos")
    ap.add_argument("--out", default="data/hand_corners")
    a = ap.parse_args()
    video = Path(a.data) / CLIP
    if not video.is_file():
        print(f"no {video}: skipped")
        return
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    taken = out / "sign_from_frame0.png"
    runs = {
        "corners in frame 0": (track(video, out / "corners0.json", "--corners", CORNERS_0, "--marker-out", str(taken)), 0),
        "picture, keyframe 125": (track(video, out / "picture125.json", "--marker", str(taken), "--keyframe", "125"), 0),
        "corners in frame 125": (track(video, out / "corners125.json", "--corners", CORNERS_125,
                                       "--keyframe", "125"), 125),
    }
    # the points in the marker's pixels, from where each marker was placed exactly: the first
    # two runs share the picture taken from frame 0's corners
    first = runs["corners in frame 0"][0]
    print(f"{CLIP}: the largest distance (px) of a tracked point from the hand-placed one; "
          "'key': the run's keyframe, exact by construction")
    print("| frame | " + " | ".join(runs) + " |")
    print("|---|" + "---|" * len(runs))
    worst = {k: 0.0 for k in runs}
    for i in POINTS:
        cells = []
        for name, (frames, key) in runs.items():
            placed = first if key == 0 else frames
            marker_points = apply_homography(np.linalg.inv(np.array(placed[key]["homography"])), points(key))
            if i == key and frames is placed:
                cells.append("key")
                continue
            if not frames[i]["visible"]:
                cells.append("lost")
                continue
            e = np.linalg.norm(apply_homography(np.array(frames[i]["homography"]), marker_points) - points(i), axis=1)
            worst[name] = max(worst[name], float(np.nanmax(e)))
            cells.append(f"{np.nanmax(e):.1f}")
        print(f"| {i} | " + " | ".join(cells) + " |")
    print("| worst | " + " | ".join(f"{v:.1f}" for v in worst.values()) + " |")


if __name__ == "__main__":
    main()
