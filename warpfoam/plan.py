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

import warp as wp

from .blocks import BLOCK_THREADS_MAX
from .device import fast_math_for
from .forces import SUM_BLOCK, partner_lanes, sum_block_size
from .neighbours import grid_dimension, list_build_method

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


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tuning:
    """The engine's implementation choices (not "auto" settings: fixed,
    each the fastest measured where it applies). A benchmark or a test
    that measures or checks a choice against its alternative passes
    ``EngineConfig(tuning=Tuning(...))``.

    Attributes:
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
    lanes = partner_lanes(device, n_total, config.partner_lanes)
    fast = fast_math_for(config.fast_math, device, dtype)
    sum_block = sum_block_size(device, lanes, n_per_system, tuning.sum_block_threads) if config.block_sums else 0

    # system blocks: where they may step these systems at all (per call, a
    # step that blocks.py makes: Heun, no displacement cap, no bubble pass)
    blocks = bool(config.system_blocks) and config.skin != 0.0 and n_per_system <= SYSTEM_BLOCKS_MAX and (
        config.system_blocks is True or device.is_cpu or n_per_system <= BLOCK_THREADS_MAX)

    # who decides the rebuilds, as asked (a hash grid, below, cannot be skipped)
    if config.list_rebuilds != "auto":
        device_decides = config.list_rebuilds == "device"
    else:
        device_decides = (tuning.device_rebuilds and device.is_cuda and config.skin != 0.0
                          and config.list_build != "grid"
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
             and config.dissipative_stress == "forces")  # the steps that fold (but relax's)
    packed = config.packed_gathers
    packed_steps = packed is True or (packed == "auto" and not device.is_cpu and folds and steps_on_device)
    packed_blocks = packed is True or (packed == "auto" and not device.is_cpu and blocks)

    # the list's layout: "auto" stores it by columns wherever one thread walks
    # a bubble's partners (system blocks, and the per-step kernels with one
    # lane: a warp's threads then read one line of the list, not 32); by rows
    # where the per-step kernels give a bubble many lanes
    if config.list_layout != "auto":
        layout = config.list_layout
    else:
        layout = "columns" if lanes == 1 or blocks else "rows"
    method = list_build_method(device, grid_dimension(box_lengths, 2.0 * float(radius_max) + skin),
                               config.list_build, device_decides)
    device_decides = device_decides and method in ("cells", "all-pairs")  # "auto" on a hash grid: the host
    # "auto": system blocks rebuild an expired list themselves where the host
    # builds it without a grid too (every other bubble of the system tested:
    # small systems on a GPU)
    block_rebuilds = (method == "all-pairs") if config.block_rebuilds == "auto" else config.block_rebuilds

    # graphs: a list rebuilt at every evaluation (skin 0) is the plain path.
    # "auto": graphs (CUDA graphs; Warp's CPU graphs replay in C++) where
    # launches cost more than the work, i.e. below GRAPH_AUTO_MAX bubbles in
    # all (a large system's list expires every few steps somewhere, and
    # replayed chunks would mostly be undone), and at every size where the
    # device decides: no chunk is then undone but for an overflow
    graphs = bool(config.graph) and skin != 0.0 and (
        config.graph is True or n_total <= GRAPH_AUTO_MAX or (device_decides and tuning.device_graphs))

    interval = config.sort_interval
    if interval == "auto":
        interval = SORT_INTERVAL_AUTO if n_per_system >= SORT_AUTO_MIN else 0

    return ExecutionPlan(
        device=device.alias, precision=config.precision, n_systems=int(n_systems), n_per_system=int(n_per_system),
        lanes=lanes, sum_block=sum_block, fast_math=fast, skin=skin, list_build=method, list_layout=layout,
        list_rebuilds="device" if device_decides else "host", system_blocks=blocks, block_rebuilds=block_rebuilds,
        graphs=graphs, packed_steps=packed_steps, packed_blocks=packed_blocks,
        fold_heun=tuning.fold_heun and device_decides and lanes == 1 and config.integrator == "heun",
        sort_interval=int(interval), tuning=tuning)
