#!/usr/bin/env bash
# The evaluations behind docs/RESULTS.md: a trained configs/cpu.py run (WORKDIR) on the embedded novel-object BOP
# test set, with the paper's test-time ablations (no retraining) and both baselines, through eval.py: each
# group of settings is one eval.py --sweep (one process, the checkpoint read and the network compiled once),
# which writes OUT/NAME/FIELD=VALUE/NAME_synth-test.csv per setting and OUT/NAME/NAME_synth-test.sweep.csv.
#   bash bench/accuracy/results_cpu.sh runs/cpu results/cpu
set -euo pipefail
WORKDIR=${1:-runs/cpu}
OUT=${2:-results/cpu}
PY=${PY:-.venv/bin/python}
mkdir -p "$OUT"
source "$(dirname "$0")/bop_set.sh"
embedded_bop_set configs/cpu.py

run() {  # NAME CONFIG [eval.py flags...]: one evaluation, or one sweep with --sweep
  local name=$1 config=$2; shift 2
  mkdir -p "$OUT/$name"
  $PY eval.py --config "$config" --workdir "$WORKDIR" --dataset_dir "$DATASET" --detections "$DETECTIONS" \
    --output "$OUT/$name/${name}_synth-test.csv" "$@" 2>"$OUT/$name.log" | tee "$OUT/$name.txt" | sed '$d'
}

run mixriS configs/cpu.py --sweep test.num_refs=4,6,8,12,24
run mixriS8vis configs/cpu.py --config.test.num_refs=8 --vis "$OUT/vis"
run mixriTau configs/cpu.py --config.test.num_refs=8 --sweep test.tau_occ=1.0,0.5
run mixriRansac configs/cpu.py --config.test.num_refs=8 --sweep test.ransac_reproj_px=4,8,12
run retrievalS configs/baseline_retrieval.py:cpu --sweep test.num_refs=8,12,24
run retrievalBank configs/baseline_retrieval.py:cpu --config.test.retrieval_among=bank
run oracle configs/cpu.py --config.test.method=oracle
run mixriplus configs/mixri_plus.py:cpu
