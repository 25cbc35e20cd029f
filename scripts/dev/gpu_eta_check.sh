#!/usr/bin/env bash
# The study ETA on a GPU: the seed-0 quarter of the paper's grid (48 runs, N = 256, batched), its progress line
# read every second (under a pseudo-terminal) and stamped with the time and the seconds since the start;
# $OUT/eta.log, the batches' chunks and cost fits in $OUT/eta.log.trace* (scripts/dev/eta_trace).
# Read it with: python3 scripts/dev/eta_log.py $OUT/eta.log. ETA_LIMIT (s) bounds the study.
set -uo pipefail
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT" tmp_gpu
sed 's/system.seed = "0..3"/system.seed = "0..0"/; s/name = "paper_grid"/name = "paper_grid_seed0"/' \
  scenes/studies/paper_grid.toml > tmp_gpu/paper_grid_seed0.toml
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/eta.name"
export PYTHONPATH="$PWD/scripts/dev/eta_trace:${PYTHONPATH:-$PWD}" WF_TRACE="$OUT/eta.log.trace"
script -qfec "timeout ${ETA_LIMIT:-170} python3 -m warpfoam study tmp_gpu/paper_grid_seed0.toml --out tmp_gpu/eta \
  --device cuda:0" /dev/null | python3 -u scripts/dev/stamp_lines.py > "$OUT/eta.log"
python3 scripts/dev/eta_log.py "$OUT/eta.log"
