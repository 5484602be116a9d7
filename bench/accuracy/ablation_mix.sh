#!/usr/bin/env bash
# One ablation arm of the mixed recipe, scored as docs/RESULTS.md scores the shipped run: MixRI at S = 12 with
# ground-truth boxes on the two development sets (VAL_SCANS: the validation scans' BOP set; the held-out
# generated objects, seed 1), then at S = 8, 12, 24 on the two test sets with their CNOS detections (TEST_SCANS:
# the test scans' BOP set; the embedded set, seed 0). The development figures are the ones to choose on; the
# test figures are for reporting. MODEL_FLAGS are the arm's model overrides, as it was trained with them.
# OUT/{val_scans,val_gen}.json hold the development AR, OUT/{scans,embedded}.txt the test sweeps.
# CONFIG (configs/cpu.py), DEV_REFS (12) and TEST_REFS (8,12,24) change the evaluation config and the S values,
# for MixRI+ (CONFIG=configs/mixri_plus.py:cpu DEV_REFS=4 TEST_REFS=4).
#   VAL_SCANS=DIR TEST_SCANS=DIR bash bench/accuracy/ablation_mix.sh runs/cpu_mix_nosap results/nosap \
#     --config.model.use_sap=False
set -euo pipefail
WORKDIR=$1
OUT=$2
shift 2
MODEL_FLAGS=("$@")
PY=${PY:-.venv/bin/python}
CONFIG=${CONFIG:-configs/cpu.py}
DEV_REFS=${DEV_REFS:-12}
TEST_REFS=${TEST_REFS:-8,12,24}
: "${VAL_SCANS:?the validation scans BOP set (make_synthetic.py --kind bop --meshes ... --seed 1)}"
: "${TEST_SCANS:?the test scans BOP set (make_synthetic.py --kind bop --meshes ... --mesh_split test)}"
source "$(dirname "$0")/bop_set.sh"
embedded_bop_set configs/cpu.py 1
GEN_VAL=$DATASET
embedded_bop_set configs/cpu.py
GEN_TEST=$DATASET
GEN_TEST_DETECTIONS=$DETECTIONS
mkdir -p "$OUT"

score() {  # NAME DSNAME (the BOP dataset name in the CSV's) DATASET DETECTIONS [eval.py flags...]
  local name=$1 dsname=$2 dataset=$3 detections=$4; shift 4
  $PY eval.py --config "$CONFIG" --workdir "$WORKDIR" "${MODEL_FLAGS[@]}" --dataset_dir "$dataset" \
    --detections "$detections" --output "$OUT/$name/mixri_${dsname}-test.csv" "$@" 2>"$OUT/$name.log"
}

score val_scans scans "$VAL_SCANS" gt --config.test.num_refs="$DEV_REFS" | tail -n 1 >"$OUT/val_scans.json"
score val_gen synth "$GEN_VAL" gt --config.test.num_refs="$DEV_REFS" | tail -n 1 >"$OUT/val_gen.json"
score scans scans "$TEST_SCANS" "$TEST_SCANS/detections_cnos.json" --config.test.cache_reference_features=True \
  --sweep test.num_refs="$TEST_REFS" >"$OUT/scans.txt"
score embedded synth "$GEN_TEST" "$GEN_TEST_DETECTIONS" --config.test.cache_reference_features=True \
  --sweep test.num_refs="$TEST_REFS" >"$OUT/embedded.txt"
