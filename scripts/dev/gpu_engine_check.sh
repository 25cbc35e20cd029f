#!/usr/bin/env bash
# The engine beside an earlier one on one GPU, in one device call (warp-lang
# staged in /tmp/site first, scripts/dev/gpu_session.sh's notes):
#   PART=1: the benchmark's step, default engine, at 256 x 1, 256 x 512 and
#           702464 x 1, this tree then $BASE (default tmp_old/prev: `git archive
#           COMMIT | tar -x -C tmp_old/prev`, carried), then the CUDA tests of
#           the engine's GPU paths; $OUT/round.tgz and the summary on stdout
#   PART=2: the kernels' registers and occupancy (this tree and $BASE), and
#           scripts/tradeoffs.py for law (9) and Table 1 (float64, float32) at
#           phi = 0.8, gdot tau_d = 0.1 and 3; $OUT/part2.txt, $OUT/tradeoffs_table.json
#   PART=3: scripts/tradeoffs.py at gdot tau_d = 1e-3 for $FRACTIONS (default 0.95), 4 seeds,
#           warm-up 0.5 and $STRAIN (default 1.5) recorded, the choices that fit one call;
#           $OUT/tradeoffs_rate1e-3.json and .txt
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
BASE=${BASE:-tmp_old/prev}
mkdir -p "$OUT"
if [ "${PART:-1}" = 1 ]; then
  RUNS="default:" SIZES="256 702464" BATCHES=512 RUN_LIMIT=170 BASE_LIMIT=170 BASE=$BASE BASE_RUNS="default:" \
    TEST_LIMIT=${TEST_LIMIT:-200} TEST_K=cuda TESTS=${TESTS:-"tests/test_fast_paths.py tests/test_batch_and_dynamics.py tests/test_guard.py"} \
    bash scripts/dev/gpu_round.sh
elif [ "${PART}" = 3 ]; then
  nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/tradeoffs_rate1e-3.txt"
  timeout ${TRADEOFFS_LIMIT:-560} python3 -u scripts/tradeoffs.py --device cuda:0 --seeds 4 --fractions ${FRACTIONS:-0.95} \
    --rates 1e-3 --warmup 0.5 --strain ${STRAIN:-1.5} --choices "law (9)" "law (9) float32" "rigorous float32" \
    "Table 1" "Δt × 2" --json "$OUT/tradeoffs_rate1e-3.json" 2>&1 | grep -v "^Warp\|^   " | tee -a "$OUT/tradeoffs_rate1e-3.txt"
else
  nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/part2.txt"
  for root in . "$BASE"; do
    echo "== registers: $root" | tee -a "$OUT/part2.txt"
    ( cd "$root" && PYTHONPATH=/tmp/site:$PWD timeout 90 python3 scripts/dev/kernel_registers.py --n 256 --batch 2 2>&1 \
        | grep -v "^Warp\|^Module\|^   " ) | tee -a "$OUT/part2.txt"
  done
  timeout ${TRADEOFFS_LIMIT:-360} python3 -u scripts/tradeoffs.py --device cuda:0 --seeds 4 --fractions 0.8 \
    --rates 0.1 3 --warmup 0.5 --strain 1.5 --choices "law (9)" "Table 1" "law (9) float32" \
    --json "$OUT/tradeoffs_table.json" 2>&1 | grep -v "^Warp\|^   " | tee -a "$OUT/part2.txt"
fi
