#!/usr/bin/env bash
# Measure the benchmark table for the default engine and variants side by
# side, on one machine in one call. Results in $OUT.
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
BENCH="python3 scripts/bench.py --devices cuda:0 --no-numpy --no-ensemble"
TAIL=13 run bench 200 $BENCH --json "$OUT/bench/bench_cuda.json"
TAIL=8 run bench_no_blocks 100 $BENCH --sizes 256 1372 --batches 16 128 512 --no-blocks \
  --json "$OUT/bench_no_blocks/bench_cuda_no_blocks.json"
for old in ${OLD_ENGINES:-}; do  # earlier engines, for side-by-side baselines
  ( cd tmp_old/$old && PYTHONPATH=/tmp/site:$PWD TAIL=8 run "old_$old" 120 $BENCH --sizes ${OLD_SIZES:-256 702464} \
      --batches 512 --json "$OUT/old_$old/bench.json" )
done
TAIL=40 run kernels 100 python3 scripts/kernel_times.py --device cuda:0 --sizes 256 702464 --steps 40
