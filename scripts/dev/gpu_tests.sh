#!/usr/bin/env bash
# The test suite on CPU and cuda:0 (file and command-line tests need h5py,
# gsd and tomli-w, which the GPU image lacks; they are device-independent).
set -uo pipefail
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
timeout ${1:-400} python3 -m pytest -q -p no:cacheprovider tests --ignore=tests/test_runs.py \
  --ignore=tests/test_scenes.py --ignore=tests/test_benchmark.py 2>&1 | tail -15 | tee "$OUT/pytest_gpu.log"
