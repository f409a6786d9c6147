"""Before/after pictures of the compositing effects, from the video benchmark's outputs.

    python benchmarks/video_benchmark.py            # first: renders and runs the variants
    python benchmarks/figures.py [--bench data/video_bench] [--out docs]

For each effect (occlusion, lighting, motion blur, following a bend) it picks the frame where
the effect changes the result most and writes ``docs/effect_<name>.png``: the input frame,
the insert without the effect, with it (the default), and the ground-truth twin, cropped
around the poster. For grain (off by default) it shows the middle frame's centre, enlarged.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from markeredit.video import read_frames
from nm_core.images import save_image

EFFECTS = {  # name: (variant, the run without the effect, label, the run with it, label)
    "occlusion": ("occluded", "insert_1.mp4", "--occlusion off", "insert.mp4", "markeredit (default)"),
    "lighting": ("lighting", "insert_1.mp4", "--relight off", "insert.mp4", "markeredit (default)"),
    "motion_blur": ("motion-blur", "insert_1.mp4", "--motion-blur off", "insert.mp4", "markeredit (default)"),
    "bending": ("bending", "baseline.mp4", "per-frame SIFT+H paste", "insert.mp4", "markeredit (default)"),
    "grain": ("planar", "insert.mp4", "--grain off (default)", "insert_1.mp4", "--grain on"),
}


def frame(video: Path, i: int) -> np.ndarray:
    for k, f in enumerate(read_frames(video)):
        if k == i:
            return f.copy()
    raise IndexError(i)


def label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", default="data/video_bench")
    ap.add_argument("--out", default="docs")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, (variant, off_name, off_label, on_name, on_label) in EFFECTS.items():
        d = Path(a.bench) / variant
        if not (d / off_name).exists():
            print(f"skipped {name}: run benchmarks/video_benchmark.py first")
            continue
        twin = np.load(d / "twin.npy", mmap_mode="r")
        masks = np.load(d / "mask.npy", mmap_mode="r")
        if name == "grain":      # noise is seen up close, not in the error
            i = len(masks) // 2
            ys, xs = np.nonzero(masks[i])
            cy, cx = int(ys.mean()), int(xs.mean())
            y0, y1, x0, x1 = cy - 50, cy + 50, cx - 70, cx + 70
            crop = lambda im: cv2.resize(np.ascontiguousarray(im[y0:y1, x0:x1]), None, fx=3, fy=3,
                                         interpolation=cv2.INTER_NEAREST)
        else:
            gain = []
            for i, (f_on, f_off) in enumerate(zip(read_frames(d / on_name), read_frames(d / off_name))):
                m = masks[i]
                e_on = np.abs(f_on.astype(float) - twin[i])[m].mean()
                e_off = np.abs(f_off.astype(float) - twin[i])[m].mean()
                gain.append(e_off - e_on)
            i = int(np.argmax(gain))
            ys, xs = np.nonzero(masks[i])
            pad = 20
            y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad, masks.shape[1])
            x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad, masks.shape[2])
            crop = lambda im: np.ascontiguousarray(im[y0:y1, x0:x1])
        panels = [label(crop(frame(d / "video.mp4", i)), "input"),
                  label(crop(frame(d / off_name, i)), off_label),
                  label(crop(frame(d / on_name, i)), on_label),
                  label(crop(np.asarray(twin[i])), "ground truth")]
        sheet = np.concatenate(panels, 1)
        if sheet.shape[1] > 1600:
            s = 1600 / sheet.shape[1]
            sheet = cv2.resize(sheet, (1600, int(sheet.shape[0] * s)), interpolation=cv2.INTER_AREA)
        save_image(out / f"effect_{name}.png", sheet)
        print(f"{name}: frame {i} -> {out / f'effect_{name}.png'}")


if __name__ == "__main__":
    main()
