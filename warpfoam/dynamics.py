"""Overdamped motion: mean-field drag velocities and the two integrators.

Velocities v_i = u(r_i) + w_i, w_i = F_i / (b n_i), come from the force
pass (forces.py). The non-affine part w_i is kept on its own: it does not
depend on which periodic image a bubble is drawn in, while u does.

Every update also accumulates each bubble's non-affine displacement since
the last neighbour-list build and raises the rebuild flag when a pair left
out of the list could have come into contact (``list_expired``).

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
from types import SimpleNamespace

import warp as wp

from .box import box_funcs
from .device import engine_kernel, vec3_type

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})


@functools.cache
def dynamics_funcs(dtype):
    """Per-bubble pieces of the integrators and of the list's expiry test."""
    vec3 = vec3_type(dtype)
    box = box_funcs(dtype)
    half, zero = dtype(0.5), dtype(0.0)

    @wp.func
    def list_expired(d: vec3, strain_since_build: wp.float64, reach: dtype, trigger: dtype):
        """Could a pair outside the Verlet list have come into contact?

        A pair closes by at most |d_i| + |d_j| (non-affine motion since the
        build) plus Δγ·|Δy| (the shear's relative drift), and a pair that can
        touch has |Δy| < 2R_max + 2(|d_i| + |d_j|). Testing each bubble on its
        own with 2|d_i| + Δγ(reach + 4|d_i|) covers every pair.
        """
        length = wp.length(d)
        return dtype(2.0) * length + dtype(wp.abs(strain_since_build)) * (reach + dtype(4.0) * length) >= trigger

    @wp.func
    def mark_expired(rebuild: wp.array(dtype=wp.int32), expired_at: wp.array(dtype=wp.int32),
                     chunk_step: wp.array(dtype=wp.int32), after_update: int):
        # the eager path reads `rebuild`; a replayed chunk reads `expired_at`:
        # 2m for a list that expired at the predicted point of step m (steps
        # before m were sound), 2m + 1 at its end (steps up to m were sound)
        rebuild[0] = 1
        wp.atomic_min(expired_at, 0, 2 * chunk_step[0] + after_update)

    @wp.func
    def drag_velocity(f: vec3, n: int, drag: dtype):
        """The non-affine velocity w = F / (b n) of (3); zero without contacts."""
        w = vec3(zero, zero, zero)
        if n > 0:
            w = f / (drag * dtype(n))
        return w

    @wp.func
    def velocity(w: vec3, y: dtype, rate: dtype):
        """The velocity (3), v = u(r) + w: the streaming velocity γ̇ y x̂ at
        height y plus the non-affine part."""
        return w + box.streaming_velocity(y, rate)

    @wp.func
    def heun_predictor(p0: vec3, v0: vec3, w0: vec3, dt: dtype, box_length: dtype, offset_new: dtype,
                       displacement: vec3):
        """The predicted point r* = r + v Δt (wrapped with the offset at
        t + Δt) and the displacement since the list's build that it would
        have (for the list's expiry test: the walk at r* uses the same list)."""
        return box.le_wrap(p0 + v0 * dt, box_length, offset_new), displacement + w0 * dt

    @wp.func
    def heun_corrector(p0: vec3, v0: vec3, w0: vec3, w1: vec3, rate: dtype, dt: dtype, box_length: dtype,
                       offset_new: dtype, displacement: vec3):
        """The corrected position and the displacement since the list's build."""
        y_predicted = p0[1] + v0[1] * dt  # unwrapped: same image as p0
        v1 = velocity(w1, y_predicted, rate)
        position = box.le_wrap(p0 + (v0 + v1) * (half * dt), box_length, offset_new)
        return position, displacement + (w0 + w1) * (half * dt)

    @wp.func
    def displacement_from_prediction(v0: vec3, w0: vec3, rate: dtype, dt: dtype):
        """The tracked displacement of a list built at the predicted point
        r* = r0 + v0 Δt: the corrector adds ½(w0 + w*)Δt, so it starts from
        −w0 Δt + ½γ̇ v0_y Δt² x̂ and the total is the move r' − r* since
        that build, ½(w* − w0)Δt + ½γ̇ v0_y Δt² x̂."""
        return vec3(half * rate * v0[1] * dt * dt, zero, zero) - w0 * dt

    return SimpleNamespace(list_expired=list_expired, mark_expired=mark_expired, drag_velocity=drag_velocity,
                           velocity=velocity, heun_predictor=heun_predictor,
                           heun_corrector=heun_corrector, displacement_from_prediction=displacement_from_prediction)


