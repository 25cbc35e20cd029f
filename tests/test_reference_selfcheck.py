"""Self-checks of the float64 NumPy oracle in tests/reference.py.

These test the oracle against closed forms and physical identities only; they
never import warpfoam.
"""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import reference as ref  # noqa: E402

LAWS = ["approximate", "harmonic"]


# ---------------------------------------------------------------- helpers
def fcc_config(k, phi, rel_std, seed, jitter=0.05):
    """4 k^3 bubbles on an FCC lattice, normal radii (clipped), box for phi."""
    rng = np.random.default_rng(seed)
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    cells = np.array([[a, b, c] for a in range(k) for b in range(k) for c in range(k)])
    frac = (cells[:, None, :] + base[None, :, :]).reshape(-1, 3) / k
    N = frac.shape[0]
    R = np.clip(rng.normal(1.0, rel_std, N), 0.5, 1.5)
    R = R / R.mean()  # <R> = 1 as the sample mean
    L = (np.sum(4.0 / 3.0 * np.pi * R**3) / phi) ** (1.0 / 3.0)
    r = frac * L + rng.normal(0.0, jitter, (N, 3))
    return np.mod(r, L), R, L


def tetra_cluster():
    """4 mutually overlapping bubbles (6 contacts, n = 3 each) in a big box."""
    L = 10.0
    R = np.array([1.0, 0.95, 1.06, 0.97])
    tet = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    r = tet / np.sqrt(8.0) * 1.70 + 5.0
    r += np.array([[0.05, 0, 0.02], [0, 0.03, 0], [0, 0, -0.04], [0.01, 0, 0]])
    return r, R, L


# ------------------------------------------------------------ fits, clamp
def test_fits_and_clamp():
    assert ref.c_fit(2) == pytest.approx(1.68e-3 + 6.74e-4 * 2 + 5.52e-4 * 4 - 2.08e-5 * 8)
    assert ref.alpha_fit(12) == pytest.approx(1.96 + 5.20e-2 * 12 - 9.28e-4 * 144)
    for lo in (0, 1):
        assert ref.c_fit(lo) == ref.c_fit(2)
        assert ref.alpha_fit(lo) == ref.alpha_fit(2)
    for hi in (21, 25, 40):
        assert ref.c_fit(hi) == ref.c_fit(20)
        assert ref.alpha_fit(hi) == ref.alpha_fit(20)
    # clamping keeps c positive where the raw cubic would turn negative (n > ~27)
    assert ref.c_fit(30) > 0
    n = np.arange(0, 30)
    assert ref.c_fit(n).dtype == np.float64 and ref.c_fit(n).shape == n.shape


