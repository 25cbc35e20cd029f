"""Independent float64 NumPy reference ("oracle") for the warpfoam model.

Brute-force O(N^2), written for readability rather than speed; it is meant to
be compared against the Warp engine on small systems (N up to a few hundred).
It deliberately shares no code with ``warpfoam``.

Model: Gardiner, Dlugogorski & Jameson, J. Non-Newtonian Fluid Mech. 92 (2000)
151-166, section 2, eqs. (1)-(12), with the conventions of
``shared/MODEL.md``.

Units (fixed): mean radius <R> = 1, force unit F0 = sigma <R> = 1, drag
constant b = 1, so the bubble time tau_d = b <R> / F0 = 1. Lengths are in <R>,
forces in F0, time in tau_d, velocities in <R>/tau_d, energies in F0 <R>,
stresses in F0 / <R>^2 = sigma / <R>, shear rate in 1/tau_d.

Geometry: cube of side L, periodic in x and z, Lees-Edwards in y. The image
of the box above (y + L) is shifted in x by ``offset`` (in [0, L)). The LE
image lattice is spanned by (offset, L, 0), (L, 0, 0), (0, 0, L); the image of
bubble j shifted by ky boxes in y carries the extra velocity
ky * shear_rate * L in x.

Conventions decided here (beyond the brief):
* ``ky`` is always ``round(d_y / L)`` with d = r_i - r_j the *raw* pair
  vector, so the image of j that is in contact with i sits at
  r_j + ky * (offset, L, 0) + (mx L, 0, mz L) and moves with
  v_j + ky * shear_rate * L * x_hat. Hence
  v_j_image - v_i = (v_j - v_i) + shear_rate * ky * L * x_hat  (PLUS sign).
  Check: for affine motion v = shear_rate * y * x_hat this gives
  v_j_image - v_i = -shear_rate * d_y * x_hat with d the min-image vector, as
  it must.
* pair_force_energy returns zero force and energy for xi <= 0 (no contact)
  and raises for xi >= 1 (coincident centres; the approximate law diverges).
* ``contacts`` raises ValueError unless L > 2 * (R_max1 + R_max2) (sum of the
  two largest radii), the condition for a unique contacting image.
"""

from __future__ import annotations

import numpy as np

R_MEAN = 1.0  # <R>
F0 = 1.0  # sigma <R>
B_DRAG = 1.0  # b
N_FIT_MIN = 2  # c(n), alpha(n) are evaluated with n clamped into [2, 20]
N_FIT_MAX = 20

LAWS = ("approximate", "table", "rigorous", "harmonic")

# Lacasse et al.'s Table 1 as printed in the paper: (n, c, alpha) per configuration of
# compressing surfaces; 'table' takes each n's mean and interpolates linearly in n
TABLE_1 = [(2, 0.007, 2.1), (4, 0.012, 2.1), (4, 0.014, 2.1), (6, 0.021, 2.2), (8, 0.027, 2.3),
           (12, 0.055, 2.5), (12, 0.054, 2.5), (20, 0.069, 2.6)]
INTEGRATORS = ("euler", "heun")


# --------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------
def min_image(d, L, offset, return_ky=False):
    """Lees-Edwards minimum image of pair vectors.

    Parameters
    ----------
    d : array (..., 3) float
        Raw pair vectors r_i - r_j (lengths in <R>).
    L : float
        Box side.
    offset : float
        Lees-Edwards x shift of the image above, in [0, L).
    return_ky : bool
        Also return ky = round(d_y / L) (integers, shape d.shape[:-1]): the
        number of boxes that the contacting image of j is shifted UP, i.e.
        the image sits at r_j + ky*(offset, L, 0) (+ x/z periodic shifts).

    Returns
    -------
    dm : array (..., 3) float64, the minimum-image vector
    ky : array (...) int64, only if return_ky
    """
    d = np.array(d, dtype=np.float64, copy=True)
    L = float(L)
    offset = float(offset)
    ky = np.round(d[..., 1] / L)
    d[..., 0] -= ky * offset
    d[..., 1] -= ky * L
    d[..., 0] -= L * np.round(d[..., 0] / L)
    d[..., 2] -= L * np.round(d[..., 2] / L)
    if return_ky:
        return d, ky.astype(np.int64)
    return d


