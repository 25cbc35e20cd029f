"""Device and precision selection.

Every public entry point takes ``device=`` ("cpu", "cuda", "cuda:N" or
"auto"/None) and ``precision=`` ("float32" or "float64"); nothing in warpfoam
names a device itself.
"""

from __future__ import annotations

import functools

import warp as wp

PRECISIONS = ("float32", "float64")


def init_warp() -> None:
    """Initialise Warp once; module-load chatter only at the warning level."""
    if wp.config.log_level < wp.LOG_WARNING:
        wp.config.log_level = wp.LOG_WARNING
    wp.init()


def resolve_device(device=None) -> wp.Device:
    """Return the Warp device named by ``device``.

    ``None`` or ``"auto"`` picks the first CUDA device when one is present and
    the CPU otherwise. Any other name must be one Warp knows.
    """
    init_warp()
    if device is None or device == "auto":
        return wp.get_device("cuda:0") if wp.is_cuda_available() else wp.get_device("cpu")
    if isinstance(device, wp.Device):
        return device
    if not isinstance(device, str):
        raise ValueError(f"device must be a string such as 'cpu' or 'cuda:0', got {device!r}")
    known = [d.alias for d in wp.get_devices()]
    name = "cuda:0" if device == "cuda" and "cuda:0" in known else device
    if name not in known:
        raise ValueError(f"unknown device {device!r}; available devices: {', '.join(known)} (or 'auto')")
    return wp.get_device(name)


def resolve_precision(precision: str):
    """Return the Warp scalar type for ``precision`` ("float32" or "float64")."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return wp.float32 if precision == "float32" else wp.float64


def vec3_type(dtype):
    """The 3-vector type of a Warp scalar type."""
    return wp.types.vector(3, dtype)


def mat33_type(dtype):
    """The 3x3 matrix type of a Warp scalar type."""
    return wp.types.matrix((3, 3), dtype)


def fast_math_for(setting, device, dtype) -> bool:
    """Whether kernels for ``device`` and ``dtype`` use CUDA's fast
    single-precision math: ``setting`` True or "auto" gives it for float32
    on a GPU; float64 and the CPU always compute to IEEE rules."""
    if not (isinstance(setting, bool) or setting == "auto"):
        raise ValueError(f"fast_math must be 'auto', True or False, got {setting!r}")
    return setting is not False and device.is_cuda and dtype == wp.float32


def engine_kernel(fast: bool = False, name: str | None = None):
    """The decorator of every kernel that a factory makes (one variant per
    dtype, law and option set): each variant is compiled in a module of its
    own, named by its content hash, so that building one variant never
    changes the hash of (and so never recompiles) another, and every
    process that builds the same variant finds it in Warp's kernel cache.
    ``fast``: with fast math (approximate single-precision division, square
    root and powers, denormals flushed to zero); Warp's fast_math is a
    per-module CUDA option that leaves double precision and the CPU
    untouched. ``name``: the kernel's key, for a variant that can share a
    graph with another variant of the same function (Warp's CPU graphs
    replay a launch by key and module)."""
    options = {"enable_backward": False}
    if fast:
        options["fast_math"] = True
    return functools.partial(wp.kernel, module="unique", module_options=options,
                             **({} if name is None else {"name": name}))
