#!/usr/bin/env bash
# The main job, end to end, with the project's own command-line tools:
#   synthetic drive logs -> samples -> train the small preset -> evaluate -> prune + export
#   (fp32, int8) -> run the deployed bundle through the runtime and score it -> FPS table.
# Usage: scripts/main_job.sh [WORK_DIR]   (make all runs it in ./work)
# Sizes can be overridden: SCENES, FRAMES, EPOCHS, BENCH_SECONDS.
set -euo pipefail
WORK=${1:-work}
BIN=${BIN:-.venv/bin}
SCENES=${SCENES:-64}
FRAMES=${FRAMES:-200}
EPOCHS=${EPOCHS:-7}
BENCH_SECONDS=${BENCH_SECONDS:-8}
DATA=$WORK/data
CKPT=$WORK/small.pt
mkdir -p "$WORK"
stage() { printf '\n=== %s ===\n' "$*"; }

stage "1/7 synthetic drive logs ($SCENES scenes x $FRAMES frames)"
[ -f "$DATA/.synth-done" ] || { "$BIN/plop-data" synth --out "$DATA" --scenes "$SCENES" --frames "$FRAMES" --seed 0 --workers 2 && touch "$DATA/.synth-done"; }

stage "2/7 samples for the small preset"
"$BIN/plop-data" build --data "$DATA" --config small

stage "3/7 train the small preset"
"$BIN/plop-train" --data "$DATA" --config small --epochs "$EPOCHS" --out "$CKPT"

stage "4/7 evaluate against the constant-velocity baseline"
"$BIN/plop-eval" --data "$DATA" --checkpoint "$CKPT" --split test --json "$WORK/eval_torch.json" --plot "$WORK/eval.png"

stage "5/7 prune, export and quantise"
"$BIN/plop-export" "$CKPT" --out "$WORK/bundles/small-full-fp32" --eval-data "$DATA"
"$BIN/plop-export" "$CKPT" --out "$WORK/bundles/small-noseg-int8" --no-seg --int8 --calib "$DATA" --eval-data "$DATA"
"$BIN/plop-export" "$CKPT" --out "$WORK/bundles/small-egoonly-int8" --ego-only --int8 --calib "$DATA" --eval-data "$DATA"

stage "6/7 the runtime on the drive logs, scored like a submission"
"$BIN/plop-predict" "$WORK/bundles/small-noseg-int8" --data "$DATA" --split test --out "$WORK/pred_noseg_int8.json"
"$BIN/plop-eval" --predictions "$WORK/pred_noseg_int8.json" --data "$DATA" --split test --json "$WORK/eval_runtime.json"

stage "7/7 FPS on 2 cores"
"$BIN/plop-bench" "$WORK"/bundles/* --fps --engine onnxruntime,openvino --threads 2 --cores 0,1 --data "$DATA" \
    --duration "$BENCH_SECONDS" --warmup 2 --vs-torch "$CKPT" \
    --json "$WORK/bench.json" --markdown "$WORK/bench.md" --plot "$WORK/bench.png"
printf '\nDone. Results in %s: eval_torch.json, eval_runtime.json, bench.md, bench.png, eval.png\n' "$WORK"
