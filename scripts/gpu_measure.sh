#!/usr/bin/env bash
# Measure where the GPU step's time goes and the benchmark table, for the
# default engine and variants side by side. Results in $OUT.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
run() {  # name, timeout, command...
  local name=$1 limit=$2; shift 2
  mkdir -p "$OUT/$name"
  echo "== $name"
  OUT="$OUT/$name" timeout "$limit" "$@" > "$OUT/$name/log" 2>&1; echo "rc $?" >> "$OUT/$name/log"
  tail -${TAIL:-3} "$OUT/$name/log"
}
TAIL=14 run bench 200 python3 scripts/bench.py --devices cuda:0 --no-numpy --no-ensemble --json "$OUT/bench/bench_cuda.json"
TAIL=8 run bench_lanes1 120 python3 scripts/bench.py --devices cuda:0 --sizes 256 10976 702464 --batches 512 --lanes 1 \
  --no-numpy --no-ensemble --json "$OUT/bench_lanes1/bench_cuda_lanes1.json"
TAIL=60 run kernels 120 python3 scripts/kernel_times.py --device cuda:0 --sizes 256 10976 702464 --steps 40
