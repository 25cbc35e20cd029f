#!/usr/bin/env bash
# One GPU round: the engine tests on CPU and cuda:0, then the benchmark for
# the default engine, a variant and an earlier engine side by side. $OUT.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
timeout ${TEST_LIMIT:-270} python3 -m pytest -q -p no:cacheprovider -x tests --ignore=tests/test_runs.py \
  --ignore=tests/test_scenes.py --ignore=tests/test_benchmark.py 2>&1 | tail -12 > "$OUT/pytest_gpu.log"
tail -4 "$OUT/pytest_gpu.log"
BENCH="python3 scripts/bench.py --devices cuda:0 --no-numpy --no-ensemble"
timeout 150 $BENCH --json "$OUT/bench_cuda.json" > "$OUT/bench.log" 2>&1; tail -11 "$OUT/bench.log"
timeout 50 $BENCH --sizes 256 --batches 512 --no-blocks --json "$OUT/bench_cuda_no_blocks.json" > "$OUT/nb.log" 2>&1
tail -4 "$OUT/nb.log"
( cd tmp_old/base && PYTHONPATH=/tmp/site:$PWD timeout 90 $BENCH --sizes 256 702464 --batches 512 \
    --json "$OUT/bench_cuda_base.json" > "$OUT/base.log" 2>&1; tail -5 "$OUT/base.log" )
