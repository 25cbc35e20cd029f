"""The blow-up guard: a run that has left the model's range stops, with its cause.

An overdamped step that is too long for the stiffness of the contacts does
not fail loudly: positions stay finite because they are wrapped into the
box, while forces, energies and stresses grow without bound. The guard
watches these on the device, every step, without a host read of its
own (the host reads one small flag where it reads already, at the end of
each ``Simulation.step`` / ``relax`` call):

* ``non-finite``: a position r_i or force F_i that is not finite (NaN or ±inf);
* ``displacement``: a non-affine move |w_i| Δt past ``max_step`` (0.3 ⟨R⟩,
  the default Verlet skin, times ``GuardConfig.max_step_fraction``, 1 by
  default; the same whatever skin the engine uses, since the skin is a speed
  setting) at any evaluation of a step. A stable overdamped step
  moves a bubble by a small part of its overlaps (at most 0.075 ⟨R⟩ measured
  over φ = 0.6–0.95, γ̇τ_d = 1e-5–10 at Δt = min(0.02, 0.05/γ̇τ_d),
  docs/engine.md); a step that moves one by a skin's width is far past the
  stiffness of its contacts, and the steps after it run away. Relaxation
  steps, whose moves are capped, are checked for non-finite forces only;
* ``step size`` (the adaptive integrator, adaptive.py): a system whose
  error estimate would need a step below ``AdaptiveConfig.dt_min``; there
  a move past ``max_step`` is not a trip but a step undone and shortened;
* ``overlap``: a contact whose compression ξ_ij = 1 − |r_ij|/(R_i + R_j)
  exceeds ``GuardConfig.max_overlap`` (by default the law's limit), checked at the end of each call at the
  state reached, over the Verlet list as it stands (one walk, no rebuild). A
  pair the list does not hold was farther apart than contact plus skin at
  the list's build, and can have closed since by at most ~1.9 skins (0.9 while
  the list was valid, 2 max_step in the last move): ξ > 0.75 then needs
  R_i + R_j < 0.76, two of the smallest bubbles; such a pair is found at the
  next call's end, once the list has been rebuilt.

One violation is recorded (step, system, bubble, cause, value: the first to
reach the record; on a GPU, or among the systems of one launch of system
blocks, not necessarily the earliest step) and the engine raises :class:`BlowUpError` with the state rolled back to the start of
the stretch of steps in which it happened, which the guard saw as sound.
"""


import dataclasses
import functools
import math
from types import SimpleNamespace

import warp as wp

from .box import box_funcs
from .device import engine_kernel, vec3_type

#: cause codes written by the device (0: nothing tripped): 1 a force that is not finite,
#: 4 a position that is not finite, 5 an adaptive step that had to fall below its least (adaptive.py)
CAUSES = {1: "non-finite", 2: "displacement", 3: "overlap", 4: "non-finite", 5: "step size"}


