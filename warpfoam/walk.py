"""The neighbour walk: one bubble's partners, four a round, each pair handed
to a pair function.

Every sum over a bubble's contacts in warpfoam — its contact number, its
force, energy and contact stress, the moments of its dissipative stress, the
dissipative stress itself — is this one traversal with a different
``PairWork``: what is known of bubble i (``Here``), what is gathered of a
partner (``Partner``), the running sums (``Sums``), and two ``@wp.func``

* ``gather(inputs, j) -> Partner``: partner j's data;
* ``add(inputs, here, sums, partner, entry, listed) -> Sums``: the sums with
  the pair (i, j) added, where ``listed`` (False for an index past the end
  of a round, which repeats the last partner); ``entry`` is j's place in
  bubble i's list.

``start(inputs, i) -> Here`` reads bubble i. ``inputs`` is one struct of the
arrays and scalars the pair work reads (built in the kernel by the work's
``inputs`` function). A new sum over contacts is a new ``PairWork``; the
traversal is not written again.

The traversal (``walk_func``): lane ``lane`` of ``lanes`` takes list entries
lane, lane + lanes, … (all of them for lane 0 of 1), in rounds of four: the
index loads, then the four partners' gathers, are issued together, so that a
thread waits one round of memory latency per four partners instead of one
per partner (every system size is bound by that latency). In ``full_rounds``
the last round is as wide as the others: its indices past the end repeat
the last partner, gathered but not added (``listed`` False), so that a
bubble of 11 partners waits three rounds, not two and then three of one.
Without it, the partners that do not fill a last round are taken one at a
time (fewer registers: the system blocks of blocks.py). Either way the pairs
are added in ascending list order, as in a loop of one, so the sums are the
same to the last bit.

``every_partner``: every other bubble of the system, in ascending order,
instead of the list (``capacity`` passes N; the list is not read): the
contacts, and the order in which they are added, are those of any valid
list. ``masked_walk_func``: one lane a bubble, over the entries set in a
contact mask (bit m for list entry m < MASK_BITS) and then every entry past
MASK_BITS — the contacts that a count walk at the same positions found.
"""

import functools
from types import SimpleNamespace

import warp as wp

from .device import vec3_type
from .loads import load_func

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})

#: list entries of a bubble that its contact mask covers (one bit each)
MASK_BITS = 32


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __ffs((int)x) - 1;
#else
    return __builtin_ctz(x);
