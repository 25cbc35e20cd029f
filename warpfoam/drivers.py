"""The step drivers: how a :class:`~warpfoam.simulation.Simulation` makes a
stretch of n steps of one kind.

A kind of step is its key: (integrator, Δt, displacement cap, observables
reduced at every step). The simulation's plan chooses the driver for each
key (``Simulation._driver``):

=================  ======================================================
``SystemBlocks``   Heun steps of systems of up to 2048 bubbles, a block of
                   threads a system, many steps a launch (blocks.py)
``DeviceDecided``  the device decides the list's rebuilds: chunks of up to
                   ``MAX_CHUNK`` steps, replayed from a graph or launched
``ChunkedGraphs``  the host decides: chunks replayed from a graph of one
                   step, cut where the list expires
``Eager``          every kernel of every step launched from Python (the
                   plain path, the reference of the others)
=================  ======================================================

Each says which host reads it makes: a read waits for the device's queue to
drain, which on a GPU costs more than a small system's step. Every driver
makes the same steps as ``Eager`` (bit for bit on the CPU; on a GPU to the
order of floating-point sums): the tests hold them to it.
"""

from __future__ import annotations

import warp as wp

from .blocks import block_step_kernel, block_threads
from .guard import GUARD_ALL, GUARD_OFF
from .step import pack_points, step_launches

#: longest chunk of replayed steps between host checks
MAX_CHUNK = 256
#: most steps of one launch of system blocks (each system stops where its list expires)
MAX_BLOCK_STEPS = 4096
#: the expiry record of a chunk in which no list expired
NEVER = 2**31 - 1


def step_graph(sim, key):
    """The captured graph of one step of kind ``key`` (captured on first
    use; a list that grows clears the graphs, which hold its arrays)."""
    graph = sim._graphs.get(key)
    if graph is None:
        sim._capturing = True
        try:
            with wp.ScopedCapture(device=sim.device) as capture:
                step_launches(sim, *key)
        finally:
            sim._capturing = False
        graph = sim._graphs[key] = capture.graph
    return graph


def replay(sim, key, k):
    """k replays of the graph of one step of kind ``key``."""
    graph = step_graph(sim, key)  # looked up each time: a grown list clears the graphs
    with sim._phase("graph replays"):
        for _ in range(k):
            wp.capture_launch(graph)


def launch(sim, key, k):
    """k steps of kind ``key``, every kernel launched from Python."""
    for _ in range(k):
        step_launches(sim, *key)


class Eager:
    """Every kernel launched from Python. Host reads: the list's rebuild
    flag before every evaluation (twice a Heun step), as ``_refresh_list``
    makes them."""

    def __init__(self, sim):
        self.sim = sim

    def run(self, n, key):
        launch(self.sim, key, n)


class ChunkedGraphs:
    """n steps in chunks, each chunk k replays of a captured graph of one
    step (``replay``); the host decides the rebuilds.

    A chunk holds no list rebuild. Each chunk starts from a fresh or still
    valid list; its steps record on the device the first step at which the
    list expired (``StepFlags.expired_at``, state.py). A clean chunk is kept.
    Otherwise the chunk is undone, replayed (deterministically) up to its
    last sound step, the list rebuilt, and the run goes on from there.

    Host reads: the expiry record after each chunk (one int), and the
    rebuild flag before a chunk where the last one did not say.
    """

    def __init__(self, sim):
        self.sim = sim
        self.lifetime = 32.0  # expected steps between list builds (learnt as the run goes)
        self.list_age = 0

    def forget_list(self):
        """The list in place is no longer the one the learnt age counts from."""
        self.list_age = 0

    def run(self, n, key):
        sim = self.sim
        remaining = n
        expired = None  # known on the host after a chunk (no flag to read then), else None
        while remaining > 0:
            if sim._refresh_list(expired):
                self.list_age = 0
            # aim the chunk at the list's expected remaining life, so that
            # few chunks overrun it (an overrun costs the steps past expiry)
            chunk = int(min(remaining, MAX_CHUNK, max(4, 0.8 * self.lifetime - self.list_age)))
            sim._copy_state(sim._state_arrays(), sim._backup)
            sim.flags.expired_at.fill_(NEVER)
            sim.flags.chunk_step.zero_()
            replay(sim, key, chunk)
            code = int(sim.flags.expired_at.numpy()[0])
            if code == NEVER:
                remaining -= chunk
                self.list_age += chunk
                self.lifetime = max(self.lifetime, self.list_age + 4.0)
                expired = False
                continue
            expired = True
            # the record: 2m for an expiry at the predicted point of step m
            # (steps before m sound), 2m + 1 at the end of step m (m sound)
            sound = code // 2 - 1 + code % 2
            sim._copy_state(sim._backup, sim._state_arrays())
            if sound:
                replay(sim, key, sound)
            remaining -= sound
            self.lifetime = 0.5 * self.lifetime + 0.5 * max(1.0, self.list_age + sound)
            # the device's rebuild flag is already up: the expiry raised it
            if sound == 0 and remaining > 0:
                # the list expired within one step of a fresh build: that step eagerly
                step_launches(sim, *key)
                remaining -= 1
                expired = None  # that step may have rebuilt the list, or expired it again


