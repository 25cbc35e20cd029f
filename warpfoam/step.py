"""One step of the engine as a list of launches, and the evaluation it is
made of: contacts, forces and velocities at the current positions, and the
observables when asked for.

``step_launches`` is the step: evaluate at t, move the box to t + Δt,
integrate (Euler; Heun's predictor, a second evaluation at r*, the
corrector), or, where the plan folds the Heun step into its force walks,
the two evaluations alone. The drivers (drivers.py) make stretches of these
steps (eagerly, replayed from graphs, or with the device deciding the
list's rebuilds); system blocks (blocks.py) make the same step in one
kernel. Each function takes the ``Simulation`` whose arrays (state.py) it
launches on.
"""

from __future__ import annotations

import functools

import warp as wp

from . import box as _box
from .blocks import pack_kernel
from .dynamics import dynamics_kernels
from .forces import count_kernel, force_kernel
from .guard import GUARD_ALL, GUARD_FINITE, GUARD_OFF
from .observables import ObservableSet, bubble_sums_kernel, dissipative_kernel


def evaluate(sim, wanted: ObservableSet | None, heun: int = 0, time_step: float = 0.0,
             on_build=None, guard=(GUARD_OFF, 0.0, 0), count: bool = True) -> bool:
    """Contacts, forces and velocities at the current positions and offset;
    observables too when ``wanted`` is given. True if the list was rebuilt
    (None where the device decides).

    ``heun`` (``folds_heun``): the evaluation makes its half of a Heun
    step of ``time_step`` in its force walk: 1, at t, the box moved to
    t + Δt between the contacts and the force walk, which predicts r*
    into ``positions_predicted``; 2, at r* (those positions), the
    corrector into ``positions``.

    ``on_build(guard)`` (where the device decides the rebuilds): launches
    what must follow a build made at these positions, guarded by
    ``guard`` (``NeighbourList.launch_decided_build``'s ``then``).

    ``guard`` = (mode, max |w|, step offset): what the force walk checks
    (guard.py; off outside steps) and the number of the step it belongs
    to, the device's step count plus the offset (1 before the box moves
    to t + Δt, 0 after).

    ``count`` False (a law that needs contact numbers, ``wanted`` None):
    the count walk is skipped and the force walk, over every list entry,
    takes n_i as the last count left them (quasistatic.py: a minimisation
    at frozen contact numbers)."""
    nl, dt, law, tuning = sim.neighbour_list, sim.dtype, sim.law, sim.plan.tuning
    systems, bubbles, sums, flags = sim.systems, sim.bubbles, sim.reductions, sim.flags
    packed = sim.packed_steps
    at = bubbles.positions_predicted if heun == 2 else bubbles.positions
    if heun == 2:
        # a list built at r*: its tracking restarts from r* (from v, w of t, still in place)
        on_build = functools.partial(restart_tracking, sim, nonaffine_start=bubbles.nonaffine,
                                     velocity_start=bubbles.velocity, time_step=time_step)
    if sim.device_rebuilds:
        with sim._phase("neighbours"):
            nl.launch_decided_build(at, bubbles.radii, systems.box_length, systems.offset, systems.strain,
                                    conditional=conditional_nodes(sim), then=on_build)
        rebuilt = None  # known on the device only
    else:
        rebuilt = sim._refresh_list()
    # at r* of a step whose walks integrate, the walk at t has written the points
    if packed and heun == 2:
        points = bubbles.points_predicted
    else:
        points = pack_points(sim) if packed else at
    common = [nl.neighbours, nl.neighbour_count, nl.capacity, points, bubbles.radii,
              systems.box_length, systems.offset, sim.n_per_system]
    want_stress = wanted is not None and wanted.stress
    want_energy = wanted is not None and wanted.energy
    # the dissipative stress from the force walk's own sums (forces.py)
    in_forces = want_stress and tuning.dissipative_stress == "forces"
    # the force walk visits the contacts the count walk found (one lane a bubble)
    masked = tuning.contact_masks and sim.lanes == 1 and law.needs_contact_numbers and count
    # the count walk adds the moments of the dissipative stress for the force walk
    moments = tuning.moments_in_count and masked and in_forces
    if not count and (wanted is not None or heun):
        raise ValueError("an evaluation at frozen contact numbers observes nothing and makes no Heun step")
    if law.needs_contact_numbers and count:
        with sim._phase("contacts"):
            # the count walk zeroes the sums the force walk adds to
            sim._launch_partners(count_kernel(dt, law, sim.lanes, sim.fast_math, packed, masked, moments),
                                 common + [int(want_stress or want_energy), int(in_forces)],
                                 [bubbles.contact_number, bubbles.contact_mask, sums.pair_sums, sums.diss_sums,
                                  bubbles.moment_d, bubbles.moment_dd])
    if heun == 1:
        # the box moves to t + Δt: the walk at t takes the offset of t from offset_start
        with sim._phase("integrate"):
            advance_box(sim, time_step)
        common[6] = systems.offset_start
    with sim._phase("forces"):
        if not law.needs_contact_numbers:  # no count walk zeroed the sums
            if want_stress or want_energy:
                sums.pair_sums.zero_()
            if in_forces:
                sums.diss_sums.zero_()
        kernel = force_kernel(dt, law, sim.lanes, sim.sum_block, sim.fast_math, packed, in_forces,
                              tuning.warp_totals, with_sums=want_stress or want_energy or not tuning.bare_walks,
                              heun=heun, masked=masked, with_energy=want_energy or not tuning.bare_walks,
                              moments=moments)
        # the walk's part of a Heun step (heun 1, 2); untouched otherwise
        moved = {1: bubbles.positions_predicted, 2: bubbles.positions}.get(heun, bubbles.positions)
        moved_points = bubbles.points_predicted if packed else moved
        motion = [dt(time_step), systems.offset, systems.strain, nl.strain_at_build, dt(nl.reach), dt(nl.trigger),
                  flags.chunk_step, bubbles.contact_mask, bubbles.moment_d, bubbles.moment_dd]
        mode, max_speed, step_offset = guard if sim.config.guard.enabled else (GUARD_OFF, 0.0, 0)
        checks = [int(mode), dt(max_speed), flags.step_count, int(step_offset)]
        sim._launch_partners(kernel, common + [systems.shear_rate, dt(sim.config.drag), int(want_stress),
                                               int(want_energy), sums.slots] + motion + checks,
                             [bubbles.contact_number, bubbles.force, bubbles.nonaffine, bubbles.velocity,
                              sums.pair_sums, sums.diss_sums, moved, moved_points, nl.displacement, nl.rebuild,
                              flags.expired_at, flags.guard, flags.guard_value],
                             sim.sum_block)
    if wanted is None:
        return rebuilt
    with sim._phase("observables"):
        if wanted.stress and not in_forces:
            dissipative(sim, points, systems.offset, bubbles.nonaffine, packed)
        if wanted.needs_bubble_pass:
            sums.bubble_sums.zero_()
            if wanted.histogram:
                sums.histogram.zero_()
            sim._launch(bubble_sums_kernel(dt),
                        [bubbles.contact_number, bubbles.force, bubbles.nonaffine, dt(sim.config.drag),
                         sim.n_per_system, int(wanted.contacts), int(wanted.histogram), int(wanted.max_force),
                         int(wanted.dissipation), sums.slots],
                        [sums.bubble_sums, sums.histogram])
    return rebuilt


