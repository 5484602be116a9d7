#!/usr/bin/env bash
# The paper's Table 4 at the cpu scale: configs/cpu.py trained with SAP and MARQ on or off, every run with the
# same shorter budget of STEPS steps (default 600, its own cosine schedule), then eval.py on the embedded
# novel-object BOP test set at S = 8. One JSON line per run into OUT/ablation_<name>.json.
#   [STEPS=600] bash bench/ablations_cpu.sh results/cpu
set -euo pipefail
OUT=${1:-results/cpu}
STEPS=${STEPS:-600}
PY=${PY:-.venv/bin/python}
mkdir -p "$OUT"
read -r DATASET DETECTIONS < <($PY -c "
from mixri_jax.config import load_config
from mixri_jax.datasets import embedded
print(*embedded.ensure_bop_test_set(load_config('configs/cpu.py'), progress=False))")

for variant in none:False:False sap:True:False marq:False:True both:True:True; do
  IFS=: read -r name sap marq <<<"$variant"
  flags=(--config.model.use_sap=$sap --config.model.use_marq=$marq --config.total_steps=$STEPS)
  workdir=runs/ablation_${name}_$STEPS
  start=$(date +%s)
  $PY train.py --config configs/cpu.py --workdir "$workdir" "${flags[@]}" >"$OUT/ablation_${name}_train.log" 2>&1
  minutes=$(( ($(date +%s) - start) / 60 ))
  $PY eval.py --config configs/cpu.py --workdir "$workdir" --dataset_dir "$DATASET" --detections "$DETECTIONS" \
    --output "$OUT/ablation_${name}_synth-test.csv" "${flags[@]}" 2>"$OUT/ablation_$name.log" | tail -n 1 \
    >"$OUT/ablation_$name.json"
  echo "$name SAP=$sap MARQ=$marq ${minutes} min: $(cut -c1-120 "$OUT/ablation_$name.json")"
done