class DeviceDecided:
    """n steps whose list builds the device decides (``list_rebuilds``): no
    host read within a chunk of up to ``MAX_CHUNK`` steps, replayed from a
    graph where the plan has graphs, else launched.

    Each chunk starts from a backup of the state. A chunk in which a build
    outgrew the list or a cell bin is undone, the room grown, and made again
    from a fresh list: with one thread a bubble a valid list's extent changes
    no result (the same contacts, summed in the same order), so the run is
    the one that would have had the room from the start, to the last bit;
    with several lanes a bubble the lanes' shares of the partners move with
    the list, and the redo agrees to round-off.

    Host reads: the list's and the bins' overflow records after each chunk.
    """

    def __init__(self, sim):
        self.sim = sim

    def run(self, n, key):
        sim = self.sim
        nl = sim.neighbour_list
        make = replay if sim.plan.graphs else launch
        remaining = n
        while remaining > 0:
            chunk = int(min(remaining, MAX_CHUNK))
            sim._copy_state(sim._state_arrays(), sim._backup)
            make(sim, key, chunk)
            if nl.overflowed():
                sim._copy_state(sim._backup, sim._state_arrays())
                nl.grow()  # raises the rebuild flag: the chunk starts from a fresh list
                sim._graphs.clear()  # the graphs hold the old arrays
                sim.launch_counts["chunks_redone"] += 1
                continue
            remaining -= chunk


class SystemBlocks:
    """n Heun steps of every system as system blocks. Each launch runs every
    system up to its own list expiry or its last step (blocks.py); the list
    is then rebuilt and each system goes on from where it stopped. Nothing
    is undone, and a batch's systems never wait for each other's lists.

    Host reads: the systems' steps left after each launch (B ints), and the
    rebuild flag after a launch that ran to its chunk's end.
    """

    def __init__(self, sim):
        self.sim = sim

    def run(self, n, key):
        sim = self.sim
        sim.flags.steps_left.fill_(n)
        left, expired = n, None
        while True:
            fresh = sim._refresh_list(expired)
            chunk = int(min(left, MAX_BLOCK_STEPS))
            self.launch(chunk, key, fresh, n)
            left = int(sim.flags.steps_left.numpy().max())
            if left == 0:
                return
            # a system stopped short of the chunk's end only at an expiry; at
            # the chunk's end, the device's flag says whether the list expired
            expired = None if chunk == MAX_BLOCK_STEPS else True

    def launch(self, k, key, fresh, run_steps):
        """Up to k Heun steps of every system in one launch, each system up
        to its own expiry; no rebuild. ``fresh``: the list was just built
        (every system can then make a step). ``run_steps``: the steps of the
        whole ``run`` (the guard numbers steps from its start)."""
        sim = self.sim
        _, time_step, _, wanted = key
        nl, dt = sim.neighbour_list, sim.dtype
        if sim.bubbles.positions_predicted is None:
            sim.bubbles.positions_predicted = wp.zeros_like(sim.bubbles.positions)
        packed = sim.packed_blocks
        points, points_predicted = sim.bubbles.positions, sim.bubbles.positions_predicted
        if packed:
            points = pack_points(sim)
            points_predicted = sim.bubbles.points_predicted
        sim.flags.system_expired.zero_()
        want_stress = int(wanted is not None and wanted.stress)
        want_energy = int(wanted is not None and wanted.energy)
        kernel = block_step_kernel(dt, sim.law, sim.fast_math, packed, sim.block_rebuilds, sim.config.tuning.block_sums,
                                   sim.config.tuning.dissipative_stress == "forces", sim.plan.tuning.block_warp_totals)
        guard = int(GUARD_ALL if sim.config.guard.enabled else GUARD_OFF)
        systems, bubbles, sums, flags = sim.systems, sim.bubbles, sim.reductions, sim.flags
        with sim._phase("system blocks"):
            wp.launch_tiled(
                kernel, dim=[sim.n_systems], block_dim=block_threads(sim.n_per_system, sim.device),
                inputs=[int(k), int(fresh), dt(time_step), wp.float64(time_step), dt(sim.config.drag),
                        nl.neighbours, nl.neighbour_count, nl.capacity, bubbles.radii, systems.box_length,
                        systems.box_length64, systems.shear_rate, systems.shear_rate64, nl.strain_at_build,
                        sim.n_per_system, dt(nl.reach), dt(nl.trigger), want_stress, want_energy, sums.slots],
                outputs=[bubbles.positions, systems.strain, systems.offset64, systems.offset, nl.displacement,
                         bubbles.positions_predicted, bubbles.contact_number, bubbles.force, bubbles.velocity_start,
                         bubbles.nonaffine_start, bubbles.nonaffine, bubbles.velocity, sums.pair_sums, sums.diss_sums,
                         nl.rebuild, flags.system_expired, flags.steps_left,
                         flags.every_partner_steps, points, points_predicted, dt(nl.skin), nl.overflow,
                         nl.build_count, guard, dt(sim.guard_max_step / time_step),
                         flags.step_count, int(run_steps), flags.guard, flags.guard_value],
                device=sim.device)
        sim.launch_counts["heun_system_blocks"] += 1
