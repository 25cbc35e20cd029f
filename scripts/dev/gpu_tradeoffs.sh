#!/usr/bin/env bash
# scripts/tradeoffs.py on the GPU (warp-lang staged in /tmp/site first): the fixed cases
# (N = 256, phi = 0.8 and 0.95, gdot tau_d = 1e-3, 0.1 and 3, 4 seeds in one engine), every choice;
# $OUT/tradeoffs_gpu.json, $OUT/tradeoffs_gpu.png and the printed table in $OUT/tradeoffs_gpu.txt.
set -uo pipefail
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/tradeoffs_gpu.txt"
timeout ${TRADEOFFS_LIMIT:-540} python3 -u scripts/tradeoffs.py --device cuda:0 --seeds 4 \
  --fractions 0.8 0.95 --rates 1e-3 0.1 3 --warmup 0.5 --strain 1.5 \
  --json "$OUT/tradeoffs_gpu.json" --plot "$OUT/tradeoffs_gpu.png" 2>&1 | grep -v "^Warp\|^   " | tee -a "$OUT/tradeoffs_gpu.txt"
