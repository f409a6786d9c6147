"""PCK by warp kind (planar vs bent) from an `nm_core eval --json` file of a synth folder.

    python benchmarks/by_kind.py data/bench/fm_test data/bench/fm_test.sift-h_orb-h.json
"""
import json
import sys
from pathlib import Path

import numpy as np

folder, scores = Path(sys.argv[1]), json.loads(Path(sys.argv[2]).read_text())
print("| method | kind | pairs | PCK-1 | PCK-3 | failed |")
print("|---|---|---|---|---|---|")
for method, pairs in scores["pairs"].items():
    for kind, bent in (("planar", False), ("bent (TPS)", True)):
        rows = [p for p in pairs if (not (folder / p["pair"] / "H.txt").exists()) == bent]
        print(f"| {method} | {kind} | {len(rows)} | {np.mean([p['pck1'] for p in rows]):.3f} "
              f"| {np.mean([p['pck3'] for p in rows]):.3f} | {np.mean([p['failed'] for p in rows]):.3f} |")
