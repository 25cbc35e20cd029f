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

Both loops run on blocks of ``partner_lanes`` threads per bubble (launched
with ``launch_partners``): lane l takes partners l, l + lanes, …, and the
lanes' parts are summed with a block reduction. On a GPU, 32 lanes turn a
bubble's chain of dependent loads into one round of parallel ones (a system
of a few hundred bubbles is latency-bound otherwise) and read the list
coalesced; on the CPU a block is one thread that loops over all partners.

r_ij = r_i − r_j by Lees–Edwards minimum image. Per-system sums (energy,
stress) are accumulated in float64 whatever the compute precision, into S
partial sums per system (bubble k of a system adds to slot k mod S), so that
at most N/S bubbles ever contend for one address; the slots are summed when
the observables are read.
"""


import functools
from types import SimpleNamespace

import warp as wp

from .box import box_funcs
from .device import mat33_type, vec3_type

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})


@functools.cache
def lane_funcs(dtype):
    """Block sums over the lanes that share a bubble's partners."""
    vec3 = vec3_type(dtype)
    mat33 = mat33_type(dtype)

    @wp.func
    def block_sum_vec3(v: vec3):
        t = wp.tile_sum(wp.tile(v), axis=1)
        return vec3(t[0], t[1], t[2])

    @wp.func
    def block_sum_mat33(m: mat33):
        t = wp.tile_sum(wp.tile(m), axis=2)
        out = mat33()
        for a in range(3):
            for c in range(3):
                out[a, c] = t[a, c]
        return out

    return SimpleNamespace(block_sum_vec3=block_sum_vec3,
                           block_sum_mat33=block_sum_mat33)


@functools.cache
def count_kernel(dtype, lanes=1):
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
        # bubble i, and this thread's lane of its block (one lane on the CPU)
        i, lane = int(0), int(0)
        if wp.static(lanes > 1):
            i, lane = wp.tid()
        else:
            i = wp.tid()
        b = i // n_per_system
        L = box_length[b]
        off = offset[b]
        p = positions[i]
        radius_i = radii[i]
        n = int(0)
        # partners lane, lane + lanes, … (a one-argument range: the plain loop when lanes = 1)
        for m in range((neighbour_count[i] - lane + lanes - 1) // lanes):
            j = neighbours[i * capacity + lane + m * lanes]
            d = box.le_min_image(p - positions[j], L, off)
            s = radius_i + radii[j]
            if wp.dot(d, d) < s * s:
                n += 1
        if wp.static(lanes > 1):
            n = wp.tile_sum(wp.tile(n))[0]
        if lane == 0:
            contact_number[i] = n

    return count_contacts


@functools.cache
def force_kernel(dtype, law, lanes=1):
    """The force loop for ``law``, compiled for ``dtype`` and ``lanes``
    threads per bubble (see ``launch_partners``)."""
    vec3 = vec3_type(dtype)
    mat33 = mat33_type(dtype)
    box = box_funcs(dtype)
    pair = law.wp_pair(dtype)
    bubble = law.wp_bubble(dtype)
    count_here = not law.needs_contact_numbers
    half, zero = dtype(0.5), dtype(0.0)
    # tile functions only where they are used: a module without tiles stays lean on the CPU
    lanes_of = lane_funcs(dtype) if lanes > 1 else SimpleNamespace(block_sum_vec3=None, block_sum_mat33=None)
    block_sum_vec3, block_sum_mat33 = lanes_of.block_sum_vec3, lanes_of.block_sum_mat33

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
        # bubble i, and this thread's lane of its block (one lane on the CPU)
        i, lane = int(0), int(0)
        if wp.static(lanes > 1):
            i, lane = wp.tid()
        else:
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
        # partners lane, lane + lanes, … (a one-argument range: the plain loop when lanes = 1)
        for m in range((neighbour_count[i] - lane + lanes - 1) // lanes):
            j = neighbours[i * capacity + lane + m * lanes]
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
        # the lanes of a block share one bubble's partners: sum their parts
        # (on the CPU a block is one thread and the sums are that thread's)
        if wp.static(lanes > 1):
            f_i = block_sum_vec3(f_i)
            if wp.static(count_here):
                n = wp.tile_sum(wp.tile(n))[0]
            if want_stress != 0:
                stress = block_sum_mat33(stress)
            if want_energy != 0:
                energy = wp.tile_sum(wp.tile(energy))[0]
        if wp.static(not count_here):
            n = n_i
        if lane == 0:
            force[i] = f_i
            if wp.static(count_here):
                contact_number[i] = n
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


#: threads per bubble in the neighbour loops on CUDA devices (one warp)
PARTNER_LANES = 32


def partner_lanes(device, lanes="auto") -> int:
    """Threads per bubble for the neighbour loops: "auto" gives 32 on a GPU
    and 1 on the CPU. A CPU block is one thread unless
    ``wp.config.enable_cpu_blocks`` is set, so there any request gives 1."""
    if device.is_cpu and not wp.config.enable_cpu_blocks:
        return 1
    if lanes == "auto":
        return PARTNER_LANES if device.is_cuda else 1
    return int(lanes)


def launch_partners(kernel, n_bubbles, lanes, inputs, outputs, device):
    """Launch a neighbour loop compiled for ``lanes``: ``lanes``
    threads per bubble, or one thread per bubble."""
    if lanes > 1:
        wp.launch_tiled(kernel, dim=[n_bubbles], inputs=inputs, outputs=outputs, block_dim=lanes, device=device)
    else:
        wp.launch(kernel, dim=n_bubbles, inputs=inputs, outputs=outputs, device=device)