def wrap_positions(positions, L, offset):
    """Wrap positions into [0, L)^3 with the Lees-Edwards rule.

    ky = floor(y / L); y -= ky L; x -= ky offset; then x, z mod L.

    Parameters
    ----------
    positions : (N, 3) float, any (unwrapped) positions
    L : float, box side
    offset : float, Lees-Edwards offset in force at the time of the wrap

    Returns
    -------
    (N, 3) float64 positions in [0, L)^3.
    """
    r = np.array(positions, dtype=np.float64, copy=True)
    L = float(L)
    ky = np.floor(r[:, 1] / L)
    r[:, 1] -= ky * L
    # guard float round-off at the edges (y == L or tiny negative)
    hi = r[:, 1] >= L
    r[hi, 1] -= L
    ky[hi] += 1
    lo = r[:, 1] < 0.0
    r[lo, 1] += L
    ky[lo] -= 1
    r[:, 0] -= ky * float(offset)
    for a in (0, 2):
        r[:, a] = np.mod(r[:, a], L)
        r[r[:, a] >= L, a] -= L  # np.mod(-1e-17, L) == L
    return r


def contacts(positions, radii, L, offset, return_ky=False):
    """All contacting pairs, brute force over i < j.

    Contact when |d| < R_i + R_j (strict), d = min-image r_i - r_j.

    Parameters
    ----------
    positions : (N, 3) float (need not be wrapped)
    radii : (N,) float
    L, offset : float, box side and Lees-Edwards offset
    return_ky : bool, also return ky (M,) int (see ``min_image``)

    Returns
    -------
    pairs : (M, 2) int64, each row (i, j) with i < j, lexicographic order
    d : (M, 3) float64, min-image r_i - r_j
    dist : (M,) float64, |d|
    ky : (M,) int64, only if return_ky
    """
    r = np.asarray(positions, dtype=np.float64)
    R = np.asarray(radii, dtype=np.float64)
    N = r.shape[0]
    if r.shape != (N, 3) or R.shape != (N,):
        raise ValueError("positions must be (N,3) and radii (N,)")
    if N >= 2:
        Rs = np.sort(R)
        smax = Rs[-1] + Rs[-2]
        if not float(L) > 2.0 * smax:
            raise ValueError(
                f"box too small for a unique minimum image: L={L} <= 2*{smax}")
    i, j = np.triu_indices(N, k=1)
    dm, ky = min_image(r[i] - r[j], L, offset, return_ky=True)
    dist = np.sqrt(np.sum(dm * dm, axis=1))
    m = dist < (R[i] + R[j])
    pairs = np.stack([i[m], j[m]], axis=1).astype(np.int64)
    out = (pairs, dm[m], dist[m])
    if return_ky:
        out = out + (ky[m],)
    return out


# --------------------------------------------------------------------------
# Force laws
# --------------------------------------------------------------------------
def _clamp_n(n):
    return np.clip(np.asarray(n, dtype=np.float64), N_FIT_MIN, N_FIT_MAX)


def c_fit(n):
    """Eq. (10): c(n) = 1.68e-3 + 6.74e-4 n + 5.52e-4 n^2 - 2.08e-5 n^3.

    n (any shape, int or float) is CLAMPED into [2, 20] first. Dimensionless.
    """
    n = _clamp_n(n)
    return 1.68e-3 + 6.74e-4 * n + 5.52e-4 * n**2 - 2.08e-5 * n**3


def alpha_fit(n):
    """Eq. (11): alpha(n) = 1.96 + 5.20e-2 n - 9.28e-4 n^2, n clamped to [2, 20]."""
    n = _clamp_n(n)
    return 1.96 + 5.20e-2 * n - 9.28e-4 * n**2


def table_constants(n):
    """c(n), alpha(n) from Table 1: rows of equal n averaged, linear in n
    between them, the end rows' values outside n = 2 ... 20."""
    ns = sorted({row[0] for row in TABLE_1})
    c = [np.mean([row[1] for row in TABLE_1 if row[0] == k]) for k in ns]
    a = [np.mean([row[2] for row in TABLE_1 if row[0] == k]) for k in ns]
    n = np.asarray(n, dtype=np.float64)
    return np.interp(n, ns, c), np.interp(n, ns, a)


def _face(R, n, x):
    """Eq. (5)'s magnitude and eq. (4)'s energy of one compressed face."""
    c, a = c_fit(n), alpha_fit(n)
    g = x * (3.0 - 3.0 * x + x * x) / (1.0 - x) ** 3  # (1 - x)^-3 - 1 without its cancellation at small x
    return (12.0 * np.pi * R * F0 * c * a / R_MEAN * g ** (a - 1.0) / (1.0 - x) ** 4,
            4.0 * np.pi * R**2 * F0 * c / R_MEAN * g**a)


