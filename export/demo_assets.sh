#!/usr/bin/env bash
# Rebuild the bundled demo buffet from scratch: data, four detectors, ONNX export with
# parity, and the model card. `make demo-assets` runs this. On the 2-core development VM
# it takes about two hours: three trainings of 1000 iterations (13-19 min each) and the
# big RGB model's 2500 (47 min), which it needs to be the best detector by day.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DATA=${DATA:-build/demo-data}
RUNS=${RUNS:-build/demo-runs}
ASSETS=${ASSETS:-edge_buffet/assets/demo}
ITERS=${ITERS:-1000}
RGB_ITERS=${RGB_ITERS:-2500}  # the big RGB model learns slowest from scratch
mkdir -p "$RUNS" "$ASSETS"
[ -f "$DATA/annotations.json" ] || $PY -m edge_buffet dataset synth --preset demo --seed 0 --out "$DATA" --quiet
for spec in resnet18-fpn-narrow:rgb resnet18-fpn-narrow:lidar fbnet-fpn-lite:rgb fbnet-fpn-lite:lidar; do
  arch=${spec%%:*}; modality=${spec##*:}
  family=$([ "$arch" = fbnet-fpn-lite ] && echo fbnet || echo resnet)
  name="$family-$modality"
  iters=$([ "$name" = resnet-rgb ] && echo "$RGB_ITERS" || echo "$ITERS")
  [ -f "$RUNS/$name/done" ] && continue
  start=$(date +%s)
  $PY -m edge_buffet detector train --arch "$arch" --modality "$modality" --data "$DATA" \
      --split detector-train --out "$RUNS/$name" --epochs 100 --max-iters "$iters" \
      --batch-size 4 --lr 1e-3 --warmup 100 --seed 0 --quiet $([ -f "$RUNS/$name/checkpoint.pt" ] && echo --resume)
  echo $(( $(date +%s) - start )) > "$RUNS/$name/done"
done
for name in resnet-rgb resnet-lidar fbnet-rgb fbnet-lidar; do
  modality=${name##*-}
  $PY -m edge_buffet detector export --checkpoint "$RUNS/$name/checkpoint.pt" --out "$ASSETS/$name.onnx" \
      --frames "$DATA/annotations.json" 2>&1 | grep -v -i warn
done
