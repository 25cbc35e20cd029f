"""The quasi-static limit γ̇ → 0: energy minimisation (FIRE) and athermal
quasi-static shear (AQS).

``fire_minimize`` takes every system of a ``Simulation`` to a minimum of its
pair energy Σ E_ij at fixed strain, until max_i |F_i| < ``force_tolerance``:
FIRE (Bitzek et al., PRL 97, 170201, 2006) — damped inertial dynamics of
unit masses, v ← (1 − α) v + α |v| F̂ while the power P = F·v stays
positive, the step Δt grown by ``grow`` (to ``dt_max``) and α shrunk by
``alpha_shrink`` after ``delay`` such steps, and on P ≤ 0 the velocities
zeroed, Δt cut by ``shrink`` and α reset. Each system keeps its own Δt, α
and count; a system that has converged stops moving. The pair forces are
the engine's (the configured law), found by its own evaluation.

``aqs_shear`` alternates a small affine strain step (x_i += Δγ y_i, the
Lees–Edwards offset advanced by Δγ L) with ``fire_minimize``, and records
the observables of each minimum: the stress–strain curve of γ̇ → 0, whose
stress is the contact part alone (the bubbles are at rest). No physical
time passes.

Per-system sums (P, |v|², |F|²) are float64 atomics: on the CPU the result
is the same to the last bit run to run; on a GPU their order, and so the
last bits of each minimum, may change.
"""


import dataclasses
import functools
import math

import numpy as np
import warp as wp

from .box import box_funcs
from .config import finite_positive, require
from .device import engine_kernel, vec3_type
from .dynamics import dynamics_funcs
from .observables import ObservableSet
from .step import evaluate_with_host_builds

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})


@dataclasses.dataclass(frozen=True, kw_only=True)
class FireConfig:
    """FIRE's parameters (Bitzek et al. 2006's defaults; times in τ_d, unit masses).

    Attributes:
        dt_start: the first step (> 0).
        dt_max: the largest step (≥ dt_start).
        grow, shrink: Δt × grow after ``delay`` steps of P > 0 (> 1); × shrink on P ≤ 0 (in (0, 1)).
        alpha_start, alpha_shrink: the mixing α, reset to alpha_start on P ≤ 0 (in (0, 1)) and × alpha_shrink
            after each step past the delay (in (0, 1)).
        delay: steps of P > 0 before Δt may grow (≥ 0).
        max_move: the largest distance a bubble may move in one step (⟨R⟩, > 0): a cap that keeps the
            first steps from a strained state from jumping over contacts.
    """

    dt_start: float = 0.05
    dt_max: float = 0.5
    grow: float = 1.1
    shrink: float = 0.5
    alpha_start: float = 0.1
    alpha_shrink: float = 0.99
    delay: int = 5
    max_move: float = 0.05

    def __post_init__(self):
        require(self, "dt_start", finite_positive(self.dt_start), "a finite number > 0")
        require(self, "dt_max", finite_positive(self.dt_max) and self.dt_max >= self.dt_start, "finite and >= dt_start")
        require(self, "grow", finite_positive(self.grow) and self.grow > 1, "a finite number > 1")
        require(self, "shrink", finite_positive(self.shrink) and self.shrink < 1, "in (0, 1)")
        require(self, "alpha_start", finite_positive(self.alpha_start) and self.alpha_start < 1, "in (0, 1)")
        require(self, "alpha_shrink", finite_positive(self.alpha_shrink) and self.alpha_shrink < 1, "in (0, 1)")
        require(self, "delay", isinstance(self.delay, int) and not isinstance(self.delay, bool) and self.delay >= 0,
                "an integer >= 0")
        require(self, "max_move", finite_positive(self.max_move), "a finite number > 0")


@dataclasses.dataclass(frozen=True)
class FireResult:
    """What ``fire_minimize`` reached, per system (B,): whether
    max_i |F_i| fell below the tolerance, the force then, the steps taken,
    and (laws that depend on contact numbers) the bubbles whose contact
    number at the end differs from the one the last minimisation held
    frozen: where it is not zero, the state is a minimum at those frozen
    numbers and the recount crossed a contact's threshold (its forces at
    the counted numbers are ``max_force``)."""

    converged: np.ndarray
    max_force: np.ndarray
    steps: np.ndarray
    recounted: np.ndarray


