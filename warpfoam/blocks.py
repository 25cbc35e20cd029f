"""Many Heun steps of small systems in one launch: a block of threads per system.

A system of a few hundred bubbles gives a GPU too little work per kernel: a
step of separate kernels, even replayed from a CUDA graph, costs the latency
of some ten launches and of the dependent loads in each. Here one block of
threads owns one system and runs whole steps, ``steps`` of them per launch,
with a block barrier between the phases of a step:

    contacts at r → forces, w0, v0 (+ contact stress, energy), predicted
    r* = r + v0 Δt → dissipative stress at r and contacts at r* (one walk of
    the list) → forces at r*, corrected r' → the box advanced to t + Δt

Each bubble's arithmetic is the same ``@wp.func`` as in the per-step kernels
(forces.py, observables.py, dynamics.py), in the same order, so a run gives
the same trajectory bit for bit on the CPU (where a block is one thread that
loops over its system's bubbles) and to round-off on a GPU. A batch of B
systems is B blocks of one launch.

Each system runs its own count of steps (``steps_left``). With
``rebuilds`` (``Tuning.block_rebuilds``, on GPUs by default) a block
rebuilds its system's list where it expires, all-pairs (the same list as the
host's), and goes on; it stops only where a list outgrows its capacity.
Without, a system stops by itself where its list expires, in the state of
its last sound step. Either way it writes back how many steps it has left:
systems of a batch progress independently, and nothing is ever undone. The
caller rebuilds (or grows) the list and launches again until no system has
steps left (simulation.py).

A list expires at the end of a step (the next step needs a new one) or at a
step's predicted point. The latter stops a system before that step, except
in the first step after a fresh build: there, stopping would never make
progress, and the predicted point is evaluated over every other bubble of
the system instead (``neighbour_funcs(every_partner=True)``), which finds the
same contacts in the same order as any valid list, so the step is that of
the plain path to the last bit.

Only what a step of the benchmark needs is here: the Heun integrator and the
stress and energy sums; anything else runs on the per-step kernels.
"""


import functools
from types import SimpleNamespace

import warp as wp

from .box import strain_offset
from .device import engine_kernel, mat33_type, vec3_type
from .dynamics import dynamics_funcs
from .guard import guard_funcs
from .neighbours import all_pairs_func
from .forces import WARP, lane_sum_f64, neighbour_funcs, share_func, sum_funcs, totals_funcs
from .observables import dissipative_funcs
from .walk import gather_funcs

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})

#: most threads a system's block gets (bubbles beyond take turns)
BLOCK_THREADS_MAX = 256


@wp.func_native("WP_TILE_SYNC();")
def block_sync():
    """Barrier of the block: every thread's writes before it are seen by all
    after it (__syncthreads on CUDA; nothing to do for a one-thread CPU block)."""
    ...


@functools.cache
def warp_sum_funcs(dtype):
    """The per-system sums of system blocks (forces.sum_funcs) reduced over
    each warp first: every thread of the warp calls, with zeros for a
    bubble it does not keep, and the warp's first thread adds the warp's
    total in float64, one atomic per warp and entry instead of one per
    bubble (4864 float64 atomics a step for a system of 256 otherwise)."""
    mat33 = mat33_type(dtype)
    pair_share = share_func(dtype)

    @wp.func
    def warp_add(sums: wp.array3d(dtype=wp.float64), b: int, slot: int, entry: int, value: dtype, thread: int):
        total = lane_sum_f64(pair_share(value), thread, WARP)
        if thread % WARP == 0:
            wp.atomic_add(sums, b, slot, entry, total)

    @wp.func
    def add_pair_sums_warp(pair_sums: wp.array3d(dtype=wp.float64), b: int, slot: int, want_stress: int,
                           want_energy: int, stress: mat33, energy: dtype, thread: int):
        if want_stress != 0:
            for a in range(3):
                for c in range(3):
                    warp_add(pair_sums, b, slot, 3 * a + c, stress[a, c], thread)
        if want_energy != 0:
            warp_add(pair_sums, b, slot, 9, energy, thread)

    @wp.func
    def add_stress_sums_warp(sums: wp.array3d(dtype=wp.float64), b: int, slot: int, stress: mat33, thread: int):
        for a in range(3):
            for c in range(3):
                warp_add(sums, b, slot, 3 * a + c, stress[a, c], thread)

    return SimpleNamespace(add_pair_sums=add_pair_sums_warp, add_stress_sums=add_stress_sums_warp,
                           add_totals=totals_funcs(dtype).add_totals)


