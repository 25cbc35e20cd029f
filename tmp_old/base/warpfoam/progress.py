"""A one-line progress bar on stderr: stage, strain done, ETA, bubble-steps/s."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, *, quiet=False, stream=None, interval=0.5):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.interval = interval
        self._last = 0.0
        self._width = 0
        self.t0 = time.perf_counter()

    def update(self, *, label: str, done: float, total: float, unit: str, fraction: float,
               bubble_steps: int, force=False):
        if self.quiet:
            return
        now = time.perf_counter()
        if not force and now - self._last < self.interval:
            return
        self._last = now
        elapsed = now - self.t0
        rate = bubble_steps / elapsed if elapsed > 0 else 0.0
        eta = elapsed * (1 - fraction) / fraction if fraction > 1e-9 else float("nan")
        bar_len = 24
        filled = int(round(bar_len * min(max(fraction, 0.0), 1.0)))
        eta_text = "--:--" if eta != eta else f"{int(eta // 60):02d}:{int(eta % 60):02d}"
        line = (f"\r[{'#' * filled}{'.' * (bar_len - filled)}] {label}: {unit} {done:.3g}/{total:.3g} "
                f"| ETA {eta_text} | {rate:.3g} bubble-steps/s")
        self.stream.write(line + " " * max(0, self._width - len(line)))
        self._width = len(line)
        self.stream.flush()

    def close(self):
        if not self.quiet and self._width:
            self.stream.write("\n")
            self.stream.flush()
