"""The adaptive Heun integrator: each system of a batch steps with its own Δt,
set from an error estimate that costs nothing beyond the step.

Heun's predictor is Euler's step, so every Heun step carries a lower-order
solution for free: the difference of the two positions of bubble i,
½|v_i* − v_i| Δt (v at t and at the predicted point r*), estimates the local
error of the Euler step, O(Δt²). With its largest value over a system's
bubbles, e_b, the step is kept where e_b ≤ tol and made again from the same
state otherwise, and the next step is Δt_b · s √(tol / e_b) (the standard
controller of an embedded pair of orders 2 and 1; the kept position is
Heun's, whose error between contact changes is smaller than the one
estimated). A step whose non-affine move passes the guard's limit
(``Simulation.guard_max_step``) at t or at r* is undone too: the guard's
"displacement" test is the controller's here. The step
never exceeds ``EngineConfig.dt``, never grows more than ``grow`` or
shrinks more than ``shrink`` at once, and does not grow across a step in
which a contact number changed: there v jumps (1/n_i, c̄ and ᾱ of law (9)
jump with n), and the estimate measures the jump rather than the smooth
error it is scaled by. A system that would need a step below ``dt_min``
trips the blow-up guard (cause "step size").

``Simulation.step(n)`` with ``integrator="adaptive"`` advances every system
by n·dt of time: the systems' last steps are cut to land on it, so the
observations of a run fall at the same times as with fixed steps of dt. A
system that has arrived waits (Δt_b = 0) for the others; the next stretch
starts from the step the last was cut from. So the steps taken depend on
where the stretches end: the same calls give the same steps (to the last
bit on the CPU, across checkpoints), other calls (another record
interval, sort interval, a batch's chunks) a trajectory that differs
within the tolerance, where fixed steps differ only by the order of sums.

Each attempt: an evaluation at t (forces, contact numbers, velocities); the
box of each system moved by its Δt_b; the predictor; an evaluation at r*;
the error estimate; the controller (per system: keep or undo, the next
Δt_b); the corrector where kept, r restored where not. The host decides the
list's rebuilds (one flag read an evaluation) and reads each system's next
Δt_b once an attempt (to see when all have arrived): steps are launched
eagerly, never captured or made as system blocks.
"""


import functools

import numpy as np
import warp as wp

from .box import box_funcs
from .device import engine_kernel, vec3_type
from .dynamics import dynamics_funcs
from .guard import GUARD_FINITE, trip
from .step import evaluate_with_host_builds

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})

#: the guard's cause code of a step that had to fall below dt_min (guard.CAUSES)
CAUSE_STEP_SIZE = 5
#: the error estimate of a step whose velocities are not finite (it is never kept)
NOT_FINITE = 1e300
#: counts per system: attempts kept, attempts undone, steps in which a contact number changed
KEPT, UNDONE, CONTACTS_CHANGED = 0, 1, 2


