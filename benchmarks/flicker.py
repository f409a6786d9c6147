"""Temporal stability of the inserts of a video-benchmark run: flicker against the twin.

For each variant folder written by ``video_benchmark.py``, and each insert in it: the error
image (insert minus twin, luma, blurred over 3 px so that single-pixel noise drops out) and
its second difference over time at the same frame pixels, RMS over the poster (eroded by 7 px,
in all three frames). A light estimate that wobbles from frame to frame shows here; a
steady error does not. Beside it the floor: the same measure for a perfect insert, whose only
error is the twin's own camera noise (the videos' sigma of 2 levels, drawn afresh).

    python benchmarks/flicker.py [data/video_bench]
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

from markeredit.video import read_frames


def _luma(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY).astype(np.float32)


def flicker(errors, masks) -> float:
    """RMS over frames and masked pixels of the second temporal difference of the blurred
    error images (both iterables of ``(H, W)``)."""
    errs, ms, out = [], [], []
    for e, m in zip(errors, masks):
        errs.append(cv2.GaussianBlur(e, (0, 0), 3))
        ms.append(cv2.erode(m.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool))
        if len(errs) == 3:
            both = ms[0] & ms[1] & ms[2]
            out.append(float(((errs[2] - 2 * errs[1] + errs[0])[both] ** 2).mean()))
            errs.pop(0)
            ms.pop(0)
    return float(np.sqrt(np.mean(out)))


def main() -> None:
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "data/video_bench")
    # the run's own names of its inserts, in the order it wrote them: insert.mp4, insert_1.mp4, ...
    # then the per-frame paste (baseline.mp4)
    names: dict[str, list[str]] = {}
    for r in json.loads((root / "results.json").read_text()):
        names.setdefault(r["variant"], []).append(r["method"])
    print("| variant | method | flicker (levels) | floor: camera noise only |")
    print("|---|---|---|---|")
    for d in sorted(p for p in root.iterdir() if (p / "twin.npy").is_file()):
        twin = np.load(d / "twin.npy", mmap_mode="r")
        masks = np.load(d / "mask.npy", mmap_mode="r")
        rng = np.random.default_rng(0)
        floor = flicker((rng.normal(0, 2.0, twin.shape[1:3]).astype(np.float32) for _ in range(len(twin))), masks)
        methods = names.get(d.name, [])
        videos = [d / ("insert.mp4" if k == 0 else f"insert_{k}.mp4") for k in range(len(methods) - 1)]
        for video, method in zip(videos + [d / "baseline.mp4"], methods):
            errs = (_luma(f) - _luma(twin[i]) for i, f in enumerate(read_frames(video)))
            print(f"| {d.name} | {method} | {flicker(errs, masks):.2f} | {floor:.2f} |")


if __name__ == "__main__":
    main()
