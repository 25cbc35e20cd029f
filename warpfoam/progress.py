"""A one-line progress bar on stderr: stage, strain done, ETA, bubble-steps/s;
and the small file in which a batch says where each of its runs stands."""

from __future__ import annotations

import json
import os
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


def write_progress(path, *, step, segment, k, batch=None, cost=None, left=None):
    """Where a run stands (its step, and the segment and step within it that
    its checkpoint would hold), in a small JSON file replaced atomically;
    nothing resumes from it (a resume takes the checkpoint). ``batch``: an
    id shared by the runs of one batch; ``cost``: that batch's cost model
    (``eta.StepCost.fit``); ``left``: the seconds it has left by that model,
    as of this write."""
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump({"step": int(step), "segment": int(segment), "k": int(k), "batch": batch,
                   "cost": cost, "left": None if left is None else float(left)}, f)
    os.replace(tmp, path)


def read_progress(path, since=0.0):
    """The progress file at ``path`` written at or after the time ``since``
    (seconds since the epoch): a dict of step, segment, k, batch, cost, left
    and mtime; or None."""
    try:
        mtime = os.stat(path).st_mtime
        if mtime < since:
            return None
        with open(path) as f:
            p = json.load(f)
        cost = p.get("cost")
        left = p.get("left")
        return {"step": int(p["step"]), "segment": int(p["segment"]), "k": int(p["k"]), "batch": p.get("batch"),
                "cost": cost if isinstance(cost, dict) else None,
                "left": float(left) if isinstance(cost, dict) and left is not None else None, "mtime": mtime}
    except (OSError, ValueError, KeyError, TypeError):
        return None