@functools.cache
def adaptive_kernels(dtype):
    vec3 = vec3_type(dtype)
    funcs = dynamics_funcs(dtype)
    set_strain = box_funcs(dtype).set_strain
    half = dtype(0.5)

    @engine_kernel()
    def move_boxes(
        shear_rate: wp.array(dtype=wp.float64),
        box_length: wp.array(dtype=wp.float64),
        dt: wp.array(dtype=wp.float64),
        strain: wp.array(dtype=wp.float64),
        offset: wp.array(dtype=wp.float64),
        offset_compute: wp.array(dtype=dtype),
        strain_start: wp.array(dtype=wp.float64),
    ):
        """Each system's box to t + Δt_b: the strain γ̇Δt_b further (kept
        from before in ``strain_start``), the offsets derived from it."""
        b = wp.tid()
        s = strain[b]
        strain_start[b] = s
        set_strain(b, s + shear_rate[b] * dt[b], box_length, strain, offset, offset_compute)

    @engine_kernel()
    def predict(
        velocity: wp.array(dtype=vec3),
        nonaffine: wp.array(dtype=vec3),
        contact_number: wp.array(dtype=wp.int32),
        dt: wp.array(dtype=wp.float64),
        box_length: wp.array(dtype=dtype),
        offset_new: wp.array(dtype=dtype),
        strain: wp.array(dtype=wp.float64),
        strain_at_build: wp.array(dtype=wp.float64),
        displacement: wp.array(dtype=vec3),
        reach: dtype,
        trigger: dtype,
        n_per_system: int,
        positions: wp.array(dtype=vec3),
        positions_start: wp.array(dtype=vec3),
        velocity_start: wp.array(dtype=vec3),
        nonaffine_start: wp.array(dtype=vec3),
        contact_start: wp.array(dtype=wp.int32),
        rebuild: wp.array(dtype=wp.int32),
    ):
        """Heun's predictor with the system's own Δt_b; the state at t kept."""
        i = wp.tid()
        b = i // n_per_system
        p, v, w = positions[i], velocity[i], nonaffine[i]
        positions_start[i] = p
        velocity_start[i] = v
        nonaffine_start[i] = w
        contact_start[i] = contact_number[i]
        predicted, moved = funcs.heun_predictor(p, v, w, dtype(dt[b]), box_length[b], offset_new[b], displacement[i])
        positions[i] = predicted
        # the predicted point is evaluated with the same list: check it too
        if funcs.list_expired(moved, strain[b] - strain_at_build[b], reach, trigger):
            rebuild[0] = 1

    @engine_kernel()
    def estimate(
        velocity_start: wp.array(dtype=vec3),
        positions_start: wp.array(dtype=vec3),
        nonaffine_predicted: wp.array(dtype=vec3),
        contact_start: wp.array(dtype=wp.int32),
        contact_number: wp.array(dtype=wp.int32),
        nonaffine_start: wp.array(dtype=vec3),
        shear_rate: wp.array(dtype=dtype),
        dt: wp.array(dtype=wp.float64),
        max_step: dtype,
        n_per_system: int,
        error: wp.array(dtype=wp.float64),
        changed: wp.array(dtype=wp.int32),
    ):
        """e_b = max_i ½|v_i* − v_i| Δt_b, the Heun − Euler difference (with
        v* taken at the unwrapped predicted height, as the corrector takes
        it), and whether any n_i changed between t and r*. A step whose
        non-affine move |w|Δt_b passes ``max_step`` at t or at r* (the
        guard's limit, guard.py), or whose velocities are not finite, is
        never kept: its estimate is ``NOT_FINITE``."""
        i = wp.tid()
        b = i // n_per_system
        h = dtype(dt[b])
        v0 = velocity_start[i]
        w1 = nonaffine_predicted[i]
        v1 = funcs.velocity(w1, positions_start[i][1] + v0[1] * h, shear_rate[b])
        e = wp.float64(half * wp.length(v1 - v0) * h)
        far = max_step / wp.max(h, dtype(1e-30))
        if not wp.isfinite(e) or wp.length(nonaffine_start[i]) > far or wp.length(w1) > far:
            e = wp.float64(NOT_FINITE)
        if e > error[b]:  # an atomic only where it can raise the maximum
            wp.atomic_max(error, b, e)
        if contact_number[i] != contact_start[i]:
            changed[b] = 1

    @engine_kernel()
    def control(
        error: wp.array(dtype=wp.float64),
        changed: wp.array(dtype=wp.int32),
        dt: wp.array(dtype=wp.float64),
        time_end: wp.float64,
        tolerance: wp.float64,
        dt_min: wp.float64,
        dt_max: wp.float64,
        safety: wp.float64,
        grow: wp.float64,
        shrink: wp.float64,
        rebuilt_at_prediction: int,
        box_length: wp.array(dtype=wp.float64),
        strain_start: wp.array(dtype=wp.float64),
        n_per_system: int,
        time: wp.array(dtype=wp.float64),
        kept: wp.array(dtype=wp.int32),
        dt_next: wp.array(dtype=wp.float64),
        proposed: wp.array(dtype=wp.float64),
        counts: wp.array2d(dtype=wp.int32),
        strain: wp.array(dtype=wp.float64),
        offset: wp.array(dtype=wp.float64),
        offset_compute: wp.array(dtype=dtype),
        rebuild: wp.array(dtype=wp.int32),
        guard: wp.array(dtype=wp.int32),
        guard_value: wp.array(dtype=wp.float64),
    ):
        """Per system: keep the step or undo its box move, and the next Δt_b:
        ``proposed`` as the controller sets it, ``dt_next`` that cut to
        land on ``time_end`` (0 once the system is there, or has failed)."""
        b = wp.tid()
        h = dt[b]
        if h == wp.float64(0.0):
            kept[b] = 1  # waiting: nothing moved
            dt_next[b] = wp.float64(0.0)
            return
        e = error[b]
        # a step cut short to land on time_end may go back to the one it was cut from
        cap = wp.max(wp.float64(1.0), proposed[b] / h)
        factor = wp.max(grow, cap)
        if changed[b] != 0:
            # a jump in v: the estimate scales as Δt, and the step does not grow
            counts[b, CONTACTS_CHANGED] = counts[b, CONTACTS_CHANGED] + 1
            factor = cap
            if e > wp.float64(0.0):
                factor = wp.clamp(safety * tolerance / e, shrink, cap)
        elif e > wp.float64(0.0):
            factor = wp.clamp(safety * wp.sqrt(tolerance / e), shrink, wp.max(grow, cap))
        t = time[b]
        if e <= tolerance:
            kept[b] = 1
            counts[b, KEPT] = counts[b, KEPT] + 1
            t = t + h
            if time_end - t <= wp.float64(1e-12) * wp.max(wp.float64(1.0), wp.abs(time_end)):
                t = time_end  # the last step was cut to land here
            time[b] = t
        else:
            kept[b] = 0
            counts[b, UNDONE] = counts[b, UNDONE] + 1
            set_strain(b, strain_start[b], box_length, strain, offset, offset_compute)
            if rebuilt_at_prediction != 0:
                rebuild[0] = 1  # the list was built at r*, which is undone
            if h * factor < dt_min:
                # the estimate stays above the tolerance down to dt_min: the run has left the model's range
                # numbered as the step of dt it fell in (the guard adds the steps done before)
                trip(b * n_per_system, CAUSE_STEP_SIZE, h * factor, int(t / dt_max) + 1, guard, guard_value)
                dt_next[b] = wp.float64(0.0)
                return
        step = wp.min(h * factor, dt_max)
        proposed[b] = step
        if t >= time_end:
            dt_next[b] = wp.float64(0.0)
        else:
            dt_next[b] = wp.min(step, time_end - t)

    @engine_kernel()
    def correct(
        kept: wp.array(dtype=wp.int32),
        positions_start: wp.array(dtype=vec3),
        velocity_start: wp.array(dtype=vec3),
        nonaffine_start: wp.array(dtype=vec3),
        nonaffine_predicted: wp.array(dtype=vec3),
        shear_rate: wp.array(dtype=dtype),
        dt: wp.array(dtype=wp.float64),
        box_length: wp.array(dtype=dtype),
        offset_new: wp.array(dtype=dtype),
        strain: wp.array(dtype=wp.float64),
        strain_at_build: wp.array(dtype=wp.float64),
        reach: dtype,
        trigger: dtype,
        n_per_system: int,
        positions: wp.array(dtype=vec3),
        displacement: wp.array(dtype=vec3),
        rebuild: wp.array(dtype=wp.int32),
    ):
        """Heun's corrector where the step is kept; the position at t back where not."""
        i = wp.tid()
        b = i // n_per_system
        if kept[b] == 0:
            positions[i] = positions_start[i]
            return
        position, d = funcs.heun_corrector(positions_start[i], velocity_start[i], nonaffine_start[i],
                                           nonaffine_predicted[i], shear_rate[b], dtype(dt[b]), box_length[b],
                                           offset_new[b], displacement[i])
        positions[i] = position
        displacement[i] = d
        if funcs.list_expired(d, strain[b] - strain_at_build[b], reach, trigger):
            rebuild[0] = 1

    @engine_kernel()
    def track_from_prediction(
        velocity_start: wp.array(dtype=vec3),
        nonaffine_start: wp.array(dtype=vec3),
        shear_rate: wp.array(dtype=dtype),
        dt: wp.array(dtype=wp.float64),
        n_per_system: int,
        displacement: wp.array(dtype=vec3),
    ):
        """The list was built at r*: its displacement tracked from there."""
        i = wp.tid()
        b = i // n_per_system
        displacement[i] = funcs.displacement_from_prediction(velocity_start[i], nonaffine_start[i], shear_rate[b],
                                                             dtype(dt[b]))

    return move_boxes, predict, estimate, control, correct, track_from_prediction


