"""Neighbour lists from ``wp.HashGrid`` or cell bins, periodic and Lees–Edwards aware.

Scheme (argued here once):

* The grid stores *scaled* coordinates s = r / L ∈ [0, 1)³ with a cell width
  of exactly 1/dims. Warp wraps cell indices modulo the grid's dimensions,
  so in scaled space the box is always an exact multiple of the cell width
  and x and z periodicity comes from the grid itself. Scaling also lets
  systems of different L (a sweep over φ) share one grid: each bubble's
  system is its group (grouped grids, Warp ≥ 1.16), and a query visits
  only its own system's points.
* In y the periodic image is sheared, so a plain query near y = 0 would look
  at the wrong x under the box above. A bubble within reach of a y face is
  queried again at its own Lees–Edwards image, r_i ± (Δ, L, 0). Each query
  filters candidates by the distance with x and z wrapped and y left as is,
  so a query only accepts partners at its own image level and no pair is
  found twice (L > 2 × reach makes the image of a pair unique).
* A query returns every point of the overlapped cells, unfiltered: the
  distance test is ours. Warp caps traversal at one pass over each axis, so
  a grid with fewer cells an axis than a query spans (fewer than 3 cells a
  reach wide, or 2n + 1 of a reach / n, ``grid_subdivision``) visits no
  cell twice.
* The list is a full list (i sees j and j sees i), each bubble's partners
  sorted by index: per-bubble sums then need no atomics and come out in one
  fixed order, so a run is reproducible bit for bit on the CPU, and a system
  gives the same numbers alone or in a batch.

Small systems on a GPU build their lists without the grid ("all-pairs"):
a bubble's 32 lanes test every bubble of its system, 32 candidates a round,
and a prefix sum over the round's hits writes them in ascending order. A
system of a few hundred bubbles fills only 3 cells an axis, so a grid query
visits the whole system anyway, one candidate after another in one thread;
the lanes take the same tests 32 at a time. With L > 2 × reach the minimum
image finds exactly the pairs the image queries do, so both builds give the
same list (up to pairs within rounding of the listing cut R_i + R_j + skin,
which the two compute in a different order across a y face; such a pair is a
skin away from contact).

Cell bins ("cells"): the same queries over fixed-capacity bins of the same
cells, filled with one atomic per bubble and read back by plain kernels. A
build made of plain kernels can be launched at every evaluation and do
nothing unless the list has expired (``launch_decided_build``), so that the
device decides the rebuilds without a host read; a hash-grid build (a radix
sort) cannot. x and z cell indices wrap; y is clipped to the box (the image
query covers the y faces), and a query that spans the box visits every cell
of an axis once.

Coordinates handed to ``build`` must lie in [0, L)³ (the integrators keep
them there).
"""


import functools
import math
from types import SimpleNamespace

import numpy as np
import warp as wp

from .box import box_funcs
from .device import engine_kernel, vec3_type

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})

#: relative and absolute padding of a query beyond the reach, so that
#: rounding in the scaled coordinates can never drop a true partner
QUERY_PADDING = (1e-4, 1e-6)


@wp.func
def finish_list(i: int, count: int, capacity: int, neighbours: wp.array2d(dtype=wp.int32),
                neighbour_count: wp.array(dtype=wp.int32), overflow: wp.array(dtype=wp.int32)):
    """Bubble i's ``count`` partners found (the first ``capacity`` stored):
    sorted, counted, and an overflow reported."""
    stored = wp.min(count, capacity)
    # canonical order (ascending j): sums over partners then come out the
    # same whatever the grid's layout, the batch or the device's threads
    for a in range(1, stored):
        key = neighbours[i, a]
        c = a - 1
        while c >= 0 and neighbours[i, c] > key:
            neighbours[i, c + 1] = neighbours[i, c]
            c -= 1
        neighbours[i, c + 1] = key
    neighbour_count[i] = stored
    if count > capacity:
        wp.atomic_max(overflow, 0, count)


