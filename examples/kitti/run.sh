#!/usr/bin/env bash
# The KITTI experiment (issue 14): every learner, one policy per IoU setting, on the fixed
# split written down before any training (train 0000-0004, validate 0005-0006, test
# 0007-0010). Per setting the learner with the best *validation* AP is exported with
# --safe (if even it lost to a single detector on validation, the single is shipped) as
# examples/kitti/policy-SETTING.onnx; then everything is evaluated on the test sequences.
# Reruns skip finished runs.
#
#   bash examples/kitti/run.sh                  # all three settings
#   SETTINGS="coco" bash examples/kitti/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
ROOT=${ROOT:-../shared/data/kitti-tracking}
TABLE=${TABLE:-build/kitti-table.npz}
RUNS=${RUNS:-build}
SETTINGS=${SETTINGS:-coco 0.5 0.7}
TRAIN=0000,0001,0002,0003,0004
VAL=0005,0006
TEST=0007,0008,0009,0010
OUT=${OUT:-examples/kitti}  # where the shipped policies and results go (to try a change)
[ -f "$TABLE" ] || $PY -m edge_buffet table build --from kitti --root "$ROOT" --out "$TABLE" --quiet
common=(--table "$TABLE" --profile kitti-buffet --train-sequences "$TRAIN" --val-sequences "$VAL" --quiet)
mkdir -p "$RUNS/kitti-policies"
evals=()
for iou in $SETTINGS; do
  # name | train arguments (the paper's Rainbow on raster84; the others with the decision state)
  runs=(
    "rainbow-decision-$iou|--observation raster84 --discount decision --config examples/kitti/config.yaml"
    "rainbow-frame-$iou|--observation raster84 --discount frame --config examples/kitti/config.yaml"
    "rainbowall-$iou|--observation raster84+state-noimage --learner rainbow-all --steps 30000 --threads 1"
    "guided-rollout-$iou|--observation raster84+state-noimage --learner guided --target rollout --threads 1"
    "guided-oracle-$iou|--observation raster84+state-noimage --learner guided --target oracle --threads 1"
  )
  best="" best_ap=-1
  for spec in "${runs[@]}"; do
    name=${spec%%|*}
    read -r -a args <<< "${spec#*|}"
    run="$RUNS/kitti-$name"
    if [ -f "$run/last.pt" ]; then  # Rainbow: continue (or say there is nothing to do)
      $PY -m edge_buffet train "${common[@]}" --iou "$iou" "${args[@]}" --out "$run" --resume
    elif [ ! -f "$run/best.pt" ]; then  # a finished guided run has best.pt and no last.pt
      $PY -m edge_buffet train "${common[@]}" --iou "$iou" "${args[@]}" --out "$run"
    fi
    policy="$RUNS/kitti-policies/$name.onnx"
    $PY -m edge_buffet export policy --run "$run" --out "$policy" 2>/dev/null
    evals+=(--policy "$policy")
    ap=$($PY -c "import json,onnx,sys; print(json.loads(onnx.load(sys.argv[1]).metadata_props[0].value)['val_ap'])" "$policy")
    echo "$iou $name: validation AP $ap"
    if $PY -c "import sys; sys.exit(0 if float(sys.argv[1]) > float(sys.argv[2]) else 1)" "$ap" "$best_ap"; then
      best=$name best_ap=$ap
    fi
  done
  echo "$iou: best by validation $best ($best_ap)"
  $PY -m edge_buffet export policy --run "$RUNS/kitti-$best" --out "$OUT/policy-$iou.onnx" --safe
  evals+=(--policy "$OUT/policy-$iou.onnx")
done
$PY -m edge_buffet evaluate --table "$TABLE" --profile kitti-buffet --sequences "$TEST" \
    --probe-train "$TRAIN,$VAL" "${evals[@]}" --out "$OUT/results"
