"""The shear stress is the traction component τ[y, x] of the asymmetric stress (12b).

With τ[a, b] = Σ (r_ij)_a (F_ij)_b / V, the drag of the mean flow
(v_j − v_i = −γ̇ (r_ij)_y x̂) lands in τ[y, x] only; a viscosity read from
τ[x, y] misses it and falls as 1/γ̇ at high rates.
"""

import numpy as np
import pytest

import warpfoam as wf
from warpfoam.box import np_le_min_image
from warpfoam.observables import SHEAR_STRESS_ENTRY


def _affine_closed_form(positions, radii, box_length, offset, rate, drag=1.0):
    """−b γ̇ Σ_pairs (r_ij)_y² / V over the contacts, by brute force in float64."""
    d = np_le_min_image(positions[:, None, :] - positions[None, :, :], box_length, offset)
    touch = np.linalg.norm(d, axis=-1) < radii[:, None] + radii[None, :]
    np.fill_diagonal(touch, False)
    pairs = np.triu(touch, 1)
    assert pairs.sum() > 0
    return -drag * rate * np.sum(d[..., 1][pairs] ** 2) / box_length**3, pairs.sum()


def test_shear_stress_reads_the_traction_entry():
    assert SHEAR_STRESS_ENTRY == (1, 0)


@pytest.mark.parametrize("rate", [0.37, -2.0])
def test_perfect_crystal_in_affine_motion_closed_form(device, precision, rate):
    """A monodisperse FCC crystal has F_i = 0 for every bubble (each sees the
    same surroundings), so it moves affinely: the dissipative stress is
    −bγ̇ Σ (r_ij)_y² / V in τ[y, x] and exactly nothing in τ[x, y], at the
    start and after some Heun steps (the crystal stays affine)."""
    config = wf.EngineConfig(law="approximate", dt=0.02, precision=precision, device=device)
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, distribution="monodisperse"),
                                   config)
    sim.set_shear_rate(rate)
    tol = 2e-5 if precision == "float32" else 1e-11
    for steps in (0, 15):
        if steps:
            sim.step(steps)
        obs = sim.observe()
        positions = sim.positions_host()[0]
        box_length = float(sim.box_length_host[0])
        offset = float(sim.systems.offset64.numpy()[0])
        expect, n_pairs = _affine_closed_form(positions, sim.state()["radii"][0], box_length, offset, rate)
        if steps == 0:
            assert n_pairs == 256 * 6  # twelve touching neighbours each
        diss = obs["stress_dissipative"][0]
        assert diss[1, 0] == pytest.approx(expect, rel=tol)
        assert abs(diss[0, 1]) <= tol * abs(expect)
        assert abs(diss[2, 1]) <= tol * abs(expect) and abs(diss[1, 1]) <= tol * abs(expect)
        contact = obs["stress_contact"][0]
        # the contact part is symmetric; the total's shear entry is contact + drag
        assert contact[1, 0] == pytest.approx(contact[0, 1], rel=tol, abs=tol * abs(expect))
        assert obs["shear_stress"][0] == obs["stress"][0, 1, 0]
        assert obs["shear_stress"][0] == pytest.approx(contact[1, 0] + expect, rel=10 * tol)
        assert obs["viscosity"][0] == pytest.approx(-(contact[1, 0] + expect) / rate, rel=10 * tol)
        if steps == 0:
            # the unstrained crystal carries no elastic shear stress: all of it is the drag's
            assert abs(contact[1, 0]) <= tol * abs(expect)
            assert obs["viscosity"][0] > 0


def test_derived_quantities_use_the_traction_entry():
    """On a disordered sheared batch: shear_stress, viscosity and the
    symmetric part from the stored tensor, entry by entry."""
    config = wf.EngineConfig(law="approximate", dt=0.02, precision="float64", device="cpu")
    specs = [wf.SystemSpec(n_bubbles=108, gas_fraction=phi, seed=3) for phi in (0.85, 0.95)]
    sim = wf.Simulation.from_specs(specs, config)
    wf.equilibrate(sim, tolerance=1e-3, max_steps=2000, time_step=0.05)
    series = wf.shear(sim, [0.1, 0.5], steps=40, record_every=20)
    stress = series["stress"]
    np.testing.assert_array_equal(series["shear_stress"], stress[..., 1, 0])
    np.testing.assert_allclose(series["viscosity"], -stress[..., 1, 0] / np.array([0.1, 0.5]), rtol=1e-15)
    sym = series["stress_symmetric"]
    np.testing.assert_allclose(sym[..., 0, 1], 0.5 * (stress[..., 0, 1] + stress[..., 1, 0]), rtol=1e-14)
    # the two entries differ by the drag of the mean flow, which is large at these rates
    assert np.all(stress[1:, :, 1, 0] < stress[1:, :, 0, 1])


def test_harmonic_viscosity_plateau_at_high_rates():
    """Durian's law at φ = 0.9: η(γ̇τ_d = 3) and η(10) agree within 2 %
    (Fig. 7's rate-independent viscosity). Four seeds, strain 1–5 averaged,
    Δt small enough for γ̇Δt = 0.02. The entry τ[x, y] would give
    η ≈ 0.005 and 0.0014 here."""
    config = wf.EngineConfig(law="harmonic", dt=0.002, precision="float64", device="cpu")
    specs = [wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, distribution="wide", seed=s) for s in range(4)]
    start = wf.Simulation.from_specs(specs, config)
    wf.equilibrate(start, tolerance=1e-3, max_steps=3000, time_step=0.1)
    state = start.checkpoint_state()
    eta = {}
    for rate in (3.0, 10.0):
        sim = wf.Simulation.from_checkpoint_state(state, config)
        series = wf.shear(sim, rate, strain=5.0, record_every=5)
        late = series["strain"][:, 0] >= 1.0
        eta[rate] = series["viscosity"][late].mean()
        assert 0.4 < eta[rate] < 0.8
        # the other entry misses the drag of the mean flow: it is a hundredth of that
        assert -series["stress"][late][..., 0, 1].mean() / rate < 0.02 * eta[rate]
    assert eta[3.0] == pytest.approx(eta[10.0], rel=0.02)
