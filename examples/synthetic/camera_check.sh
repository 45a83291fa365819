#!/usr/bin/env bash
# Does a change of the camera's world take what the camera sees? A check before the buffet
# is retrained on it (examples/synthetic/HISTORY.md, "What the camera still sees at
# night"): the demo data with the `dataset synth` flags in SYNTH_ARGS (default
# `--max-exposure 0.033`: a 1/30 s exposure's motion blur; they add to the demo preset,
# which has wet glass 0.4 since 2026-12-24, so the runs below, made before, need
# `--wet-glass 0` added and the buffet of that date), the demo models named in
# MODELS (default resnet-rgb, big RGB; export/demo_assets.sh's names) retrained on it
# with the demo recipe, then recall_by_size.py, moving and stopped, on the 21 clear day,
# dusk-to-night and night policy-train sequences (training and validation ones: no test
# sequence is looked at; WEATHER=rain: the 14 day-to-dusk and night ones in rain, scored
# in rain; WEATHER=fog: the 7 foggy days). The changed world's table holds each
# retrained model beside the committed one (its name with -sharp) and the other
# committed models; the unchanged world's table (the demo data, SHARP, generated when missing) the four
# committed models on the same sequences. With big RGB alone about 90 min on the 2-core
# AMD EPYC VM beside other jobs (data 6 each, the training 55, the tables 11 and 9; the
# training took 43 alone in make demo-assets); with both RGB models 87 min beside other
# jobs, the changed world's data already written (trainings 47 and 21, tables 11 and 7);
# in rain (14 sequences) with both RGB models 86 min, partly beside a CI run (data 10,
# trainings 51 and 18, tables 7).
#
#   bash examples/synthetic/camera_check.sh     # OUT=build/camera-check SHARP=build/demo-data
#   SYNTH_ARGS="--lamp-glare 16" MODELS="resnet-rgb fbnet-rgb" OUT=build/glare16 \
#     bash examples/synthetic/camera_check.sh
#   SYNTH_ARGS="--wet-glass 0.4" MODELS="resnet-rgb fbnet-rgb" WEATHER=rain OUT=build/wet40 \
#     bash examples/synthetic/camera_check.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-build/camera-check}
SYNTH_ARGS=${SYNTH_ARGS:---max-exposure 0.033}
SHARP=${SHARP:-build/demo-data}
MODELS=${MODELS:-resnet-rgb}  # the demo models to retrain (export/demo_assets.sh's names)
ASSETS=edge_buffet/assets/demo
# the weather to score in; its mixes of the demo plan (synth.DEMO_PLAN, 8 per cycle)
WEATHER=${WEATHER:-clear}
case $WEATHER in
  clear) MIXES="0 5 6" ;;  # day, dusk-to-night, night
  rain) MIXES="2 7" ;;     # day-to-dusk in rain, night in rain
  fog) MIXES="3" ;;        # day in fog
  *) echo "camera_check.sh: unknown WEATHER '$WEATHER' (clear, rain or fog)" >&2; exit 2 ;;
esac
SEQS=$(for i in $(seq 16 31) $(seq 48 87); do
  if [[ " $MIXES " == *" $(( (i - 16) % 8 )) "* ]]; then printf 'policy-train-%03d,' "$i"; fi
done)
SEQS=${SEQS%,}
mkdir -p "$OUT"
[ -f "$OUT/data/annotations.json" ] ||
  $PY -m edge_buffet dataset synth --preset demo --seed 0 $SYNTH_ARGS --out "$OUT/data" --quiet
# the models in MODELS retrained with the demo recipe, exported beside the tables
DATA="$OUT/data" RUNS="$OUT/runs" ASSETS="$OUT" MODELS="$MODELS" PY="$PY" bash export/demo_assets.sh
# portfolio name:ONNX file:modality of the four demo models
specs="resnet50-fpn-rgb:resnet-rgb:rgb resnet50-fpn-lidar:resnet-lidar:lidar fbnet-rgb:fbnet-rgb:rgb fbnet-lidar:fbnet-lidar:lidar"
entry() { echo "  - {name: $1, modality: $3, kind: onnx, model: $2.onnx, options: {score_threshold: 0.05}}"; }
portfolio="schema: edge-buffet-portfolio/1
classes: [car, pedestrian, cyclist]
detectors:"
sharp=$portfolio
for spec in $specs; do
  IFS=: read -r name file modality <<<"$spec"
  cp "$ASSETS/$file.onnx" "$OUT/sharp-$file.onnx"
  sharp+=$'\n'$(entry "$name" "sharp-$file" "$modality")
  if [[ " $MODELS " == *" $file "* ]]; then  # retrained, and the committed one beside it
    portfolio+=$'\n'$(entry "$name" "$file" "$modality")$'\n'$(entry "$name-sharp" "sharp-$file" "$modality")
  else
    portfolio+=$'\n'$(entry "$name" "sharp-$file" "$modality")
  fi
done
echo "$portfolio" > "$OUT/portfolio.yaml"
echo "$sharp" > "$OUT/sharp.yaml"
[ -f "$OUT/table.npz" ] ||
  $PY -m edge_buffet table build --portfolio "$OUT/portfolio.yaml" --data "$OUT/data" \
      --sequences "$SEQS" --out "$OUT/table.npz" --quiet
[ -f "$SHARP/annotations.json" ] ||
  $PY -m edge_buffet dataset synth --preset demo --seed 0 --out "$SHARP" --quiet
[ -f "$OUT/sharp-table.npz" ] ||
  $PY -m edge_buffet table build --portfolio "$OUT/sharp.yaml" --data "$SHARP" \
      --sequences "$SEQS" --out "$OUT/sharp-table.npz" --quiet
for table in "$OUT/table.npz" "$OUT/sharp-table.npz"; do
  for motion in moving stopped; do
    $PY examples/synthetic/recall_by_size.py "$table" --sequences policy-train --motion "$motion" \
        --weather "$WEATHER"
  done
done
