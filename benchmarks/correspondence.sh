#!/usr/bin/env bash
# The correspondence tables (docs/benchmarks.md): the FlyingMarkers test set (200 pairs,
# 640x480, photometric "default", seed 1, built-in test pool) and, when a folder of test
# footage is given, the three Oxford sequences and the real photo pairs without ground truth
# (a bent print, a book on a desk: warped-marker SSIM / PSNR, the paper's measure for real
# photos).
#   METHODS=sift-h,orb-h bash benchmarks/correspondence.sh [--data DIR]
#   METHODS=neural,sift-h WEIGHTS=runs/small/best.pt bash benchmarks/correspondence.sh --data DIR
# DIR holds oxford/{graf,boat,bikes} (the Oxford affine sequences), deform/kanagawa_{1,2}.png
# and cover/{cv_cover.jpg,cv_desk.png}; what is missing is skipped. Default: shared/data beside the checkout.
set -euo pipefail
METHODS=${METHODS:-sift-h,orb-h}
OUT=${OUT:-data/bench}
SHARED=../shared/data
while [ $# -gt 0 ]; do
  case "$1" in
    --data) SHARED=${2:?--data needs a folder}; shift 2 ;;
    --data=*) SHARED=${1#--data=}; shift ;;
    -h|--help) sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "correspondence.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
mkdir -p "$OUT"
[ -d "$OUT/fm_test" ] || nm_core synth -o "$OUT/fm_test" --n 200 --seed 1 --size 640x480 \
    --photometric default --images builtin:test --quiet
tag=${METHODS//,/_}
WEIGHTS_ARGS=()
[ -n "${WEIGHTS:-}" ] && WEIGHTS_ARGS=(--weights "$WEIGHTS")
nm_core eval "$OUT/fm_test" --method "$METHODS" "${WEIGHTS_ARGS[@]}" --json "$OUT/fm_test.$tag.json" --overwrite --quiet \
    | tee "$OUT/fm_test.$tag.md"
if [ -d "$SHARED/oxford" ]; then
  for s in graf boat bikes; do
    [ -d "$OUT/oxford_$s" ] || nm_core convert-oxford "$SHARED/oxford/$s" -o "$OUT/oxford_$s"
    nm_core eval "$OUT/oxford_$s" --method "$METHODS" "${WEIGHTS_ARGS[@]}" --json "$OUT/oxford_$s.$tag.json" --overwrite --quiet \
        | tee "$OUT/oxford_$s.$tag.md"
  done
else
  echo "no $SHARED/oxford: Oxford tables skipped"
fi
if [ -d "$SHARED/deform" ] && [ -d "$SHARED/cover" ]; then
  real="$OUT/real_pairs"
  mkdir -p "$real/kanagawa_bent" "$real/book_on_desk"
  cp "$SHARED/deform/kanagawa_1.png" "$real/kanagawa_bent/marker.png"
  cp "$SHARED/deform/kanagawa_2.png" "$real/kanagawa_bent/image.png"
  cp "$SHARED/cover/cv_cover.jpg" "$real/book_on_desk/marker.png"   # decoded by content, not name
  cp "$SHARED/cover/cv_desk.png" "$real/book_on_desk/image.png"
  nm_core eval "$real" --method "$METHODS" "${WEIGHTS_ARGS[@]}" --json "$real.$tag.json" --overwrite --quiet \
      | tee "$real.$tag.md"
else
  echo "no $SHARED/deform or $SHARED/cover: real photo pairs skipped"
fi
