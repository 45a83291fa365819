#!/usr/bin/env bash
# More policy-training data and a validation split of its own: a second synthetic world
# (the demo preset with seed 1; none of it was seen by the detectors) is run through the
# demo buffet and merged with the demo table; the policy trains on the 6 policy-train
# sequences of seed 0 plus 18 sequences of seed 1 (2,880 frames instead of 720), picks its
# checkpoint on seed 1's 6 test sequences, and is evaluated on seed 0's test sequences,
# the same frames as examples/synthetic/run.sh. Resumable like run.sh.
#
#   bash examples/synthetic/more-data.sh                     # AP@0.5:0.95, 300k steps
#   SUPPORT=frames TAG=moredata-frames bash examples/synthetic/more-data.sh   # finer C51 support
#   DISCOUNT=frame STEPS=150000 TAG=moredata-perframe bash examples/synthetic/more-data.sh
#   SETTINGS="coco 0.5 0.7" bash examples/synthetic/more-data.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
TABLE=${TABLE:-build/demo-table.npz}
DATA1=${DATA1:-build/demo-data-seed1}
TABLE1=${TABLE1:-build/demo-table-seed1.npz}
MERGED=${MERGED:-build/demo-table-2seeds.npz}
RUNS=${RUNS:-build/synthetic-runs}
POLICIES=${POLICIES:-$RUNS/policies}
STEPS=${STEPS:-300000}
SETTINGS=${SETTINGS:-coco}
THREADS=${THREADS:-2}
SUPPORT=${SUPPORT:-reward}
DISCOUNT=${DISCOUNT:-decision}
TAG=${TAG:-moredata}
OUT=examples/synthetic/results-$TAG
[ -f "$TABLE" ] || { echo "no $TABLE: run 'make demo-assets' (or export/demo_card.sh) first" >&2; exit 2; }
[ -f "$DATA1/annotations.json" ] ||
  $PY -m edge_buffet dataset synth --preset demo --seed 1 --out "$DATA1" --quiet
[ -f "$TABLE1" ] ||
  $PY -m edge_buffet table build --portfolio edge_buffet/assets/demo/portfolio.yaml \
      --data "$DATA1" --out "$TABLE1" --quiet
[ -f "$MERGED" ] ||
  $PY -m edge_buffet table merge "$TABLE" "$TABLE1" --prefix '' --prefix s1- --out "$MERGED"
policies=()
for iou in $SETTINGS; do
  run="$RUNS/$TAG-$iou"
  resume=()
  [ -f "$run/last.pt" ] && resume=(--resume)
  $PY -m edge_buffet train --table "$MERGED" --profile jetson-agx-xavier --iou "$iou" \
      --observation rgb84 --train-sequences 'policy-train-*,s1-detector-train-*,s1-policy-train-*' \
      --val-sequences 's1-test-*' --steps "$STEPS" --threads "$THREADS" --support "$SUPPORT" \
      --discount "$DISCOUNT" --seed 0 \
      --out "$run" --quiet "${resume[@]}"
  mkdir -p "$POLICIES"
  $PY -m edge_buffet export policy --run "$run" --out "$POLICIES/policy-$TAG-$iou.onnx"
  policies+=(--policy "$POLICIES/policy-$TAG-$iou.onnx")
done
$PY -m edge_buffet evaluate --table "$TABLE" --profile jetson-agx-xavier --sequences 'test-*' \
    --lighting fbnet-lidar,resnet50-fpn-rgb "${policies[@]}" --out "$OUT"
