#!/usr/bin/env bash
# Everything the GPU machine is asked in one call: the engine tests on CPU and
# CUDA, the benchmark (optimised and plain variants), profiles. Results in $OUT.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
# the open GPU problem first (docs/PERFORMANCE.md): does some list build go wrong?
python3 scripts/check_list_builds.py --device cuda:0 --steps 6000 2>&1 | tee "$OUT/check_list_builds.log" | tail -3
# file and command-line tests need h5py/gsd/tomli-w, which that image lacks; they are device-independent
python3 -m pytest -q -p no:cacheprovider tests --ignore=tests/test_runs.py --ignore=tests/test_scenes.py \
  --ignore=tests/test_benchmark.py 2>&1 | tail -4 | tee "$OUT/pytest_gpu.log"
python3 scripts/bench.py --devices cuda:0 --no-numpy --no-ensemble --json "$OUT/bench_cuda.json" 2>&1 \
  | tee "$OUT/bench_cuda.log" | tail -12
python3 scripts/bench.py --devices cuda:0 --sizes 256 87808 --batches 128 --skin 0 --no-graph --no-numpy \
  --no-ensemble --json "$OUT/bench_cuda_plain.json" 2>&1 | tail -4
python3 scripts/bench.py --devices cuda:0 --sizes 256 87808 --batches 128 --no-graph --no-numpy --no-ensemble \
  --json "$OUT/bench_cuda_verlet_nograph.json" 2>&1 | tail -4
python3 scripts/profile_step.py --device cuda:0 --sizes 256 87808 702464 --steps 50 2>&1 | tee "$OUT/profile_cuda.log" \
  | grep -E "^N =|neighbours|contacts|forces|integrate|observables|total"
