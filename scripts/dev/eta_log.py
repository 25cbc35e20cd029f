"""The study ETA against the truth, from a log of its progress line stamped
each second (scripts/dev/gpu_eta_check.sh, cpu_eta_check.sh): prints, about
40 times over the study, the seconds since the start, the share of the
wall, the bar's fraction, the runs done/running, the ETA shown, the seconds
really left and their ratio. With a second argument, the batches' chunks
from the trace files beside the log (scripts/dev/eta_trace)."""
import re, sys, json, glob
log = sys.argv[1]
rows = []
for l in open(log):
    m = re.match(r'([\d.]+)\s+([\d.]+) \[([#.]+)\].*?(\d+)/(\d+) done, (\d+) running.*ETA ([\d:-]+)', l)
    if m:
        eta = m.group(7)
        e = None if eta.startswith('-') else sum(int(v) * 60 ** i for i, v in enumerate(reversed(eta.split(':'))))
        rows.append((float(m.group(1)), float(m.group(2)), m.group(3).count('#') / len(m.group(3)), int(m.group(4)), int(m.group(6)), e))
end = rows[-1][0]; t0 = rows[0][0] - rows[0][1]
print("wall", end - t0)
step = max(1, len(rows) // 40)
for abs_t, t, bar, d, run, e in rows[::step]:
    left = end - abs_t
    r = e / left if e is not None and left > 0 else None
    print(f"{t:6.1f} {t/(end-t0):4.2f} bar={bar:.2f} {d:2d}/{run:2d} eta={e} left={left:5.0f} ratio={'' if r is None else f'{r:.2f}'}")
tr = []
for f in glob.glob(log + ".trace*"):
    tr += [json.loads(l) for l in open(f)]
tr.sort()
if tr and len(sys.argv) > 2:
    print("chunks", len(tr))
    st = max(1, len(tr) // 60)
    for c in tr[::st]:
        ts, n, steps, sec, mem, endsec, first = c
        print(f"{ts-t0:7.1f} n={n:6d} steps={steps:6d} adv={sec*1e3:8.2f}ms per_step={sec/max(steps,1)*1e6:8.1f}us members={mem} end={endsec*1e3:7.2f}ms first={first}")
