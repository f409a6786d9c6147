"""Does MarkerNet's visibility head help the occlusion matte?

    python benchmarks/visibility.py [--frames 30] [--data DIR] [--clips a.mp4,b.mp4] [--out data/visibility]

Tracks with ``--method neural``, whose per-pixel confidence is the network's visibility head,
draws the ad as insert-ad does (occlusion on), and compares four detectors of the marker
pixels that something covers, over the marker's area in every frame:

- *matte*: the compositor's occlusion matte (over 0.5);
- *network*: the visibility head below ``VISIBLE``;
- *both*: covered where both say so; *either*: where one does.

On the video benchmark's occluded variant (a pole and a hand passing in front of the poster;
truth: the occluders' pixels) it reports precision, recall and IoU of the covered pixels. On
real clips (``--data``, by default ``../shared/data/videos`` when present; the surfaces of
``real_footage.py``) it reports, over the frames where nothing crosses the surface, the share
of the surface each detector marks covered: all of it is wrong there, and it is what eats an
edit.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import nm_core
from markeredit.composite import fit_ad
from markeredit.pipeline import track_states
from markeredit.render import Renderer, Surface
from markeredit.video import read_frames
from nm_core.correspondence import VISIBLE
from nm_core.geometry import sample
from real_footage import KNOWN, clip_config, trimmed
from video_benchmark import VARIANTS, render_pair, scene

DETECTORS = ("matte", "network", "both", "either")


def covered(video: Path, marker: np.ndarray, ad: np.ndarray, matcher) -> list:
    """Per frame: None where the marker is not drawn, else ``(roi, on, {detector: covered})``,
    ``on`` the roi's marker pixels and each detector's covered pixels, ``(y1-y0, x1-x0)``."""
    hm, wm = marker.shape[:2]
    renderer = Renderer([Surface(marker, fit_ad(ad, hm, wm, "stretch"))])
    out = []
    for frame, states in zip(read_frames(video), track_states(video, [marker], matcher)):
        d = renderer.draw(frame, states).drawn[0]
        s = states[0]
        if d.roi is None or d.matte is None or s.confidence is None:
            out.append(None)
            continue
        on = np.isfinite(d.coords).all(-1)
        matte = (d.matte > 0.5) & on
        net = (sample(s.confidence.astype(np.float32), d.coords, border_value=1.0) < VISIBLE) & on
        out.append((d.roi, on, {"matte": matte, "network": net, "both": matte & net, "either": matte | net}))
    return out


def occluded_variant(frames: int, out: Path, matcher) -> dict:
    """Precision, recall and IoU of each detector against the rendered occluders."""
    poster, ad, backdrop, texture = scene()
    d = out / "occluded"
    render_pair(next(v for v in VARIANTS if v.name == "occluded"), frames, d, poster, ad, backdrop, texture)
    truth = np.load(d / "occluded.npy", mmap_mode="r")
    tp, fp, fn = (dict.fromkeys(DETECTORS, 0) for _ in range(3))
    for i, got in enumerate(covered(d / "video.mp4", poster, ad, matcher)):
        if got is None:
            continue
        (x0, y0, x1, y1), on, dets = got
        t = truth[i, y0:y1, x0:x1] & on
        for k, c in dets.items():
            tp[k] += int((c & t).sum())
            fp[k] += int((c & ~t).sum())
            fn[k] += int((~c & t).sum())
    return {k: (tp[k] / max(tp[k] + fp[k], 1), tp[k] / max(tp[k] + fn[k], 1), tp[k] / max(tp[k] + fp[k] + fn[k], 1))
            for k in DETECTORS}


def real_clip(path: Path, frames: int | None, out: Path, matcher, ad: np.ndarray) -> dict:
    """Share of the surface each detector marks covered, over the frames nothing crosses:
    the mean over frames and the 95th percentile frame."""
    first = next(read_frames(path))
    clip = clip_config(path, first.shape[:2])
    x, y, w, h = clip.region
    marker = np.ascontiguousarray(first[y:y + h, x:x + w])
    video = trimmed(path, frames, out)
    shares = {k: [] for k in DETECTORS}
    for i, got in enumerate(covered(video, marker, ad, matcher)):
        if got is None or any(a <= i <= b for a, b in clip.crossed):
            continue
        _, on, dets = got
        for k, c in dets.items():
            shares[k].append(c.sum() / max(on.sum(), 1))
    return {k: (float(np.mean(v)), float(np.percentile(v, 95))) if v else (np.nan, np.nan) for k, v in shares.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--data", default="../shared/data/videos")
    ap.add_argument("--clips", help="comma-separated clip names (default: every known clip of --data)")
    ap.add_argument("--out", default="data/visibility")
    ap.add_argument("--method", default="neural", help="a matcher whose confidence is MarkerNet's visibility")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    matcher = nm_core.load_matcher(a.method)
    print(f"occluded variant, {a.frames} frames: covered marker pixels against the occluders'")
    print("| detector | precision | recall | IoU |\n|---|---|---|---|")
    for k, (p, r, iou) in occluded_variant(a.frames, out, matcher).items():
        print(f"| {k} | {p:.3f} | {r:.3f} | {iou:.3f} |")
    data = Path(a.data)
    names = a.clips.split(",") if a.clips else sorted(n for n in KNOWN if (data / n).is_file())
    if not names:
        return
    print(f"\nreal clips, first {a.frames} frames, where nothing crosses the surface: share of it marked covered "
          "(mean / 95th percentile frame)")
    print("| clip | " + " | ".join(DETECTORS) + " |\n|---|" + "---|" * len(DETECTORS))
    ad = scene()[1]
    for n in names:
        r = real_clip(data / n, a.frames, out, matcher, ad)
        print(f"| {n} | " + " | ".join(f"{m:.4f} / {p:.4f}" for m, p in r.values()) + " |")


if __name__ == "__main__":
    main()
