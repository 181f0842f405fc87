#!/usr/bin/env bash
# Retrain the learned explorer cnn-guided: DAgger imitation of the Warnsdorff planner by the
# guide-restricted CNN of configs/dqn-guided.yaml (docs/research/neural.md, "Guide actions"). About 5
# minutes on an idle 2-core CPU (one torch thread).
#   bash scripts/train_guided_model.sh [OUT]      (default OUT: runs/models/cnn-guided.pt)
# Seed 2 of seeds 0-2, chosen on generated held-out maps (docs/research/neural.md, "Guide actions").
# The env draws generated maps only (16-48 cells a side, density 0-0.3): no shipped map is seen.
# OUT is never a shipped model: the run ends by printing how to evaluate it and how to ship it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
OUT=${1:-runs/models/cnn-guided.pt}
"$PY" scripts/train_imitation.py --config dqn-guided --teacher warnsdorff --iterations 8 --steps 500 \
    --out "$OUT" seed=2
