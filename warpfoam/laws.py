"""Contact laws: the force between two touching bubbles and its pair energy.

A law is a small frozen dataclass that knows

* ``needs_contact_numbers``: whether its force depends on n_i, n_j (if not,
  the engine counts contacts in the same pass as the forces, once);
* ``wp_bubble(dtype)``: a ``@wp.func`` ``(n) -> vec2`` of the per-bubble
  terms the law needs from a contact number (for law (9): c(n), α(n)), so
  that the force loop evaluates them once per bubble for i;
* ``wp_pair(dtype)``: a ``@wp.func`` ``(R_i, R_j, t_i, t_j, ξ) -> vec2``, with
  t the bubble terms, that returns (|F_ij|, E_ij): the magnitude of the
  repulsive force on i along r̂_ij and the pair energy, both for one contact;
* ``np_pair(...)``: the same in float64 NumPy, for checks and plots.

Units: radii in ⟨R⟩, force in F0 = σ⟨R⟩, energy in F0⟨R⟩. ξ is the
dimensionless compression (7): ξ = (R_i + R_j − |r_ij|)/(R_i + R_j).

New laws plug in by providing the same three members. The laws here:
law (9) (:class:`ApproximateLaw`, the paper's default), the rigorous law
(5)–(8) (:class:`RigorousLaw`, a root solve per contact inside its pair
function) and Durian's harmonic law (:class:`HarmonicLaw`).
"""


import dataclasses
import functools
import math

import numpy as np
import warp as wp

# no adjoints are needed: skipping them halves compile time
wp.set_module_options({"enable_backward": False})

# Fits (10)–(11) of the paper to Lacasse et al.'s Table 1 (n = 2 … 20).
C_FIT = (1.68e-3, 6.74e-4, 5.52e-4, -2.08e-5)
ALPHA_FIT = (1.96, 5.20e-2, -9.28e-4)
TABLE1_RANGE = (2, 20)

#: Table 1 itself, (n, c, α) for each configuration of contacting surfaces:
#: parallel plates, two pairs of perpendicular plates and a tetrahedron
#: (both n = 4), a cube, an octahedron, a rhombic and a pentagonal
#: dodecahedron (both n = 12), an icosahedron
TABLE1 = ((2, 0.007, 2.1), (4, 0.012, 2.1), (4, 0.014, 2.1), (6, 0.021, 2.2), (8, 0.027, 2.3),
          (12, 0.055, 2.5), (12, 0.054, 2.5), (20, 0.069, 2.6))


def table1_nodes():
    """(n, c, α) of Table 1 with its two n = 4 rows and its two n = 12 rows
    each made one, their mean (the two differ by 15 % in c at n = 4, 2 % at
    n = 12, not at all in α): the nodes of the interpolation in n."""
    nodes = {}
    for n, c, a in TABLE1:
        nodes.setdefault(n, []).append((c, a))
    return tuple((n, float(np.mean([v[0] for v in rows])), float(np.mean([v[1] for v in rows])))
                 for n, rows in sorted(nodes.items()))


def np_table_constants(n):
    """c(n), α(n) interpolated linearly in n between Table 1's nodes
    (:func:`table1_nodes`), held at the end nodes' values outside n = 2 … 20."""
    nodes = np.array(table1_nodes())
    n = np.asarray(n, dtype=np.float64)
    return np.interp(n, nodes[:, 0], nodes[:, 1]), np.interp(n, nodes[:, 0], nodes[:, 2])


def np_c_fit(n):
    """Fit (10): c(n), evaluated as written (no clamping)."""
    n = np.asarray(n, dtype=np.float64)
    return C_FIT[0] + C_FIT[1] * n + C_FIT[2] * n**2 + C_FIT[3] * n**3


def np_alpha_fit(n):
    """Fit (11): α(n), evaluated as written (no clamping)."""
    n = np.asarray(n, dtype=np.float64)
    return ALPHA_FIT[0] + ALPHA_FIT[1] * n + ALPHA_FIT[2] * n**2


def np_compression_term(xi):
    """(1 − ξ)^−3 − 1, written without cancellation: ξ(3 − 3ξ + ξ²)/(1 − ξ)³."""
    xi = np.asarray(xi, dtype=np.float64)
    return xi * (3.0 - 3.0 * xi + xi * xi) / (1.0 - xi) ** 3


