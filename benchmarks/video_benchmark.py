"""Video benchmark with ground truth: insert-ad and track against a per-frame SIFT+H paste.

Renders test videos from real photos (scikit-image's bundled samples): a poster moving in
perspective over a panning background, in six variants (planar; strong lighting change over
time and across the poster, down to 30% of the marker's brightness; bending; moving
occluders, a pole and a hand, passing in front of it; motion blur; dim: light down to 20% of
full with a side light sweeping across and shading over the poster, and sensor noise that
grows from 2 to 8 levels as the light falls), each with a ground-truth twin in which
the poster is already replaced by the ad (same pose, bend, lighting, occluders and noise).
Then runs `markeredit insert-ad` (also with `--relight off` on the lighting variant and
`--occlusion off` on the occluded one) and `markeredit track` and reports, beside a
per-frame SIFT+H paste (what an OpenCV user would write) run on the same videos:

  PSNR against the twin over the poster region (luma and RGB; mean over frames and the worst
  frame), PSNR inside the occluders' area, PSNR at the outline (RGB, the pixels within about a
  pixel of it, inside and out, where an insert's edge is made), corner RMSE of the track, jitter (RMS of the
  second difference of the corner error over time), lost frames while the poster is in view,
  and frames per second.

    python benchmarks/video_benchmark.py [--frames 60] [--method sift-h] [--out data/video_bench]
"""
from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

import nm_core
from markeredit.composite import fit_ad
from nm_core.geometry import marker_corners
from markeredit.video import VideoWriter, probe, read_frames
from nm_core.synth.flyingmarkers import render
from nm_core.synth.photometric import shading_field
from nm_core.synth.pool import _skimage_photos
from nm_core.synth.warps import TPS, Warp

W, H = 640, 480
MH, MW = 300, 400          # marker (poster) size


@dataclass(frozen=True)
class Variant:
    name: str
    lighting: bool = False
    bending: bool = False
    occluders: bool = False
    blur: bool = False        # the shutter stays open the whole frame interval: motion blur
    dim: bool = False         # light down to 20%, a moving side light, sensor noise that grows as it falls
    extra: tuple[tuple[str, ...], ...] = ()    # further insert-ad runs, by their extra options


VARIANTS = (Variant("planar", extra=(("--grain", "on"),)), Variant("lighting", lighting=True, extra=(("--relight", "off"),)),
            Variant("bending", bending=True),
            Variant("occluded", occluders=True, extra=(("--occlusion", "off"),)),
            Variant("motion-blur", blur=True, extra=(("--motion-blur", "off"),)),
            Variant("dim", dim=True))


def dim_light(t: float, seed: int) -> tuple[np.ndarray, float]:
    """The dim variant's light at time t: ``(gain (H, W), light level)``. The level falls from
    full to 20% and back; a side light sweeps across the frame (one side up to 3 times as
    bright as the other) over shading blobs."""
    level = 1.0 - 0.8 * np.sin(np.pi * t)
    xs = np.linspace(-1, 1, W, dtype=np.float32)[None, :]
    ys = np.linspace(-1, 1, H, dtype=np.float32)[:, None]
    a = 2 * np.pi * t
    side = np.exp(0.55 * (xs * np.cos(a) + 0.6 * ys * np.sin(a)))
    return level * side * shading_field(np.random.default_rng(seed + 7), H, W, 0.3), float(level)


def sensor_noise(level: float) -> float:
    """Sigma (8-bit levels) of the camera's noise at a light level: a real sensor's gain
    rises as the light falls, and its noise with it (2 levels in full light, 8 at 20%)."""
    return 2.0 + 6.0 * (1.0 - level) / 0.8


# a hand's skin, with a faint texture across it
SKIN = np.float32([205, 150, 120]) * (0.9 + 0.1 * np.sin(np.arange(W) / 9.0))[None, :, None]


def averaged_render(pic: np.ndarray, bg: np.ndarray, warps: list[Warp]) -> tuple[np.ndarray, np.ndarray]:
    """``pic`` over ``bg`` under each warp, averaged: a shutter open while the marker moved
    through them. Returns ``(rgb (H, W, 3) float32, alpha (H, W))``."""
    f = np.zeros((*bg.shape[:2], 3), np.float32)
    alpha = np.zeros(bg.shape[:2], np.float32)
    for w in warps:
        img, al = render(pic, bg, w)
        f += img.astype(np.float32) / len(warps)
        alpha += al / len(warps)
    return f, alpha


