#!/usr/bin/env bash
# The paper configuration's train step compiled ahead of time for TPU slices (python -m mixri_jax.aot), on a
# machine without TPUs: the docs/BENCHMARKS.md section "TPU slices, compiled ahead of time". One JSON line per
# compile goes to ${OUT:-bench/aot_tpu.jsonl}.
#
#   bash bench/aot_tpu.sh            # every case below, one after another (each compile takes minutes)
#   CASES='v5p:2x2x1,16,bfloat16,False,unroll' bash bench/aot_tpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-bench/aot_tpu.jsonl}
# topology,global batch,dtype,remat,iterations
DEFAULT_CASES="
v5e:2x2,32,float32,False,unroll
v5e:2x2,32,bfloat16,False,unroll
v5p:2x2x1,32,float32,False,unroll
v5p:2x2x1,32,bfloat16,False,unroll
v5e:2x2,32,float32,False,scan
v5e:2x2,32,bfloat16,False,scan
v5p:2x2x1,32,float32,False,scan
v5p:2x2x1,32,bfloat16,False,scan
v5p:2x2x1,128,bfloat16,False,scan
v5p:2x2x1,128,bfloat16,True,scan
v5e:2x2,32,bfloat16,True,scan
v5p:4x4x4,2048,bfloat16,True,scan
"
for CASE in ${CASES:-$DEFAULT_CASES}; do
  IFS=, read -r TOPOLOGY BATCH DTYPE REMAT ITERATIONS <<< "$CASE"
  echo "== $TOPOLOGY batch $BATCH $DTYPE remat=$REMAT iterations=$ITERATIONS" >&2
  "$PY" -m mixri_jax.aot --config configs/paper.py --topology "$TOPOLOGY" --global_batch "$BATCH" \
    --config.model.dtype="$DTYPE" --config.model.remat="$REMAT" --config.model.iterations="$ITERATIONS" \
    2>/dev/null | tail -n 1 | tee -a "$OUT" || echo "   failed: rerun the case alone to see why" >&2
done