@dataclasses.dataclass(frozen=True, kw_only=True)
class ApproximateLaw:
    """The paper's default law (9), with c(n), α(n) from fits (10)–(11).

    |F_ij| = 6π (R_i+R_j) c̄ ᾱ [(1−ξ)^−3 − 1]^(ᾱ−1) (1−ξ)^−4,
    E_ij  = 2π (R_i+R_j)² c̄ [(1−ξ)^−3 − 1]^ᾱ,
    c̄ = ½(c(n_i) + c(n_j)), ᾱ = ½(α(n_i) + α(n_j)).

    |F| = dE/dδ with δ = (R_i+R_j)ξ the overlap, at fixed n_i, n_j.

    Outside Table 1: the fits are evaluated at n clamped into
    [``n_min``, ``n_max``], by default Table 1's range [2, 20]. Clamping
    matters: unclamped, c(n) peaks near n ≈ 18 and turns negative past
    n ≈ 27, which would make a crowded bubble attract its neighbours. Setting
    ``n_min=1, n_max=26`` extends the fits as far as c(n) stays positive.

    ``constants="table"``: c(n), α(n) from Table 1 itself instead of the
    fits, interpolated linearly in n between its rows (the two n = 4 rows
    and the two n = 12 rows each taken as their mean) and held at its end
    rows outside n = 2 … 20 (after the clamp into [``n_min``, ``n_max``]).
    """

    n_min: int = TABLE1_RANGE[0]
    n_max: int = TABLE1_RANGE[1]
    constants: str = "fit"

    name = "approximate"
    needs_contact_numbers = True
    #: the blow-up guard's default limit on ξ (guard.py): (1 − ξ)^−4 diverges as ξ → 1
    guard_overlap = 0.75

    def __post_init__(self):
        if not (isinstance(self.n_min, int) and isinstance(self.n_max, int)):
            raise ValueError(f"n_min and n_max must be integers, got {self.n_min!r}, {self.n_max!r}")
        if not 1 <= self.n_min <= self.n_max <= 26:
            raise ValueError(
                f"need 1 <= n_min <= n_max <= 26 (c(n) > 0 there), got n_min={self.n_min}, n_max={self.n_max}"
            )
        if self.constants not in CONSTANTS:
            raise ValueError(f"constants must be one of {CONSTANTS}, got {self.constants!r}")

    def clamp(self, n):
        return np.clip(np.asarray(n, dtype=np.float64), self.n_min, self.n_max)

    def c(self, n):
        if self.constants == "table":
            return np_table_constants(self.clamp(n))[0]
        return np_c_fit(self.clamp(n))

    def alpha(self, n):
        if self.constants == "table":
            return np_table_constants(self.clamp(n))[1]
        return np_alpha_fit(self.clamp(n))

    def np_pair(self, radius_i, radius_j, n_i, n_j, xi):
        """float64 (|F|, E) for contacts with compression ``xi`` (> 0)."""
        c_bar = 0.5 * (self.c(n_i) + self.c(n_j))
        a_bar = 0.5 * (self.alpha(n_i) + self.alpha(n_j))
        xi = np.asarray(xi, dtype=np.float64)
        g = np_compression_term(xi)
        s = np.asarray(radius_i, dtype=np.float64) + radius_j
        force = 6.0 * np.pi * s * c_bar * a_bar * g ** (a_bar - 1.0) / (1.0 - xi) ** 4
        energy = 2.0 * np.pi * s * s * c_bar * g**a_bar
        return force, energy

    def wp_pair(self, dtype):
        return _approximate_funcs(dtype, self.n_min, self.n_max)[1]

    def wp_bubble(self, dtype):
        return _bubble_func(dtype, self.n_min, self.n_max, self.constants)


@functools.cache
def _approximate_funcs(dtype, n_min, n_max):
    vec2 = wp.types.vector(2, dtype)
    c0, c1, c2, c3 = (dtype(v) for v in C_FIT)
    a0, a1, a2 = (dtype(v) for v in ALPHA_FIT)
    lo, hi = dtype(n_min), dtype(n_max)
    one, three, half = dtype(1.0), dtype(3.0), dtype(0.5)
    six_pi, two_pi = dtype(6.0 * math.pi), dtype(2.0 * math.pi)

    @wp.func
    def c_of(n: dtype):
        return c0 + n * (c1 + n * (c2 + n * c3))

    @wp.func
    def alpha_of(n: dtype):
        return a0 + n * (a1 + n * a2)

    @wp.func
    def approximate_bubble(n: int):
        nc = wp.clamp(dtype(n), lo, hi)
        return vec2(c_of(nc), alpha_of(nc))

    @wp.func
    def approximate_pair(radius_i: dtype, radius_j: dtype, terms_i: vec2, terms_j: vec2, xi: dtype):
        c_bar = half * (terms_i[0] + terms_j[0])
        a_bar = half * (terms_i[1] + terms_j[1])
        inv_q = one / (one - xi)  # one division for (1 − ξ)^−3 and (1 − ξ)^−4
        inv_q3 = inv_q * inv_q * inv_q
        g = xi * (three - three * xi + xi * xi) * inv_q3
        s = radius_i + radius_j
        power = wp.pow(g, a_bar - one)  # one pow serves both: g^ᾱ = g · g^(ᾱ−1)
        force = six_pi * s * c_bar * a_bar * power * inv_q3 * inv_q
        energy = two_pi * s * s * c_bar * g * power
        return vec2(force, energy)

    return approximate_bubble, approximate_pair