@functools.cache
def _fire_kernels(dtype):
    vec3 = vec3_type(dtype)
    box = box_funcs(dtype)
    list_expired = dynamics_funcs(dtype).list_expired
    zero = dtype(0.0)

    @engine_kernel()
    def fire_sums(force: wp.array(dtype=vec3), velocity: wp.array(dtype=vec3), n_per_system: int,
                  sums: wp.array2d(dtype=wp.float64)):
        """Per system: P = Σ F·v, Σ |v|², Σ |F|², max |F_i|."""
        i = wp.tid()
        b = i // n_per_system
        f, v = force[i], velocity[i]
        wp.atomic_add(sums, b, 0, wp.float64(wp.dot(f, v)))
        wp.atomic_add(sums, b, 1, wp.float64(wp.dot(v, v)))
        wp.atomic_add(sums, b, 2, wp.float64(wp.dot(f, f)))
        wp.atomic_max(sums, b, 3, wp.float64(wp.length(f)))

    @engine_kernel()
    def fire_move(force: wp.array(dtype=vec3), n_per_system: int, params: wp.array2d(dtype=dtype), max_move: dtype,
                  box_length: wp.array(dtype=dtype), offset: wp.array(dtype=dtype),
                  strain: wp.array(dtype=wp.float64), strain_at_build: wp.array(dtype=wp.float64),
                  reach: dtype, trigger: dtype,
                  velocity: wp.array(dtype=vec3), positions: wp.array(dtype=vec3),
                  displacement: wp.array(dtype=vec3), rebuild: wp.array(dtype=wp.int32)):
        """One FIRE step of bubble i, its system's (Δt, α, |v|/|F|) in
        ``params[b]``: v mixed towards F̂ (α < 0: v zeroed; a system with
        Δt = 0 stands still), v += F Δt, r += v Δt capped at max_move, and
        the list's expiry tested."""
        i = wp.tid()
        b = i // n_per_system
        dt = params[b, 0]
        if dt == zero:
            return
        f = force[i]
        v = velocity[i]
        a = params[b, 1]
        if a < zero:
            v = vec3(zero, zero, zero)
        else:
            v = (dtype(1.0) - a) * v + a * params[b, 2] * f
        v = v + f * dt
        move = v * dt
        length = wp.length(move)
        if length > max_move:
            move = move * (max_move / length)
        velocity[i] = v
        positions[i] = box.le_wrap(positions[i] + move, box_length[b], offset[b])
        d = displacement[i] + move
        displacement[i] = d
        if list_expired(d, strain[b] - strain_at_build[b], reach, trigger):
            rebuild[0] = 1

    @engine_kernel()
    def affine_step(shift: wp.array(dtype=dtype), n_per_system: int, box_length: wp.array(dtype=dtype),
                    offset: wp.array(dtype=dtype), strain: wp.array(dtype=wp.float64),
                    strain_at_build: wp.array(dtype=wp.float64), displacement: wp.array(dtype=vec3),
                    reach: dtype, trigger: dtype, positions: wp.array(dtype=vec3), rebuild: wp.array(dtype=wp.int32)):
        """x_i += Δγ_b y_i, wrapped with the new offset: the affine part of a
        strain step; the list's expiry tested (the affine drift of pairs is
        its strain term, the non-affine displacement is unchanged)."""
        i = wp.tid()
        b = i // n_per_system
        p = positions[i]
        positions[i] = box.le_wrap(vec3(p[0] + shift[b] * p[1], p[1], p[2]), box_length[b], offset[b])
        if list_expired(displacement[i], strain[b] - strain_at_build[b], reach, trigger):
            rebuild[0] = 1

    return fire_sums, fire_move, affine_step


@functools.cache
def _offset_kernel(dtype):
    set_strain = box_funcs(dtype).set_strain

    @engine_kernel()
    def strain_by(delta: wp.array(dtype=wp.float64), box_length: wp.array(dtype=wp.float64),
                  strain: wp.array(dtype=wp.float64), offset64: wp.array(dtype=wp.float64),
                  offset: wp.array(dtype=dtype)):
        b = wp.tid()
        set_strain(b, strain[b] + delta[b], box_length, strain, offset64, offset)

    return strain_by