@functools.cache
def query_funcs(dtype):
    """The pieces both grid builds share (the hash grid's and the cell
    bins'): a bubble's image query near a y face, and the filter of a
    candidate with x and z wrapped and y as it is."""
    vec3 = vec3_type(dtype)
    box = box_funcs(dtype)
    zero = dtype(0.0)

    @wp.func
    def image_query(p: vec3, reach: dtype, L: dtype, off: dtype, image: int):
        """(whether bubble p is queried at Lees–Edwards image ``image`` in
        -1, 0, 1, the query point): image 0 always, ±1 within reach of the
        y face it crosses."""
        level = dtype(image)
        wanted = image == 0
        if image == 1 and p[1] < reach:
            wanted = True
        if image == -1 and p[1] > L - reach:
            wanted = True
        return wanted, p + vec3(level * off, level * L, zero)

    @wp.func
    def add_candidate(i: int, j: int, q: vec3, radius_i: dtype, positions: wp.array(dtype=vec3),
                      radii: wp.array(dtype=dtype), L: dtype, skin: dtype, capacity: int,
                      neighbours: wp.array2d(dtype=wp.int32), count: int):
        """``count`` with j added where it is a partner of i queried at q
        (the first ``capacity`` stored)."""
        found = count
        if j != i:
            d = box.periodic_xz(q - positions[j], L)
            cut = radius_i + radii[j] + skin
            if wp.dot(d, d) < cut * cut:
                if found < capacity:
                    neighbours[i, found] = j
                found += 1
        return found

    return SimpleNamespace(image_query=image_query, add_candidate=add_candidate)