@functools.cache
def _table_bubble(dtype, n_min, n_max):
    """(n) -> (c, α) of Table 1, linear in n between its six nodes, as
    arithmetic (a chain of comparisons, no table in memory: the law's terms
    are evaluated for every partner), in np.interp's order of operations."""
    vec2 = wp.types.vector(2, dtype)
    nodes = table1_nodes()
    if len(nodes) != 6:
        raise AssertionError("Table 1 has six nodes in n")
    (n0, c0, a0), (n1, c1, a1), (n2, c2, a2), (n3, c3, a3), (n4, c4, a4), (n5, c5, a5) = (
        (dtype(n), dtype(c), dtype(a)) for n, c, a in nodes)
    sc = [dtype((nodes[k + 1][1] - nodes[k][1]) / (nodes[k + 1][0] - nodes[k][0])) for k in range(5)]
    sa = [dtype((nodes[k + 1][2] - nodes[k][2]) / (nodes[k + 1][0] - nodes[k][0])) for k in range(5)]
    sc0, sc1, sc2, sc3, sc4 = sc
    sa0, sa1, sa2, sa3, sa4 = sa
    lo, hi = dtype(n_min), dtype(n_max)

    @wp.func
    def on_segment(x: dtype, n_lo: dtype, c_lo: dtype, a_lo: dtype, slope_c: dtype, slope_a: dtype):
        return vec2(slope_c * (x - n_lo) + c_lo, slope_a * (x - n_lo) + a_lo)

    @wp.func
    def table_bubble(n: int):
        x = wp.clamp(wp.clamp(dtype(n), lo, hi), n0, n5)
        if x < n1:
            return on_segment(x, n0, c0, a0, sc0, sa0)
        if x < n2:
            return on_segment(x, n1, c1, a1, sc1, sa1)
        if x < n3:
            return on_segment(x, n2, c2, a2, sc2, sa2)
        if x < n4:
            return on_segment(x, n3, c3, a3, sc3, sa3)
        if x < n5:
            return on_segment(x, n4, c4, a4, sc4, sa4)
        return vec2(c5, a5)

    return table_bubble


def _bubble_func(dtype, n_min, n_max, constants):
    if constants == "table":
        return _table_bubble(dtype, n_min, n_max)
    return _approximate_funcs(dtype, n_min, n_max)[0]


def np_face_force(radius, c, alpha, xi):
    """(5): the force of one compressed face of a bubble of radius R with
    constants c, α at compression ξ, 12πRcα[(1−ξ)^−3 − 1]^(α−1)(1−ξ)^−4, and
    its derivative in ξ; float64."""
    xi = np.asarray(xi, dtype=np.float64)
    q = 1.0 - xi
    g = np_compression_term(xi)
    k = 12.0 * np.pi * np.asarray(radius, dtype=np.float64) * c * alpha
    force = k * g ** (alpha - 1.0) / q**4
    slope = k * ((alpha - 1.0) * g ** (alpha - 2.0) * 3.0 / q**8 + 4.0 * g ** (alpha - 1.0) / q**5)
    return force, slope


def np_face_energy(radius, c, alpha, xi):
    """(4) for one face: 4πR²c[(1−ξ)^−3 − 1]^α; float64."""
    return 4.0 * np.pi * np.asarray(radius, dtype=np.float64) ** 2 * c * np_compression_term(xi) ** alpha


