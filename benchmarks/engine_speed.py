"""MarkerNet's refinement pass on the CPU, through each engine: torch and, where installed, ONNX.

The training forward pass, the inference path (``MarkerNet.refine``) and, where installed, the
same graph exported to ONNX and run by OpenVINO or ONNX Runtime, in float32 and (OpenVINO)
bfloat16.

    python benchmarks/engine_speed.py [--pairs 4] [--repeats 6] [--threads 2]

Inputs are FlyingMarkers test pairs rectified by their true homography, as ``NeuralMatcher``
rectifies by its start. For each pass size and iteration count the matcher uses, it prints the
median milliseconds of one pass, the ratio to the forward pass measured in the same run, and
the largest and mean difference of each engine's map from torch's, in working pixels.
"""
from __future__ import annotations

import argparse
import io
import time
from dataclasses import replace

import numpy as np
import torch

from nm_core.geometry import fit_homography, pixel_grid
from nm_core.model.checkpoint import load_model
from nm_core.model.config import ModelConfig
from nm_core.model.network import MarkerEncoding
from nm_core.neural import NeuralConfig, default_weights, pass_size, refinement_inputs, to_tensor
from nm_core.synth import ImagePool, make_pair
from nm_core.synth.flyingmarkers import WarpConfig, config_for

# the matcher's cold and warm passes: (grid scale, iterations)
PASSES = tuple((p.scale, p.iters or ModelConfig().iters) for p in NeuralConfig().passes + NeuralConfig().warm_passes)
INPUTS = ["image", "features", "hidden", "context", "init"]


class RefineGraph(torch.nn.Module):
    """``MarkerNet.refine`` with plain tensors in and out, for export."""

    def __init__(self, model, iters: int):
        super().__init__()
        self.model, self.iters = model, iters

    def forward(self, image, features, hidden, context, init):
        return self.model.refine(image, MarkerEncoding(features, hidden, context), init, self.iters)


def engines(graph: bytes, threads: int) -> dict:
    """Name -> a function from the feed to the map, for each engine installed."""
    found = {}
    try:
        import openvino as ov
    except ImportError:
        pass
    else:
        core = ov.Core()
        for prec in ("f32", "bf16"):
            cm = core.compile_model(core.read_model(graph, b""), "CPU", {
                "INFERENCE_NUM_THREADS": threads, "INFERENCE_PRECISION_HINT": prec,
                "PERFORMANCE_HINT": "LATENCY"})
            req = cm.create_infer_request()
            found[f"openvino {prec}"] = lambda feed, req=req: req.infer(feed)[0]
    try:
        import onnxruntime as ort
    except ImportError:
        pass
    else:
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        s = ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])
        found["onnxruntime f32"] = lambda feed: s.run(None, feed)[0]
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=4, help="FlyingMarkers bent pairs to time on")
    ap.add_argument("--repeats", type=int, default=6, help="runs of each pass, the median taken")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads for every engine")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model, _ = load_model(default_weights())
    model.eval()
    cfg = replace(config_for("default", (480, 640)), warp=WarpConfig(kinds=("tps",)))
    pairs = [make_pair(ImagePool("builtin:test"), cfg, 7, i) for i in range(a.pairs)]
    print(f"{a.pairs} FlyingMarkers bent pairs, {a.threads} threads, median of {a.repeats} runs each")
    print("| pass (grid, iterations) | engine | ms / pass | x forward | map diff max / mean (px) |")
    print("|---|---|---|---|---|")
    for scale, iters in PASSES:
        size = pass_size(model.cfg.work_size, scale)
        feeds = []
        with torch.no_grad():
            for p in pairs:
                mk, rect, _ = refinement_inputs(p.marker, p.image, fit_homography(p.map), size)
                enc = model.encode_marker(to_tensor(mk, "cpu"))
                init = torch.from_numpy(pixel_grid(*size, np.float32)).permute(2, 0, 1)[None]
                feeds.append((to_tensor(rect, "cpu"), enc.features, enc.hidden, enc.context, init))
            graph = RefineGraph(model, iters).eval()
            buf = io.BytesIO()
            torch.onnx.export(graph, feeds[0], buf, input_names=INPUTS, output_names=["map", "vis"],
                              opset_version=17, dynamo=False)
            want = [graph(*f)[0].numpy() for f in feeds]
        runs = {"torch forward": lambda f: model(f[0], f[0], f[4], iters,
                                                 encoded=MarkerEncoding(*f[1:4])).maps[-1].numpy(),
                "torch refine": lambda f: graph(*f)[0].numpy()}
        for name, run in engines(buf.getvalue(), a.threads).items():
            runs[name] = lambda f, run=run: run({k: v.numpy() for k, v in zip(INPUTS, f)})
        times = {name: [] for name in runs}
        diffs = {name: [] for name in runs}
        with torch.no_grad():
            for _ in range(a.repeats):     # interleaved, so that the machine's drift hits all alike
                for name, run in runs.items():
                    for f, w in zip(feeds, want):
                        t = time.perf_counter()
                        got = run(f)
                        times[name].append(time.perf_counter() - t)
                        diffs[name].append(np.abs(got - w))
        base = np.median(times["torch forward"])
        for name in runs:
            t = np.median(times[name])
            d = np.concatenate([x.ravel() for x in diffs[name]])
            print(f"| {size[0]}x{size[1]}, {iters} | {name} | {t * 1e3:.0f} | {base / t:.2f} | "
                  f"{d.max():.4f} / {d.mean():.5f} |", flush=True)


if __name__ == "__main__":
    main()
