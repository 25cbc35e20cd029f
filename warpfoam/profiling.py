"""Where the time of a run goes: a LAMMPS-style breakdown.

Phases: neighbours, contacts, forces, integrate (the steps launched kernel
by kernel), graph replays and system blocks (steps made inside a replayed
graph or one launch of system blocks, which host timers cannot split into
the phases above), observables (the guard's checks too), output, and other
(the rest of the wall time: host reads between chunks, Python). The engine
profiled is the one that runs, graphs and system blocks as its plan says.
Each phase synchronises the device on entry and exit so that asynchronous
GPU work is charged to the phase that launched it; around a launch of many
steps that costs nothing, around each kernel of a step launched kernel by
kernel a little, so profiling is off unless asked for. Per-kernel times of
one step: ``scripts/kernel_times.py`` (GPU) and ``scripts/profile_step.py``.
"""

from __future__ import annotations

import time
from contextlib import contextmanager

import warp as wp

PHASES = ("neighbours", "contacts", "forces", "integrate", "graph replays", "system blocks", "observables", "output")


class Profiler:
    def __init__(self, device):
        self.device = device
        self.seconds = {name: 0.0 for name in PHASES}
        self._depth = 0
        self.started = time.perf_counter()

    @contextmanager
    def phase(self, name):
        if self._depth:  # nested: the outer phase keeps the time
            yield
            return
        wp.synchronize_device(self.device)
        self._depth += 1
        t0 = time.perf_counter()
        try:
            yield
        finally:
            wp.synchronize_device(self.device)
            self.seconds[name] += time.perf_counter() - t0
            self._depth -= 1

    def table(self, bubble_steps: int) -> str:
        total = time.perf_counter() - self.started
        rows = dict(self.seconds)
        rows["other"] = max(0.0, total - sum(self.seconds.values()))
        lines = [f"{'phase':<14} {'seconds':>10} {'%':>6}", "-" * 32]
        for name, sec in rows.items():
            lines.append(f"{name:<14} {sec:10.3f} {100 * sec / total if total else 0:6.1f}")
        lines.append("-" * 32)
        lines.append(f"{'total':<14} {total:10.3f} {100.0:6.1f}")
        rate = bubble_steps / total if total else 0.0
        lines.append(f"bubble-steps/s: {rate:.4g}")
        return "\n".join(lines)