def _check_tolerance(force_tolerance, max_steps):
    if not (force_tolerance > 0 and math.isfinite(force_tolerance)):
        raise ValueError(f"force_tolerance must be a finite number > 0, got {force_tolerance!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")


def fire_minimize(sim, *, force_tolerance: float = 1e-6, max_steps: int = 100_000,
                  config: FireConfig | None = None, recounts: int = 50) -> FireResult:
    """Minimise each system's pair energy at its current strain until
    max_i |F_i| < ``force_tolerance`` (F0) or ``max_steps`` FIRE steps
    (module docstring). The shear rate is set to zero and left there; the
    step count and the time do not advance. One host read a step (the
    per-system sums).

    A law whose pair force depends on the contact numbers (law (9), the
    rigorous law) has no energy of which its forces are the gradient: each
    contact that forms or breaks changes c(n) and α(n), and so every force
    of its two bubbles, at once, and FIRE can cycle across such a
    threshold for ever. For these laws the energy is minimised at frozen
    contact numbers (where each pair's force is a function of its overlap
    alone, the gradient of its energy), the contacts counted again, and the
    minimisation repeated from there until the count no longer changes and
    the forces at the counted n are below the tolerance, at most
    ``recounts`` times; ``steps`` counts the FIRE steps of every round."""
    _check_tolerance(force_tolerance, max_steps)
    if isinstance(recounts, bool) or not isinstance(recounts, (int, np.integer)) or recounts < 1:
        raise ValueError(f"recounts must be an integer >= 1, got {recounts!r}")
    config = config or FireConfig()
    sim.set_shear_rate(0.0)
    if not sim.law.needs_contact_numbers:
        return _fire(sim, force_tolerance, max_steps, config, count=True)
    steps = np.zeros(sim.n_systems, dtype=np.int64)
    for _ in range(recounts):
        evaluate_with_host_builds(sim, None)  # n_i at these positions
        frozen = sim.bubbles.contact_number.numpy().copy()
        result = _fire(sim, force_tolerance, max_steps - int(steps.max()), config, count=False)
        steps += result.steps
        evaluate_with_host_builds(sim, None)
        changed = (sim.bubbles.contact_number.numpy() != frozen).reshape(sim.n_systems, -1).sum(axis=1)
        if (not changed.any() and result.converged.all()) or steps.max() >= max_steps:
            break
    max_force = _max_force(sim)
    return FireResult(converged=max_force < force_tolerance, max_force=max_force, steps=steps, recounted=changed)


def _max_force(sim):
    """max_i |F_i| of each system at the last evaluation, (B,)."""
    return np.linalg.norm(sim.forces(), axis=2).max(axis=1)


def _fire(sim, force_tolerance, max_steps, config, count):
    """FIRE steps until every system is below the tolerance or ``max_steps``
    (``count`` False: the contact numbers as they stand, step.evaluate)."""
    dtype, device, n = sim.dtype, sim.device, sim.n_total
    np_dtype = np.float32 if dtype == wp.float32 else np.float64
    fire_sums, fire_move, _ = _fire_kernels(dtype)
    nl = sim.neighbour_list
    velocity = wp.zeros(n, dtype=vec3_type(dtype), device=device)
    sums = wp.zeros((sim.n_systems, 4), dtype=wp.float64, device=device)
    params = wp.zeros((sim.n_systems, 3), dtype=dtype, device=device)  # (Δt, α, |v|/|F|) per system
    dt = np.full(sim.n_systems, config.dt_start)
    alpha = np.full(sim.n_systems, config.alpha_start)
    positive = np.zeros(sim.n_systems, dtype=np.int64)
    steps = np.zeros(sim.n_systems, dtype=np.int64)
    while True:
        evaluate_with_host_builds(sim, None, count=count)
        sums.zero_()
        wp.launch(fire_sums, dim=n, inputs=[sim.bubbles.force, velocity, sim.n_per_system], outputs=[sums],
                  device=device)
        power, v2, f2, max_force = sums.numpy().T
        converged = max_force < force_tolerance
        if converged.all() or steps.max() >= max_steps:
            return FireResult(converged=converged, max_force=max_force.copy(), steps=steps,
                              recounted=np.zeros(sim.n_systems, dtype=np.int64))
        moving = ~converged
        uphill = power <= 0.0
        # P > 0: grow Δt after the delay and shrink α; P <= 0: stop, cut Δt, reset α
        grow = moving & ~uphill & (positive >= config.delay)
        dt = np.where(grow, np.minimum(dt * config.grow, config.dt_max), dt)
        alpha = np.where(grow, alpha * config.alpha_shrink, alpha)
        positive = np.where(uphill, 0, positive + 1)
        dt = np.where(moving & uphill, dt * config.shrink, dt)
        alpha = np.where(uphill, config.alpha_start, alpha)
        mix = np.where(uphill, -1.0, alpha)
        scale = np.sqrt(v2) / np.where(f2 > 0, np.sqrt(f2), 1.0)
        params.assign(np.stack([np.where(moving, dt, 0.0), mix, scale], axis=1).astype(np_dtype))  # one copy
        steps += moving
        wp.launch(fire_move, dim=n,
                  inputs=[sim.bubbles.force, sim.n_per_system, params, dtype(config.max_move),
                          sim.systems.box_length, sim.systems.offset, sim.systems.strain, nl.strain_at_build,
                          dtype(nl.reach), dtype(nl.trigger)],
                  outputs=[velocity, sim.bubbles.positions, nl.displacement, nl.rebuild], device=device)


