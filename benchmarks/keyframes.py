"""Tracks from any keyframe, from corners, and with a fix, on random renders with ground truth.

    python benchmarks/keyframes.py [--clips 6] [--frames 60] [--conditions planar,bending]
                                   [--method M] [--out data/keyframes]

Every clip is one of ``stress.py``'s renders (its poster, backdrop, motion and seed drawn per
clip), flat (``planar``) or slowly bending (``bending``; fast folds are ``stress.py``'s own
condition), with its true corners per frame; ``vb-planar`` and ``vb-bending`` are the video
benchmark's two renders of those kinds (one clip each). On each, ``markeredit track`` runs:

- ``picture, key 0``: from the poster's picture, starting at frame 0 (the reference);
- ``picture, key mid``: from the picture, with ``--keyframe`` the middle frame (tracked both ways);
- ``corners, key mid``: with ``--corners`` the true corners in the middle frame, the marker
  taken from the frame itself;
- ``fix``: the reference with one ``--fix``: its worst frame, given its true corners.

Reported per condition and run: corner RMSE against the truth over the frames the track sees
(mean over clips, and the worst clip) and frames lost; and for the fix: the corner error at the
fixed frame, the RMSE over the re-lock window around it before and after, and the largest
change of a frame further from the fix than the window (``TrackerConfig.relock_frames``),
which must be 0.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import nm_core
import stress
import video_benchmark as vb
from markeredit.tracker import TrackerConfig
from nm_core.synth.pool import ImagePool

RUNS = ("picture, key 0", "picture, key mid", "corners, key mid", "fix")


def corners_of(track: Path) -> tuple[np.ndarray, np.ndarray]:
    """A track file's corners ``(n, 4, 2)`` (NaN where not visible) and visibility ``(n,)``."""
    frames = json.loads(track.read_text())["tracks"][0]["frames"]
    vis = np.array([f["visible"] for f in frames])
    c = np.array([f["corners"] if f["visible"] else np.full((4, 2), np.nan) for f in frames], np.float64)
    return c, vis


def rmse(err: np.ndarray) -> float:
    """Corner RMSE of errors ``(n, 4, 2)`` over the finite frames."""
    ok = np.isfinite(err).all((1, 2))
    return float(np.sqrt((err[ok] ** 2).sum(-1).mean())) if ok.any() else float("nan")


def flat(c: np.ndarray) -> str:
    return ",".join(f"{v:.3f}" for v in c.reshape(-1))


def run_clip(d: Path, frames: int, method: list[str]) -> dict:
    truth = np.load(d / "corners.npy")
    shown = np.load(d / "shown.npy") >= stress.SHOWN
    # the middle keyframe: the frame nearest the middle with the whole poster in view
    inside = ((truth >= 0) & (truth <= [stress.W - 1, stress.H - 1])).all((1, 2))
    mid = int(np.argmin(np.where(inside, np.abs(np.arange(frames) - frames // 2), frames)))
    video, poster = d / "video.mp4", d / "poster.png"
    args = {"picture, key 0": ["--marker", poster],
            "picture, key mid": ["--marker", poster, "--keyframe", str(mid)],
            "corners, key mid": ["--corners", flat(truth[mid]), "--keyframe", str(mid)]}
    out: dict = {"key": mid}
    for name, extra in args.items():
        t = d / f"track_{name.replace(', ', '_').replace(' ', '')}.json"
        stress.cli("track", video, *extra, "-o", t, *method)
        c, vis = corners_of(t)
        out[name] = {"rmse": rmse(c - truth), "lost": int((shown & ~vis).sum()), "corners": c}
    ref = out["picture, key 0"]["corners"]
    err = np.linalg.norm(ref - truth, axis=-1).max(-1)
    worst = int(np.nanargmax(np.where(np.isfinite(err), err, -1)))
    t = d / "track_fix.json"
    stress.cli("track", video, "--marker", poster, "--fix", f"{worst}:{flat(truth[worst])}", "-o", t, *method)
    c, vis = corners_of(t)
    W = TrackerConfig().relock_frames
    near = np.abs(np.arange(frames) - worst) < W
    change = np.abs(np.nan_to_num(c - ref))[~near].max() if (~near).any() else 0.0
    out["fix"] = {"rmse": rmse(c - truth), "lost": int((shown & ~vis).sum()), "at": worst,
                  "before_at": float(err[worst]),
                  "after_at": float(np.linalg.norm(c[worst] - truth[worst], axis=-1).max()),
                  "window_before": rmse((ref - truth)[near]), "window_after": rmse((c - truth)[near]),
                  "far_change": float(change)}
    return out


def render(cond: str, k: int, frames: int, d: Path, pool: ImagePool) -> None:
    """Clip k of a condition into ``d``: ``video.mp4``, ``poster.png``, ``corners.npy`` and ``shown.npy``."""
    if not cond.startswith("vb-"):
        stress.render_clip(cond, stress.draw(cond, k, pool), frames, d)
        return
    variant = next(v for v in vb.VARIANTS if v.name == cond[3:])
    poster, ad, backdrop, texture = vb.scene()
    vb.render_pair(variant, frames, d, poster, ad, backdrop, texture)
    nm_core.save_image(d / "poster.png", poster)
    np.save(d / "shown.npy", np.ones(frames))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=6, help="rendered clips per condition")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--conditions", default="planar,bending,vb-planar,vb-bending")
    ap.add_argument("--method", default="default", help="default (the command's own), or an nm_core method")
    ap.add_argument("--out", default="data/keyframes")
    a = ap.parse_args()
    pool = ImagePool("builtin:test")
    method = [] if a.method == "default" else ["--method", a.method]
    results = {}
    for cond in a.conditions.split(","):
        rows = []
        for k in range(1 if cond.startswith("vb-") else a.clips):
            d = Path(a.out) / cond / f"clip{k}"
            if not (d / "corners.npy").is_file() or len(np.load(d / "corners.npy")) != a.frames:
                render(cond, k, a.frames, d, pool)
            rows.append(run_clip(d, a.frames, method))
        results[cond] = rows
    print(f"{a.clips} clips per condition, {a.frames} frames, {stress.W}x{stress.H}, method {a.method}; "
          f"the middle keyframe: the frame nearest {a.frames // 2} with the whole poster in view")
    print("| condition | run | corner RMSE mean (px) | worst clip | ratio to key 0 (mean) | frames lost |")
    print("|---|---|---|---|---|---|")
    for cond, rows in results.items():
        base = np.mean([r["picture, key 0"]["rmse"] for r in rows])
        for name in RUNS:
            v = [r[name]["rmse"] for r in rows]
            print(f"| {cond} | {name} | {np.mean(v):.3f} | {np.max(v):.3f} | {np.mean(v) / base:.2f} | "
                  f"{sum(r[name]['lost'] for r in rows)} |")
    print(f"\nfix: the reference's worst frame given its true corners; re-lock window "
          f"{TrackerConfig().relock_frames} frames each way")
    print("| condition | clip | fixed frame | error there before / after (px) | window RMSE before / after "
          "| largest change outside the window (px) |")
    print("|---|---|---|---|---|---|")
    for cond, rows in results.items():
        for k, r in enumerate(rows):
            f = r["fix"]
            print(f"| {cond} | {k} | {f['at']} | {f['before_at']:.2f} / {f['after_at']:.3f} | "
                  f"{f['window_before']:.3f} / {f['window_after']:.3f} | {f['far_change']:.3f} |")


if __name__ == "__main__":
    main()