# ------------------------------------------------------ two bubbles by hand
def test_two_bubble_closed_form_approximate():
    # R1 = 1, R2 = 0.8, centre distance 1.62 -> S = 1.8, xi = 0.18/1.8 = 0.1
    # n1 = n2 = 1 -> clamped to n = 2 for the fits
    c2 = 1.68e-3 + 6.74e-4 * 2 + 5.52e-4 * 2**2 - 2.08e-5 * 2**3  # 0.0050696
    a2 = 1.96 + 5.20e-2 * 2 - 9.28e-4 * 2**2  # 2.060288
    g = 1.0 / 0.9**3 - 1.0  # 0.3717421124828532
    F_hand = 6.0 * math.pi * 1.8 * c2 * a2 * g ** (a2 - 1.0) / 0.9**4
    E_hand = 2.0 * math.pi * 1.8**2 * c2 * g**a2
    assert c2 == pytest.approx(0.0050696, rel=1e-14)
    assert a2 == pytest.approx(2.060288, rel=1e-14)
    assert F_hand == pytest.approx(0.18916366313893512, rel=1e-12)
    assert E_hand == pytest.approx(0.013436087801196605, rel=1e-12)

    F, E = ref.pair_force_energy("approximate", 1.0, 0.8, 1, 1, 0.1)
    assert F == pytest.approx(F_hand, rel=1e-13)
    assert E == pytest.approx(E_hand, rel=1e-13)

    # the same through evaluate: a pair along a skew direction, with shear
    L, gd = 8.0, 0.3
    e = np.array([2.0, -1.0, 2.0]) / 3.0
    r = np.array([[4.0, 3.0, 4.0], [4.0, 3.0, 4.0]])
    r[0] += 1.62 * e  # r_1 - r_2 = 1.62 e
    out = ref.evaluate(r, [1.0, 0.8], L, 0.37, gd, "approximate")
    assert list(out["contact_number"]) == [1, 1]
    np.testing.assert_allclose(out["force"][0], F_hand * e, rtol=1e-12)
    np.testing.assert_allclose(out["force"][1], -F_hand * e, rtol=1e-12)
    assert out["energy"] == pytest.approx(E_hand, rel=1e-12)
    # v = u + F / (b n), n = 1
    u = np.array([[gd * r[0, 1], 0, 0], [gd * r[1, 1], 0, 0]])
    np.testing.assert_allclose(out["velocity"], u + out["force"], rtol=1e-12, atol=1e-15)
    V = L**3
    d = 1.62 * e
    np.testing.assert_allclose(out["stress_contact"], np.outer(d, F_hand * e) / V, rtol=1e-12)
    dv = out["velocity"][1] - out["velocity"][0]  # same image, no LE shift
    np.testing.assert_allclose(out["stress_dissipative"], np.outer(d, dv) / V, rtol=1e-12)
    # trace of contact stress = |d| |F| / V > 0 (repulsive -> positive pressure)
    assert np.trace(out["stress_contact"]) == pytest.approx(1.62 * F_hand / V, rel=1e-12)


def test_two_bubble_closed_form_harmonic():
    F, E = ref.pair_force_energy("harmonic", 1.0, 0.8, 7, 3, 0.1)
    assert F == pytest.approx(0.1, rel=1e-14)
    assert E == pytest.approx(0.5 * 1.8 * 0.1**2, rel=1e-14)  # 0.009
    r = np.array([[5.0, 5.0, 5.0], [5.0 + 1.62, 5.0, 5.0]])
    out = ref.evaluate(r, [1.0, 0.8], 8.0, 0.0, 0.0, "harmonic")
    np.testing.assert_allclose(out["force"], [[-0.1, 0, 0], [0.1, 0, 0]], atol=1e-15)
    assert out["energy"] == pytest.approx(0.009, rel=1e-13)


def test_no_force_outside_contact_and_divergence_guard():
    F, E = ref.pair_force_energy("approximate", 1.0, 1.0, 3, 3, [-0.1, 0.0])
    assert np.all(F == 0) and np.all(E == 0)
    with pytest.raises(ValueError):
        ref.pair_force_energy("approximate", 1.0, 1.0, 3, 3, 1.0)
    with pytest.raises(ValueError):
        ref.pair_force_energy("bogus", 1.0, 1.0, 3, 3, 0.1)
    # exactly touching is not a contact (strict <)
    r = np.array([[2.0, 2.0, 2.0], [4.0, 2.0, 2.0]])
    assert ref.contacts(r, [1.0, 1.0], 9.0, 0.0)[0].shape == (0, 2)
    with pytest.raises(ValueError):
        ref.contacts(r, [1.0, 1.0], 4.0, 0.0)  # L not > 2 * (R1 + R2)


# ------------------------------------------------ force = -dE/d(distance)
@pytest.mark.parametrize("law", LAWS)
def test_force_is_minus_energy_derivative_at_fixed_n(law):
    h = 1e-6
    for Ri, Rj, ni, nj, xi in [(1.0, 0.8, 1, 1, 0.1), (1.3, 0.7, 6, 12, 0.05),
                               (0.9, 1.1, 20, 25, 0.3), (1.0, 1.0, 4, 9, 0.01),
                               (1.2, 1.2, 3, 3, 0.6)]:
        S = Ri + Rj
        dist = S * (1 - xi)
        F, _ = ref.pair_force_energy(law, Ri, Rj, ni, nj, xi)
        _, Ep = ref.pair_force_energy(law, Ri, Rj, ni, nj, (S - (dist + h)) / S)
        _, Em = ref.pair_force_energy(law, Ri, Rj, ni, nj, (S - (dist - h)) / S)
        assert F == pytest.approx(-(Ep - Em) / (2 * h), rel=1e-7)


