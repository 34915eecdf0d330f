#!/bin/sh
# The four validation sets of the model card's rules, through mambatrack-eval, for one tracker spec:
#   tools/validate.sh NAME SPEC [OUT]      e.g. tools/validate.sh v11 mambatrack:runs/tiny_v11.pt,device=cpu,redetect_windows=0
# held-out real (plain, and darkened with seeds 0, 1 and 2 pooled), the 20 validation flights and the stretched
# copies (built by tools/make_data.sh val); prints each set's AUC and their mean. Results are cached in OUT
# (default runs/exp/val) under NAME, so a rerun scores only what is missing.
set -eu
NAME=$1; SPEC=$2; OUT=${3:-runs/exp/val}
EVAL=${MAMBATRACK_EVAL:-.venv/bin/mambatrack-eval}
export OMP_NUM_THREADS=1
mkdir -p "$OUT"
run() { set="$1"; shift
        $EVAL --dataset "runs/$set" --tracker "$SPEC,name=$NAME" --jobs 2 --no-progress --out "$OUT/$set" "$@" \
          >"$OUT/$set.$NAME.log" 2>&1 || { echo "tools/validate.sh: mambatrack-eval failed, see $OUT/$set.$NAME.log" >&2; exit 1; }; }
auc() { sed -n "s/^| $NAME | \([0-9.]*\) |.*/\1/p" "$OUT/$1/report/$2/report.md"; }
run val_real --protocol both --darken-seed 0,1,2
run synth_val20_otb
run val_stretch
set -- "$(auc val_real val_real)" "$(auc val_real val_real-dark0+1+2)" "$(auc synth_val20_otb synth_val20_otb)" \
  "$(auc val_stretch val_stretch)"
echo "$NAME: real $1 darkened(0,1,2) $2 flights $3 stretched $4 mean $(echo "$1 $2 $3 $4" | awk '{printf "%.4f", ($1+$2+$3+$4)/4}')"
