#!/usr/bin/env bash
# The ablation of docs/RESULTS.md ("What each step contributes"): one small AllForOne shape
# (configs/demo.toml) trained on the developer mocap set in several ways, each evaluated in
# closed loop on the clips it never saw (the split's performance clips 006_02, 007_04, kick,
# and the built-in walk and dance; plain and mirrored) at no latency, at 2 steps of latency
# (with and without the network controller's predictor) and under the collider dome (with the
# default servo stiffness, and once with 0, the thesis's explicit forces).
#
#   bash tools/ablation.sh            # about 25 minutes on 2 cores; writes out/ablation/
#   .venv/bin/python tools/ablation_table.py out/ablation
set -euo pipefail
cd "$(dirname "$0")/.."
A=${ACTNET:-.venv/bin/actnet}
MOCAP=${MOCAP:-../shared/mocap}
OUT=${OUT:-out/ablation}
CONFIG=${CONFIG:-configs/demo.toml}
HELD=("$MOCAP/006_02.bvh" "$MOCAP/007_04.bvh" "$MOCAP/kick.bvh" walk dance)
mkdir -p "$OUT"

# Steps whose result is already there are skipped (rerun with a fresh OUT to redo them).
rec() { [ -f "$OUT/$1.parquet" ] || $A record "$MOCAP" "${@:2}" --out "$OUT/$1.parquet" > /dev/null; }
rec plain --features rotvec
rec perturb --features rotvec --perturb
rec heading --features rotvec --heading-frame
rec thesis --features thesis

train() { [ -f "$OUT/$1/bundle/bundle.json" ] || $A train "$CONFIG" --data "$OUT/$1.parquet" --out "$OUT/$1" --threads 1 --no-progress > "$OUT/$1.log"; }
train plain & train perturb & wait
train heading & train thesis & wait
[ -f "$OUT/dagger/round2/run/bundle/bundle.json" ] || \
  $A dagger "$CONFIG" "$MOCAP" --data "$OUT/perturb.parquet" --out "$OUT/dagger" --rounds 2 --threads 1 > "$OUT/dagger.log"

# Unroll fine-tuning of the perturbed model, on the clips of its training split only, with and
# without the joint-gap penalty.
read -r -a TRAIN <<< "$(.venv/bin/python -c "import json,sys; s=json.load(open('$OUT/perturb/summary.json'))['splits']['clips']['train']; print(' '.join('$MOCAP/'+c+'.bvh' for c in s))")"
unroll() { [ -f "$OUT/$1/bundle.json" ] || $A unroll "$OUT/perturb/bundle" "${TRAIN[@]}" --out "$OUT/$1" --threads 1 "${@:2}" > "$OUT/$1.log" 2>&1; }
unroll unroll --gap-weight 1 & unroll unroll_nogap --gap-weight 0 & wait
# Latency made learnable: the commands in flight as inputs, unrolls at 2 steps of latency.
L2=(--latency-steps 2 --iterations 1500 --learning-rate 1e-3)
unroll inflight "${L2[@]}" --gap-weight 4 & unroll inflight_nogap "${L2[@]}" --gap-weight 0 & wait

evaluate() {  # variant bundle
  $A evaluate "$2" "${HELD[@]}" --json > "$OUT/eval_$1_latency0.jsonl"
  $A evaluate "$2" "${HELD[@]}" --latency-steps 2 --json > "$OUT/eval_$1_latency2.jsonl"
  $A evaluate "$2" "${HELD[@]}" --latency-steps 2 --no-predict --json > "$OUT/eval_$1_latency2_nopredict.jsonl"
  $A evaluate "$2" "${HELD[@]}" --dome --json > "$OUT/eval_$1_dome.jsonl"
}
evaluate thesis "$OUT/thesis/bundle" & evaluate plain "$OUT/plain/bundle" & wait
evaluate perturb "$OUT/perturb/bundle" & evaluate heading "$OUT/heading/bundle" & wait
evaluate dagger "$OUT/dagger/round2/run/bundle" & evaluate unroll "$OUT/unroll" & wait
evaluate unroll_nogap "$OUT/unroll_nogap" &
for v in inflight inflight_nogap; do $A evaluate "$OUT/$v" "${HELD[@]}" --latency-steps 2 --json > "$OUT/eval_${v}_latency2.jsonl" & done
$A evaluate "$OUT/perturb/bundle" "${HELD[@]}" --dome --servo-stiffness 0 --json > "$OUT/eval_perturb_dome_stiffness0.jsonl" & wait
echo "done: .venv/bin/python tools/ablation_table.py $OUT"
