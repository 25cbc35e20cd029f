"""The Lees–Edwards box: wrapping, minimum image and image velocities.

The box is a cube of side ``L``, periodic in x and z. In y it is sheared: the
image of the box above (y + L) is displaced in x by the offset
``Δ(t) = γ̇ L t`` kept modulo ``L``, and moves with an extra x-velocity
``+γ̇ L``. Every rule that involves the offset lives in this module, as
``@wp.func`` (for kernels, per precision) and as NumPy functions (for
construction and host-side checks).

Shapes and units: positions (…, 3) in mean radii; ``L`` and the offset in mean
radii; shear rate in 1/τ_d.
"""


import functools
from types import SimpleNamespace

import numpy as np
import warp as wp

from .device import engine_kernel, vec3_type

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})


@functools.cache
def box_funcs(dtype):
    """Warp functions of the Lees–Edwards box for scalar type ``dtype``."""
    vec3 = vec3_type(dtype)
    zero = dtype(0.0)

    half = dtype(0.5)

    # nearest integer as floor(x + ½): one instruction on both backends (ties,
    # at exactly L/2, are far beyond any contact and may go either way)
    @wp.func
    def nearest(x: dtype):
        return wp.floor(x + half)

    @wp.func
    def le_min_image(d: vec3, box_length: dtype, offset: dtype):
        """Minimum-image form of the separation ``d = r_i − r_j``."""
        inv = dtype(1.0) / box_length
        ky = nearest(d[1] * inv)
        dx = d[0] - ky * offset
        dy = d[1] - ky * box_length
        dx = dx - box_length * nearest(dx * inv)
        dz = d[2] - box_length * nearest(d[2] * inv)
        return vec3(dx, dy, dz)

    @wp.func
    def periodic_xz(d: vec3, box_length: dtype):
        """Minimum image in x and z only; y is left as it is."""
        inv = dtype(1.0) / box_length
        dx = d[0] - box_length * nearest(d[0] * inv)
        dz = d[2] - box_length * nearest(d[2] * inv)
        return vec3(dx, d[1], dz)

    @wp.func
    def wrap_coordinate(x: dtype, box_length: dtype):
        # floor-based modulo; the second test catches x = -tiny rounding to L
        w = x - box_length * wp.floor(x / box_length)
        if w >= box_length:
            w = w - box_length
        if w < zero:
            w = zero
        return w

    @wp.func
    def le_wrap(p: vec3, box_length: dtype, offset: dtype):
        """Bring ``p`` into [0, L)³; crossing y by k boxes shifts x by −k·Δ.

        k is corrected after the fact so that it always matches the wrap that
        y received: y/L can round to 1 for y just below L, and a shift of x
        without the matching wrap of y would move a bubble by Δ.
        """
        ky = wp.floor(p[1] / box_length)
        y = p[1] - ky * box_length
        if y >= box_length:
            y = y - box_length
            ky = ky + dtype(1.0)
        if y < zero:
            y = y + box_length
            ky = ky - dtype(1.0)
        if y >= box_length:  # y = −tiny + L rounded up to L
            y = zero
            ky = ky + dtype(1.0)
        x = p[0] - ky * offset
        return vec3(wrap_coordinate(x, box_length), y, wrap_coordinate(p[2], box_length))

    @wp.func
    def streaming_velocity(y: dtype, shear_rate: dtype):
        """Imposed flow u(r) = γ̇ y x̂."""
        return vec3(shear_rate * y, zero, zero)

    @wp.func
    def image_relative_velocity(nonaffine_i: vec3, nonaffine_j: vec3, d: vec3, shear_rate: dtype):
        """v_j − v_i for the image of j in contact, given d = r_i − r_j(image).

        v = w + γ̇ y x̂ with w the non-affine part; the image of j at height
        y_i − d_y carries the streaming velocity of that height (+γ̇L for the
        image above), so v_j(image) − v_i = w_j − w_i − γ̇ d_y x̂.
        """
        return nonaffine_j - nonaffine_i - vec3(shear_rate * d[1], zero, zero)

    @wp.func
    def set_strain(b: int, s: wp.float64, box_length: wp.array(dtype=wp.float64),
                   strain: wp.array(dtype=wp.float64), offset: wp.array(dtype=wp.float64),
                   offset_compute: wp.array(dtype=dtype)):
        """System b's strain to s, and its offset L·frac(s) derived from it
        (float64, and in the compute precision)."""
        strain[b] = s
        off = strain_offset(s, box_length[b])
        offset[b] = off
        offset_compute[b] = dtype(off)

    return SimpleNamespace(
        set_strain=set_strain,
        image_relative_velocity=image_relative_velocity,
        le_min_image=le_min_image,
        periodic_xz=periodic_xz,
        wrap_coordinate=wrap_coordinate,
        le_wrap=le_wrap,
        streaming_velocity=streaming_velocity,
    )


