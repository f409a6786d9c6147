"""Where insert-ad's and propagate's time goes on real clips: milliseconds per frame, per stage.

    python benchmarks/profile_stages.py [--data DIR] [--frames 60] [--clips a.mp4,b.mp4] [--method M]

Each clip of ``--data`` (by default ``../shared/data/videos``) is cut to its first ``--frames``
frames and run as ``real_footage.py`` runs it (the surface cropped from frame 0 as the marker, a
bundled photo as the ad; a red box drawn on frame 0 as the edit), in this process under cProfile
with ``--jobs 1``, so that the stages run one after another and their times add up. A stage's
time is the cumulative time of its entry point; the render's parts are inside it, and the
matte's network check inside the matte. The rest is start-up (imports, the model), probing and
the muxing of sound.
"""
from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import pstats
import sys
import tempfile
import time
from pathlib import Path

from markeredit.cli import main as markeredit
from nm_core.images import save_image
from real_footage import ad_picture, clip_config, draw_edit, edit_box, trimmed
from markeredit.video import read_frames

# (stage, module file, function): cumulative time of each; indented stages are inside the one above
STAGES = (
    ("decode", "markeredit/video.py", "read_frames"),
    ("track: match", "markeredit/tracker.py", "update"),
    ("track: smoothing", "markeredit/tracker.py", "push"),
    ("render", "markeredit/composite.py", "composite"),
    ("  light", "markeredit/light.py", "estimate_light"),
    ("  matte", "markeredit/occlusion.py", "__call__"),
    ("    network check", "markeredit/occlusion.py", "visibility"),
    ("  shutter", "markeredit/motionblur.py", "length"),
    ("  blur the matte forgives", "markeredit/motionblur.py", "fitted_length"),
    ("encode", "markeredit/video.py", "write"),
)


def stage_times(stats: pstats.Stats) -> dict[str, float]:
    """Seconds per stage: the cumulative time of every function matching the stage's file and name."""
    out = dict.fromkeys((s for s, _, _ in STAGES), 0.0)
    for (file, _, func), (_, _, _, ct, callers) in stats.stats.items():
        for stage, where, name in STAGES:
            # counted once, at the outermost call (a recursive or nested call is inside it)
            if file.endswith(where) and func == name and not any(
                    c[0].endswith(where) and c[2] == name for c in callers):
                out[stage] += ct
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="../shared/data/videos", help="a folder of test footage (*.mp4)")
    ap.add_argument("--frames", type=int, default=60, help="the first N frames of each clip")
    ap.add_argument("--clips", default=None, help="comma-separated clip names (default: every .mp4)")
    ap.add_argument("--method", default=None, help="markeredit --method (default: the CLI's default)")
    a = ap.parse_args()
    data = Path(a.data)
    clips = sorted(data.glob("*.mp4")) if a.clips is None else [data / c for c in a.clips.split(",")]
    if not clips:
        sys.exit(f"{data}: no clips to run")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        ad = out / "ad.png"
        save_image(ad, ad_picture())
        for path in clips:
            video = trimmed(path, a.frames, out)
            first = next(iter(read_frames(video))).copy()
            clip = clip_config(path, first.shape[:2])
            x, y, w, h = clip.region
            marker, edit = out / f"{path.stem}_marker.png", out / f"{path.stem}_edit.png"
            save_image(marker, first[y:y + h, x:x + w])
            save_image(edit, draw_edit(first, edit_box(clip)))
            n = sum(1 for _ in read_frames(video))
            for cmd, args in (("insert-ad", ["insert-ad", video, "--marker", marker, "--ad", ad]),
                              ("propagate", ["propagate", video, "--marker", edit, "--region", f"{x},{y},{w},{h}"])):
                argv = [*map(str, args), "-o", str(out / f"{path.stem}_{cmd}.mp4"), "--jobs", "1", "--quiet"]
                argv += ["--method", a.method] if a.method else []
                prof = cProfile.Profile()
                t0 = time.perf_counter()
                with contextlib.redirect_stdout(io.StringIO()):   # the command's summary line
                    prof.enable()
                    code = markeredit(argv)
                    prof.disable()
                wall = time.perf_counter() - t0
                if code != 0:
                    sys.exit(f"{path.name}: {cmd} failed ({code})")
                t = stage_times(pstats.Stats(prof))
                rows.append((path.stem, first.shape[1], first.shape[0], cmd, n, wall, t))
                print(f"{path.stem} {cmd}: {n / wall:.1f} fps", file=sys.stderr, flush=True)
    print(f"ms per frame, first {a.frames} frames, --jobs 1 (under cProfile, which slows Python-heavy code)")
    print("| clip | command | fps | " + " | ".join(s.strip() for s, _, _ in STAGES) + " | rest |")
    print("|---|---|---|" + "---|" * (len(STAGES) + 1))
    for stem, W, H, cmd, n, wall, t in rows:
        top = sum(v for s, v in t.items() if not s.startswith(" "))
        cells = " | ".join(f"{1e3 * v / n:.0f}" for v in t.values())
        print(f"| {stem} ({W}x{H}) | {cmd} | {n / wall:.1f} | {cells} | {1e3 * (wall - top) / n:.0f} |")


if __name__ == "__main__":
    main()
