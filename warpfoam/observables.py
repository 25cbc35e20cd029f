"""Observables, reduced per system on the device.

Stress (12b) with the pressure-tensor sign of the paper, V = L³, each
contacting pair once:

    τ = (1/V) [ Σ r_ij ⊗ F_ij  +  b Σ r_ij ⊗ (v_j − v_i) ]
          contact part            dissipative part

with r_ij by Lees–Edwards minimum image and v_j the velocity of the image of
j in contact (the image above carries +γ̇L in x).

Index convention, once: entry τ[a, b] = (1/V) Σ (r_ij)_a (F_ij)_b, a the
direction of the pair's branch vector, b the direction of the force it
carries. The dissipative part is not symmetric (the pair drag is not
central): purely affine motion, v_j − v_i = −γ̇ (r_ij)_y x̂, adds
−b γ̇ Σ (r_ij)_y² / V to τ[y, x] and nothing to τ[x, y]. The full tensor is
kept. The shear stress a rheometer measures, and the paper's τ_xy in
η = −⟨τ_xy⟩/γ̇ (13a), is the traction component: the x-force carried across
a plane normal to the gradient direction y, τ[y, x]. Derived quantities and
the entry each uses:

* ``shear_stress``  τ[1, 0] = τ[y, x] (``SHEAR_STRESS_ENTRY``; < 0 under
  positive shear),
* ``viscosity``     η = −τ[y, x] / γ̇ (13a),
* ``n1``            τ[0, 0] − τ[1, 1] (13b),  ``n2`` τ[1, 1] − τ[2, 2] (13c),
* ``pressure``      trace / 3 (osmotic pressure),
* ``stress_symmetric``  ½(τ + τᵀ), whose [0, 1] and [1, 0] are the mean of
  the two off-diagonal entries.

The contact part is symmetric, so for it τ[x, y] = τ[y, x] to round-off.

Also: energy per bubble (pair energy / N), ⟨n⟩, μ2 = ⟨n²⟩ − ⟨n⟩², P(n),
max_i |F_i| and the dissipation rate Σ_i b n_i |v_i − u(r_i)|².
"""


import dataclasses
import functools
from types import SimpleNamespace

import numpy as np
import warp as wp

from .box import box_funcs
from .device import engine_kernel, mat33_type, vec3_type
from .forces import lane_funcs, padded_bubble, sum_funcs, touching_func
from .loads import load_func
from .walk import PairWork, gather_funcs, walk_func

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})

#: contact numbers 0 … HISTOGRAM_BINS−1; larger ones land in the last bin
HISTOGRAM_BINS = 48

#: scalar per-system sums kept in one float64 array (B, len(SUMS))
SUMS = ("energy", "contacts", "contacts_squared", "dissipation", "max_force", "rattlers")

#: the entry (a, b) of the stress tensor that ``shear_stress`` and
#: ``viscosity`` read: the traction component τ[y, x] (module docstring)
SHEAR_STRESS_ENTRY = (1, 0)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ObservableSet:
    """Which observables to reduce. Those switched off cost nothing."""

    stress: bool = True
    energy: bool = True
    contacts: bool = True
    histogram: bool = False
    max_force: bool = True
    dissipation: bool = False

    @property
    def needs_pair_pass(self) -> bool:
        return self.stress or self.energy

    @property
    def needs_bubble_pass(self) -> bool:
        return self.contacts or self.histogram or self.max_force or self.dissipation