@pytest.mark.parametrize("law", LAWS)
def test_forces_are_minus_gradient_of_total_energy(law):
    """F_i = -dE_total/dr_i by central differences on a periodic LE config,
    as long as no contact forms/breaks within +-h (n fixed)."""
    r, R, L = fcc_config(2, 0.85, 0.05, seed=3, jitter=0.05)
    L = max(L, 2 * 2 * R.max() * 1.01)  # keep the unique-min-image condition
    r = np.mod(r * 1.0, L)
    off = 0.31 * L
    base = ref.evaluate(r, R, L, off, 0.0, law)
    assert base["pairs"].shape[0] > 0
    h = 1e-5
    # round-off of the total-energy difference limits the FD accuracy
    tol = 1e-10 + 100 * np.finfo(float).eps * base["energy"] / h
    rng = np.random.default_rng(0)
    for i in rng.choice(len(R), 6, replace=False):
        for a in range(3):
            rp, rm = r.copy(), r.copy()
            rp[i, a] += h
            rm[i, a] -= h
            ep = ref.evaluate(rp, R, L, off, 0.0, law)
            em = ref.evaluate(rm, R, L, off, 0.0, law)
            assert np.array_equal(ep["contact_number"], base["contact_number"])
            assert np.array_equal(em["contact_number"], base["contact_number"])
            fd = -(ep["energy"] - em["energy"]) / (2 * h)
            assert fd == pytest.approx(base["force"][i, a], rel=1e-6, abs=tol)


# ------------------------------------------------------- Newton's third law
@pytest.mark.parametrize("law", LAWS)
def test_newton_third_law_polydisperse(law):
    r, R, L = fcc_config(3, 0.9, 0.2, seed=11, jitter=0.1)
    out = ref.evaluate(r, R, L, 0.43 * L, 0.5, law)
    assert out["pairs"].shape[0] > 100
    assert out["contact_number"].max() > 2
    Fscale = np.abs(out["force"]).max()
    np.testing.assert_allclose(out["force"].sum(axis=0), 0.0, atol=1e-12 * Fscale * len(R))
    # contact stress is symmetric (central forces); shapes and dtypes
    np.testing.assert_allclose(out["stress_contact"], out["stress_contact"].T, atol=1e-15)
    assert out["force"].shape == (len(R), 3) and out["force"].dtype == np.float64
    assert out["contact_number"].dtype.kind == "i"
    assert out["stress_dissipative"].shape == (3, 3)


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("seed", [11, 12])
def test_dissipative_stress_is_a_sum_of_per_bubble_terms(law, seed):
    # sum_pairs d_ij (x) (v_j' - v_i) = -sum_k D_k (x) w_k - (rate/2) sum_k T_k (x) x_hat,
    # with D_k = sum_{j in c(k)} d_kj and T_k = sum_{j in c(k)} d_kj (d_kj)_y: what a
    # bubble's own force walk can sum, without its partners' velocities
    rng = np.random.default_rng(seed)
    r, R, L = fcc_config(3, 0.9, 0.2, seed=seed, jitter=0.1)
    rate = 0.5
    out = ref.evaluate(r, R, L, rng.uniform(0.0, L), rate, law)
    pairs, d = out["pairs"], out["d"]
    assert pairs.shape[0] > 100
    i, j = pairs[:, 0], pairs[:, 1]
    D = np.zeros((len(R), 3))
    np.add.at(D, i, d)
    np.add.at(D, j, -d)  # d_ji = -d_ij
    T = np.zeros((len(R), 3))
    np.add.at(T, i, d * d[:, 1:2])
    np.add.at(T, j, d * d[:, 1:2])
    w = out["velocity"].copy()
    w[:, 0] -= rate * r[:, 1]  # the non-affine part
    per_bubble = -np.einsum("ka,kb->ab", D, w)
    per_bubble[:, 0] -= 0.5 * rate * T.sum(axis=0)
    per_bubble *= ref.B_DRAG / L**3
    scale = np.abs(out["stress_dissipative"]).max()
    assert scale > 0
    np.testing.assert_allclose(per_bubble, out["stress_dissipative"], rtol=0, atol=1e-12 * scale)


