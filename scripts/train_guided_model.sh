#!/usr/bin/env bash
# Train the learned explorer of issue 9 (permqn/data/models/cnn-guided.pt): DAgger imitation of the
# Warnsdorff planner by the guide-restricted CNN of configs/dqn-guided.yaml (docs/research/neural.md,
# "Guide actions"). About 5 minutes on an idle 2-core CPU (one torch thread).
#   bash scripts/train_guided_model.sh [OUT]
# Seed 2 of seeds 0-2, chosen on generated held-out maps (docs/research/neural.md, "Guide actions").
# The env draws generated maps only (16-48 cells a side, density 0-0.3): no shipped map is seen.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
OUT=${1:-permqn/data/models/cnn-guided.pt}
"$PY" scripts/train_imitation.py --config configs/dqn-guided.yaml --teacher warnsdorff --iterations 8 --steps 500 \
    --out "$OUT" seed=2
