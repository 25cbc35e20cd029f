"""The blow-up guard: a run that has left the model's range stops, with its cause.

An overdamped step that is too long for the stiffness of the contacts does
not fail loudly: positions stay finite because they are wrapped into the
box, while forces, energies and stresses grow without bound. The guard
watches three things on the device, every step, without a host read of its
own (the host reads one small flag where it reads already, at the end of
each ``Simulation.step`` / ``relax`` call):

* ``non-finite``: a force F_i that is not finite (NaN or ±inf);
* ``displacement``: a non-affine move |w_i| Δt past ``max_step`` (a
  fraction of the Verlet skin, ``GuardConfig.max_step_fraction``) at any
  evaluation of a step; past half the skin a contact can open and close
  within one step unseen, and the step is far beyond what the contact
  stiffness allows (relaxation steps, whose moves are capped, are checked
  for non-finite forces only);
* ``overlap``: a contact whose compression ξ_ij = 1 − |r_ij|/(R_i + R_j)
  exceeds ``GuardConfig.max_overlap`` (checked at the end of each call, at
  the state reached).

The first violation is recorded (step, system, bubble, cause, value) and the
engine raises :class:`BlowUpError` with the state rolled back to the start of
the stretch of steps in which it happened, which the guard saw as sound.
"""

from __future__ import annotations

import dataclasses
import math

#: cause codes written by the device (0: nothing tripped)
CAUSES = {1: "non-finite", 2: "displacement", 3: "overlap"}


@dataclasses.dataclass(frozen=True, kw_only=True)
class GuardConfig:
    """Limits of the blow-up guard.

    Attributes:
        enabled: watch the run (True) or not.
        max_overlap: largest contact compression ξ allowed, in (0, 1). A
            lattice start at φ = 2 with the wide distribution has ξ < 0.6;
            law (9) diverges as ξ → 1.
        max_step_fraction: largest non-affine move |w_i| Δt of one
            evaluation, as a fraction of the Verlet skin (of 0.3 ⟨R⟩ where the
            skin is 0), in (0, 1].
    """

    enabled: bool = True
    max_overlap: float = 0.75
    max_step_fraction: float = 0.5

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ValueError(f"guard.enabled must be True or False, got {self.enabled!r}")
        if isinstance(self.max_overlap, bool) or not (0.0 < float(self.max_overlap) < 1.0):
            raise ValueError(f"guard.max_overlap must be in (0, 1), got {self.max_overlap!r}")
        fraction = self.max_step_fraction
        if isinstance(fraction, bool) or not (0.0 < float(fraction) <= 1.0 and math.isfinite(fraction)):
            raise ValueError(f"guard.max_step_fraction must be in (0, 1], got {fraction!r}")


class BlowUpError(RuntimeError):
    """The guard tripped: the run left the range where the model's numbers mean anything.

    Attributes:
        step: the engine's step count (``Simulation.steps_done`` numbering)
            of the step in which it tripped.
        system: the system of the batch (0-based).
        bubble: the bubble of that system (0-based, in the given order).
        cause: "non-finite", "displacement" or "overlap".
        value: the offending value (|F_i|, |w_i| Δt or ξ).
        limit: the limit it passed (nan for "non-finite").
        resumed_from: ``steps_done`` of the state the engine was rolled
            back to (the last state the guard saw as sound).
    """

    def __init__(self, *, step: int, system: int, bubble: int, cause: str, value: float, limit: float,
                 resumed_from: int, hint: str = ""):
        self.step, self.system, self.bubble, self.cause = int(step), int(system), int(bubble), cause
        self.value, self.limit, self.resumed_from = float(value), float(limit), int(resumed_from)
        what = {
            "non-finite": f"force |F| = {self.value:.3g} is not finite",
            "displacement": f"one evaluation moved it by |w| dt = {self.value:.3g} <R> > {self.limit:.3g} <R>",
            "overlap": f"contact compression xi = {self.value:.3g} > {self.limit:.3g}",
        }[cause]
        message = (f"blow-up at step {self.step}, system {self.system}, bubble {self.bubble}: {cause}: {what}"
                   f"; the state is kept at step {self.resumed_from}")
        if hint:
            message += f" ({hint})"
        super().__init__(message)