@functools.cache
def dissipative_work(dtype, packed=False, contacts_next=False):
    """The pair work (walk.PairWork) of Σ_j r_ij ⊗ b (v_j − v_i) over bubble
    i's contacts, v_j − v_i from the non-affine velocities w and the shear
    (box.image_relative_velocity). ``contacts_next``: also the contact number
    at a second set of positions (system blocks take the dissipative stress
    at r and the contacts at the predicted point in one walk); the same
    arithmetic, pair by pair, as the two walks apart."""
    vec3 = vec3_type(dtype)
    mat33 = mat33_type(dtype)
    box = box_funcs(dtype)
    gathers = gather_funcs(dtype, packed)
    point, gather, gather_position = gathers.point, gathers.gather, gathers.gather_position
    load_velocity = load_func(vec3)
    touching = touching_func(dtype)

    @wp.struct
    class DissipativeInputs:
        positions: wp.array(dtype=point)
        positions_next: wp.array(dtype=point)
        radii: wp.array(dtype=dtype)
        box_length: dtype
        offset: dtype
        offset_next: dtype
        shear_rate: dtype
        nonaffine: wp.array(dtype=vec3)
        drag: dtype

    @wp.struct
    class MovingBubble:
        centre: vec3
        centre_next: vec3
        radius: dtype
        nonaffine: vec3

    @wp.struct
    class DissipativeSums:
        stress: mat33
        n: int

    @wp.func
    def make_inputs(positions: wp.array(dtype=point), positions_next: wp.array(dtype=point),
                    radii: wp.array(dtype=dtype), box_length: dtype, offset: dtype, offset_next: dtype,
                    shear_rate: dtype, nonaffine: wp.array(dtype=vec3), drag: dtype):
        out = DissipativeInputs()
        out.positions = positions
        out.positions_next = positions_next
        out.radii = radii
        out.box_length = box_length
        out.offset = offset
        out.offset_next = offset_next
        out.shear_rate = shear_rate
        out.nonaffine = nonaffine
        out.drag = drag
        return out

    @wp.func
    def moving_bubble(inputs: DissipativeInputs, j: int):
        out = MovingBubble()
        centre, radius = gather(inputs.positions, inputs.radii, j)
        out.centre = centre
        out.radius = radius
        if wp.static(contacts_next):
            out.centre_next = gather_position(inputs.positions_next, j)
        out.nonaffine = load_velocity(inputs.nonaffine, j)
        return out

    @wp.func
    def add(inputs: DissipativeInputs, here: MovingBubble, sums: DissipativeSums, partner: MovingBubble,
            entry: int, listed: bool):
        out = sums
        if listed:
            d = box.le_min_image(here.centre - partner.centre, inputs.box_length, inputs.offset)
            s = here.radius + partner.radius
            if wp.dot(d, d) < s * s:
                out.stress += wp.outer(d, box.image_relative_velocity(here.nonaffine, partner.nonaffine, d,
                                                                      inputs.shear_rate) * inputs.drag)
            if wp.static(contacts_next):
                out.n += touching(here.centre_next, here.radius, partner.centre_next, partner.radius,
                                  inputs.box_length, inputs.offset_next)
        return out

    return PairWork(Inputs=DissipativeInputs, Here=MovingBubble, Partner=MovingBubble, Sums=DissipativeSums,
                    make_inputs=make_inputs, start=moving_bubble, gather=moving_bubble, add=add)


def dissipative_funcs(dtype, packed=False):
    """bubble_dissipative, and its walk fused with the contacts at a second
    set of positions (system blocks' predicted point); ``packed``: positions
    as (x, y, z, R) points (walk.gather_funcs). Both take partners four a
    round, then one at a time (``walk_func(full_rounds=False)``)."""
    vec3 = vec3_type(dtype)
    point = gather_funcs(dtype, packed).point
    alone, fused = dissipative_work(dtype, packed), dissipative_work(dtype, packed, contacts_next=True)
    walk_alone, walk_fused = walk_func(alone, full_rounds=False), walk_func(fused, full_rounds=False)

    @wp.func
    def bubble_dissipative(
        i: int, lane: int, lanes: int,
        neighbours: wp.array2d(dtype=wp.int32), neighbour_count: wp.array(dtype=wp.int32), capacity: int,
        positions: wp.array(dtype=point), radii: wp.array(dtype=dtype), L: dtype, off: dtype, rate: dtype,
        nonaffine: wp.array(dtype=vec3), drag: dtype,
    ):
        """Σ_j r_ij ⊗ b (v_j − v_i) over bubble i's contacts (this lane's share)."""
        return walk_alone(i, lane, lanes, neighbours, neighbour_count, capacity,
                          alone.make_inputs(positions, positions, radii, L, off, off, rate, nonaffine, drag)).stress

    @wp.func
    def bubble_dissipative_and_contacts(
        i: int, lane: int, lanes: int,
        neighbours: wp.array2d(dtype=wp.int32), neighbour_count: wp.array(dtype=wp.int32), capacity: int,
        positions: wp.array(dtype=point), positions_next: wp.array(dtype=point), radii: wp.array(dtype=dtype),
        L: dtype, off: dtype, off_next: dtype, rate: dtype, nonaffine: wp.array(dtype=vec3), drag: dtype,
    ):
        """(bubble_dissipative at r, the contact number at r_next) in one walk
        of the list (this lane's share)."""
        s = walk_fused(i, lane, lanes, neighbours, neighbour_count, capacity,
                       fused.make_inputs(positions, positions_next, radii, L, off, off_next, rate, nonaffine, drag))
        return s.stress, s.n

    return SimpleNamespace(bubble_dissipative=bubble_dissipative,
                           bubble_dissipative_and_contacts=bubble_dissipative_and_contacts)


