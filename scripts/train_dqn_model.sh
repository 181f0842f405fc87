#!/usr/bin/env bash
# Train the DQN (permqn/data/models/cnn-dqn.pt: the paper's method with our additions, configs/dqn.yaml) and its learning curve.
# About 4 minutes on 2 CPU cores (one torch thread; dqn.threads=1 in configs/dqn.yaml).
#   bash scripts/train_dqn_model.sh [RUN_DIR]
# The shipped weights are the run's best.pt (train.keep_best: the best periodic evaluation on
# held-out generated maps), falling back to the final checkpoint.pt.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
RUN=${1:-runs/cnn-dqn}
"$PY" train.py --config configs/dqn.yaml --run-dir "$RUN"
SRC="$RUN/best.pt"
[ -f "$SRC" ] || SRC="$RUN/checkpoint.pt"
"$PY" -c "from permqn.learners.dqn import export_checkpoint; export_checkpoint('$SRC', 'permqn/data/models/cnn-dqn.pt')"
"$PY" -c "from permqn.learners.dqn import plot_learning_curve; plot_learning_curve('$RUN', 'docs/research/dqn-learning-curve.png')"