def evaluate_with_host_builds(sim, wanted=None, **kwargs):
    """``step.evaluate`` with the host deciding the list's rebuild first (one
    flag read): where the plan has the device decide, a build that outgrew
    the list would otherwise go unseen outside the drivers' chunks. True if
    the list was rebuilt."""
    if sim.device_rebuilds:
        rebuilt = sim._refresh_list()
        evaluate(sim, wanted, **kwargs)
        return rebuilt
    return bool(evaluate(sim, wanted, **kwargs))


def pack_points(sim):
    """(x, y, z, R) of every bubble, packed from the positions and radii
    for the packed gathers (``Tuning.packed_gathers``)."""
    points = sim.bubbles.points
    sim._launch(pack_kernel(sim.dtype), [sim.bubbles.positions, sim.bubbles.radii], [points])
    return points


def dissipative(sim, positions, offset, nonaffine, packed):
    """The dissipative stress at ``positions`` and ``offset`` with the
    non-affine velocities ``nonaffine``, into the per-system sums, from a
    walk of its own (observables.dissipative_kernel)."""
    nl, dt = sim.neighbour_list, sim.dtype
    kernel = dissipative_kernel(dt, sim.lanes, sim.sum_block, sim.fast_math, packed)
    sim.reductions.diss_sums.zero_()
    sim._launch_partners(kernel, [nl.neighbours, nl.neighbour_count, nl.capacity, positions, sim.bubbles.radii,
                                  sim.systems.box_length, offset, sim.systems.shear_rate, nonaffine,
                                  dt(sim.config.drag), sim.n_per_system, sim.reductions.slots],
                         [sim.reductions.diss_sums], sim.sum_block)


