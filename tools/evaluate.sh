#!/bin/sh
# The model card's Metrics tables: the evaluation-only sets through mambatrack-eval, one checkpoint against
# the peers (built by tools/make_data.sh eval):
#   tools/evaluate.sh NAME CKPT [OUT]      e.g. tools/evaluate.sh v16 mambatrack_ros/weights/tiny.pt
# the 5 real evaluation sequences plain and darkened (seed 0, as the card's table, and seeds 0-2 pooled) and the
# 7 generated test flights, each with the enhancer auto and never, re-detection off, beside NanoTrack v2 and v3.
# Run it only after a candidate was chosen on the validation sets (tools/validate.sh): these sets decide nothing.
set -eu
NAME=$1; CKPT=$2; OUT=${3:-runs/exp/eval}
EVAL=${MAMBATRACK_EVAL:-.venv/bin/mambatrack-eval}
S=${SHARED:-../shared/data}
export OMP_NUM_THREADS=1
O=device=cpu,redetect_windows=0
set -- --tracker "mambatrack:$CKPT,enhance=auto,$O,name=$NAME-auto" --tracker "mambatrack:$CKPT,enhance=never,$O,name=$NAME-never" \
  --tracker "nano:$S/models/nanotrack_v2" --tracker "nano3:$S/models/nanotrack_v3"
mkdir -p "$OUT"
$EVAL --dataset runs/eval5 --dataset-name real5 "$@" --protocol both --darken-seed 0,1,2 --jobs 2 --no-progress \
  --out "$OUT/real5" >"$OUT/real5.$NAME.log" 2>&1
$EVAL --dataset runs/synth_test10_otb --dataset-name synthetic_night10 "$@" --jobs 2 --no-progress \
  --out "$OUT/flights" >"$OUT/flights.$NAME.log" 2>&1
for report in "$OUT"/real5/report/*/report.md "$OUT"/flights/report/*/report.md; do
  echo "$(dirname "$report" | xargs basename):"; grep "^| $NAME-\|^| NanoTrack" "$report" | head -4 | cut -d'|' -f2,3
done
