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

New laws plug in by providing the same three members.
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
    """

    n_min: int = TABLE1_RANGE[0]
    n_max: int = TABLE1_RANGE[1]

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

    def clamp(self, n):
        return np.clip(np.asarray(n, dtype=np.float64), self.n_min, self.n_max)

    def c(self, n):
        return np_c_fit(self.clamp(n))

    def alpha(self, n):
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
        return _approximate_funcs(dtype, self.n_min, self.n_max)[0]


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


LAWS = {"approximate": ApproximateLaw, "harmonic": HarmonicLaw}


def contact_law(spec):
    """A law from its name or an instance."""
    if isinstance(spec, (ApproximateLaw, HarmonicLaw)):
        return spec
    if isinstance(spec, str) and spec in LAWS:
        return LAWS[spec]()
    if hasattr(spec, "wp_pair") and hasattr(spec, "wp_bubble") and hasattr(spec, "needs_contact_numbers"):
        return spec
    raise ValueError(f"contact law must be one of {sorted(LAWS)} or a law object, got {spec!r}")
