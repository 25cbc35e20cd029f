"""Batching, integrator order, equilibration, shear, reproducibility."""

import numpy as np
import pytest

import warpfoam as wf

SPECS = [
    wf.SystemSpec(n_bubbles=108, gas_fraction=0.85, seed=1, distribution="wide"),
    wf.SystemSpec(n_bubbles=108, gas_fraction=0.95, seed=2, distribution="narrow"),
    wf.SystemSpec(n_bubbles=108, gas_fraction=0.75, seed=3, distribution="wide"),
]
RATES = [0.1, 0.02, 1.0]


@pytest.mark.parametrize("law", ["approximate", "harmonic"])
def test_batch_equals_one_by_one(device, law):
    cfg = wf.EngineConfig(law=law, precision="float64", dt=0.01, device=device,
                          observables=wf.ObservableSet(histogram=True, dissipation=True))
    batch = wf.Simulation.from_specs(SPECS, cfg)
    batch.relax(100, time_step=0.05, max_displacement=0.02)
    start = batch.state()
    batch.set_shear_rate(RATES)
    batch.step(30)
    obs_batch = batch.observe()
    for b in range(len(SPECS)):
        single = wf.Simulation(start["positions"][b], start["radii"][b], start["box_length"][b], cfg,
                               shear_rate=RATES[b], strain=start["strain"][b])
        single.step(30)
        np.testing.assert_allclose(single.positions_host()[0], batch.positions_host()[b], rtol=0, atol=1e-11)
        obs = single.observe()
        for key, value in obs.items():
            if key == "time":
                continue
            np.testing.assert_allclose(value[0], obs_batch[key][b], rtol=1e-9, atol=1e-13, err_msg=key)


def relaxing_cluster():
    """Four bubbles squeezed together, far from anything else; over the
    window below no contact forms or breaks, so the flow is smooth."""
    positions = np.array([[5.0, 5.0, 5.0], [6.6, 5.0, 5.0], [5.8, 6.3, 5.0], [5.8, 5.45, 6.3]])
    radii = np.array([1.0, 0.95, 1.05, 0.9])
    return positions, radii, 14.0


@pytest.mark.parametrize("integrator,order", [("heun", 2), ("euler", 1)])
def test_error_falls_with_the_integrators_order(device, integrator, order):
    positions, radii, box_length = relaxing_cluster()
    horizon = 0.25

    def run(dt, method):
        sim = wf.Simulation(positions, radii, box_length,
                            wf.EngineConfig(integrator=method, dt=dt, precision="float64", device=device),
                            shear_rate=0.3)
        sim.step(int(round(horizon / dt)))
        assert np.all(sim.contact_numbers() == 3)
        return sim.positions_host()[0]

    exact = run(horizon / 3200, "heun")
    errors = [np.abs(run(horizon / steps, integrator) - exact).max() for steps in (20, 40, 80)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    expected = 2.0**order
    for r in ratios:
        assert expected * 0.8 < r < expected * 1.25, (errors, ratios)


def test_equilibration_from_fcc_reaches_tolerance(device):
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=256, gas_fraction=0.8, distribution="narrow", seed=4),
                                   wf.EngineConfig(device=device, dt=0.1))
    before = sim.observe()["max_force"][0]
    result = wf.equilibrate(sim, tolerance=1e-4, max_steps=20_000, check_every=250)
    assert before > 1.0
    assert result.converged and result.max_force[0] < 1e-4
    # converged means what it says: an independent evaluation agrees
    forces = sim.forces()[0]
    assert np.linalg.norm(forces, axis=1).max() < 1e-4


def test_short_shear_is_negative_and_reproducible(device):
    def run():
        sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=11),
                                       wf.EngineConfig(device=device, dt=0.02))
        sim.relax(400, time_step=0.05, max_displacement=0.02)
        return wf.shear(sim, 0.1, strain=0.4, record_every=10)

    a, b = run(), run()
    assert a["shear_stress"].shape == (a["step"].size, 1)
    assert a["strain"][-1, 0] == pytest.approx(0.4, rel=1e-6)
    assert np.mean(a["shear_stress"][len(a["step"]) // 2:]) < 0.0
    # purely contact part is where the yield stress lives
    assert np.mean(a["stress_contact"][-5:, 0, 0, 1]) < 0.0
    for key in ("shear_stress", "n1", "n2", "energy_per_bubble", "mean_contacts"):
        if device == "cpu":
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        else:
            # float atomics on the GPU sum in varying order
            np.testing.assert_allclose(a[key], b[key], rtol=1e-4, atol=1e-6, err_msg=key)


def test_strain_and_offset_stay_consistent_over_long_shear(device):
    # float64 strain on the device: offset = L frac(γ̇ t) after many steps
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=32, gas_fraction=0.3, seed=1), wf.EngineConfig(
        device=device, dt=0.01))
    sim.set_shear_rate(3.0)
    sim.step(500)
    strain = sim.systems.strain.numpy()[0]
    assert strain == pytest.approx(3.0 * 0.01 * 500, rel=1e-12)
    assert sim.systems.offset64.numpy()[0] == pytest.approx(sim.box_length_host[0] * (strain % 1.0), abs=1e-9)

