#!/usr/bin/env bash
# The edge preset (issue 11): the paper's 224 x 400 camera, BEV, tracks and heads on a light image
# encoder, trained on the main job's data on 2 CPU cores in at most 30 minutes, then scored on the
# test split beside constant velocity.
#
#   scripts/edge.sh [WORK_DIR]      (after `make all`, which makes WORK_DIR/data; or `make edge`)
#
# The 224 x 400 samples live in WORK_DIR/paper/data, the view of WORK_DIR/data's drive logs
# (symlinked) that benchmarks/run_paper.sh builds too: the main job's dataset folder is only read.
# EPOCHS x 93 steps (1479 training samples, batch 16) is the schedule; MAX_STEPS bounds the run.
set -euo pipefail
WORK=${1:-work}
BIN=${BIN:-.venv/bin}
PDATA=$WORK/paper/data
OUT=$WORK/edge
EPOCHS=${EPOCHS:-6}
LR=${LR:-2e-3}
mkdir -p "$OUT"
BIN=$BIN "$(dirname "$0")/paper_data.sh" "$WORK" edge

echo "=== train the edge preset ($EPOCHS epochs, lr $LR)"
start=$(date +%s)
"$BIN/plop-train" --data "$PDATA" --config edge --epochs "$EPOCHS" --lr "$LR" --out "$OUT/edge.pt" \
    ${MAX_STEPS:+--max-steps "$MAX_STEPS"} --no-progress
echo "trained in $(( $(date +%s) - start )) s"

echo "=== test split, beside constant velocity"
"$BIN/plop-eval" --data "$PDATA" --checkpoint "$OUT/edge.pt" --split test --json "$OUT/eval_test.json" --no-progress
