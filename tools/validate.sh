#!/bin/sh
# The four validation sets of the model card's rules, through mambatrack-eval, for one tracker spec:
#   tools/validate.sh NAME SPEC [OUT]      e.g. tools/validate.sh v11 mambatrack:runs/tiny_v11.pt,device=cpu,redetect_windows=0
# held-out real (plain, and darkened with seeds 0, 1 and 2 pooled), the 20 validation flights and the stretched
# copies (built by tools/make_data.sh val); prints each set's AUC and their mean. Results are cached in OUT
# (default runs/exp/val) under NAME, so a rerun scores only what is missing. Two runs at once need two OUTs: each
# rewrites the reports it reads its figures from with its own tracker only.
# START_JITTER=0,1,2 runs every set once per jittered first box and reads the pooled figures (mambatrack-eval
# --start-jitter): one run of the flights or the stretched copies moves by up to 0.13 with rounding alone.
set -eu
NAME=$1; SPEC=$2; OUT=${3:-runs/exp/val}
JIT=${START_JITTER:+-jit$(echo "$START_JITTER" | tr , +)}
EVAL=${MAMBATRACK_EVAL:-.venv/bin/mambatrack-eval}
export OMP_NUM_THREADS=1
mkdir -p "$OUT"
run() { set="$1"; shift
        $EVAL --dataset "runs/$set" --tracker "$SPEC,name=$NAME" --jobs 2 --no-progress --out "$OUT/$set" \
          ${START_JITTER:+--start-jitter "$START_JITTER"} "$@" \
          >"$OUT/$set.$NAME.log" 2>&1 || { echo "tools/validate.sh: mambatrack-eval failed, see $OUT/$set.$NAME.log" >&2; exit 1; }; }
auc() { sed -n "s/^| $NAME | \([0-9.]*\) |.*/\1/p" "$OUT/$1/report/$2/report.md"; }
run val_real --protocol both --darken-seed 0,1,2
run synth_val20_otb
run val_stretch
set -- "$(auc val_real "val_real$JIT")" "$(auc val_real "val_real-dark0+1+2$JIT")" \
  "$(auc synth_val20_otb "synth_val20_otb$JIT")" "$(auc val_stretch "val_stretch$JIT")"
echo "$NAME: real $1 darkened(0,1,2) $2 flights $3 stretched $4 mean $(echo "$1 $2 $3 $4" | awk '{printf "%.4f", ($1+$2+$3+$4)/4}')"
