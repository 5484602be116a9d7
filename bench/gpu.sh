#!/usr/bin/env bash
# The paper configuration's train step on one CUDA GPU: step time, samples/s, achieved TFLOP/s and MFU, with
# the card's name. Run from anywhere on a machine with an NVIDIA driver:
#
#   bash bench/gpu.sh                 # installs jax[cuda12] into .venv-gpu/ from PyPI
#   WHEELS=/path/to/wheels bash bench/gpu.sh   # or from a local folder of wheels, offline
#
# MFU = the step's FLOPs (XLA cost analysis of the compiled step) / step time / the card's dense bf16 peak
# (datasheet), next to the peak of a bf16 8192^2 matmul measured in the same run. The paper trains with 8
# samples per GPU; both compute dtypes are measured (parameters stay float32). Results: printed, and written
# to ${OUT:-bench}/gpu_results.json.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv-gpu}
[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
PIP_SOURCE=()
if [ -n "${WHEELS:-}" ]; then
  PIP_SOURCE=(--no-index --find-links "$WHEELS")
fi
# ${a[@]+...}: an empty array expands to nothing even under `set -u` on older bash.
"$VENV/bin/pip" install -q ${PIP_SOURCE[@]+"${PIP_SOURCE[@]}"} -c requirements.lock -e . "jax[cuda12]==0.10.2"

CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -n 1)
echo "card: $CARD"
"$VENV/bin/python" -c "import jax; d = jax.devices()[0]; assert d.platform == 'gpu', d; print('jax device:', d.device_kind)"

# Dense bf16 tensor-core peaks from NVIDIA's datasheets, TFLOP/s (without sparsity).
case "$CARD" in
  *H200*) PEAK_TFLOPS=989.4 ;;
  *H100*PCIe*) PEAK_TFLOPS=756.5 ;;
  *H100*NVL*) PEAK_TFLOPS=835.5 ;;
  *H100*) PEAK_TFLOPS=989.4 ;;
  *A100*) PEAK_TFLOPS=312 ;;
  *L40S*) PEAK_TFLOPS=362.05 ;;
  *L4*) PEAK_TFLOPS=121 ;;
  *A10*) PEAK_TFLOPS=125 ;;
  *) PEAK_TFLOPS=0 ;;  # unknown card: MFU against the measured matmul peak only
esac

OUT_DIR=${OUT:-bench}
mkdir -p "$OUT_DIR"
RESULTS=()
for DTYPE in bfloat16 float32; do
  LINE=$("$VENV/bin/python" bench/bench_train.py --config configs/paper.py --batch_size 8 --steps 20 \
    --peak_size 8192 --peak_dtype bfloat16 --config.model.dtype=$DTYPE | tail -n 1)
  echo "$DTYPE: $LINE"
  RESULTS+=("$LINE")
done

printf '%s\n' "${RESULTS[@]}" | "$VENV/bin/python" -c "
import json, sys
card, datasheet = sys.argv[1], float(sys.argv[2])
rows = []
for line, dtype in zip(sys.stdin, ('bfloat16', 'float32')):
  r = json.loads(line)
  rows.append({'card': card, 'compute_dtype': dtype, 'batch_size': r['batch_size'], 'step_s': r['step_s'],
               'samples_per_s': r['samples_per_s'], 'achieved_tflops': r['gflops_per_s'] / 1e3,
               'gflop_per_sample': r['gflop_per_sample'], 'compile_s': r['compile_s'],
               'matmul_peak_tflops': r['peak_gflops_per_s'] / 1e3,
               'mfu_vs_matmul_peak': r['gflops_per_s'] / r['peak_gflops_per_s'],
               'datasheet_bf16_tflops': datasheet or None,
               'mfu': r['gflops_per_s'] / 1e3 / datasheet if datasheet else None})
json.dump(rows, open(sys.argv[3], 'w'), indent=2)
for row in rows:
  print(json.dumps(row))
" "$CARD" "$PEAK_TFLOPS" "$OUT_DIR/gpu_results.json"
