#!/usr/bin/env bash
# Retrain the DQN cnn-dqn (the paper's method with our additions, configs/dqn.yaml) and plot its
# learning curve. About 4 minutes on 2 CPU cores (one torch thread; dqn.threads=1 in configs/dqn.yaml).
#   bash scripts/train_dqn_model.sh [RUN_DIR] [OUT]   (default: runs/cnn-dqn, runs/models/cnn-dqn.pt)
# The model is the run's best.pt (train.keep_best: the best periodic evaluation on held-out
# generated maps), falling back to the final checkpoint.pt; its curve is OUT with .png for .pt.
# OUT is never a shipped model: the run ends by printing how to evaluate it and how to ship it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
RUN=${1:-runs/cnn-dqn}
OUT=${2:-runs/models/cnn-dqn.pt}
"$PY" -c "import sys; from permqn.common.names import check_not_shipped; from permqn.common.errors import cli_errors
with cli_errors(): check_not_shipped(sys.argv[1], 'OUT')" "$OUT"
"$PY" train.py --config dqn --run-dir "$RUN"
SRC="$RUN/best.pt"
[ -f "$SRC" ] || SRC="$RUN/checkpoint.pt"
mkdir -p "$(dirname "$OUT")"
"$PY" -c "from permqn.learners.dqn import export_checkpoint; export_checkpoint('$SRC', '$OUT')"
"$PY" -c "from permqn.learners.dqn import plot_learning_curve; plot_learning_curve('$RUN', '${OUT%.pt}.png')"
echo "wrote $OUT (learning curve ${OUT%.pt}.png; the docs' figure is docs/research/dqn-learning-curve.png)"
"$PY" -c "import sys; from permqn.common.names import trained_model_note; print(trained_model_note(sys.argv[1]))" "$OUT"