def _rigorous(Ri, Rj, ni, nj, xi):
    """Eqs. (5)-(8), one contact at a time: brentq on the face-force balance
    F(R_i, n_i, x) = F(R_j, n_j, (S xi - R_i x)/R_j) for x in the bracket
    where both compressions lie in [0, 1)."""
    from scipy.optimize import brentq

    F, E = np.zeros(xi.shape), np.zeros(xi.shape)
    for k in np.ndindex(xi.shape):
        if xi[k] <= 0.0:
            continue
        Ra, Rb, total = float(Ri[k]), float(Rj[k]), float((Ri[k] + Rj[k]) * xi[k])
        other = lambda x: (total - Ra * x) / Rb  # noqa: E731
        balance = lambda x: _face(Ra, ni[k], x)[0] - _face(Rb, nj[k], other(x))[0]  # noqa: E731
        lo, hi = max(0.0, (total - Rb) / Ra), min(1.0, total / Ra)
        # not the ends themselves: there a face is at 0 (no force) or at 1 (infinite force)
        lo, hi = lo + 1e-12 * (hi - lo), hi - 1e-12 * (hi - lo)
        x = brentq(balance, lo, hi, xtol=1e-300, rtol=1e-15, maxiter=500)
        (fa, ea), (fb, eb) = _face(Ra, ni[k], x), _face(Rb, nj[k], other(x))
        F[k], E[k] = 0.5 * (fa + fb), ea + eb
    return F, E


def pair_force_energy(law, Ri, Rj, ni, nj, xi):
    """Magnitude of the repulsive pair force and the pair energy.

    Parameters (all broadcastable arrays or scalars)
    ----------
    law : 'approximate' (paper eq. 9), 'table' (eq. 9 with c, alpha from Table 1
          itself, linear in n), 'rigorous' (eqs. 5-8: two springs in series,\n          solved per contact by brentq) or 'harmonic' (Durian, |F| = F0 xi)
    Ri, Rj : radii (<R>)
    ni, nj : contact numbers of i and j (used by 'approximate' only; clamped
             into [2, 20] inside c_fit / alpha_fit)
    xi : compression (R_i + R_j - |d|) / (R_i + R_j), dimensionless

    Returns
    -------
    F : float64 array, |F_ij| in F0 (>= 0, repulsive; force on i is +F d/|d|)
    E : float64 array, pair energy in F0 <R>

    'approximate':
        S = R_i + R_j, cbar = (c(n_i)+c(n_j))/2, abar = (alpha(n_i)+alpha(n_j))/2,
        g = (1 - xi)^-3 - 1,
        F = 6 pi S cbar abar g^(abar-1) (1-xi)^-4,   E = 2 pi S^2 cbar g^abar,
        so F = dE/d(S xi) = -dE/d|d| at fixed n_i, n_j.
    'harmonic':
        F = xi,  E = S xi^2 / 2.

    xi <= 0 gives F = E = 0; xi >= 1 raises ValueError.
    """
    Ri, Rj, xi = (np.asarray(a, dtype=np.float64) for a in (Ri, Rj, xi))
    Ri, Rj, xi, ni, nj = np.broadcast_arrays(Ri, Rj, xi, np.asarray(ni), np.asarray(nj))
    if np.any(xi >= 1.0) or not np.all(np.isfinite(xi)):
        raise ValueError("compression xi must be finite and < 1")
    S = Ri + Rj
    on = xi > 0.0
    xc = np.where(on, xi, 0.0)
    if law in ("approximate", "table"):
        if law == "table":
            (ci, ai), (cj, aj) = table_constants(ni), table_constants(nj)
        else:
            ci, ai, cj, aj = c_fit(ni), alpha_fit(ni), c_fit(nj), alpha_fit(nj)
        cbar = 0.5 * (ci + cj)
        abar = 0.5 * (ai + aj)
        s = 1.0 / (1.0 - xc)
        g = s**3 - 1.0
        F = 6.0 * np.pi * S * F0 * cbar * abar / R_MEAN * g ** (abar - 1.0) * s**4
        E = 2.0 * np.pi * S**2 * F0 * cbar / R_MEAN * g**abar
    elif law == "rigorous":
        F, E = _rigorous(Ri, Rj, ni, nj, xc)
    elif law == "harmonic":
        F = F0 * xc
        E = 0.5 * F0 * S * xc**2
    else:
        raise ValueError(f"unknown law {law!r}; expected one of {LAWS}")
    F = np.where(on, F, 0.0)
    E = np.where(on, E, 0.0)
    return F, E