@dataclasses.dataclass(frozen=True, kw_only=True)
class RigorousLaw(ApproximateLaw):
    """The paper's rigorous law (5)–(8): each contact is two springs in
    series. Bubble i's face is compressed by ξ_i, j's by ξ_j, with

        R_i ξ_i + R_j ξ_j = (R_i + R_j) ξ_ij        (6)
        F_ξ(R_i, n_i, ξ_i) = F_ξ(R_j, n_j, ξ_j)      (8)

    F_ξ the face force (5) with c(n), α(n) from fits (10)–(11) at n clamped
    into [``n_min``, ``n_max``] as for law (9). |F_ij| is that common force;
    E_ij the two faces' energies (4), E_i/n_i + E_j/n_j, whose derivative in
    the overlap (R_i + R_j)ξ_ij is |F_ij|.

    The split is solved per contact per evaluation: F_ξ(ξ_i) rises and
    F_ξ(ξ_j(ξ_i)) falls with ξ_i on the bracket where both ξ lie in [0, 1],
    so a Newton iteration kept inside a shrinking bracket (bisection where a
    Newton step would leave it or would not halve the step before last, as
    Numerical Recipes' rtsafe) converges from the start ξ_i = ξ_j = ξ_ij,
    which is the root for two alike bubbles. The pair is solved in a fixed
    order of its two bubbles (the smaller first), so that i and j get the
    same force. For two alike bubbles it is law (9) exactly.
    """

    name = "rigorous"
    #: most iterations of the split (each at least halves the bracket where Newton's step would
    #: not: round-off within them from any start); it ends when a step is below 4 ε of ξ_i, after
    #: 4–8 iterations for most contacts (tests/test_laws.py checks the engine's pair function against
    #: a bracketing solver, radius ratios to 8)
    iterations = 64

    def split(self, radius_i, radius_j, n_i, n_j, xi, iterations=100):
        """ξ_i, ξ_j of (6)–(8) in float64 (arrays), by the same safeguarded
        Newton iteration as the engine's, run ``iterations`` times."""
        ra, rb, n_i, n_j, xi = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                                     for v in (radius_i, radius_j, n_i, n_j, xi)))
        ca, cb, aa, ab = self.c(n_i), self.c(n_j), self.alpha(n_i), self.alpha(n_j)
        total = (ra + rb) * xi
        lo = np.maximum(0.0, (total - rb) / ra)
        hi = np.minimum(1.0, total / ra)
        x = np.clip(xi, lo, hi)
        dx = dx_old = hi - lo
        for _ in range(iterations):
            fa, da = np_face_force(ra, ca, aa, x)
            fb, db = np_face_force(rb, cb, ab, (total - ra * x) / rb)
            g, slope = fa - fb, da + ra / rb * db
            hi = np.where(g > 0, x, hi)
            lo = np.where(g > 0, lo, x)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = g / slope
                newton = x - step
                # Newton where it stays in the bracket and halves the step before last; else bisect
                take = (newton >= lo) & (newton <= hi) & (np.abs(2.0 * step) <= np.abs(dx_old))
            dx_old = dx
            dx = np.where(take, step, x - 0.5 * (lo + hi))
            x = np.where(take, newton, 0.5 * (lo + hi))
        return x, (total - ra * x) / rb

    def np_pair(self, radius_i, radius_j, n_i, n_j, xi):
        """float64 (|F|, E) for contacts with compression ``xi`` (> 0)."""
        xi_i, xi_j = self.split(radius_i, radius_j, n_i, n_j, xi)
        fa, _ = np_face_force(radius_i, self.c(n_i), self.alpha(n_i), xi_i)
        fb, _ = np_face_force(radius_j, self.c(n_j), self.alpha(n_j), xi_j)
        energy = (np_face_energy(radius_i, self.c(n_i), self.alpha(n_i), xi_i)
                  + np_face_energy(radius_j, self.c(n_j), self.alpha(n_j), xi_j))
        return 0.5 * (fa + fb), energy

    def wp_pair(self, dtype):
        return _rigorous_pair(dtype, self.iterations)

    def wp_bubble(self, dtype):
        return _bubble_func(dtype, self.n_min, self.n_max, self.constants)


