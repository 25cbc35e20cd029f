"""The execution plan: how the engine runs a given set of systems.

:class:`EngineConfig` says what a user chooses (the physics, the precision,
the device, and speed settings that default to "auto"). Every "auto" is
decided here, once, by :func:`resolve_plan`, from the config, the device
and the size of the batch (B systems of N bubbles); the result is a frozen
:class:`ExecutionPlan` that the :class:`~warpfoam.simulation.Simulation`
follows, prints (``sim.plan``, ``warpfoam run --plan``) and saves in every
output file (``parameters/engine``).

:class:`Tuning` holds the engine's fixed implementation choices, each the
fastest measured where it applies (docs/bench/HISTORY.md): benchmarks and
tests that compare a choice with its alternative give ``EngineConfig`` a
``Tuning`` of their own; nothing is switched at module level. Every choice
gives the same trajectories up to the order of floating-point sums.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from .blocks import BLOCK_THREADS_MAX
from .device import fast_math_for
from .forces import SUM_BLOCK, partner_lanes, sum_block_size
from .neighbours import LIST_BUILDS, LIST_LAYOUTS, LIST_REBUILDS, grid_dimension, list_build_method

#: "auto" replays graphs with the host's decisions up to this many bubbles in
#: all (and with the device's at every size above, ``Tuning.device_graphs``)
GRAPH_AUTO_MAX = 20_000
#: systems of up to this many bubbles may be stepped as system blocks (blocks.py)
SYSTEM_BLOCKS_MAX = 2048
#: "auto" sorts bubbles by cell in systems of at least this many bubbles
SORT_AUTO_MIN = 8192
#: "auto": steps between sorts by cell
SORT_INTERVAL_AUTO = 1000
#: skin "auto": SKIN_AUTO, but SKIN_AUTO_DEVICE where the per-step kernels step
#: with the device's decisions (large systems on a GPU), whose builds cost the
#: most and whose force walks visit the contacts alone (a longer list costs
#: only the count walks); both are the fastest skins measured for their paths
#: (docs/PERFORMANCE.md)
SKIN_AUTO = 0.3
SKIN_AUTO_DEVICE = 0.45
#: how the dissipative stress is reduced (Tuning.dissipative_stress)
DISSIPATIVE_STRESS = ("forces", "walk")
#: the Tuning fields that EngineConfig also takes as keywords
SPEED_SETTINGS = ("graph", "partner_lanes", "system_blocks", "block_rebuilds", "block_sums", "sort_interval",
                  "list_build", "list_layout", "list_rebuilds", "packed_gathers", "dissipative_stress", "fast_math")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tuning:
    """How the engine runs, apart from what it computes: the speed settings
    whose "auto" the plan decides, and the implementation choices, each the
    fastest measured where it applies. None changes a trajectory beyond the
    order of floating-point sums. A benchmark or a test that measures or
    checks a choice against its alternative passes
    ``EngineConfig(tuning=Tuning(...))`` (or the setting as a keyword of
    ``EngineConfig``).

    The speed settings, "auto" by default (:func:`resolve_plan` decides;
    ``EngineConfig`` takes each as a keyword too, shorthand for a Tuning
    with it), then the fixed choices:

    Attributes:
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
        device_rebuilds: list_rebuilds "auto" gives the device the decisions
            on a GPU above ``GRAPH_AUTO_MAX`` bubbles in all: no host wait
            twice a step, measured faster at large N (docs/PERFORMANCE.md).
        device_graphs: graph "auto" replays graphs at every size where the
            device decides the rebuilds: there Python's launches take longer
            than the kernels.
        conditional_builds: in a captured CUDA graph, the builds the device
            decides sit in conditional nodes (CUDA 12.4+), skipped where
            nothing expired, instead of kernels launched at every evaluation
            that return at once.
        condition_on_rebuild: a conditional build node reads the list's
            rebuild flag itself, with no decision kernel before it: two graph
            nodes fewer an evaluation (the decision kernel and, at r*, the
            node of the tracking's restart, which joins the build's).
        fold_heun: where the device decides the rebuilds, a Heun step's two
            force walks also integrate (the predictor in the walk at t, the
            corrector in the walk at r*): no integration kernels and no
            extra streams of positions and velocities.
        contact_masks: the one-lane count walk writes each bubble's contact
            mask (a bit for each of its first 32 list entries that touches)
            and the force walk at the same positions visits those contacts
            alone, not every list entry (a list with a skin holds more
            entries than contacts; docs/bench/HISTORY.md, v10).
        moments_in_count: where the stress is wanted and the force walk
            follows a masked count walk at the same positions, the count walk
            adds the moments D_i, T_i of the dissipative stress and the force
            walk reads them: the walk with the stress (without the energy)
            then holds 79 registers instead of 90 on sm_90 and the count walk
            48 instead of 40 (docs/bench/HISTORY.md, v11).
        bare_walks: a force walk whose per-system sums nobody wants (the
            second evaluation of a Heun step, relaxation) is compiled without
            them, and one that gives the stress but not the energy without
            the energy's accumulator: fewer registers, more warps an SM.
        warp_totals: the one-lane force walk sums its 19 per-system entries
            over each warp in one transposed butterfly where no warp reaches
            a second system, instead of a butterfly each: fewer shuffles
            (docs/bench/HISTORY.md, v9).
        block_warp_totals: system blocks sum the force walk's entries in one
            transposed butterfly likewise.
        sum_block_threads: threads a block of the one-lane launches whose
            per-system sums are added over warps (64, 128 or 256): the force
            walk that gives the stress holds 91-94 registers a thread, so an
            SM holds 5 blocks of 128 (20 warps) against 2 of 256 (16), and
            the walk is latency-bound (docs/bench/HISTORY.md, v10).
        grid_subdivision: hash-grid cells per reach along each axis (>= 1):
            1 gives cells one reach wide (a query visits 2-3 cells an axis);
            n > 1 cells 1/n as wide, so that a query box covers less volume
            beyond the sphere it needs, in ~n^3 times the cells.
    """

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
    device_rebuilds: bool = True
    device_graphs: bool = True
    conditional_builds: bool = True
    condition_on_rebuild: bool = True
    fold_heun: bool = True
    contact_masks: bool = True
    moments_in_count: bool = True
    bare_walks: bool = True
    warp_totals: bool = True
    block_warp_totals: bool = True
    sum_block_threads: int = SUM_BLOCK
    grid_subdivision: int = 1

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.type == "bool" and not isinstance(value, bool):
                raise ValueError(f"tuning {field.name} must be True or False, got {value!r}")
        # isinstance, not `in (True, False)`: 1 == True would pass for a boolean
        for name in ("graph", "system_blocks", "fast_math", "packed_gathers", "block_rebuilds"):
            value = getattr(self, name)
            if not (isinstance(value, bool) or value == "auto"):
                raise ValueError(f"tuning {name} must be 'auto', True or False, got {value!r}")
        if self.dissipative_stress not in DISSIPATIVE_STRESS:
            raise ValueError(f"tuning dissipative_stress must be one of {DISSIPATIVE_STRESS}, "
                             f"got {self.dissipative_stress!r}")
        if not isinstance(self.block_sums, bool):
            raise ValueError(f"tuning block_sums must be True or False, got {self.block_sums!r}")
        if self.sort_interval != "auto" and (isinstance(self.sort_interval, bool)
                                             or not isinstance(self.sort_interval, (int, np.integer))
                                             or self.sort_interval < 0):
            raise ValueError(f"tuning sort_interval must be 'auto' or an integer >= 0 (steps; 0 never sorts), "
                             f"got {self.sort_interval!r}")
        if self.list_layout != "auto" and self.list_layout not in LIST_LAYOUTS:
            raise ValueError(f"tuning list_layout must be 'auto' or one of {LIST_LAYOUTS}, got {self.list_layout!r}")
        if self.list_build not in LIST_BUILDS:
            raise ValueError(f"tuning list_build must be one of {LIST_BUILDS}, got {self.list_build!r}")
        if self.list_rebuilds not in LIST_REBUILDS:
            raise ValueError(f"tuning list_rebuilds must be one of {LIST_REBUILDS}, got {self.list_rebuilds!r}")
        if self.list_rebuilds == "device":
            if self.list_build == "grid":
                raise ValueError("tuning list_rebuilds='device' needs list_build 'cells', 'all-pairs' or 'auto' "
                                 "(the device cannot skip a hash-grid build)")
        if self.partner_lanes != "auto" and (isinstance(self.partner_lanes, bool)
                                             or not isinstance(self.partner_lanes, (int, np.integer))
                                             or self.partner_lanes not in (1, 2, 4, 8, 16, 32, 64)):
            raise ValueError(f"tuning partner_lanes must be 'auto' or a power of two from 1 to 64, "
                             f"got {self.partner_lanes!r}")
        if self.sum_block_threads not in (64, 128, 256) or isinstance(self.sum_block_threads, bool):
            raise ValueError(f"tuning sum_block_threads must be 64, 128 or 256, got {self.sum_block_threads!r}")
        if isinstance(self.grid_subdivision, bool) or not isinstance(self.grid_subdivision, int) \
                or self.grid_subdivision < 1:
            raise ValueError(f"tuning grid_subdivision must be an integer >= 1, got {self.grid_subdivision!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExecutionPlan:
    """How one :class:`~warpfoam.simulation.Simulation` runs (every "auto"
    of its :class:`EngineConfig` decided). Printed by :meth:`table`, saved
    by :meth:`to_dict`.

    Attributes:
        device: the Warp device's alias ("cpu", "cuda:0", …).
        precision: "float32" or "float64".
        n_systems, n_per_system: B and N.
        lanes: threads per bubble in the per-step neighbour loops.
        sum_block: threads a block of the one-lane launches whose
            per-system sums are added over warps; 0: each bubble adds its own.
        fast_math: the neighbour loops use CUDA's fast float32 math.
        skin: the Verlet skin (⟨R⟩); 0 rebuilds at every evaluation.
        list_build: "grid", "cells" or "all-pairs".
        list_layout: "rows" or "columns".
        list_rebuilds: who decides the rebuilds, "host" or "device".
        system_blocks: Heun steps may run as system blocks (blocks.py).
        block_rebuilds: system blocks rebuild an expired list themselves.
        graphs: steps are replayed from captured graphs.
        packed_steps, packed_blocks: the per-step kernels / system blocks
            gather packed (x, y, z, R) points.
        fold_heun: a per-step Heun step is made by its two force walks (no
            integration kernels) where it displaces freely and any stress
            it reduces comes from the force walk (``Tuning.fold_heun``).
        sort_interval: steps between sorts by cell (0: never).
        tuning: the implementation choices (:class:`Tuning`).
    """

    device: str
    precision: str
    n_systems: int
    n_per_system: int
    lanes: int
    sum_block: int
    fast_math: bool
    skin: float
    list_build: str
    list_layout: str
    list_rebuilds: str
    system_blocks: bool
    block_rebuilds: bool
    graphs: bool
    packed_steps: bool
    packed_blocks: bool
    fold_heun: bool
    sort_interval: int
    tuning: Tuning = dataclasses.field(default_factory=Tuning)

    def to_dict(self) -> dict:
        """Every field as a flat {name: value} (the tuning's as ``tuning.<name>``)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "tuning"}
        out.update({f"tuning.{k}": v for k, v in dataclasses.asdict(self.tuning).items()})
        return out

    def table(self) -> str:
        """The plan as a two-column text table."""
        rows = self.to_dict()
        width = max(map(len, rows))
        return "\n".join(f"{name:<{width}}  {value}" for name, value in rows.items())

    def __str__(self):
        return self.table()


def resolve_plan(config, device, *, n_systems: int, n_per_system: int, box_lengths, radius_max: float
                 ) -> ExecutionPlan:
    """The plan of ``config`` (an :class:`EngineConfig`) on ``device`` (a
    Warp device) for B = ``n_systems`` systems of N = ``n_per_system``
    bubbles in cubes of sides ``box_lengths`` (B,), the largest radius
    ``radius_max`` (⟨R⟩). The one place where "auto" is decided."""
    tuning = config.tuning
    dtype = wp.float32 if config.precision == "float32" else wp.float64
    n_total = n_systems * n_per_system
    lanes = partner_lanes(device, n_total, config.tuning.partner_lanes)
    fast = fast_math_for(config.tuning.fast_math, device, dtype)
    sum_block = sum_block_size(device, lanes, n_per_system, tuning.sum_block_threads) if config.tuning.block_sums else 0

    # system blocks: where they may step these systems at all (per call, a
    # step that blocks.py makes: Heun, no displacement cap, no bubble pass)
    blocks = bool(config.tuning.system_blocks) and config.skin != 0.0 and n_per_system <= SYSTEM_BLOCKS_MAX and (
        config.tuning.system_blocks is True or device.is_cpu or n_per_system <= BLOCK_THREADS_MAX)

    # who decides the rebuilds, as asked (a hash grid, below, cannot be skipped)
    if config.tuning.list_rebuilds != "auto":
        device_decides = config.tuning.list_rebuilds == "device"
    else:
        device_decides = (tuning.device_rebuilds and device.is_cuda and config.skin != 0.0
                          and config.tuning.list_build != "grid"
                          and n_total > GRAPH_AUTO_MAX)
    # the per-step kernels step with the device's decisions (system blocks,
    # where they may run, decide in their own way)
    steps_on_device = device_decides and not blocks
    if config.skin != "auto":
        skin = float(config.skin)
    else:
        skin = SKIN_AUTO_DEVICE if steps_on_device else SKIN_AUTO

    # packed gathers: "auto" gives them to system blocks on a GPU, which keep
    # the points themselves, and to the per-step kernels where the device
    # decides the rebuilds, whose folded Heun step packs once a step (the
    # walk at t writes r* packed). Elsewhere the per-step kernels would pack
    # before every evaluation, which costs more than the gathers save
    # (docs/bench/HISTORY.md, v10 and v11)
    folds = (tuning.fold_heun and lanes == 1 and config.integrator == "heun"
             and config.tuning.dissipative_stress == "forces")  # the steps that fold (but relax's)
    packed = config.tuning.packed_gathers
    packed_steps = packed is True or (packed == "auto" and not device.is_cpu and folds and steps_on_device)
    packed_blocks = packed is True or (packed == "auto" and not device.is_cpu and blocks)

    # the list's layout: "auto" stores it by columns wherever one thread walks
    # a bubble's partners (system blocks, and the per-step kernels with one
    # lane: a warp's threads then read one line of the list, not 32); by rows
    # where the per-step kernels give a bubble many lanes
    if config.tuning.list_layout != "auto":
        layout = config.tuning.list_layout
    else:
        layout = "columns" if lanes == 1 or blocks else "rows"
    method = list_build_method(device, grid_dimension(box_lengths, 2.0 * float(radius_max) + skin),
                               config.tuning.list_build, device_decides)
    device_decides = device_decides and method in ("cells", "all-pairs")  # "auto" on a hash grid: the host
    # "auto": system blocks rebuild an expired list themselves where the host
    # builds it without a grid too (every other bubble of the system tested:
    # small systems on a GPU)
    block_rebuilds = (method == "all-pairs") if config.tuning.block_rebuilds == "auto" else config.tuning.block_rebuilds

    # graphs: a list rebuilt at every evaluation (skin 0) is the plain path.
    # "auto": graphs (CUDA graphs; Warp's CPU graphs replay in C++) where
    # launches cost more than the work, i.e. below GRAPH_AUTO_MAX bubbles in
    # all (a large system's list expires every few steps somewhere, and
    # replayed chunks would mostly be undone), and at every size where the
    # device decides: no chunk is then undone but for an overflow
    graphs = bool(config.tuning.graph) and skin != 0.0 and (
        config.tuning.graph is True or n_total <= GRAPH_AUTO_MAX or (device_decides and tuning.device_graphs))

    interval = config.tuning.sort_interval
    if interval == "auto":
        interval = SORT_INTERVAL_AUTO if n_per_system >= SORT_AUTO_MIN else 0

    return ExecutionPlan(
        device=device.alias, precision=config.precision, n_systems=int(n_systems), n_per_system=int(n_per_system),
        lanes=lanes, sum_block=sum_block, fast_math=fast, skin=skin, list_build=method, list_layout=layout,
        list_rebuilds="device" if device_decides else "host", system_blocks=blocks, block_rebuilds=block_rebuilds,
        graphs=graphs, packed_steps=packed_steps, packed_blocks=packed_blocks,
        fold_heun=tuning.fold_heun and device_decides and lanes == 1 and config.integrator == "heun",
        sort_interval=int(interval), tuning=tuning)
