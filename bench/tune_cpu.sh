#!/usr/bin/env bash
# Test-time settings chosen on held-out data: a trained configs/cpu.py run (WORKDIR) on a second embedded BOP
# set of 10 novel objects (seed 1: other shapes, textures and scenes than the test set's seed 0, none seen in
# training), through eval.py, at several RANSAC thresholds (crop pixels). RESULTS.md then uses the best one.
#   bash bench/tune_cpu.sh runs/cpu results/cpu_tune
set -euo pipefail
WORKDIR=${1:-runs/cpu}
OUT=${2:-results/cpu_tune}
PY=${PY:-.venv/bin/python}
mkdir -p "$OUT"
source "$(dirname "$0")/bop_set.sh"
embedded_bop_set configs/cpu.py 1

for px in ${THRESHOLDS:-4 8 12 16 24}; do
  $PY eval.py --config configs/cpu.py --workdir "$WORKDIR" --dataset_dir "$DATASET" --detections "$DETECTIONS" \
    --output "$OUT/ransac${px}_synth-test.csv" --config.eval.ransac_reproj_px=$px 2>"$OUT/ransac$px.log" |
    tail -n 1 >"$OUT/ransac$px.json"
  echo "ransac $px px: $(cut -c1-120 "$OUT/ransac$px.json")"
done