@functools.cache
def dissipative_kernel(dtype, lanes=1, sum_block=0, fast=False, packed=False):
    """``dissipative_stress``: Σ r_ij ⊗ b (v_j − v_i) per system at
    ``positions`` and ``offset``, with the non-affine velocities
    ``nonaffine`` (``Tuning.dissipative_stress`` "walk": the
    reference the force walk's sums are tested against). ``packed``:
    positions as (x, y, z, R) points (forces.gather_funcs)."""
    if lanes > 1 and sum_block > 0:
        raise ValueError(f"block sums need one lane per bubble, got lanes={lanes}, sum_block={sum_block}")
    vec3 = vec3_type(dtype)
    point = gather_funcs(dtype, packed).point
    walks = dissipative_funcs(dtype, packed)
    add_stress_sums = sum_funcs(dtype).add_stress_sums
    block_sum_mat33 = lane_funcs(dtype).block_sum_mat33 if lanes > 1 else None
    add_block_sums = lane_funcs(dtype).add_block_sums if sum_block > 0 else None
    zero = dtype(0.0)

    @engine_kernel(fast)
    def dissipative_stress(
        neighbours: wp.array2d(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        capacity: int,
        positions: wp.array(dtype=point),
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        offset: wp.array(dtype=dtype),
        shear_rate: wp.array(dtype=dtype),
        nonaffine: wp.array(dtype=vec3),
        drag: dtype,
        n_per_system: int,
        slots: int,
        diss_sums: wp.array3d(dtype=wp.float64),
    ):
        i, lane = int(0), int(0)
        if wp.static(lanes > 1):
            i, lane = wp.tid()
        else:
            i = wp.tid()
        thread, n_total = i, nonaffine.shape[0]
        valid = True
        if wp.static(sum_block > 0):
            i, valid = padded_bubble(thread, n_total)  # whole blocks, as in pair_forces
        b = i // n_per_system
        stress = walks.bubble_dissipative(i, lane, lanes, neighbours, neighbour_count, capacity, positions, radii,
                                          box_length[b], offset[b], shear_rate[b], nonaffine, drag)
        # lanes share a bubble's partners, as in the force loop (forces.py)
        if wp.static(lanes > 1):
            stress = block_sum_mat33(stress)
        if wp.static(sum_block > 0):
            add_block_sums(diss_sums, thread, n_total, n_per_system, slots, valid, b, 1, 0, stress, zero, 0)
        elif lane == 0:
            add_stress_sums(diss_sums, b, (i - b * n_per_system) % slots, stress)

    return dissipative_stress


@functools.cache
def bubble_sums_kernel(dtype):
    """``bubble_sums``: the per-bubble observables (contacts, their
    histogram, max |F|, dissipation rate) into the per-system slot sums."""
    vec3 = vec3_type(dtype)

    @engine_kernel()
    def bubble_sums(
        contact_number: wp.array(dtype=wp.int32),
        force: wp.array(dtype=vec3),
        nonaffine: wp.array(dtype=vec3),
        drag: dtype,
        n_per_system: int,
        want_contacts: int,
        want_histogram: int,
        want_max_force: int,
        want_dissipation: int,
        slots: int,
        sums: wp.array3d(dtype=wp.float64),
        histogram: wp.array3d(dtype=wp.int32),
    ):
        i = wp.tid()
        b = i // n_per_system
        slot = (i - b * n_per_system) % slots
        n = contact_number[i]
        if want_contacts != 0:
            wp.atomic_add(sums, b, slot, 1, wp.float64(n))
            wp.atomic_add(sums, b, slot, 2, wp.float64(n * n))
            if n == 0:
                wp.atomic_add(sums, b, slot, 5, wp.float64(1.0))
        if want_histogram != 0:
            wp.atomic_add(histogram, b, slot, wp.min(n, histogram.shape[2] - 1), 1)
        if want_max_force != 0:
            wp.atomic_max(sums, b, slot, 4, wp.float64(wp.length(force[i])))
        if want_dissipation != 0:
            w = nonaffine[i]
            wp.atomic_add(sums, b, slot, 3, wp.float64(drag * dtype(n) * wp.dot(w, w)))

    return bubble_sums


def combine_slots(pair_sums, diss_sums, sums, histogram) -> dict:
    """Per-system totals from the slot partial sums (host, float64).

    Any argument may be None (not read off the device); ``sums`` is then
    taken as zeros of the right shape wherever ``pair_sums`` gives energy."""
    out = {}
    pair = pair_sums.sum(axis=1) if pair_sums is not None else None
    if sums is not None:
        totals = sums.sum(axis=1)
        totals[:, 4] = sums[:, :, 4].max(axis=1)  # max |F| is a maximum, not a sum
    else:
        totals = np.zeros((pair.shape[0] if pair is not None else 0, len(SUMS)))
    if pair is not None:
        totals[:, 0] = pair[:, 9]
        out["stress_contact"] = pair[:, :9].reshape(-1, 3, 3)
    if diss_sums is not None:
        out["stress_dissipative"] = diss_sums.sum(axis=1).reshape(-1, 3, 3)
    if histogram is not None:
        out["histogram"] = histogram.sum(axis=1)
    out["sums"] = totals
    return out


def derive(raw: dict, *, n_per_system: int, box_length: np.ndarray, shear_rate: np.ndarray, wanted: ObservableSet):
    """Host-side quantities from the raw per-system sums (all float64, (B, …))."""
    out = {}
    volume = box_length**3
    if wanted.stress:
        contact = raw["stress_contact"] / volume[:, None, None]
        dissipative = raw["stress_dissipative"] / volume[:, None, None]
        total = contact + dissipative
        out["stress_contact"] = contact
        out["stress_dissipative"] = dissipative
        out["stress"] = total
        out["stress_symmetric"] = 0.5 * (total + np.swapaxes(total, -1, -2))
        a, b = SHEAR_STRESS_ENTRY
        out["shear_stress"] = total[:, a, b]
        out["n1"] = total[:, 0, 0] - total[:, 1, 1]
        out["n2"] = total[:, 1, 1] - total[:, 2, 2]
        out["pressure"] = np.trace(total, axis1=-2, axis2=-1) / 3.0
        with np.errstate(divide="ignore", invalid="ignore"):
            out["viscosity"] = np.where(shear_rate != 0.0, -total[:, a, b] / shear_rate, np.nan)
    sums = raw["sums"]
    if wanted.energy:
        out["energy_per_bubble"] = sums[:, 0] / n_per_system
    if wanted.contacts:
        mean = sums[:, 1] / n_per_system
        out["mean_contacts"] = mean
        out["contact_variance"] = sums[:, 2] / n_per_system - mean**2
        out["rattler_fraction"] = sums[:, 5] / n_per_system
    if wanted.histogram:
        out["contact_histogram"] = raw["histogram"] / n_per_system
    if wanted.max_force:
        out["max_force"] = sums[:, 4]
    if wanted.dissipation:
        out["dissipation_rate"] = sums[:, 3]
    return out
