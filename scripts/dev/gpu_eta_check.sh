#!/usr/bin/env bash
# The study ETA on a GPU: the seed-0 quarter of the paper's grid (48 runs, N = 256, batched), its progress line
# read every second (under a pseudo-terminal) and stamped with the seconds since the start; $OUT/eta.log.
# ETA_LIMIT (s) bounds the study.
set -uo pipefail
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT" tmp_gpu
sed 's/system.seed = "0..3"/system.seed = "0..0"/; s/name = "paper_grid"/name = "paper_grid_seed0"/' \
  scenes/studies/paper_grid.toml > tmp_gpu/paper_grid_seed0.toml
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$OUT/eta.log"
script -qfec "timeout ${ETA_LIMIT:-170} python3 -m warpfoam study tmp_gpu/paper_grid_seed0.toml --out tmp_gpu/eta \
  --device cuda:0" /dev/null | python3 -u -c "
import sys, time
t0 = time.time(); line = b''
while True:
    c = sys.stdin.buffer.read(1)
    if not c:
        break
    if c in (b'\r', b'\n'):
        if line.strip():
            sys.stdout.write(f'{time.time() - t0:8.1f} ' + line.decode(errors='replace').strip() + '\n')
        line = b''
    else:
        line += c
" >> "$OUT/eta.log"
tail -3 "$OUT/eta.log"
