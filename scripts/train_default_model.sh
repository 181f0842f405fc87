#!/usr/bin/env bash
# Retrain the default learned explorer from scratch, in two stages (docs/research/neural.md, "Whole
# episodes"), about 36 minutes on an idle 2-core CPU:
#   1. OUTDIR/window-es.pt: the window scorer fitted by evolution strategies to the length of whole
#      episodes (scripts/train_window_model.sh, ~31 min);
#   2. OUTDIR/cnn-default.pt: the guide-restricted CNN of configs/dqn-guided.yaml taught by it
#      (DAgger, 8 x 500 steps of 64 robots on generated 16-64 maps, half floor plans, ~4 min).
# Both see generated maps only: no shipped map is used for training or selection.
#   bash scripts/train_default_model.sh [SEED] [OUTDIR]      (default: seed 2, OUTDIR runs/models)
# Nothing shipped is overwritten: the run ends by printing how to evaluate the models and how to
# ship them (copy them into permqn/data/models/).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
SEED=${1:-2}
OUTDIR=${2:-runs/models}
bash scripts/train_window_model.sh "$OUTDIR/window-es.pt" 0
"$PY" scripts/train_imitation.py --config dqn-guided --teacher window \
    --teacher-checkpoint "$OUTDIR/window-es.pt" --iterations 8 --steps 500 --out "$OUTDIR/cnn-default.pt" \
    seed="$SEED" env.map_style=mixed "env.random_height=[16,64]" "env.random_width=[16,64]"
