#!/usr/bin/env bash
# The synthetic 4-detector experiment (paper Tables III-V) on the demo buffet's table:
# one Rainbow policy per reward IoU setting, trained on the policy-train sequences,
# exported to ONNX (into build/), then every policy evaluated on the test sequences.
# Resumable: a run that was killed continues from its last checkpoint.
#
#   bash examples/synthetic/run.sh                    # the paper configuration (300k steps)
#   SETTINGS="coco" STEPS=100000 bash examples/synthetic/run.sh
#   DETECTORS=resnet50-fpn-rgb,fbnet-lidar TAG=2models bash examples/synthetic/run.sh   # Table V
# Other knobs: TRAIN_SEQUENCES / VAL_SEQUENCES (train's --train-sequences / --val-sequences),
# SUPPORT, DISCOUNT (train's --support / --discount), EVAL_TABLE (the table evaluated on;
# default TABLE). examples/synthetic/more-data.sh uses them.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
TABLE=${TABLE:-build/demo-table.npz}
RUNS=${RUNS:-build/synthetic-runs}
STEPS=${STEPS:-300000}
SETTINGS=${SETTINGS:-coco 0.5 0.7}
THREADS=${THREADS:-1}
PRECISION=${PRECISION:-float32}
DETECTORS=${DETECTORS:-}
TAG=${TAG:-4models}
TRAIN_SEQUENCES=${TRAIN_SEQUENCES:-policy-train-*}
VAL_SEQUENCES=${VAL_SEQUENCES:-}
SUPPORT=${SUPPORT:-reward}
DISCOUNT=${DISCOUNT:-decision}
EVAL_TABLE=${EVAL_TABLE:-$TABLE}
OUT=examples/synthetic
POLICIES=${POLICIES:-$RUNS/policies}
[ -f "$TABLE" ] || { echo "no $TABLE: run 'make demo-assets' (or export/demo_card.sh) first" >&2; exit 2; }
det_args=()
[ -n "$DETECTORS" ] && det_args=(--detectors "$DETECTORS")
val_args=()
[ -n "$VAL_SEQUENCES" ] && val_args=(--val-sequences "$VAL_SEQUENCES")
policies=()
for iou in $SETTINGS; do
  run="$RUNS/$TAG-$iou"
  resume=()
  [ -f "$run/last.pt" ] && resume=(--resume)
  $PY -m edge_buffet train --table "$TABLE" --profile jetson-agx-xavier --iou "$iou" \
      --observation rgb84 --train-sequences "$TRAIN_SEQUENCES" "${val_args[@]}" --steps "$STEPS" \
      --threads "$THREADS" --precision "$PRECISION" --support "$SUPPORT" --discount "$DISCOUNT" \
      --seed 0 "${det_args[@]}" \
      --out "$run" --quiet "${resume[@]}"
  mkdir -p "$POLICIES"
  $PY -m edge_buffet export policy --run "$run" --out "$POLICIES/policy-$TAG-$iou.onnx"
  policies+=(--policy "$POLICIES/policy-$TAG-$iou.onnx")
done
extra=()
[ -z "$DETECTORS" ] && extra=(--lighting fbnet-lidar,resnet50-fpn-rgb --without resnet50-fpn-lidar)
$PY -m edge_buffet evaluate --table "$EVAL_TABLE" --profile jetson-agx-xavier --sequences 'test-*' \
    "${det_args[@]}" "${extra[@]}" "${policies[@]}" --out "$OUT/results-$TAG"
