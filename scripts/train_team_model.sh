#!/usr/bin/env bash
# Retrain the learned team explorer team-es (permqn.learners.team_window, docs/teams.md "The learned
# team"): first its weights for teams of 2-11 robots (configs/team-es.yaml: a random search, then ES
# over the 8 team weights at K = 2, 4, 8; about 25 minutes on a 2-core CPU), then its weights for
# teams of 12 or more (configs/team-es-large.yaml: K = 16, lengths in units of one robot's share,
# maps growing with the team; about 100 minutes), which extend the first run's checkpoint.
# The maps are generated: no shipped map is seen.
#   bash scripts/train_team_model.sh [OUT] [SEED]      (default OUT: runs/models/team-es.pt)
# OUT is never a shipped model: the run ends by printing how to evaluate it and how to ship it
# (copy it into permqn/data/models/).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
OUT=${1:-runs/models/team-es.pt}
SEED=${2:-0}
"$PY" train.py --config team-es --run-dir "runs/team-es-s$SEED" seed="$SEED"
"$PY" train.py --config team-es-large --run-dir "runs/team-es-large-s$SEED" seed="$SEED" \
    team.extend="runs/team-es-s$SEED/checkpoint.pt"
mkdir -p "$(dirname "$OUT")"
cp "runs/team-es-large-s$SEED/checkpoint.pt" "$OUT"
echo "wrote $OUT; compare it: python scripts/team_validate.py --model team-es $OUT; ship it: cp $OUT permqn/data/models/team-es.pt"
