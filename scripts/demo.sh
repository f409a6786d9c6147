#!/usr/bin/env bash
# Install, then run the demo: make an example marker/photo pair with our own generator,
# find the marker in it, and write a picture of the result to out/demo_match.png.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
. .venv/bin/activate
mkdir -p out
nm_core synth -o out/demo_pair --n 1 --seed 7 --size 640x480 --photometric default --overwrite --quiet
nm_core match out/demo_pair/0000/marker.png out/demo_pair/0000/image.png \
  -o out/demo_match.npz --viz out/demo_match.png --overwrite
echo "demo written: out/demo_match.png (marker warped onto the photo | correspondence grid)"
