#!/usr/bin/env bash
# The paper's Table 4 at the cpu scale: SAP and MARQ on or off, each trained for the first STEP steps of the
# same schedule (--config.stop_at_step, docs/TRAINING.md), then AR on the embedded novel-object test set and
# the validation error at STEP. The full model's arm is REFERENCE's own checkpoint at STEP when it kept one
# (a recipe run keeps them all), else it is trained like the others; the other arms train beside it, in
# REFERENCE_nosap and REFERENCE_nomarq. TRAIN_FLAGS (optional) are added to every arm's training command, e.g.
# to ablate another schedule than configs/cpu.py's.
#   STEP=1200 bash bench/accuracy/table4_cpu.sh runs/cpu results/table4
set -euo pipefail
REFERENCE=${1:-runs/cpu}
OUT=${2:-results/table4}
PY=${PY:-.venv/bin/python}
STEP=${STEP:-1200}
read -r -a FLAGS <<<"${TRAIN_FLAGS:-}"
mkdir -p "$OUT"
source "$(dirname "$0")/bop_set.sh"
embedded_bop_set configs/cpu.py

arm() {  # NAME (letters and digits: a BOP method name) WORKDIR [model overrides...]: trains WORKDIR to STEP unless it has that checkpoint, then scores it
  local name=$1 workdir=$2; shift 2
  if [[ ! -d "$workdir/checkpoints/$STEP" ]]; then
    $PY train.py --config configs/cpu.py --workdir "$workdir" --config.stop_at_step="$STEP" "${FLAGS[@]}" "$@" \
      2>"$OUT/$name.train.log"
  fi
  $PY eval.py --config configs/cpu.py --workdir "$workdir" --step "$STEP" --dataset_dir "$DATASET" \
    --detections "$DETECTIONS" --output "$OUT/${name}_synth-test.csv" "$@" 2>"$OUT/$name.log" | tail -n 1 >"$OUT/$name.json"
  $PY -c "
import json
from mixri_jax.run_store import RunStore
val = [r for r in RunStore('$workdir').read_metrics() if r.get('step') == $STEP and 'val_loss' in r]
ar = json.load(open('$OUT/$name.json'))
print(json.dumps({'arm': '$name', 'step': $STEP, 'AR': ar['AR'], 'val_uv_error_px': val[-1]['val_uv_error_px'],
                  'val_occ_accuracy': val[-1]['val_occ_accuracy']}))" | tee -a "$OUT/table4.jsonl"
}

: >"$OUT/table4.jsonl"
arm full "$REFERENCE"
arm nosap "${REFERENCE}_nosap" --config.model.use_sap=False
arm nomarq "${REFERENCE}_nomarq" --config.model.use_marq=False