@functools.cache
def neighbour_kernels(dtype):
    vec3 = vec3_type(dtype)
    queries = query_funcs(dtype)
    pad_rel, pad_abs = dtype(1.0 + QUERY_PADDING[0]), dtype(QUERY_PADDING[1])
    zero = dtype(0.0)

    @engine_kernel()
    def scale_positions(
        positions: wp.array(dtype=vec3),
        box_length: wp.array(dtype=dtype),
        n_per_system: int,
        scaled: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        scaled[i] = positions[i] / box_length[i // n_per_system]

    @engine_kernel()
    def build_list(
        grid: wp.uint64,
        positions: wp.array(dtype=vec3),
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        offset: wp.array(dtype=dtype),
        n_per_system: int,
        radius_max: dtype,
        skin: dtype,
        capacity: int,
        neighbours: wp.array2d(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        overflow: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        b = i // n_per_system
        L = box_length[b]
        off = offset[b]
        p = positions[i]
        radius_i = radii[i]
        reach = radius_i + radius_max + skin
        query_radius = (reach / L) * pad_rel + pad_abs
        count = int(0)
        for image in range(-1, 2):
            wanted, q = queries.image_query(p, reach, L, off, image)
            if wanted:
                query = wp.hash_grid_query(grid, q / L, query_radius, b)
                j = int(0)
                while wp.hash_grid_query_next(query, j):
                    count = queries.add_candidate(i, j, q, radius_i, positions, radii, L, skin, capacity, neighbours,
                                                  count)
        finish_list(i, count, capacity, neighbours, neighbour_count, overflow)

    @engine_kernel()
    def reset_tracking(
        guard: wp.array(dtype=wp.int32),
        strain: wp.array(dtype=wp.float64),
        n_systems: int,
        displacement: wp.array(dtype=vec3),
        strain_at_build: wp.array(dtype=wp.float64),
        rebuild: wp.array(dtype=wp.int32),
        build_count: wp.array(dtype=wp.int32),
        cell_count: wp.array(dtype=wp.int32),
    ):
        # launched over max(bubbles, cells); a no-op unless guard[0] (a build was made)
        i = wp.tid()
        if guard[0] == 0:
            return
        if i < displacement.shape[0]:
            displacement[i] = vec3(zero, zero, zero)
        if i < n_systems:
            strain_at_build[i] = strain[i]
        # the bins empty for the next build (cell lists)
        if i < cell_count.shape[0]:
            cell_count[i] = 0
        if i == 0:
            rebuild[0] = 0
            build_count[0] = build_count[0] + 1  # counted on the device: graphs replay builds too

    return scale_positions, build_list, reset_tracking


@wp.kernel
def decide_build(rebuild: wp.array(dtype=wp.int32), building: wp.array(dtype=wp.int32)):
    """One thread: this evaluation builds the list if it has expired. The
    build's kernels read ``building``, which nothing else writes while they
    run (``rebuild`` is cleared here, before them)."""
    building[0] = rebuild[0]
    rebuild[0] = 0


@wp.func
def wrapped_cell(c: int, dims: int):
    return ((c % dims) + dims) % dims


@functools.cache
def cell_kernels(dtype):
    """(bin_bubbles, build_list_cells): the list from fixed-capacity cell
    bins, written in plain kernels that do nothing unless ``guard[0]``, so
    that the device itself can decide at every evaluation whether to build
    (no host read, and a graph may hold the build)."""
    vec3 = vec3_type(dtype)
    queries = query_funcs(dtype)
    pad_rel, pad_abs = dtype(1.0 + QUERY_PADDING[0]), dtype(QUERY_PADDING[1])

    @wp.func
    def periodic_cells(s: dtype, rs: dtype, fd: dtype, dims: int):
        """(first, last) cell of a wrapped axis that [s - rs, s + rs] overlaps
        (unwrapped; every cell once where it spans the axis)."""
        lo, hi = int(wp.floor((s - rs) * fd)), int(wp.floor((s + rs) * fd))
        if hi - lo + 1 >= dims:
            lo, hi = 0, dims - 1
        return lo, hi

    @wp.func
    def cell_index(s: dtype, dims: int):
        # s = x / L in [0, 1); rounding at the top stays in the last cell
        return wp.clamp(int(wp.floor(s * dtype(dims))), 0, dims - 1)

    @engine_kernel()
    def bin_bubbles(
        guard: wp.array(dtype=wp.int32),
        positions: wp.array(dtype=vec3),
        box_length: wp.array(dtype=dtype),
        n_per_system: int,
        dims: int,
        cell_count: wp.array(dtype=wp.int32),
        cell_bubbles: wp.array2d(dtype=wp.int32),
        bin_overflow: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        if guard[0] == 0:
            return
        b = i // n_per_system
        s = positions[i] / box_length[b]
        cell = ((b * dims + cell_index(s[2], dims)) * dims + cell_index(s[1], dims)) * dims + cell_index(s[0], dims)
        slot = wp.atomic_add(cell_count, cell, 1)
        if slot < cell_bubbles.shape[1]:
            cell_bubbles[cell, slot] = i
        else:
            wp.atomic_max(bin_overflow, 0, slot + 1)

    @engine_kernel()
    def build_list_cells(
        guard: wp.array(dtype=wp.int32),
        positions: wp.array(dtype=vec3),
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        offset: wp.array(dtype=dtype),
        n_per_system: int,
        dims: int,
        radius_max: dtype,
        skin: dtype,
        capacity: int,
        cell_count: wp.array(dtype=wp.int32),
        cell_bubbles: wp.array2d(dtype=wp.int32),
        neighbours: wp.array2d(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        overflow: wp.array(dtype=wp.int32),
    ):
        # the same queries as build_list (an image query near a y face, x and
        # z wrapped, y not), over the cells the padded reach overlaps: x and z
        # wrapped (every cell once where the reach spans the box), y clipped
        i = wp.tid()
        if guard[0] == 0:
            return
        b = i // n_per_system
        L = box_length[b]
        off = offset[b]
        p = positions[i]
        radius_i = radii[i]
        reach = radius_i + radius_max + skin
        rs = (reach / L) * pad_rel + pad_abs  # scaled, padded
        fd = dtype(dims)
        slots = cell_bubbles.shape[1]
        count = int(0)
        for image in range(-1, 2):
            wanted, q = queries.image_query(p, reach, L, off, image)
            if wanted:
                s = q / L
                x_lo, x_hi = periodic_cells(s[0], rs, fd, dims)
                z_lo, z_hi = periodic_cells(s[2], rs, fd, dims)
                y_lo = wp.max(int(wp.floor((s[1] - rs) * fd)), 0)
                y_hi = wp.min(int(wp.floor((s[1] + rs) * fd)), dims - 1)
                for cz in range(z_lo, z_hi + 1):
                    for cy in range(y_lo, y_hi + 1):
                        row = ((b * dims + wrapped_cell(cz, dims)) * dims + cy) * dims
                        for cx in range(x_lo, x_hi + 1):
                            cell = row + wrapped_cell(cx, dims)
                            filled = wp.min(cell_count[cell], slots)
                            for k in range(filled):
                                count = queries.add_candidate(i, cell_bubbles[cell, k], q, radius_i, positions,
                                                              radii, L, skin, capacity, neighbours, count)
        finish_list(i, count, capacity, neighbours, neighbour_count, overflow)

    return bin_bubbles, build_list_cells


@functools.cache
def listed_func(dtype):
    """listed(r_i, R_i, r_j, R_j, L, offset, skin): whether the all-pairs
    builds list the pair (minimum image closer than R_i + R_j + skin)."""
    vec3 = vec3_type(dtype)
    box = box_funcs(dtype)

    @wp.func
    def listed(p: vec3, radius_i: dtype, q: vec3, radius_j: dtype, L: dtype, off: dtype, skin: dtype):
        d = box.le_min_image(p - q, L, off)
        cut = radius_i + radius_j + skin
        return wp.dot(d, d) < cut * cut

    return listed


@functools.cache
def all_pairs_func(dtype):
    """``all_pairs_list``: bubble i's list by one thread, every other bubble
    of its system tested in ascending order (the all-pairs build with one
    lane; system blocks rebuild a system's list with it)."""
    vec3 = vec3_type(dtype)
    listed = listed_func(dtype)

    @wp.func
    def all_pairs_list(i: int, first: int, last: int, positions: wp.array(dtype=vec3),
                       radii: wp.array(dtype=dtype), L: dtype, off: dtype, skin: dtype, capacity: int,
                       neighbours: wp.array2d(dtype=wp.int32)):
        """Partners found (the first ``capacity`` stored in ``neighbours[i]``)."""
        p = positions[i]
        radius_i = radii[i]
        count = int(0)
        for j in range(first, last):
            if j != i:
                if listed(p, radius_i, positions[j], radii[j], L, off, skin):
                    if count < capacity:
                        neighbours[i, count] = j
                    count += 1
        return count

    return all_pairs_list


@functools.cache
def all_pairs_kernel(dtype, lanes):
    """``build_list_all_pairs`` for ``lanes`` threads per bubble (a block each)."""
    vec3 = vec3_type(dtype)
    listed = listed_func(dtype)
    one_lane = all_pairs_func(dtype)

    @engine_kernel()
    def build_list_all_pairs(
        guard: wp.array(dtype=wp.int32),
        positions: wp.array(dtype=vec3),
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        offset: wp.array(dtype=dtype),
        n_per_system: int,
        skin: dtype,
        capacity: int,
        neighbours: wp.array2d(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        overflow: wp.array(dtype=wp.int32),
    ):
        i, lane = int(0), int(0)
        if wp.static(lanes > 1):
            i, lane = wp.tid()
        else:
            i = wp.tid()
        # a no-op unless guard[0]; every thread of a block returns together
        if guard[0] == 0:
            return
        b = i // n_per_system
        first = b * n_per_system
        last = first + n_per_system
        L = box_length[b]
        off = offset[b]
        count = int(0)
        if wp.static(lanes == 1):
            count = one_lane(i, first, last, positions, radii, L, off, skin, capacity, neighbours)
        else:
            p = positions[i]
            radius_i = radii[i]
            for start in range(first, last, lanes):
                j = start + lane
                hit = int(0)
                if j < last and j != i:
                    hit = int(listed(p, radius_i, positions[j], radii[j], L, off, skin))
                # this lane's place among the round's hits, in ascending j
                hits = wp.tile(hit)
                slot = count + wp.untile(wp.tile_scan_inclusive(hits)) - hit
                count += wp.tile_sum(hits)[0]
                if hit != 0 and slot < capacity:
                    neighbours[i, slot] = j
        if lane == 0:
            neighbour_count[i] = wp.min(count, capacity)
            if count > capacity:
                wp.atomic_max(overflow, 0, count)

    return build_list_all_pairs


#: lanes of the all-pairs build, and the most grid cells an axis at which
#: "auto" builds without the grid (at 3 a query visits the whole system)
ALL_PAIRS_LANES = 32
ALL_PAIRS_AUTO_MAX_CELLS = 3
LIST_BUILDS = ("auto", "grid", "cells", "all-pairs")
#: who decides at each evaluation whether the list is rebuilt
LIST_REBUILDS = ("auto", "host", "device")
LIST_LAYOUTS = ("rows", "columns")


def list_build_method(device, grid_cells, method="auto", device_decides=False) -> str:
    """"grid", "cells" or "all-pairs": "auto" gives all-pairs on a GPU when
    the grid would have at most 3 cells an axis (``grid_cells``), where every
    grid query walks the whole system one candidate at a time; elsewhere the
    cell bins where the device decides the rebuilds (``device_decides``: a
    build it can skip), else the hash grid."""
    if method not in LIST_BUILDS:
        raise ValueError(f"list_build must be one of {LIST_BUILDS}, got {method!r}")
    if method == "auto":
        if device.is_cuda and grid_cells <= ALL_PAIRS_AUTO_MAX_CELLS:
            return "all-pairs"
        return "cells" if device_decides else "grid"
    return method


def grid_dimension(box_lengths, reach_max: float) -> int:
    """Cells per axis: the largest count whose width (in scaled units) still
    covers the longest reach in the smallest box."""
    return max(1, int(math.floor(float(np.min(box_lengths)) / (reach_max * (1.0 + 2 * QUERY_PADDING[0])))))


#: a list is declared expired when the worst-case closing of a left-out pair
#: reaches this fraction of the skin (margin for the Heun predictor's point)
SKIN_TRIGGER = 0.9


class NeighbourList:
    """A full Verlet list of B systems of N bubbles.

    Partners are listed up to R_i + R_j + skin. The integrators accumulate
    each bubble's non-affine displacement since the build and raise
    ``rebuild`` when a pair left out could have come into contact (see
    ``dynamics.list_expired``); the list is then rebuilt before the next
    evaluation. With skin = 0 it is rebuilt at every evaluation.

    Who decides: the host, reading ``rebuild`` before each evaluation
    (``build``), or the device (``launch_decided_build``: the build's kernels
    launched at every evaluation, doing nothing unless ``rebuild`` is up;
    methods "cells" and "all-pairs" only, whose builds are plain kernels).
    The device's way never waits for the host; an overflow of the list or
    of the cell bins is then found later, by the caller (``overflowed``).

    Attributes:
        neighbours: int32 (B·N, capacity), partners of bubble i at
            ``[i, :neighbour_count[i]]``; stored by rows, or by columns
            (``layout="columns"``: the m-th partners of consecutive bubbles
            side by side, for loops of one thread per bubble on a GPU).
        neighbour_count: int32 (B·N,).
        capacity: partners stored per bubble; grows (with a rebuild) when a
            build overflows it.
        cell_capacity: bubbles a cell bin holds (method "cells"; the bins'
            second axis); grows likewise.

    ``grid_subdivision``: hash-grid cells per reach along each axis
    (``Tuning.grid_subdivision``); ``condition_on_rebuild``: a conditional
    build node reads ``rebuild`` itself (``Tuning.condition_on_rebuild``).
    """

    def __init__(self, *, n_systems, n_per_system, dtype, device, box_lengths, radius_max, skin, capacity=32,
                 method="auto", layout="rows", device_decides=False, grid_subdivision=1, condition_on_rebuild=True):
        self.n_systems = n_systems
        self.n_per_system = n_per_system
        self.n_total = n_systems * n_per_system
        self.dtype = dtype
        self.device = device
        self.radius_max = float(radius_max)
        self.skin = float(skin)
        self.capacity = int(capacity)
        self.dims = grid_dimension(box_lengths, 2.0 * self.radius_max + self.skin)
        self.method = list_build_method(device, self.dims, method, device_decides)
        # one lane per bubble where a block is one thread (the CPU, unless wp.config.enable_cpu_blocks)
        self.lanes = 1 if device.is_cpu and not wp.config.enable_cpu_blocks else ALL_PAIRS_LANES
        # the grid's cells per axis: whole fractions of a reach
        self.grid_dims = self.dims * int(grid_subdivision)
        self.condition_on_rebuild = bool(condition_on_rebuild)
        if self.method == "grid":
            self.grid = wp.HashGrid(self.grid_dims, self.grid_dims, self.grid_dims, device=device, dtype=dtype)
            self.grid.reserve(self.n_total, with_groups=True)
            self.scaled = wp.zeros(self.n_total, dtype=vec3_type(dtype), device=device)
            groups = np.repeat(np.arange(n_systems, dtype=np.int32), n_per_system)
            self.groups = wp.array(groups, dtype=wp.int32, device=device)
        self.n_cells = n_systems * self.grid_dims**3 if self.method == "cells" else 0
        # bins of twice the mean fill and some: a bin overflows only in dense spots (then it grows)
        bin_capacity = int(math.ceil((2.0 * n_per_system / max(1, self.grid_dims**3) + 16) / 8.0) * 8)
        self.cell_count = wp.zeros(max(1, self.n_cells), dtype=wp.int32, device=device)
        self.cell_bubbles = wp.zeros((max(1, self.n_cells), bin_capacity if self.n_cells else 1),
                                     dtype=wp.int32, device=device)
        self.bin_overflow = wp.zeros(1, dtype=wp.int32, device=device)
        self.neighbour_count = wp.zeros(self.n_total, dtype=wp.int32, device=device)
        self.overflow = wp.zeros(1, dtype=wp.int32, device=device)
        if layout not in LIST_LAYOUTS:
            raise ValueError(f"list_layout must be one of {LIST_LAYOUTS}, got {layout!r}")
        self.layout = layout
        self.neighbours = self._allocate(self.capacity)
        self.build_count = wp.zeros(1, dtype=wp.int32, device=device)
        self.displacement = wp.zeros(self.n_total, dtype=vec3_type(dtype), device=device)
        self.strain_at_build = wp.zeros(n_systems, dtype=wp.float64, device=device)
        self.rebuild = wp.ones(1, dtype=wp.int32, device=device)
        # the guard of a build the host asked for, and of one the device decides
        self._always = wp.ones(1, dtype=wp.int32, device=device)
        self.building = wp.zeros(1, dtype=wp.int32, device=device)
        # reach of a pair that can touch, and the closing that expires the list
        self.reach = 2.0 * self.radius_max + self.skin
        self.trigger = SKIN_TRIGGER * self.skin

    @property
    def cell_capacity(self) -> int:
        """Bubbles a cell bin holds (method "cells")."""
        return self.cell_bubbles.shape[1]

    @property
    def device_may_decide(self) -> bool:
        """Whether the build is made of kernels the device can skip."""
        return self.method in ("cells", "all-pairs")

    def launch_build(self, positions, radii, box_length, offset, strain, guard=None):
        """Launch a rebuild (no host synchronisation; safe inside a graph).
        ``guard``: a device flag; the build's kernels do nothing unless it is
        up (methods "cells" and "all-pairs"; default: always build)."""
        scale, build, reset = neighbour_kernels(self.dtype)
        if guard is None:
            guard = self._always
        elif not self.device_may_decide:
            raise ValueError(f"the device cannot skip a {self.method!r} build; use 'cells' or 'all-pairs'")
        if self.method == "all-pairs":
            kernel = all_pairs_kernel(self.dtype, self.lanes)
            inputs = [guard, positions, radii, box_length, offset, self.n_per_system, self.dtype(self.skin),
                      self.capacity]
            outputs = [self.neighbours, self.neighbour_count, self.overflow]
            if self.lanes > 1:
                wp.launch_tiled(kernel, dim=[self.n_total], inputs=inputs, outputs=outputs, block_dim=self.lanes,
                                device=self.device)
            else:
                wp.launch(kernel, dim=self.n_total, inputs=inputs, outputs=outputs, device=self.device)
        elif self.method == "cells":
            bin_bubbles, build_cells = cell_kernels(self.dtype)
            wp.launch(bin_bubbles, dim=self.n_total,
                      inputs=[guard, positions, box_length, self.n_per_system, self.grid_dims],
                      outputs=[self.cell_count, self.cell_bubbles, self.bin_overflow], device=self.device)
            wp.launch(build_cells, dim=self.n_total,
                      inputs=[guard, positions, radii, box_length, offset, self.n_per_system, self.grid_dims,
                              self.dtype(self.radius_max), self.dtype(self.skin), self.capacity, self.cell_count,
                              self.cell_bubbles],
                      outputs=[self.neighbours, self.neighbour_count, self.overflow], device=self.device)
        else:
            wp.launch(scale, dim=self.n_total, inputs=[positions, box_length, self.n_per_system],
                      outputs=[self.scaled], device=self.device)
            self.grid.build(self.scaled, 1.0 / self.grid_dims, groups=self.groups)
            wp.launch(build, dim=self.n_total,
                      inputs=[self.grid.id, positions, radii, box_length, offset, self.n_per_system,
                              self.dtype(self.radius_max), self.dtype(self.skin), self.capacity],
                      outputs=[self.neighbours, self.neighbour_count, self.overflow], device=self.device)
        wp.launch(reset, dim=max(self.n_total, self.n_cells), inputs=[guard, strain, self.n_systems],
                  outputs=[self.displacement, self.strain_at_build, self.rebuild, self.build_count,
                           self.cell_count], device=self.device)

    def launch_decided_build(self, positions, radii, box_length, offset, strain, conditional=False, then=None):
        """Launch a build that the device makes only if the list has expired
        (``rebuild`` up): no host read, safe inside a graph. Check
        ``overflowed`` before trusting the steps since. ``then(guard)``, if
        given, launches what must follow a build made here, guarded by
        ``guard`` (up where the build was made).

        ``conditional`` (while a CUDA graph is captured): the build's kernels
        and ``then``'s go into one conditional node on ``rebuild`` itself,
        so that a replay where nothing expired skips them instead of
        launching kernels that return at once, with no decision kernel (the
        build's reset lowers ``rebuild``, read once when the node starts;
        ``condition_on_rebuild``). Otherwise ``decide_build`` moves the flag
        into ``building``, which guards the build's kernels and ``then``'s
        (and is the node's condition)."""
        guard = self._always if conditional and self.condition_on_rebuild else self.building

        def build():
            self.launch_build(positions, radii, box_length, offset, strain, guard=guard)
            if then is not None:
                then(guard)

        if guard is self.building:
            wp.launch(decide_build, dim=1, inputs=[self.rebuild], outputs=[self.building], device=self.device)
        if conditional:
            wp.capture_if(self.rebuild if guard is self._always else self.building, on_true=build)
        else:
            build()

    def overflowed(self) -> bool:
        """Whether a build since the last ``grow`` outgrew the list or a bin
        (host read); ``grow`` then makes room."""
        return int(self.overflow.numpy()[0]) > self.capacity or int(self.bin_overflow.numpy()[0]) > 0

    @property
    def builds(self) -> int:
        """Builds so far, on every path (host sync)."""
        return int(self.build_count.numpy()[0])

    def build(self, positions, radii, box_length, offset, strain):
        """Rebuild, growing the capacity and building again if it overflowed."""
        while True:
            self.launch_build(positions, radii, box_length, offset, strain)
            if not self.overflowed():
                return
            self.grow()

    def _allocate(self, capacity):
        """The (B·N, capacity) list: its rows contiguous ("rows"), or a
        transposed view of a (capacity, B·N) array ("columns"), so that the
        m-th partners of consecutive bubbles are contiguous."""
        if self.layout == "rows":
            return wp.zeros((self.n_total, capacity), dtype=wp.int32, device=self.device)
        return wp.zeros((capacity, self.n_total), dtype=wp.int32, device=self.device).transpose()

    def partners_host(self):
        """(lists, counts) on the host: lists (B·N, capacity) int32, bubble
        i's partners in ``lists[i, :counts[i]]`` (storage order)."""
        if self.layout == "rows":
            lists = self.neighbours.numpy()
        else:
            lists = self.neighbours.transpose().numpy().T
        return np.ascontiguousarray(lists), self.neighbour_count.numpy()

    def grow(self):
        """Room for what the last builds found (list and bins), 25 % more;
        the list must then be rebuilt (its arrays are new)."""
        needed = int(self.overflow.numpy()[0])
        if needed > self.capacity:
            self.capacity = int(math.ceil(needed * 1.25 / 8.0) * 8)
            self.neighbours = self._allocate(self.capacity)
        self.overflow.zero_()
        needed = int(self.bin_overflow.numpy()[0])
        if needed > 0:
            bin_capacity = int(math.ceil(needed * 1.25 / 8.0) * 8)
            self.cell_bubbles = wp.zeros((self.n_cells, bin_capacity), dtype=wp.int32, device=self.device)
            self.cell_count.zero_()  # a failed binning leaves its counts
            self.bin_overflow.zero_()
        self.rebuild.fill_(1)