class AdaptiveHeun:
    """The driver of ``integrator="adaptive"`` (drivers.py's shape): each
    system's Δt_b and its counts live on the device, across calls.

    Host reads: the list's rebuild flag before each of an attempt's two
    evaluations, and the systems' next Δt_b after it (B floats).

    Watched by the guard even where it is off (``always_watched``): a step
    that would fall below dt_min trips it; on a trip the guard numbers the
    failure with ``step_of`` and restores the controller with ``roll_back``.

    Attributes:
        counts: (B, 3) int, since the engine was built: steps kept, steps
            undone, steps in which a contact number changed.
    """

    always_watched = True

    def __init__(self, sim):
        self.sim = sim
        self._arrays = None

    def _allocate(self):
        sim = self.sim
        d, b, n = sim.device, sim.n_systems, sim.n_total
        a = sim.config.adaptive
        start = a.dt_start if a.dt_start is not None else 0.25 * sim.config.dt
        self._arrays = dict(
            dt=wp.array(np.full(b, min(start, sim.config.dt)), dtype=wp.float64, device=d),
            dt_next=wp.zeros(b, dtype=wp.float64, device=d),
            proposed=wp.zeros(b, dtype=wp.float64, device=d),
            time=wp.zeros(b, dtype=wp.float64, device=d),
            error=wp.zeros(b, dtype=wp.float64, device=d),
            changed=wp.zeros(b, dtype=wp.int32, device=d),
            kept=wp.zeros(b, dtype=wp.int32, device=d),
            counts=wp.zeros((b, 3), dtype=wp.int32, device=d),
            strain_start=wp.zeros(b, dtype=wp.float64, device=d),
            contact_start=wp.zeros(n, dtype=wp.int32, device=d),
        )
        # the step each system would take next, whatever the stretch it ends
        self._step = self._arrays["dt"].numpy().copy()

    @property
    def counts(self) -> np.ndarray:
        if self._arrays is None:
            return np.zeros((self.sim.n_systems, 3), dtype=np.int64)
        return self._arrays["counts"].numpy().astype(np.int64)

    @property
    def time_steps(self) -> np.ndarray:
        """The step each system takes next (B,), τ_d."""
        if self._arrays is None:
            self._allocate()
        return self._step.copy()

    def set_time_steps(self, dt):
        """Each system's next step (B,) (a checkpoint's, to continue a run):
        finite and > 0, at most ``EngineConfig.dt`` (longer ones are cut)."""
        dt = np.asarray(dt, dtype=np.float64)
        b = self.sim.n_systems
        if dt.shape != (b,) or not np.all(np.isfinite(dt) & (dt > 0)):
            raise ValueError(f"adaptive time steps must be ({b},) finite numbers > 0, got {dt!r}")
        if self._arrays is None:
            self._allocate()
        self._step = np.minimum(dt, self.sim.config.dt)

    def roll_back(self):
        """The controller's state (each system's next step, the counts) back
        to the start of the last ``run`` (the guard rolled the state back)."""
        step, counts = self._saved
        self._step = step.copy()
        self._arrays["counts"].assign(counts)

    def step_of(self, system: int) -> int:
        """The step of dt (1-based, within the last ``run``) that ``system``
        was making when it stopped (the guard's numbering)."""
        return int(self._arrays["time"].numpy()[system] / self.sim.config.dt) + 1

    def run(self, n, key):
        """Every system n·Δt further in time (``key``: drivers.py's, its Δt
        the largest step); the observables of ``key`` reduced at the end."""
        sim = self.sim
        if self._arrays is None:
            self._allocate()
        _, duration, _, wanted = key
        a, arr = sim.config.adaptive, self._arrays
        time_end = float(n) * duration
        self._saved = (self._step.copy(), arr["counts"].numpy().copy())
        arr["time"].zero_()
        arr["dt"].assign(np.minimum(self._step, time_end))
        arr["proposed"].assign(self._step)
        while True:
            self.attempt(time_end, a)
            arr["dt"], arr["dt_next"] = arr["dt_next"], arr["dt"]
            if not arr["dt"].numpy().any():
                break
        # the step the controller set last (where a step was cut to land on the end, from the one it was cut from)
        self._step = arr["proposed"].numpy().copy()
        if wanted is not None:
            evaluate_with_host_builds(sim, wanted)

    def attempt(self, time_end, a):
        """One attempt of every system that has not arrived (module docstring)."""
        sim, arr = self.sim, self._arrays
        move_boxes, predict, estimate, control, correct, track_from_prediction = adaptive_kernels(sim.dtype)
        nl, dt, s, b, flags = sim.neighbour_list, sim.dtype, sim.systems, sim.bubbles, sim.flags
        # non-finite forces at t stop the run (guard.py); at r* they are a step too long, undone
        evaluate_with_host_builds(sim, guard=(GUARD_FINITE, 0.0, 1))
        with sim._phase("integrate"):
            wp.launch(move_boxes, dim=sim.n_systems, inputs=[s.shear_rate64, s.box_length64, arr["dt"]],
                      outputs=[s.strain, s.offset64, s.offset, arr["strain_start"]],
                      device=sim.device)
            sim._launch(predict, [b.velocity, b.nonaffine, b.contact_number, arr["dt"], s.box_length, s.offset,
                                  s.strain, nl.strain_at_build, nl.displacement, dt(nl.reach), dt(nl.trigger),
                                  sim.n_per_system],
                        [b.positions, b.positions_start, b.velocity_start, b.nonaffine_start, arr["contact_start"],
                         nl.rebuild])
        rebuilt = evaluate_with_host_builds(sim)
        with sim._phase("integrate"):
            if rebuilt:
                sim._launch(track_from_prediction, [b.velocity_start, b.nonaffine_start, s.shear_rate, arr["dt"],
                                                    sim.n_per_system], [nl.displacement])
            arr["error"].zero_()
            arr["changed"].zero_()
            sim._launch(estimate, [b.velocity_start, b.positions_start, b.nonaffine, arr["contact_start"],
                                   b.contact_number, b.nonaffine_start, s.shear_rate, arr["dt"],
                                   dt(sim.guard_max_step), sim.n_per_system],
                        [arr["error"], arr["changed"]])
            wp.launch(control, dim=sim.n_systems,
                      inputs=[arr["error"], arr["changed"], arr["dt"], wp.float64(time_end), wp.float64(a.tolerance),
                              wp.float64(a.dt_min), wp.float64(sim.config.dt), wp.float64(a.safety),
                              wp.float64(a.grow), wp.float64(a.shrink), int(rebuilt), s.box_length64,
                              arr["strain_start"], sim.n_per_system],
                      outputs=[arr["time"], arr["kept"], arr["dt_next"], arr["proposed"], arr["counts"], s.strain,
                               s.offset64,
                               s.offset, nl.rebuild, flags.guard, flags.guard_value], device=sim.device)
            sim._launch(correct, [arr["kept"], b.positions_start, b.velocity_start, b.nonaffine_start, b.nonaffine,
                                  s.shear_rate, arr["dt"], s.box_length, s.offset, s.strain, nl.strain_at_build,
                                  dt(nl.reach), dt(nl.trigger), sim.n_per_system],
                        [b.positions, nl.displacement, nl.rebuild])
