#!/usr/bin/env bash
# The issue-11 speed/accuracy table: the trained edge model (`make edge`), channel-pruned at 25 / 50 /
# 75 % with distilled and plain fine-tuning, each scored on the test split, exported as INT8 bundles
# and measured end to end on 2 pinned cores with ONNX Runtime and OpenVINO: natively, and with
# oneDNN capped to each ISA of CAPS (`plop-bench --max-isa`; default: AVX512_CORE_VNNI and AVX2 on an
# AMX machine, AVX2 on an AVX-512 VNNI one, none below), kernel-level estimates of CPUs with fewer
# instructions, read against no target. The reports are copied into this machine's folder,
# benchmarks/machines/<ISA class>-<CPU model>/edge/ (benchmarks/cpu_kind.py, with edge.png), then
# benchmarks/EDGE.md is rewritten, one section per machine folder: a run adds or replaces this machine's
# section and keeps the others. Everything it builds goes under WORK/edge.
#
#   benchmarks/run_edge.sh [WORK_DIR]      (after `make edge`; `make edge-table`)
#
# STEPS fine-tuning steps of batch 16 per pruned model (default 200), PRECISION as plop-train's; SEEDS the
# extra fine-tuning seeds of the 50 % distilled / plain pair (default "1 2");
# SKIP_BENCH=1 stops before the timed runs (build on any cores, time later on 2 quiet ones). The VGG16
# paper no-seg INT8 bundle of `make bench` (WORK/paper/bundles/no-seg-int8) and the random-weight
# backbone bundles of `benchmarks/backbones.py --phase export --out WORK/backbones` join the speed
# runs when they exist (speed does not depend on the weights).
set -euo pipefail
WORK=${1:-work}
BIN=${BIN:-.venv/bin}
PDATA=$WORK/paper/data
EDGE=$WORK/edge
STEPS=${STEPS:-200}
PRECISION=${PRECISION:-auto}
DURATION=${DURATION:-4}
WARMUP=${WARMUP:-2}
REPEATS=${REPEATS:-3}
CALIB_SAMPLES=${CALIB_SAMPLES:-32}
[ -f "$EDGE/edge.pt" ] || { echo "no $EDGE/edge.pt: run make edge first" >&2; exit 2; }
mkdir -p "$EDGE/bundles"
DEST=$("$BIN/python" -m benchmarks.cpu_kind folder)   # this machine's reports (made if missing)
ISA=$("$BIN/python" -m benchmarks.cpu_kind isa)
case $ISA in amx) DEFAULT_CAPS="AVX512_CORE_VNNI AVX2" ;; avx512*) DEFAULT_CAPS="AVX2" ;; *) DEFAULT_CAPS="" ;; esac
CAPS=${CAPS-$DEFAULT_CAPS}
echo "=== reports of this machine ($ISA) go to $DEST/edge; capped estimates: ${CAPS:-none}"

evaluate() {  # name checkpoint
    [ -f "$EDGE/eval-$1.json" ] || "$BIN/plop-eval" --data "$PDATA" --checkpoint "$2" --split test \
        --json "$EDGE/eval-$1.json" --no-progress > /dev/null
}
evaluate edge "$EDGE/edge.pt"
echo "=== does the edge model use the camera? (test split, images zeroed)"
[ -f "$EDGE/no_image.json" ] || "$BIN/python" -m benchmarks.image_ablation "$EDGE/edge.pt" --data "$PDATA" \
    --json "$EDGE/no_image.json"

compress_one() {  # ratio-percent mode(none|distill|plain) [seed]: prune, fine-tune, score on the test split
    local ratio=$1 mode=$2 seed=${3-} name=edge-p$1-$2${3:+-s$3}
    local flags=(--steps "$STEPS" --batch-size 16 --precision "$PRECISION" ${seed:+--seed "$seed"})
    case $mode in none) flags=(--steps 0) ;; plain) flags+=(--no-distill) ;; esac
    echo "=== plop-compress $name"
    [ -f "$EDGE/$name.pt" ] || "$BIN/plop-compress" "$EDGE/edge.pt" --data "$PDATA" --ratio "0.$ratio" \
        --out "$EDGE/$name.pt" --json "$EDGE/compress-$name.json" --eval-samples 128 --no-progress "${flags[@]}" > /dev/null
    evaluate "$name" "$EDGE/$name.pt"
}
for spec in 50:none 25:distill 50:distill 50:plain 75:distill 75:plain; do compress_one "${spec%%:*}" "${spec##*:}"; done

# The distilled-against-plain comparison at 50 % repeated with other seeds (SEEDS, default "1 2"; SEEDS= skips):
# single fine-tuning runs differ by more than the two methods do.
for seed in ${SEEDS-1 2}; do
    for mode in distill plain; do compress_one 50 "$mode" "$seed"; done
done

export_one() {  # bundle-name checkpoint variant-flag [extra flags]
    local name=$1 ckpt=$2
    shift 2
    echo "=== export $name"
    [ -f "$EDGE/bundles/$name/plop.json" ] || "$BIN/plop-export" "$ckpt" --out "$EDGE/bundles/$name" --int8 \
        --calib "$PDATA" --calib-samples "$CALIB_SAMPLES" --quiet "$@"
}
export_one edge-noseg-int8 "$EDGE/edge.pt" --no-seg --eval-data "$PDATA"
export_one edge-egoonly-int8 "$EDGE/edge.pt" --ego-only
export_one edge-full-int8 "$EDGE/edge.pt"
for ratio in 25 50 75; do export_one "edge-p$ratio-noseg-int8" "$EDGE/edge-p$ratio-distill.pt" --no-seg; done

[ "${SKIP_BENCH:-0}" = "1" ] && { echo "checkpoints, reports and bundles ready in $EDGE (SKIP_BENCH=1)"; exit 0; }
bundles=("$EDGE"/bundles/edge-{noseg,egoonly,full,p25-noseg,p50-noseg,p75-noseg}-int8)
for name in vgg16 resnet18 resnet18-w0.5 mobilenetv2 mobilenetv2-lite; do  # random weights, speed only
    [ -f "$WORK/backbones/$name/plop.json" ] && bundles+=("$WORK/backbones/$name")
done
[ -f "$WORK/paper/bundles/no-seg-int8/plop.json" ] && bundles+=("$WORK/paper/bundles/no-seg-int8")
bench() {  # json-name engines [plop-bench flags]
    local out=$1 engines=$2
    shift 2
    echo "=== plop-bench $out (load before: $(cut -d' ' -f1-3 /proc/loadavg))"
    "$BIN/plop-bench" "${bundles[@]}" --fps --engine "$engines" --threads 2 --cores 0,1 --data "$PDATA" \
        --duration "$DURATION" --warmup "$WARMUP" --repeats "$REPEATS" --json "$EDGE/$out.json" --no-progress "$@"
}
rm -f "$EDGE"/bench-*.json   # an earlier run's (other caps) must not join this one's reports
bench bench-native onnxruntime,openvino
for cap in $CAPS; do bench "bench-$(echo "$cap" | tr 'A-Z' 'a-z')" openvino --max-isa "$cap"; done
echo "=== load after: $(cut -d' ' -f1-3 /proc/loadavg)"
"$BIN/python" -m benchmarks.edge_table --collect "$WORK" --machine "$DEST" \
    --command "benchmarks/run_edge.sh $WORK (STEPS=$STEPS)"
