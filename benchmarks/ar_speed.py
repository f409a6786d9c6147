"""Speed of `markeredit ar`, against insert-ad on the same clip in the same run.

    python benchmarks/ar_speed.py [--frames 60] [--triangles 10000] [--out data/ar_speed]

The clip is benchmarks/camera_solve.py's first render (640x480, a poster filmed by a moving
camera, motion blur, noise). The model is a sphere of about ``--triangles`` triangles
(trimesh's UV sphere, written as OBJ). The table gives the whole command's frames per second
(start-up, both passes and the encoder included), and the renderer's own milliseconds per draw
of the model alone, with and without the shutter's blur (which averages several draws).
"""
from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from camera_solve import W, H, render
from markeredit.model3d import load_model, place
from markeredit.raster import Rasterizer
from nm_core.synth.pool import ImagePool


def sphere(path: Path, triangles: int) -> None:
    import trimesh

    rows = max(4, round(math.sqrt(triangles / 8)))     # a UV sphere of rows x 2 rows has about 8 rows^2 triangles
    mesh = trimesh.creation.uv_sphere(radius=1.0, count=[rows, 2 * rows])
    mesh.visual.vertex_colors = np.tile([200, 120, 40, 255], (len(mesh.vertices), 1))
    mesh.export(path)


def timed(*args) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "markeredit", *map(str, args)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(r.stderr)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--triangles", type=int, default=10000)
    ap.add_argument("--out", default="data/ar_speed")
    a = ap.parse_args()
    out = Path(a.out)
    truth = render(0, a.frames, out / "clip", ImagePool("builtin:test"))
    model = out / "sphere.obj"
    sphere(model, a.triangles)
    mesh = place(load_model(model), (1.0, truth["aspect"]))
    clip, marker = out / "clip" / "clip.mp4", out / "clip" / "marker.png"
    base = timed("insert-ad", clip, "--marker", marker, "--ad", marker, "-o", out / "ad.mp4", "--overwrite", "--quiet")
    ar = timed("ar", clip, "--marker", marker, "--model", model, "-o", out / "ar.mp4", "--overwrite", "--quiet")
    still = timed("ar", clip, "--marker", marker, "--model", model, "-o", out / "ar_sharp.mp4", "--overwrite",
                  "--quiet", "--motion-blur", "off")
    r = Rasterizer(mesh, (W, H))
    draws = []
    for k in range(a.frames):
        t0 = time.perf_counter()
        r.draw(truth["K"], truth["R"][k], truth["t"][k])
        draws.append(time.perf_counter() - t0)
    r.release()
    print(f"\n{a.frames} frames of {W}x{H}, a model of {len(mesh.faces)} triangles, 2 cores\n")
    print("| run | seconds | frames per second | against insert-ad |")
    print("|---|---|---|---|")
    for name, s in (("insert-ad (the baseline)", base), ("ar", ar), ("ar --motion-blur off", still)):
        print(f"| {name} | {s:.1f} | {a.frames / s:.2f} | {base / s:.2f}x |")
    print(f"\none draw of the model alone: {1000 * np.median(draws[1:]):.1f} ms (median; the first: "
          f"{1000 * draws[0]:.0f} ms)")


if __name__ == "__main__":
    main()
