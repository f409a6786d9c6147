"""Stress benchmark: many randomised clips per hard condition, reported by their worst clip.

    python benchmarks/stress.py [--clips 8] [--frames 60] [--methods sift-h+flow,hybrid]
                                [--conditions dim,dim-occluder,fast-folds,real-dim]
                                [--data ../shared/data/videos] [--out data/stress]

One render per condition is a benchmark that can be tuned to without knowing it. Here every
clip draws its poster and its ad from the built-in test pool (``builtin:test``: photos and
generated posters no training run sees), and its backdrop, the poster's motion, the camera's
pan, the light and the noise from its own seed. The seeds are fixed (``SEED``, then one per
clip) so runs compare.

Conditions (640x480, 30 fps):

- ``dim``: the light falls from 120% of full (highlights clip) to 25-30% and back, with a side
  light sweeping across the poster over soft shading, and sensor noise both constant (read
  noise) and growing with the signal (shot noise) and with the camera's gain as the light falls;
- ``dim-occluder``: the same, with a skin-coloured blob sweeping across the poster through the
  dimmest frames;
- ``fast-folds``: a thin-plate bend that changes quickly while the poster moves fast, with the
  motion blur of a shutter open the whole frame interval;
- ``real-dim``: every clip of ``--data`` dimmed to 25% and back (side light, growing noise),
  then measured as ``real_footage.py`` measures real clips (edit survival, spill, alignment).

Each rendered clip has a ground-truth twin in which the poster is already replaced by the ad.
Per condition and method: PSNR (luma, over the poster where nothing covers it) against the
twin, the mean over clips and the worst clip, and the worst frame of any clip; frames lost
(the track does not see the poster while it is in view), in all and in the worst clip;
*print-through*, the share of the ad's footprint where the output shows the poster rather
than the ad; *spill*, the share of the frames' pixels more than 3 px outside the poster that
the insert changed; the insert-ad speed (frames per second, start-up included).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

import nm_core
from markeredit.composite import fit_ad
from markeredit.video import VideoWriter, probe, read_frames
from nm_core.geometry import marker_corners
from nm_core.synth.photometric import shading_field
from nm_core.synth.pool import ImagePool
from nm_core.synth.warps import TPS, Warp
from video_benchmark import SKIN, averaged_render, psnr, run_cli   # the renders' shared pieces

W, H = 640, 480
FPS = 30
SEED = 2029                # the benchmark's seeds: SEED, condition, clip
PEAK = 1.2                 # brightest light (highlights clip)
SPILL_PX = 3               # frame pixels outside the poster that still count as on it
SHOWN = 0.1                # share of the poster in the frame for it to count as in view
DIFFERS = 30.0             # luma levels between poster and ad for a pixel to tell them apart
SYNTHETIC = ("dim", "dim-occluder", "fast-folds")
# also rendered for other benchmarks (keyframes.py), in full light: a flat poster, and one that bends
RENDERED = (*SYNTHETIC, "planar", "bending")


@dataclass(frozen=True)
class Scene:
    """One clip's random draw."""

    poster: np.ndarray         # (MH, MW, 3)
    ad: np.ndarray
    backdrop: np.ndarray       # (BH, BW, 3), wider than the frame: the camera pans over it
    motion: np.ndarray         # pose parameters, see ``pose``
    pan: tuple[float, float]   # amplitude (share of the slack), phase
    floor: float               # the dimmest light level
    turn: float                # side light: turns per clip
    read: float                # read noise sigma (levels)
    shot: float                # shot noise: sigma^2 per level of signal
    gain_noise: float          # extra sigma at the dimmest point (the camera's gain)
    bend: np.ndarray           # fold amplitudes (9, 2) of the TPS control points
    bend_speed: float          # fold cycles per clip
    blob: np.ndarray           # occluder path: start and end (2, 2) in frame px, radii (2,)
    seed: int


