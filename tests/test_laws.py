"""Contact laws: closed forms, clamping outside Table 1, force = −dE/dr."""

import math

import numpy as np
import pytest

import warpfoam as wf

import reference
from warpfoam.laws import ApproximateLaw, HarmonicLaw, RigorousLaw, np_alpha_fit, np_c_fit, np_face_force

OBS = wf.ObservableSet(stress=True, energy=True, contacts=True, max_force=True)


def two_bubbles(distance, radius_i=1.0, radius_j=0.8, law="approximate", precision="float64", device="cpu"):
    box = 12.0
    positions = np.array([[6.0, 6.0, 6.0], [6.0 + distance, 6.0, 6.0]])
    sim = wf.Simulation(positions, [radius_i, radius_j], box,
                        wf.EngineConfig(law=law, precision=precision, device=device, observables=OBS))
    obs = sim.observe()
    return sim, obs


def closed_form_approximate(radius_i, radius_j, distance, n=1):
    # eq. (9) and its energy, c and α at n clamped to Table 1 (n = 1 -> 2)
    n_eff = min(max(n, 2), 20)
    c = 1.68e-3 + 6.74e-4 * n_eff + 5.52e-4 * n_eff**2 - 2.08e-5 * n_eff**3
    a = 1.96 + 5.20e-2 * n_eff - 9.28e-4 * n_eff**2
    s = radius_i + radius_j
    xi = (s - distance) / s
    g = (1.0 - xi) ** -3 - 1.0
    force = 6 * math.pi * s * c * a * g ** (a - 1) * (1 - xi) ** -4
    energy = 2 * math.pi * s**2 * c * g**a
    return force, energy


@pytest.mark.parametrize("distance", [1.79, 1.62, 1.2, 0.5])
def test_two_bubbles_approximate_closed_form(device, precision, distance):
    sim, obs = two_bubbles(distance, precision=precision, device=device)
    force, energy = closed_form_approximate(1.0, 0.8, distance)
    f = sim.forces()[0]
    rtol = 1e-4 if precision == "float32" else 1e-12
    # bubble 0 sits at lower x: it is pushed towards −x
    np.testing.assert_allclose(f[0], [-force, 0, 0], rtol=rtol, atol=rtol * force)
    np.testing.assert_allclose(f[1], [force, 0, 0], rtol=rtol, atol=rtol * force)
    np.testing.assert_allclose(obs["energy_per_bubble"][0] * 2, energy, rtol=rtol)
    assert sim.contact_numbers().tolist() == [[1, 1]]


def test_two_bubbles_harmonic_closed_form(device, precision):
    sim, obs = two_bubbles(1.5, law="harmonic", precision=precision, device=device)
    xi = (1.8 - 1.5) / 1.8
    rtol = 1e-5 if precision == "float32" else 1e-12
    np.testing.assert_allclose(sim.forces()[0][1], [xi, 0, 0], rtol=rtol, atol=1e-7)
    np.testing.assert_allclose(obs["energy_per_bubble"][0] * 2, 0.5 * 1.8 * xi**2, rtol=rtol)


def test_touching_is_not_a_contact(device):
    sim, obs = two_bubbles(1.75, radius_i=1.0, radius_j=0.75, device=device)  # exact in binary
    assert sim.contact_numbers().tolist() == [[0, 0]]
    assert np.all(sim.forces() == 0.0)


@pytest.mark.parametrize("law", ["approximate", "rigorous", "harmonic"])
@pytest.mark.parametrize("distance", [1.7, 1.4, 0.9])
def test_force_is_minus_energy_gradient(device, law, distance):
    # at fixed contact numbers (both n = 1 throughout), |F| = −dE/d(distance)
    h = 1e-5
    _, plus = two_bubbles(distance + h, law=law, device=device)
    _, minus = two_bubbles(distance - h, law=law, device=device)
    sim, _ = two_bubbles(distance, law=law, device=device)
    de = (plus["energy_per_bubble"][0] - minus["energy_per_bubble"][0]) * 2 / (2 * h)
    np.testing.assert_allclose(sim.forces()[0][1][0], -de, rtol=1e-6)


