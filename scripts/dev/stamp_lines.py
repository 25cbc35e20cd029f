"""Stamps each line of a progress display on stdin (lines ended by \\r or \\n) with the time
and the seconds since the start: `TIME SECONDS LINE` on stdout, for scripts/dev/eta_log.py."""

import sys
import time

t0 = time.time()
line = b""
while True:
    c = sys.stdin.buffer.read(1)
    if not c:
        break
    if c in (b"\r", b"\n"):
        if line.strip():
            now = time.time()
            sys.stdout.write(f"{now:.1f} {now - t0:8.1f} " + line.decode(errors="replace").strip() + "\n")
            sys.stdout.flush()
        line = b""
    else:
        line += c
