#!/usr/bin/env bash
# After export/demo_assets.sh: run the exported buffet on the policy-training and test
# splits (the table the RL agent and the model card use), then write MODEL_CARD.md.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
DATA=${DATA:-build/demo-data}
RUNS=${RUNS:-build/demo-runs}
ASSETS=${ASSETS:-edge_buffet/assets/demo}
TABLE=${TABLE:-build/demo-table.npz}
$PY -m edge_buffet table build --portfolio "$ASSETS/portfolio.yaml" --data "$DATA" \
    --splits policy-train,test --out "$TABLE" --quiet
$PY export/model_card.py --table "$TABLE" --runs "$RUNS" --assets "$ASSETS" --data "$DATA"