def test_wp_law_matches_numpy_law_on_random_inputs(rng):
    # the kernel path (through two bubbles with given n is awkward) is checked
    # against np_pair via the engine elsewhere; here np_pair against the formula
    law = ApproximateLaw()
    ri, rj = rng.uniform(0.3, 2.0, 50), rng.uniform(0.3, 2.0, 50)
    ni, nj = rng.integers(0, 40, 50), rng.integers(0, 40, 50)
    xi = rng.uniform(1e-6, 0.6, 50)
    f, e = law.np_pair(ri, rj, ni, nj, xi)
    c = 0.5 * (np_c_fit(np.clip(ni, 2, 20)) + np_c_fit(np.clip(nj, 2, 20)))
    a = 0.5 * (np_alpha_fit(np.clip(ni, 2, 20)) + np_alpha_fit(np.clip(nj, 2, 20)))
    g = (1 - xi) ** -3 - 1
    np.testing.assert_allclose(f, 6 * np.pi * (ri + rj) * c * a * g ** (a - 1) * (1 - xi) ** -4, rtol=1e-9)
    np.testing.assert_allclose(e, 2 * np.pi * (ri + rj) ** 2 * c * g**a, rtol=1e-9)


def test_rigorous_law_is_law_9_for_two_alike_bubbles(device, precision):
    # equal radii and contact numbers: the split is ξ_i = ξ_j = ξ, and (5)-(8) give (9) exactly
    law = RigorousLaw()
    n = np.arange(1, 27)
    xi = np.geomspace(1e-6, 0.7, n.size)
    for f_r, f_a in zip(law.np_pair(1.3, 1.3, n, n, xi), ApproximateLaw().np_pair(1.3, 1.3, n, n, xi)):
        np.testing.assert_allclose(f_r, f_a, rtol=1e-13)
    for distance in (1.9, 1.5):
        rigorous, obs_r = two_bubbles(distance, 1.0, 1.0, law="rigorous", precision=precision, device=device)
        approximate, obs_a = two_bubbles(distance, 1.0, 1.0, law="approximate", precision=precision, device=device)
        rtol = 1e-5 if precision == "float32" else 1e-13
        np.testing.assert_allclose(rigorous.forces(), approximate.forces(), rtol=rtol)
        np.testing.assert_allclose(obs_r["energy_per_bubble"], obs_a["energy_per_bubble"], rtol=rtol)