def test_representation_invariance_under_LE_lattice_shifts():
    """Moving bubbles by LE lattice vectors (unwrapped representation) leaves
    n, F, both stresses and energy unchanged; v changes by +shear*L*ky x_hat.
    This pins the sign of the image-velocity term in the dissipative stress."""
    r, R, L = fcc_config(2, 0.95, 0.1, seed=5, jitter=0.08)
    L = max(L, 4 * R.max() * 1.01)
    r = np.mod(r, L)
    off, gd = 0.27 * L, 0.8
    base = ref.evaluate(r, R, L, off, gd, "approximate")
    shifts = {3: (1, 0, 0), 5: (0, 1, 0), 8: (-1, -1, 1), 13: (2, 1, -1), 21: (0, -2, 0)}
    r2 = r.copy()
    for b, (mx, ky, mz) in shifts.items():
        r2[b] += [mx * L + ky * off, ky * L, mz * L]
    out = ref.evaluate(r2, R, L, off, gd, "approximate")
    assert np.array_equal(out["contact_number"], base["contact_number"])
    np.testing.assert_allclose(out["force"], base["force"], rtol=1e-10, atol=1e-13)
    for key in ("stress_contact", "stress_dissipative"):
        np.testing.assert_allclose(out[key], base[key], rtol=1e-10, atol=1e-13)
    assert out["energy"] == pytest.approx(base["energy"], rel=1e-12)
    dv = out["velocity"] - base["velocity"]
    expect = np.zeros_like(dv)
    for b, (_, ky, _) in shifts.items():
        expect[b, 0] = gd * ky * L
    np.testing.assert_allclose(dv, expect, atol=1e-12)


