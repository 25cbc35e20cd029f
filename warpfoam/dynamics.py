"""Overdamped motion: mean-field drag velocities and the two integrators.

Velocity (3) with mean-field drag (2): v_i = u(r_i) + F_i / (b n_i), with
u(r) = γ̇ y x̂; a bubble with no contacts moves with the flow. The
non-affine part w_i = F_i / (b n_i) is kept on its own: it does not depend
on which periodic image a bubble is drawn in, while u does.

Relaxation (equilibration) may cap each bubble's displacement per step:
the lattice start of §2 has overlaps so large that the uncapped dynamics
would need a tiny Δt, and only the force-free end state matters there.

Integrators (§2): forward Euler, r' = r + v(t) Δt; and Heun's trapezoidal
predictor–corrector, r' = r + ½[v(t) + v*(t+Δt)] Δt with v* evaluated at the
predicted r* = r + v(t) Δt and the offset Δ(t+Δt). The predicted positions
are wrapped into the box for the neighbour search; the streaming part of v*
is then taken at the *unwrapped* predicted height y0 + v0_y Δt, so that the
corrector never averages velocities of two different images.
"""


import functools

import warp as wp

from .box import box_funcs
from .device import vec3_type

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})


@functools.cache
def dynamics_kernels(dtype):
    vec3 = vec3_type(dtype)
    box = box_funcs(dtype)
    half, zero = dtype(0.5), dtype(0.0)

    @wp.kernel
    def velocities(
        force: wp.array(dtype=vec3),
        contact_number: wp.array(dtype=wp.int32),
        positions: wp.array(dtype=vec3),
        shear_rate: wp.array(dtype=dtype),
        drag: dtype,
        n_per_system: int,
        nonaffine: wp.array(dtype=vec3),
        velocity: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        n = contact_number[i]
        w = vec3(zero, zero, zero)
        if n > 0:
            w = force[i] / (drag * dtype(n))
        nonaffine[i] = w
        velocity[i] = w + box.streaming_velocity(positions[i][1], shear_rate[i // n_per_system])

    @wp.kernel
    def euler_update(
        velocity: wp.array(dtype=vec3),
        dt: dtype,
        max_displacement: dtype,
        box_length: wp.array(dtype=dtype),
        offset_new: wp.array(dtype=dtype),
        n_per_system: int,
        positions: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        b = i // n_per_system
        step = velocity[i] * dt
        # a cap (> 0) only for relaxation, where the path does not matter
        if max_displacement > zero:
            length = wp.length(step)
            if length > max_displacement:
                step = step * (max_displacement / length)
        positions[i] = box.le_wrap(positions[i] + step, box_length[b], offset_new[b])

    @wp.kernel
    def heun_predict(
        velocity: wp.array(dtype=vec3),
        dt: dtype,
        box_length: wp.array(dtype=dtype),
        offset_new: wp.array(dtype=dtype),
        n_per_system: int,
        positions: wp.array(dtype=vec3),
        positions_start: wp.array(dtype=vec3),
        velocity_start: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        b = i // n_per_system
        p = positions[i]
        v = velocity[i]
        positions_start[i] = p
        velocity_start[i] = v
        positions[i] = box.le_wrap(p + v * dt, box_length[b], offset_new[b])

    @wp.kernel
    def heun_correct(
        positions_start: wp.array(dtype=vec3),
        velocity_start: wp.array(dtype=vec3),
        nonaffine_predicted: wp.array(dtype=vec3),
        shear_rate: wp.array(dtype=dtype),
        dt: dtype,
        box_length: wp.array(dtype=dtype),
        offset_new: wp.array(dtype=dtype),
        n_per_system: int,
        positions: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        b = i // n_per_system
        p0 = positions_start[i]
        v0 = velocity_start[i]
        y_predicted = p0[1] + v0[1] * dt  # unwrapped: same image as p0
        v1 = nonaffine_predicted[i] + box.streaming_velocity(y_predicted, shear_rate[b])
        positions[i] = box.le_wrap(p0 + (v0 + v1) * (half * dt), box_length[b], offset_new[b])

    return velocities, euler_update, heun_predict, heun_correct
