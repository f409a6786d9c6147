#!/usr/bin/env bash
# A MarkerNet fine-tune on one GPU, sized to a fixed wall-clock budget: it fine-tunes the
# shipped weights in the cpu-small-fine regime at a larger batch, for as many steps as fit in
# MINUTES (default 7). A 30-step probe measures the rate first. It needs torch, opencv,
# scikit-image and tqdm; nm_core runs from the checkout, so no install is needed.
#     bash scripts/gpu_train.sh        # -> $OUT/gpu when OUT is set, else runs/gpu
# Settings (environment): MINUTES, DEVICE (cuda), BATCH (16), WORKERS (all cores but two).
# Score the result against the shipped weights before using it:
#     python benchmarks/validate.py nm_core/weights/markernet_small.pt runs/gpu/best.pt \
#         --preset cpu-small-fine --seed 2
# DEVICE=cpu MINUTES=0.3 BATCH=2 WORKERS=1 tries the script on a CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${MINUTES:-7}
DEVICE=${DEVICE:-cuda}
BATCH=${BATCH:-16}
WORKERS=${WORKERS:-$(( $(nproc) > 2 ? $(nproc) - 2 : 1 ))}
RUN=${OUT:-runs}/gpu
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
args=(--preset cpu-small-fine --init nm_core/weights/markernet_small.pt --device "$DEVICE"
      --batch "$BATCH" --workers "$WORKERS" --seed 4)
probe=$(mktemp -d)
trap 'rm -rf "$probe"' EXIT
python -m nm_core train "${args[@]}" --steps 30 -o "$probe/run" --quiet
# the rate over steps 10-30 (past start-up and the first batches), 10% kept back for
# validations and checkpoints
steps=$(python -c '
import json, sys
t = {r["step"]: r["time"] for r in map(json.loads, open(sys.argv[1]))}
print(max(30, int(20 / max(t[30] - t[10], 1e-3) * float(sys.argv[2]) * 60 * 0.9)))
' "$probe/run/log.jsonl" "$MINUTES")
echo "$steps steps fit in $MINUTES min; training into $RUN"
python -m nm_core train "${args[@]}" --steps "$steps" -o "$RUN" --quiet
