#!/usr/bin/env bash
# Retrain the learned explorer window-es: a linear scorer over an egocentric 5 x 5 window of each
# candidate move, fitted by evolution strategies to the length of whole episodes
# (permqn.learners.window, docs/research/neural.md "Whole episodes: the window scorer"). About 31 minutes on
# an idle 2-core CPU. The maps are generated (24-96 cells a side, half independent obstacle cells,
# half floor plans, density 0-0.3): no shipped map is seen.
#   bash scripts/train_window_model.sh [OUT] [SEED]      (default OUT: runs/models/window-es.pt)
# OUT is never a shipped model: the run ends by printing how to evaluate it and how to ship it
# (copy it into permqn/data/models/).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
OUT=${1:-runs/models/window-es.pt}
SEED=${2:-0}
# OUT is written when the run ends; runs/window-es-sSEED/window.pt holds the latest weights meanwhile
"$PY" scripts/train_window.py --radius 2 --far --generations 250 --robots 64 --population 12 --holdout 128 \
    --size 24 96 --style mixed --seed "$SEED" --out "$OUT" --run-dir "runs/window-es-s$SEED"
