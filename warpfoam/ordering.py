"""Bubbles sorted by cell: storage order that follows space.

A neighbour loop reads the positions, radii and contact numbers of each
bubble's partners. When bubbles that are close in space are also close in
memory, the threads of one warp (or one CPU cache line) share those reads;
when they are not (a random start, or a long run whose bubbles have mixed),
every partner is a separate trip to L2 or DRAM. ``BubbleOrder`` re-sorts the
bubbles of each system along a Morton (Z-order) curve of their scaled
positions, 2^10 cells per axis, and permutes every per-bubble array
accordingly.

The permutation stays inside each system: system b keeps indices
[b·N, (b+1)·N). ``order[k]`` is the bubble (its index in the order the
simulation was given) now stored at k, so results go back to the user's
order on the host with ``to_user``.

Sorting is a relabelling: it changes no position, only the order in which
float sums over partners are taken, so a sorted run follows the unsorted one
to round-off. The list must be rebuilt after a sort (its indices are stale).
"""

import functools

import numpy as np
import warp as wp

from .device import engine_kernel, vec3_type

wp.set_module_options({"enable_backward": False})

#: Morton cells per axis: 2^MORTON_BITS (cells of ~0.15 mean radii at N = 10^6)
MORTON_BITS = 10


@wp.func
def spread_bits(v: wp.int64):
    """The low 10 bits of v spread to every third bit (bit k → bit 3k)."""
    x = v & wp.int64(0x3FF)
    x = (x | (x << wp.int64(16))) & wp.int64(0x30000FF)
    x = (x | (x << wp.int64(8))) & wp.int64(0x300F00F)
    x = (x | (x << wp.int64(4))) & wp.int64(0x30C30C3)
    x = (x | (x << wp.int64(2))) & wp.int64(0x9249249)
    return x