@functools.cache
def _rigorous_pair(dtype, iterations):
    vec2 = wp.types.vector(2, dtype)
    vec3 = wp.types.vector(3, dtype)
    zero, half, one, two, three, four = (dtype(v) for v in (0.0, 0.5, 1.0, 2.0, 3.0, 4.0))
    twelve_pi, four_pi = dtype(12.0 * math.pi), dtype(4.0 * math.pi)
    tolerance = dtype(4.0 * float(np.finfo(np.float32 if dtype == wp.float32 else np.float64).eps))

    @wp.func
    def face(radius: dtype, c: dtype, a: dtype, x: dtype):
        # (5), its slope in ξ and (4) for one face: (F, dF/dξ, E)
        inv_q = one / (one - x)
        inv_q3 = inv_q * inv_q * inv_q
        inv_q4 = inv_q3 * inv_q
        g = x * (three - three * x + x * x) * inv_q3
        p2 = wp.pow(g, a - two)  # one pow: g^(α−1) = g · g^(α−2), g^α = g² · g^(α−2)
        p1 = p2 * g
        k = twelve_pi * radius * c * a
        return vec3(k * p1 * inv_q4, k * ((a - one) * p2 * three * inv_q4 * inv_q4 + four * p1 * inv_q4 * inv_q),
                    four_pi * radius * radius * c * p1 * g)

    @wp.func
    def rigorous_pair(radius_i: dtype, radius_j: dtype, terms_i: vec2, terms_j: vec2, xi: dtype):
        # the smaller bubble first (then the smaller c, α): i and j solve the same split
        swap = radius_i > radius_j or (radius_i == radius_j and (terms_i[0] > terms_j[0] or (
            terms_i[0] == terms_j[0] and terms_i[1] > terms_j[1])))
        ra = radius_i
        rb = radius_j
        ta = terms_i
        tb = terms_j
        if swap:
            ra = radius_j
            rb = radius_i
            ta = terms_j
            tb = terms_i
        total = (ra + rb) * xi
        lo = wp.max(zero, (total - rb) / ra)
        hi = wp.min(one, total / ra)
        x = wp.clamp(xi, lo, hi)
        dx = hi - lo
        dx_old = dx
        for _ in range(iterations):
            fa = face(ra, ta[0], ta[1], x)
            fb = face(rb, tb[0], tb[1], (total - ra * x) / rb)
            g = fa[0] - fb[0]
            if g > zero:
                hi = x
            else:
                lo = x
            step = g / (fa[1] + ra / rb * fb[1])
            newton = x - step
            # Newton where it stays in the bracket and at least halves the step before last (it can creep
            # in from far on the steep side of a face's force); else bisect: never slower than bisection
            if newton >= lo and newton <= hi and wp.abs(two * step) <= wp.abs(dx_old):
                dx_old = dx
                dx = step
                x = newton
            else:
                dx_old = dx
                dx = x - half * (lo + hi)
                x = half * (lo + hi)
            if wp.abs(dx) <= tolerance * x:
                break
        fa = face(ra, ta[0], ta[1], x)
        fb = face(rb, tb[0], tb[1], (total - ra * x) / rb)
        return vec2(half * (fa[0] + fb[0]), fa[2] + fb[2])

    return rigorous_pair


@dataclasses.dataclass(frozen=True, kw_only=True)
class HarmonicLaw:
    """Durian's harmonic law: |F_ij| = F0 ξ, E_ij = ½ F0 (R_i+R_j) ξ².

    No dependence on contact numbers — the reference law of the jamming
    literature.
    """

    name = "harmonic"
    needs_contact_numbers = False
    #: no limit on ξ by default (guard.py): a bounded force, |F| ≤ F0, lets
    #: bubbles pass through each other at high rates (γ̇τ_d = 10 reaches
    #: ξ > 0.75 within a strain of 5 at φ = 0.6–0.95) without running away
    guard_overlap = None

    def np_pair(self, radius_i, radius_j, n_i, n_j, xi):
        xi = np.asarray(xi, dtype=np.float64)
        s = np.asarray(radius_i, dtype=np.float64) + radius_j
        return xi.copy(), 0.5 * s * xi * xi

    def wp_pair(self, dtype):
        return _harmonic_funcs(dtype)[1]

    def wp_bubble(self, dtype):
        return _harmonic_funcs(dtype)[0]


@functools.cache
def _harmonic_funcs(dtype):
    vec2 = wp.types.vector(2, dtype)
    half, zero = dtype(0.5), dtype(0.0)

    @wp.func
    def harmonic_bubble(n: int):
        return vec2(zero, zero)

    @wp.func
    def harmonic_pair(radius_i: dtype, radius_j: dtype, terms_i: vec2, terms_j: vec2, xi: dtype):
        return vec2(xi, half * (radius_i + radius_j) * xi * xi)

    return harmonic_bubble, harmonic_pair


#: where c(n), α(n) come from: fits (10)–(11), or Table 1 interpolated in n
CONSTANTS = ("fit", "table")

LAWS = {"approximate": ApproximateLaw, "rigorous": RigorousLaw, "harmonic": HarmonicLaw}


def contact_law(spec):
    """A law from its name or an instance."""
    if isinstance(spec, (ApproximateLaw, RigorousLaw, HarmonicLaw)):
        return spec
    if isinstance(spec, str) and spec in LAWS:
        return LAWS[spec]()
    if hasattr(spec, "wp_pair") and hasattr(spec, "wp_bubble") and hasattr(spec, "needs_contact_numbers"):
        return spec
    raise ValueError(f"contact law must be one of {sorted(LAWS)} or a law object, got {spec!r}")
