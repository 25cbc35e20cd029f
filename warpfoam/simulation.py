"""The engine's facade: B systems of N bubbles advanced by the same launches.

``Simulation`` builds the engine (its plan, its arrays, its neighbour list),
steps it (``step``, ``relax``), reads it (``observe``, ``state``, the
per-bubble arrays) and saves and restores it (``checkpoint_state``). Where
the work is done:

* state.py: the device arrays, in four bundles (``systems``, ``bubbles``,
  ``reductions``, ``flags``), with their shapes and units;
* step.py: one step as a readable list of launches, and the evaluation
  (contacts, forces, observables) it is made of;
* drivers.py: how a stretch of steps is made (eager launches, replayed
  graphs, the device deciding the list's rebuilds, system blocks), each
  driver documenting the host reads it makes;
* guard.py: the blow-up guard's watch over each stretch;
* plan.py: which driver, lanes, list and so on, decided once.

Layout: every per-bubble array is flat, bubble ``i`` of system ``b`` at
index ``b·N + i``; per-system arrays (box length, offset, shear rate,
strain) have shape (B,).
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from collections.abc import Sequence

import numpy as np
import warp as wp

from . import box as _box
from .config import EngineConfig, SystemSpec
from .construction import fcc_system, size_distribution, validate_radii
from .device import resolve_device, resolve_precision
from .adaptive import AdaptiveHeun
from .drivers import ChunkedGraphs, DeviceDecided, Eager, SystemBlocks
from .forces import launch_partners
from .guard import guarded_run, state_copy_kernel
from .neighbours import NeighbourList
from .observables import SUMS, ObservableSet, combine_slots, derive
from .ordering import BubbleOrder, to_storage, to_user
from .plan import SKIN_AUTO, ExecutionPlan, resolve_plan
from .state import BubbleArrays, Reductions, StepFlags, SystemArrays
from .step import evaluate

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

        d = self.device
        # the device arrays, in bundles (state.py)
        self.systems = SystemArrays.allocate(box_length, strain, offset, self.dtype, d)
        self.set_shear_rate(shear_rate)
        self.bubbles = BubbleArrays.allocate(
            wrapped.reshape(-1, 3), radii.ravel(), self.dtype, d,
            # the count walk's moments where a masked count walk may run
            moments=self.lanes == 1 and self.law.needs_contact_numbers,
            packed=self.packed_steps or self.packed_blocks,
            # r* of a folded Heun step (system blocks allocate theirs on first use)
            predicted=self.device_rebuilds)
        self.flags = StepFlags.allocate(self.n_systems, d)
        # enough partial sums that at most ~256 bubbles share one address
        self.reductions = Reductions.allocate(self.n_systems, min(self.n_per_system,
                                                                  max(REDUCTION_SLOTS, self.n_per_system // 256)), d)
        self.steps_done = 0
        self.time = 0.0
        self.specs = None
        self.profiler = None  # a Profiler to time the phases of each step
        self.launch_counts = Counter()  # launches per kernel, to see what a run computes
        self._graphs = {}  # step key -> captured graph of one step (drivers.step_graph)
        self._capturing = False
        self.neighbour_list = NeighbourList(
            n_systems=self.n_systems, n_per_system=self.n_per_system, dtype=self.dtype, device=d,
            box_lengths=box_length, radius_max=float(radii.max()), skin=self.skin,
            method=plan.list_build, layout=plan.list_layout, device_decides=self.device_rebuilds,
            grid_subdivision=plan.tuning.grid_subdivision, condition_on_rebuild=plan.tuning.condition_on_rebuild,
        )
        assert self.neighbour_list.method == plan.list_build
        self._backup = [wp.empty_like(a) for a in self._state_arrays()]
        # (a driver watched with the guard off allocates it on first use: guard.guarded_run)
        self._guard_backup = [wp.empty_like(a) for a in self._state_arrays()] if self.config.guard.enabled else None
        # a non-affine move of one evaluation past this trips the guard (⟨R⟩): a
        # fraction of the default skin whatever the skin (a speed setting) is
        self.guard_max_step = self.config.guard.max_step_fraction * SKIN_AUTO
        # and a contact compression past this (None: not checked)
        overlap = self.config.guard.max_overlap
        self.guard_max_overlap = getattr(self.law, "guard_overlap", None) if overlap is None else overlap
        self.bubble_order = BubbleOrder(n_systems=self.n_systems, n_per_system=self.n_per_system, dtype=self.dtype,
                                        device=d)
        # how stretches of steps are made (drivers.py; ``_driver`` picks one per kind of step)
        self._eager, self._chunked, self._blocks = Eager(self), ChunkedGraphs(self), SystemBlocks(self)
        self._decided = DeviceDecided(self)
        self._adaptive = AdaptiveHeun(self)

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
    adaptive = property(lambda self: self._adaptive,
                        doc="the adaptive integrator (adaptive.AdaptiveHeun): its counts, each system's next step")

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
        self.systems.shear_rate64.assign(rate)
        self.systems.shear_rate.assign(rate.astype(np.float32 if self.dtype == wp.float32 else np.float64))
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
                nl.build(self.bubbles.positions, self.bubbles.radii, self.systems.box_length, self.systems.offset,
                         self.systems.strain)
                self.launch_counts["build_list"] += 1
                if (nl.capacity, nl.cell_capacity) != room:
                    self._graphs.clear()  # the graphs hold the old list's (or bins') arrays
                return True
        return False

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
            guarded_run(self, k, key)
            n -= k
            self.steps_done += k
            if max_displacement == 0.0:  # relaxation is not physical time (it has no time step of the model)
                self.time += k * time_step

    def _copy_state(self, src, dst):
        """``_state_arrays``-shaped lists of arrays: src into dst, one launch."""
        size = max(self.n_total, self.n_systems, 4)
        wp.launch(state_copy_kernel(self.dtype), dim=size, inputs=src, outputs=dst, device=self.device)

    def sort_bubbles(self):
        """Re-sort each system's bubbles by cell now (storage order only;
        every result keeps the given order). The list is rebuilt before the
        next evaluation."""
        with self._phase("neighbours"):
            b = self.bubbles
            self.bubble_order.sort(b.positions, self.systems.box_length,
                                   [b.positions_start, b.velocity_start, b.nonaffine_start, b.force, b.nonaffine,
                                    b.velocity], [b.radii], [b.contact_number])
            self.neighbour_list.rebuild.fill_(1)
        self.launch_counts["sort_bubbles"] += 1

    def _run_steps(self, n, key):
        self._driver(key).run(n, key)

    def _driver(self, key):
        """The driver of steps of kind ``key`` (drivers.py), as the plan says:
        the adaptive integrator's own (adaptive.py), system blocks for what blocks.py makes (Heun, no displacement cap, no
        per-bubble observables pass), else the device's decisions where it
        decides the rebuilds, else replayed graphs, else eager launches."""
        integrator, _, max_displacement, wanted = key
        if integrator == "adaptive":
            return self._adaptive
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
        s, flags = self.systems, self.flags
        return [self.bubbles.positions, s.strain, s.offset64, s.offset, nl.displacement, nl.strain_at_build,
                nl.build_count, flags.step_count, flags.guard, flags.guard_value, flags.window_max_force]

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
        window = self.flags.window_max_force.numpy().copy()
        self.flags.window_max_force.zero_()
        return window

    # --- reading --------------------------------------------------------

    def observe(self, wanted: ObservableSet | None = None) -> dict:
        """Observables of the current state (B, …) as float64 NumPy arrays."""
        wanted = wanted or self.config.observables
        if self.device_rebuilds:
            # one evaluation outside a chunk: the host builds (and grows the
            # list where it overflows) here, so that no overflow goes unseen
            self._refresh_list()
        evaluate(self, wanted)
        return self.reduced(wanted)

    def reduced(self, wanted: ObservableSet | None = None) -> dict:
        """The observables last reduced on the device (by :meth:`observe` or by
        ``step(reduce=…)``), without evaluating anything. After
        ``step(n, reduce=…)`` they describe the state at the start of the
        last step, while ``strain`` and ``time`` are those after it (for the
        adaptive integrator, the state at the end of the stretch)."""
        wanted = wanted or self.config.observables
        with self._phase("observables"):
            # only what is wanted leaves the device
            raw = combine_slots(
                self.reductions.pair_sums.numpy() if wanted.needs_pair_pass else None,
                self.reductions.diss_sums.numpy() if wanted.stress else None,
                self.reductions.bubble_sums.numpy() if wanted.needs_bubble_pass else None,
                self.reductions.histogram.numpy() if wanted.histogram else None,
            )
            if raw["sums"].shape[0] == 0:
                raw["sums"] = np.zeros((self.n_systems, len(SUMS)))
            out = derive(raw, n_per_system=self.n_per_system, box_length=self.box_length_host,
                         shear_rate=self.shear_rate_host, wanted=wanted)
        out["strain"] = self.systems.strain.numpy().copy()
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
            "positions": self.positions_host(),
            "radii": self._user(self.bubbles.radii).astype(np.float64).reshape(self.n_systems, self.n_per_system),
            "box_length": self.box_length_host.copy(),
            "strain": self.systems.strain.numpy().copy(),
            "shear_rate": self.shear_rate_host.copy(),
            "time": self.time,
            "steps_done": self.steps_done,
        }

    def checkpoint_state(self) -> dict:
        """Everything needed to continue bit for bit: arrays in the engine's own
        precision, the float64 strain and offsets, the clocks, and the
        storage order (positions and radii are in the given order)."""
        return {
            "positions": self._user(self.bubbles.positions),
            "radii": self._user(self.bubbles.radii),
            "bubble_order": self.bubble_order.host().copy(),
            "box_length": self.box_length_host.copy(),
            "strain": self.systems.strain.numpy().copy(),
            "offset64": self.systems.offset64.numpy().copy(),
            "offset": self.systems.offset.numpy().copy(),
            "shear_rate": self.shear_rate_host.copy(),
            "time": np.float64(self.time),
            "steps_done": np.int64(self.steps_done),
            "n_systems": np.int64(self.n_systems),
            # a relaxation window under way (its largest |F_i| so far)
            "relax_window": self.flags.window_max_force.numpy().copy(),
            # each system's next step (the adaptive integrator's)
            **({"adaptive_dt": self._adaptive.time_steps} if self.config.integrator == "adaptive" else {}),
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
        sim.bubbles.positions.assign(positions)
        sim.bubbles.radii.assign(radii)
        sim.systems.strain.assign(state["strain"])
        sim.systems.offset64.assign(state["offset64"])
        sim.systems.offset.assign(np.asarray(state["offset"]))
        sim.time = float(state["time"])
        sim.steps_done = int(state["steps_done"])
        if "relax_window" in state:
            sim.flags.window_max_force.assign(np.asarray(state["relax_window"], dtype=np.float64))
        if "adaptive_dt" in state and config.integrator == "adaptive":
            sim._adaptive.set_time_steps(np.asarray(state["adaptive_dt"], dtype=np.float64).ravel())
        return sim

    def contact_numbers(self) -> np.ndarray:
        """n_i of the last evaluation, (B, N)."""
        return self._user(self.bubbles.contact_number).reshape(self.n_systems, self.n_per_system)

    def forces(self) -> np.ndarray:
        """F_i of the last evaluation, (B, N, 3)."""
        return self._user(self.bubbles.force).astype(np.float64).reshape(self.n_systems, self.n_per_system, 3)

    def velocities(self) -> np.ndarray:
        """v_i of the last evaluation, (B, N, 3)."""
        return self._user(self.bubbles.velocity).astype(np.float64).reshape(self.n_systems, self.n_per_system, 3)

    def offsets_host(self) -> np.ndarray:
        """The Lees–Edwards offset of each system's image above, (B,) float64 (⟨R⟩)."""
        return self.systems.offset64.numpy().copy()

    def positions_host(self) -> np.ndarray:
        """Bubble centres (B, N, 3), float64, in the given order."""
        return self.positions_engine().astype(np.float64)

    def positions_engine(self) -> np.ndarray:
        """Bubble centres (B, N, 3) in the engine's precision, in the given order."""
        return self._user(self.bubbles.positions).reshape(self.n_systems, self.n_per_system, 3)
