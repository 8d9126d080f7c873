#!/usr/bin/env bash
# The paper-preset benchmark matrix (issues 6 and 12): paper-preset bundles (full, no-seg, ego-only;
# FP32 and INT8 with the default recipe) plus the former signed-activation INT8 recipe (no-seg) for
# a same-run recipe comparison, on 2 pinned cores, ONNX Runtime, OpenVINO and engine=auto, against
# PyTorch eager FP32, torch.compile BF16 (dynamic neighbour axis, warmed until it stops
# recompiling) and PT2E INT8 + torch.compile of the same checkpoint in the same run. Every case is
# measured in 3 alternating windows (median and spread), with the kernels that ran, the roofline
# fraction and the load average; then each default INT8 bundle's convolutions timed alone against the
# same ones in the graph (benchmarks/conv_ceiling.py: is the engine the limit?). The reports go to this
# machine's folder, benchmarks/machines/<ISA class>-<CPU model>/ (benchmarks/cpu_kind.py): results.json,
# results_auto.json, results_capped.json (AMX machines only: a kernel-level estimate of a CPU without AMX),
# ceiling.json and fps.png; then benchmarks/RESULTS.md is rewritten, one section per machine folder, so a
# run adds or replaces this machine's section and keeps the others. Everything it builds goes under
# WORK_DIR/paper.
#
#   benchmarks/run_paper.sh [WORK_DIR]      (after `make all`, which makes WORK_DIR/data)
#
# The paper preset cannot be trained to convergence on 2 CPU cores; its checkpoint here is a few
# RAdam steps from a seeded initialisation. Speed does not depend on the weights, so the FPS figures
# hold for a trained checkpoint; accuracy figures belong to the small preset (README, main job).
# Its export therefore runs with the accuracy gate relaxed (--max-accuracy-loss 1000): the gate is
# exercised on the trained small checkpoint by the main job.
#
# The 224 x 400 samples are built into WORK_DIR/paper/data, a view of WORK_DIR/data's drive logs
# (symlinked), so the main job's dataset folder is only read.
set -euo pipefail
WORK=${1:-work}
BIN=${BIN:-.venv/bin}
PAPER=$WORK/paper
PDATA=$PAPER/data
DURATION=${DURATION:-6}
WARMUP=${WARMUP:-3}
REPEATS=${REPEATS:-3}
EVAL_SAMPLES=${EVAL_SAMPLES:-32}   # the accuracy figures of a 4-step checkpoint mean nothing; fewer is faster
CALIB_SAMPLES=${CALIB_SAMPLES:-32}
# BUNDLES: which bundles to build and measure (default: the whole matrix), e.g. on a loaded machine
#   BUNDLES="no-seg-int8 no-seg-int8-s8asym ego-only-int8 full-int8 no-seg-fp32" benchmarks/run_paper.sh
BUNDLES=${BUNDLES:-"full-fp32 full-int8 no-seg-fp32 no-seg-int8 no-seg-int8-s8asym ego-only-fp32 ego-only-int8"}
mkdir -p "$PAPER/bundles"
DEST=$("$BIN/python" -m benchmarks.cpu_kind folder)   # this machine's reports (made if missing)
ISA=$("$BIN/python" -m benchmarks.cpu_kind isa)
NOAMX=${NOAMX:-$([ "$ISA" = amx ] && echo 1 || echo 0)}   # the capped estimate below: on AMX machines by default
echo "=== reports of this machine ($ISA) go to $DEST"
BIN=$BIN "$(dirname "$0")/../scripts/paper_data.sh" "$WORK" paper

echo "=== paper-preset checkpoint (a few steps; timing only)"
[ -f "$PAPER/paper.pt" ] || "$BIN/plop-train" --data "$PDATA" --config paper --epochs 1 --max-steps 4 --batch-size 4 --no-refit \
    --out "$PAPER/paper.pt"