@wp.func
def strain_offset(strain: wp.float64, box_length: wp.float64):
    """The Lees–Edwards offset L·frac(γ) of strain γ (float64)."""
    return box_length * (strain - wp.floor(strain))


@functools.cache
def _advance_kernel(dtype):
    @engine_kernel()
    def advance_box_kernel(
        shear_rate: wp.array(dtype=wp.float64),
        box_length: wp.array(dtype=wp.float64),
        dt: wp.float64,
        strain: wp.array(dtype=wp.float64),
        offset: wp.array(dtype=wp.float64),
        offset_compute: wp.array(dtype=dtype),
        chunk_step: wp.array(dtype=wp.int32),
        offset_before: wp.array(dtype=dtype),
        step_count: wp.array(dtype=wp.int32),
    ):
        # Strain accumulates in float64 on the device (graph-safe); the offset is
        # derived from it, never accumulated, so it cannot drift.
        b = wp.tid()
        offset_before[b] = offset_compute[b]
        s = strain[b] + shear_rate[b] * dt
        strain[b] = s
        off = strain_offset(s, box_length[b])
        offset[b] = off
        offset_compute[b] = dtype(off)
        if b == 0:
            chunk_step[0] = chunk_step[0] + 1  # steps since the chunk began (see Simulation)
            step_count[0] = step_count[0] + 1  # steps made (the guard's numbering, guard.py)

    return advance_box_kernel


def advance_box(shear_rate, box_length, dt, strain, offset, offset_compute, chunk_step, offset_before, step_count):
    """Advance strain γ = γ̇ t by ``γ̇ dt`` per system and refresh the offsets.

    ``strain``, ``offset`` (float64, shape (B,)) and ``offset_compute`` (the
    same offset in the compute precision) are updated in place, the step
    counters ``chunk_step`` and ``step_count`` advanced, and the offset of time t kept in
    ``offset_before`` (compute precision) for a walk at t after the move.
    """
    wp.launch(_advance_kernel(offset_compute.dtype), dim=strain.shape[0], inputs=[shear_rate, box_length,
              wp.float64(dt)], outputs=[strain, offset, offset_compute, chunk_step, offset_before, step_count],
              device=strain.device)


# --- NumPy versions, for construction and host-side checks -----------------

def check_minimum_image(box_lengths, radius_max, skin):
    """Raise ValueError unless every box is large enough for the minimum
    image: L > 2(2 R_max + skin), so that no pair within reach has two
    images in range. ``box_lengths`` (B,), ``radius_max`` (B,) or scalar,
    ``skin`` the Verlet skin (all in <R>)."""
    box_lengths = np.atleast_1d(np.asarray(box_lengths, dtype=np.float64))
    reach = 2.0 * np.broadcast_to(np.asarray(radius_max, dtype=np.float64), box_lengths.shape) + skin
    too_small = box_lengths <= 2.0 * reach
    if too_small.any():
        b = int(np.argmax(too_small))
        raise ValueError(
            f"box_length of system {b} is {box_lengths[b]:.4g}; the minimum image needs L > 2(2 R_max + skin)"
            f" = {2 * reach[b]:.4g}: use more bubbles or a narrower size distribution")


def np_le_min_image(d, box_length, offset):
    """NumPy minimum image of separations ``d`` (…, 3)."""
    d = np.array(d, dtype=np.float64, copy=True)
    ky = np.round(d[..., 1] / box_length)
    d[..., 0] -= ky * offset
    d[..., 1] -= ky * box_length
    d[..., 0] -= box_length * np.round(d[..., 0] / box_length)
    d[..., 2] -= box_length * np.round(d[..., 2] / box_length)
    return d


def np_le_wrap(p, box_length, offset):
    """NumPy Lees–Edwards wrap of positions ``p`` (…, 3) into [0, L)³ (the
    same rule as ``le_wrap``: x shifts by −k·Δ exactly when y wraps by k)."""
    p = np.array(p, dtype=np.float64, copy=True)
    ky = np.floor(p[..., 1] / box_length)
    y = p[..., 1] - ky * box_length
    up = y >= box_length
    y[up] -= box_length
    ky[up] += 1
    down = y < 0
    y[down] += box_length
    ky[down] -= 1
    top = y >= box_length
    y[top] = 0.0
    ky[top] += 1
    p[..., 1] = y
    p[..., 0] -= ky * offset
    for axis in (0, 2):
        c = np.mod(p[..., axis], box_length)
        c[c >= box_length] -= box_length
        p[..., axis] = c
    return p