# ----------------------------------------- pair across the y (LE) boundary
@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("offset_frac", [0.0, 0.13, 0.5, 0.77, 0.999])
def test_pair_across_y_boundary_equals_interior_pair(law, offset_frac):
    L, gd = 7.0, 0.6
    off = offset_frac * L
    R = [1.1, 0.85]
    dvec = np.array([0.4, 1.2, -0.9])  # r_i - r_j, |d| = 1.55 < 1.95
    # interior: both in the middle of the box
    rj = np.array([3.0, 2.5, 3.5])
    interior = np.array([rj + dvec, rj])
    # boundary: j just below the top face, i = (j + dvec) wrapped through the
    # top: it re-enters at the bottom, shifted in x by -offset
    rjb = np.array([6.2, L - 0.4, 0.3])
    ri_raw = rjb + dvec  # y above L
    rib = np.array([(ri_raw[0] - off) % L, ri_raw[1] - L, ri_raw[2] % L])
    boundary = np.array([rib, rjb])
    assert 0 <= rib[1] < L and rib[1] < 1.0
    a = ref.evaluate(interior, R, L, off, gd, law)
    b = ref.evaluate(boundary, R, L, off, gd, law)
    assert list(b["contact_number"]) == [1, 1]
    assert b["ky"][0] == -1  # the contacting image of j is the one BELOW
    np.testing.assert_allclose(b["d"][0], dvec, atol=1e-13)
    np.testing.assert_allclose(b["force"], a["force"], rtol=1e-12, atol=1e-15)
    assert b["energy"] == pytest.approx(a["energy"], rel=1e-12)
    np.testing.assert_allclose(b["stress_contact"], a["stress_contact"], rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(b["stress_dissipative"], a["stress_dissipative"],
                               rtol=1e-12, atol=1e-15)
    # nonaffine velocities agree; the affine parts follow the positions
    for out, pos in ((a, interior), (b, boundary)):
        na = out["velocity"].copy()
        na[:, 0] -= gd * pos[:, 1]
        np.testing.assert_allclose(na, out["force"], atol=1e-14)  # n = 1, b = 1
    # by hand: the image-relative velocity is v_j - v_i = -gd d_y x_hat - 2F/b
    V = L**3
    F = a["force"][0]
    expect = np.outer(dvec, -gd * dvec[1] * np.array([1.0, 0, 0]) - 2 * F) / V
    np.testing.assert_allclose(b["stress_dissipative"], expect, rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------- affine motion
@pytest.mark.parametrize("integrator", ["euler", "heun"])
def test_affine_motion_without_contacts(integrator):
    rng = np.random.default_rng(2)
    L, N, gd, dt = 10.0, 40, 0.35, 0.2
    r = rng.uniform(0, L, (N, 3))
    R = np.full(N, 0.05)  # tiny bubbles: no contacts (checked)
    off = 0.6 * L
    out = ref.evaluate(r, R, L, off, gd, "approximate")
    assert out["pairs"].shape[0] == 0 and np.all(out["contact_number"] == 0)
    expect = np.zeros((N, 3))
    expect[:, 0] = gd * r[:, 1]
    np.testing.assert_array_equal(out["velocity"], expect)
    np.testing.assert_array_equal(out["force"], 0.0)
    np.testing.assert_array_equal(out["stress_contact"], 0.0)
    np.testing.assert_array_equal(out["stress_dissipative"], 0.0)
    assert out["energy"] == 0.0
    s = ref.step(r, R, L, off, gd, dt, "approximate", integrator)
    assert s["offset"] == pytest.approx((off + gd * L * dt) % L)
    x = np.mod(r[:, 0] + gd * r[:, 1] * dt, L)
    np.testing.assert_allclose(s["positions"][:, 0], x, atol=1e-12)
    np.testing.assert_array_equal(s["positions"][:, 1:], r[:, 1:])
    np.testing.assert_array_equal(s["velocity"], expect)  # start-of-step outputs


def test_affine_part_of_dissipative_stress_is_tau_yx():
    """With contacts, the affine part of v_j_image - v_i is -gd d_y x_hat, so
    the gd-linear part of tau_dissipative is -(b gd / V) sum d_a d_y in
    column x: it enters tau_yx (a = y, b = x) with sign < 0."""
    r, R, L = fcc_config(2, 0.9, 0.1, seed=8, jitter=0.05)
    L = max(L, 4 * R.max() * 1.01)
    r = np.mod(r, L)
    off = 0.55 * L
    a0 = ref.evaluate(r, R, L, off, 0.0, "harmonic")
    a1 = ref.evaluate(r, R, L, off, 1.7, "harmonic")
    np.testing.assert_array_equal(a0["force"], a1["force"])
    diff = (a1["stress_dissipative"] - a0["stress_dissipative"]) / 1.7
    d = a0["d"]
    expect = np.zeros((3, 3))
    expect[:, 0] = -np.sum(d * d[:, 1:2], axis=0) / L**3
    np.testing.assert_allclose(diff, expect, rtol=1e-10, atol=1e-14)
    assert diff[1, 0] < 0 and diff[0, 1] == pytest.approx(expect[0, 1])


# ----------------------------------------------------------- wrapping, LE
def test_wrap_positions():
    L, off = 5.0, 1.25
    r = np.array([[1.0, 5.5, 2.0],  # above: y-L, x-off
                  [1.0, -0.5, 6.0],  # below: y+L, x+off, z mod
                  [4.9, 11.0, -1.0],  # two boxes above
                  [-1e-17, 2.0, 1.0],  # tiny negative x must not give x == L
                  [0.5, 5.0, 0.0]])  # y == L exactly
    w = ref.wrap_positions(r, L, off)
    np.testing.assert_allclose(w[0], [1.0 - off + L, 0.5, 2.0])
    np.testing.assert_allclose(w[1], [1.0 + off, 4.5, 1.0])
    np.testing.assert_allclose(w[2], [(4.9 - 2 * off) % L, 1.0, 4.0])
    np.testing.assert_allclose(w[4], [0.5 - off + L, 0.0, 0.0])
    assert np.all((w >= 0) & (w < L))
    # wrapping moves each bubble by an LE lattice vector: min image is zero
    np.testing.assert_allclose(ref.min_image(w - r, L, off), 0.0, atol=1e-12)


@pytest.mark.parametrize("integrator", ["euler", "heun"])
def test_step_translation_invariance_across_y_boundary(integrator):
    """Translating the whole system by s in y is a symmetry of LE shear: it
    adds gd*s to every x-velocity. So step(r + s y_hat) must equal
    step(r) + (gd s dt, s, 0) modulo the LE lattice at the new offset. The
    shift puts bubbles right at the y faces, where they cross during the
    step: this catches a predictor that wraps r* or loses the image shift."""
    r, R, L = fcc_config(2, 0.95, 0.15, seed=4, jitter=0.08)
    L = max(L, 4 * R.max() * 1.01)
    r = np.mod(r, L)
    off, gd, dt = 0.7 * L, 0.9, 0.05
    a = ref.step(r, R, L, off, gd, dt, "approximate", integrator)
    ymin = r[:, 1].min()
    for s in (-ymin + 1e-3, -ymin - 1e-3, 0.5 * L, L - r[:, 1].max() + 2e-3):
        r2 = ref.wrap_positions(r + [0.0, s, 0.0], L, off)
        b = ref.step(r2, R, L, off, gd, dt, "approximate", integrator)
        assert b["offset"] == a["offset"]
        np.testing.assert_allclose(b["stress_contact"], a["stress_contact"], rtol=1e-10)
        np.testing.assert_allclose(b["stress_dissipative"], a["stress_dissipative"],
                                   rtol=1e-10, atol=1e-14)
        moved = a["positions"] + [gd * s * dt, s, 0.0]
        gap = ref.min_image(b["positions"] - moved, L, b["offset"])
        np.testing.assert_allclose(gap, 0.0, atol=1e-11)
        assert np.all((b["positions"] >= 0) & (b["positions"] < L))


# ----------------------------------------------- integrator error scaling
def _relax(r0, R, L, dt, T, integrator):
    r = r0.copy()
    for _ in range(int(round(T / dt))):
        out = ref.step(r, R, L, 0.0, 0.0, dt, "approximate", integrator)
        assert np.all(out["contact_number"] == 3)  # no contact forms or breaks
        r = out["positions"]
    assert np.all(ref.evaluate(r, R, L, 0.0, 0.0)["contact_number"] == 3)
    return r


def test_heun_second_order_euler_first_order():
    r0, R, L = tetra_cluster()
    T = 0.5
    ev = ref.evaluate(r0, R, L, 0.0, 0.0)
    assert np.all(ev["contact_number"] == 3) and np.abs(ev["force"]).max() > 0.5
    r_ref = _relax(r0, R, L, T / 512, T, "heun")
    assert np.abs(r_ref - r0).max() > 0.05  # it really moved
    ratios = {}
    for integ in ("euler", "heun"):
        err = [np.abs(ref.min_image(_relax(r0, R, L, T / m, T, integ) - r_ref, L, 0.0)).max()
               for m in (8, 16, 32)]
        ratios[integ] = [err[0] / err[1], err[1] / err[2]]
    for q in ratios["euler"]:
        assert 1.8 < q < 2.3, ratios
    for q in ratios["heun"]:
        assert 3.6 < q < 4.4, ratios
