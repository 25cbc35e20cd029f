"""The engine's device arrays, in four bundles by what they describe.

Units: lengths in mean radii ⟨R⟩, times in τ_d, velocities in ⟨R⟩/τ_d,
forces in F0 (the paper's σ/⟨R⟩ scale), strain dimensionless. "dtype" is the
compute precision (float32 or float64); what must not round with it (the
strain, the offsets the box advances by, every per-system sum) is float64.

Layout: per-system arrays have shape (B,); per-bubble arrays are flat,
(B·N,), bubble i of system b at b·N + i in storage order (ordering.py: the
engine may re-sort a system's bubbles; results are read back in the given
order).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from .device import vec3_type
from .drivers import NEVER
from .observables import HISTOGRAM_BINS, SUMS


@dataclasses.dataclass(eq=False)
class SystemArrays:
    """Per system, (B,): the box and its shear."""

    box_length: wp.array  # L (dtype)
    box_length64: wp.array  # L (float64: the offset's arithmetic)
    strain: wp.array  # γ = ∫ γ̇ dt (float64)
    offset64: wp.array  # Lees–Edwards offset L·frac(γ) of the image above (float64)
    offset: wp.array  # the same in dtype: what the walks read
    offset_start: wp.array  # the offset at the start of the step being made (dtype)
    shear_rate64: wp.array  # γ̇ (1/τ_d, float64)
    shear_rate: wp.array  # γ̇ (dtype)

    @classmethod
    def allocate(cls, box_length, strain, offset, dtype, device):
        """From host (B,) float64 arrays; γ̇ starts at zero."""
        np_dtype = np.float32 if dtype == wp.float32 else np.float64
        n = len(box_length)
        return cls(box_length=wp.array(box_length.astype(np_dtype), dtype=dtype, device=device),
                   box_length64=wp.array(box_length, dtype=wp.float64, device=device),
                   strain=wp.array(strain, dtype=wp.float64, device=device),
                   offset64=wp.array(offset, dtype=wp.float64, device=device),
                   offset=wp.array(offset.astype(np_dtype), dtype=dtype, device=device),
                   offset_start=wp.zeros(n, dtype=dtype, device=device),
                   shear_rate64=wp.zeros(n, dtype=wp.float64, device=device),
                   shear_rate=wp.zeros(n, dtype=dtype, device=device))


@dataclasses.dataclass(eq=False)
class BubbleArrays:
    """Per bubble, (B·N,): the state and what the last evaluation found."""

    positions: wp.array  # r_i (vec3, ⟨R⟩), wrapped into the box
    radii: wp.array  # R_i (⟨R⟩)
    contact_number: wp.array  # n_i of the last evaluation (int32)
    force: wp.array  # F_i (vec3, F0)
    nonaffine: wp.array  # w_i = F_i / (b n_i), the non-affine velocity (vec3)
    velocity: wp.array  # v_i = u(r_i) + w_i, (3) (vec3)
    positions_start: wp.array  # r, v, w at the start of a Heun step (the corrector's)
    velocity_start: wp.array
    nonaffine_start: wp.array
    contact_mask: wp.array  # the count walk's contacts, bit m for list entry m (uint32; Tuning.contact_masks)
    moment_d: wp.array  # D_i = Σ_j r_ij and T_i = Σ_j r_ij (r_ij)_y from the count walk (vec3;
    moment_dd: wp.array  # Tuning.moments_in_count), or (1,) placeholders where no masked count walk runs
    positions_predicted: wp.array | None  # r* of a folded Heun step or of system blocks (allocated on use)
    points: wp.array | None  # (x, y, z, R) for packed gathers (vec4), or None
    points_predicted: wp.array | None  # the same at r*

    @classmethod
    def allocate(cls, positions, radii, dtype, device, *, moments: bool, packed: bool, predicted: bool):
        """From host (B·N, 3) positions and (B·N,) radii; ``moments``: room
        for the count walk's moments; ``packed``: the packed points;
        ``predicted``: r* now (not where a graph may be being captured)."""
        vec3 = vec3_type(dtype)
        np_dtype = np.float32 if dtype == wp.float32 else np.float64
        n = len(radii)
        zeros = lambda kind=vec3, size=n: wp.zeros(size, dtype=kind, device=device)  # noqa: E731
        points = points_predicted = None
        if packed:
            points, points_predicted = zeros(wp.types.vector(4, dtype)), zeros(wp.types.vector(4, dtype))
            # the float32 gathers load a point in one 128-bit load (loads._LOAD_VEC4F)
            assert all(a.ptr % 16 == 0 and a.is_contiguous for a in (points, points_predicted))
        return cls(positions=wp.array(positions.astype(np_dtype), dtype=vec3, device=device),
                   radii=wp.array(radii.astype(np_dtype), dtype=dtype, device=device),
                   contact_number=zeros(wp.int32), force=zeros(), nonaffine=zeros(), velocity=zeros(),
                   positions_start=zeros(), velocity_start=zeros(), nonaffine_start=zeros(),
                   contact_mask=zeros(wp.uint32), moment_d=zeros(size=n if moments else 1),
                   moment_dd=zeros(size=n if moments else 1), positions_predicted=zeros() if predicted else None,
                   points=points, points_predicted=points_predicted)


@dataclasses.dataclass(eq=False)
class Reductions:
    """The per-system sums of the observables, float64, each system's in
    ``slots`` partial sums (bubble k of a system adds to slot k mod slots, so
    that few bubbles contend for one address), summed when read."""

    slots: int
    pair_sums: wp.array  # (B, slots, 10): the contact stress Σ r ⊗ F (9, row-major), the pair energy
    diss_sums: wp.array  # (B, slots, 9): the dissipative stress Σ r ⊗ b(v_j − v_i)
    bubble_sums: wp.array  # (B, slots, len(observables.SUMS)): per-bubble sums (contacts, max |F|, …)
    histogram: wp.array  # (B, slots, HISTOGRAM_BINS) int32: P(n)

    @classmethod
    def allocate(cls, n_systems, slots, device):
        shape = (n_systems, slots)
        return cls(slots=slots, pair_sums=wp.zeros(shape + (10,), dtype=wp.float64, device=device),
                   diss_sums=wp.zeros(shape + (9,), dtype=wp.float64, device=device),
                   bubble_sums=wp.zeros(shape + (len(SUMS),), dtype=wp.float64, device=device),
                   histogram=wp.zeros(shape + (HISTOGRAM_BINS,), dtype=wp.int32, device=device))


@dataclasses.dataclass(eq=False)
class StepFlags:
    """What the device records as it steps, for the host to read once a stretch."""

    chunk_step: wp.array  # (1,) int32: the step of a replayed chunk under way
    expired_at: wp.array  # (1,) int32: 2m / 2m + 1 where the list expired at step m's r* / end (NEVER: not)
    system_expired: wp.array  # (B,) int32: the same per system, for system blocks (−1: the list overflowed)
    steps_left: wp.array  # (B,) int32: steps a system block has still to make
    every_partner_steps: wp.array  # (B,) int32: block steps whose r* was evaluated over every partner
    guard: wp.array  # (4,) int32: the blow-up guard's [violations, step, bubble, cause] (guard.py)
    guard_value: wp.array  # (1,) float64: the value that tripped it
    step_count: wp.array  # (1,) int32: steps of the stretch made so far (the guard's step numbers)
    window_max_force: wp.array  # (B,) float64: the largest |F_i| over the relaxation steps since read

    @classmethod
    def allocate(cls, n_systems, device):
        ints = lambda size: wp.zeros(size, dtype=wp.int32, device=device)  # noqa: E731
        return cls(chunk_step=ints(1), expired_at=wp.full(1, NEVER, dtype=wp.int32, device=device),
                   system_expired=ints(n_systems), steps_left=ints(n_systems), every_partner_steps=ints(n_systems),
                   guard=ints(4), guard_value=wp.zeros(1, dtype=wp.float64, device=device), step_count=ints(1),
                   window_max_force=wp.zeros(n_systems, dtype=wp.float64, device=device))
