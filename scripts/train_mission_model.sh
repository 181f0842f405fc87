#!/usr/bin/env bash
# Retrain the learned mission agent cnn-mission-guided: DAgger imitation of
# Warnsdorff + the safe-return shield (margin 4) by the guide-restricted mission CNN of
# configs/dqn-mission-guided.yaml (docs/research/missions.md, "The guided mission model"). 40 % of every
# minibatch comes from the shield's steps (the way home and the dock), and half of it has its spare
# energy redrawn (--monotone-spare). One network per seed, all seeds at once (one torch thread each);
# with two or more seeds OUT is their ensemble (scripts/ensemble_models.py: the mean of the networks'
# outputs), with one seed that network alone.
#   bash scripts/train_mission_model.sh [OUT] [SEED ...]  (default: runs/models/cnn-mission-guided.pt, seeds 0 1 2)
# The members are kept in MEMBERS (default runs/mission-members). Two seeds at once took 11 minutes
# on the 2-core CPU (one torch thread each); three at once share the two cores. The env draws generated maps only
# (16-64 cells a side, density 0-0.3, budgets 0.5-2 x n_free, 30 % recharge episodes): no shipped
# map is seen; the recipe and the seeds were chosen on generated held-out maps.
# OUT is never a shipped model: the run ends by printing how to evaluate it and how to ship it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
OUT=${1:-runs/models/cnn-mission-guided.pt}
"$PY" -c "import sys; from permqn.common.names import check_not_shipped; from permqn.common.errors import cli_errors
with cli_errors(): check_not_shipped(sys.argv[1], 'OUT')" "$OUT"
if [ $# -gt 0 ]; then shift; fi
SEEDS=("$@")
if [ ${#SEEDS[@]} -eq 0 ]; then SEEDS=(0 1 2); fi
declare -A seen=()
for s in "${SEEDS[@]}"; do
    if ! [[ "$s" =~ ^[0-9]+$ ]]; then echo "error: seed '$s': expected a non-negative integer" >&2; exit 2; fi
    if [ -n "${seen[$s]:-}" ]; then echo "error: seed $s is listed twice: the members must differ" >&2; exit 2; fi
    seen[$s]=1
done
MEMBERS=${MEMBERS:-runs/mission-members}
mkdir -p "$MEMBERS" "$(dirname "$OUT")"
pids=()
# A failed seed or an interrupt stops the other trainings too (background jobs ignore Ctrl-C).
trap 'if [ ${#pids[@]} -gt 0 ]; then kill "${pids[@]}" 2>/dev/null || true; fi' EXIT
for s in "${SEEDS[@]}"; do
    "$PY" scripts/train_imitation.py --config dqn-mission-guided --teacher warnsdorff --safe-return 4 \
        --focus 0.4 --monotone-spare --iterations 16 --steps 500 --buffer 200000 --out "$MEMBERS/seed$s.pt" \
        seed="$s" > "$MEMBERS/seed$s.log" 2>&1 &
    pids+=($!)
done
for i in "${!pids[@]}"; do
    if ! wait "${pids[$i]}"; then
        echo "error: training seed ${SEEDS[$i]} failed; see $MEMBERS/seed${SEEDS[$i]}.log" >&2
        exit 1
    fi
done
pids=()
if [ ${#SEEDS[@]} -eq 1 ]; then
    cp "$MEMBERS/seed${SEEDS[0]}.pt" "$OUT.tmp" && mv "$OUT.tmp" "$OUT"  # never a half-copied OUT
    echo "wrote $OUT (seed ${SEEDS[0]})"
else
    members=()
    for s in "${SEEDS[@]}"; do members+=("$MEMBERS/seed$s.pt"); done
    "$PY" scripts/ensemble_models.py "${members[@]}" --out "$OUT"
fi
"$PY" -c "import sys; from permqn.common.names import trained_model_note; print(trained_model_note(sys.argv[1]))" "$OUT"