def _keys_kernel(dtype):
    vec3 = vec3_type(dtype)
    cells = dtype(2**MORTON_BITS)
    top_cell = 2**MORTON_BITS - 1
    system_shift = 3 * MORTON_BITS

    @engine_kernel()
    def morton_keys(
        positions: wp.array(dtype=vec3),
        box_length: wp.array(dtype=dtype),
        n_per_system: int,
        keys: wp.array(dtype=wp.int64),
        values: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        b = i // n_per_system
        s = positions[i] * (cells / box_length[b])
        top = wp.int64(top_cell)
        cx = wp.clamp(wp.int64(wp.floor(s[0])), wp.int64(0), top)
        cy = wp.clamp(wp.int64(wp.floor(s[1])), wp.int64(0), top)
        cz = wp.clamp(wp.int64(wp.floor(s[2])), wp.int64(0), top)
        code = spread_bits(cx) | (spread_bits(cy) << wp.int64(1)) | (spread_bits(cz) << wp.int64(2))
        # the system in the high bits: a system's bubbles stay in its own range
        keys[i] = (wp.int64(b) << wp.int64(system_shift)) | code
        values[i] = i

    return morton_keys


@functools.cache
def _kernels(dtype):
    """(Morton keys, gathers of vec3, scalar and int32 arrays) for ``dtype``."""
    vec3 = vec3_type(dtype)

    @engine_kernel()
    def gather_vec3(source: wp.array(dtype=vec3), permutation: wp.array(dtype=wp.int32),
                    out: wp.array(dtype=vec3)):
        k = wp.tid()
        out[k] = source[permutation[k]]

    @engine_kernel()
    def gather_scalar(source: wp.array(dtype=dtype), permutation: wp.array(dtype=wp.int32),
                      out: wp.array(dtype=dtype)):
        k = wp.tid()
        out[k] = source[permutation[k]]

    @engine_kernel()
    def gather_int(source: wp.array(dtype=wp.int32), permutation: wp.array(dtype=wp.int32),
                   out: wp.array(dtype=wp.int32)):
        k = wp.tid()
        out[k] = source[permutation[k]]

    return _keys_kernel(dtype), gather_vec3, gather_scalar, gather_int


class BubbleOrder:
    """The storage order of B systems of N bubbles, and the means to re-sort it.

    Attributes:
        order: int32 (B·N,) device array; ``order[k]`` is the given index of
            the bubble stored at k (identity until the first sort).
        sorts: sorts done so far.
        identity: whether the storage order is the given order.
    """

    def __init__(self, *, n_systems, n_per_system, dtype, device):
        self.n_systems, self.n_per_system = n_systems, n_per_system
        self.n_total = n_systems * n_per_system
        self.dtype, self.device = dtype, device
        n = self.n_total
        self.order = wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=device)
        self.sorts = 0
        self.identity = True  # storage order = given order: results need no permutation
        self._keys = self._values = None  # allocated at the first sort: runs that never sort pay nothing
        self._host = None  # host copy of ``order``, read once per sort rather than per result
        # the system index above the Morton bits: only as many passes as the keys have bits
        self._end_bit = 3 * MORTON_BITS + max(1, int(n_systems - 1).bit_length())

    def sort(self, positions, box_length, vec3_arrays, scalar_arrays, int_arrays):
        """Sort by Morton cell of ``positions`` (which must lie in [0, L)³) and
        permute ``positions``, every array in the three lists and ``order``, in
        place (graphs that hold these arrays stay valid)."""
        keys_kernel, gather_vec3, gather_scalar, gather_int = _kernels(self.dtype)
        n, d = self.n_total, self.device
        if self._keys is None:
            self._keys = wp.empty(2 * n, dtype=wp.int64, device=d)
            self._values = wp.empty(2 * n, dtype=wp.int32, device=d)
            self._scratch_vec3 = wp.empty(n, dtype=vec3_type(self.dtype), device=d)
            self._scratch_scalar = wp.empty(n, dtype=self.dtype, device=d)
            self._scratch_int = wp.empty(n, dtype=wp.int32, device=d)
        wp.launch(keys_kernel, dim=n, inputs=[positions, box_length, self.n_per_system],
                  outputs=[self._keys, self._values], device=d)
        wp.utils.radix_sort_pairs(self._keys, self._values, n, end_bit=self._end_bit)
        permutation = self._values[:n]
        for kernel, scratch, arrays in ((gather_vec3, self._scratch_vec3, [positions] + list(vec3_arrays)),
                                        (gather_scalar, self._scratch_scalar, scalar_arrays),
                                        (gather_int, self._scratch_int, list(int_arrays) + [self.order])):
            for a in arrays:
                wp.launch(kernel, dim=n, inputs=[a, permutation], outputs=[scratch], device=d)
                wp.copy(a, scratch)
        self.sorts += 1
        self.identity = False
        self._host = None

    def set(self, order: np.ndarray):
        """Adopt a stored order (a checkpoint's); the arrays must already be in it."""
        order = np.asarray(order, dtype=np.int32).ravel()
        n = self.n_per_system
        systems = np.arange(self.n_total) // n
        if order.shape != (self.n_total,) or not np.array_equal(np.sort(order), np.arange(self.n_total)) \
                or not np.array_equal(order // n, systems):
            raise ValueError(f"bubble_order must be a permutation of 0..{self.n_total - 1} that keeps each "
                             f"system's bubbles in its own range of {n}")
        self.order.assign(order)
        self.identity = bool(np.array_equal(order, np.arange(self.n_total)))
        self._host = None

    def host(self) -> np.ndarray:
        """``order`` on the host (read-only; copied from the device once per sort)."""
        if self._host is None:
            self._host = self.order.numpy().copy()
            self._host.setflags(write=False)
        return self._host


def to_user(values: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Per-bubble ``values`` (B·N, …) in storage order → the given order."""
    out = np.empty_like(values)
    out[order] = values
    return out


def to_storage(values: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Per-bubble ``values`` (B·N, …) in the given order → storage order."""
    return values[order]
