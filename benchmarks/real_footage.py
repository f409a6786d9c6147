"""markeredit on real footage, with no ground truth: do edits and inserts survive, and stay on
the surface?

    python benchmarks/real_footage.py [--data DIR] [--out data/real_footage] [--clips a.mp4,b.mp4]
                                      [--frames N] [--method M]

For every clip of ``--data`` (a folder of test footage; by default ``../shared/data/videos``
when present), the benchmark takes frame 0 as the keyframe and a *surface*, a rectangle of it
(a built-in table for known clips, ``<clip>.json`` beside the clip with ``{"region": [x, y, w,
h], "edit": [x, y, w, h], "crossed": [[first, last], ...]}``, or else the middle half of the
frame), and runs, as a user would, with the default method unless ``--method``:

- ``propagate``: a solid red box with white text drawn on frame 0 inside the surface (``edit``,
  by default its middle third), carried through the clip;
- ``insert-ad``: the surface cropped from frame 0 is the marker, a photo bundled with
  scikit-image the ad;
- each with ``--occlusion on`` and ``--occlusion off``, and ``track --maps`` for the outline.

Per frame (``per_frame.csv``) and summarised per clip and command (median, 5th percentile,
share of frames below 0.8):

- *footprint*: the pixels the edit changes in the ``--occlusion off`` output (any channel
  more than ``FOOTPRINT`` levels from the input frame, also on average over the pixel's
  neighbours, in blobs of ``MIN_BLOB`` pixels or more: re-encoding alone moves isolated pixels
  of a sharp print that far);
- *survival*: the share of the footprint that the ``--occlusion on`` output still shows (it
  moves the pixel at least half as far from the input as the occlusion-off output does);
- *spill*: footprint pixels more than ``SPILL_PX`` pixels outside the tracked outline of the
  surface (the border of the track's dense map, extrapolated to the marker's pixel edges);
  a frame with a footprint and no track is all spill;
- *flicker*: RMS of the second difference over time of the edit's mean colour (RGB) in the
  occlusion-on output (a light estimate or a matte that wobbles shows here), and its ratio to
  the same measure of the input frames over the same pixels (the frame's own flicker on the
  marker beneath: a real change of light, the camera's exposure);
- frames lost (the track did not see the surface) and frames per second (start-up included);
- *alignment* of the track: per frame, the band correlation (``nm_core.metrics``) of the
  surface as cropped from frame 0 with the frame pulled back along the track's map (median and
  5th percentile). Survival cannot see a track that slides over the surface, as both outputs
  slide alike; alignment can: a few pixels off, the print's detail no longer lines up.

Frames listed as ``crossed`` (something real passes in front of the edit there, judged by
eye) are reported apart: a low survival there is the occluder kept in front, as it should be.
A contact sheet per clip (``<clip>_worst.png``) shows the worst frames of each command: the
input, the occlusion-off and the occlusion-on output, side by side.
"""
from __future__ import annotations

import argparse
import csv
import json
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from markeredit.video import VideoWriter, probe, read_frames
from nm_core.geometry import inside
from nm_core.images import load_image, save_image
from nm_core.metrics import band_correlation

FOOTPRINT = 24     # levels an output pixel must move from the input to be part of the edit
SPILL_PX = 3.0     # frame pixels beyond the tracked outline that still count as on it
STRIDE = 4         # marker pixels between the saved map's samples
MIN_BLOB = 20      # pixels: smaller blobs of change are the codec's, not the edit's


@dataclass(frozen=True)
class Clip:
    region: tuple[int, int, int, int]                 # x, y, w, h of the surface in frame 0
    edit: tuple[int, int, int, int] | None = None     # the drawn box (None: the region's middle)
    crossed: tuple[tuple[int, int], ...] = ()         # frame ranges where something covers the edit


# The surfaces of the known clips of the test footage, chosen by looking at frame 0.
KNOWN = {
    "bruegel.mp4": Clip((190, 165, 140, 110)),
    "hoodie_teddy.mp4": Clip((40, 0, 300, 110), edit=(130, 25, 120, 45)),
    "bank_window_720p.mp4": Clip((450, 185, 280, 380)),
    "street_sign_720p.mp4": Clip((432, 212, 306, 480), crossed=((90, 110),)),
}


@dataclass
class Series:
    survival: list = field(default_factory=list)
    spill: list = field(default_factory=list)
    footprint: list = field(default_factory=list)
    colour: list = field(default_factory=list)   # the output's mean RGB over the footprint
    under: list = field(default_factory=list)    # the input's, over the same pixels


