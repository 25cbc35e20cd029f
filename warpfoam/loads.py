"""Loads of array elements without Warp's index arithmetic, for the
neighbour walks' gathers.

``a[i]`` in a Warp kernel wraps a negative index (``i += shape``) and forms
the address with a 64-bit multiplication by the stride: on a GPU some ten
instructions before each gather can issue, on the critical path from the
list entry to the partner's data. The walks' indices are never negative, so
``load_func(dtype)(a, i)`` reads ``a[i]`` with one widening multiply-add
(``load_func(dtype, 2)(a, i, j)`` reads ``a[i, j]``, for any strides, so a
list stored by rows or by columns alike). The value is the same, so results
are the same to the last bit. On the CPU they are Warp's own indexing. Bounds are still asserted in Warp's debug
mode (``wp.config.mode = "debug"``), where ``assert`` is compiled in.
"""

import warp as wp

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})

# CUDA: the byte offset i * stride as one 32 x 32 -> 64-bit multiply
# (mul.wide.s32). The CPU keeps Warp's own indexing: there the raw load
# showed no gain (1372 bubbles: 1.06-1.13x slower in three pairs of runs,
# within the noise of a VM whose runs of one engine spread by 1.4x).
_LOAD_1D = """
#if defined(__CUDA_ARCH__)
    assert(i >= 0 && i < a.shape[0]);
    long long o;
    asm("mul.wide.s32 %0, %1, %2;" : "=l"(o) : "r"(i), "r"(a.strides[0]));
    return *reinterpret_cast<const TYPE*>(reinterpret_cast<const char*>(a.data) + o);
#else
    return wp::index(a, i);
#endif
"""

_LOAD_2D = """
#if defined(__CUDA_ARCH__)
    assert(i >= 0 && i < a.shape[0] && j >= 0 && j < a.shape[1]);
    long long oi, oj;
    asm("mul.wide.s32 %0, %1, %2;" : "=l"(oi) : "r"(i), "r"(a.strides[0]));
    asm("mul.wide.s32 %0, %1, %2;" : "=l"(oj) : "r"(j), "r"(a.strides[1]));
    return *reinterpret_cast<const TYPE*>(reinterpret_cast<const char*>(a.data) + oi + oj);
#else
    return wp::index(a, i, j);
#endif
"""


# (the decorator is written out each time: Warp recognises a native
# function's return type only under a literal ``@wp.func_native(...)``)
@wp.func_native(_LOAD_1D.replace("TYPE", "float"))
def load_f32(a: wp.array(dtype=wp.float32), i: int) -> wp.float32:
    """a[i], i >= 0."""
    ...


@wp.func_native(_LOAD_1D.replace("TYPE", "double"))
def load_f64(a: wp.array(dtype=wp.float64), i: int) -> wp.float64:
    """a[i], i >= 0."""
    ...


@wp.func_native(_LOAD_1D.replace("TYPE", "wp::int32"))
def load_i32(a: wp.array(dtype=wp.int32), i: int) -> wp.int32:
    """a[i], i >= 0."""
    ...


@wp.func_native(_LOAD_1D.replace("TYPE", "wp::vec3f"))
def load_vec3f(a: wp.array(dtype=wp.vec3f), i: int) -> wp.vec3f:
    """a[i], i >= 0."""
    ...


@wp.func_native(_LOAD_1D.replace("TYPE", "wp::vec3d"))
def load_vec3d(a: wp.array(dtype=wp.vec3d), i: int) -> wp.vec3d:
    """a[i], i >= 0."""
    ...


@wp.func_native(_LOAD_1D.replace("TYPE", "wp::vec4f"))
def load_vec4f(a: wp.array(dtype=wp.vec4f), i: int) -> wp.vec4f:
    """a[i], i >= 0."""
    ...


@wp.func_native(_LOAD_1D.replace("TYPE", "wp::vec4d"))
def load_vec4d(a: wp.array(dtype=wp.vec4d), i: int) -> wp.vec4d:
    """a[i], i >= 0."""
    ...


@wp.func_native(_LOAD_2D.replace("TYPE", "wp::int32"))
def load_i32_2d(a: wp.array2d(dtype=wp.int32), i: int, j: int) -> wp.int32:
    """a[i, j], i, j >= 0, for any strides."""
    ...


_LOADS = {(wp.float32, 1): load_f32, (wp.float64, 1): load_f64, (wp.int32, 1): load_i32,
          (wp.vec3f, 1): load_vec3f, (wp.vec3d, 1): load_vec3d, (wp.vec4f, 1): load_vec4f,
          (wp.vec4d, 1): load_vec4d, (wp.int32, 2): load_i32_2d}


def load_func(dtype, ndim=1):
    """``load(a, i)`` (``ndim`` 1) or ``load(a, i, j)`` (``ndim`` 2): the
    element of a ``dtype`` array at non-negative indices."""
    for (known, dims), load in _LOADS.items():
        if dims == ndim and wp.types.types_equal(dtype, known):
            return load
    raise TypeError(f"no raw load for a {ndim}-d array of {dtype!r}")
