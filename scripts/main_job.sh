#!/usr/bin/env bash
# The main job, end to end, with the project's own command-line tools:
#   synthetic drive logs -> samples -> train the small preset -> evaluate (strata, ablations) -> prune + export
#   (fp32, int8) -> verify -> run the deployed bundle through the runtime and score it -> FPS table.
# Usage: scripts/main_job.sh [WORK_DIR]   (make all runs it in ./work)
# Sizes can be overridden: SCENES, FRAMES, EPOCHS, BENCH_SECONDS; the recipe: ANCHOR_WEIGHT, MODE_TEMPERATURE.
set -euo pipefail
WORK=${1:-work}
BIN=${BIN:-.venv/bin}
# 160 scenes x 3 epochs (696 steps): with 64 scenes x 7 epochs (651 steps) the small preset
# memorised the 51 training scenes (train NLL falling while validation rose after epoch 1-2);
# 2.5x the scenes for about the same number of steps generalises better (issue 10 note).
SCENES=${SCENES:-160}
FRAMES=${FRAMES:-200}
EPOCHS=${EPOCHS:-3}
ANCHOR_WEIGHT=${ANCHOR_WEIGHT:-3}
MODE_TEMPERATURE=${MODE_TEMPERATURE:-10}
BENCH_SECONDS=${BENCH_SECONDS:-8}
DATA=$WORK/data
CKPT=$WORK/small.pt
mkdir -p "$WORK"
stage() { printf '\n=== %s ===\n' "$*"; }

stage "1/8 synthetic drive logs ($SCENES scenes x $FRAMES frames)"
# The marker records what was synthesised, generator version included; a dataset of another size or from
# another generator is never reused (nor deleted).
GENERATOR=$("$BIN/python" -c 'from plop_deploy.data.synth import GENERATOR_VERSION as v; print(v)')
want="$SCENES x $FRAMES, generator $GENERATOR"
done_as=$(cat "$DATA/.synth-done" 2>/dev/null || true)
if [ "$done_as" != "$want" ]; then
    if [ -n "$done_as" ]; then
        echo "$DATA holds a synthesis of $done_as, this job needs $want:" \
             "remove $DATA (or run with another WORK directory) and start again" >&2
        exit 2
    fi
    "$BIN/plop-data" synth --out "$DATA" --scenes "$SCENES" --frames "$FRAMES" --seed 0 --workers 2
    echo "$want" > "$DATA/.synth-done"
fi

stage "2/8 samples for the small preset"
"$BIN/plop-data" build --data "$DATA" --config small

stage "3/8 train the small preset"
# The recipe that makes the network read its sensors (issue 24, README "Accuracy"): winner-takes-all means with
# the trajectory objective at 0.01 (it then trains the sigmas; at 1 its 1e3-1e5 gradients swamp the encoders),
# an anchor mode regressed onto every future, pi trained on softmax(-ADE / T), and the small preset's
# training-only situation heads (the light from the camera, the leader from the BEV) at weight 3.
"$BIN/plop-train" --data "$DATA" --config small --epochs "$EPOCHS" --out "$CKPT" \
    --means wta --nll-weight 0.01 --anchor-weight "$ANCHOR_WEIGHT" --mode-temperature "$MODE_TEMPERATURE" --aux-weight 3

stage "4/8 evaluate against the physics baselines, per situation, and without each input"
"$BIN/plop-eval" --data "$DATA" --checkpoint "$CKPT" --split test --json "$WORK/eval_torch.json" --plot "$WORK/eval.png" \
    --ablate camera,bev,neighbours

stage "5/8 prune, export and quantise"
"$BIN/plop-export" "$CKPT" --out "$WORK/bundles/small-full-fp32" --eval-data "$DATA"
"$BIN/plop-export" "$CKPT" --out "$WORK/bundles/small-noseg-int8" --no-seg --int8 --calib "$DATA" --eval-data "$DATA"
"$BIN/plop-export" "$CKPT" --out "$WORK/bundles/small-egoonly-int8" --ego-only --int8 --calib "$DATA" --eval-data "$DATA"

stage "6/8 verify the no-seg INT8 bundle again, as one that arrives from elsewhere (both engines, per layer)"
start=$(date +%s)
"$BIN/plop-verify" "$WORK/bundles/small-noseg-int8" --checkpoint "$CKPT" --data "$DATA" --engine onnxruntime,openvino \
    --layers --json "$WORK/verify_noseg_int8.json" --quiet
echo "plop-verify: $(( $(date +%s) - start )) s"

stage "7/8 the runtime on the drive logs, scored like a submission"
"$BIN/plop-predict" "$WORK/bundles/small-noseg-int8" --data "$DATA" --split test --out "$WORK/pred_noseg_int8.json"
"$BIN/plop-eval" --predictions "$WORK/pred_noseg_int8.json" --data "$DATA" --split test --json "$WORK/eval_runtime.json" \
    --plot "$WORK/eval_runtime.png"
"$BIN/python" scripts/accuracy_table.py "PLOP small, PyTorch=$WORK/eval_torch.json" \
    "INT8 no-seg bundle, runtime on raw logs=$WORK/eval_runtime.json" --out "$WORK/accuracy.md"

stage "8/8 FPS on 2 cores"
"$BIN/plop-bench" "$WORK"/bundles/* --fps --engine onnxruntime,openvino --threads 2 --cores 0,1 --data "$DATA" \
    --duration "$BENCH_SECONDS" --warmup 2 --vs-torch "$CKPT" \
    --json "$WORK/bench.json" --markdown "$WORK/bench.md" --plot "$WORK/bench.png"
printf '\nDone. Results in %s: accuracy.md, eval_torch.json, eval_runtime.json, verify_noseg_int8.json, bench.md, bench.png, eval.png, eval_reliability.png\n' "$WORK"
