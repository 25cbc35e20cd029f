"""Drivers: equilibration and shear, returning time series in memory."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .observables import ObservableSet


@dataclasses.dataclass(frozen=True)
class EquilibrationResult:
    """How an equilibration ended.

    Attributes:
        converged: every system's max_i |F_i| stayed below the tolerance over
            a whole window of steps (and at the state reached).
        steps: relaxation steps made.
        max_force: (B,) the largest max_i |F_i| of each system over the last
            window.
        status: "converged"; "max_steps" (the budget ran out first, the
            forces still falling or the damped stage under way); "limit_cycle"
            (they stopped falling, also after the damped stage: the state is
            not at rest, see :func:`equilibrate`); or "non_finite" (a force
            that is not finite, where the guard is off).
        time_step: the relaxation step in use at the end (halved by the
            damped stage).
    """

    converged: bool
    steps: int
    max_force: np.ndarray
    status: str = "converged"
    time_step: float = 0.0


#: the windows without a new lowest max|F| (by 10 %) after which the forces
#: count as no longer falling
EQUILIBRATION_PATIENCE = 40
#: halvings of the relaxation step in the damped stage before a state that
#: does not settle is reported as a limit cycle
EQUILIBRATION_HALVINGS = 4


class Equilibration:
    """The convergence rule of :func:`equilibrate`, one window at a time
    (also driven by the scene runner, which interleaves its own output).

    Each window's max|F| is the largest max_i |F_i| over every step since the
    last check (``Simulation.relax_window``) and at the state reached, per
    system; the worst unconverged system's is followed. Where it has not set
    a new low (by 10 %) for ``patience`` windows, the relaxation step is
    halved (the damped stage: a bubble that switches between two force
    states at the edge of a contact, or an Euler step past the stiffness of
    law (9), chatters with an amplitude ∝ Δt); after ``halvings`` halvings
    without settling, the state is reported as a limit cycle.
    """

    def __init__(self, tolerance, time_step, *, patience=EQUILIBRATION_PATIENCE, halvings=EQUILIBRATION_HALVINGS):
        self.tolerance, self.time_step = tolerance, time_step
        self.patience, self.halvings_left = patience, halvings
        self.best, self.stalled = math.inf, 0
        self.window = None

    @staticmethod
    def window_of(sim, first=False) -> np.ndarray:
        """(B,) the largest max_i |F_i| of the relaxation steps since the last
        call (``Simulation.relax_window``) and of the state reached; ``first``:
        the window begins here (nothing before it counts)."""
        window = sim.relax_window()
        if first:
            window[:] = 0.0
        only_force = ObservableSet(stress=False, energy=False, contacts=False, max_force=True)
        return np.maximum(window, sim.observe(only_force)["max_force"])

    def state(self) -> dict:
        """What the rule has learnt, as plain data (a checkpoint keeps it)."""
        return {"tolerance": self.tolerance, "time_step": self.time_step, "patience": self.patience,
                "halvings_left": self.halvings_left, "best": self.best, "stalled": self.stalled}

    @classmethod
    def from_state(cls, state: dict) -> "Equilibration":
        rule = cls(state["tolerance"], state["time_step"], patience=state["patience"], halvings=state["halvings_left"])
        rule.best, rule.stalled = float(state["best"]), int(state["stalled"])
        return rule

    def update(self, window) -> str | None:
        """Take one window's (B,) max|F|; returns "converged", "limit_cycle",
        "non_finite" or None (go on, with ``self.time_step``)."""
        self.window = np.asarray(window, dtype=np.float64)
        worst = float(np.max(self.window))
        if not math.isfinite(worst):
            return "non_finite"
        if np.all(self.window < self.tolerance):
            return "converged"
        if worst < 0.9 * self.best:
            self.best, self.stalled = worst, 0
            return None
        self.stalled += 1
        if self.stalled < self.patience:
            return None
        if self.halvings_left == 0:
            return "limit_cycle"
        self.halvings_left -= 1
        self.time_step *= 0.5
        self.best, self.stalled = worst, 0
        return None


def equilibrate(sim, *, tolerance: float = 1e-5, max_steps: int = 200_000, check_every: int = 100,
                time_step: float | None = None, max_displacement: float = 0.02,
                patience: int = EQUILIBRATION_PATIENCE, halvings: int = EQUILIBRATION_HALVINGS):
    """Relax at γ̇ = 0 until max_i |F_i| < ``tolerance`` in every system,
    over a whole window of ``check_every`` steps.

    The dynamics (3) at γ̇ = 0 is integrated by forward Euler with step
    ``time_step`` (default: the engine's Δt) and each bubble's displacement
    per step capped at ``max_displacement`` mean radii, so that the huge
    overlaps of a lattice start cannot blow up; the cap leaves the force-free
    end state unchanged. Convergence is judged on the largest max|F| of every
    step of a window (reduced on the device), not on a sample: a state that
    cycles between two force states is not at rest at its dips. Where the
    forces stop falling, the damped stage halves the step (up to
    ``halvings`` times, see :class:`Equilibration`); a state that still does
    not settle ends the relaxation early with ``status="limit_cycle"`` and
    ``converged=False``. The shear rate is set to zero and left there.
    Relaxation does not advance the physical time (``sim.time``).
    Returns an :class:`EquilibrationResult`.
    """
    if not (tolerance > 0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance must be a finite number > 0, got {tolerance!r}")
    if not (isinstance(check_every, int) and check_every > 0):
        raise ValueError(f"check_every must be a positive integer, got {check_every!r}")
    sim.set_shear_rate(0.0)
    rule = Equilibration(tolerance, time_step or sim.config.dt, patience=patience, halvings=halvings)
    status = rule.update(rule.window_of(sim, first=True))
    steps = 0
    while status is None and steps < max_steps:
        chunk = min(check_every, max_steps - steps)
        sim.relax(chunk, time_step=rule.time_step, max_displacement=max_displacement)
        steps += chunk
        status = rule.update(rule.window_of(sim))
    status = status or "max_steps"
    return EquilibrationResult(status == "converged", steps, rule.window, status, rule.time_step)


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
