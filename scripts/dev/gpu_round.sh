#!/usr/bin/env bash
# One GPU round in one call: the benchmark for the default engine and for the
# variants in RUNS (by default the
# dissipative stress from a walk of its own, and the per-system sums without
# warp sums); the skin at the largest size (SKINS); an earlier engine
# in $BASE (default tmp_old/base: `mkdir -p tmp_old/base && git archive COMMIT | tar -x -C tmp_old/base`,
# carried to the device) beside them (default and system blocks); the registers and
# occupancy of the kernels; then the engine tests that exercise the GPU's own
# paths (TESTS, e.g. with -k cuda). Everything lands in one archive,
# $OUT/round.tgz (one file to copy back), and the summary
# lines on stdout. RUNS, SIZES, BATCHES, SKINS, TESTS, TEST_LIMIT, BASE_SIZES,
# BASE_BATCHES, BASE_RUNS, RUN_LIMIT, BASE_LIMIT, REGISTERS, TEST_K (the tests' -k), WARP_SITE (where warp-lang is
# installed, if not on the path) override; NO_BASE=1 skips the earlier engine, NO_TESTS=1 the tests.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
WORK=/tmp/round
mkdir -p "$OUT" "$WORK"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$WORK/gpu.txt"
SIZES=${SIZES:-256 702464}
BATCHES=${BATCHES:-512}
BENCH="python3 scripts/bench.py --devices cuda:0 --no-numpy --no-ensemble"
bench() {  # name, limit, extra flags
  local name=$1 limit=$2; shift 2
  timeout "$limit" $BENCH "$@" --json "$WORK/bench_cuda_$name.json" > "$WORK/$name.log" 2>&1
  echo "== $name $*"; grep -E "^cuda" "$WORK/$name.log" | sort -u | head -12
  tar czf "$OUT/round.tgz" -C "$WORK" .  # what is done so far survives a timeout
}
# RUNS: "name:flags;name:flags", each timed at SIZES and BATCHES
RUNS=${RUNS:-"default:;diss_walk:--dissipative-stress walk;no_sums:--no-block-sums"}
IFS=';' read -ra runs <<< "$RUNS"
for run in "${runs[@]}"; do
  bench "${run%%:*}" ${RUN_LIMIT:-120} --sizes $SIZES --batches $BATCHES ${run#*:}
done
for skin in ${SKINS:-}; do bench "skin_$skin" 60 --sizes 702464 --batches --skin "$skin"; done
BASE=${BASE:-tmp_old/base}
if [ -d "$BASE" ] && [ -z "${NO_BASE:-}" ]; then
  # BASE_RUNS: "name:flags;…" for the earlier engine, as RUNS
  IFS=';' read -ra base_runs <<< "${BASE_RUNS:-"default:;blocks:--blocks"}"
  for run in "${base_runs[@]}"; do
    name=base_${run%%:*}
    ( cd "$BASE" && PYTHONPATH=${WARP_SITE:-/tmp/site}:$PWD timeout ${BASE_LIMIT:-120} $BENCH --sizes ${BASE_SIZES:-$SIZES} \
        --batches ${BASE_BATCHES:-$BATCHES} ${run#*:} --json "$WORK/bench_cuda_$name.json" > "$WORK/$name.log" 2>&1
      echo "== $name ${run#*:}"; grep -E "^cuda" "$WORK/$name.log" | sort -u | head -12 )
    tar czf "$OUT/round.tgz" -C "$WORK" .
  done
fi
# REGISTERS: "flags;flags" for kernel_registers.py, each after --n 256 --batch 2
IFS=';' read -ra register_runs <<< "${REGISTERS:-" "}"
for flags in "${register_runs[@]}"; do
  timeout 90 python3 scripts/dev/kernel_registers.py --n 256 --batch 2 $flags 2>&1 | grep -v "^Warp\|^Module" | tee -a "$WORK/registers.txt"
done
tar czf "$OUT/round.tgz" -C "$WORK" .
# the tests last: the timings are archived even if the machine's time runs out during them
[ -n "${NO_TESTS:-}" ] && exit 0
timeout ${TEST_LIMIT:-200} python3 -m pytest -q -p no:cacheprovider \
  ${TESTS:-tests/test_fast_paths.py tests/test_ordering.py tests/test_neighbours.py} -k "${TEST_K:-cuda}" 2>&1 | tail -30 > "$WORK/pytest_gpu.log"
tail -30 "$WORK/pytest_gpu.log" | grep -E "FAILED|Error|passed|failed" | head -20
tar czf "$OUT/round.tgz" -C "$WORK" .
