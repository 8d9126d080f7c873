#!/usr/bin/env bash
# The 224 x 400 view of the main job's data that the paper-resolution jobs share (benchmarks/run_paper.sh,
# scripts/edge.sh): WORK_DIR/paper/data symlinks WORK_DIR/data's drive logs and copies its
# dataset.json, so the main job's dataset folder is only read; samples are built once for PRESET.
#
#   scripts/paper_data.sh WORK_DIR PRESET      (BIN: the venv's bin folder, default .venv/bin)
set -euo pipefail
WORK=$1
PRESET=$2
BIN=${BIN:-.venv/bin}
DATA=$WORK/data
PDATA=$WORK/paper/data
mkdir -p "$PDATA"
[ -d "$DATA/logs" ] || { echo "no drive logs in $DATA: run make all first (or plop-data synth --out $DATA ...)" >&2; exit 2; }
[ -e "$PDATA/logs" ] || ln -s "$(cd "$DATA" && pwd)/logs" "$PDATA/logs"
[ -f "$PDATA/dataset.json" ] || cp "$DATA/dataset.json" "$PDATA/dataset.json"
# The preset's sample folder: "224x400", or "224x400-linear" for a preset that resizes bilinearly.
KEY=$("$BIN/python" -c "import sys; from plop_runtime.config import PLOPConfig; from plop_runtime.samples import config_sample_key; print(config_sample_key(PLOPConfig.preset(sys.argv[1])))" "$PRESET")
echo "=== samples $KEY for the $PRESET preset (into $PDATA)"
[ -f "$PDATA/samples/$KEY/config.json" ] || "$BIN/plop-data" build --data "$PDATA" --config "$PRESET"