# --------------------------------------------------------------------------
# One evaluation of the model
# --------------------------------------------------------------------------
def evaluate(positions, radii, L, offset, shear_rate, law="approximate"):
    """Contacts, forces, velocities, stress and energy of a configuration.

    Parameters
    ----------
    positions : (N, 3) float, bubble centres (<R>); need not be wrapped: the
        streaming velocity u = shear_rate * y * x_hat uses y as given.
    radii : (N,) float
    L : float, box side; V = L^3
    offset : float, Lees-Edwards offset of the image above
    shear_rate : float (1/tau_d)
    law : 'approximate' or 'harmonic'

    Returns dict with
    -------
    contact_number : (N,) int64, n_i
    force : (N, 3) float64, F_i = sum_j F_ij (F0)
    velocity : (N, 3) float64, v_i = u(r_i) + F_i / (b n_i); u(r_i) if n_i = 0
    stress_contact : (3, 3), (1/V) sum_pairs d_a F_b, F = force on i from j
    stress_dissipative : (3, 3), (b/V) sum_pairs d_a (v_j_image - v_i)_b
    stress : (3, 3), their sum (pressure-tensor sign: tau_xy < 0 under shear)
    energy : float, total pair energy (F0 <R>)
    and, for debugging: pairs (M,2), d (M,3), distance (M,), xi (M,),
    ky (M,), pair_force (M,3) (force on i of each pair), pair_energy (M,).
    """
    r = np.asarray(positions, dtype=np.float64)
    R = np.asarray(radii, dtype=np.float64)
    N = r.shape[0]
    V = float(L) ** 3
    pairs, d, dist, ky = contacts(r, R, L, offset, return_ky=True)
    i, j = pairs[:, 0], pairs[:, 1]

    n = np.zeros(N, dtype=np.int64)
    np.add.at(n, i, 1)
    np.add.at(n, j, 1)

    S = R[i] + R[j]
    xi = (S - dist) / S
    Fmag, Epair = pair_force_energy(law, R[i], R[j], n[i], n[j], xi)
    Fij = (Fmag / dist)[:, None] * d  # force on i from j

    F = np.zeros((N, 3))
    np.add.at(F, i, Fij)
    np.add.at(F, j, -Fij)

    u = np.zeros((N, 3))
    u[:, 0] = shear_rate * r[:, 1]
    v = u.copy()
    has = n > 0
    v[has] += F[has] / (B_DRAG * n[has, None])

    # velocity of the contacting image of j, relative to i
    dv = v[j] - v[i]
    dv[:, 0] += shear_rate * ky * float(L)

    tau_c = np.einsum("ma,mb->ab", d, Fij) / V
    tau_d = B_DRAG * np.einsum("ma,mb->ab", d, dv) / V
    return {
        "contact_number": n,
        "force": F,
        "velocity": v,
        "stress_contact": tau_c,
        "stress_dissipative": tau_d,
        "stress": tau_c + tau_d,
        "energy": float(np.sum(Epair)),
        "pairs": pairs,
        "d": d,
        "distance": dist,
        "xi": xi,
        "ky": ky,
        "pair_force": Fij,
        "pair_energy": Epair,
    }


def advance_offset(offset, L, shear_rate, dt):
    """offset(t + dt) = (offset + shear_rate L dt) mod L, in [0, L)."""
    o = np.mod(float(offset) + float(shear_rate) * float(L) * float(dt), float(L))
    return 0.0 if o >= L else float(o)


def step(positions, radii, L, offset, shear_rate, dt, law="approximate",
         integrator="heun"):
    """Advance the configuration by one time step dt (tau_d).

    'euler': r' = r + v(r, offset_t) dt.
    'heun' : v0 = v(r, offset_t); r* = r + v0 dt (NOT wrapped: forces by
             min image at offset_{t+dt}, u(r*) with the unwrapped y*);
             v* = v(r*, offset_{t+dt}); r' = r + (v0 + v*) dt / 2.
    Then r' is wrapped into [0, L)^3 with the Lees-Edwards rule at
    offset_{t+dt} (see ``wrap_positions``).

    Returns dict: positions (N,3) wrapped, positions_unwrapped (N,3),
    offset (offset_{t+dt}), plus every ``evaluate`` output at the START of
    the step (positions, offset_t).
    """
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; expected {INTEGRATORS}")
    r = np.asarray(positions, dtype=np.float64)
    ev0 = evaluate(r, radii, L, offset, shear_rate, law)
    offset1 = advance_offset(offset, L, shear_rate, dt)
    v0 = ev0["velocity"]
    if integrator == "euler":
        r1 = r + v0 * dt
    else:
        rstar = r + v0 * dt
        vstar = evaluate(rstar, radii, L, offset1, shear_rate, law)["velocity"]
        r1 = r + 0.5 * (v0 + vstar) * dt
    out = dict(ev0)
    out["positions_unwrapped"] = r1
    out["positions"] = wrap_positions(r1, L, offset1)
    out["offset"] = offset1
    return out