@wp.func
def round_bubble(first: int, local: int, n_per_system: int, lane: int):
    """(bubble, whether this thread keeps its results) of a group's bubble
    ``local`` of its system: groups past the end compute the system's last
    bubble again and keep nothing, and only lane 0 of a group writes."""
    return first + wp.min(local, n_per_system - 1), local < n_per_system and lane == 0


def block_threads(n_per_system: int, device) -> int:
    """Threads of a system's block: one a bubble, for the system rounded up
    to whole warps, at most ``BLOCK_THREADS_MAX`` (a CPU block is one thread
    unless ``wp.config.enable_cpu_blocks`` is set)."""
    if device.is_cpu and not wp.config.enable_cpu_blocks:
        return 1
    return min(BLOCK_THREADS_MAX, -(-n_per_system // 32) * 32)


@functools.cache
def pack_kernel(dtype):
    """``pack_points``: (x, y, z, R) points from positions and radii, for the
    packed gathers of system blocks."""
    vec3 = vec3_type(dtype)
    point = gather_funcs(dtype, True).point

    @engine_kernel()
    def pack_points(positions: wp.array(dtype=vec3), radii: wp.array(dtype=dtype), points: wp.array(dtype=point)):
        i = wp.tid()
        p = positions[i]
        points[i] = point(p[0], p[1], p[2], radii[i])

    return pack_points


@functools.cache
def block_step_kernel(dtype, law, fast=False, packed=False, rebuilds=False, warp_sums=False,
                      dissipative_in_forces=False, totals=False):
    """The system-block kernel for ``law`` in ``dtype``, one thread a bubble;
    ``fast``: fast math (device.engine_kernel); ``packed``: the
    neighbour walks gather (x, y, z, R) points (``points``,
    ``points_predicted``, kept beside the positions) instead of positions and
    radii apart. Unpacked, ``points`` and ``points_predicted`` are the
    position arrays themselves. ``rebuilds``: where a system's list
    expires, its block rebuilds it (every other bubble of the system tested,
    neighbours.all_pairs_func) and goes on, instead of stopping for the
    host to rebuild; it stops only where the list overflows its capacity.
    ``warp_sums``: the per-system sums are added over each warp before the
    atomics (``warp_sum_funcs``; in blocks of at least a warp).
    ``dissipative_in_forces``: the dissipative stress at r from the moments
    of the force walk at r (forces.py, ``dissipative_term``); the walk after
    the predicted point then counts contacts only (and is skipped for a law
    that counts them in its force walk). ``totals`` (with ``warp_sums``):
    the force walk's entries in one transposed butterfly
    (``Tuning.block_warp_totals``)."""
    vec3 = vec3_type(dtype)
    point = gather_funcs(dtype, packed).point
    mat33 = mat33_type(dtype)
    loops = neighbour_funcs(dtype, law, packed=packed, full_rounds=False)
    every = neighbour_funcs(dtype, law, every_partner=True, packed=packed, full_rounds=False)
    bubble_contacts, bubble_forces = loops.bubble_contacts, loops.bubble_forces
    settled_contacts, dissipative_term = loops.settled_contacts, loops.dissipative_term
    count_here = loops.count_here
    sums = sum_funcs(dtype)
    add_pair_sums, add_stress_sums = sums.add_pair_sums, sums.add_stress_sums
    diss = dissipative_funcs(dtype, packed)
    bubble_dissipative, dissipative_and_contacts = diss.bubble_dissipative, diss.bubble_dissipative_and_contacts
    dyn = dynamics_funcs(dtype)
    list_expired, heun_predictor, heun_corrector = dyn.list_expired, dyn.heun_predictor, dyn.heun_corrector
    drag_velocity, velocity_of = dyn.drag_velocity, dyn.velocity
    by_warps = warp_sum_funcs(dtype)
    all_pairs_list = all_pairs_func(dtype)
    check_bubble = guard_funcs(dtype).check_bubble
    zero3 = vec3(dtype(0.0), dtype(0.0), dtype(0.0))
    # the walks are those of the per-step kernels, whose threads can split a
    # bubble's partners (forces.py): here one thread walks them all
    lanes = 1
    # the dissipative stress from a walk of its own (after every w0 is known)
    walk_dissipative = not dissipative_in_forces
    diss_flag = 1 if dissipative_in_forces else 0

    @engine_kernel(fast)
    def heun_system_blocks(
        steps: int,
        fresh: int,
        dt: dtype,
        dt64: wp.float64,
        drag: dtype,
        neighbours: wp.array2d(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        capacity: int,
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        box_length64: wp.array(dtype=wp.float64),
        shear_rate: wp.array(dtype=dtype),
        shear_rate64: wp.array(dtype=wp.float64),
        strain_at_build: wp.array(dtype=wp.float64),
        n_per_system: int,
        reach: dtype,
        trigger: dtype,
        want_stress: int,
        want_energy: int,
        slots: int,
        positions: wp.array(dtype=vec3),
        strain: wp.array(dtype=wp.float64),
        offset64: wp.array(dtype=wp.float64),
        offset: wp.array(dtype=dtype),
        displacement: wp.array(dtype=vec3),
        positions_predicted: wp.array(dtype=vec3),
        contact_number: wp.array(dtype=wp.int32),
        force: wp.array(dtype=vec3),
        velocity_start: wp.array(dtype=vec3),
        nonaffine_start: wp.array(dtype=vec3),
        nonaffine: wp.array(dtype=vec3),
        velocity: wp.array(dtype=vec3),
        pair_sums: wp.array3d(dtype=wp.float64),
        diss_sums: wp.array3d(dtype=wp.float64),
        rebuild: wp.array(dtype=wp.int32),
        system_expired: wp.array(dtype=wp.int32),
        steps_left: wp.array(dtype=wp.int32),
        every_partner_steps: wp.array(dtype=wp.int32),
        points: wp.array(dtype=point),
        points_predicted: wp.array(dtype=point),
        skin: dtype,
        overflow: wp.array(dtype=wp.int32),
        build_count: wp.array(dtype=wp.int32),
        guard_mode: int,
        guard_speed: dtype,
        step_count: wp.array(dtype=wp.int32),
        run_steps: int,
        guard: wp.array(dtype=wp.int32),
        guard_value: wp.array(dtype=wp.float64),
    ):
        # system_expired[b] holds the code of the system's last expiry (0
        # none): 2m at the predicted point of step m (from 1), 2m + 1 at its
        # end, -1 where a list rebuilt in the block outgrew its capacity
        b, t = wp.tid()
        # the block's threads take the system's bubbles in turn; every thread
        # runs the same rounds, as the barriers need
        lane = t % lanes
        groups = wp.block_dim() // lanes
        group = t // lanes
        rounds = (n_per_system + groups - 1) // groups
        # per-system sums over whole warps first where the block has them
        # (not in a one-thread CPU block); warp w of round k adds to slot
        # (w + k · warps) mod slots
        by_warp = wp.static(warp_sums) and wp.block_dim() >= WARP
        warps = wp.block_dim() // WARP
        first = b * n_per_system
        L = box_length[b]
        rate = shear_rate[b]
        todo = steps_left[b]
        done = int(0)
        fresh_now = bool(fresh != 0)  # the list was built for the step about to be made
        restart = bool(False)  # the list did not cover the predicted point of the step begun
        while done < steps and done < todo:
            # read after a barrier: every thread of the block sees the same flag
            if system_expired[b] % 2 == 1 or restart:
                if wp.static(not rebuilds):
                    break
                # every thread has read the flag before any thread changes it
                block_sync()
                # the system's list, rebuilt here at r (as the host would)
                for k in range(rounds):
                    i, keep = round_bubble(first, group + k * groups, n_per_system, lane)
                    if keep:
                        found = all_pairs_list(i, first, first + n_per_system, positions, radii, L, offset[b],
                                               skin, capacity, neighbours)
                        neighbour_count[i] = wp.min(found, capacity)
                        displacement[i] = zero3
                        if found > capacity:
                            wp.atomic_max(overflow, 0, found)
                            system_expired[b] = -1
                block_sync()
                if system_expired[b] < 0:
                    break  # more partners than the list holds: the host grows it
                block_sync()  # every thread has read the flag
                if t == 0:
                    system_expired[b] = 0
                    strain_at_build[b] = strain[b]
                    wp.atomic_add(build_count, 0, 1)
                fresh_now = True
                restart = False
                block_sync()
            off = offset[b]
            strain_new = strain[b] + shear_rate64[b] * dt64
            offset64_new = strain_offset(strain_new, box_length64[b])
            off_new = dtype(offset64_new)
            since_build = strain_new - strain_at_build[b]
            if want_stress != 0 or want_energy != 0:
                for k in range(t, slots * 10, wp.block_dim()):
                    pair_sums[b, k // 10, k % 10] = wp.float64(0.0)
            if want_stress != 0:
                for k in range(t, slots * 9, wp.block_dim()):
                    diss_sums[b, k // 9, k % 9] = wp.float64(0.0)
            # contacts at r
            if wp.static(not count_here):
                for k in range(rounds):
                    i, keep = round_bubble(first, group + k * groups, n_per_system, lane)
                    n = bubble_contacts(i, lane, lanes, neighbours, neighbour_count, capacity, points, radii, L, off)
                    if keep:
                        contact_number[i] = n
            block_sync()
            # forces at r: w0, v0 and the pair sums; the predicted point (it
            # needs only this bubble's v0), and whether the list covers it
            for k in range(rounds):
                i, keep = round_bubble(first, group + k * groups, n_per_system, lane)
                f, n, energy, stress, sum_d, sum_dd = bubble_forces(i, lane, lanes, neighbours, neighbour_count,
                                                                    capacity, points, radii, L, off, contact_number,
                                                                    want_stress, want_energy)
                diss = mat33()
                if keep:
                    n = settled_contacts(i, n, contact_number)
                    w0 = drag_velocity(f, n, drag)
                    # this system's steps of the run so far: run_steps - todo, then done
                    check_bubble(i, positions[i], f, w0, guard_mode, guard_speed, step_count,
                                 run_steps - todo + done + 1, guard, guard_value)
                    nonaffine_start[i] = w0
                    v0 = velocity_of(w0, positions[i][1], rate)
                    velocity_start[i] = v0
                    if wp.static(dissipative_in_forces):
                        if want_stress != 0:
                            diss = dissipative_term(sum_d, sum_dd, w0, rate, drag)
                            if not by_warp:
                                add_stress_sums(diss_sums, b, (i - first) % slots, diss)
                    if not by_warp:
                        add_pair_sums(pair_sums, b, (i - first) % slots, want_stress, want_energy, stress, energy)
                    predicted, d_predicted = heun_predictor(positions[i], v0, w0, dt, L, off_new, displacement[i])
                    positions_predicted[i] = predicted
                    if wp.static(packed):
                        points_predicted[i] = point(predicted[0], predicted[1], predicted[2], radii[i])
                    # the predicted point is evaluated with the same list: check it too
                    if list_expired(d_predicted, since_build, reach, trigger):
                        if wp.static(not rebuilds):
                            rebuild[0] = 1
                        system_expired[b] = 2 * (done + 1)
                if by_warp:
                    if not keep:
                        stress, energy = mat33(), dtype(0.0)
                    if wp.static(totals):
                        by_warps.add_totals(pair_sums, diss_sums, b, (t // WARP + k * warps) % slots, keep, True,
                                            want_stress, want_energy, wp.static(diss_flag) * want_stress, stress,
                                            energy, diss, t)
                    else:
                        by_warps.add_pair_sums(pair_sums, b, (t // WARP + k * warps) % slots, want_stress,
                                                want_energy, stress, energy, t)
                        if wp.static(dissipative_in_forces):
                            if want_stress != 0:
                                by_warps.add_stress_sums(diss_sums, b, (t // WARP + k * warps) % slots, diss, t)
            block_sync()
            uncovered = system_expired[b] == 2 * (done + 1)
            if uncovered and not fresh_now:
                # the list does not cover this step: rebuild and begin it
                # again, or stop before it for the host to rebuild
                restart = True
                if wp.static(rebuilds):
                    block_sync()  # every thread has read the flag
                    continue
                break
            if uncovered and t == 0:
                every_partner_steps[b] = every_partner_steps[b] + 1
            # dissipative stress at r (needs every w0; unless the force walk at r
            # gave it) and contacts at r* (over every partner where the list does
            # not reach): one walk of the list where both are wanted from it
            if wp.static(walk_dissipative or not count_here):
                for k in range(rounds):
                    i, keep = round_bubble(first, group + k * groups, n_per_system, lane)
                    stress, n = mat33(), int(0)
                    fused = False
                    if wp.static(walk_dissipative and not count_here):
                        fused = want_stress != 0 and not uncovered
                    if fused:
                        stress, n = dissipative_and_contacts(i, lane, lanes, neighbours, neighbour_count, capacity,
                                                             points, points_predicted, radii, L, off, off_new, rate,
                                                             nonaffine_start, drag)
                    else:
                        if wp.static(walk_dissipative):
                            if want_stress != 0:
                                stress = bubble_dissipative(i, lane, lanes, neighbours, neighbour_count, capacity,
                                                            points, radii, L, off, rate, nonaffine_start, drag)
                        if wp.static(not count_here):
                            if uncovered:
                                n = every.bubble_contacts(i, lane, lanes, neighbours, neighbour_count, n_per_system,
                                                          points_predicted, radii, L, off_new)
                            else:
                                n = bubble_contacts(i, lane, lanes, neighbours, neighbour_count, capacity,
                                                    points_predicted, radii, L, off_new)
                    if keep:
                        if wp.static(walk_dissipative):
                            if want_stress != 0 and not by_warp:
                                add_stress_sums(diss_sums, b, (i - first) % slots, stress)
                        if wp.static(not count_here):
                            contact_number[i] = n
                    if wp.static(walk_dissipative):
                        if want_stress != 0 and by_warp:
                            if not keep:
                                stress = mat33()
                            by_warps.add_stress_sums(diss_sums, b, (t // WARP + k * warps) % slots, stress, t)
            # for every law: the flag read above must be read by all threads
            # before any thread can raise it again at the end of this step
            block_sync()
            # forces at r*, and the corrector (it reads r of its own bubble only)
            for k in range(rounds):
                i, keep = round_bubble(first, group + k * groups, n_per_system, lane)
                f, n, energy, stress, sum_d, sum_dd = vec3(), int(0), dtype(0.0), mat33(), vec3(), vec3()
                if uncovered:
                    f, n, energy, stress, sum_d, sum_dd = every.bubble_forces(
                        i, lane, lanes, neighbours, neighbour_count, n_per_system, points_predicted, radii, L,
                        off_new, contact_number, 0, 0)
                else:
                    f, n, energy, stress, sum_d, sum_dd = bubble_forces(i, lane, lanes, neighbours, neighbour_count,
                                                                        capacity, points_predicted, radii, L,
                                                                        off_new, contact_number, 0, 0)
                if keep:
                    n = settled_contacts(i, n, contact_number)
                    w1 = drag_velocity(f, n, drag)
                    check_bubble(i, positions_predicted[i], f, w1, guard_mode, guard_speed, step_count,
                                 run_steps - todo + done + 1, guard, guard_value)
                    force[i] = f
                    nonaffine[i] = w1
                    velocity[i] = velocity_of(w1, positions_predicted[i][1], rate)
                    position, d = heun_corrector(positions[i], velocity_start[i], nonaffine_start[i], w1, rate, dt,
                                                 L, off_new, displacement[i])
                    positions[i] = position
                    if wp.static(packed):
                        points[i] = point(position[0], position[1], position[2], radii[i])
                    displacement[i] = d
                    if list_expired(d, since_build, reach, trigger):
                        if wp.static(not rebuilds):
                            rebuild[0] = 1
                        system_expired[b] = 2 * (done + 1) + 1
            block_sync()
            if t == 0:
                strain[b] = strain_new
                offset64[b] = offset64_new
                offset[b] = off_new
            done += 1
            fresh_now = False
            block_sync()
        block_sync()  # every thread has read steps_left[b]
        if t == 0:
            steps_left[b] = todo - done
            if wp.static(rebuilds):
                # the host rebuilds only a list left expired at the end of the
                # last step (an even code there is a list still valid at r) or
                # one that outgrew its capacity
                code = system_expired[b]
                if code < 0 or code % 2 == 1:
                    rebuild[0] = 1

    return heun_system_blocks
