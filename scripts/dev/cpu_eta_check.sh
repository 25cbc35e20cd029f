#!/usr/bin/env bash
# The batch ETA on this CPU: the seed-0 quarter of the paper's grid made small (48 runs, N = 108, strains cut
# 20-100x) in one batched worker, its progress line read every second; $OUT/eta.log (and traces), read with
# python3 scripts/dev/eta_log.py $OUT/eta.log. About 2.5 min on 2 cores.
set -uo pipefail
OUT=${OUT:-/tmp/eta_cpu}
PY=${PY:-python3}
mkdir -p "$OUT"
sed 's/system.seed = "0..3"/system.seed = "0..0"/; s/name = "paper_grid"/name = "eta_cpu"/; s/n_bubbles = 256/n_bubbles = 108/;
     s/^default = 10.0/default = 0.5/; s/below = \[\[1e-3, 2.0\]\]/below = [[1e-3, 0.02]]/' \
  scenes/studies/paper_grid.toml | sed '/^\[study.warmup_strain\]/{n;s/default = 1.0/default = 0.01/}' > "$OUT/eta_cpu.toml"
rm -rf "$OUT/study"
export PYTHONPATH="$PWD/scripts/dev/eta_trace:$PWD" WF_TRACE="$OUT/eta.log.trace"
script -qfec "$PY -m warpfoam study $OUT/eta_cpu.toml --out $OUT/study --batch 64 --workers 1" /dev/null | $PY -u scripts/dev/stamp_lines.py > "$OUT/eta.log"
$PY scripts/dev/eta_log.py "$OUT/eta.log"