def draw(condition: str, k: int, pool: ImagePool) -> Scene:
    seed = SEED * 1000 + RENDERED.index(condition) * 100 + k
    rng = np.random.default_rng(seed)
    mh, mw = int(rng.integers(240, 320)), int(rng.integers(300, 420))
    poster, idx = pool.marker(rng, mh, mw)
    ad, _ = pool.marker(rng, mh, mw)
    backdrop = pool.background(rng, 735, 1100, exclude=idx)
    fast = condition == "fast-folds"
    motion = np.concatenate([
        rng.uniform(40, 110, 1), rng.uniform(15, 50, 1),        # centre amplitude x, y
        rng.uniform(0, 2 * np.pi, 3),                          # phases: x, y, turn
        rng.uniform(1.0, 1.8, 1) if fast else rng.uniform(0.7, 1.3, 1),   # cycles per clip
        rng.uniform(0.6, 0.85, 1), rng.uniform(0.05, 0.2, 1),  # scale and its swing
        rng.uniform(0.05, 0.35, 1), rng.uniform(0.08, 0.25, 1),  # rotation, tilt amplitude
    ])
    g = np.zeros((9, 2))
    g[[1, 3, 4, 5, 7]] = rng.uniform(-1, 1, (5, 2))
    start = np.array([rng.uniform(-0.3, 0.1), rng.uniform(0.2, 0.8)]) * [W, H]
    end = np.array([rng.uniform(0.9, 1.3), rng.uniform(0.2, 0.8)]) * [W, H]
    if rng.random() < 0.5:
        start[0], end[0] = W - start[0], W - end[0]
    return Scene(poster, ad, backdrop, motion, (float(rng.uniform(0.2, 0.45)), float(rng.uniform(0, 2 * np.pi))),
                 float(rng.uniform(0.25, 0.30)), float(rng.uniform(0.5, 1.5)),
                 float(rng.uniform(1.5, 2.5)), float(rng.uniform(0.02, 0.06)), float(rng.uniform(2.0, 5.0)),
                 g * rng.uniform(0.08, 0.14),
                 float(rng.uniform(0.5, 1.0) if condition == "bending" else rng.uniform(2.0, 3.5)),
                 np.array([*start, *end, rng.uniform(30, 45), rng.uniform(45, 65)]), seed)


def pose(s: Scene, t: float) -> np.ndarray:
    """Marker->frame homography ``(3, 3)`` at time t in [0, 1]."""
    mh, mw = s.poster.shape[:2]
    ax, ay, px, py, pa, cyc, sc, swing, rot, tilt = s.motion
    w = 2 * np.pi * cyc * t
    cx, cy = W / 2 + ax * np.sin(w + px), H / 2 + ay * np.sin(2 * w + py)
    scale = (sc + swing * np.cos(w)) * min(W / mw, H / mh) * 0.8
    a = rot * np.sin(w + pa)
    src = np.float32([[-0.5, -0.5], [mw - 0.5, -0.5], [mw - 0.5, mh - 0.5], [-0.5, mh - 0.5]])
    rel = (src - [mw / 2 - 0.5, mh / 2 - 0.5]) * scale
    rel[:, 1] *= 1 + tilt * np.sin(w + 1.0) * np.sign(rel[:, 0]) * 0.6
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    dst = rel @ R.T + [cx, cy]
    return cv2.getPerspectiveTransform(src, dst.astype(np.float32)).astype(np.float64)


def fold(s: Scene, t: float) -> TPS:
    g = np.linspace(-1, 1, 3)
    src = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    return TPS.fit(src, src + s.bend * np.sin(2 * np.pi * s.bend_speed * t + np.arange(9)[:, None]))


def light(s: Scene, t: float, rng_field: np.ndarray) -> tuple[np.ndarray, float]:
    """Gain ``(H, W)`` and light level at time t: PEAK down to the floor and back, a side
    light sweeping across over soft shading."""
    level = PEAK - (PEAK - s.floor) * np.sin(np.pi * t) ** 1.5
    xs = np.linspace(-1, 1, W, dtype=np.float32)[None, :]
    ys = np.linspace(-1, 1, H, dtype=np.float32)[:, None]
    a = 2 * np.pi * s.turn * t
    side = np.exp(0.5 * (xs * np.cos(a) + 0.6 * ys * np.sin(a)))
    return level * side * rng_field, float(level)


def noisy(f: np.ndarray, level: float, s: Scene, rng: np.random.Generator, floor: float) -> np.ndarray:
    """Sensor noise on a picture ``f`` float: read noise, shot noise growing with the signal,
    and the camera's gain noise growing as the light falls to ``floor``."""
    gain = s.gain_noise * float(np.clip((1.0 - level) / (1.0 - floor), 0, 1))
    sigma = np.sqrt((s.read + gain) ** 2 + s.shot * np.maximum(f, 0))
    return np.clip(f + rng.normal(0, 1, f.shape) * sigma + 0.5, 0, 255).astype(np.uint8)


