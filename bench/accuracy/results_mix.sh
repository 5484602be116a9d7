#!/usr/bin/env bash
# The evaluations behind docs/RESULTS.md's tables for a trained run (WORKDIR, the configs/cpu.py network) on one BOP
# set: MixRI, the retrieval baselines among the S references and among the 162 bank views, MixRI+ and the
# oracle, at S = 8, 12 and 24, and the oracle with 1-8 px of noise. Each group is one eval.py --sweep (one
# process: the checkpoint read and the network compiled once); OUT/NAME/SETTING/NAME_DSNAME-test.csv per
# setting, OUT/NAME/NAME_DSNAME-test.sweep.csv and OUT/NAME.txt per group. EXTRA: eval.py flags for every run
# (the test-time settings, e.g. --config.test.depth_check=0.3).
#   bash bench/accuracy/results_mix.sh runs/cpu_mix results/scans DATASET DETECTIONS [DSNAME]
set -euo pipefail
WORKDIR=$1
OUT=$2
DATASET=$3
DETECTIONS=$4
DSNAME=${5:-scans}
PY=${PY:-.venv/bin/python}
read -r -a EXTRA <<<"${EXTRA:-}"
mkdir -p "$OUT"

run() {  # NAME CONFIG [eval.py flags...]
  local name=$1 config=$2; shift 2
  mkdir -p "$OUT/$name"
  $PY eval.py --config "$config" --workdir "$WORKDIR" --dataset_dir "$DATASET" --detections "$DETECTIONS" \
    --output "$OUT/$name/${name}_${DSNAME}-test.csv" "${EXTRA[@]}" "$@" 2>"$OUT/$name.log" | tee "$OUT/$name.txt" | sed '$d'
}

run mixri configs/cpu.py --sweep test.num_refs=8,12,24
run retrievalS configs/baseline_retrieval.py:cpu --sweep test.num_refs=8,12,24
run retrievalBank configs/baseline_retrieval.py:cpu --config.test.retrieval_among=bank
run mixriplus configs/mixri_plus.py:cpu
run oracle configs/cpu.py --config.test.method=oracle --sweep test.oracle_noise_px=0,1,2,4,8
