#!/usr/bin/env bash
# The benchmark matrix of issue 6: paper-preset bundles (full, no-seg, ego-only; FP32 and INT8) on
# 2 pinned cores, ONNX Runtime and OpenVINO, against PyTorch eager FP32 and torch.compile BF16 of the
# same checkpoint in the same run. Writes benchmarks/RESULTS.md, benchmarks/results.json and
# benchmarks/fps.png.
#
#   benchmarks/run_paper.sh [WORK_DIR]      (after `make all`, which makes WORK_DIR/data)
#
# The paper preset cannot be trained to convergence on 2 CPU cores; its checkpoint here is a few
# RAdam steps from a seeded initialisation. Speed does not depend on the weights, so the FPS figures
# hold for a trained checkpoint; accuracy figures belong to the small preset (README, main job).
# Its export therefore runs with the accuracy gate relaxed (--max-accuracy-loss 1000): the gate is
# exercised on the trained small checkpoint by the main job.
set -euo pipefail
WORK=${1:-work}
BIN=${BIN:-.venv/bin}
DATA=$WORK/data
PAPER=$WORK/paper
DURATION=${DURATION:-10}
WARMUP=${WARMUP:-3}
mkdir -p "$PAPER/bundles"
[ -d "$DATA/logs" ] || { echo "no drive logs in $DATA: run make all first (or plop-data synth --out $DATA ...)" >&2; exit 2; }

echo "=== samples at 224x400 for the paper preset"
"$BIN/plop-data" build --data "$DATA" --config paper

echo "=== paper-preset checkpoint (a few steps; timing only)"
[ -f "$PAPER/paper.pt" ] || "$BIN/plop-train" --data "$DATA" --config paper --epochs 1 --max-steps 4 --batch-size 4 \
    --out "$PAPER/paper.pt"

for variant in full no-seg ego-only; do
    flag=""; [ "$variant" = "no-seg" ] && flag="--no-seg"; [ "$variant" = "ego-only" ] && flag="--ego-only"
    [ -f "$PAPER/bundles/$variant-fp32/plop.json" ] || "$BIN/plop-export" "$PAPER/paper.pt" --out "$PAPER/bundles/$variant-fp32" \
        $flag --eval-data "$DATA" --eval-samples 32 --max-accuracy-loss 1000
    [ -f "$PAPER/bundles/$variant-int8/plop.json" ] || "$BIN/plop-export" "$PAPER/paper.pt" --out "$PAPER/bundles/$variant-int8" \
        $flag --int8 --calib "$DATA" --calib-samples 32 --eval-data "$DATA" --eval-samples 32 --max-accuracy-loss 1000
done

[ "${SKIP_BENCH:-0}" = "1" ] && { echo "bundles ready in $PAPER/bundles (SKIP_BENCH=1)"; exit 0; }
echo "=== plop-bench"
"$BIN/plop-bench" "$PAPER"/bundles/full-fp32 "$PAPER"/bundles/full-int8 "$PAPER"/bundles/no-seg-fp32 \
    "$PAPER"/bundles/no-seg-int8 "$PAPER"/bundles/ego-only-fp32 "$PAPER"/bundles/ego-only-int8 \
    --fps --engine onnxruntime,openvino --threads 2 --cores 0,1 --data "$DATA" \
    --duration "$DURATION" --warmup "$WARMUP" --vs-torch "$PAPER/paper.pt" \
    --json benchmarks/results.json --markdown "$PAPER/bench.md" --plot benchmarks/fps.png
"$BIN/python" benchmarks/write_results.py benchmarks/results.json --out benchmarks/RESULTS.md \
    --command "benchmarks/run_paper.sh $WORK"
