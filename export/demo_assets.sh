#!/usr/bin/env bash
# Rebuild the bundled demo buffet from scratch: data, four detectors, ONNX export with
# parity, and the model card. `make demo-assets` runs this. On the 2-core development VM
# it takes about 70 minutes: four trainings of 13-19 minutes each. The big RGB model, which
# learns slowest, gets 2000 iterations at a cosine-decayed rate and a smaller RoI sample
# (faster iterations) so that it is the best detector by day within that time.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DATA=${DATA:-build/demo-data}
RUNS=${RUNS:-build/demo-runs}
ASSETS=${ASSETS:-edge_buffet/assets/demo}
ITERS=${ITERS:-1000}
RGB_ITERS=${RGB_ITERS:-2000}  # the big RGB model learns slowest from scratch
mkdir -p "$RUNS" "$ASSETS"
[ -f "$DATA/annotations.json" ] || $PY -m edge_buffet dataset synth --preset demo --seed 0 --out "$DATA" --quiet
for spec in resnet18-fpn-narrow:rgb resnet18-fpn-narrow:lidar fbnet-fpn-lite:rgb fbnet-fpn-lite:lidar; do
  arch=${spec%%:*}; modality=${spec##*:}
  family=$([ "$arch" = fbnet-fpn-lite ] && echo fbnet || echo resnet)
  name="$family-$modality"
  recipe=(--max-iters "$ITERS" --lr 1e-3)
  [ "$name" = resnet-rgb ] && recipe=(--max-iters "$RGB_ITERS" --lr 2e-3 --schedule cosine --roi-samples 128)
  [ -f "$RUNS/$name/done" ] && continue
  start=$(date +%s)
  $PY -m edge_buffet detector train --arch "$arch" --modality "$modality" --data "$DATA" \
      --split detector-train --out "$RUNS/$name" --epochs 100 "${recipe[@]}" \
      --batch-size 4 --warmup 100 --seed 0 --quiet $([ -f "$RUNS/$name/checkpoint.pt" ] && echo --resume)
  echo $(( $(date +%s) - start )) > "$RUNS/$name/done"
done
for name in resnet-rgb resnet-lidar fbnet-rgb fbnet-lidar; do
  modality=${name##*-}
  $PY -m edge_buffet detector export --checkpoint "$RUNS/$name/checkpoint.pt" --out "$ASSETS/$name.onnx" \
      --frames "$DATA/annotations.json" 2>&1 | grep -v -i warn
done