@functools.cache
def dynamics_kernels(dtype):
    vec3 = vec3_type(dtype)
    box = box_funcs(dtype)
    funcs = dynamics_funcs(dtype)
    list_expired, mark_expired = funcs.list_expired, funcs.mark_expired
    heun_predictor, heun_corrector = funcs.heun_predictor, funcs.heun_corrector
    displacement_from_prediction = funcs.displacement_from_prediction
    zero = dtype(0.0)

    @engine_kernel()
    def euler_update(
        velocity: wp.array(dtype=vec3),
        dt: dtype,
        max_displacement: dtype,
        box_length: wp.array(dtype=dtype),
        offset_new: wp.array(dtype=dtype),
        shear_rate: wp.array(dtype=dtype),
        strain: wp.array(dtype=wp.float64),
        strain_at_build: wp.array(dtype=wp.float64),
        reach: dtype,
        trigger: dtype,
        n_per_system: int,
        chunk_step: wp.array(dtype=wp.int32),
        force: wp.array(dtype=vec3),
        positions: wp.array(dtype=vec3),
        displacement: wp.array(dtype=vec3),
        rebuild: wp.array(dtype=wp.int32),
        expired_at: wp.array(dtype=wp.int32),
        window_max_force: wp.array(dtype=wp.float64),
    ):
        i = wp.tid()
        b = i // n_per_system
        p = positions[i]
        if max_displacement > zero:
            # relaxation: the largest |F_i| of every step since the host last
            # read it (equilibration judges the whole window, not a sample)
            f = wp.float64(wp.length(force[i]))
            if f > window_max_force[b]:  # one atomic where it can raise the maximum, not one a bubble
                wp.atomic_max(window_max_force, b, f)
        step = velocity[i] * dt
        # a cap (> 0) only for relaxation, where the path does not matter
        if max_displacement > zero:
            length = wp.length(step)
            if length > max_displacement:
                step = step * (max_displacement / length)
        positions[i] = box.le_wrap(p + step, box_length[b], offset_new[b])
        # the non-affine part of the move; a capped step counts whole (conservative)
        moved = step - box.streaming_velocity(p[1], shear_rate[b]) * dt
        if max_displacement > zero:
            if wp.length(velocity[i] * dt) > max_displacement:
                moved = step
        d = displacement[i] + moved
        displacement[i] = d
        if list_expired(d, strain[b] - strain_at_build[b], reach, trigger):
            mark_expired(rebuild, expired_at, chunk_step, 1)

    @engine_kernel()
    def heun_predict(
        velocity: wp.array(dtype=vec3),
        nonaffine: wp.array(dtype=vec3),
        dt: dtype,
        box_length: wp.array(dtype=dtype),
        offset_new: wp.array(dtype=dtype),
        strain: wp.array(dtype=wp.float64),
        strain_at_build: wp.array(dtype=wp.float64),
        displacement: wp.array(dtype=vec3),
        reach: dtype,
        trigger: dtype,
        n_per_system: int,
        chunk_step: wp.array(dtype=wp.int32),
        positions: wp.array(dtype=vec3),
        positions_start: wp.array(dtype=vec3),
        velocity_start: wp.array(dtype=vec3),
        nonaffine_start: wp.array(dtype=vec3),
        rebuild: wp.array(dtype=wp.int32),
        expired_at: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        b = i // n_per_system
        p = positions[i]
        v = velocity[i]
        w = nonaffine[i]
        positions_start[i] = p
        velocity_start[i] = v
        nonaffine_start[i] = w
        predicted, moved = heun_predictor(p, v, w, dt, box_length[b], offset_new[b], displacement[i])
        positions[i] = predicted
        # the predicted point is evaluated with the same list: check it too
        if list_expired(moved, strain[b] - strain_at_build[b], reach, trigger):
            mark_expired(rebuild, expired_at, chunk_step, 0)

    @engine_kernel()
    def heun_correct(
        positions_start: wp.array(dtype=vec3),
        velocity_start: wp.array(dtype=vec3),
        nonaffine_start: wp.array(dtype=vec3),
        nonaffine_predicted: wp.array(dtype=vec3),
        shear_rate: wp.array(dtype=dtype),
        dt: dtype,
        box_length: wp.array(dtype=dtype),
        offset_new: wp.array(dtype=dtype),
        strain: wp.array(dtype=wp.float64),
        strain_at_build: wp.array(dtype=wp.float64),
        reach: dtype,
        trigger: dtype,
        n_per_system: int,
        chunk_step: wp.array(dtype=wp.int32),
        positions: wp.array(dtype=vec3),
        displacement: wp.array(dtype=vec3),
        rebuild: wp.array(dtype=wp.int32),
        expired_at: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        b = i // n_per_system
        position, d = heun_corrector(positions_start[i], velocity_start[i], nonaffine_start[i],
                                     nonaffine_predicted[i], shear_rate[b], dt, box_length[b], offset_new[b],
                                     displacement[i])
        positions[i] = position
        displacement[i] = d
        if list_expired(d, strain[b] - strain_at_build[b], reach, trigger):
            mark_expired(rebuild, expired_at, chunk_step, 1)

    @engine_kernel()
    def restart_tracking_at_prediction(
        guard: wp.array(dtype=wp.int32),
        nonaffine_start: wp.array(dtype=vec3),
        velocity_start: wp.array(dtype=vec3),
        shear_rate: wp.array(dtype=dtype),
        dt: dtype,
        n_per_system: int,
        displacement: wp.array(dtype=vec3),
    ):
        # a list built at the predicted point; a no-op unless guard[0] (where
        # the device decided whether it built)
        i = wp.tid()
        if guard[0] == 0:
            return
        displacement[i] = displacement_from_prediction(velocity_start[i], nonaffine_start[i],
                                                       shear_rate[i // n_per_system], dt)

    return euler_update, heun_predict, heun_correct, restart_tracking_at_prediction