def advance_box(sim, time_step):
    """The box to t + Δt: strain and offsets (box.advance_box)."""
    s = sim.systems
    _box.advance_box(s.shear_rate64, s.box_length64, time_step, s.strain, s.offset64, s.offset, sim.flags.chunk_step,
                     s.offset_start, sim.flags.step_count)


def folds_heun(sim, integrator: str, max_displacement: float, wanted: ObservableSet | None) -> bool:
    """Whether a Heun step is made by its two force walks alone
    (``ExecutionPlan.fold_heun``; ``evaluate``'s ``heun``): where the
    plan folds (the device decides the rebuilds, one lane walks a
    bubble), the step displaces freely, and the stress, if wanted, comes
    from the force walk."""
    return (sim.plan.fold_heun and integrator == "heun" and max_displacement == 0.0
            and (wanted is None or not wanted.stress or sim.config.tuning.dissipative_stress == "forces"))


def step_launches(sim, integrator: str, time_step: float, max_displacement: float = 0.0,
                  wanted: ObservableSet | None = None):
    """The launches of one step: evaluate at t, move the box to t + Δt, integrate."""
    # relaxation caps its moves: only non-finite forces trip the guard there
    mode = GUARD_FINITE if max_displacement > 0.0 else GUARD_ALL
    max_speed = sim.guard_max_step / time_step
    if folds_heun(sim, integrator, max_displacement, wanted):
        evaluate(sim, wanted, heun=1, time_step=time_step, guard=(mode, max_speed, 0))
        evaluate(sim, None, heun=2, time_step=time_step, guard=(mode, max_speed, 0))
        return
    dt, nl = sim.dtype(time_step), sim.neighbour_list
    systems, bubbles = sim.systems, sim.bubbles
    euler_update, heun_predict, heun_correct, _ = dynamics_kernels(sim.dtype)
    tracking = [systems.strain, nl.strain_at_build]
    limits = [sim.dtype(nl.reach), sim.dtype(nl.trigger), sim.n_per_system, sim.flags.chunk_step]
    expiry = [nl.rebuild, sim.flags.expired_at]
    evaluate(sim, wanted, guard=(mode, max_speed, 1))
    with sim._phase("integrate"):
        advance_box(sim, time_step)
        if integrator == "euler":
            sim._launch(euler_update, [bubbles.velocity, dt, sim.dtype(max_displacement), systems.box_length,
                                       systems.offset, systems.shear_rate] + tracking + limits + [bubbles.force],
                        [bubbles.positions, nl.displacement] + expiry + [sim.flags.window_max_force])
        else:
            sim._launch(heun_predict, [bubbles.velocity, bubbles.nonaffine, dt, systems.box_length, systems.offset]
                        + tracking + [nl.displacement] + limits,
                        [bubbles.positions, bubbles.positions_start, bubbles.velocity_start, bubbles.nonaffine_start]
                        + expiry)
    if integrator != "euler":
        # rebuilt at the predicted point: track the move from there (where
        # the device decides, with the build it makes there)
        restart = functools.partial(restart_tracking, sim, nonaffine_start=bubbles.nonaffine_start,
                                    velocity_start=bubbles.velocity_start, time_step=time_step)
        if evaluate(sim, None, on_build=restart, guard=(mode, max_speed, 0)):
            restart(nl._always)
        with sim._phase("integrate"):
            sim._launch(heun_correct, [bubbles.positions_start, bubbles.velocity_start, bubbles.nonaffine_start,
                                       bubbles.nonaffine, systems.shear_rate, dt, systems.box_length, systems.offset]
                        + tracking + limits, [bubbles.positions, nl.displacement] + expiry)


def restart_tracking(sim, guard, *, nonaffine_start, velocity_start, time_step):
    """The displacement tracked from the predicted point of a Heun step
    whose list was built there (``guard[0]`` up)."""
    restart = dynamics_kernels(sim.dtype)[3]
    sim._launch(restart, [guard, nonaffine_start, velocity_start, sim.systems.shear_rate, sim.dtype(time_step),
                          sim.n_per_system], [sim.neighbour_list.displacement])


def conditional_nodes(sim) -> bool:
    """Whether the device's build decisions go into conditional graph
    nodes (while a CUDA graph is captured; ``Tuning.conditional_builds``)."""
    return (sim._capturing and sim.device.is_cuda and sim.plan.tuning.conditional_builds
            and wp.is_conditional_graph_supported())  # CUDA 12.4+; else the guarded launches
