"""Drivers: equilibration and shear, returning time series in memory."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .observables import ObservableSet


@dataclasses.dataclass(frozen=True)
class EquilibrationResult:
    converged: bool
    steps: int
    max_force: np.ndarray  # (B,) at the end


def equilibrate(sim, *, tolerance: float = 1e-5, max_steps: int = 200_000, check_every: int = 100,
                time_step: float | None = None, max_displacement: float = 0.02):
    """Relax at γ̇ = 0 until max_i |F_i| < ``tolerance`` in every system.

    The dynamics (3) at γ̇ = 0 is integrated by forward Euler with step
    ``time_step`` (default: the engine's Δt) and each bubble's displacement
    per step capped at ``max_displacement`` mean radii, so that the huge
    overlaps of a lattice start cannot blow up; the cap leaves the force-free
    end state unchanged. The shear rate is set to zero and left there.
    Returns an :class:`EquilibrationResult`; ``converged`` is False when
    ``max_steps`` ran out first.
    """
    if not (tolerance > 0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance must be a finite number > 0, got {tolerance!r}")
    if not (isinstance(check_every, int) and check_every > 0):
        raise ValueError(f"check_every must be a positive integer, got {check_every!r}")
    sim.set_shear_rate(0.0)
    only_force = ObservableSet(stress=False, energy=False, contacts=False, max_force=True)
    steps = 0
    while True:
        max_force = sim.observe(only_force)["max_force"]
        if np.all(max_force < tolerance) or steps >= max_steps:
            return EquilibrationResult(bool(np.all(max_force < tolerance)), steps, max_force)
        chunk = min(check_every, max_steps - steps)
        sim.relax(chunk, time_step=time_step or sim.config.dt, max_displacement=max_displacement)
        steps += chunk


def shear(sim, shear_rate, *, strain: float | None = None, steps: int | None = None, record_every: int = 10,
          observables: ObservableSet | None = None) -> dict:
    """Shear at ``shear_rate`` (scalar or (B,)) for a strain or a number of steps.

    With ``strain``, the run lasts until the system with the smallest
    non-zero |γ̇| has reached it. Observables are recorded at step 0 and every
    ``record_every`` steps.

    Returns:
        dict of arrays with a leading time axis T: ``step`` (T,), ``time``
        (T,), ``strain`` (T, B), and each observable (T, B, …).
    """
    if (strain is None) == (steps is None):
        raise ValueError("give exactly one of strain= or steps=")
    if not (isinstance(record_every, int) and record_every > 0):
        raise ValueError(f"record_every must be a positive integer, got {record_every!r}")
    sim.set_shear_rate(shear_rate)
    if strain is not None:
        rates = np.abs(sim.shear_rate_host)
        if not (strain > 0 and math.isfinite(strain)):
            raise ValueError(f"strain must be a finite number > 0, got {strain!r}")
        if not np.any(rates > 0):
            raise ValueError("a strain needs a non-zero shear_rate")
        steps = int(math.ceil(strain / (rates[rates > 0].min() * sim.config.dt) - 1e-9))
    if not (isinstance(steps, (int, np.integer)) and steps >= 0):
        raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
    records, step_index = [], []
    done = 0
    while True:
        records.append(sim.observe(observables))
        step_index.append(sim.steps_done)
        if done >= steps:
            break
        chunk = min(record_every, steps - done)
        sim.step(chunk)
        done += chunk
    series = {key: np.stack([r[key] for r in records]) for key in records[0]}
    series["time"] = series["time"][:, 0]
    series["step"] = np.array(step_index)
    return series
