#!/usr/bin/env bash
# Retrain the learned team explorer team-es (permqn.learners.team_window, docs/teams.md "The learned
# team"): a random search, then ES over the 10 team weights at K = 2, 4, 8 (configs/team-es.yaml;
# about 25 minutes on a 2-core CPU), fitted in cells; teams of 12 or more robots read the same
# weights in units of one robot's share (a by_robots row: on the training maps one robot's share is
# about 22 cells a side, where the two readings agree; on larger shares the radii grow with it),
# which scored better on the generated validation sets at K = 16 (python scripts/team_validate.py).
# No shipped map is seen.
#   bash scripts/train_team_model.sh [OUT] [SEED]      (default OUT: runs/models/team-es.pt)
# OUT is never a shipped model: the run ends by printing how to evaluate it and how to ship it
# (copy it into permqn/data/models/).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
OUT=${1:-runs/models/team-es.pt}
SEED=${2:-0}
"$PY" train.py --config team-es --run-dir "runs/team-es-s$SEED" seed="$SEED"
mkdir -p "$(dirname "$OUT")"
"$PY" -c "import sys
from permqn.common import checkpoint
from permqn.learners import team_window
ck = checkpoint.read_checkpoint(sys.argv[1])
checkpoint.save(team_window.with_rows(ck, ck['params'], 'share', 12), sys.argv[2])" \
    "runs/team-es-s$SEED/checkpoint.pt" "$OUT"
echo "wrote $OUT; compare it: python scripts/team_validate.py --model team-es $OUT; ship it: cp $OUT permqn/data/models/team-es.pt"
