#!/usr/bin/env bash
# The edge preset (issue 11): the paper's 224 x 400 camera, BEV, tracks and heads on a light image
# encoder, trained on the main job's data on 2 CPU cores (target: 30 minutes), then scored on the
# test split beside constant velocity.
#
#   scripts/edge.sh [WORK_DIR]      (after `make all`, which makes WORK_DIR/data; or `make edge`)
#
# The 224 x 400 samples live in WORK_DIR/paper/data, the view of WORK_DIR/data's drive logs
# (symlinked) that benchmarks/run_paper.sh builds too: the main job's dataset folder is only read.
# EPOCHS x 232 steps (3712 training samples of the 160-scene main job, batch 16) is the schedule;
# MAX_STEPS bounds the run. PRECISION (plop-train --precision, default auto): on a CPU with AMX or
# AVX-512 BF16 the encoders train under bf16 autocast. With channels-last convolutions (plop-train's
# default) a step takes 0.9-1.0 s on 2 AMX cores in bf16 and 1.4 s in fp32. Measured there: 5 epochs
# (the default) in 20.5 minutes of training, 21.1 minutes for the whole `make edge` (a fresh rerun on
# another machine of the kind: 18.1 / 21.0, the same test metrics to the last digit); test ego
# minADE_12 0.622 m (0.33x CV). Without BF16 the default is 3 epochs in fp32 (16 minutes of steps at
# this CPU's fp32 speed; a slower CPU has the margin).
set -euo pipefail
WORK=${1:-work}
BIN=${BIN:-.venv/bin}
PDATA=$WORK/paper/data
OUT=$WORK/edge
PRECISION=${PRECISION:-auto}
RESOLVED=$("$BIN/python" -c "from plop_deploy.train import resolve_precision; print(resolve_precision('$PRECISION'))")
EPOCHS=${EPOCHS:-$([ "$RESOLVED" = bf16 ] && echo 5 || echo 3)}
LR=${LR:-2e-3}
mkdir -p "$OUT"
BIN=$BIN "$(dirname "$0")/paper_data.sh" "$WORK" edge

echo "=== train the edge preset ($EPOCHS epochs, lr $LR, $RESOLVED)"
start=$(date +%s)
"$BIN/plop-train" --data "$PDATA" --config edge --epochs "$EPOCHS" --lr "$LR" --precision "$RESOLVED" --out "$OUT/edge.pt" \
    ${MAX_STEPS:+--max-steps "$MAX_STEPS"} --no-progress
echo "trained in $(( $(date +%s) - start )) s"

echo "=== test split, beside constant velocity"
"$BIN/plop-eval" --data "$PDATA" --checkpoint "$OUT/edge.pt" --split test --json "$OUT/eval_test.json" --no-progress
