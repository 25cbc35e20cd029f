#!/usr/bin/env bash
# Everything the GPU machine is asked in one call: tests on CPU+CUDA, the
# benchmark (optimised and plain variants), profiles. Results land in $OUT.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.mem --format=csv | tee "$OUT/gpu.txt"
python3 -m pytest -q -p no:cacheprovider tests -x 2>&1 | tail -5 | tee "$OUT/pytest_gpu.log"
python3 scripts/bench.py --devices cuda:0 --no-numpy --no-ensemble --json "$OUT/bench_cuda.json" 2>&1 | tee "$OUT/bench_cuda.log" | tail -14
python3 scripts/bench.py --devices cuda:0 --sizes 256 87808 --batches 128 --skin 0 --no-graph --no-numpy --no-ensemble \
  --json "$OUT/bench_cuda_plain.json" 2>&1 | tee "$OUT/bench_cuda_plain.log" | tail -5
python3 scripts/bench.py --devices cuda:0 --sizes 256 87808 --batches 128 --no-graph --no-numpy --no-ensemble \
  --json "$OUT/bench_cuda_verlet_nograph.json" 2>&1 | tee "$OUT/bench_cuda_verlet.log" | tail -5
python3 scripts/profile_step.py --device cuda:0 --sizes 256 87808 702464 --steps 50 2>&1 | tee "$OUT/profile_cuda.log" | grep -E "^N =|neighbours|contacts|forces|integrate|observables|total"
