#!/usr/bin/env bash
# AR on the embedded novel-object BOP test set at every checkpoint in CKPTS (a run's checkpoints/ folder, or a
# folder of copies of its checkpoints/<step> folders, see docs/RESULTS.md) whose step is a multiple of EVERY
# (default 400): one eval.py --sweep step=... (one process: inputs checked, objects onboarded and the network
# compiled once), then one JSON line per step into OUT. SEED=1 scores the held-out BOP set instead
# (bench/accuracy/bop_set.sh).
#   [EVERY=400] bash bench/accuracy/curve_ar.sh runs/cpu/checkpoints results/cpu/curve_ar.jsonl [configs/cpu.py]
set -euo pipefail
CKPTS=$1
OUT=$2
CONFIG=${3:-configs/cpu.py}
PY=${PY:-.venv/bin/python}
EVERY=${EVERY:-400}
source "$(dirname "$0")/bop_set.sh"
embedded_bop_set "$CONFIG" "${SEED:-}"
SCRATCH=$(mktemp -d)
trap 'rm -rf "$SCRATCH"' EXIT
if [[ "$(basename "$CKPTS")" == checkpoints ]]; then
  WORKDIR=$(dirname "$CKPTS")
else  # a folder of step folders: seen as a workdir's checkpoints/ through a link, nothing copied
  WORKDIR="$SCRATCH/workdir" && mkdir -p "$WORKDIR" && ln -s "$(realpath "$CKPTS")" "$WORKDIR/checkpoints"
fi
STEPS=$(ls "$CKPTS" | grep -E '^[0-9]+$' | sort -n | awk -v every="$EVERY" '$1 % every == 0' | paste -sd, -)
[[ -n "$STEPS" ]] || { echo "curve_ar.sh: no checkpoint in $CKPTS at a multiple of $EVERY" >&2; exit 1; }
mkdir -p "$(dirname "$OUT")"
$PY eval.py --config "$CONFIG" --workdir "$WORKDIR" --dataset_dir "$DATASET" --detections "$DETECTIONS" \
  --output "$SCRATCH/mixri_synth-test.csv" --sweep "step=$STEPS" 2>"$SCRATCH/eval.log" | tail -n 1 |
  $PY -c "import json, sys; [print(json.dumps({'step': r['checkpoint_step'], **{k: r.get(k) for k in ('AR', 'AR_VSD', 'AR_MSSD', 'AR_MSPD')}})) for r in json.loads(sys.stdin.read())]" |
  tee "$OUT"