def blob(s: Scene, t: float) -> np.ndarray:
    """The occluder's alpha ``(H, W)`` at time t, anti-aliased: it crosses from 0.3 to 0.7."""
    u = float(np.clip((t - 0.3) / 0.4, 0, 1))
    c = s.blob[:2] * (1 - u) + s.blob[2:4] * u
    m = np.zeros((4 * H, 4 * W), np.uint8)
    if 0 < u < 1:
        cv2.ellipse(m, (int(4 * c[0]), int(4 * c[1])), (int(4 * s.blob[4]), int(4 * s.blob[5])),
                    30 * u, 0, 360, 1, -1)
    return cv2.resize(m.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)



def render_clip(condition: str, s: Scene, n: int, folder: Path) -> None:
    """Write ``video.mp4``, ``poster.png``, ``ad.png`` and the truth: ``twin.npy`` (frames with the
    ad in place), ``mask.npy`` (poster pixels not covered), ``occluded.npy`` (poster pixels the
    occluder covers), ``shown.npy`` (share in view), ``corners.npy`` (the poster's outer
    corners per frame ``(n, 4, 2)``: a fold leaves them where the pose puts them)."""
    folder.mkdir(parents=True, exist_ok=True)
    mh, mw = s.poster.shape[:2]
    adl = fit_ad(s.ad, mh, mw, "stretch").rgb
    twin = np.lib.format.open_memmap(folder / "twin.npy", "w+", np.uint8, (n, H, W, 3))
    masks = np.lib.format.open_memmap(folder / "mask.npy", "w+", np.bool_, (n, H, W))
    covered = np.lib.format.open_memmap(folder / "occluded.npy", "w+", np.bool_, (n, H, W))
    shown = np.zeros(n)
    field = shading_field(np.random.default_rng(s.seed + 7), H, W, 0.3)
    writer = VideoWriter(folder / "video.mp4", W, H, FPS, crf=12)
    bh, bw = s.backdrop.shape[:2]
    dim = condition in ("dim", "dim-occluder")
    bent = condition in ("fast-folds", "bending")
    corners = np.zeros((n, 4, 2))
    for i in range(n):
        t = i / max(n - 1, 1)
        x0 = int((bw - W) * (0.5 + s.pan[0] * np.sin(2 * np.pi * t + s.pan[1])))
        y0 = (bh - H) // 2
        bg = np.ascontiguousarray(s.backdrop[y0:y0 + H, x0:x0 + W])
        dt = 1.0 / max(n - 1, 1)
        subs = [t]
        if condition == "fast-folds":   # a shutter open the whole interval, sampled every 2 px of motion
            a, b = (marker_corners(pose(s, t + dt * e), mh, mw) for e in (-0.5, 0.5))
            k = int(np.clip(np.ceil(np.abs(b - a).max() / 2), 5, 24))
            subs = [t + dt * (j / (k - 1) - 0.5) for j in range(k)]
        warps = [Warp(pose(s, u), (mh, mw), fold(s, u) if bent else None, "tps") for u in subs]
        corners[i] = marker_corners(pose(s, t), mh, mw)
        occ = blob(s, t) if condition == "dim-occluder" else np.zeros((H, W), np.float32)
        gain, level = light(s, t, field) if dim else (field ** 0.3, 1.0)
        out = []
        for pic in (s.poster, adl):
            f, alpha = averaged_render(pic, bg, warps)
            f = (f * (1 - occ[..., None]) + SKIN * occ[..., None]) * gain[..., None]
            out.append(noisy(f, level, s, np.random.default_rng([s.seed, i]), s.floor))
        writer.write(out[0])
        twin[i] = out[1]
        masks[i] = (alpha > 0.5) & (occ < 0.5)
        covered[i] = (alpha > 0.5) & (occ >= 0.5)
        area = cv2.contourArea(marker_corners(pose(s, t), mh, mw).astype(np.float32))
        shown[i] = float((alpha > 0.5).sum()) / max(area, 1.0)
    writer.close()
    twin.flush()
    masks.flush()
    covered.flush()
    np.save(folder / "corners.npy", corners)
    np.save(folder / "shown.npy", np.minimum(shown, 1.0))
    nm_core.save_image(folder / "poster.png", s.poster)
    nm_core.save_image(folder / "ad.png", adl)


