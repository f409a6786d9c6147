#!/usr/bin/env bash
# Install, then run the demo on an example video the project generates from its own assets:
# insert-ad and propagate, a contact sheet of both, and a still-image match.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
. .venv/bin/activate
mkdir -p out
python examples/demo.py -o out/demo
nm_core synth -o out/demo_pair --n 1 --seed 7 --size 640x480 --photometric default --overwrite --quiet
nm_core match out/demo_pair/0000/marker.png out/demo_pair/0000/image.png \
  -o out/demo_match.npz --viz out/demo_match.png --overwrite
echo "demo written: out/demo/contact_sheet.png, out/demo/insert_ad.mp4, out/demo/propagate.mp4, out/demo_match.png"
