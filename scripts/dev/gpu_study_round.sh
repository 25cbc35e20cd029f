#!/usr/bin/env bash
# The study measurements of docs/studies.md on one GPU, in parts that each
# fit one device call (PART=a, b, c; the study folders stay in tmp_gpu/ on a
# warm machine, and a study cut short resumes in the next part):
#   a: a batch against its runs alone on CUDA (scripts/dev/batch_check.py);
#      the seed-0 quarter (48 runs) of the paper's grid batched under
#      --batch-by mixed and rate; the whole grid (8 phi x 6 rates x 4 seeds,
#      N = 256) batched (mixed)
#   b: the seed-0 quarter one run after another (--batch off --workers 1)
#   r: the default reproduction (warpfoam reproduce; resumable)
#   c: what b left, then the engine's step beside the previous engine's
#      (scripts/dev/gpu_guard_round.sh; tmp_old/base)
# Walls in $OUT/walls.txt; each study's index, tables and plot in $OUT/*.tar.gz.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT" tmp_gpu
PART=${PART:-a}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >> "$OUT/walls.txt"
sed 's/system.seed = "0..3"/system.seed = "0..0"/; s/name = "paper_grid"/name = "paper_grid_seed0"/' \
  scenes/studies/paper_grid.toml > tmp_gpu/paper_grid_seed0.toml
study() {  # label, study file, folder, flags...
  local label=$1 file=$2 dir=$3; shift 3
  local t0=$(date +%s.%N)
  timeout "${STUDY_LIMIT:-560}" python3 -m warpfoam study "$file" --out "tmp_gpu/$dir" --device cuda:0 "$@" \
    > "tmp_gpu/$label.log" 2>&1
  local rc=$? t1=$(date +%s.%N)
  echo "$label rc=$rc wall_s=$(python3 -c "print(round($t1-$t0,1))") flags: $*" | tee -a "$OUT/walls.txt"
  tail -3 "tmp_gpu/$label.log"
}
pack() {  # name, study folders...
  local name=$1; shift
  python3 -m warpfoam collect "$@" > /dev/null 2>&1 || true
  for f in "$@"; do python3 -m warpfoam plot "$f" > /dev/null 2>&1 || true; done
  tar -czf "$OUT/$name.tar.gz" $(for f in "$@"; do ls -d "$f"/index.json "$f"/results.* "$f"/bingham.csv \
    "$f"/study.png 2>/dev/null; done) tmp_gpu/*.log 2>/dev/null
}
START=$(date +%s)
left() { echo $(( ${ALL_LIMIT:-560} - ($(date +%s) - START) )); }
case $PART in
mini)
  # the least that says something: a batch against its runs alone on CUDA, the seed-0 quarter batched
  timeout 100 python3 scripts/dev/batch_check.py --device cuda:0 --precision float64 | tee -a "$OUT/walls.txt"
  STUDY_LIMIT=$(( $(left) - 15 )) study seed0_mixed tmp_gpu/paper_grid_seed0.toml seed0_mixed --batch-by mixed
  pack part_mini tmp_gpu/seed0_mixed/paper_grid_seed0
  ;;
all)
  # a, then as much of b as the call has left (the index keeps each finished run's wall)
  python3 -c "import warp as wp; wp.init(); print([d.alias for d in wp.get_devices()])"
  timeout 150 python3 scripts/dev/batch_check.py --device cuda:0 --precision float64 | tee -a "$OUT/walls.txt"
  STUDY_LIMIT=$(left) study seed0_mixed tmp_gpu/paper_grid_seed0.toml seed0_mixed --batch-by mixed
  STUDY_LIMIT=$(left) study seed0_rate tmp_gpu/paper_grid_seed0.toml seed0_rate --batch-by rate
  STUDY_LIMIT=$(left) study mixed scenes/studies/paper_grid.toml mixed --batch-by mixed
  STUDY_LIMIT=$(( $(left) - 25 )) study seed0_one_by_one tmp_gpu/paper_grid_seed0.toml seed0_one_by_one \
    --batch off --workers 1
  pack part_all tmp_gpu/mixed/paper_grid tmp_gpu/seed0_mixed/paper_grid_seed0 tmp_gpu/seed0_rate/paper_grid_seed0 \
    tmp_gpu/seed0_one_by_one/paper_grid_seed0
  ;;
a)
  python3 -c "import warp as wp; wp.init(); print([d.alias for d in wp.get_devices()])"
  timeout 200 python3 scripts/dev/batch_check.py --device cuda:0 --precision float64 | tee -a "$OUT/walls.txt"
  timeout 120 python3 scripts/dev/batch_check.py --device cuda:0 --precision float32 | tee -a "$OUT/walls.txt"
  study seed0_mixed tmp_gpu/paper_grid_seed0.toml seed0_mixed --batch-by mixed
  study seed0_rate tmp_gpu/paper_grid_seed0.toml seed0_rate --batch-by rate
  study mixed scenes/studies/paper_grid.toml mixed --batch-by mixed
  pack part_a tmp_gpu/mixed/paper_grid tmp_gpu/seed0_mixed/paper_grid_seed0 tmp_gpu/seed0_rate/paper_grid_seed0
  ;;
b)
  study seed0_one_by_one tmp_gpu/paper_grid_seed0.toml seed0_one_by_one --batch off --workers 1
  pack part_b tmp_gpu/seed0_one_by_one/paper_grid_seed0
  ;;
r)
  # the default reproduction (docs/REPRODUCTION.md), resumable: a part cut short goes on in the next
  t0=$(date +%s.%N)
  timeout "${REPRO_LIMIT:-570}" python3 -m warpfoam reproduce --out tmp_gpu/repro --figures tmp_gpu/repro/figures \
    --device cuda:0 --overwrite > tmp_gpu/repro.log 2>&1
  rc=$?; t1=$(date +%s.%N)
  echo "reproduce rc=$rc wall_s=$(python3 -c "print(round($t1-$t0,1))")" | tee -a "$OUT/walls.txt"
  tail -5 tmp_gpu/repro.log
  tar -czf "$OUT/repro.tar.gz" tmp_gpu/repro/REPORT.md tmp_gpu/repro/figures tmp_gpu/repro.log \
    $(ls -d tmp_gpu/repro/*/index.json tmp_gpu/repro/*/results.* tmp_gpu/repro/*/bingham.csv 2>/dev/null)
  ;;
c)
  STUDY_LIMIT=${STUDY_LIMIT:-300} study seed0_one_by_one_more tmp_gpu/paper_grid_seed0.toml seed0_one_by_one \
    --batch off --workers 1
  pack part_c tmp_gpu/seed0_one_by_one/paper_grid_seed0
  BENCHES="guard base guard_again" SIZES=${SIZES:-256 702464} LIMIT=${LIMIT:-100} bash scripts/dev/gpu_guard_round.sh 2>&1 | tail -20
  ;;
esac