def luma(im: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY).astype(np.float32)


def score(out: Path, folder: Path) -> dict:
    """PSNR (luma) per frame over the uncovered poster, print-through and spill."""
    twin = np.load(folder / "twin.npy", mmap_mode="r")
    masks = np.load(folder / "mask.npy", mmap_mode="r")
    inner = lambda m: cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * SPILL_PX + 1, 2 * SPILL_PX + 1))
    psnrs, through, spill = [], [], []
    for i, (f, src) in enumerate(zip(read_frames(out), read_frames(folder / "video.mp4"))):
        m = inner(masks[i])
        yo, yt, ys = luma(f), luma(twin[i]), luma(src)
        if m.sum() > 100:
            psnrs.append(psnr(yo, yt, m))
            tell = m & (np.abs(yt - ys) > DIFFERS)
            if tell.sum() > 100:
                through.append(float((np.abs(yo - ys) < np.abs(yo - yt))[tell].mean()))
        outside = ~cv2.dilate(masks[i].astype(np.uint8), grow).astype(bool)
        spill.append(float(((np.abs(yo - ys) > 24) & outside).mean()))
    return {"psnr": psnrs, "through": through, "spill": spill}


def cli(*args) -> float:
    """Run a markeredit command, replacing its outputs; its wall time in seconds."""
    return run_cli(*args, "--overwrite", "--quiet")


def run_synthetic(condition: str, method: str, clips: int, frames: int, out: Path, pool: ImagePool) -> dict:
    rows = []
    for k in range(clips):
        d = out / condition / f"clip{k}"
        if not (d / "shown.npy").is_file() or len(np.load(d / "shown.npy")) != frames:
            render_clip(condition, draw(condition, k, pool), frames, d)
        extra = [] if method == "default" else ["--method", method]
        tag = method.replace("+", "_")
        cli("track", d / "video.mp4", "--marker", d / "poster.png", "-o", d / f"track_{tag}.json", *extra)
        secs = cli("insert-ad", d / "video.mp4", "--marker", d / "poster.png", "--ad", d / "ad.png",
                   "-o", d / f"insert_{tag}.mp4", *extra)
        vis = np.array([f["visible"] for f in json.loads((d / f"track_{tag}.json").read_text())["tracks"][0]["frames"]])
        r = score(d / f"insert_{tag}.mp4", d)
        r["lost"] = int(((np.load(d / "shown.npy") >= SHOWN) & ~vis).sum())
        r["fps"] = frames / secs
        rows.append(r)
    return {
        "psnr_mean": float(np.mean([np.mean(r["psnr"]) for r in rows])),
        "psnr_worst_clip": float(np.min([np.mean(r["psnr"]) for r in rows])),
        "psnr_worst_frame": float(np.min([np.min(r["psnr"]) for r in rows])),
        "lost": int(sum(r["lost"] for r in rows)), "lost_worst_clip": int(max(r["lost"] for r in rows)),
        "through_mean": float(np.mean([np.mean(r["through"]) for r in rows if r["through"]])),
        "through_worst_frame": float(np.max([np.max(r["through"]) for r in rows if r["through"]])),
        "spill_worst_frame": float(np.max([np.max(r["spill"]) for r in rows])),
        "fps": float(np.mean([r["fps"] for r in rows])),
        "clips": [{"psnr": float(np.mean(r["psnr"])), "lost": r["lost"]} for r in rows],
    }


def dim_real(src: Path, dst: Path, frames: int | None, seed: int) -> Path:
    """``src`` dimmed to 25% of its light and back, with a side light and noise growing as it
    falls, written losslessly to ``dst`` (at most ``frames`` frames)."""
    if dst.is_file():
        return dst
    info = probe(src)
    n = min(info.frames, frames or info.frames)
    field = shading_field(np.random.default_rng(seed), info.height, info.width, 0.25)
    xs = np.linspace(-1, 1, info.width, dtype=np.float32)[None, :]
    ys = np.linspace(-1, 1, info.height, dtype=np.float32)[:, None]
    tmp = dst.with_name(dst.stem + ".part.mp4")
    w = VideoWriter(tmp, info.width, info.height, info.rate, crf=0)
    try:
        for i, f in enumerate(read_frames(src)):
            if i >= n:
                break
            t = i / max(n - 1, 1)
            level = 1.0 - 0.75 * np.sin(np.pi * t)
            a = 2 * np.pi * t
            gain = level * field * np.exp(0.4 * (xs * np.cos(a) + 0.6 * ys * np.sin(a)))
            g = f.astype(np.float32) * gain[..., None]
            sigma = np.sqrt((1.5 + 4.0 * (1.0 - level) / 0.75) ** 2 + 0.04 * g)
            noise = np.random.default_rng([seed, i]).normal(0, 1, g.shape) * sigma
            w.write(np.clip(g + noise + 0.5, 0, 255).astype(np.uint8))
    finally:
        w.close()
    tmp.replace(dst)
    return dst


