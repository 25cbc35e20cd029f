#!/usr/bin/env bash
# One GPU round: the benchmark for the default engine beside its variants
# (system blocks and block sums; bubbles sorted by cell, from the lattice's
# order and from a shuffled one) and, if tmp_old/base holds one, an earlier
# engine, all in one call; then the engine tests that exercise the GPU's own
# paths (TESTS, e.g. with -k cuda). Results in $OUT. TESTS, SIZES, BATCHES, KERNELS,
# SORT_SIZES override.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
SIZES=${SIZES:-256 702464}
BATCHES=${BATCHES:-512}
BENCH="python3 scripts/bench.py --devices cuda:0 --no-numpy --no-ensemble"
bench() {  # name, limit, extra flags
  local name=$1 limit=$2; shift 2
  timeout "$limit" $BENCH "$@" --json "$OUT/bench_cuda_$name.json" > "$OUT/$name.log" 2>&1
  echo "== $name $*"; grep -E "^cuda" "$OUT/$name.log" | head -12
}
bench default 90 --sizes $SIZES --batches $BATCHES
# the paths not yet on by default on GPUs: system blocks (small systems) and block sums (large ones)
bench blocks 90 --sizes $SIZES --batches $BATCHES --blocks --block-sums
SORT_SIZES=${SORT_SIZES:-702464}
if [ -n "$SORT_SIZES" ]; then
  bench nosort 60 --sizes $SORT_SIZES --batches --sort 0
  bench shuffled_nosort 60 --sizes $SORT_SIZES --batches --sort 0 --shuffled
  bench shuffled_sort 60 --sizes $SORT_SIZES --batches --shuffled
fi
if [ -n "${KERNELS:-}" ]; then
  timeout 60 python3 scripts/kernel_times.py --device cuda:0 --sizes $KERNELS --steps 40 > "$OUT/kernels.log" 2>&1
  grep -E "^N =|forces|contacts|dissipative|blocks" "$OUT/kernels.log"
fi
# the tests last: the timings come back even if the device time runs out during them
timeout ${TEST_LIMIT:-150} python3 -m pytest -q -p no:cacheprovider \
  ${TESTS:-tests/test_fast_paths.py tests/test_ordering.py tests/test_engine_vs_reference.py} 2>&1 | tail -12 > "$OUT/pytest_gpu.log"
tail -4 "$OUT/pytest_gpu.log"
# an earlier engine, with BASE_FLAGS (e.g. --blocks) and BASE_SIZES / BASE_BATCHES
[ -d tmp_old/base ] && ( cd tmp_old/base && PYTHONPATH=/tmp/site:$PWD timeout 90 $BENCH \
    --sizes ${BASE_SIZES:-$SIZES} --batches ${BASE_BATCHES:-$BATCHES} ${BASE_FLAGS:-} \
    --json "$OUT/bench_cuda_base.json" > "$OUT/base.log" 2>&1; echo "== base ${BASE_FLAGS:-}"; grep -E "^cuda" "$OUT/base.log" | head -8 )
