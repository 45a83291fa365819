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
[ -f "$TABLE" ] || { echo "no $TABLE: run 'make demo-assets' (or export/demo_card.sh) first" >&2; exit 2; }
[ -f "$DATA1/annotations.json" ] ||
  $PY -m edge_buffet dataset synth --preset demo --seed 1 --out "$DATA1" --quiet
[ -f "$TABLE1" ] ||
  $PY -m edge_buffet table build --portfolio edge_buffet/assets/demo/portfolio.yaml \
      --data "$DATA1" --out "$TABLE1" --quiet
[ -f "$MERGED" ] ||
  $PY -m edge_buffet table merge "$TABLE" "$TABLE1" --prefix '' --prefix s1- --out "$MERGED"
# train, export and evaluate as run.sh does, on the merged table's sequences
EVAL_TABLE="$TABLE" TABLE="$MERGED" TAG="$TAG" SETTINGS="$SETTINGS" STEPS="$STEPS" \
  THREADS="$THREADS" SUPPORT="$SUPPORT" DISCOUNT="$DISCOUNT" RUNS="$RUNS" POLICIES="$POLICIES" \
  TRAIN_SEQUENCES='policy-train-*,s1-detector-train-*,s1-policy-train-*' \
  VAL_SEQUENCES='s1-test-*' PY="$PY" bash examples/synthetic/run.sh