#endif
""")
def lowest_bit(x: wp.uint32) -> int:
    """Index of the lowest set bit of x (x != 0)."""
    ...


@wp.func
def next_contact(mask: wp.uint32, fallback: int):
    """(the lowest entry of mask, or fallback where it is empty; mask without it)."""
    if mask == wp.uint32(0):
        return fallback, mask
    return lowest_bit(mask), mask & (mask - wp.uint32(1))

@functools.cache
def gather_funcs(dtype, packed=False):
    """(point, gather, gather_position): ``gather(points, radii, j)`` gives (r_j, R_j)
    from a vec3 array of positions and an array of radii, or, with
    ``packed``, from one vec4 array of (x, y, z, R): one 16-byte load per
    partner instead of four 4-byte ones (``radii`` is then not read);
    ``gather_position(points, j)`` gives r_j alone."""
    vec3 = vec3_type(dtype)
    point = wp.types.vector(4, dtype) if packed else vec3

    # loads without Warp's index arithmetic (loads.py); a float32 point in one 128-bit load
    load_point = load_func(point)
    load_radius = load_func(dtype)

    if packed:
        @wp.func
        def gather(points: wp.array(dtype=point), radii: wp.array(dtype=dtype), j: int):
            q = load_point(points, j)
            return vec3(q[0], q[1], q[2]), q[3]

        @wp.func
        def gather_position(points: wp.array(dtype=point), j: int):
            q = load_point(points, j)
            return vec3(q[0], q[1], q[2])
    else:
        @wp.func
        def gather(points: wp.array(dtype=point), radii: wp.array(dtype=dtype), j: int):
            return load_point(points, j), load_radius(radii, j)

        @wp.func
        def gather_position(points: wp.array(dtype=point), j: int):
            return load_point(points, j)

    return SimpleNamespace(point=point, gather=gather, gather_position=gather_position)


class PairWork(SimpleNamespace):
    """What a walk does with each pair: ``Here``, ``Partner``, ``Sums`` (Warp
    structs), ``inputs`` (a ``@wp.func`` building the work's input struct),
    ``start``, ``gather`` and ``add`` (``@wp.func``, module docstring).
    Compared by identity, so that the walks built on it can be cached."""

    __eq__ = object.__eq__
    __hash__ = object.__hash__


def partner_funcs(every_partner=False):
    """(partner_count, partner, four_partners, four_partners_capped): how
    many partners of bubble i a lane visits, its m-th one, and its m-th to
    (m + 3)-th — lane l of ``lanes`` takes list entries l, l + lanes, …
    With ``every_partner`` the "list" is every other bubble of the system in
    ascending order (``capacity`` then passes N; the list arrays are not read)."""
    load_entry = load_func(wp.int32, 2)

    @wp.func
    def partner_count(i: int, lane: int, lanes: int, neighbour_count: wp.array(dtype=wp.int32), capacity: int):
        if wp.static(every_partner):
            return (capacity - 1 - lane + lanes - 1) // lanes
        return (neighbour_count[i] - lane + lanes - 1) // lanes

    @wp.func
    def partner(i: int, lane: int, lanes: int, m: int, neighbours: wp.array2d(dtype=wp.int32), capacity: int):
        if wp.static(every_partner):
            j = i - i % capacity + lane + m * lanes
            if j >= i:
                j += 1
            return j
        return load_entry(neighbours, i, lane + m * lanes)

    @wp.func
    def four_partners(i: int, lane: int, lanes: int, m: int, neighbours: wp.array2d(dtype=wp.int32), capacity: int):
        """Partners m … m + 3 of this lane (m + 3 < its partner count)."""
        return (partner(i, lane, lanes, m, neighbours, capacity), partner(i, lane, lanes, m + 1, neighbours, capacity),
                partner(i, lane, lanes, m + 2, neighbours, capacity), partner(i, lane, lanes, m + 3, neighbours, capacity))

    @wp.func
    def four_partners_capped(i: int, lane: int, lanes: int, m: int, last: int,
                             neighbours: wp.array2d(dtype=wp.int32), capacity: int):
        """Partners m … m + 3 of this lane, each index capped at ``last``
        (its last partner): past the end the last one again, gathered but not
        added."""
        return (partner(i, lane, lanes, wp.min(m, last), neighbours, capacity),
                partner(i, lane, lanes, wp.min(m + 1, last), neighbours, capacity),
                partner(i, lane, lanes, wp.min(m + 2, last), neighbours, capacity),
                partner(i, lane, lanes, wp.min(m + 3, last), neighbours, capacity))

    return SimpleNamespace(partner_count=partner_count, partner=partner, four_partners=four_partners,
                           four_partners_capped=four_partners_capped)


def _add_four(work):
    Inputs, Here, Sums = work.Inputs, work.Here, work.Sums
    gather, add = work.gather, work.add

    @wp.func
    def add_four(inputs: Inputs, here: Here, sums: Sums, j0: int, j1: int, j2: int, j3: int, entry: int,
                 ok1: bool, ok2: bool, ok3: bool):
        """The sums with partners j0 … j3 (list entries entry … entry + 3)
        added, j1 … j3 only where ok: their gathers issued together, their
        sums in that order."""
        a0, a1, a2, a3 = gather(inputs, j0), gather(inputs, j1), gather(inputs, j2), gather(inputs, j3)
        out = add(inputs, here, sums, a0, entry, True)
        out = add(inputs, here, out, a1, entry + 1, ok1)
        out = add(inputs, here, out, a2, entry + 2, ok2)
        out = add(inputs, here, out, a3, entry + 3, ok3)
        return out

    return add_four


def walk_func(work, every_partner=False, full_rounds=True):
    """``walk(i, lane, lanes, neighbours, neighbour_count, capacity, inputs)
    -> Sums``: ``work`` over this lane's share of bubble i's partners
    (module docstring)."""
    key = (work, every_partner, full_rounds)
    if key not in _WALKS:
        _WALKS[key] = _walk(work, every_partner, full_rounds)
    return _WALKS[key]


_WALKS = {}


def _walk(work, every_partner, full_rounds):
    Inputs, Sums = work.Inputs, work.Sums
    start, gather, add = work.start, work.gather, work.add
    add_four = _add_four(work)
    partners = partner_funcs(every_partner)
    partner_count, partner = partners.partner_count, partners.partner
    four_partners, four_partners_capped = partners.four_partners, partners.four_partners_capped

    @wp.func
    def walk(i: int, lane: int, lanes: int, neighbours: wp.array2d(dtype=wp.int32),
             neighbour_count: wp.array(dtype=wp.int32), capacity: int, inputs: Inputs):
        here = start(inputs, i)
        sums = Sums()
        count = partner_count(i, lane, lanes, neighbour_count, capacity)
        last = count - 1
        m = int(0)
        if wp.static(not full_rounds):
            while m + 4 <= count:
                j0, j1, j2, j3 = four_partners(i, lane, lanes, m, neighbours, capacity)
                sums = add_four(inputs, here, sums, j0, j1, j2, j3, m, True, True, True)
                m += 4
            while m < count:
                sums = add(inputs, here, sums, gather(inputs, partner(i, lane, lanes, m, neighbours, capacity)), m,
                           True)
                m += 1
        if wp.static(full_rounds):
            while m < count:
                j0, j1, j2, j3 = four_partners_capped(i, lane, lanes, m, last, neighbours, capacity)
                sums = add_four(inputs, here, sums, j0, j1, j2, j3, m, m + 1 < count, m + 2 < count, m + 3 < count)
                m += 4
        return sums

    return walk


def masked_walk_func(work):
    """``walk(i, neighbours, neighbour_count, capacity, contact_mask, inputs)
    -> Sums``: ``work`` over the list entries of bubble i set in its contact
    mask, four a round, then its entries past MASK_BITS as ``walk_func``
    takes them (one lane a bubble). The pairs are added in the order of the
    full walk, so where the mask holds every contact and ``add`` adds only
    contacts the sums are the full walk's to the last bit."""
    key = (work, "masked")
    if key not in _WALKS:
        _WALKS[key] = _masked_walk(work)
    return _WALKS[key]


def _masked_walk(work):
    Inputs, Sums = work.Inputs, work.Sums
    start, gather, add = work.start, work.gather, work.add
    add_four = _add_four(work)
    partners = partner_funcs()
    partner_count, partner, four_partners_capped = (partners.partner_count, partners.partner,
                                                    partners.four_partners_capped)

    @wp.func
    def masked_walk(i: int, neighbours: wp.array2d(dtype=wp.int32), neighbour_count: wp.array(dtype=wp.int32),
                    capacity: int, contact_mask: wp.array(dtype=wp.uint32), inputs: Inputs):
        here = start(inputs, i)
        sums = Sums()
        mask = contact_mask[i]
        while mask != wp.uint32(0):
            # up to four set entries a round; an empty one repeats the first, gathered but not added
            m0, mask = next_contact(mask, 0)
            m1, mask = next_contact(mask, m0)
            m2, mask = next_contact(mask, m0)
            m3, mask = next_contact(mask, m0)
            j0, j1 = partner(i, 0, 1, m0, neighbours, capacity), partner(i, 0, 1, m1, neighbours, capacity)
            j2, j3 = partner(i, 0, 1, m2, neighbours, capacity), partner(i, 0, 1, m3, neighbours, capacity)
            a0, a1, a2, a3 = gather(inputs, j0), gather(inputs, j1), gather(inputs, j2), gather(inputs, j3)
            sums = add(inputs, here, sums, a0, m0, True)
            sums = add(inputs, here, sums, a1, m1, m1 != m0)
            sums = add(inputs, here, sums, a2, m2, m2 != m0)
            sums = add(inputs, here, sums, a3, m3, m3 != m0)
        count = partner_count(i, 0, 1, neighbour_count, capacity)
        last = count - 1
        m = int(wp.static(MASK_BITS))
        while m < count:
            j0, j1, j2, j3 = four_partners_capped(i, 0, 1, m, last, neighbours, capacity)
            sums = add_four(inputs, here, sums, j0, j1, j2, j3, m, m + 1 < count, m + 2 < count, m + 3 < count)
            m += 4
        return sums

    return masked_walk