export_one() {  # name: variant-precision[-s8asym]
    local name=$1 flags=()
    case $name in full-*) ;; no-seg-*) flags+=(--no-seg) ;; ego-only-*) flags+=(--ego-only) ;; esac
    case $name in *-int8*) flags+=(--int8 --calib "$PDATA" --calib-samples "$CALIB_SAMPLES") ;; esac
    # The former default (signed activations with a zero point): the recipe comparison, same run.
    case $name in *-s8asym) flags+=(--activation-type qint8) ;; esac
    [ -f "$PAPER/bundles/$name/plop.json" ] || "$BIN/plop-export" "$PAPER/paper.pt" --out "$PAPER/bundles/$name" \
        --eval-data "$PDATA" --eval-samples "$EVAL_SAMPLES" --max-accuracy-loss 1000 --min-top-mode-agreement 0 \
        --quiet "${flags[@]}"
}
paths=()
for name in $BUNDLES; do
    echo "=== export $name"
    export_one "$name"
    paths+=("$PAPER/bundles/$name")
done
int8_default=()
for name in $BUNDLES; do case $name in *-int8) int8_default+=("$PAPER/bundles/$name") ;; esac; done

[ "${SKIP_BENCH:-0}" = "1" ] && { echo "bundles ready in $PAPER/bundles (SKIP_BENCH=1)"; exit 0; }
echo "=== plop-bench (load before: $(cut -d' ' -f1-3 /proc/loadavg))"
"$BIN/plop-bench" "${paths[@]}" \
    --fps --engine onnxruntime,openvino --threads 2 --cores 0,1 --data "$PDATA" \
    --duration "$DURATION" --warmup "$WARMUP" --repeats "$REPEATS" --vs-torch "$PAPER/paper.pt" \
    --torch-peers torch-eager,torch-compile-bf16,torch-pt2e-int8 \
    --json "$DEST/results.json" --markdown "$PAPER/bench.md" --plot "$DEST/fps.png"
echo "=== engine=auto on the default INT8 bundles: what it picks, and what that costs end to end"
"$BIN/plop-bench" "${int8_default[@]}" \
    --fps --engine auto --threads 2 --cores 0,1 --data "$PDATA" --duration "$DURATION" --warmup "$WARMUP" \
    --repeats "$REPEATS" --json "$DEST/results_auto.json"
# The kernels of a CPU without AMX (AVX-512 VNNI + BF16, as an AMD EPYC Zen 4 has), on an AMX machine: oneDNN
# (OpenVINO, torch) capped to AVX512_CORE_BF16 in a run of its own. A kernel-level estimate, labelled so and
# read against no target (a real CPU of that kind is measured by this script on it). NOAMX=0 skips it;
# it runs by default on AMX machines only (elsewhere the cap is the CPU itself, or above it).
rm -f "$DEST/results_capped.json"
if [ -f "$PAPER/bundles/no-seg-int8/plop.json" ] && [ "$NOAMX" = "1" ]; then
    echo "=== a kernel-level estimate without AMX (oneDNN capped to AVX512_CORE_BF16): no-seg INT8 against the torch peers"
    "$BIN/plop-bench" "$PAPER/bundles/no-seg-int8" --fps --engine onnxruntime,openvino --threads 2 --cores 0,1 \
        --data "$PDATA" --duration "$DURATION" --warmup "$WARMUP" --repeats "$REPEATS" --vs-torch "$PAPER/paper.pt" \
        --torch-peers torch-compile-bf16,torch-pt2e-int8 --max-isa AVX512_CORE_BF16 --json "$DEST/results_capped.json"
fi
rm -f "$DEST/ceiling.json"
if [ ${#int8_default[@]} -gt 0 ] && [ "${CEILING:-1}" = "1" ]; then
    # Is the engine the limit? Each INT8 convolution cut out and timed alone against the same one in the graph
    # (about 10 s a bundle; CEILING=0 skips it).
    echo "=== the default INT8 bundles' convolutions, in the graph and alone (benchmarks/conv_ceiling.py)"
    "$BIN/python" -m benchmarks.conv_ceiling "${int8_default[@]}" --data "$PDATA" --json "$DEST/ceiling.json" > /dev/null
fi
echo "=== load after: $(cut -d' ' -f1-3 /proc/loadavg)"
"$BIN/python" -m benchmarks.write_results --machine "$DEST" --command "benchmarks/run_paper.sh $WORK"