def occluders(t: float, texture: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What passes in front of the poster at time t: a textured pole sweeping across and a
    skin-coloured hand drifting over it. Returns ``(rgb (H, W, 3) float32, alpha (H, W))``,
    anti-aliased (drawn at 4x and area-averaged)."""
    m = np.zeros((4 * H, 4 * W), np.uint8)
    x = int(4 * (120 + 400 * t))
    cv2.rectangle(m, (x, 0), (x + 4 * 34, 4 * H), 1, -1)
    hand = np.zeros_like(m)
    cx, cy = 4 * (W / 2 + 120 * np.cos(2 * np.pi * t)), 4 * (H / 2 + 50 * np.sin(2 * np.pi * t))
    cv2.ellipse(hand, (int(cx), int(cy)), (4 * 34, 4 * 52), 25 + 30 * t, 0, 360, 1, -1)
    a_pole = cv2.resize(m.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    a_hand = cv2.resize(hand.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    pole = cv2.resize(texture, (W, H)).astype(np.float32)
    rgb = pole * (1 - a_hand[..., None]) + SKIN * a_hand[..., None]
    return rgb, np.maximum(a_pole, a_hand)


def pose(t: float) -> np.ndarray:
    """Marker->frame homography at time t in [0, 1]: drifting, turning, tilting."""
    cx = W / 2 + 90 * np.sin(2 * np.pi * t)
    cy = H / 2 + 40 * np.sin(4 * np.pi * t + 0.5)
    s = 0.8 + 0.2 * np.cos(2 * np.pi * t)
    a = 0.25 * np.sin(2 * np.pi * t)
    tilt = 0.18 * np.sin(2 * np.pi * t + 1.0)
    src = np.float32([[-0.5, -0.5], [MW - 0.5, -0.5], [MW - 0.5, MH - 0.5], [-0.5, MH - 0.5]])
    rel = (src - [MW / 2 - 0.5, MH / 2 - 0.5]) * s
    rel[:, 1] *= 1 + tilt * np.sign(rel[:, 0]) * 0.6      # perspective: one side taller
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    dst = rel @ R.T + [cx, cy]
    return cv2.getPerspectiveTransform(src, dst.astype(np.float32)).astype(np.float64)


def bend(t: float) -> TPS:
    """A bend that breathes over time: the poster's middle column bulges in and out."""
    g = np.linspace(-1, 1, 3)
    src = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    dst = src.copy()
    dst[[1, 4, 7], 0] += 0.12 * np.sin(2 * np.pi * t)
    dst[[3, 4, 5], 1] += 0.08 * np.cos(2 * np.pi * t)
    return TPS.fit(src, dst)


def render_pair(variant: Variant, n: int, folder: Path, poster: np.ndarray, ad: np.ndarray,
                backdrop: np.ndarray, texture: np.ndarray, seed: int = 0) -> dict:
    """Write ``video.mp4`` and the twin's frames (``twin.npy``, on disk) plus the truth."""
    folder.mkdir(parents=True, exist_ok=True)
    adl = fit_ad(ad, MH, MW, "stretch").rgb
    twin = np.lib.format.open_memmap(folder / "twin.npy", "w+", np.uint8, (n, H, W, 3))
    masks = np.lib.format.open_memmap(folder / "mask.npy", "w+", np.bool_, (n, H, W))
    occ = np.lib.format.open_memmap(folder / "occluded.npy", "w+", np.bool_, (n, H, W))
    corners = np.zeros((n, 4, 2))
    writer = VideoWriter(folder / "video.mp4", W, H, 30, crf=8)
    bh, bw = backdrop.shape[:2]
    for i in range(n):
        t = i / max(n - 1, 1)
        x0 = int((bw - W) * (0.5 + 0.4 * np.sin(2 * np.pi * t)))     # the camera pans
        y0 = int((bh - H) * 0.5)
        bg = np.ascontiguousarray(backdrop[y0:y0 + H, x0:x0 + W])
        warp = Warp(pose(t), (MH, MW), bend(t) if variant.bending else None, "tps")
        frames = []
        if variant.occluders:
            orgb, oa = occluders(t, texture)
        # motion blur: the average of sub-frame renders over one frame interval
        dt = 1.0 / max(n - 1, 1)
        subs = [Warp(pose(t + dt * (k / 4 - 0.5)), (MH, MW), None, "tps") for k in range(5)] \
            if variant.blur else [warp]
        for pic in (poster, adl):
            f, alpha = averaged_render(pic, bg, subs)
            if variant.occluders:
                f = f * (1 - oa[..., None]) + orgb * oa[..., None]
            if variant.lighting:
                # light falls to 30% of the marker's brightness and sweeps across the poster
                gain = (1.0 - 0.7 * np.sin(np.pi * t)) * shading_field(np.random.default_rng(seed), H, W, 0.4)
                f = f * gain[..., None]
            sigma = 2.0
            if variant.dim:
                gain, level = dim_light(t, seed)
                f = f * gain[..., None]
                sigma = sensor_noise(level)
            noise = np.random.default_rng([seed, i]).normal(0, sigma, f.shape)
            frames.append(np.clip(f + noise + 0.5, 0, 255).astype(np.uint8))
        writer.write(frames[0])
        twin[i] = frames[1]
        masks[i] = alpha > 0.5
        occ[i] = (oa > 0.5) & masks[i] if variant.occluders else False
        corners[i] = marker_corners(pose(t), MH, MW)
    writer.close()
    twin.flush()
    masks.flush()
    occ.flush()
    np.save(folder / "corners.npy", corners)
    return {"frames": n}


def scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The benchmark's pictures, from scikit-image's photos: the poster ``(MH, MW, 3)``, the ad,
    the backdrop the camera pans over and the occluders' texture."""
    photos = dict(zip(("astronaut", "coffee", "rocket", "chelsea", "immunohistochemistry"), _skimage_photos("test")))
    poster = cv2.resize(photos["astronaut"], (MW, MH), interpolation=cv2.INTER_AREA)
    backdrop = cv2.resize(photos["rocket"], (1100, 735), interpolation=cv2.INTER_CUBIC)
    return poster, photos["coffee"], backdrop, photos["chelsea"]


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    d = (a.astype(np.float64) - b)[mask]
    mse = float((d ** 2).mean())
    return 99.0 if mse == 0 else 10 * np.log10(255 ** 2 / mse)


def score(out_video: Path, folder: Path, track_corners: np.ndarray | None, visible: np.ndarray | None,
          seconds: float) -> dict:
    twin = np.load(folder / "twin.npy", mmap_mode="r")
    masks = np.load(folder / "mask.npy", mmap_mode="r")
    occ = np.load(folder / "occluded.npy", mmap_mode="r")
    truth = np.load(folder / "corners.npy")
    inner = lambda m: cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    y = lambda im: cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY)
    p_rgb, p_y = [], []
    occ_se, occ_n = 0.0, 0
    rim_se, rim_n = 0.0, 0
    grain, grain_twin = [], []
    hp = lambda im: (lambda g: g - cv2.GaussianBlur(g, (0, 0), 1.5))(y(im).astype(np.float32))
    for i, f in enumerate(read_frames(out_video)):
        m = inner(masks[i])
        if i % 10 == 0:   # noise: robust std of the high-pass luma over the poster
            mad = lambda v: 1.4826 * float(np.median(np.abs(v - np.median(v))))
            grain.append(mad(hp(f)[m]))
            grain_twin.append(mad(hp(twin[i])[m]))
        p_rgb.append(psnr(f, twin[i], m))
        p_y.append(psnr(y(f), y(twin[i]), m))
        o = inner(occ[i])
        occ_se += float(((f.astype(np.float64) - twin[i])[o] ** 2).sum())
        occ_n += int(o.sum()) * 3
        # the outline: the pixels within about a pixel of it, inside and out
        k = np.ones((3, 3), np.uint8)
        rim = cv2.dilate(masks[i].astype(np.uint8), k).astype(bool) & ~inner(masks[i]) & ~occ[i]
        rim_se += float(((f.astype(np.float64) - twin[i])[rim] ** 2).sum())
        rim_n += int(rim.sum()) * 3
    res = {"psnr_rgb": float(np.mean(p_rgb)), "psnr_luma": float(np.mean(p_y)),
           "psnr_luma_worst": float(np.min(p_y)), "fps": len(p_rgb) / seconds,
           "psnr_occluder": 10 * np.log10(255 ** 2 / max(occ_se / occ_n, 1e-12)) if occ_n else float("nan"),
           "psnr_outline": 10 * np.log10(255 ** 2 / max(rim_se / rim_n, 1e-12)) if rim_n else float("nan"),
           "noise": float(np.mean(grain)), "noise_twin": float(np.mean(grain_twin))}
    if track_corners is not None:
        err = track_corners - truth                                # (n, 4, 2)
        ok = visible
        res["corner_rmse"] = float(np.sqrt((err[ok] ** 2).sum(-1).mean())) if ok.any() else float("nan")
        d2 = err[2:] - 2 * err[1:-1] + err[:-2]
        ok2 = ok[2:] & ok[1:-1] & ok[:-2]
        res["jitter"] = float(np.sqrt((d2[ok2] ** 2).sum(-1).mean())) if ok2.any() else float("nan")
        res["lost"] = int((~visible).sum())
    return res


