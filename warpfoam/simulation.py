"""The engine: B systems of N bubbles advanced by the same launches.

Layout: every per-bubble array is flat, bubble ``i`` of system ``b`` at
index ``b·N + i``; per-system arrays (box length, offset, shear rate, strain)
have shape (B,). A step is a readable list of launches (``_step_launches``);
how a stretch of steps is made (graphs, system blocks, who decides the
list's rebuilds) is a driver's (drivers.py), and which driver, lanes, list
and so on the engine uses is decided once, by its plan (plan.py).
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections import Counter
from collections.abc import Sequence

import numpy as np
import warp as wp

from . import box as _box
from .blocks import pack_kernel
from .config import EngineConfig, SystemSpec
from .construction import fcc_system, size_distribution, validate_radii
from .device import resolve_device, resolve_precision, vec3_type
from .drivers import NEVER, ChunkedGraphs, DeviceDecided, Eager, SystemBlocks
from .dynamics import dynamics_kernels
from .forces import count_kernel, force_kernel, launch_partners
from .guard import CAUSES, GUARD_ALL, GUARD_FINITE, GUARD_OFF, BlowUpError, overlap_kernel, state_copy_kernel
from .neighbours import NeighbourList
from .observables import (HISTOGRAM_BINS, SUMS, ObservableSet, bubble_sums_kernel, combine_slots, derive,
                          dissipative_kernel)
from .ordering import BubbleOrder, to_storage, to_user
from .plan import SKIN_AUTO, ExecutionPlan, resolve_plan

#: least partial sums per system for the observables (see forces.py)
REDUCTION_SLOTS = 64


def _check_steps(n):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"number of steps must be an integer >= 0, got {n!r}")


class Simulation:
    """B independent systems of N bubbles.

    Build from :class:`SystemSpec` s with :meth:`from_specs`, or from explicit
    arrays with the constructor.

    Args:
        positions: (B, N, 3) or (N, 3) bubble centres, in mean radii.
        radii: (B, N) or (N,) bubble radii (> 0).
        box_length: (B,) or scalar cube sides L.
        config: an :class:`EngineConfig`.
        shear_rate: (B,) or scalar γ̇ in 1/τ_d.
        strain: (B,) or scalar initial strain γ̇t (sets the offset L·frac(γ)).
    """

    def __init__(self, positions, radii, box_length, config: EngineConfig | None = None, *,
                 shear_rate=0.0, strain=0.0):
        self.config = config or EngineConfig()
        self.device = resolve_device(self.config.device)
        self.dtype = resolve_precision(self.config.precision)
        self.law = self.config.law
        positions = np.asarray(positions, dtype=np.float64)
        if positions.ndim == 2:
            positions = positions[None]
        radii = np.asarray(radii, dtype=np.float64)
        if radii.ndim == 1:
            radii = radii[None]
        if positions.ndim != 3 or positions.shape[2] != 3 or radii.shape != positions.shape[:2]:
            raise ValueError(f"positions must be (B, N, 3) and radii (B, N); got {positions.shape} and {radii.shape}")
        validate_radii(radii.ravel())
        self.n_systems, self.n_per_system = radii.shape
        self.n_total = self.n_systems * self.n_per_system
        box_length = self._per_system("box_length", box_length)
        if not np.all(np.isfinite(box_length) & (box_length > 0)):
            raise ValueError(f"box_length must be finite and > 0, got {box_length}")
        self.box_length_host = box_length
        # every "auto" decided, once (plan.py); lanes, skin and the rest read it
        self.plan: ExecutionPlan = resolve_plan(self.config, self.device, n_systems=self.n_systems,
                                                n_per_system=self.n_per_system, box_lengths=box_length,
                                                radius_max=float(radii.max()))
        plan = self.plan
        _box.check_minimum_image(box_length, radii.max(axis=1), self.skin)
        if not np.all(np.isfinite(positions)):
            raise ValueError("positions must be finite")
        strain = self._per_system("strain", strain)
        offset = box_length * (strain - np.floor(strain))
        wrapped = np.stack([_box.np_le_wrap(positions[b], box_length[b], offset[b]) for b in range(self.n_systems)])

        d, vec3 = self.device, vec3_type(self.dtype)
        np_dtype = np.float32 if self.dtype == wp.float32 else np.float64
        self.positions = wp.array(wrapped.reshape(-1, 3).astype(np_dtype), dtype=vec3, device=d)
        self.radii = wp.array(radii.ravel().astype(np_dtype), dtype=self.dtype, device=d)
        self.box_length64 = wp.array(box_length, dtype=wp.float64, device=d)
        self.box_length = wp.array(box_length.astype(np_dtype), dtype=self.dtype, device=d)
        self.strain = wp.array(strain, dtype=wp.float64, device=d)
        self.offset64 = wp.array(offset, dtype=wp.float64, device=d)
        self.offset = wp.array(offset.astype(np_dtype), dtype=self.dtype, device=d)
        self._offset_start = wp.zeros_like(self.offset)  # the offset at the start of the step being made
        self.shear_rate64 = wp.zeros(self.n_systems, dtype=wp.float64, device=d)
        self.shear_rate = wp.zeros(self.n_systems, dtype=self.dtype, device=d)
        self.set_shear_rate(shear_rate)
        self.steps_done = 0
        self.time = 0.0
        self.specs = None
        self.profiler = None  # a Profiler to time the phases of each step
        self.launch_counts = Counter()  # launches per kernel, to see what a run computes

        n = self.n_total
        self.contact_number = wp.zeros(n, dtype=wp.int32, device=d)
        self._contact_mask = wp.zeros(n, dtype=wp.uint32, device=d)  # the count walk's contacts (Tuning.contact_masks)
        # the count walk's moments of the dissipative stress (Tuning.moments_in_count):
        # where a masked count walk may run, else placeholders
        moments = n if self.lanes == 1 and self.law.needs_contact_numbers else 1
        self._moment_d = wp.zeros(moments, dtype=vec3, device=d)
        self._moment_dd = wp.zeros(moments, dtype=vec3, device=d)
        self.force = wp.zeros(n, dtype=vec3, device=d)
        self.nonaffine = wp.zeros(n, dtype=vec3, device=d)
        self.velocity = wp.zeros(n, dtype=vec3, device=d)
        self.positions_start = wp.zeros(n, dtype=vec3, device=d)
        self.velocity_start = wp.zeros(n, dtype=vec3, device=d)
        self.nonaffine_start = wp.zeros(n, dtype=vec3, device=d)
        self._graphs = {}  # step key -> captured graph of one step (drivers.step_graph)
        self._capturing = False
        self._expired_at = wp.full(1, NEVER, dtype=wp.int32, device=d)
        self._system_expired = wp.zeros(self.n_systems, dtype=wp.int32, device=d)
        self._steps_left = wp.zeros(self.n_systems, dtype=wp.int32, device=d)
        # steps of system blocks whose predicted point was evaluated over every partner
        self.every_partner_steps = wp.zeros(self.n_systems, dtype=wp.int32, device=d)
        # r* of a Heun step whose force walks integrate (_fold_heun), or of
        # system blocks (allocated on their first use)
        self._positions_predicted = None
        # (x, y, z, R) of every bubble, for packed gathers (allocated here, not
        # where a graph may be being captured)
        self._points = self._points_predicted = None
        if self.packed_steps or self.packed_blocks:
            self._points = wp.zeros(n, dtype=wp.types.vector(4, self.dtype), device=d)
            self._points_predicted = wp.zeros_like(self._points)
            # the float32 gathers load a point in one 128-bit load (loads._LOAD_VEC4F)
            assert all(a.ptr % 16 == 0 and a.is_contiguous for a in (self._points, self._points_predicted))
        self._chunk_step = wp.zeros(1, dtype=wp.int32, device=d)
        # the blow-up guard (guard.py): [violations, step, bubble, cause] and the
        # value; the steps made, counted on the device for its step numbers
        self._guard = wp.zeros(4, dtype=wp.int32, device=d)
        self._guard_value = wp.zeros(1, dtype=wp.float64, device=d)
        self._step_count = wp.zeros(1, dtype=wp.int32, device=d)
        # the largest |F_i| of each system over the relaxation steps since the last read (relax_window)
        self._window_max_force = wp.zeros(self.n_systems, dtype=wp.float64, device=d)
        self.neighbour_list = NeighbourList(
            n_systems=self.n_systems, n_per_system=self.n_per_system, dtype=self.dtype, device=d,
            box_lengths=box_length, radius_max=float(radii.max()), skin=self.skin,
            method=plan.list_build, layout=plan.list_layout, device_decides=self.device_rebuilds,
            grid_subdivision=plan.tuning.grid_subdivision, condition_on_rebuild=plan.tuning.condition_on_rebuild,
        )
        assert self.neighbour_list.method == plan.list_build
        if self.device_rebuilds:
            self._positions_predicted = wp.zeros_like(self.positions)  # not where a graph is captured
        self._backup = [wp.empty_like(a) for a in self._state_arrays()]
        self._guard_backup = [wp.empty_like(a) for a in self._state_arrays()] if self.config.guard.enabled else None
        # a non-affine move of one evaluation past this trips the guard (⟨R⟩): a
        # fraction of the default skin whatever the skin (a speed setting) is
        self.guard_max_step = self.config.guard.max_step_fraction * SKIN_AUTO
        # and a contact compression past this (None: not checked)
        overlap = self.config.guard.max_overlap
        self.guard_max_overlap = getattr(self.law, "guard_overlap", None) if overlap is None else overlap
        self.bubble_order = BubbleOrder(n_systems=self.n_systems, n_per_system=self.n_per_system, dtype=self.dtype,
                                        device=d)
        # enough partial sums that at most ~256 bubbles share one address
        self.slots = min(self.n_per_system, max(REDUCTION_SLOTS, self.n_per_system // 256))
        shape = (self.n_systems, self.slots)
        self._pair_sums = wp.zeros(shape + (10,), dtype=wp.float64, device=d)  # contact stress (9), energy
        self._diss_sums = wp.zeros(shape + (9,), dtype=wp.float64, device=d)
        self._sums = wp.zeros(shape + (len(SUMS),), dtype=wp.float64, device=d)
        self._histogram = wp.zeros(shape + (HISTOGRAM_BINS,), dtype=wp.int32, device=d)
        # how stretches of steps are made (drivers.py; ``_driver`` picks one per kind of step)
        self._eager, self._chunked, self._blocks = Eager(self), ChunkedGraphs(self), SystemBlocks(self)
        self._decided = DeviceDecided(self)

    # --- construction ---------------------------------------------------

    # the plan's decisions, as the engine reads them
    lanes = property(lambda self: self.plan.lanes, doc="threads per bubble in the per-step neighbour loops")
    sum_block = property(lambda self: self.plan.sum_block, doc="block of the warp-summed launches (0: none)")
    fast_math = property(lambda self: self.plan.fast_math, doc="the neighbour loops use CUDA's fast math")
    skin = property(lambda self: self.plan.skin, doc="the Verlet skin (<R>)")
    packed_steps = property(lambda self: self.plan.packed_steps, doc="the per-step kernels gather packed points")
    packed_blocks = property(lambda self: self.plan.packed_blocks, doc="system blocks gather packed points")
    device_rebuilds = property(lambda self: self.plan.list_rebuilds == "device",
                               doc="the device decides the list's rebuilds")
    block_rebuilds = property(lambda self: self.plan.block_rebuilds, doc="system blocks rebuild expired lists")
    sort_interval = property(lambda self: self.plan.sort_interval, doc="steps between sorts by cell (0: never)")

    @classmethod
    def from_specs(cls, specs: SystemSpec | Sequence[SystemSpec], config: EngineConfig | None = None):
        """Systems on FCC lattices, one per spec (all with the same N)."""
        if isinstance(specs, SystemSpec):
            specs = [specs]
        specs = list(specs)
        if not specs:
            raise ValueError("need at least one SystemSpec")
        sizes = {s.n_bubbles for s in specs}
        if len(sizes) != 1:
            raise ValueError(f"all systems of a batch need the same n_bubbles, got {sorted(sizes)}")
        built = [fcc_system(s.n_bubbles, s.gas_fraction, size_distribution(s.distribution), s.seed) for s in specs]
        sim = cls(np.stack([b[0] for b in built]), np.stack([b[1] for b in built]),
                  np.array([b[2] for b in built]), config, shear_rate=[s.shear_rate for s in specs])
        sim.specs = tuple(specs)
        return sim

    def _per_system(self, name, value):
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(self.n_systems, float(arr))
        if arr.shape != (self.n_systems,):
            raise ValueError(f"{name} must be a scalar or have shape ({self.n_systems},), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite, got {arr}")
        return arr.copy()

    def set_shear_rate(self, shear_rate):
        """Set γ̇ (scalar or (B,)) for the following steps."""
        rate = self._per_system("shear_rate", shear_rate)
        self.shear_rate64.assign(rate)
        self.shear_rate.assign(rate.astype(np.float32 if self.dtype == wp.float32 else np.float64))
        self.shear_rate_host = rate

    # --- the step -------------------------------------------------------

    def _launch(self, kernel, inputs, outputs):
        wp.launch(kernel, dim=self.n_total, inputs=inputs, outputs=outputs, device=self.device)
        self.launch_counts[kernel.key.rsplit("__", 1)[-1]] += 1

    def _launch_partners(self, kernel, inputs, outputs, sum_block=0, name=None):
        """A neighbour loop: ``self.lanes`` threads per bubble (counted under
        ``name``, by default the kernel's)."""
        launch_partners(kernel, self.n_total, self.lanes, inputs, outputs, self.device, sum_block)
        self.launch_counts[name or kernel.key.rsplit("__", 1)[-1]] += 1

    def _phase(self, name):
        # nothing is timed while a graph is captured (a timer synchronises the device)
        if self.profiler is None or self._capturing:
            return contextlib.nullcontext()
        return self.profiler.phase(name)

    def _refresh_list(self, expired: bool | None = None):
        """Rebuild the Verlet list if it has expired (always, with skin = 0).
        ``expired``: already known on the host (True or False), or None to
        read the device's flag."""
        nl = self.neighbour_list
        if self._capturing:
            return False  # a replayed chunk never rebuilds: it stops where the list expires
        with self._phase("neighbours"):
            if expired is None:
                expired = nl.skin == 0.0 or bool(nl.rebuild.numpy()[0])
            if expired:
                room = (nl.capacity, nl.cell_capacity)
                nl.build(self.positions, self.radii, self.box_length, self.offset, self.strain)
                self.launch_counts["build_list"] += 1
                if (nl.capacity, nl.cell_capacity) != room:
                    self._graphs.clear()  # the graphs hold the old list's (or bins') arrays
                return True
        return False

    def _evaluate(self, wanted: ObservableSet | None, heun: int = 0, time_step: float = 0.0,
                  on_build=None, guard=(GUARD_OFF, 0.0, 0)) -> bool:
        """Contacts, forces and velocities at the current positions and offset;
        observables too when ``wanted`` is given. True if the list was rebuilt.

        ``heun`` (``_fold_heun``): the evaluation makes its half of a Heun
        step of ``time_step`` in its force walk: 1, at t, the box moved to
        t + Δt between the contacts and the force walk, which predicts r*
        into ``_positions_predicted``; 2, at r* (those positions), the
        corrector into ``positions``.

        ``on_build(guard)`` (where the device decides the rebuilds): launches
        what must follow a build made at these positions, guarded by
        ``guard`` (``NeighbourList.launch_decided_build``'s ``then``).

        ``guard`` = (mode, max |w|, step offset): what the force walk checks
        (guard.py; off outside steps) and the number of the step it belongs
        to, the device's step count plus the offset (1 before the box moves
        to t + Δt, 0 after)."""
        nl, dt = self.neighbour_list, self.dtype
        packed = self.packed_steps
        at = self._positions_predicted if heun == 2 else self.positions
        if heun == 2:
            # a list built at r*: its tracking restarts from r* (from v, w of t, still in place)
            on_build = functools.partial(self._restart_tracking, nonaffine_start=self.nonaffine,
                                         velocity_start=self.velocity, time_step=time_step)
        if self.device_rebuilds:
            with self._phase("neighbours"):
                nl.launch_decided_build(at, self.radii, self.box_length, self.offset, self.strain,
                                        conditional=self._conditional_nodes(), then=on_build)
            rebuilt = None  # known on the device only
        else:
            rebuilt = self._refresh_list()
        # at r* of a step whose walks integrate, the walk at t has written the points
        if packed and heun == 2:
            points = self._points_predicted
        else:
            points = self._pack_points() if packed else at
        common = [nl.neighbours, nl.neighbour_count, nl.capacity, points, self.radii,
                  self.box_length, self.offset, self.n_per_system]
        want_stress = wanted is not None and wanted.stress
        want_energy = wanted is not None and wanted.energy
        # the dissipative stress from the force walk's own sums (forces.py)
        in_forces = want_stress and self.config.tuning.dissipative_stress == "forces"
        # the force walk visits the contacts the count walk found (one lane a bubble)
        masked = self.plan.tuning.contact_masks and self.lanes == 1 and self.law.needs_contact_numbers
        # the count walk adds the moments of the dissipative stress for the force walk
        moments = self.plan.tuning.moments_in_count and masked and in_forces
        if self.law.needs_contact_numbers:
            with self._phase("contacts"):
                # the count walk zeroes the sums the force walk adds to
                self._launch_partners(count_kernel(dt, self.law, self.lanes, self.fast_math, packed, masked, moments),
                                      common + [int(want_stress or want_energy), int(in_forces)],
                                      [self.contact_number, self._contact_mask, self._pair_sums, self._diss_sums,
                                       self._moment_d, self._moment_dd])
        if heun == 1:
            # the box moves to t + Δt: the walk at t takes the offset of t from _offset_start
            with self._phase("integrate"):
                self._advance_box(time_step)
            common[6] = self._offset_start
        with self._phase("forces"):
            if not self.law.needs_contact_numbers:  # no count walk zeroed the sums
                if want_stress or want_energy:
                    self._pair_sums.zero_()
                if in_forces:
                    self._diss_sums.zero_()
            kernel = force_kernel(dt, self.law, self.lanes, self.sum_block, self.fast_math, packed, in_forces,
                                  self.plan.tuning.warp_totals,
                                  with_sums=want_stress or want_energy or not self.plan.tuning.bare_walks, heun=heun,
                                  masked=masked, with_energy=want_energy or not self.plan.tuning.bare_walks,
                                  moments=moments)
            # the walk's part of a Heun step (heun 1, 2); untouched otherwise
            moved = {1: self._positions_predicted, 2: self.positions}.get(heun, self.positions)
            moved_points = self._points_predicted if packed else moved
            motion = [dt(time_step), self.offset, self.strain, nl.strain_at_build, dt(nl.reach), dt(nl.trigger),
                      self._chunk_step, self._contact_mask, self._moment_d, self._moment_dd]
            mode, max_speed, step_offset = guard if self.config.guard.enabled else (GUARD_OFF, 0.0, 0)
            checks = [int(mode), dt(max_speed), self._step_count, int(step_offset)]
            self._launch_partners(kernel, common + [self.shear_rate, dt(self.config.drag), int(want_stress),
                                                    int(want_energy), self.slots] + motion + checks,
                                  [self.contact_number, self.force, self.nonaffine, self.velocity, self._pair_sums,
                                   self._diss_sums, moved, moved_points, nl.displacement, nl.rebuild,
                                   self._expired_at, self._guard, self._guard_value],
                                  self.sum_block)
        if wanted is None:
            return rebuilt
        bubble_sums = bubble_sums_kernel(dt)
        with self._phase("observables"):
            if wanted.stress and not in_forces:
                self._dissipative(points, self.offset, self.nonaffine, packed)
            if wanted.needs_bubble_pass:
                self._sums.zero_()
                if wanted.histogram:
                    self._histogram.zero_()
                self._launch(bubble_sums, [self.contact_number, self.force, self.nonaffine, dt(self.config.drag),
                                           self.n_per_system, int(wanted.contacts), int(wanted.histogram),
                                           int(wanted.max_force), int(wanted.dissipation), self.slots],
                             [self._sums, self._histogram])
        return rebuilt

    def _pack_points(self):
        """(x, y, z, R) of every bubble, packed from the positions and radii
        for the packed gathers (``Tuning.packed_gathers``)."""
        points = self._points
        self._launch(pack_kernel(self.dtype), [self.positions, self.radii], [points])
        return points

    def _dissipative(self, positions, offset, nonaffine, packed):
        """The dissipative stress at ``positions`` and ``offset`` with the
        non-affine velocities ``nonaffine``, into the per-system sums, from a
        walk of its own (observables.dissipative_kernel)."""
        nl, dt = self.neighbour_list, self.dtype
        kernel = dissipative_kernel(dt, self.lanes, self.sum_block, self.fast_math, packed)
        self._diss_sums.zero_()
        self._launch_partners(kernel, [nl.neighbours, nl.neighbour_count, nl.capacity, positions, self.radii,
                                       self.box_length, offset, self.shear_rate, nonaffine, dt(self.config.drag),
                                       self.n_per_system, self.slots], [self._diss_sums], self.sum_block)

    def _advance_box(self, time_step):
        _box.advance_box(self.shear_rate64, self.box_length64, time_step, self.strain, self.offset64, self.offset,
                         self._chunk_step, self._offset_start, self._step_count)

    def _fold_heun(self, integrator: str, max_displacement: float, wanted: ObservableSet | None) -> bool:
        """Whether a Heun step is made by its two force walks alone
        (``ExecutionPlan.fold_heun``; ``_evaluate``'s ``heun``): where the
        plan folds (the device decides the rebuilds, one lane walks a
        bubble), the step displaces freely, and the stress, if wanted, comes
        from the force walk."""
        return (self.plan.fold_heun and integrator == "heun" and max_displacement == 0.0
                and (wanted is None or not wanted.stress or self.config.tuning.dissipative_stress == "forces"))

    def _step_launches(self, integrator: str, time_step: float, max_displacement: float = 0.0,
                       wanted: ObservableSet | None = None):
        """The launches of one step: evaluate at t, move the box to t+Δt, integrate."""
        # relaxation caps its moves: only non-finite forces trip the guard there
        mode = GUARD_FINITE if max_displacement > 0.0 else GUARD_ALL
        max_speed = self.guard_max_step / time_step
        if self._fold_heun(integrator, max_displacement, wanted):
            self._evaluate(wanted, heun=1, time_step=time_step, guard=(mode, max_speed, 0))
            self._evaluate(None, heun=2, time_step=time_step, guard=(mode, max_speed, 0))
            return
        dt = self.dtype(time_step)
        nl = self.neighbour_list
        euler_update, heun_predict, heun_correct, _ = dynamics_kernels(self.dtype)
        tracking = [self.strain, nl.strain_at_build]
        limits = [self.dtype(nl.reach), self.dtype(nl.trigger), self.n_per_system, self._chunk_step]
        flags = [nl.rebuild, self._expired_at]
        self._evaluate(wanted, guard=(mode, max_speed, 1))
        with self._phase("integrate"):
            self._advance_box(time_step)
            if integrator == "euler":
                self._launch(euler_update, [self.velocity, dt, self.dtype(max_displacement), self.box_length,
                                            self.offset, self.shear_rate] + tracking + limits + [self.force],
                             [self.positions, nl.displacement] + flags + [self._window_max_force])
            else:
                self._launch(heun_predict, [self.velocity, self.nonaffine, dt, self.box_length, self.offset]
                             + tracking + [nl.displacement] + limits,
                             [self.positions, self.positions_start, self.velocity_start, self.nonaffine_start]
                             + flags)
        if integrator != "euler":
            # rebuilt at the predicted point: track the move from there (where
            # the device decides, with the build it makes there)
            restart = functools.partial(self._restart_tracking, nonaffine_start=self.nonaffine_start,
                                        velocity_start=self.velocity_start, time_step=time_step)
            if self._evaluate(None, on_build=restart, guard=(mode, max_speed, 0)):
                restart(nl._always)
            with self._phase("integrate"):
                self._launch(heun_correct, [self.positions_start, self.velocity_start, self.nonaffine_start,
                                            self.nonaffine, self.shear_rate, dt, self.box_length, self.offset]
                             + tracking + limits, [self.positions, nl.displacement] + flags)

    def _restart_tracking(self, guard, *, nonaffine_start, velocity_start, time_step):
        """The displacement tracked from the predicted point of a Heun step
        whose list was built there (``guard[0]`` up)."""
        restart = dynamics_kernels(self.dtype)[3]
        self._launch(restart, [guard, nonaffine_start, velocity_start, self.shear_rate, self.dtype(time_step),
                               self.n_per_system], [self.neighbour_list.displacement])

    def _conditional_nodes(self) -> bool:
        """Whether the device's build decisions go into conditional graph
        nodes (while a CUDA graph is captured; ``Tuning.conditional_builds``)."""
        return (self._capturing and self.device.is_cuda and self.plan.tuning.conditional_builds
                and wp.is_conditional_graph_supported())  # CUDA 12.4+; else the guarded launches

    def _steps(self, n: int, integrator: str, time_step: float, max_displacement: float = 0.0,
               wanted: ObservableSet | None = None):
        key = (integrator, time_step, max_displacement, wanted)
        while n > 0:
            # sorts fall on whole multiples of the interval, whatever the calls:
            # a run continued from a checkpoint sorts where the first run did
            k = n
            if self.sort_interval:
                if self.steps_done % self.sort_interval == 0:
                    self.sort_bubbles()
                k = min(n, self.sort_interval - self.steps_done % self.sort_interval)
            self._guarded_run(k, key)
            n -= k
            self.steps_done += k
            if max_displacement == 0.0:  # relaxation is not physical time (it has no time step of the model)
                self.time += k * time_step

    def _copy_state(self, src, dst):
        """``_state_arrays``-shaped lists of arrays: src into dst, one launch."""
        size = max(self.n_total, self.n_systems, 4)
        wp.launch(state_copy_kernel(self.dtype), dim=size, inputs=src, outputs=dst, device=self.device)

    def _guarded_run(self, n, key):
        """``_run_steps`` watched by the guard: the state is backed up before
        (device copies), the contacts' compression tested after (one walk of
        the list as it stands), and the guard's record read once (one host
        read). Where it tripped, the state goes back to the backup and
        :class:`BlowUpError` is raised; the neighbour list is rebuilt at the
        next evaluation, and ``forces()``, ``velocities()`` and
        ``contact_numbers()`` hold the failed stretch's values until then."""
        if not self.config.guard.enabled:
            self._run_steps(n, key)
            return
        self._step_count.zero_()  # steps of this stretch (the host adds steps_done: no wrap)
        self._copy_state(self._state_arrays(), self._guard_backup)
        self._run_steps(n, key)
        nl = self.neighbour_list
        with self._phase("observables"):
            if self.guard_max_overlap is not None:
                wp.launch(overlap_kernel(self.dtype), dim=self.n_total,
                          inputs=[nl.neighbours, nl.neighbour_count, self.positions, self.radii, self.box_length,
                                  self.offset, self.n_per_system, self.dtype(self.guard_max_overlap),
                                  n], outputs=[self._guard, self._guard_value], device=self.device)
            record = self._guard.numpy().copy()  # a view of the array on the CPU
        if record[0] == 0:
            return
        value = float(self._guard_value.numpy()[0])
        self._copy_state(self._guard_backup, self._state_arrays())
        self._guard.zero_()
        # the list in place was built in the failed stretch: the next evaluation rebuilds
        self.neighbour_list.rebuild.fill_(1)
        self._chunked.forget_list()
        _, step, index, code = (int(v) for v in record)
        step += self.steps_done
        user = int(self.bubble_order.host()[index]) if not self.bubble_order.identity else index
        cause = CAUSES[code]
        limit = {"non-finite": math.nan, "displacement": self.guard_max_step,
                 "overlap": self.guard_max_overlap}[cause]
        if cause == "displacement":
            value *= key[1]  # |w| → |w| Δt
        hint = {"non-finite": "the time step is too long for the contact law, or the state was already broken",
                "displacement": "shorten the time step (dt) or lower the shear rate",
                "overlap": "bubbles have passed through each other: shorten the time step or lower the gas "
                           "fraction"}[cause]
        raise BlowUpError(step=step, system=user // self.n_per_system, bubble=user % self.n_per_system,
                          cause=cause, value=value, limit=limit, resumed_from=self.steps_done, hint=hint,
                          detail={1: "force", 4: "position"}.get(code, ""))

    def sort_bubbles(self):
        """Re-sort each system's bubbles by cell now (storage order only;
        every result keeps the given order). The list is rebuilt before the
        next evaluation."""
        with self._phase("neighbours"):
            self.bubble_order.sort(
                self.positions, self.box_length,
                [self.positions_start, self.velocity_start, self.nonaffine_start, self.force, self.nonaffine,
                 self.velocity], [self.radii], [self.contact_number])
            self.neighbour_list.rebuild.fill_(1)
        self.launch_counts["sort_bubbles"] += 1

    def _run_steps(self, n, key):
        self._driver(key).run(n, key)

    def _driver(self, key):
        """The driver of steps of kind ``key`` (drivers.py), as the plan says:
        system blocks for what blocks.py makes (Heun, no displacement cap, no
        per-bubble observables pass), else the device's decisions where it
        decides the rebuilds, else replayed graphs, else eager launches."""
        integrator, _, max_displacement, wanted = key
        if (self.plan.system_blocks and integrator == "heun" and max_displacement == 0.0
                and not (wanted is not None and wanted.needs_bubble_pass)):
            return self._blocks
        if self.device_rebuilds:
            return self._decided
        return self._chunked if self.plan.graphs else self._eager

    def _state_arrays(self):
        nl = self.neighbour_list
        # the build count too: builds of an undone chunk are not counted
        # and the guard's: a violation in steps that are undone is undone too
        return [self.positions, self.strain, self.offset64, self.offset, nl.displacement, nl.strain_at_build,
                nl.build_count, self._step_count, self._guard, self._guard_value, self._window_max_force]

    def step(self, n: int = 1, *, reduce: ObservableSet | None = None):
        """Advance every system by ``n`` steps of Δt with the configured integrator.

        ``reduce`` names observables to reduce on the device at every step
        (into the accumulators :meth:`observe` reads), without reading them.
        """
        _check_steps(n)
        self._steps(int(n), self.config.integrator, self.config.dt, 0.0, reduce)

    def relax(self, n: int, *, time_step: float, max_displacement: float):
        """``n`` forward-Euler steps with each bubble's displacement per step
        capped at ``max_displacement`` (mean radii): for equilibration only,
        at γ̇ = 0 (at another rate the strain would advance while the time
        does not). They count in ``steps_done`` but not in ``time``; the
        largest |F_i| of their steps is kept for :meth:`relax_window`."""
        _check_steps(n)
        if not (time_step > 0 and math.isfinite(time_step)):
            raise ValueError(f"time_step must be a finite number > 0, got {time_step!r}")
        if not (max_displacement > 0 and math.isfinite(max_displacement)):
            raise ValueError(f"max_displacement must be a finite number > 0, got {max_displacement!r}")
        self._steps(int(n), "euler", float(time_step), float(max_displacement))

    def relax_window(self) -> np.ndarray:
        """The largest max_i |F_i| of each system, (B,), over the forces of
        every relaxation step since the last call (reduced on the device as
        the steps go; one host read), and a fresh window begun."""
        window = self._window_max_force.numpy().copy()
        self._window_max_force.zero_()
        return window

    # --- reading --------------------------------------------------------

    def observe(self, wanted: ObservableSet | None = None) -> dict:
        """Observables of the current state (B, …) as float64 NumPy arrays."""
        wanted = wanted or self.config.observables
        if self.device_rebuilds:
            # one evaluation outside a chunk: the host builds (and grows the
            # list where it overflows) here, so that no overflow goes unseen
            self._refresh_list()
        self._evaluate(wanted)
        return self.reduced(wanted)

    def reduced(self, wanted: ObservableSet | None = None) -> dict:
        """The observables last reduced on the device (by :meth:`observe` or by
        ``step(reduce=…)``), without evaluating anything. After
        ``step(n, reduce=…)`` they describe the state at the start of the
        last step, while ``strain`` and ``time`` are those after it."""
        wanted = wanted or self.config.observables
        with self._phase("observables"):
            # only what is wanted leaves the device
            raw = combine_slots(
                self._pair_sums.numpy() if wanted.needs_pair_pass else None,
                self._diss_sums.numpy() if wanted.stress else None,
                self._sums.numpy() if wanted.needs_bubble_pass else None,
                self._histogram.numpy() if wanted.histogram else None,
            )
            if raw["sums"].shape[0] == 0:
                raw["sums"] = np.zeros((self.n_systems, len(SUMS)))
            out = derive(raw, n_per_system=self.n_per_system, box_length=self.box_length_host,
                         shear_rate=self.shear_rate_host, wanted=wanted)
        out["strain"] = self.strain.numpy().copy()
        out["time"] = np.full(self.n_systems, self.time)
        return out

    def _user(self, array) -> np.ndarray:
        """A per-bubble device array on the host, in the given bubble order
        (flat, the engine's dtype)."""
        values = array.numpy()
        if self.bubble_order.identity:
            return values.copy()
        return to_user(values, self.bubble_order.host())

    def state(self) -> dict:
        """The full dynamical state as NumPy arrays (a checkpoint)."""
        return {
            "positions": self._user(self.positions).astype(np.float64).reshape(self.n_systems, self.n_per_system, 3),
            "radii": self._user(self.radii).astype(np.float64).reshape(self.n_systems, self.n_per_system),
            "box_length": self.box_length_host.copy(),
            "strain": self.strain.numpy().copy(),
            "shear_rate": self.shear_rate_host.copy(),
            "time": self.time,
            "steps_done": self.steps_done,
        }

    def checkpoint_state(self) -> dict:
        """Everything needed to continue bit for bit: arrays in the engine's own
        precision, the float64 strain and offsets, the clocks, and the
        storage order (positions and radii are in the given order)."""
        return {
            "positions": self._user(self.positions),
            "radii": self._user(self.radii),
            "bubble_order": self.bubble_order.host().copy(),
            "box_length": self.box_length_host.copy(),
            "strain": self.strain.numpy().copy(),
            "offset64": self.offset64.numpy().copy(),
            "offset": self.offset.numpy().copy(),
            "shear_rate": self.shear_rate_host.copy(),
            "time": np.float64(self.time),
            "steps_done": np.int64(self.steps_done),
            "n_systems": np.int64(self.n_systems),
            # a relaxation window under way (its largest |F_i| so far)
            "relax_window": self._window_max_force.numpy().copy(),
        }

    @classmethod
    def from_checkpoint_state(cls, state: dict, config: EngineConfig):
        """A simulation continuing exactly from :meth:`checkpoint_state`."""
        b = int(state["n_systems"])
        positions = np.asarray(state["positions"], dtype=np.float64).reshape(b, -1, 3)
        radii = np.asarray(state["radii"], dtype=np.float64).reshape(b, -1)
        sim = cls(positions, radii, state["box_length"], config, shear_rate=state["shear_rate"],
                  strain=state["strain"])
        expected = np.float32 if sim.dtype == wp.float32 else np.float64
        if np.asarray(state["positions"]).dtype != expected:
            raise ValueError(f"checkpoint holds {np.asarray(state['positions']).dtype} positions but the engine "
                             f"computes in {config.precision}")
        positions, radii = np.asarray(state["positions"]), np.asarray(state["radii"])
        if "bubble_order" in state:
            # the storage order it ran in: sums over partners come in the same order
            order = np.asarray(state["bubble_order"])
            sim.bubble_order.set(order)
            positions, radii = to_storage(positions.reshape(-1, 3), order), to_storage(radii.ravel(), order)
        sim.positions.assign(positions)
        sim.radii.assign(radii)
        sim.strain.assign(state["strain"])
        sim.offset64.assign(state["offset64"])
        sim.offset.assign(np.asarray(state["offset"]))
        sim.time = float(state["time"])
        sim.steps_done = int(state["steps_done"])
        if "relax_window" in state:
            sim._window_max_force.assign(np.asarray(state["relax_window"], dtype=np.float64))
        return sim

    def contact_numbers(self) -> np.ndarray:
        """n_i of the last evaluation, (B, N)."""
        return self._user(self.contact_number).reshape(self.n_systems, self.n_per_system)

    def forces(self) -> np.ndarray:
        """F_i of the last evaluation, (B, N, 3)."""
        return self._user(self.force).astype(np.float64).reshape(self.n_systems, self.n_per_system, 3)

    def velocities(self) -> np.ndarray:
        """v_i of the last evaluation, (B, N, 3)."""
        return self._user(self.velocity).astype(np.float64).reshape(self.n_systems, self.n_per_system, 3)

    def positions_host(self) -> np.ndarray:
        """Bubble centres (B, N, 3), float64, in the given order."""
        return self.positions_engine().astype(np.float64)

    def positions_engine(self) -> np.ndarray:
        """Bubble centres (B, N, 3) in the engine's precision, in the given order."""
        return self._user(self.positions).reshape(self.n_systems, self.n_per_system, 3)