def clip_config(path: Path, frame_hw: tuple[int, int]) -> Clip:
    side = path.with_suffix(".json")
    if side.is_file():
        d = json.loads(side.read_text())
        return Clip(tuple(d["region"]), tuple(d["edit"]) if d.get("edit") else None,
                    tuple(tuple(r) for r in d.get("crossed", ())))
    if path.name in KNOWN:
        return KNOWN[path.name]
    H, W = frame_hw
    return Clip((W // 4, H // 4, W // 2, H // 2))


def edit_box(c: Clip) -> tuple[int, int, int, int]:
    if c.edit is not None:
        return c.edit
    x, y, w, h = c.region
    return x + w // 3, y + h // 3, w // 3, h // 3


def draw_edit(frame: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """A solid red box with white text: what a user might stamp on a print."""
    x, y, w, h = box
    out = frame.copy()
    cv2.rectangle(out, (x, y), (x + w - 1, y + h - 1), (220, 30, 30), -1)
    scale = max(0.3, min(w / 110, h / 40))
    cv2.putText(out, "EDIT", (x + w // 8, y + int(h * 0.7)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                (255, 255, 255), max(1, int(2 * scale)), cv2.LINE_AA)
    return out


def ad_picture() -> np.ndarray:
    import skimage.data

    return np.ascontiguousarray(skimage.data.astronaut())


OPTIONS: list[str] = []   # further options of insert-ad and propagate (--options)


def cli(*args, method: str | None) -> float:
    """Run a markeredit command; returns its wall time in seconds."""
    extra = ["--method", method] if method else []
    if args[0] != "track":
        extra += OPTIONS
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "markeredit", *map(str, args), *extra, "--overwrite", "--quiet"],
                   check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def outlines(maps: Path, frame_hw: tuple[int, int], marker_hw: tuple[int, int]) -> list[np.ndarray | None]:
    """Per frame, the mask ``(H, W)`` bool of the tracked surface grown by SPILL_PX, or None
    where the track did not see it."""
    z = np.load(maps)
    m, s = z["maps_0"], int(z["stride"])
    hm, wm = marker_hw
    H, W = frame_hw
    out = []
    for g in m:
        if not np.isfinite(g).all():
            out.append(None)
            continue
        # extrapolate the sampled grid to the marker's pixel edges (-0.5 and size - 0.5)
        xs = np.arange(g.shape[1]) * s
        ys = np.arange(g.shape[0]) * s
        fx0, fx1 = 0.5 / s, (wm - 0.5 - xs[-1]) / s
        fy0, fy1 = 0.5 / s, (hm - 0.5 - ys[-1]) / s
        top = g[0] - fy0 * (g[1] - g[0])
        bottom = g[-1] + fy1 * (g[-1] - g[-2])
        left = g[:, 0] - fx0 * (g[:, 1] - g[:, 0])
        right = g[:, -1] + fx1 * (g[:, -1] - g[:, -2])
        top = np.concatenate([[top[0] - fx0 * (top[1] - top[0])], top, [top[-1] + fx1 * (top[-1] - top[-2])]])
        bottom = np.concatenate([[bottom[0] - fx0 * (bottom[1] - bottom[0])], bottom,
                                 [bottom[-1] + fx1 * (bottom[-1] - bottom[-2])]])
        poly = np.concatenate([top, right, bottom[::-1], left[::-1]])
        mask = np.zeros((H, W), np.uint8)
        cv2.fillPoly(mask, [np.round(poly * 8).astype(np.int32)], 1, cv2.LINE_8, shift=3)
        r = int(np.ceil(SPILL_PX))
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        out.append(mask.astype(bool))
    return out


def alignment(video: Path, marker: Path, maps: Path) -> np.ndarray:
    """Per frame, the band correlation of ``marker`` (the surface as in frame 0) with the frame
    pulled back along the track's map (``maps``, sampled every ``stride`` marker pixels and
    interpolated back to every pixel); NaN where the track did not see the surface."""
    z = np.load(maps)
    grids, s = z["maps_0"], int(z["stride"])
    mk = load_image(marker)
    hm, wm = mk.shape[:2]
    mx, my = np.meshgrid(np.arange(wm, dtype=np.float32) / s, np.arange(hm, dtype=np.float32) / s)
    out = []
    for g, f in zip(grids, read_frames(video)):
        if not np.isfinite(g).all():
            out.append(np.nan)
            continue
        m = cv2.remap(g.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out.append(band_correlation(mk, f, m, inside(m, *f.shape[:2])))
    return np.array(out)


def footprint(diff: np.ndarray) -> np.ndarray:
    """The pixels an edit changes, from the per-pixel change ``(H, W)`` of the occlusion-off
    output: more than FOOTPRINT levels, also over a pixel's neighbours, in a blob of at least
    MIN_BLOB pixels (re-encoding alone moves single pixels of a sharp print as far)."""
    d = cv2.GaussianBlur(diff.astype(np.float32), (0, 0), 1.0)
    m = ((d > FOOTPRINT) & (diff > FOOTPRINT)).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= MIN_BLOB
    big[0] = False
    return big[lab]


def measure(video: Path, off: Path, on: Path, masks: list[np.ndarray | None]) -> Series:
    s = Series()
    for i, (f, a, b) in enumerate(zip(read_frames(video), read_frames(off), read_frames(on))):
        f16 = f.astype(np.int16)
        d_off = np.abs(a.astype(np.int16) - f16).max(-1)
        d_on = np.abs(b.astype(np.int16) - f16).max(-1)
        foot = footprint(d_off)
        n = int(foot.sum())
        s.footprint.append(n)
        if n == 0:
            s.survival.append(np.nan)
            s.spill.append(0)
            s.colour.append(np.full(3, np.nan))
            s.under.append(np.full(3, np.nan))
            continue
        s.survival.append(float((d_on[foot] * 2 >= d_off[foot]).mean()))
        mask = masks[i] if i < len(masks) else None
        s.spill.append(n if mask is None else int((foot & ~mask).sum()))
        s.colour.append(b[foot].astype(np.float64).mean(0))
        s.under.append(f[foot].astype(np.float64).mean(0))
    return s


def summary(surv: np.ndarray) -> tuple[float, float, float]:
    v = surv[np.isfinite(surv)]
    if len(v) == 0:
        return np.nan, np.nan, np.nan
    return float(np.median(v)), float(np.percentile(v, 5)), float((v < 0.8).mean())


def flicker(colours: list) -> float:
    """RMS over frames and channels of the second temporal difference of mean colours ``(n, 3)``."""
    v = np.array(colours, np.float64).reshape(-1, 3)
    d2 = v[2:] - 2 * v[1:-1] + v[:-2]
    d2 = d2[np.isfinite(d2).all(1)]
    return float(np.sqrt(np.mean(d2 ** 2))) if len(d2) else np.nan


def worst_sheet(video: Path, off: Path, on: Path, picks: list[int], out: Path, width: int = 960) -> None:
    rows = []
    for i, (f, a, b) in enumerate(zip(read_frames(video), read_frames(off), read_frames(on))):
        if i in picks:
            row = np.concatenate([f, a, b], 1)
            s = width / row.shape[1]
            row = cv2.resize(row, (width, int(round(row.shape[0] * s))), interpolation=cv2.INTER_AREA)
            cv2.putText(row, f"#{i}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 0), 2, cv2.LINE_AA)
            rows.append(row)
    if rows:
        save_image(out, np.concatenate(rows, 0))


def trimmed(src: Path, n: int | None, out: Path) -> Path:
    """The clip itself, or its first ``n`` frames re-encoded losslessly into ``out``."""
    info = probe(src)
    if n is None or n >= info.frames:
        return src
    dst = out / f"{src.stem}_first{n}.mp4"
    if not dst.exists():
        w = VideoWriter(dst, info.width, info.height, info.rate, crf=0)
        try:
            for i, f in enumerate(read_frames(src)):
                if i >= n:
                    break
                w.write(f)
        finally:
            w.close()
    return dst


def run_clip(path: Path, out: Path, frames: int | None, method: str | None, ad: Path, rows: list,
             config: Clip | None = None) -> dict:
    """Run and measure one clip (its surface ``config``, by default ``clip_config``'s); returns
    the table's ``lines``, per command its survival ``median``, ``p5``, ``worst`` and ``fps``,
    and the frames ``lost``."""
    video = trimmed(path, frames, out)
    info = probe(video)
    first = next(iter(read_frames(video))).copy()
    clip = config or clip_config(path, first.shape[:2])
    x, y, w, h = clip.region
    stem = path.stem
    d = out / stem
    d.mkdir(parents=True, exist_ok=True)
    marker, edit = d / "marker.png", d / "edit.png"
    save_image(marker, first[y:y + h, x:x + w])
    save_image(edit, draw_edit(first, edit_box(clip)))
    t_track = cli("track", video, "--marker", marker, "-o", d / "track.json", "--maps", d / "maps.npz",
                  "--stride", STRIDE, method=method)
    track = json.loads((d / "track.json").read_text())["tracks"][0]["frames"]
    lost = sum(not f["visible"] for f in track)
    masks = outlines(d / "maps.npz", first.shape[:2], (h, w))
    crossed = np.zeros(info.frames, bool)
    for a, b in clip.crossed:
        crossed[a:b + 1] = True
    lines = []
    result: dict = {"lost": lost}
    for cmd in ("propagate", "insert-ad"):
        runs = {}
        for occ in ("off", "on"):
            o = d / f"{cmd}_{occ}.mp4"
            args = (["propagate", video, "--marker", edit, "--region", f"{x},{y},{w},{h}"] if cmd == "propagate"
                    else ["insert-ad", video, "--marker", marker, "--ad", ad])
            runs[occ] = cli(*args, "-o", o, "--occlusion", occ, method=method)
        s = measure(video, d / f"{cmd}_off.mp4", d / f"{cmd}_on.mp4", masks)
        surv = np.array(s.survival)
        free = surv.copy()
        free[crossed[:len(free)]] = np.nan
        med, p5, below = summary(free)
        spill = np.array(s.spill)
        spilled = int((spill > 0).sum())
        for i in range(len(surv)):
            rows.append([stem, cmd, i, s.footprint[i], f"{surv[i]:.4f}", s.spill[i], int(crossed[i]), ""])
        cross = surv[crossed[:len(surv)] & np.isfinite(surv)]
        cross_txt = f"{np.median(cross):.3f}" if len(cross) else "-"
        fl, under = flicker(s.colour), flicker(s.under)
        ratio = fl / under if under > 0 else float("nan")
        lines.append(f"| {stem} | {cmd} | {med:.3f} | {p5:.3f} | {below:.3f} | {np.nanmin(free):.3f} | "
                     f"{spilled} ({int(spill.max())} px) | {cross_txt} | {fl:.2f} / {under:.2f} ({ratio:.2f}) | {lost} | "
                     f"{info.frames / runs['on']:.1f} | |")
        result[cmd] = {"median": med, "p5": p5, "worst": float(np.nanmin(free)), "fps": info.frames / runs["on"],
                       "flicker_ratio": ratio}
        order = np.argsort(np.nan_to_num(free, nan=2.0))
        picks = sorted(set(order[:4].tolist()) | set(np.argsort(-spill)[:1].tolist() if spilled else [])
                       | set(np.flatnonzero(crossed)[len(np.flatnonzero(crossed)) // 2:][:1].tolist()))
        worst_sheet(video, d / f"{cmd}_off.mp4", d / f"{cmd}_on.mp4", picks, out / f"{stem}_{cmd}_worst.png")
    fit = alignment(video, marker, d / "maps.npz")
    for i, v in enumerate(fit):
        rows.append([stem, "track", i, "", "", "", int(crossed[i]), f"{v:.4f}"])
    lines.append(f"| {stem} | track | | | | | | | | {lost} | {info.frames / t_track:.1f} | "
                 f"{np.nanmedian(fit):.3f} / {np.nanpercentile(fit, 5):.3f} |")
    return {**result, "lines": lines}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="../shared/data/videos", help="a folder of test footage (*.mp4)")
    ap.add_argument("--out", default="data/real_footage")
    ap.add_argument("--clips", default=None, help="comma-separated clip names (default: every .mp4)")
    ap.add_argument("--frames", type=int, default=None, help="only the first N frames of each clip")
    ap.add_argument("--method", default=None, help="markeredit --method (default: the CLI's default)")
    ap.add_argument("--options", default="", help="further options of insert-ad and propagate, "
                    "as one string (e.g. \"--occlusion-check off\")")
    a = ap.parse_args()
    OPTIONS[:] = shlex.split(a.options)
    data, out = Path(a.data), Path(a.out)
    clips = sorted(data.glob("*.mp4")) if a.clips is None else [data / c for c in a.clips.split(",")]
    clips = [c for c in clips if c.is_file()]
    if not clips:
        sys.exit(f"{data}: no clips to run")
    out.mkdir(parents=True, exist_ok=True)
    ad = out / "ad.png"
    save_image(ad, ad_picture())
    rows: list = []
    lines = []
    for c in clips:
        lines += run_clip(c, out, a.frames, a.method, ad, rows)["lines"]
    with open(out / "per_frame.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["clip", "command", "frame", "footprint", "survival", "spill", "crossed", "alignment"])
        wr.writerows(rows)
    print(f"method: {a.method or 'default'}; survival over frames where nothing crosses the edit; "
          f"spill: frames with footprint pixels more than {SPILL_PX:g} px outside the outline (most pixels)")
    print("| clip | command | survival median | 5th pct | share < 0.8 | worst | spill frames | "
          "survival where crossed | flicker: insert / frame (ratio) | frames lost | fps | track alignment median / 5th pct |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(lines))
    print(f"per-frame values in {out / 'per_frame.csv'}; worst frames in {out}/*_worst.png")


if __name__ == "__main__":
    main()
