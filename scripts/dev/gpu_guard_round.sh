#!/usr/bin/env bash
# What the blow-up guard costs on a GPU, in one device call: the benchmark's
# step with the guard, without it (--no-guard), and the engine before the
# guard (an export of the commit before it in $BASE, default tmp_old/base:
# `git archive COMMIT | tar -x -C tmp_old/base`), then the guard
# again (the spread of one version between two runs). Sizes and batches as
# the speed targets: N = 256 (B = 1 and 512) and N = 702464. Logs and JSON
# land in $OUT; the summary lines on stdout.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
SIZES=${SIZES:-256 702464}
BATCHES=${BATCHES:-512}
LIMIT=${LIMIT:-150}
bench() {  # name, folder, extra flags
  local name=$1 dir=$2; shift 2
  ( cd "$dir" && PYTHONPATH=${WARP_SITE:-/tmp/site}:$PWD timeout "$LIMIT" python3 scripts/bench.py --devices cuda:0 \
      --no-numpy --no-ensemble --sizes $SIZES --batches $BATCHES "$@" --json "$OUT/bench_$name.json" \
      > "$OUT/$name.log" 2>&1 )
  echo "== $name $*"; grep -E "^cuda" "$OUT/$name.log" | sort -u
}
BENCHES=${BENCHES:-guard no_guard base guard_again}
for b in $BENCHES; do
  case $b in
    guard|guard_again) bench "$b" . ;;
    no_guard) bench no_guard . --no-guard ;;
    base) [ -d "${BASE:-tmp_old/base}" ] && bench base "${BASE:-tmp_old/base}" ;;
  esac
done
if [ -n "${TESTS:-}" ]; then
  PYTHONPATH=${WARP_SITE:-/tmp/site}:$PWD timeout ${TEST_LIMIT:-150} python3 -m pytest -q -p no:cacheprovider $TESTS \
    -k "${TEST_K:-cuda}" > "$OUT/pytest_gpu.log" 2>&1
  tail -5 "$OUT/pytest_gpu.log"
fi
