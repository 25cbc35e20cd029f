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

import dataclasses
import time
from contextlib import contextmanager

import numpy as np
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


#: the observables whose cost ``observation_costs`` reports, each on or off against the scene's set
EXTRAS = ("stress", "energy", "histogram", "dissipation", "max_force")


def observation_costs(sim, wanted, repeats: int = 20) -> str:
    """What each observable costs an observation: ``sim.observe`` timed
    (median of ``repeats``, the device synchronised) for the scene's set
    ``wanted`` and for that set with each of EXTRAS switched the other way,
    so that the difference is what it adds (or saves). An observation
    evaluates the forces at the current state; nothing is advanced. For the
    end of a profiled run (``warpfoam run --profile``)."""
    def median_seconds(w):
        sim.observe(w)  # compiled and the list built before the clock
        times = []
        for _ in range(repeats):
            wp.synchronize_device(sim.device)
            t0 = time.perf_counter()
            sim.observe(w)
            wp.synchronize_device(sim.device)
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    profiler, sim.profiler = sim.profiler, None  # these observations are not the run's
    try:
        base = median_seconds(wanted)
        on = [field.name for field in dataclasses.fields(wanted) if getattr(wanted, field.name)]
        lines = [f"observation costs on {sim.device} (µs an observation, median of {repeats}; the scene's "
                 f"set: {', '.join(on) or 'nothing'})",
                 f"{'the scene set':<22} {base * 1e6:10.1f}"]
        for name in EXTRAS:
            state = getattr(wanted, name)
            other = median_seconds(dataclasses.replace(wanted, **{name: not state}))
            change = (base - other) if state else (other - base)
            lines.append(f"{('without ' if state else 'with ') + name:<22} {other * 1e6:10.1f}   "
                         f"({name} {'costs' if state else 'would cost'} {change * 1e6:+.1f})")
        again = median_seconds(wanted)
        lines.append(f"{'the scene set again':<22} {again * 1e6:10.1f}   (differences within "
                     f"{abs(again - base) * 1e6:.1f} are noise)")
        return "\n".join(lines)
    finally:
        sim.profiler = profiler
