#!/usr/bin/env bash
# Train the learned mission agent of issue 10 (checkpoints/cnn-mission-guided.pt): DAgger imitation of
# Warnsdorff + the safe-return shield (margin 4) by the guide-restricted mission CNN of
# configs/dqn-mission-guided.yaml (docs/missions.md, "The guided mission model"). 40 % of every
# minibatch comes from the shield's steps (the way home and the dock), and half of it has its spare
# energy redrawn (--monotone-spare). 15 minutes measured on a 2-core CPU running other work
# too (one torch thread), so less on an idle one.
#   bash scripts/train_mission_model.sh [OUT] [SEED]
# The env draws generated maps only (16-64 cells a side, density 0-0.3, budgets 0.5-2 x n_free,
# 30 % recharge episodes): no shipped map is seen; the seed was chosen on generated held-out maps.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
OUT=${1:-checkpoints/cnn-mission-guided.pt}
SEED=${2:-0}
"$PY" scripts/train_imitation.py --config configs/dqn-mission-guided.yaml --teacher warnsdorff --safe-return 4 \
    --focus 0.4 --monotone-spare --iterations 16 --steps 500 --buffer 200000 --out "$OUT" seed="$SEED"