@dataclasses.dataclass(frozen=True, kw_only=True)
class GuardConfig:
    """Limits of the blow-up guard.

    Attributes:
        enabled: watch the run (True) or not.
        max_overlap: largest contact compression ξ allowed, in (0, 1), or
            None (the default) for the law's own (``law.guard_overlap``:
            0.75 for law (9), which diverges as ξ → 1; none for Durian's
            bounded law). A lattice start at φ = 2 with the wide
            distribution has ξ < 0.6.
        max_step_fraction: largest non-affine move |w_i| Δt of one
            evaluation, as a fraction of 0.3 ⟨R⟩ (the default Verlet skin,
            whatever skin the engine uses), in (0, 1];
            ``Simulation.guard_max_step`` gives it in ⟨R⟩.
    """

    enabled: bool = True
    max_overlap: float | None = None
    max_step_fraction: float = 1.0

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ValueError(f"guard.enabled must be True or False, got {self.enabled!r}")
        if self.max_overlap is not None and (isinstance(self.max_overlap, bool)
                                             or not isinstance(self.max_overlap, (int, float))
                                             or not 0.0 < self.max_overlap < 1.0):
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
        cause: "non-finite", "displacement", "overlap" or "step size".
        value: the offending value (|F_i| for "non-finite", |w_i| Δt, ξ,
            or the step an adaptive system would have needed, τ_d).
        limit: the limit it passed (nan for "non-finite").
        resumed_from: ``steps_done`` of the state the engine was rolled
            back to (the last state the guard saw as sound).
        detail: for "non-finite", "force" or "position".
    """

    def __init__(self, *, step: int, system: int, bubble: int, cause: str, value: float, limit: float,
                 resumed_from: int, hint: str = "", detail: str = ""):
        self.step, self.system, self.bubble, self.cause = int(step), int(system), int(bubble), cause
        self.value, self.limit, self.resumed_from = float(value), float(limit), int(resumed_from)
        self.detail, self.hint = detail, hint
        what = {
            "non-finite": ("its position is not finite" if detail == "position"
                           else f"its force is not finite (|F| = {self.value:.3g})"),
            "displacement": f"one evaluation moved it by |w| dt = {self.value:.3g} <R> > {self.limit:.3g} <R>",
            "overlap": f"contact compression xi = {self.value:.3g} > {self.limit:.3g}",
            "step size": (f"its error estimate needs an adaptive step of {self.value:.3g} tau_d < dt_min = "
                          f"{self.limit:.3g} tau_d"),
        }[cause]
        message = (f"blow-up at step {self.step}, system {self.system}, bubble {self.bubble}: {cause}: {what}"
                   f"; the state is kept at step {self.resumed_from}")
        if hint:
            message += f" ({hint})"
        super().__init__(message)


# --- the device side --------------------------------------------------------

#: guard modes passed to the walks: off, non-finite forces only (relaxation,
#: whose moves are capped), non-finite forces and the non-affine move
GUARD_OFF, GUARD_FINITE, GUARD_ALL = 0, 1, 2


@wp.func
def trip(i: int, cause: int, value: wp.float64, step: int, guard: wp.array(dtype=wp.int32),
         guard_value: wp.array(dtype=wp.float64)):
    """Record a violation: the first to reach the record keeps it (once it is
    taken no thread adds to the count, which so cannot wrap)."""
    if guard[0] == 0 and wp.atomic_add(guard, 0, 1) == 0:
        guard[1] = step
        guard[2] = i
        guard[3] = cause
        guard_value[0] = value


@functools.cache
def guard_funcs(dtype):
    """``check_bubble``: the per-step test of one bubble after its force walk."""
    vec3 = vec3_type(dtype)

    @wp.func
    def check_bubble(i: int, p: vec3, f: vec3, w: vec3, mode: int, max_speed: dtype,
                     step_count: wp.array(dtype=wp.int32),
                     step_offset: int, guard: wp.array(dtype=wp.int32), guard_value: wp.array(dtype=wp.float64)):
        """Bubble i at ``p`` with force ``f`` and non-affine velocity ``w`` at
        an evaluation of step ``step_count[0] + step_offset`` of the stretch
        being made (1-based; the host adds the steps done before it): non-finite r_i or
        F_i (mode ≥ 1; a NaN position touches nothing, so its force is 0), or
        |w| above ``max_speed`` = max_step / Δt (mode 2). A few compares
        unless it trips."""
        if mode != GUARD_OFF:
            # one scalar test: a NaN or inf anywhere makes the sum of squares so
            # (as does |F| > 1e19 in float32, a blow-up as well)
            if not wp.isfinite(wp.dot(f, f) + wp.dot(p, p)):
                cause = int(1)
                if not wp.isfinite(wp.dot(p, p)):
                    cause = 4
                trip(i, cause, wp.float64(wp.length(f)), step_count[0] + step_offset, guard, guard_value)
            elif mode == GUARD_ALL and wp.dot(w, w) > max_speed * max_speed:
                trip(i, 2, wp.float64(wp.length(w)), step_count[0] + step_offset, guard, guard_value)

    return SimpleNamespace(check_bubble=check_bubble)


@functools.cache
def overlap_kernel(dtype):
    """``overlap_guard``: trips where a listed pair's compression ξ passes
    ``max_overlap`` (one thread a bubble over its Verlet list, as built)."""
    vec3 = vec3_type(dtype)
    box = box_funcs(dtype)
    one = dtype(1.0)

    @engine_kernel()
    def overlap_guard(
        neighbours: wp.array2d(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        positions: wp.array(dtype=vec3),
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        offset: wp.array(dtype=dtype),
        n_per_system: int,
        max_overlap: dtype,
        step: int,
        guard: wp.array(dtype=wp.int32),
        guard_value: wp.array(dtype=wp.float64),
    ):
        i = wp.tid()
        b = i // n_per_system
        p = positions[i]
        radius_i = radii[i]
        L, off = box_length[b], offset[b]
        for m in range(wp.min(neighbour_count[i], neighbours.shape[1])):
            j = neighbours[i, m]
            d = box.le_min_image(p - positions[j], L, off)
            s = radius_i + radii[j]
            deepest = s * (one - max_overlap)  # |r_ij| below this: ξ past the limit
            if wp.dot(d, d) < deepest * deepest:
                trip(i, 3, wp.float64((s - wp.length(d)) / s), step, guard, guard_value)

    return overlap_guard


@functools.cache
def state_copy_kernel(dtype):
    """``copy_state``: the arrays of ``Simulation._state_arrays`` copied in one
    launch (the guard backs the state up before every stretch of steps: one
    launch instead of one copy an array, which on a GPU cost more than a
    small system's step)."""
    vec3 = vec3_type(dtype)

    @engine_kernel()
    def copy_state(
        positions: wp.array(dtype=vec3), strain: wp.array(dtype=wp.float64), offset64: wp.array(dtype=wp.float64),
        offset: wp.array(dtype=dtype), displacement: wp.array(dtype=vec3),
        strain_at_build: wp.array(dtype=wp.float64), build_count: wp.array(dtype=wp.int32),
        step_count: wp.array(dtype=wp.int32), guard: wp.array(dtype=wp.int32), guard_value: wp.array(dtype=wp.float64),
        window: wp.array(dtype=wp.float64),
        positions_out: wp.array(dtype=vec3), strain_out: wp.array(dtype=wp.float64),
        offset64_out: wp.array(dtype=wp.float64), offset_out: wp.array(dtype=dtype),
        displacement_out: wp.array(dtype=vec3), strain_at_build_out: wp.array(dtype=wp.float64),
        build_count_out: wp.array(dtype=wp.int32), step_count_out: wp.array(dtype=wp.int32),
        guard_out: wp.array(dtype=wp.int32), guard_value_out: wp.array(dtype=wp.float64),
        window_out: wp.array(dtype=wp.float64),
    ):
        i = wp.tid()
        if i < positions.shape[0]:
            positions_out[i] = positions[i]
            displacement_out[i] = displacement[i]
        if i < strain.shape[0]:
            strain_out[i] = strain[i]
            offset64_out[i] = offset64[i]
            offset_out[i] = offset[i]
            strain_at_build_out[i] = strain_at_build[i]
            window_out[i] = window[i]
        if i < build_count.shape[0]:
            build_count_out[i] = build_count[i]
        if i < step_count.shape[0]:
            step_count_out[i] = step_count[i]
        if i < guard.shape[0]:
            guard_out[i] = guard[i]
        if i < guard_value.shape[0]:
            guard_value_out[i] = guard_value[i]

    return copy_state


def guarded_run(sim, n, key):
    """``Simulation._run_steps`` watched by the guard: the state is backed up before
    (device copies), the contacts' compression tested after (one walk of
    the list as it stands), and the guard's record read once (one host
    read). Where it tripped, the state goes back to the backup and
    :class:`BlowUpError` is raised; the neighbour list is rebuilt at the
    next evaluation, and ``forces()``, ``velocities()`` and
    ``contact_numbers()`` hold the failed stretch's values until then."""
    # a driver whose own failures trip the guard is watched even with the guard off
    # (adaptive.AdaptiveHeun: a step below dt_min); it numbers its steps and restores its own state
    driver = sim._driver(key)
    if not (sim.config.guard.enabled or getattr(driver, "always_watched", False)):
        sim._run_steps(n, key)
        return
    if sim._guard_backup is None:
        sim._guard_backup = [wp.empty_like(a) for a in sim._state_arrays()]
    sim.flags.step_count.zero_()  # steps of this stretch (the host adds steps_done: no wrap)
    sim._copy_state(sim._state_arrays(), sim._guard_backup)
    sim._run_steps(n, key)
    nl = sim.neighbour_list
    with sim._phase("observables"):
        if sim.config.guard.enabled and sim.guard_max_overlap is not None:
            wp.launch(overlap_kernel(sim.dtype), dim=sim.n_total,
                      inputs=[nl.neighbours, nl.neighbour_count, sim.bubbles.positions, sim.bubbles.radii,
                              sim.systems.box_length, sim.systems.offset, sim.n_per_system,
                              sim.dtype(sim.guard_max_overlap), n],
                      outputs=[sim.flags.guard, sim.flags.guard_value], device=sim.device)
        record = sim.flags.guard.numpy().copy()  # a view of the array on the CPU
    if record[0] == 0:
        return
    value = float(sim.flags.guard_value.numpy()[0])
    sim._copy_state(sim._guard_backup, sim._state_arrays())
    sim.flags.guard.zero_()
    # the list in place was built in the failed stretch: the next evaluation rebuilds
    sim.neighbour_list.rebuild.fill_(1)
    sim._chunked.forget_list()
    _, step, index, code = (int(v) for v in record)
    if hasattr(driver, "roll_back"):  # its steps are not steps of dt: the step of dt the system was making
        step = driver.step_of(index // sim.n_per_system)
        driver.roll_back()
    step += sim.steps_done
    user = int(sim.bubble_order.host()[index]) if not sim.bubble_order.identity else index
    cause = CAUSES[code]
    limit = {"non-finite": math.nan, "displacement": sim.guard_max_step,
             "overlap": sim.guard_max_overlap, "step size": sim.config.adaptive.dt_min}[cause]
    if cause == "displacement":
        value *= key[1]  # |w| → |w| Δt
    hint = {"non-finite": "the time step is too long for the contact law, or the state was already broken",
            "displacement": "shorten the time step (dt) or lower the shear rate",
            "overlap": "bubbles have passed through each other: shorten the time step or lower the gas "
                       "fraction",
            "step size": "loosen adaptive.tolerance or lower adaptive.dt_min; a state that needs such steps "
                         "is likely already broken"}[cause]
    raise BlowUpError(step=step, system=user // sim.n_per_system, bubble=user % sim.n_per_system,
                      cause=cause, value=value, limit=limit, resumed_from=sim.steps_done, hint=hint,
                      detail={1: "force", 4: "position"}.get(code, ""))