def affine_strain(sim, strain_step):
    """Shear every system affinely by ``strain_step`` (scalar or (B,)):
    x_i += Δγ y_i, the strain and the Lees–Edwards offset advanced (no
    relaxation; the list's expiry follows the strain as in a step)."""
    delta = sim._per_system("strain_step", strain_step)
    device = sim.device
    np_dtype = np.float32 if sim.dtype == wp.float32 else np.float64
    wp.launch(_offset_kernel(sim.dtype), dim=sim.n_systems,
              inputs=[wp.array(delta, dtype=wp.float64, device=device), sim.systems.box_length64],
              outputs=[sim.systems.strain, sim.systems.offset64, sim.systems.offset], device=device)
    affine, nl = _fire_kernels(sim.dtype)[2], sim.neighbour_list
    wp.launch(affine, dim=sim.n_total,
              inputs=[wp.array(delta.astype(np_dtype), dtype=sim.dtype, device=device), sim.n_per_system,
                      sim.systems.box_length, sim.systems.offset, sim.systems.strain, nl.strain_at_build,
                      nl.displacement, sim.dtype(nl.reach), sim.dtype(nl.trigger)],
              outputs=[sim.bubbles.positions, nl.rebuild], device=device)


def aqs_shear(sim, *, strain: float, strain_step: float = 1e-3, force_tolerance: float = 1e-6,
              max_steps: int = 100_000, config: FireConfig | None = None,
              observables: ObservableSet | None = None) -> dict:
    """Athermal quasi-static shear to ``strain``: each step an affine strain
    of ``strain_step``, then ``fire_minimize`` to ``force_tolerance``; the
    observables of the minimum recorded at strain 0 and after every step
    (the stress is the contact part: the bubbles are at rest, γ̇ = 0).

    Returns a dict of arrays with a leading axis of records T: ``strain``
    (T, B), each observable (T, B, …), and ``fire_steps``, ``converged`` and
    ``recounted`` (T, B) of each minimisation (FireResult). A system whose minimisation reaches
    ``max_steps`` is recorded as it stands, with ``converged`` False."""
    if not (strain > 0 and math.isfinite(strain)):
        raise ValueError(f"strain must be a finite number > 0, got {strain!r}")
    if not (strain_step > 0 and math.isfinite(strain_step)) or strain_step > strain:
        raise ValueError(f"strain_step must be a finite number in (0, strain], got {strain_step!r}")
    _check_tolerance(force_tolerance, max_steps)
    n_steps = int(math.ceil(strain / strain_step - 1e-9))
    records = []
    for k in range(n_steps + 1):
        if k:
            affine_strain(sim, strain_step)
        result = fire_minimize(sim, force_tolerance=force_tolerance, max_steps=max_steps, config=config)
        record = sim.observe(observables)
        record["fire_steps"], record["converged"], record["recounted"] = (result.steps, result.converged,
                                                                          result.recounted)
        records.append(record)
    series = {key: np.stack([r[key] for r in records]) for key in records[0] if key != "time"}
    return series
