"""Contact numbers, pair forces, pair energy and the contact stress.

Two sums over one bubble's contacts, each a pair work (walk.PairWork) on the
one neighbour walk of walk.py, as ``@wp.func`` (so that the per-step kernels
here and the one-launch system blocks of blocks.py run the very same
arithmetic):

* ``contact_work``: n_i = #{j : |r_ij| < R_i + R_j}, needed first when the
  law depends on contact numbers (law (9));
* ``force_work``: F_i = Σ_j |F_ij| r̂_ij and, when asked for, the pair
  energy, the contact stress Σ_j r_ij ⊗ F_ij of bubble i and the two sums
  D_i, T_i from which its term of the dissipative stress follows once w_i
  is known (``dissipative_term``: no walk of its own). For a law that
  needs no contact numbers the same work also counts them, so contacts are
  found once per evaluation. The pair law itself is the law's
  ``wp_pair`` (laws.py): a new law changes nothing here.

The kernels ``count_contacts`` and ``pair_forces`` wrap them; the latter also
gives the velocity (3) that follows from F_i (v_i = u(r_i) + F_i/(b n_i),
kept also as its non-affine part w_i) and adds half of each pair to the
per-system sums (every pair is then counted once).

The kernels run on blocks of ``partner_lanes`` threads per bubble (launched
with ``launch_partners``): lane l takes partners l, l + lanes, …, and the
lanes' parts are summed with a block reduction. On a GPU, 32 lanes turn a
bubble's chain of dependent loads into one round of parallel ones (a system
of a few hundred bubbles is latency-bound otherwise); the block sums cost
more than they save in large systems, which use one thread per bubble, as
the CPU always does.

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
from .device import engine_kernel, mat33_type, vec3_type
from .dynamics import dynamics_funcs
from .guard import guard_funcs
from .loads import load_func
from .walk import MASK_BITS, PairWork, gather_funcs, masked_walk_func, walk_func

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})


@wp.func
def padded_bubble(thread: int, n_total: int):
    """(bubble, whether it is real) of a thread of a launch padded to whole
    blocks: threads past the end compute the last bubble and keep nothing."""
    return wp.min(thread, n_total - 1), thread < n_total


#: threads of a warp: per-system sums are added over a warp before the atomics
WARP = 32

# The sum over a group of `lanes` adjacent threads (lanes a power of two up
# to 32, a whole warp), returned to every thread of the group: a butterfly of warp
# shuffles on CUDA. A CPU block (enable_cpu_blocks, fibers of one OS thread
# that run a launch's blocks one after another) does the same butterfly
# through a buffer with barriers between the rounds, so that its sums come
# out in the very order of the GPU's. Every thread of the block must call it;
# ``thread`` is its index in the block.
_LANE_SUM = """
#if defined(__CUDA_ARCH__)
    const unsigned base = (threadIdx.x & 31u) & ~(unsigned)(lanes - 1);
    const unsigned mask = lanes >= 32 ? 0xffffffffu : ((1u << lanes) - 1u) << base;
    TYPE s = x;
    for (int k = 1; k < lanes; k <<= 1)
        s += __shfl_xor_sync(mask, s, k);
    return s;
#else
    static TYPE buffer[1024];
    TYPE s = x;
    for (int k = 1; k < lanes; k <<= 1) {
        buffer[thread] = s;
        WP_TILE_SYNC();
        s += buffer[thread ^ k];
        WP_TILE_SYNC();
    }
    return s;
#endif
"""


@wp.func_native(_LANE_SUM.replace("TYPE", "double"))
def lane_sum_f64(x: wp.float64, thread: int, lanes: int) -> wp.float64:
    """Sum of x over this thread's group of ``lanes`` (see _LANE_SUM)."""
    ...


# The warp's totals of the 19 per-system entries of every thread (0-8 the
# contact stress, 9 the energy, 16-24 the dissipative stress; the other slots
# of 32 are zero), entry e's total returned to lane e: a transposed butterfly
# (reduce-scatter). Each round a lane keeps half of its live entries, sends the
# other half to its partner (lane ^ o) and adds what it receives: 10 + 8 + 4 +
# 2 + 1 = 25 shuffles (the first round skips the six pairs of slots that are
# zero in every lane), against 5 a single entry's butterfly (95 for 19
# entries), and the totals end in 32 lanes, which add them to memory in one
# atomic instruction instead of one each. The entries are built from the
# thread's scalars in registers with constant indices: a vector argument
# filled element by element lived in local memory (256 bytes a thread, which
# went out to DRAM: 172 MB a walk at 702464 bubbles). A thread that does not
# ``keep`` (or an entry not wanted) gives zeros. A CPU block does the same
# rounds through a buffer with barriers (every thread of the block must call),
# in the same order.
_WARP_TOTALS = """
    double v[32];
    const bool s_on = keep && want_stress != 0, e_on = keep && want_energy != 0, d_on = s_on && want_diss != 0;
    const TYPE half = (TYPE)0.5;
    #pragma unroll
    for (int a = 0; a < 3; ++a) {
        #pragma unroll
        for (int c = 0; c < 3; ++c) {
            v[3 * a + c] = s_on ? (double)(half * stress.data[a][c]) : 0.0;
            v[16 + 3 * a + c] = d_on ? (double)(half * diss.data[a][c]) : 0.0;
        }
    }
    v[9] = e_on ? (double)(half * energy) : 0.0;
    #pragma unroll
    for (int e = 10; e < 16; ++e) { v[e] = 0.0; v[e + 16] = 0.0; }
    v[25] = 0.0;
#if defined(__CUDA_ARCH__)
    const unsigned lane = threadIdx.x & 31u;
    // each round written out with constant bounds, so that every index of v
    // is a constant and v stays in registers; the first round skips slots
    // t and t + 16 for t >= 10, zero in every lane
#define WF_TOTALS_ROUND(O, LIVE) { \
        const bool upper = (lane & O) != 0; \
        _Pragma("unroll") \
        for (int t = 0; t < LIVE; ++t) { \
            const double send = upper ? v[t] : v[t + O]; \
            const double kept = upper ? v[t + O] : v[t]; \
            v[t] = kept + __shfl_xor_sync(0xffffffffu, send, O); \
        } }
    WF_TOTALS_ROUND(16, 10)
    WF_TOTALS_ROUND(8, 8)
    WF_TOTALS_ROUND(4, 4)
    WF_TOTALS_ROUND(2, 2)
    WF_TOTALS_ROUND(1, 1)
#undef WF_TOTALS_ROUND
#else
    static double buffer[1024][16];
    for (int o = 16; o >= 1; o >>= 1) {
        const bool upper = (thread & o) != 0;
        double keep_t[16];
        const int live = o == 16 ? 10 : o;
        for (int t = 0; t < live; ++t) {
            buffer[thread][t] = upper ? v[t] : v[t + o];
            keep_t[t] = upper ? v[t + o] : v[t];
        }
        WP_TILE_SYNC();
        for (int t = 0; t < live; ++t)
            v[t] = keep_t[t] + buffer[thread ^ o][t];
        WP_TILE_SYNC();
    }
#endif
    return v[0];
"""


