"""Loads of array elements without Warp's index arithmetic, for the
neighbour walks' gathers.

``a[i]`` in a Warp kernel wraps a negative index (``i += shape``) and forms
the address with a 64-bit multiplication by the stride: on a GPU some ten
instructions before each gather can issue, on the critical path from the
list entry to the partner's data. The walks' indices are never negative, so
``load_func(dtype)(a, i)`` reads ``a[i]`` with one widening multiply-add
(``load_func(dtype, 2)(a, i, j)`` reads ``a[i, j]``, for any strides, so a
list stored by rows or by columns alike; a float32 (x, y, z, R) point comes
in one 128-bit load). The value is the same, so results
are the same to the last bit. On the CPU they are Warp's own indexing. Bounds are still asserted in Warp's debug
mode (``wp.config.mode = "debug"``), where ``assert`` is compiled in.
"""

import warp as wp

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})

# CUDA: the byte offset i * stride as one 32 x 32 -> 64-bit multiply
# (mul.wide.s32). The CPU keeps Warp's own indexing: there the raw load
# showed no gain.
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

# A float32 (x, y, z, R) point in one 128-bit load (ld.global.v4.f32).
# Warp's vec4f is aligned to 4 bytes, so reading it as such compiles to four
# 32-bit loads, four L1 requests per partner. The point arrays are
# contiguous and 256-byte aligned (asserted where simulation.py allocates
# them), so every point is 16-byte aligned. A plain load, not __ldg: system
# blocks write the points they read within one launch.
_LOAD_VEC4F = """
#if defined(__CUDA_ARCH__)
    assert(i >= 0 && i < a.shape[0] && a.strides[0] == 16);
    const float4 q = reinterpret_cast<const float4*>(a.data)[i];
    return wp::vec4f(q.x, q.y, q.z, q.w);
#else
    return wp::index(a, i);
#endif
"""


def _native_load(dtype, ndim, snippet):
    # one overload of `load` per element type (Warp picks it by the array's
    # type); the decorator stays literal: Warp reads a native function's
    # return type only under ``@wp.func_native(...)`` written out
    if ndim == 1:
        @wp.func_native(snippet)
        def load(a: wp.array(dtype=dtype), i: int) -> dtype:
            ...
    else:
        @wp.func_native(snippet)
        def load(a: wp.array2d(dtype=dtype), i: int, j: int) -> dtype:
            ...
    return load


#: (element type, dimensions) -> load, for the types the walks gather
_LOADS = {(dtype, ndim): _native_load(dtype, ndim, snippet) for dtype, ndim, snippet in (
    (wp.float32, 1, _LOAD_1D.replace("TYPE", "float")),
    (wp.float64, 1, _LOAD_1D.replace("TYPE", "double")),
    (wp.int32, 1, _LOAD_1D.replace("TYPE", "wp::int32")),
    (wp.vec3f, 1, _LOAD_1D.replace("TYPE", "wp::vec3f")),
    (wp.vec3d, 1, _LOAD_1D.replace("TYPE", "wp::vec3d")),
    (wp.vec4f, 1, _LOAD_VEC4F),
    (wp.vec4d, 1, _LOAD_1D.replace("TYPE", "wp::vec4d")),
    (wp.int32, 2, _LOAD_2D.replace("TYPE", "wp::int32")),
)}


def load_func(dtype, ndim=1):
    """``load(a, i)`` (``ndim`` 1) or ``load(a, i, j)`` (``ndim`` 2): the
    element of a ``dtype`` array at non-negative indices."""
    for (known, dims), load in _LOADS.items():
        if dims == ndim and wp.types.types_equal(dtype, known):
            return load
    raise TypeError(f"no raw load for a {ndim}-d array of {dtype!r}")