def sift_paste(video: Path, poster: np.ndarray, ad: np.ndarray, out: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """The per-frame baseline: SIFT+H on every frame, warpPerspective the ad, paste it."""
    m = nm_core.load_matcher("sift-h")
    adl = fit_ad(ad, MH, MW, "stretch").rgb
    info = probe(video)
    corners = np.full((info.frames, 4, 2), np.nan)
    vis = np.zeros(info.frames, bool)
    t0 = time.perf_counter()
    w = VideoWriter(out, info.width, info.height, info.rate)
    for i, f in enumerate(read_frames(video)):
        c = m.match(poster, f)
        if c.homography is not None:
            warped = cv2.warpPerspective(adl, c.homography, (info.width, info.height), flags=cv2.INTER_LINEAR)
            mask = cv2.warpPerspective(np.ones((MH, MW), np.uint8), c.homography, (info.width, info.height)) > 0
            f = f.copy()
            f[mask] = warped[mask]
            corners[i] = marker_corners(c.homography, MH, MW)
            vis[i] = True
        w.write(f)
    w.close()
    return corners, vis, time.perf_counter() - t0


def run_cli(*args) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "markeredit", *map(str, args)], capture_output=True, text=True)
    if r.returncode not in (0, 3):
        raise RuntimeError(r.stderr)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--method", default="hybrid")
    ap.add_argument("--out", default="data/video_bench")
    ap.add_argument("--variants", help="comma-separated subset of " + ",".join(v.name for v in VARIANTS))
    ap.add_argument("--options", default="", help="further options of insert-ad, as one string "
                    "(e.g. \"--occlusion-check off\")")
    args = ap.parse_args()
    options = shlex.split(args.options)
    out = Path(args.out)
    poster, ad, backdrop, texture = scene()
    rows = []
    for v in VARIANTS:
        if args.variants and v.name not in args.variants.split(","):
            continue
        d = out / v.name
        render_pair(v, args.frames, d, poster, ad, backdrop, texture)
        nm_core.save_image(d / "poster.png", poster)
        nm_core.save_image(d / "ad.png", ad)
        tsecs = run_cli("track", d / "video.mp4", "--marker", d / "poster.png", "-o", d / "track.json",
                        "--method", args.method, "--overwrite", "--quiet")
        frames = json.loads((d / "track.json").read_text())["tracks"][0]["frames"]
        vis = np.array([f["visible"] for f in frames])
        corners = np.array([f["corners"] if f["visible"] else [[np.nan] * 2] * 4 for f in frames], float)
        for k, extra in enumerate(((), *v.extra)):
            name = "insert.mp4" if not extra else f"insert_{k}.mp4"
            secs = run_cli("insert-ad", d / "video.mp4", "--marker", d / "poster.png", "--ad", d / "ad.png",
                           "-o", d / name, "--method", args.method, "--overwrite", "--quiet", *options, *extra,
                           *(("--debug", d / "debug.mp4") if not extra else ()))
            r = score(d / name, d, corners, vis, secs)
            r["track_fps"] = len(frames) / tsecs
            rows.append((v.name, f"markeredit ({args.method}{', ' + ' '.join(extra) if extra else ''})", r))
        bc, bv, bs = sift_paste(d / "video.mp4", poster, ad, d / "baseline.mp4")
        rb = score(d / "baseline.mp4", d, bc, bv, bs)
        rb["track_fps"] = float("nan")
        rows.append((v.name, "per-frame SIFT+H paste", rb))
    print(f"{args.frames} frames per variant, {W}x{H}; PSNR over the poster region against the twin")
    print("| variant | method | PSNR luma | worst frame | PSNR RGB | PSNR in occluders | PSNR at the outline "
          "| corner RMSE (px) | jitter (px) | lost frames | noise / twin's | fps insert-ad | fps track |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, meth, r in rows:
        occ = f"{r['psnr_occluder']:.2f}" if np.isfinite(r["psnr_occluder"]) else "-"
        print(f"| {name} | {meth} | {r['psnr_luma']:.2f} | {r['psnr_luma_worst']:.2f} | {r['psnr_rgb']:.2f} | {occ} "
              f"| {r['psnr_outline']:.2f} | {r['corner_rmse']:.3f} | {r['jitter']:.3f} | {r['lost']} | {r['noise']:.2f} / {r['noise_twin']:.2f} "
              f"| {r['fps']:.1f} | {r['track_fps']:.1f} |")
    (out / "results.json").write_text(json.dumps([{"variant": a, "method": b, **c} for a, b, c in rows], indent=1))


if __name__ == "__main__":
    main()
