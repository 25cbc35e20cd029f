"""The engine's configuration: the systems to build (:class:`SystemSpec`)
and the static parameters of the engine (:class:`EngineConfig`: the
physics, the precision, the device and the speed settings whose "auto" the
execution plan decides, plan.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .construction import SizeDistribution
from .device import resolve_precision
from .guard import GuardConfig
from .laws import ApproximateLaw, contact_law
from .neighbours import LIST_BUILDS, LIST_LAYOUTS, LIST_REBUILDS
from .observables import ObservableSet
from .plan import Tuning

INTEGRATORS = ("heun", "euler")
#: how the dissipative stress is reduced (EngineConfig.dissipative_stress)
DISSIPATIVE_STRESS = ("forces", "walk")


@dataclasses.dataclass(frozen=True, kw_only=True)
class SystemSpec:
    """One system of a batch, built on an FCC lattice (§2).

    Attributes:
        n_bubbles: 4k³ (256, 500, 1372, …).
        gas_fraction: φ in (0, 2].
        distribution: "wide", "narrow", "monodisperse" or a SizeDistribution.
        seed: seeds the radii and their assignment to sites.
        shear_rate: initial γ̇ in 1/τ_d (protocols set it as they go).
    """

    n_bubbles: int = 256
    gas_fraction: float = 0.9
    distribution: str | SizeDistribution = "wide"
    seed: int = 0
    shear_rate: float = 0.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class EngineConfig:
    """Static parameters of the engine (not state).

    Attributes:
        law: "approximate" (eq. 9), "harmonic", or a law object.
        integrator: "heun" (the paper's trapezoidal predictor–corrector) or
            "euler".
        dt: time step in τ_d (> 0).
        drag: the drag constant b in units of F0 τ_d/⟨R⟩ (> 0; 1 by the
            choice of units).
        skin: extra reach of the Verlet list beyond contact (≥ 0, in ⟨R⟩);
            the list is rebuilt only when a pair left out could have come
            into contact. 0 rebuilds it at every evaluation (the plain path).
            "auto" (the default): 0.45 where the per-step kernels step
            with the device's decisions (``list_rebuilds``: large systems on
            a GPU, not system blocks), else 0.3;
            ``Simulation.skin`` says which. Any skin gives the same
            trajectory up to the order of the sums.
        precision: "float32" or "float64".
        device: "cpu", "cuda:0", … or "auto" / None.
        observables: what :meth:`Simulation.observe` reduces.
        graph: replay steps from a captured graph (a CUDA graph on GPUs,
            Warp's C++ replay on the CPU): True, False (launch each kernel
            from Python) or "auto" (graphs for up to 20 000 bubbles in all,
            and at every size where the device decides the rebuilds: its
            builds then sit in conditional nodes, skipped where nothing
            expired).
        system_blocks: run Heun steps of systems of up to 2048 bubbles as one
            launch per chunk of steps, a block of threads per system
            (blocks.py): True (wherever they apply), False, or "auto" (on
            the CPU; on a GPU for systems of up to 256 bubbles, one thread
            each, the sizes where they were measured faster).
        block_rebuilds: where a system's list expires inside system blocks,
            its block rebuilds it (every other bubble of the system tested,
            the all-pairs build with one thread a bubble: the same list) and
            goes on, instead of stopping for the host to rebuild every list;
            a block then stops only where a list outgrows its capacity. True
            or False, or "auto" (the default: where the host builds the
            list all-pairs too, i.e. small systems on a GPU, list_build
            "all-pairs", where it was measured faster; where the
            host builds a grid, as on the CPU, a block's one thread testing
            every pair of its system would be O(N^2) against O(N)).
        block_sums: add the per-system sums (stress, energy) over each warp
            with float64 shuffles before the atomics, one atomic per warp and
            entry: in system blocks (blocks of at least a warp) and in the
            per-step kernels with one lane a bubble on a GPU, for systems of
            at least 32 bubbles (forces.py). True (the default) or False.
            One-thread CPU blocks always add each bubble's own.
        partner_lanes: threads that share one bubble's neighbour loop
            (forces.py): "auto" (32 on a GPU up to 12 000 bubbles in all, else 1) or a power of two
            from 1 to 64.
        sort_interval: re-sort the bubbles of each system by cell (Morton
            order, ordering.py) before the first step and then every this
            many steps, so that neighbours in space are neighbours in memory:
            an integer >= 0 (0 never sorts) or "auto" (every 1000 steps for
            systems of at least 8192 bubbles, else never). Results come back
            in the given order whatever the storage order.
        list_build: how the Verlet list is built (neighbours.py): "grid"
            (a hash grid), "cells" (fixed-capacity cell bins in plain
            kernels, which the device can skip), "all-pairs" (32 lanes per
            bubble test every bubble of its system) or "auto" (all-pairs on
            a GPU where the grid would have at most 3 cells an axis, as for
            N = 256; else cells where the device decides the rebuilds, the
            hash grid where the host does). All give the same list (up to
            pairs within rounding of the listing cut, a skin away from
            contact).
        list_rebuilds: who decides, at each evaluation, whether the list has
            expired and is rebuilt: "host" (reads the device's flag: a wait
            for the queue to drain, twice a Heun step), "device" (the build's
            kernels do nothing unless the flag is up: launched at every
            evaluation, or in a captured CUDA graph held in a conditional
            node on it; no wait, and a graph can hold the step at any
            size; an overflow of the list is found after each chunk of up to
            256 steps, which is then made again with more room: the same
            results), or "auto" (the device on a GPU above 20 000 bubbles in
            all, with a skin and a build it can skip; else the host). The
            device's way needs
            skin > 0 and list_build "cells", "all-pairs" or "auto".
        list_layout: how the list is stored (neighbours.py): "rows" (each
            bubble's partners contiguous), "columns" (the m-th partners of
            consecutive bubbles contiguous, so that a warp's threads, one
            bubble each, read one line instead of 32) or "auto" (columns
            wherever one thread walks a bubble's partners: system blocks and
            one-lane per-step kernels; rows where the per-step kernels give a
            bubble several lanes). Same results.
        packed_gathers: the neighbour walks gather (x, y, z, R) of each
            partner from one 16-byte point kept beside the positions (packed
            before each evaluation of the per-step kernels; system blocks
            write them where they write positions), in one 128-bit load on a
            GPU in float32 instead of four. True, False, or "auto" (the
            default: on a GPU, system blocks and the per-step kernels that
            step with the device's decisions, whose folded Heun step packs
            once a step: where one pack a step pays; the CPU has no
            128-bit gather). Same results.
        dissipative_stress: how the dissipative stress b Σ r_ij ⊗ (v_j − v_i)
            is reduced where it is wanted. "forces" (the default): from two
            running sums of the force walk, D_i = Σ_j r_ij and
            T_i = Σ_j r_ij (r_ij)_y, with which each bubble adds
            b(−2 D_i ⊗ w_i − γ̇ T_i ⊗ x̂) at the end of its walk
            (forces.py, ``dissipative_term``): no walk of its own, in the
            per-step kernels and in system blocks. "walk": a walk of its own
            (the reference; system blocks take it with the contacts at the
            predicted point). The same system sums to round-off.
        fast_math: compile the neighbour loops for float32 on a GPU with
            CUDA's fast single-precision math (approximate division, square
            root and powers; denormals flushed to zero), and in system blocks
            the whole step: "auto" or True (on), or False (IEEE rules).
            float64 and the CPU are IEEE either way. float32 forces stay as
            far from float64 with it as without it (measured on a GPU,
            docs/bench/HISTORY.md, v5).
        guard: the blow-up guard (guard.py): a :class:`GuardConfig`, or
            True / False for the default limits / none. Where it trips,
            ``step`` and ``relax`` raise :class:`BlowUpError` with the state
            rolled back to the start of the stretch of steps in which it
            tripped.
        tuning: the engine's implementation choices (plan.py,
            :class:`Tuning`): what benchmarks and tests compare; the
            defaults are the fastest measured.

    Every "auto" is decided by :func:`~warpfoam.plan.resolve_plan` for the
    systems at hand; ``Simulation.plan`` holds the result.
    """

    law: object = dataclasses.field(default_factory=ApproximateLaw)
    integrator: str = "heun"
    dt: float = 0.01
    drag: float = 1.0
    skin: float | str = "auto"
    precision: str = "float32"
    device: str | None = None
    observables: ObservableSet = dataclasses.field(default_factory=ObservableSet)
    graph: bool | str = "auto"
    partner_lanes: int | str = "auto"
    system_blocks: bool | str = "auto"
    block_rebuilds: bool | str = "auto"
    block_sums: bool = True
    sort_interval: int | str = "auto"
    list_build: str = "auto"
    list_layout: str = "auto"
    list_rebuilds: str = "auto"
    packed_gathers: bool | str = "auto"
    dissipative_stress: str = "forces"
    fast_math: bool | str = "auto"
    guard: GuardConfig | bool = dataclasses.field(default_factory=GuardConfig)
    tuning: Tuning = dataclasses.field(default_factory=Tuning)

    def __post_init__(self):
        object.__setattr__(self, "law", contact_law(self.law))
        if isinstance(self.guard, bool):
            object.__setattr__(self, "guard", GuardConfig(enabled=self.guard))
        if not isinstance(self.guard, GuardConfig):
            raise ValueError(f"guard must be a GuardConfig, True or False, got {self.guard!r}")
        if not isinstance(self.tuning, Tuning):
            raise ValueError(f"tuning must be a warpfoam.plan.Tuning, got {self.tuning!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        for name in ("dt", "drag"):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, (int, float))
                    or not (value > 0 and math.isfinite(value))):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        skin = self.skin
        if skin != "auto" and (isinstance(skin, bool) or not isinstance(skin, (int, float))
                               or not 0 <= skin < math.inf):
            raise ValueError(f"skin must be 'auto' or a finite number >= 0, got {self.skin!r}")
        resolve_precision(self.precision)
        # isinstance, not `in (True, False)`: 1 == True would pass for a boolean
        for name in ("graph", "system_blocks", "fast_math", "packed_gathers", "block_rebuilds"):
            value = getattr(self, name)
            if not (isinstance(value, bool) or value == "auto"):
                raise ValueError(f"{name} must be 'auto', True or False, got {value!r}")
        if self.dissipative_stress not in DISSIPATIVE_STRESS:
            raise ValueError(f"dissipative_stress must be one of {DISSIPATIVE_STRESS}, "
                             f"got {self.dissipative_stress!r}")
        if not isinstance(self.block_sums, bool):
            raise ValueError(f"block_sums must be True or False, got {self.block_sums!r}")
        if self.sort_interval != "auto" and (isinstance(self.sort_interval, bool)
                                             or not isinstance(self.sort_interval, (int, np.integer))
                                             or self.sort_interval < 0):
            raise ValueError(f"sort_interval must be 'auto' or an integer >= 0 (steps; 0 never sorts), "
                             f"got {self.sort_interval!r}")
        if self.list_layout != "auto" and self.list_layout not in LIST_LAYOUTS:
            raise ValueError(f"list_layout must be 'auto' or one of {LIST_LAYOUTS}, got {self.list_layout!r}")
        if self.list_build not in LIST_BUILDS:
            raise ValueError(f"list_build must be one of {LIST_BUILDS}, got {self.list_build!r}")
        if self.list_rebuilds not in LIST_REBUILDS:
            raise ValueError(f"list_rebuilds must be one of {LIST_REBUILDS}, got {self.list_rebuilds!r}")
        if self.list_rebuilds == "device":
            if self.skin == 0:
                raise ValueError("list_rebuilds='device' needs skin > 0 (skin = 0 rebuilds at every evaluation)")
            if self.list_build == "grid":
                raise ValueError("list_rebuilds='device' needs list_build 'cells', 'all-pairs' or 'auto' "
                                 "(the device cannot skip a hash-grid build)")
        if self.partner_lanes != "auto" and (isinstance(self.partner_lanes, bool)
                                             or not isinstance(self.partner_lanes, (int, np.integer))
                                             or self.partner_lanes not in (1, 2, 4, 8, 16, 32, 64)):
            raise ValueError(f"partner_lanes must be 'auto' or a power of two from 1 to 64, "
                             f"got {self.partner_lanes!r}")
