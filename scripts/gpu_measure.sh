#!/usr/bin/env bash
# Measure where the GPU step's time goes and the benchmark table. Results in $OUT.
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
if [ -d tmp_old ]; then  # the engine before the Lees–Edwards wrap fix, in lock step with the CPU
  ( cd tmp_old && PYTHONPATH=/tmp/site:$PWD run old_wrap 80 python3 ../scripts/check_lockstep.py --device cuda:0 --skin 0 --steps 6000 )
fi
run builds 45 python3 scripts/check_list_builds.py --device cuda:0 --steps 3000
TAIL=60 run kernels 150 python3 scripts/kernel_times.py --device cuda:0 --sizes 256 10976 87808 702464 --steps 40
TAIL=20 run bench 250 python3 scripts/bench.py --devices cuda:0 --no-numpy --no-ensemble --json "$OUT/bench/bench_cuda.json"
