#!/usr/bin/env bash
# One GPU round: the engine tests that exercise the GPU's own paths on CPU and
# cuda:0, then the benchmark for the default engine, with system blocks and
# block sums, and (if tmp_old/base holds one) an earlier engine, side by side.
# Results in $OUT. TESTS, SIZES, BATCHES, KERNELS override.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
timeout ${TEST_LIMIT:-150} python3 -m pytest -q -p no:cacheprovider \
  ${TESTS:-tests/test_fast_paths.py tests/test_engine_vs_reference.py} 2>&1 | tail -12 > "$OUT/pytest_gpu.log"
tail -4 "$OUT/pytest_gpu.log"
SIZES=${SIZES:-256 702464}
BATCHES=${BATCHES:-512}
BENCH="python3 scripts/bench.py --devices cuda:0 --no-numpy --no-ensemble"
timeout 90 $BENCH --sizes $SIZES --batches $BATCHES --json "$OUT/bench_cuda.json" > "$OUT/bench.log" 2>&1
tail -6 "$OUT/bench.log"
# the paths not yet on by default on GPUs: system blocks (small systems) and block sums (large ones)
timeout 90 $BENCH --sizes $SIZES --batches $BATCHES --blocks --block-sums --json "$OUT/bench_cuda_blocks.json" \
  > "$OUT/blocks.log" 2>&1
tail -6 "$OUT/blocks.log"
if [ -n "${KERNELS:-}" ]; then
  timeout 60 python3 scripts/kernel_times.py --device cuda:0 --sizes $KERNELS --steps 40 > "$OUT/kernels.log" 2>&1
  grep -E "^N =|forces|contacts|dissipative|blocks" "$OUT/kernels.log"
fi
[ -d tmp_old/base ] && ( cd tmp_old/base && PYTHONPATH=/tmp/site:$PWD timeout 70 $BENCH --sizes $SIZES --batches $BATCHES \
    --json "$OUT/bench_cuda_base.json" > "$OUT/base.log" 2>&1; tail -5 "$OUT/base.log" )
