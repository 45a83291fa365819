#!/usr/bin/env bash
# Rebuild the bundled demo buffet from scratch: data, four detectors, ONNX export with
# parity, and the model card. `make demo-assets` runs this. On the 2-core AMD EPYC VM
# (2026-12-25, the committed buffet) it took about 85 min: the data 5 (136 sequences), the
# four trainings 59 on the 64 detector-train sequences (big RGB 27, big lidar 13, small
# RGB 14, small lidar 5), the exports 1, the table of the 72 policy-train and test
# sequences 18 (export/demo_card.sh). The big
# models are ResNet-18 at 3/8 width (resnet18-fpn-narrow), the small ones at 1/4 width
# (resnet18-fpn-slim; the FBNet-C x0.5 of the zoo learned about three times slower here)
# on frames they shrink to 0.4 of their size first
# (--input-scale 0.4: at full size the slim model was as accurate as the big one, and
# small, far objects are what a fast model misses; at 0.5 the small models kept 0.58
# (RGB) and 0.71 (lidar) of the big ones' AP, where the paper's FBNets keep 0.52 (RGB)
# and 0.66 (lidar) of ResNet-50-FPN's, Table I). Every model trains with a
# cosine-decayed rate from 2e-3 and 128 sampled proposals per image (on this CPU
# RoIAlign's backward pass was half of an iteration at torchvision's 512); the RGB models,
# which learn slowest from random initialisation, get 3000 iterations (the small one
# 4500: at 0.5 and 3000 it stayed behind the small lidar model, where the paper's
# FBNet RGB is ahead), the lidar models 1500.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DATA=${DATA:-build/demo-data}
RUNS=${RUNS:-build/demo-runs}
ASSETS=${ASSETS:-edge_buffet/assets/demo}
ITERS=${ITERS:-1500}          # lidar models
RGB_ITERS=${RGB_ITERS:-3000}  # RGB models: they learn slowest from scratch
SMALL_RGB_ITERS=${SMALL_RGB_ITERS:-4500}
SMALL_SCALE=${SMALL_SCALE:-0.4}  # the small models' input scale
# the runs to train and export (examples/synthetic/camera_check.sh retrains some of them)
MODELS=${MODELS:-resnet-rgb resnet-lidar fbnet-rgb fbnet-lidar}
for name in $MODELS; do
  case $name in resnet-rgb | resnet-lidar | fbnet-rgb | fbnet-lidar) ;;
    *) echo "demo_assets.sh: unknown model '$name' in MODELS (resnet-rgb resnet-lidar fbnet-rgb fbnet-lidar)" >&2; exit 2 ;;
  esac
done
mkdir -p "$RUNS" "$ASSETS"
[ -f "$DATA/annotations.json" ] || $PY -m edge_buffet dataset synth --preset demo --seed 0 --out "$DATA" --quiet
# run/ONNX name (the portfolio's file, named for the paper's model it stands in for):arch
for spec in resnet-rgb:resnet18-fpn-narrow resnet-lidar:resnet18-fpn-narrow \
            fbnet-rgb:resnet18-fpn-slim fbnet-lidar:resnet18-fpn-slim; do
  name=${spec%%:*}; arch=${spec##*:}; modality=${name##*-}
  [[ " $MODELS " == *" $name "* ]] || continue
  iters=$([ "$modality" = rgb ] && echo "$RGB_ITERS" || echo "$ITERS")
  [ "$name" = fbnet-rgb ] && iters=$SMALL_RGB_ITERS
  scale=$([ "$arch" = resnet18-fpn-slim ] && echo "$SMALL_SCALE" || echo 1)
  recipe=(--max-iters "$iters" --lr 2e-3 --schedule cosine --roi-samples 128 --input-scale "$scale")
  [ -f "$RUNS/$name/done" ] && continue
  start=$(date +%s)
  $PY -m edge_buffet detector train --arch "$arch" --modality "$modality" --data "$DATA" \
      --split detector-train --out "$RUNS/$name" --epochs 100 "${recipe[@]}" \
      --batch-size 4 --warmup 100 --seed 0 --quiet $([ -f "$RUNS/$name/checkpoint.pt" ] && echo --resume)
  echo $(( $(date +%s) - start )) > "$RUNS/$name/done"
done
for name in $MODELS; do
  $PY -m edge_buffet detector export --checkpoint "$RUNS/$name/checkpoint.pt" --out "$ASSETS/$name.onnx" \
      --frames "$DATA/annotations.json" 2>&1 | grep -v -i warn
done
