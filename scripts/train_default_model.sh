#!/usr/bin/env bash
# Train the default learned explorer (issue 9) from scratch, in two stages (docs/research/neural.md, "Whole
# episodes"), about 36 minutes on an idle 2-core CPU:
#   1. permqn/data/models/window-es.pt: the window scorer fitted by evolution strategies to the length of
#      whole episodes (scripts/train_window_model.sh, ~31 min);
#   2. permqn/data/models/cnn-default.pt: the guide-restricted CNN of configs/dqn-guided.yaml taught by it
#      (DAgger, 8 x 500 steps of 64 robots on generated 16-64 maps, half floor plans, ~4 min).
# Both see generated maps only: no shipped map is used for training or selection.
#   bash scripts/train_default_model.sh [SEED]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
SEED=${1:-2}
bash scripts/train_window_model.sh permqn/data/models/window-es.pt 0
"$PY" scripts/train_imitation.py --config configs/dqn-guided.yaml --teacher window \
    --teacher-checkpoint permqn/data/models/window-es.pt --iterations 8 --steps 500 --out permqn/data/models/cnn-default.pt \
    seed="$SEED" env.map_style=mixed "env.random_height=[16,64]" "env.random_width=[16,64]"
