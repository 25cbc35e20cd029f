#!/usr/bin/env bash
# The open GPU problem (docs/bench/HISTORY.md): run the benchmark's protocol on
# cuda:0 in lock step with the CPU plain path, on each engine path, and check
# every list build against an O(N²) count. Results in $OUT.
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
  tail -3 "$OUT/$name/log"
}
run plain 130 python3 scripts/dev/check_lockstep.py --device cuda:0 --skin 0 --steps 6000
run verlet 100 python3 scripts/dev/check_lockstep.py --device cuda:0 --skin 0.3 --steps 6000
run graph 80 python3 scripts/dev/check_lockstep.py --device cuda:0 --skin 0.3 --graph --every 16 --steps 6000
run plain64 90 python3 scripts/dev/check_lockstep.py --device cuda:0 --skin 0 --precision float64 --steps 3000
run large 100 python3 scripts/dev/check_lockstep.py --device cuda:0 --skin 0.3 --n-bubbles 10976 --relax 200 --steps 300
run builds 50 python3 scripts/dev/check_list_builds.py --device cuda:0 --steps 3000