def _native_totals(dtype, ctype):
    mat33 = mat33_type(dtype)

    # the decorator stays literal (Warp reads a native function's return type
    # only under ``@wp.func_native(...)`` written out); one overload a precision
    @wp.func_native(_WARP_TOTALS.replace("TYPE", ctype))
    def warp_totals(stress: mat33, energy: dtype, diss: mat33, keep: bool, want_stress: int, want_energy: int,
                    want_diss: int, thread: int) -> wp.float64:
        """The warp's total of entry (lane) of the 32 entries built from this
        thread's ``stress``, ``energy`` and ``diss`` (see _WARP_TOTALS);
        ``thread`` is the thread's index in its block."""
        ...

    return warp_totals


#: precision -> warp_totals
_TOTALS = {wp.float32: _native_totals(wp.float32, "float"), wp.float64: _native_totals(wp.float64, "double")}


@functools.cache
def totals_funcs(dtype):
    """``add_totals``: the contact stress and energy (into pair_sums) and
    the dissipative stress (diss_sums) of every thread of a warp, their
    halves summed in one transposed butterfly (``warp_totals``) and each
    entry's total added by its own lane: 0-8 the contact stress, 9 the
    energy, 16-24 the dissipative stress. ``keep``: this thread's values
    count; ``add``: the warp adds its totals. Every thread of the block must
    call (a CPU block's rounds are barriers); ``thread`` is its index in
    the block. Per-step kernels and system blocks both use it."""
    mat33 = mat33_type(dtype)
    warp_totals = _TOTALS[dtype]

    @wp.func
    def add_totals(pair_sums: wp.array3d(dtype=wp.float64), diss_sums: wp.array3d(dtype=wp.float64), b: int,
                   slot: int, keep: bool, add: bool, want_stress: int, want_energy: int, want_diss: int,
                   stress: mat33, energy: dtype, diss: mat33, thread: int):
        total = warp_totals(stress, energy, diss, keep, want_stress, want_energy, want_diss, thread)
        lane = thread % WARP
        if add:
            if lane < 9:
                if want_stress != 0:
                    wp.atomic_add(pair_sums, b, slot, lane, total)
            elif lane == 9:
                if want_energy != 0:
                    wp.atomic_add(pair_sums, b, slot, 9, total)
            elif lane >= 16 and lane < 25:
                if want_diss != 0:
                    wp.atomic_add(diss_sums, b, slot, lane - 16, total)

    return SimpleNamespace(add_totals=add_totals)


