"""Contact numbers, pair forces, pair energy and the contact stress.

Two neighbour loops:

* ``count_contacts``: n_i = #{j : |r_ij| < R_i + R_j}, needed first when the
  law depends on contact numbers (law (9));
* ``pair_forces``: F_i = Σ_j |F_ij| r̂_ij, the velocity (3) that follows
  from it (v_i = u(r_i) + F_i/(b n_i), kept also as its non-affine part w_i),
  and, when observables are asked for, the pair energy and the contact stress Σ_pairs r_ij ⊗ F_ij (each pair
  once: every bubble adds half of each of its pairs). For a law that needs
  no contact numbers the same loop also counts them, so contacts are found
  once per evaluation.

r_ij = r_i − r_j by Lees–Edwards minimum image. Per-system sums (energy,
stress) are accumulated in float64 whatever the compute precision, into S
partial sums per system (bubble k of a system adds to slot k mod S), so that
at most N/S bubbles ever contend for one address; the slots are summed when
the observables are read.
"""


import functools

import warp as wp

from .box import box_funcs
from .device import mat33_type, vec3_type

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})


@functools.cache
def count_kernel(dtype):
    vec3 = vec3_type(dtype)
    box = box_funcs(dtype)

    @wp.kernel
    def count_contacts(
        neighbours: wp.array(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        capacity: int,
        positions: wp.array(dtype=vec3),
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        offset: wp.array(dtype=dtype),
        n_per_system: int,
        contact_number: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        b = i // n_per_system
        L = box_length[b]
        off = offset[b]
        p = positions[i]
        radius_i = radii[i]
        n = int(0)
        for k in range(neighbour_count[i]):
            j = neighbours[i * capacity + k]
            d = box.le_min_image(p - positions[j], L, off)
            s = radius_i + radii[j]
            if wp.dot(d, d) < s * s:
                n += 1
        contact_number[i] = n

    return count_contacts


@functools.cache
def force_kernel(dtype, law):
    """The force loop for ``law``, compiled for ``dtype``."""
    vec3 = vec3_type(dtype)
    mat33 = mat33_type(dtype)
    box = box_funcs(dtype)
    pair = law.wp_pair(dtype)
    bubble = law.wp_bubble(dtype)
    count_here = not law.needs_contact_numbers
    half, zero = dtype(0.5), dtype(0.0)

    @wp.kernel
    def pair_forces(
        neighbours: wp.array(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        capacity: int,
        positions: wp.array(dtype=vec3),
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        offset: wp.array(dtype=dtype),
        n_per_system: int,
        shear_rate: wp.array(dtype=dtype),
        drag: dtype,
        want_stress: int,
        want_energy: int,
        slots: int,
        contact_number: wp.array(dtype=wp.int32),
        force: wp.array(dtype=vec3),
        nonaffine: wp.array(dtype=vec3),
        velocity: wp.array(dtype=vec3),
        pair_sums: wp.array3d(dtype=wp.float64),
    ):
        i = wp.tid()
        b = i // n_per_system
        L = box_length[b]
        off = offset[b]
        p = positions[i]
        radius_i = radii[i]
        n_i = int(0)
        if wp.static(not count_here):
            n_i = contact_number[i]
        terms_i = bubble(n_i)
        f_i = vec3(zero, zero, zero)
        energy = zero
        stress = mat33()
        n = int(0)
        for k in range(neighbour_count[i]):
            j = neighbours[i * capacity + k]
            d = box.le_min_image(p - positions[j], L, off)
            s = radius_i + radii[j]
            dist2 = wp.dot(d, d)
            if dist2 < s * s:
                n += 1
                n_j = int(0)
                if wp.static(not count_here):
                    n_j = contact_number[j]
                dist = wp.sqrt(dist2)
                xi = (s - dist) / s
                fe = pair(radius_i, radii[j], terms_i, bubble(n_j), xi)
                # coincident centres have no direction: no force, energy kept
                if dist > zero:
                    f_ij = d * (fe[0] / dist)
                    f_i += f_ij
                    if want_stress != 0:
                        stress += wp.outer(d, f_ij)
                if want_energy != 0:
                    energy += fe[1]
        force[i] = f_i
        if wp.static(count_here):
            contact_number[i] = n
        else:
            n = n_i
        # velocity (3) with mean-field drag, in the same pass: it needs only F_i and n_i
        w = vec3(zero, zero, zero)
        if n > 0:
            w = f_i / (drag * dtype(n))
        nonaffine[i] = w
        velocity[i] = w + box.streaming_velocity(p[1], shear_rate[b])
        # each bubble adds half of each of its pairs, into one of `slots`
        # partial sums per system (few bubbles share an address: few collisions)
        slot = (i - b * n_per_system) % slots
        if want_stress != 0:
            for a in range(3):
                for c in range(3):
                    wp.atomic_add(pair_sums, b, slot, 3 * a + c, wp.float64(half * stress[a, c]))
        if want_energy != 0:
            wp.atomic_add(pair_sums, b, slot, 9, wp.float64(half * energy))

    return pair_forces