def run_real(method: str, data: Path, frames: int, out: Path) -> list[dict]:
    import real_footage   # the real-footage measures, run on the dimmed copies

    rows: list = []
    results = []
    real_footage.OPTIONS[:] = []
    (out / "real-dim").mkdir(parents=True, exist_ok=True)
    ad = out / "ad.png"
    nm_core.save_image(ad, real_footage.ad_picture())
    for k, clip in enumerate(sorted(data.glob("*.mp4"))):
        dimmed = dim_real(clip, out / "real-dim" / f"{clip.stem}.mp4", frames, SEED + k)
        t = time.perf_counter()
        res = real_footage.run_clip(dimmed, out / "real-dim" / method.replace("+", "_"), None,
                                    None if method == "default" else method, ad, rows,
                                    config=real_footage.clip_config(clip, (probe(clip).height, probe(clip).width)))
        results.append({"clip": clip.stem, "seconds": time.perf_counter() - t, **res})
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=8, help="rendered clips per condition")
    ap.add_argument("--frames", type=int, default=60, help="frames per rendered clip (and at most per real clip)")
    ap.add_argument("--methods", default="default", help="comma-separated: default (the commands' own), hybrid, sift-h+flow, neural, ...")
    ap.add_argument("--conditions", default=",".join((*SYNTHETIC, "real-dim")))
    ap.add_argument("--data", default="../shared/data/videos", help="real clips for real-dim (skipped if absent)")
    ap.add_argument("--out", default="data/stress")
    a = ap.parse_args()
    out = Path(a.out)
    pool = ImagePool("builtin:test")
    results: dict = {}
    for method in a.methods.split(","):
        for cond in a.conditions.split(","):
            if cond in SYNTHETIC:
                results[(cond, method)] = run_synthetic(cond, method, a.clips, a.frames, out, pool)
            elif cond == "real-dim" and Path(a.data).is_dir():
                results[(cond, method)] = run_real(method, Path(a.data), a.frames, out)
    print(f"{a.clips} clips per condition, {a.frames} frames, {W}x{H}; PSNR (luma) against the twin, "
          "over the poster where nothing covers it")
    print("| condition | method | PSNR mean | worst clip | worst frame | frames lost (worst clip) "
          "| print-through mean / worst frame | spill worst frame | fps insert-ad |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (cond, method), r in results.items():
        if cond in SYNTHETIC:
            print(f"| {cond} | {method} | {r['psnr_mean']:.2f} | {r['psnr_worst_clip']:.2f} | "
                  f"{r['psnr_worst_frame']:.2f} | {r['lost']} ({r['lost_worst_clip']}) | "
                  f"{r['through_mean']:.3f} / {r['through_worst_frame']:.3f} | {r['spill_worst_frame']:.4f} | "
                  f"{r['fps']:.1f} |")
    real = [(m, r) for (c, m), r in results.items() if c == "real-dim"]
    if real:
        print("\nreal clips dimmed to 25% and back: edit survival where nothing crosses the edit")
        print("| clip | method | command | survival median | 5th pct | worst | frames lost | fps |")
        print("|---|---|---|---|---|---|---|---|")
        for method, rs in real:
            for r in rs:
                for cmd in ("propagate", "insert-ad"):
                    c = r[cmd]
                    print(f"| {r['clip']} | {method} | {cmd} | {c['median']:.3f} | {c['p5']:.3f} | "
                          f"{c['worst']:.3f} | {r['lost']} | {c['fps']:.1f} |")
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(
        [{"condition": c, "method": m, "result": r} for (c, m), r in results.items()], indent=1))


if __name__ == "__main__":
    main()