@functools.cache
def share_func(dtype):
    """pair_share(x): bubble i's share of a pair's term of a per-system sum,
    in float64 as every such sum is. Each pair is walked from both of its
    bubbles, so each adds half (12b: every contacting pair once); the
    native warp totals (``_WARP_TOTALS``) halve in the same way."""
    half = dtype(0.5)

    @wp.func
    def pair_share(x: dtype):
        return wp.float64(half * x)

    return pair_share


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

    pair_share = share_func(dtype)
    zero64 = wp.float64(0.0)
    add_totals = totals_funcs(dtype).add_totals

    @wp.func
    def warp_add(sums: wp.array3d(dtype=wp.float64), b0: int, slot: int, entry: int, value: wp.float64,
                 first: bool, second: bool, straddles: bool, may_straddle: bool, padding: bool, thread: int):
        """The warp's totals of ``value`` for its first system and (where it
        reaches one) the next, added by the warp's first thread. Every
        thread of the block makes the same two sums (a CPU block's sums
        are barriers of the whole block); a warp of padding adds nothing."""
        in_block = thread % wp.block_dim()
        s0 = lane_sum_f64(wp.where(first, value, zero64), in_block, WARP)
        # the second sum only where some warp of the launch can reach a
        # second system (a condition of the whole launch: a CPU block's sums
        # are barriers of the whole block)
        s1 = zero64
        if may_straddle:
            s1 = lane_sum_f64(wp.where(second, value, zero64), in_block, WARP)
        if thread % WARP == 0 and not padding:
            wp.atomic_add(sums, b0, slot, entry, s0)
            if straddles:
                wp.atomic_add(sums, b0 + 1, slot, entry, s1)

    @wp.func
    def add_block_sums(sums: wp.array3d(dtype=wp.float64), thread: int, n_total: int, n_per_system: int,
                       slots: int, valid: bool, b: int, want_stress: int, want_energy: int, stress: mat33,
                       energy: dtype, energy_index: int):
        """Half of each thread's pair sums, added over its warp first (float64
        shuffles): one atomic per entry per warp instead of one per bubble.
        Every thread of the warp must call (the launch is padded to whole
        blocks); a warp holds bubbles of at most two systems
        (n_per_system >= 32). The sums run in float64, as every per-system
        sum does."""
        start = thread - thread % WARP
        padding = start >= n_total  # a warp wholly past the last bubble
        # systems of whole warps, or one system: no warp reaches two
        may_straddle = n_per_system % WARP != 0 and n_total > n_per_system
        b0 = wp.min(start, n_total - 1) // n_per_system
        straddles = (wp.min(start + WARP, n_total) - 1) // n_per_system != b0
        first = valid and b == b0
        second = valid and not first
        slot = (start // WARP) % slots
        if want_stress != 0:
            for a in range(3):
                for c in range(3):
                    warp_add(sums, b0, slot, 3 * a + c, pair_share(stress[a, c]), first, second, straddles,
                             may_straddle, padding, thread)
        if want_energy != 0:
            warp_add(sums, b0, slot, energy_index, pair_share(energy), first, second, straddles,
                     may_straddle, padding, thread)

    @wp.func
    def add_warp_totals(pair_sums: wp.array3d(dtype=wp.float64), diss_sums: wp.array3d(dtype=wp.float64),
                        thread: int, n_total: int, n_per_system: int, slots: int, valid: bool, want_stress: int,
                        want_energy: int, want_diss: int, stress: mat33, energy: dtype, diss: mat33):
        """add_block_sums of the contact stress and energy (into pair_sums)
        and of the dissipative stress (diss_sums, with ``want_diss``) at once,
        for launches in which no warp reaches a second system: the 19
        entries' warp totals in one transposed butterfly (``warp_totals``),
        each added by its own lane. Every thread of the block must call."""
        start = thread - thread % WARP
        padding = start >= n_total  # a warp wholly past the last bubble adds nothing
        b0 = wp.min(start, n_total - 1) // n_per_system
        add_totals(pair_sums, diss_sums, b0, (start // WARP) % slots, valid, not padding, want_stress, want_energy,
                   want_diss, stress, energy, diss, thread % wp.block_dim())

    return SimpleNamespace(block_sum_vec3=block_sum_vec3, block_sum_mat33=block_sum_mat33,
                           add_block_sums=add_block_sums, add_warp_totals=add_warp_totals)


@functools.cache
def touching_func(dtype):
    """touching(r_i, R_i, r_j, R_j, L, offset): 1 if the bubbles overlap, else 0."""
    box = box_funcs(dtype)
    vec3 = vec3_type(dtype)

    @wp.func
    def touching(p: vec3, radius_i: dtype, q: vec3, radius_j: dtype, L: dtype, off: dtype):
        d = box.le_min_image(p - q, L, off)
        s = radius_i + radius_j
        return int(wp.dot(d, d) < s * s)

    return touching


@functools.cache
def contact_work(dtype, packed=False, mask=False):
    """The pair work (walk.PairWork) of the contact number n_i = #{j : |r_ij| < R_i + R_j}.

    With ``mask`` (for one lane a bubble) also the contact mask, bit m set
    where list entry m < MASK_BITS touches (for ``walk.masked_walk_func``),
    and the moments of the dissipative stress over the contacts,
    D_i = Σ_j r_ij and T_i = Σ_j r_ij (r_ij)_y, added as the force work adds
    them (a caller that drops them pays nothing for them once compiled)."""
    vec3 = vec3_type(dtype)
    box = box_funcs(dtype)
    gathers = gather_funcs(dtype, packed)
    point, gather = gathers.point, gathers.gather
    touching = touching_func(dtype)

    @wp.struct
    class ContactInputs:
        positions: wp.array(dtype=point)
        radii: wp.array(dtype=dtype)
        box_length: dtype
        offset: dtype

    @wp.struct
    class Sphere:
        centre: vec3
        radius: dtype

    @wp.struct
    class ContactSums:
        n: int
        mask: wp.uint32
        sum_d: vec3
        sum_dd: vec3

    @wp.func
    def make_inputs(positions: wp.array(dtype=point), radii: wp.array(dtype=dtype), box_length: dtype, offset: dtype):
        out = ContactInputs()
        out.positions = positions
        out.radii = radii
        out.box_length = box_length
        out.offset = offset
        return out

    @wp.func
    def sphere(inputs: ContactInputs, j: int):
        out = Sphere()
        centre, radius = gather(inputs.positions, inputs.radii, j)
        out.centre = centre
        out.radius = radius
        return out

    @wp.func
    def add(inputs: ContactInputs, here: Sphere, sums: ContactSums, partner: Sphere, entry: int, listed: bool):
        out = sums
        if wp.static(not mask):
            out.n += touching(here.centre, here.radius, partner.centre, partner.radius, inputs.box_length,
                              inputs.offset) * int(listed)
        if wp.static(mask):
            d = box.le_min_image(here.centre - partner.centre, inputs.box_length, inputs.offset)
            s = here.radius + partner.radius
            if listed and wp.dot(d, d) < s * s:
                out.n += 1
                if entry < wp.static(MASK_BITS):
                    out.mask = out.mask | (wp.uint32(1) << wp.uint32(entry))
                out.sum_d += d
                out.sum_dd += d * d[1]
        return out

    return PairWork(Inputs=ContactInputs, Here=Sphere, Partner=Sphere, Sums=ContactSums, make_inputs=make_inputs,
                    start=sphere, gather=sphere, add=add)


@functools.cache
def force_work(dtype, law, packed=False, moments=True):
    """The pair work (walk.PairWork) of bubble i's force F_i = Σ_j |F_ij| r̂_ij
    and, as ``want_stress`` and ``want_energy`` ask, its pair energy
    Σ_j E_ij, its contact stress Σ_j r_ij ⊗ F_ij and the two moments
    D_i = Σ_j r_ij and T_i = Σ_j r_ij (r_ij)_y from which its term of the
    dissipative stress follows once w_i is known (``dissipative_term``).
    For a law that needs no contact numbers it also counts the contacts, so
    that they are found once per evaluation; a law that does reads n_i and
    n_j from ``contact_number``. ``moments`` False: D_i, T_i stay zero (a
    kernel that takes them from the count walk at the same positions)."""
    vec3 = vec3_type(dtype)
    mat33 = mat33_type(dtype)
    vec2 = wp.types.vector(2, dtype)
    box = box_funcs(dtype)
    pair = law.wp_pair(dtype)
    bubble = law.wp_bubble(dtype)
    count_here = not law.needs_contact_numbers
    zero = dtype(0.0)
    gathers = gather_funcs(dtype, packed)
    point, gather = gathers.point, gathers.gather
    load_count = load_func(wp.int32)

    @wp.struct
    class ForceInputs:
        positions: wp.array(dtype=point)
        radii: wp.array(dtype=dtype)
        box_length: dtype
        offset: dtype
        contact_number: wp.array(dtype=wp.int32)
        want_stress: int
        want_energy: int

    @wp.struct
    class ForceBubble:
        centre: vec3
        radius: dtype
        terms: vec2  # the law's per-bubble terms at n_i (law.wp_bubble)

    @wp.struct
    class ForcePartner:
        centre: vec3
        radius: dtype
        n: int

    @wp.struct
    class ForceSums:
        force: vec3
        n: int
        energy: dtype
        stress: mat33
        sum_d: vec3
        sum_dd: vec3

    @wp.func
    def make_inputs(positions: wp.array(dtype=point), radii: wp.array(dtype=dtype), box_length: dtype, offset: dtype,
               contact_number: wp.array(dtype=wp.int32), want_stress: int, want_energy: int):
        out = ForceInputs()
        out.positions = positions
        out.radii = radii
        out.box_length = box_length
        out.offset = offset
        out.contact_number = contact_number
        out.want_stress = want_stress
        out.want_energy = want_energy
        return out

    @wp.func
    def contacts_of(inputs: ForceInputs, j: int):
        if wp.static(count_here):
            return int(0)
        return load_count(inputs.contact_number, j)

    @wp.func
    def start(inputs: ForceInputs, i: int):
        out = ForceBubble()
        centre, radius = gather(inputs.positions, inputs.radii, i)
        out.centre = centre
        out.radius = radius
        out.terms = bubble(contacts_of(inputs, i))
        return out

    @wp.func
    def partner(inputs: ForceInputs, j: int):
        out = ForcePartner()
        centre, radius = gather(inputs.positions, inputs.radii, j)
        out.centre = centre
        out.radius = radius
        out.n = contacts_of(inputs, j)
        return out

    @wp.func
    def add(inputs: ForceInputs, here: ForceBubble, sums: ForceSums, partner: ForcePartner, entry: int,
            listed: bool):
        out = sums
        d = box.le_min_image(here.centre - partner.centre, inputs.box_length, inputs.offset)
        s = here.radius + partner.radius
        dist2 = wp.dot(d, d)
        if listed and dist2 < s * s:
            out.n += 1
            dist = wp.sqrt(dist2)
            xi = (s - dist) / s
            fe = pair(here.radius, partner.radius, here.terms, bubble(partner.n), xi)
            # coincident centres have no direction: no force, energy kept
            if dist > zero:
                f_ij = d * (fe[0] / dist)
                out.force += f_ij
                if inputs.want_stress != 0:
                    out.stress += wp.outer(d, f_ij)
            if wp.static(moments):
                if inputs.want_stress != 0:
                    # the moments of the dissipative stress (dissipative_term)
                    out.sum_d += d
                    out.sum_dd += d * d[1]
            if inputs.want_energy != 0:
                out.energy += fe[1]
        return out

    return PairWork(Inputs=ForceInputs, Here=ForceBubble, Partner=ForcePartner, Sums=ForceSums, make_inputs=make_inputs,
                    start=start, gather=partner, add=add, count_here=count_here)


def neighbour_funcs(dtype, law, every_partner=False, packed=False, full_rounds=True, moments=True):
    """The per-bubble sums over contacts for ``law`` in precision ``dtype``:
    the pair works above on walk.py's traversal, as functions of arrays.

    ``bubble_contacts`` and ``bubble_forces`` take a lane's share of the
    partners: ``lane``, ``lane + lanes``, … (all of them for lane 0 of 1);
    ``bubble_contacts_masked`` (n_i, its contact mask, D_i, T_i) and
    ``bubble_forces_masked`` (over the count walk's mask) one lane a bubble.

    ``every_partner``: every other bubble of the system instead of the list
    (``capacity`` then passes N): the same sums to the last bit, for a step
    of the system blocks whose predicted point the list no longer covers.
    ``packed``: ``positions`` as (x, y, z, R) points (``gather_funcs``), the
    same sums. ``full_rounds`` False: the partners that do not fill a last
    round of four are taken one at a time (fewer registers: system blocks,
    whose 127 would otherwise pass 128 and halve their blocks an SM), the
    same sums. ``moments`` False: the force walks leave D_i, T_i at zero."""
    vec3 = vec3_type(dtype)
    zero = dtype(0.0)
    point = gather_funcs(dtype, packed).point
    count, count_masked = contact_work(dtype, packed), contact_work(dtype, packed, mask=True)
    forces = force_work(dtype, law, packed, moments)
    count_here = forces.count_here
    count_walk = walk_func(count, every_partner, full_rounds)
    count_masked_walk = walk_func(count_masked)
    force_walk = walk_func(forces, every_partner, full_rounds)
    force_masked_walk = masked_walk_func(forces)

    @wp.func
    def bubble_contacts(
        i: int, lane: int, lanes: int,
        neighbours: wp.array2d(dtype=wp.int32), neighbour_count: wp.array(dtype=wp.int32), capacity: int,
        positions: wp.array(dtype=point), radii: wp.array(dtype=dtype), L: dtype, off: dtype,
    ):
        """n_i of this lane's partners."""
        return count_walk(i, lane, lanes, neighbours, neighbour_count, capacity,
                          count.make_inputs(positions, radii, L, off)).n

    @wp.func
    def bubble_contacts_masked(
        i: int, neighbours: wp.array2d(dtype=wp.int32), neighbour_count: wp.array(dtype=wp.int32), capacity: int,
        positions: wp.array(dtype=point), radii: wp.array(dtype=dtype), L: dtype, off: dtype,
    ):
        """(n_i, the contact mask, D_i, T_i), one lane a bubble."""
        s = count_masked_walk(i, 0, 1, neighbours, neighbour_count, capacity,
                              count_masked.make_inputs(positions, radii, L, off))
        return s.n, s.mask, s.sum_d, s.sum_dd

    @wp.func
    def bubble_forces(
        i: int, lane: int, lanes: int,
        neighbours: wp.array2d(dtype=wp.int32), neighbour_count: wp.array(dtype=wp.int32), capacity: int,
        positions: wp.array(dtype=point), radii: wp.array(dtype=dtype), L: dtype, off: dtype,
        contact_number: wp.array(dtype=wp.int32), want_stress: int, want_energy: int,
    ):
        """(F_i, contacts found, Σ_j E_ij, Σ_j r_ij ⊗ F_ij, D_i, T_i) of this
        lane's partners; contacts are counted only for a law that needs no
        contact numbers (0 otherwise)."""
        s = force_walk(i, lane, lanes, neighbours, neighbour_count, capacity,
                       forces.make_inputs(positions, radii, L, off, contact_number, want_stress, want_energy))
        n = s.n
        if wp.static(not count_here):
            n = 0
        return s.force, n, s.energy, s.stress, s.sum_d, s.sum_dd

    @wp.func
    def bubble_forces_masked(
        i: int, neighbours: wp.array2d(dtype=wp.int32), neighbour_count: wp.array(dtype=wp.int32), capacity: int,
        positions: wp.array(dtype=point), radii: wp.array(dtype=dtype), L: dtype, off: dtype,
        contact_number: wp.array(dtype=wp.int32), contact_mask: wp.array(dtype=wp.uint32), want_stress: int,
        want_energy: int,
    ):
        """bubble_forces of one lane a bubble over the contacts that the
        count walk at these positions found (its mask): the same sums in the
        same order (each contact is still tested)."""
        s = force_masked_walk(i, neighbours, neighbour_count, capacity, contact_mask,
                              forces.make_inputs(positions, radii, L, off, contact_number, want_stress, want_energy))
        return s.force, s.energy, s.stress, s.sum_d, s.sum_dd

    @wp.func
    def settled_contacts(i: int, found: int, contact_number: wp.array(dtype=wp.int32)):
        """n_i after a force loop: the contacts it found, stored, for a law
        that counts in that loop; the count pass's otherwise."""
        if wp.static(count_here):
            contact_number[i] = found
            return found
        return contact_number[i]

    @wp.func
    def dissipative_term(sum_d: vec3, sum_dd: vec3, w: vec3, rate: dtype, drag: dtype):
        """Bubble i's term of the dissipative stress Σ_pairs r_ij ⊗ b(v_j − v_i),
        counted as its contact stress is (each bubble adds half):
        b(−2 D_i ⊗ w_i − γ̇ T_i ⊗ x̂), from the moments of its force walk.

        With v_j(image) − v_i = w_j − w_i − γ̇ (r_ij)_y x̂ (box.py) and
        r_ji = −r_ij, the w_j of every pair moves to bubble j's own term:
        Σ_i Σ_j r_ij ⊗ w_j = −Σ_j D_j ⊗ w_j. The system sum is that of the
        walk over pairs (observables.dissipative_funcs) to round-off; the
        per-bubble split is not (no observable reports it)."""
        return wp.outer(sum_d, w * (dtype(-2.0) * drag)) - wp.outer(sum_dd, vec3(rate * drag, zero, zero))

    return SimpleNamespace(bubble_contacts=bubble_contacts, bubble_forces=bubble_forces,
                           bubble_contacts_masked=bubble_contacts_masked, bubble_forces_masked=bubble_forces_masked,
                           settled_contacts=settled_contacts, dissipative_term=dissipative_term,
                           count_here=count_here)


@wp.func
def zero_slots(thread: int, threads: int, zero_pairs: int, zero_diss: int, pair_sums: wp.array3d(dtype=wp.float64),
               diss_sums: wp.array3d(dtype=wp.float64)):
    """This thread's share of the per-system partial sums set to zero
    (``zero_pairs``: the contact stress and energy; ``zero_diss``: the
    dissipative stress); slots thread, thread + threads, …"""
    slots = pair_sums.shape[1]
    k = thread
    while k < pair_sums.shape[0] * slots:
        if zero_pairs != 0:
            for e in range(pair_sums.shape[2]):
                pair_sums[k // slots, k % slots, e] = wp.float64(0.0)
        if zero_diss != 0:
            for e in range(diss_sums.shape[2]):
                diss_sums[k // slots, k % slots, e] = wp.float64(0.0)
        k += threads


@functools.cache
def count_kernel(dtype, law, lanes=1, fast=False, packed=False, masked=False, moments=False):
    """``count_contacts`` for ``lanes`` threads per bubble (``fast``: fast
    math, see ``device.engine_kernel``; ``packed``: ``positions`` are
    (x, y, z, R) points, ``gather_funcs``; ``masked``, one lane a
    bubble: also each bubble's contact mask, ``Tuning.contact_masks``; ``moments``,
    with ``masked``: also D_i and T_i into ``moment_d`` and ``moment_dd``,
    for a force walk compiled with ``moments``, ``Tuning.moments_in_count``). With
    ``zero_pairs`` / ``zero_diss`` it also sets the per-system sums of the
    force walk that follows to zero (no memsets of their own)."""
    if masked and lanes != 1:
        raise ValueError(f"contact masks need one lane a bubble, got lanes={lanes}")
    if moments and not masked:
        raise ValueError("the count walk gives the moments only with the contact masks (masked=True)")
    vec3 = vec3_type(dtype)
    point = gather_funcs(dtype, packed).point
    loops = neighbour_funcs(dtype, law, packed=packed)

    # a key of its own: a Heun step's graph holds both variants
    @engine_kernel(fast, name="count_contacts_moments" if moments else None)
    def count_contacts(
        neighbours: wp.array2d(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        capacity: int,
        positions: wp.array(dtype=point),
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        offset: wp.array(dtype=dtype),
        n_per_system: int,
        zero_pairs: int,
        zero_diss: int,
        contact_number: wp.array(dtype=wp.int32),
        contact_mask: wp.array(dtype=wp.uint32),
        pair_sums: wp.array3d(dtype=wp.float64),
        diss_sums: wp.array3d(dtype=wp.float64),
        moment_d: wp.array(dtype=vec3),
        moment_dd: wp.array(dtype=vec3),
    ):
        # bubble i, and this thread's lane of its block
        i, lane = int(0), int(0)
        if wp.static(lanes > 1):
            i, lane = wp.tid()
        else:
            i = wp.tid()
        b = i // n_per_system
        if lane == 0 and (zero_pairs != 0 or zero_diss != 0):
            # the per-system sums that the force walk after this one adds to,
            # zeroed here instead of by memsets of their own
            zero_slots(i, contact_number.shape[0], zero_pairs, zero_diss, pair_sums, diss_sums)
        n = int(0)
        if wp.static(masked):
            n, mask, sum_d, sum_dd = loops.bubble_contacts_masked(i, neighbours, neighbour_count, capacity,
                                                                  positions, radii, box_length[b], offset[b])
            contact_mask[i] = mask
            if wp.static(moments):
                moment_d[i] = sum_d
                moment_dd[i] = sum_dd
        else:
            n = loops.bubble_contacts(i, lane, lanes, neighbours, neighbour_count, capacity, positions, radii,
                                      box_length[b], offset[b])
        if wp.static(lanes > 1):
            n = wp.tile_sum(wp.tile(n))[0]
        if lane == 0:
            contact_number[i] = n

    return count_contacts


@functools.cache
def force_kernel(dtype, law, lanes=1, sum_block=0, fast=False, packed=False, dissipative=False, totals=False, with_sums=True, heun=0, masked=False, with_energy=True, moments=False):
    """``pair_forces`` for ``law``, compiled for ``dtype`` and ``lanes``
    threads per bubble (see ``launch_partners``); ``sum_block`` > 0 (with one
    lane) reduces the per-system sums over blocks of that many bubbles;
    ``fast``: fast math (``device.engine_kernel``); ``packed``:
    ``positions`` are (x, y, z, R) points (``gather_funcs``);
    ``dissipative``: with ``want_stress`` the walk also gives the
    dissipative stress at these positions, each bubble's term
    (``dissipative_term``) into ``diss_sums`` (else not touched), so that it
    needs no walk of its own; ``totals`` (with ``sum_block``): the sums as
    transposed warp totals where no warp reaches a second system
    (``Tuning.warp_totals``); ``with_sums`` False: a walk that gives no per-system sums
    whatever ``want_stress`` and ``want_energy`` say (the second evaluation
    of a Heun step): compiled without their accumulators, so that it holds
    fewer registers and more warps an SM. ``heun`` (one lane a bubble): the
    walk also makes its bubble's part of a Heun step, so that the step
    needs no integration kernels (``Tuning.fold_heun``): 1, the walk at t predicts
    r* = r + v Δt into ``moved`` (wrapped with ``offset_new``, the offset at
    t + Δt), with ``packed`` also as (x, y, z, R) into ``moved_points`` for
    the walks at r*, and checks the list at r*; 2, the walk at r* corrects
    r' = r + ½(v + v*)Δt into ``moved`` (which holds r: no walk gathers it),
    from v, w of t still in ``velocity`` and ``nonaffine`` (each bubble
    reads only its own before writing v*, w*), and checks the list at r'.
    0: neither (``moved`` and the rest are not touched).
    ``masked`` (one lane a bubble, a law that needs contact numbers): the
    walk visits the contacts of ``contact_mask`` (the count walk's at these
    positions, ``Tuning.contact_masks``), not every list entry. ``with_energy``
    False: a walk that gives no pair energy whatever ``want_energy`` says,
    compiled without its accumulator. ``moments`` (with ``masked`` and
    ``dissipative``): the walk takes D_i, T_i from ``moment_d`` and
    ``moment_dd``, which the count walk at these positions wrote
    (``count_kernel(moments=True)``), instead of adding them itself: six
    accumulators fewer in the partner loop (``Tuning.moments_in_count``)."""
    if masked and (lanes != 1 or not law.needs_contact_numbers):
        raise ValueError("contact masks need one lane a bubble and a law that needs contact numbers")
    if moments and not (masked and dissipative):
        raise ValueError("a force walk takes the moments from the count walk only with masked=True and "
                         "dissipative=True")
    if heun not in (0, 1, 2) or (heun and lanes != 1):
        raise ValueError(f"heun must be 0, 1 or 2, and 1 or 2 only with one lane a bubble; "
                         f"got heun={heun!r}, lanes={lanes}")
    vec3 = vec3_type(dtype)
    mat33 = mat33_type(dtype)
    point = gather_funcs(dtype, packed).point
    loops = neighbour_funcs(dtype, law, packed=packed, moments=not moments)
    count_here = loops.count_here
    sums = sum_funcs(dtype)
    add_pair_sums, add_stress_sums = sums.add_pair_sums, sums.add_stress_sums
    # tile functions only where they are used: a module without tiles stays lean on the CPU
    lanes_of = (lane_funcs(dtype) if lanes > 1 or sum_block > 0 else
                SimpleNamespace(block_sum_vec3=None, block_sum_mat33=None, add_block_sums=None,
                                add_warp_totals=None))
    block_sum_vec3, block_sum_mat33, add_block_sums, add_warp_totals = (
        lanes_of.block_sum_vec3, lanes_of.block_sum_mat33, lanes_of.add_block_sums, lanes_of.add_warp_totals)
    zero = dtype(0.0)

    # a key of its own: a Heun step's graph holds both variants
    diss_flag = 1 if dissipative else 0
    name = "pair_forces_dissipative" if dissipative else (None if with_sums else "pair_forces_bare")
    if heun:
        name = (name or "pair_forces") + ("_predict" if heun == 1 else "_correct")
    if masked:
        name = (name or "pair_forces") + "_masked"
    if moments:
        name += "_moments"
    if with_sums and not with_energy:
        name = (name or "pair_forces") + "_without_energy"
    motion = dynamics_funcs(dtype)
    list_expired, mark_expired = motion.list_expired, motion.mark_expired
    heun_predictor, heun_corrector = motion.heun_predictor, motion.heun_corrector
    drag_velocity, velocity_of = motion.drag_velocity, motion.velocity
    check_bubble = guard_funcs(dtype).check_bubble

    @engine_kernel(fast, name=name)
    def pair_forces(
        neighbours: wp.array2d(dtype=wp.int32),
        neighbour_count: wp.array(dtype=wp.int32),
        capacity: int,
        positions: wp.array(dtype=point),
        radii: wp.array(dtype=dtype),
        box_length: wp.array(dtype=dtype),
        offset: wp.array(dtype=dtype),
        n_per_system: int,
        shear_rate: wp.array(dtype=dtype),
        drag: dtype,
        want_stress: int,
        want_energy: int,
        slots: int,
        dt: dtype,
        offset_new: wp.array(dtype=dtype),
        strain: wp.array(dtype=wp.float64),
        strain_at_build: wp.array(dtype=wp.float64),
        reach: dtype,
        trigger: dtype,
        chunk_step: wp.array(dtype=wp.int32),
        contact_mask: wp.array(dtype=wp.uint32),
        moment_d: wp.array(dtype=vec3),
        moment_dd: wp.array(dtype=vec3),
        guard_mode: int,
        guard_speed: dtype,
        step_count: wp.array(dtype=wp.int32),
        step_offset: int,
        contact_number: wp.array(dtype=wp.int32),
        force: wp.array(dtype=vec3),
        nonaffine: wp.array(dtype=vec3),
        velocity: wp.array(dtype=vec3),
        pair_sums: wp.array3d(dtype=wp.float64),
        diss_sums: wp.array3d(dtype=wp.float64),
        moved: wp.array(dtype=vec3),
        moved_points: wp.array(dtype=point),
        displacement: wp.array(dtype=vec3),
        rebuild: wp.array(dtype=wp.int32),
        expired_at: wp.array(dtype=wp.int32),
        guard: wp.array(dtype=wp.int32),
        guard_value: wp.array(dtype=wp.float64),
    ):
        i, lane = int(0), int(0)
        if wp.static(lanes > 1):
            i, lane = wp.tid()
        else:
            i = wp.tid()
        thread, n_total = i, force.shape[0]
        valid = True
        if wp.static(sum_block > 0):
            i, valid = padded_bubble(thread, n_total)
        b = i // n_per_system
        # constants where the walk gives no sums: the compiler drops their accumulators
        ws = want_stress
        we = want_energy
        if wp.static(not with_sums):
            ws = 0
            we = 0
        if wp.static(not with_energy):
            we = 0
        f_i, n = vec3(), int(0)
        energy, stress, sum_d, sum_dd = zero, mat33(), vec3(), vec3()
        if wp.static(masked):
            f_i, energy, stress, sum_d, sum_dd = loops.bubble_forces_masked(
                i, neighbours, neighbour_count, capacity, positions, radii, box_length[b], offset[b], contact_number,
                contact_mask, ws, we)
        else:
            f_i, n, energy, stress, sum_d, sum_dd = loops.bubble_forces(
                i, lane, lanes, neighbours, neighbour_count, capacity, positions, radii, box_length[b], offset[b],
                contact_number, ws, we)
        # the lanes of a block share one bubble's partners: sum their parts
        if wp.static(lanes > 1):
            f_i = block_sum_vec3(f_i)
            if wp.static(count_here):
                n = wp.tile_sum(wp.tile(n))[0]
            if ws != 0:
                stress = block_sum_mat33(stress)
                if wp.static(dissipative):
                    sum_d = block_sum_vec3(sum_d)
                    sum_dd = block_sum_vec3(sum_dd)
            if we != 0:
                energy = wp.tile_sum(wp.tile(energy))[0]
        diss = mat33()
        if lane == 0 and valid:
            force[i] = f_i
            n = loops.settled_contacts(i, n, contact_number)
            # velocity (3) with mean-field drag, in the same pass: it needs only F_i and n_i
            w = drag_velocity(f_i, n, drag)
            q_i = positions[i]
            check_bubble(i, vec3(q_i[0], q_i[1], q_i[2]), f_i, w, guard_mode, guard_speed, step_count, step_offset,
                         guard, guard_value)
            v = velocity_of(w, q_i[1], shear_rate[b])
            if wp.static(heun == 2):
                # the corrector, from this bubble's v, w at t (read before they are overwritten)
                p_new, d_new = heun_corrector(moved[i], velocity[i], nonaffine[i], w, shear_rate[b], dt,
                                              box_length[b], offset_new[b], displacement[i])
                moved[i] = p_new
                displacement[i] = d_new
                if list_expired(d_new, strain[b] - strain_at_build[b], reach, trigger):
                    mark_expired(rebuild, expired_at, chunk_step, 1)
            nonaffine[i] = w
            velocity[i] = v
            if wp.static(heun == 1):
                q = positions[i]
                predicted, d_predicted = heun_predictor(vec3(q[0], q[1], q[2]), v, w, dt, box_length[b],
                                                        offset_new[b], displacement[i])
                moved[i] = predicted
                if wp.static(packed):
                    moved_points[i] = point(predicted[0], predicted[1], predicted[2], q[3])
                # the predicted point is evaluated with the same list: check it too
                if list_expired(d_predicted, strain[b] - strain_at_build[b], reach, trigger):
                    mark_expired(rebuild, expired_at, chunk_step, 0)
            if wp.static(dissipative):
                if ws != 0:
                    if wp.static(moments):
                        sum_d = moment_d[i]
                        sum_dd = moment_dd[i]
                    diss = loops.dissipative_term(sum_d, sum_dd, w, shear_rate[b], drag)
            if wp.static(sum_block == 0 and with_sums):
                slot = (i - b * n_per_system) % slots
                add_pair_sums(pair_sums, b, slot, ws, we, stress, energy)
                if wp.static(dissipative):
                    if ws != 0:
                        add_stress_sums(diss_sums, b, slot, diss)
        if wp.static(sum_block > 0 and with_sums):
            # systems of whole warps, or one system: no warp reaches two (a
            # condition of the whole launch), and the transposed sums apply;
            # nothing wanted, nothing summed (flags of the whole launch)
            if wp.static(totals) and (n_per_system % WARP == 0 or n_total <= n_per_system):
                if ws != 0 or we != 0:
                    add_warp_totals(pair_sums, diss_sums, thread, n_total, n_per_system, slots, valid, ws, we,
                                    wp.static(diss_flag) * ws, stress, energy, diss)
            else:
                add_block_sums(pair_sums, thread, n_total, n_per_system, slots, valid, b, ws, we, stress, energy, 9)
                if wp.static(dissipative):
                    add_block_sums(diss_sums, thread, n_total, n_per_system, slots, valid, b, ws, 0, diss, zero, 0)

    return pair_forces


@functools.cache
def sum_funcs(dtype):
    mat33 = mat33_type(dtype)
    pair_share = share_func(dtype)

    @wp.func
    def add_pair_sums(pair_sums: wp.array3d(dtype=wp.float64), b: int, slot: int, want_stress: int,
                      want_energy: int, stress: mat33, energy: dtype):
        # each bubble adds half of each of its pairs, into one of `slots`
        # partial sums per system (few bubbles share an address: few collisions)
        if want_stress != 0:
            for a in range(3):
                for c in range(3):
                    wp.atomic_add(pair_sums, b, slot, 3 * a + c, pair_share(stress[a, c]))
        if want_energy != 0:
            wp.atomic_add(pair_sums, b, slot, 9, pair_share(energy))

    @wp.func
    def add_stress_sums(sums: wp.array3d(dtype=wp.float64), b: int, slot: int, stress: mat33):
        for a in range(3):
            for c in range(3):
                wp.atomic_add(sums, b, slot, 3 * a + c, pair_share(stress[a, c]))

    return SimpleNamespace(add_pair_sums=add_pair_sums, add_stress_sums=add_stress_sums)


#: threads per bubble in the neighbour loops of small systems on CUDA devices (one warp)
PARTNER_LANES = 32
#: "auto" shares partners among lanes up to this many bubbles in all: above,
#: one lane a bubble already fills the GPU and 32 lanes only add idle
#: threads (the crossover measured near 10^4, docs/bench/HISTORY.md)
PARTNER_LANES_AUTO_MAX = 12_000


def partner_lanes(device, n_total, lanes="auto") -> int:
    """Threads per bubble for the neighbour loops: "auto" gives 32 on a GPU
    for up to 12 000 bubbles in all, else 1. A CPU block is one thread unless
    ``wp.config.enable_cpu_blocks`` is set, so there any request gives 1."""
    if device.is_cpu and not wp.config.enable_cpu_blocks:
        return 1
    if lanes == "auto":
        return PARTNER_LANES if device.is_cuda and n_total <= PARTNER_LANES_AUTO_MAX else 1
    return int(lanes)


#: threads per block of the launches whose per-system sums are added over warps:
#: the force walk that gives the stress holds 91-94 registers a thread, so
#: an SM holds 5 blocks of 128 (20 warps) against 2 of 256 (16), and the
#: walk is latency-bound (docs/bench/HISTORY.md, v10)
SUM_BLOCK = 128

def sum_block_size(device, lanes, n_per_system, threads=SUM_BLOCK) -> int:
    """Threads per block of a launch padded to whole blocks, so that the
    per-system sums can be added over each warp before the atomics:
    ``threads`` (``Tuning.sum_block_threads``) for one lane per bubble on a
    GPU (or with CPU blocks) in systems of at least 32 bubbles (a warp then
    spans at most two systems), else 0 (each bubble adds its own)."""
    if lanes > 1 or n_per_system < WARP or (device.is_cpu and not wp.config.enable_cpu_blocks):
        return 0
    return threads


def launch_partners(kernel, n_bubbles, lanes, inputs, outputs, device, sum_block=0):
    """Launch a neighbour loop compiled for ``lanes`` and ``sum_block``:
    ``lanes`` threads per bubble, or one thread per bubble (in whole blocks of
    ``sum_block`` threads when that is > 0)."""
    if lanes > 1:
        wp.launch_tiled(kernel, dim=[n_bubbles], inputs=inputs, outputs=outputs, block_dim=lanes, device=device)
    elif sum_block > 0:
        padded = -(-n_bubbles // sum_block) * sum_block
        wp.launch(kernel, dim=padded, inputs=inputs, outputs=outputs, block_dim=sum_block, device=device)
    else:
        wp.launch(kernel, dim=n_bubbles, inputs=inputs, outputs=outputs, device=device)
