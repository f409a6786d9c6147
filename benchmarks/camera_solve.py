"""Camera benchmark: the camera `track --export camera` solves, against the truth.

    python benchmarks/camera_solve.py [--clips 8] [--frames 60] [--method hybrid] [--out data/camera]

Every clip is a flat poster from the built-in test pool (``builtin:test``) on a backdrop,
filmed at 640x480 by a pinhole camera that follows a random smooth path
(``nm_core.synth.camera_path``): focal length 500-1500 px, tilted up to 55 degrees away from
facing the poster, circling it, closer and further, rolling; a shutter open half the frame
interval (motion blur) and sensor noise of 1-3 levels. Seeds are fixed (``SEED``, then one per
clip).

Per clip, with the focal length estimated from the clip and with it given (``--focal``):
rotation error (degrees, median and worst frame), translation error (the camera centre's
error as a share of its distance to the poster, median and worst), the focal length's error,
the RMSE of the poster's corners reprojected through the solved camera against their true
positions (px), and the gap between those corners and the track's own (the median frame and
the worst, px). The summary rows give the median clip and the worst clip of each. The backdrop
stays still: only the poster's pose is measured.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import imageio_ffmpeg
import numpy as np

from nm_core.geometry import scale_matrix
from nm_core.images import save_image
from nm_core.synth.camera_path import CameraPathConfig, camera_path, homography_at
from nm_core.synth.pool import ImagePool

W, H = 640, 480
FPS = 30
SEED = 3031
SUB = 4            # path samples per frame; a frame averages the 3 around its own (the shutter)
SUPERSAMPLE = 4    # rendered finer and area-averaged, as a sensor would


def film(poster: np.ndarray, backdrop: np.ndarray, Hs: list[np.ndarray]) -> np.ndarray:
    """The poster over the backdrop at each homography, averaged (a shutter open over them),
    each rendered ``SUPERSAMPLE`` times finer and area-averaged. float32 (H, W, 3)."""
    S = SUPERSAMPLE
    up = scale_matrix(S, S)
    out = np.zeros((H, W, 3), np.float32)
    for Hm in Hs:
        Hb = up @ Hm
        big = cv2.warpPerspective(poster, Hb, (W * S, H * S), flags=cv2.INTER_LINEAR).astype(np.float32)
        a = cv2.warpPerspective(np.ones(poster.shape[:2], np.float32), Hb, (W * S, H * S))
        img = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
        al = cv2.resize(a, (W, H), interpolation=cv2.INTER_AREA)[..., None]
        out += (backdrop * (1 - al) + img) / len(Hs)
    return out


def render(k: int, frames: int, folder: Path, pool: ImagePool) -> dict:
    """Clip k: clip.mp4, marker.png, and its truth (returned: K and per frame R, t)."""
    rng = np.random.default_rng(SEED * 100 + k)
    mh, mw = int(rng.integers(240, 330)), int(rng.integers(320, 440))
    poster, idx = pool.marker(rng, mh, mw)
    backdrop = pool.background(rng, H, W, exclude=idx).astype(np.float32)
    noise = float(rng.uniform(1.0, 3.0))
    cfg = CameraPathConfig(frames=frames * SUB, size=(W, H), speed=1.0 / SUB)
    path = camera_path(int(rng.integers(0, 2**31)), mh / mw, cfg)
    folder.mkdir(parents=True, exist_ok=True)
    save_image(folder / "marker.png", poster)
    w = imageio_ffmpeg.write_frames(str(folder / "clip.mp4"), (W, H), fps=FPS, quality=None,
                                    output_params=["-crf", "12"], macro_block_size=1, ffmpeg_log_level="error")
    w.send(None)
    for f in range(frames):
        subs = [min(max(f * SUB + d, 0), frames * SUB - 1) for d in (-1, 0, 1)]
        img = film(poster, backdrop, [homography_at(path.K, path.R[j], path.t[j], (mw, mh), 1.0) for j in subs])
        img = np.clip(img + rng.normal(0, noise, img.shape) + 0.5, 0, 255).astype(np.uint8)
        w.send(np.ascontiguousarray(img))
    w.close()
    return {"K": path.K, "R": path.R[::SUB][:frames], "t": path.t[::SUB][:frames], "aspect": mh / mw}


def rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return math.degrees(np.linalg.norm(cv2.Rodrigues(Ra @ Rb.T)[0]))


def score(camera: Path, truth: dict) -> dict:
    cam = json.loads(camera.read_text())
    tracked = {f["index"]: np.array(f["corners"]) for f in
               json.loads(camera.with_name("t.json").read_text())["tracks"][0]["frames"] if f["visible"]}
    K = np.array(cam["K"])
    corners = np.array([[0, 0, 0], [1, 0, 0], [1, truth["aspect"], 0], [0, truth["aspect"], 0]])
    centre = np.array([0.5, truth["aspect"] / 2, 0])
    rot, trans, reproj, gap, lost = [], [], [], [], 0
    for f, R0, t0 in zip(cam["frames"], truth["R"], truth["t"]):
        if not f["visible"]:
            lost += 1
            continue
        R, t = np.array(f["R"]), np.array(f["t"])
        rot.append(rotation_deg(R, R0))
        C, C0 = -R.T @ t, -R0.T @ t0
        trans.append(100 * np.linalg.norm(C - C0) / np.linalg.norm(C0 - centre))
        p = (corners @ R.T + t) @ K.T
        q = (corners @ R0.T + t0) @ truth["K"].T
        reproj.append(float(np.sqrt(np.mean(np.sum((p[:, :2] / p[:, 2:] - q[:, :2] / q[:, 2:]) ** 2, -1)))))
        gap.append(float(np.linalg.norm(p[:, :2] / p[:, 2:] - tracked[f["index"]], axis=1).max()))
    return {"focal_err": 100 * (K[0, 0] / truth["K"][0, 0] - 1), "source": cam["focal_source"],
            "rot_med": float(np.median(rot)), "rot_max": float(np.max(rot)),
            "trans_med": float(np.median(trans)), "trans_max": float(np.max(trans)),
            "reproj": float(np.sqrt(np.mean(np.square(reproj)))), "gap_med": float(np.median(gap)),
            "gap_max": float(np.max(gap)), "lost": lost}


def track(folder: Path, method: str, focal: float | None) -> Path:
    out = folder / ("given" if focal else "estimated") / "t.json"
    out.parent.mkdir(exist_ok=True)
    args = [sys.executable, "-m", "markeredit", "track", folder / "clip.mp4", "--marker", folder / "marker.png",
            "-o", out, "--export", "camera", "--method", method, "--quiet", "--overwrite"]
    if focal:
        args += ["--focal", f"{focal:.6f}"]
    r = subprocess.run(list(map(str, args)), capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(r.stderr)
    return out.with_name("t.camera.json")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--method", default="hybrid")
    ap.add_argument("--out", default="data/camera")
    a = ap.parse_args()
    pool = ImagePool("builtin:test")
    rows = {"estimated": [], "given": []}
    for k in range(a.clips):
        folder = Path(a.out) / f"clip{k}"
        truth = render(k, a.frames, folder, pool)
        for mode in rows:
            s = score(track(folder, a.method, truth["K"][0, 0] if mode == "given" else None), truth)
            s["clip"], s["focal"] = k, float(truth["K"][0, 0])
            rows[mode].append(s)
            print(f"clip {k} {mode:9s} f {s['focal']:6.0f} px  focal {s['focal_err']:+6.2f}% ({s['source']})  "
                  f"rot {s['rot_med']:.3f}/{s['rot_max']:.3f} deg  trans {s['trans_med']:.2f}/{s['trans_max']:.2f}%  "
                  f"reproj {s['reproj']:.3f} px  gap {s['gap_med']:.2f}/{s['gap_max']:.2f} px  lost {s['lost']}",
                  flush=True)
    print(f"\n{a.clips} clips of {a.frames} frames, --method {a.method}; median clip / worst clip\n")
    print("| focal | focal error | rotation, median frame (deg) | rotation, worst frame (deg) | "
          "translation, median (%) | translation, worst (%) | corner reprojection RMSE (px) | "
          "gap to the tracked corners, median / worst frame (px) | frames lost |")
    print("|---|---|---|---|---|---|---|---|---|")
    for mode, rs in rows.items():
        def both(key, fmt, absval=False):
            v = np.array([abs(r[key]) if absval else r[key] for r in rs])
            return f"{np.median(v):{fmt}} / {v.max():{fmt}}"
        print(f"| {mode} | {both('focal_err', '.2f', True)}% | {both('rot_med', '.3f')} | {both('rot_max', '.3f')} | "
              f"{both('trans_med', '.2f')} | {both('trans_max', '.2f')} | {both('reproj', '.3f')} | "
              f"{both('gap_med', '.2f')}, {both('gap_max', '.2f')} | {sum(r['lost'] for r in rs)} |")


if __name__ == "__main__":
    main()
