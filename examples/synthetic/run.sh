#!/usr/bin/env bash
# The synthetic experiment (paper Tables III-V) on the demo buffet's table, on a fixed split
# written down before any training: policy-train-016 to -031 and -056 to -079 (40
# sequences, each of the demo preset's 8 planned mixes five times) train the policies,
# policy-train-048 to -055 and -080 to -087 (each mix twice) validate, the 16 test
# sequences are only evaluated. (Until 2026-12-17 it was 016-031 and 048-055: on 8
# validation sequences big lidar led big RGB by 0.018, on the 24 together big RGB led by
# 0.012, too few to choose on. Before that validation was 4 of the 16 first ones, where
# the small RGB model was the best single and not on the rest.) Per IoU
# setting: the paper's Rainbow (rgb84, decision discount, 20k steps: config.yaml), the
# guided learner (rgb84 + decision state, rollout target; the oracle target,
# LEARNERS=guided-oracle, never won validation on the earlier worlds and is left out by
# default) and the linear learner (evaluate's probe with squares, as a policy: none+state,
# rollout target). The learner with the best *validation* AP is exported with --safe as
# examples/synthetic/policy-SETTING.onnx (the AP@0.5:0.95 one is also the demo's
# policy.onnx); then everything is evaluated on the test sequences, and the 2-detector
# ablation (big RGB, small lidar; paper Table V) the same way. Reruns skip finished runs.
#
#   bash examples/synthetic/run.sh                  # all three settings and the ablation
#   SETTINGS="coco" ABLATION=0 bash examples/synthetic/run.sh
#   LEARNERS=rainbow TRAIN_ONLY=1 bash examples/synthetic/run.sh &   # train in two processes,
#   LEARNERS=guided-rollout TRAIN_ONLY=1 bash examples/synthetic/run.sh; wait   # then select
#   bash examples/synthetic/run.sh                  # and evaluate (finished runs are skipped)
# The lighting heuristic's pair (big lidar when dark, small RGB when bright) was chosen on
# the 56 training and validation sequences of the buffet trained on 64 drives (2026-12-25;
# the same pair won for the buffets before it, 2026-12-18 and -24), each pair's threshold
# tuned there: AP@0.7 / 0.5 / 0.5:0.95 0.232 / 0.375 / 0.197, against 0.222 / 0.370 /
# 0.191 for the big pair, 0.223 / 0.356 / 0.190 for the small pair (its tuned threshold
# never switches: small RGB alone) and 0.203 / 0.350 / 0.179 for small lidar when dark and
# big RGB when bright; the best single there is small RGB at AP@0.7 and AP@0.5:0.95
# (0.223, 0.190) and small RGB and big lidar at AP@0.5 (0.356 each) (`evaluate --sequences
# "$TRAIN,$VAL" --probe-train "$TRAIN,$VAL" --no-probe --lighting DARK,BRIGHT`). The
# ablation has one pair.
# GUIDED_ROUNDS sets the guided learners' rounds (DAgger or policy iteration; default 3),
# GUIDED_EPOCHS their passes over the states per round (default 4: with the learner's
# default of 12, chosen on KITTI, the rollout target scored 0.212 on the training
# sequences and 0.176 on validation at AP@0.5:0.95, with 4 0.206 and 0.189, in a third
# of the time);
# SKIP_MISSING=1 trains nothing: each setting's selection is among the learners whose runs
# are finished (e.g. Rainbow in every setting, the guided learners in some);
# MAIN=0 skips the 4-detector set (e.g. to train the ablation in a second process); OUT
# writes the policies and results elsewhere (the demo's policy.onnx is then left alone);
# TRAIN and VAL (comma-separated sequence names) replace the split.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
TABLE=${TABLE:-build/demo-table.npz}
RUNS=${RUNS:-build/synthetic-runs}
SETTINGS=${SETTINGS:-coco 0.5 0.7}
ABLATION=${ABLATION:-1}
LEARNERS=${LEARNERS:-rainbow guided-rollout linear}  # or add guided-oracle (below)
TRAIN_ONLY=${TRAIN_ONLY:-0}
SKIP_MISSING=${SKIP_MISSING:-0}
MAIN=${MAIN:-1}
VAL=${VAL:-$(printf 'policy-train-%03d,' $(seq 48 55) $(seq 80 87))}; VAL=${VAL%,}
TRAIN=${TRAIN:-$(printf 'policy-train-%03d,' $(seq 16 31) $(seq 56 79))}; TRAIN=${TRAIN%,}
OUT=${OUT:-examples/synthetic}  # where the shipped policies and results go
[ -f "$TABLE" ] || { echo "no $TABLE: run 'make demo-assets' first" >&2; exit 2; }
common=(--table "$TABLE" --profile jetson-agx-xavier --train-sequences "$TRAIN" --val-sequences "$VAL" --quiet)
mkdir -p "$RUNS/policies" "$OUT"