def test_rigorous_split_balances_the_two_faces_on_random_pairs(rng):
    # (6) and (8) hold for unlike bubbles, across sizes, contact numbers (clamped ends too) and
    # compressions from 1e-6 to 0.7; |F| and E equal an independent brentq solve (tests/reference.py)
    law = RigorousLaw()
    m = 400
    ri = rng.uniform(0.2, 1.8, m)
    rj = ri * rng.choice([1.0, 2.0, 4.0, 8.0], m) ** rng.choice([-1, 1], m)
    ni, nj = rng.integers(0, 30, m), rng.integers(0, 30, m)
    xi = np.concatenate([rng.uniform(1e-3, 0.75, m // 2), 10 ** rng.uniform(-6, -3, m - m // 2)])
    xi_i, xi_j = law.split(ri, rj, ni, nj, xi)
    np.testing.assert_allclose(ri * xi_i + rj * xi_j, (ri + rj) * xi, rtol=1e-14)  # (6)
    fa = np_face_force(ri, law.c(ni), law.alpha(ni), xi_i)[0]
    fb = np_face_force(rj, law.c(nj), law.alpha(nj), xi_j)[0]
    np.testing.assert_allclose(fa, fb, rtol=1e-11)  # (8), in the engine's number of iterations
    assert np.all((xi_i > 0) & (xi_i < 1) & (xi_j > 0) & (xi_j < 1))
    force, energy = law.np_pair(ri, rj, ni, nj, xi)
    ref_force, ref_energy = reference.pair_force_energy("rigorous", ri, rj, np.clip(ni, 2, 20), np.clip(nj, 2, 20), xi)
    np.testing.assert_allclose(force, ref_force, rtol=1e-11)
    np.testing.assert_allclose(energy, ref_energy, rtol=1e-11)
    # the larger bubble's face gives more: (5) grows with R at a given ξ, so it is compressed less
    larger = ri > 1.2 * rj
    same_n = ni == nj
    assert np.all(xi_i[larger & same_n] < xi_j[larger & same_n])


def _pair_kernel(law, dtype):
    """A kernel that evaluates ``law``'s pair function on arrays of contacts, each in both orders."""
    import warp as wp

    from warpfoam.device import engine_kernel

    pair, bubble = law.wp_pair(dtype), law.wp_bubble(dtype)
    vec2 = wp.types.vector(2, dtype)

    @engine_kernel()
    def pair_kernel(ri: wp.array(dtype=dtype), rj: wp.array(dtype=dtype), n_i: wp.array(dtype=int),
                    n_j: wp.array(dtype=int), x: wp.array(dtype=dtype), out: wp.array(dtype=vec2),
                    back: wp.array(dtype=vec2)):
        t = wp.tid()
        out[t] = pair(ri[t], rj[t], bubble(n_i[t]), bubble(n_j[t]), x[t])
        back[t] = pair(rj[t], ri[t], bubble(n_j[t]), bubble(n_i[t]), x[t])

    return pair_kernel


def test_the_engine_s_rigorous_pair_equals_a_bracketing_solver(device, precision, rng):
    # the Warp pair function itself, on contacts of radius ratios up to 8 (the wide distribution's
    # radii span 0.25-1.75), contact numbers past both clamps, compressions from 1e-6 to the guard's 0.75;
    # each contact evaluated from both sides gives the same force
    import warp as wp

    law = RigorousLaw()
    m = 1000
    ra = rng.uniform(0.2, 1.8, m)
    rb = ra * rng.choice([1.0, 2.0, 4.0, 8.0], m) ** rng.choice([-1, 1], m)
    ni, nj = rng.integers(0, 30, m), rng.integers(0, 30, m)
    xi = np.concatenate([rng.uniform(0.01, 0.75, m // 2), 10 ** rng.uniform(-6, -2, m - m // 2)])
    ref_force, ref_energy = reference.pair_force_energy("rigorous", ra, rb, np.clip(ni, 2, 20), np.clip(nj, 2, 20), xi)
    dtype, np_dtype = (wp.float64, np.float64) if precision == "float64" else (wp.float32, np.float32)
    vec2 = wp.types.vector(2, dtype)
    arrays = ([wp.array(v.astype(np_dtype), dtype=dtype, device=device) for v in (ra, rb)]
              + [wp.array(v.astype(np.int32), dtype=int, device=device) for v in (ni, nj)]
              + [wp.array(xi.astype(np_dtype), dtype=dtype, device=device)])
    out, back = wp.zeros(m, dtype=vec2, device=device), wp.zeros(m, dtype=vec2, device=device)
    wp.launch(_pair_kernel(law, dtype), m, inputs=arrays, outputs=[out, back], device=device)
    got, swapped = out.numpy(), back.numpy()
    rtol = 1e-12 if precision == "float64" else 2e-5
    np.testing.assert_allclose(got[:, 0], ref_force, rtol=rtol)
    np.testing.assert_allclose(got[:, 1], ref_energy, rtol=rtol)
    assert np.array_equal(got, swapped)  # i and j solve the same split


def test_fits_reproduce_table1_and_the_trap_beyond():
    # Table 1 values are reproduced to the fit's accuracy …
    table = {2: (0.007, 2.1), 6: (0.021, 2.2), 8: (0.027, 2.3), 12: (0.055, 2.5), 20: (0.069, 2.6)}
    for n, (c, a) in table.items():
        assert abs(np_c_fit(n) - c) < 0.006 and abs(np_alpha_fit(n) - a) < 0.06
    # … and unclamped, c(n) turns negative past n ≈ 27: why warpfoam clamps
    assert np_c_fit(26) > 0 > np_c_fit(28)
    law = ApproximateLaw()
    assert law.c(30) == pytest.approx(np_c_fit(20)) and law.c(1) == pytest.approx(np_c_fit(2))
    assert law.alpha(0) == pytest.approx(np_alpha_fit(2))


def test_clamp_outside_table1_in_kernels(device):
    # a bubble with 24 contacts: its c, α are those of n = 20
    law = ApproximateLaw()
    centre = np.array([[8.0, 8.0, 8.0]])
    # 24 small bubbles on a Fibonacci sphere: each touches the centre only
    k = np.arange(24) + 0.5
    polar, azimuth = np.arccos(1 - 2 * k / 24), np.pi * (1 + 5**0.5) * k
    dirs = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1)
    positions = np.concatenate([centre, centre + 1.9 * dirs])
    radii = np.concatenate([[1.45], np.full(24, 0.6)])
    sim = wf.Simulation(positions, radii, 16.0, wf.EngineConfig(law=law, precision="float64", device=device))
    sim.observe()
    n = sim.contact_numbers()[0]
    assert n[0] == 24
    # expected forces by brute force with the law's own NumPy form
    expected = np.zeros_like(positions)
    unclamped = ApproximateLaw(n_min=1, n_max=26)
    expected_unclamped = np.zeros_like(positions)
    for i in range(len(positions)):
        for j in range(len(positions)):
            d = positions[i] - positions[j]
            dist = np.linalg.norm(d)
            s = radii[i] + radii[j]
            if i != j and dist < s:
                xi = (s - dist) / s
                expected[i] += law.np_pair(radii[i], radii[j], n[i], n[j], xi)[0] * d / dist
                expected_unclamped[i] += unclamped.np_pair(radii[i], radii[j], n[i], n[j], xi)[0] * d / dist
    np.testing.assert_allclose(sim.forces()[0], expected, rtol=1e-10, atol=1e-12)
    assert np.abs(expected_unclamped - expected).max() > 1e-3 * np.abs(expected).max()


def test_law_validation():
    with pytest.raises(ValueError, match="n_max"):
        ApproximateLaw(n_max=30)
    with pytest.raises(ValueError, match="contact law"):
        wf.EngineConfig(law="hertz")
    assert HarmonicLaw().needs_contact_numbers is False


def test_table_1_itself_interpolated_in_n():
    # the printed rows at their n; the two n = 4 rows (0.012, 0.014) and the two n = 12 rows (0.055, 0.054)
    # each taken as their mean; linear in between; the end rows held outside n = 2 ... 20
    law = ApproximateLaw(constants="table")
    for n, c, a in [(2, 0.007, 2.1), (4, 0.013, 2.1), (6, 0.021, 2.2), (8, 0.027, 2.3), (12, 0.0545, 2.5),
                    (20, 0.069, 2.6)]:
        assert law.c(n) == pytest.approx(c, abs=1e-15) and law.alpha(n) == pytest.approx(a, abs=1e-15)
    assert law.c(10) == pytest.approx(0.5 * (0.027 + 0.0545)) and law.alpha(16) == pytest.approx(2.55)
    assert law.c(3) == pytest.approx(0.010) and law.alpha(7) == pytest.approx(2.25)
    wide = ApproximateLaw(constants="table", n_min=1, n_max=26)
    assert wide.c(1) == law.c(2) == pytest.approx(0.007) and wide.c(26) == law.c(20) == pytest.approx(0.069)
    # the clamp still applies first: n_max = 8 holds c at the octahedron's
    assert ApproximateLaw(constants="table", n_max=8).c(12) == pytest.approx(0.027)
    # positive and non-decreasing everywhere (the fits turn negative past 27)
    n = np.arange(0, 27)
    assert np.all(wide.c(n) > 0) and np.all(np.diff(wide.c(n)) >= 0) and np.all(np.diff(wide.alpha(n)) >= 0)
    # the table and the fits agree to the fits' accuracy at the nodes, not to round-off
    nodes = np.array([2, 4, 6, 8, 12, 20])
    assert np.abs(law.c(nodes) - ApproximateLaw().c(nodes)).max() < 0.006
    assert np.abs(law.c(nodes) - ApproximateLaw().c(nodes)).max() > 1e-4
    # the rigorous law takes the same constants
    assert RigorousLaw(constants="table").c(10) == law.c(10)


def test_table_1_in_kernels_equals_its_numpy_form(device, precision):
    import warp as wp

    dtype = wp.float64 if precision == "float64" else wp.float32
    for law in (ApproximateLaw(constants="table"), ApproximateLaw(constants="table", n_min=3, n_max=8)):
        bubble = law.wp_bubble(dtype)
        vec2 = wp.types.vector(2, dtype)

        @wp.kernel
        def terms(out: wp.array(dtype=vec2)):
            i = wp.tid()
            out[i] = bubble(i)

        out = wp.zeros(30, dtype=vec2, device=device)
        wp.launch(terms, 30, outputs=[out], device=device)
        got = out.numpy()
        n = np.arange(30)
        rtol = 1e-15 if precision == "float64" else 1e-7
        np.testing.assert_allclose(got[:, 0], law.c(n), rtol=rtol)
        np.testing.assert_allclose(got[:, 1], law.alpha(n), rtol=rtol)


def test_constants_validation():
    with pytest.raises(ValueError, match="constants must be one of"):
        ApproximateLaw(constants="lacasse")
    with pytest.raises(ValueError, match="constants must be one of"):
        RigorousLaw(constants="")
