#!/usr/bin/env bash
# A session's GPU work in as few device calls as the per-call limit allows,
# on one warm machine (warp-lang staged in /tmp/site first):
#   PART=1: the engine's step beside the previous engine's (tmp_old/base,
#           scripts/dev/gpu_round.sh: 256 x 1, 256 x 512, 702464 x 1), the
#           CUDA tests of the engine's own GPU paths, --profile on the GPU;
#           then the default reproduction for what the call has left
#   PART=2: the default reproduction goes on (it resumes where the last part
#           stopped; the study folders stay in tmp_gpu/ on the warm machine)
# Every line of the reproduction's log is stamped with the seconds since the
# part began (the studies' ETA against their walls). What comes back:
# $OUT/round.tgz (PART=1), $OUT/repro_PART.tar.gz, $OUT/walls.txt.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT" tmp_gpu
PART=${PART:-1}
LIMIT=${LIMIT:-585}
START=$(date +%s)
left() { echo $(( LIMIT - ($(date +%s) - START) )); }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$OUT/walls.txt"
if [ "$PART" = 1 ]; then
  python3 -c "import warp as wp; wp.init(); print([d.alias for d in wp.get_devices()])"
  RUNS="default:" SIZES="256 702464" BATCHES=512 RUN_LIMIT=150 BASE_LIMIT=150 BASE=tmp_old/base \
    BASE_RUNS="default:" TEST_LIMIT=170 TEST_K=cuda \
    TESTS="tests/test_fast_paths.py tests/test_ordering.py tests/test_neighbours.py tests/test_plan.py" \
    bash scripts/dev/gpu_round.sh 2>&1 | tee -a "$OUT/walls.txt"
  t0=$(date +%s.%N)
  timeout 60 python3 -m warpfoam run scenes/quickstart.toml --device cuda:0 --out tmp_gpu/profile --overwrite \
    --profile > tmp_gpu/profile.log 2>&1
  echo "profile rc=$? wall_s=$(python3 -c "print(round($(date +%s.%N)-$t0,1))")" | tee -a "$OUT/walls.txt"
  tail -25 tmp_gpu/profile.log | tee -a "$OUT/walls.txt"
fi
# the default reproduction, resumable; each log line stamped with the seconds since this part began
t0=$(date +%s.%N)
timeout "$(( $(left) - 20 ))" python3 -m warpfoam reproduce --out tmp_gpu/repro --figures tmp_gpu/repro/figures \
  --device cuda:0 --overwrite 2>&1 | python3 -u -c "
import sys, time
t0 = float(sys.argv[1])
for line in sys.stdin:
    sys.stdout.write(f'{time.time() - t0:8.1f} {line}')
" "$t0" >> tmp_gpu/repro.log
echo "reproduce part $PART rc=${PIPESTATUS[0]} wall_s=$(python3 -c "print(round($(date +%s.%N)-$t0,1))")" \
  | tee -a "$OUT/walls.txt"
tail -4 tmp_gpu/repro.log
tar -czf "$OUT/repro_$PART.tar.gz" tmp_gpu/repro.log $(ls -d tmp_gpu/repro/REPORT.md tmp_gpu/repro/walls.json tmp_gpu/repro/figures \
  tmp_gpu/repro/*/index.json tmp_gpu/repro/*/results.* tmp_gpu/repro/*/bingham.csv 2>/dev/null)