val_ap() {  # the validation AP an exported policy carries in its metadata
  $PY -c "import json,onnx,sys; print(json.loads(onnx.load(sys.argv[1]).metadata_props[0].value)['val_ap'])" "$1"
}

train_set() {  # TAG DETECTORS(or empty) LEARNERS...: train, export, pick the best by validation
  local tag=$1 dets=$2; shift 2
  local det_args=()
  [ -n "$dets" ] && det_args=(--detectors "$dets")
  for iou in $SETTINGS; do
    local best="" best_ap=-1
    for spec in "$@"; do
      local name=${spec%%|*}
      [[ " $LEARNERS " == *" $name "* ]] || continue
      read -r -a args <<< "${spec#*|}"
      local run="$RUNS/$tag-$name-$iou"
      # SKIP_MISSING=1: select among the runs that are there, train none
      [ "$SKIP_MISSING" = 1 ] && [ ! -f "$run/best.pt" ] && continue
      if [ -f "$run/last.pt" ]; then  # Rainbow: continue (or say there is nothing to do)
        $PY -m edge_buffet train "${common[@]}" "${det_args[@]}" --iou "$iou" "${args[@]}" --out "$run" --resume
      elif [ ! -f "$run/best.pt" ]; then  # a finished guided run has best.pt and no last.pt
        $PY -m edge_buffet train "${common[@]}" "${det_args[@]}" --iou "$iou" "${args[@]}" --out "$run"
      fi
      [ "$TRAIN_ONLY" = 1 ] && continue
      local policy="$RUNS/policies/$tag-$name-$iou.onnx"
      $PY -m edge_buffet export policy --run "$run" --out "$policy" 2>/dev/null
      evals+=(--policy "$policy")
      local ap; ap=$(val_ap "$policy")
      echo "$tag $iou $name: validation AP $ap"
      if $PY -c "import sys; sys.exit(0 if float(sys.argv[1]) > float(sys.argv[2]) else 1)" "$ap" "$best_ap"; then
        best=$name best_ap=$ap
      fi
    done
    [ "$TRAIN_ONLY" = 1 ] && continue
    [ -n "$best" ] || { echo "$tag $iou: no finished run to select from (SKIP_MISSING)"; continue; }
    echo "$tag $iou: best by validation $best ($best_ap)"
    local shipped="$OUT/policy-$tag-$iou.onnx"
    [ "$tag" = 4models ] && shipped="$OUT/policy-$iou.onnx"
    $PY -m edge_buffet export policy --run "$RUNS/$tag-$best-$iou" --out "$shipped" --safe
    evals+=(--policy "$shipped")
  done
}

learners=(
  "rainbow|--observation rgb84 --discount decision --config examples/synthetic/config.yaml"
  "guided-oracle|--observation rgb84+state --learner guided --target oracle --threads 1 --rounds ${GUIDED_ROUNDS:-3} --epochs ${GUIDED_EPOCHS:-4}"
  "guided-rollout|--observation rgb84+state --learner guided --target rollout --threads 1 --rounds ${GUIDED_ROUNDS:-3} --epochs ${GUIDED_EPOCHS:-4}"
  "linear|--observation none+state --learner linear"
)
evals=()
[ "$MAIN" = 0 ] || train_set 4models "" "${learners[@]}"
[ "$TRAIN_ONLY" = 1 ] || [ "$MAIN" = 0 ] || $PY -m edge_buffet evaluate --table "$TABLE" --profile jetson-agx-xavier --sequences 'test-*' \
    --probe-train "$TRAIN,$VAL" --probe-squares --lighting resnet50-fpn-lidar,fbnet-rgb --without resnet50-fpn-lidar \
    "${evals[@]}" --out "$OUT/results-4models"
[ "$TRAIN_ONLY" = 1 ] || [ "$MAIN" = 0 ] || [ "$OUT" != examples/synthetic ] || [ ! -f "$OUT/policy-coco.onnx" ] || cp "$OUT/policy-coco.onnx" edge_buffet/assets/demo/policy.onnx
if [ "$ABLATION" = 1 ]; then
  evals=()
  train_set 2models resnet50-fpn-rgb,fbnet-lidar "${learners[@]:1}"
  [ "$TRAIN_ONLY" = 1 ] || $PY -m edge_buffet evaluate --table "$TABLE" --profile jetson-agx-xavier --sequences 'test-*' \
      --detectors resnet50-fpn-rgb,fbnet-lidar --probe-train "$TRAIN,$VAL" --probe-squares \
      --lighting fbnet-lidar,resnet50-fpn-rgb "${evals[@]}" --out "$OUT/results-2models"
fi
