#!/usr/bin/env bash
# The synthetic 4-detector experiment (paper Tables III-V) on the demo buffet's table:
# one Rainbow policy per reward IoU setting, trained on the policy-train sequences,
# exported to ONNX (into build/; the 4-detector AP@0.5:0.95 policy also becomes the demo's,
# edge_buffet/assets/demo/policy.onnx), then every policy evaluated on the test sequences.
# Resumable: a run that was killed continues from its last checkpoint.
#
#   bash examples/synthetic/run.sh                    # the paper configuration (300k steps)
#   SETTINGS="coco" STEPS=100000 bash examples/synthetic/run.sh
#   DETECTORS=resnet50-fpn-rgb,fbnet-lidar TAG=2models bash examples/synthetic/run.sh   # Table V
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
OUT=examples/synthetic
POLICIES=${POLICIES:-$RUNS/policies}
[ -f "$TABLE" ] || { echo "no $TABLE: run 'make demo-assets' (or export/demo_card.sh) first" >&2; exit 2; }
det_args=()
[ -n "$DETECTORS" ] && det_args=(--detectors "$DETECTORS")
policies=()
for iou in $SETTINGS; do
  run="$RUNS/$TAG-$iou"
  resume=()
  [ -f "$run/last.pt" ] && resume=(--resume)
  $PY -m edge_buffet train --table "$TABLE" --profile jetson-agx-xavier --iou "$iou" \
      --observation rgb84 --train-sequences 'policy-train-*' --steps "$STEPS" \
      --threads "$THREADS" --precision "$PRECISION" --seed 0 "${det_args[@]}" \
      --out "$run" --quiet "${resume[@]}"
  mkdir -p "$POLICIES"
  $PY -m edge_buffet export policy --run "$run" --out "$POLICIES/policy-$TAG-$iou.onnx"
  policies+=(--policy "$POLICIES/policy-$TAG-$iou.onnx")
  # the demo's policy: the 4-detector one trained with the AP@0.5:0.95 reward
  [ "$TAG" = 4models ] && [ "$iou" = coco ] && cp "$POLICIES/policy-$TAG-$iou.onnx" edge_buffet/assets/demo/policy.onnx
done
extra=()
[ -z "$DETECTORS" ] && extra=(--lighting fbnet-lidar,resnet50-fpn-rgb --without resnet50-fpn-lidar)
$PY -m edge_buffet evaluate --table "$TABLE" --profile jetson-agx-xavier --sequences 'test-*' \
    "${det_args[@]}" "${extra[@]}" "${policies[@]}" --out "$OUT/results-$TAG"
