"""The quasi-static protocol: FIRE reaches its tolerance (checked by the
float64 oracle at the minimum it returns), deterministically; the affine
strain step against its closed form; AQS records; bad input."""

import numpy as np
import pytest
import reference
from conftest import random_packing

import warpfoam as wf
from warpfoam.quasistatic import FireConfig, affine_strain, aqs_shear, fire_minimize


def _jammed(rng, law, device="cpu", precision="float64", systems=2):
    built = [random_packing(rng, n_bubbles=108, gas_fraction=0.9, jitter=0.2) for _ in range(systems)]
    positions, radii = np.stack([b[0] for b in built]), np.stack([b[1] for b in built])
    box = np.array([b[2] for b in built])
    return wf.Simulation(positions, radii, box, wf.EngineConfig(law=law, precision=precision, device=device))


@pytest.mark.parametrize("law", ["harmonic", "approximate"])
def test_fire_reaches_its_tolerance_and_the_oracle_agrees(rng, law, device):
    """The harmonic law is conservative: FIRE reaches the tolerance. Law (9)
    is not (its forces jump as contacts form): at frozen contact numbers it
    does, and the count repeated may cycle across a contact's threshold;
    what FIRE reports of each system is what the float64 oracle finds at
    the configuration it returns, with the contact numbers counted there."""
    sim = _jammed(rng, law, device)
    start = sim.observe()
    tolerance = 1e-8
    result = fire_minimize(sim, force_tolerance=tolerance)
    if law == "harmonic":
        assert result.converged.all()
    assert (result.steps > 0).all()
    end = sim.observe()
    # at a minimum |F_i| is a difference of pair forces of order 1: its last bits (~1e-16 absolute) move
    # with the order of the sums (several lanes a bubble on a GPU)
    np.testing.assert_allclose(end["max_force"], result.max_force, rtol=1e-12, atol=1e-15)
    # a minimum: the energy is lower than at the start
    assert (end["energy_per_bubble"] < start["energy_per_bubble"]).all()
    state = sim.state()
    for b in range(sim.n_systems):
        offset = float(sim.offsets_host()[b])
        oracle = reference.evaluate(state["positions"][b], state["radii"][b], state["box_length"][b], offset, 0.0,
                                    law=law)
        np.testing.assert_array_equal(oracle["contact_number"], sim.contact_numbers()[b])
        largest = np.linalg.norm(oracle["force"], axis=1).max()
        assert (largest < tolerance) == result.converged[b]
        # a system left short of the tolerance is a minimum at contact numbers a recount changed
        assert (result.recounted[b] > 0) == (not result.converged[b])
        np.testing.assert_allclose(largest, result.max_force[b], rtol=1e-6, atol=1e-12)


def test_fire_is_deterministic_on_the_cpu(rng):
    sim = _jammed(rng, "approximate", precision="float32", systems=1)
    state = sim.checkpoint_state()
    runs = []
    for _ in range(2):
        twin = wf.Simulation.from_checkpoint_state(state, sim.config)
        result = fire_minimize(twin, force_tolerance=1e-4)
        runs.append((twin.positions_engine(), result.steps, result.max_force))
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)


def test_a_system_at_its_minimum_takes_no_step(rng):
    sim = _jammed(rng, "harmonic")
    fire_minimize(sim, force_tolerance=1e-8)
    before = sim.positions_engine()
    again = fire_minimize(sim, force_tolerance=1e-8)
    assert (again.steps == 0).all()
    np.testing.assert_array_equal(sim.positions_engine(), before)


def test_the_affine_step_is_x_plus_strain_times_y(rng, device):
    sim = _jammed(rng, "harmonic", device)
    before, strain0, box = sim.state()["positions"], sim.state()["strain"], sim.box_length_host
    steps = np.array([0.013, -0.4])  # per system; a negative one too
    affine_strain(sim, steps)
    after = sim.state()
    np.testing.assert_allclose(after["strain"], strain0 + steps, rtol=0, atol=1e-15)
    offset = box * np.mod(strain0 + steps, 1.0)
    np.testing.assert_allclose(sim.offsets_host(), offset, rtol=1e-12, atol=1e-12)
    for b in range(2):
        moved = before[b].copy()
        moved[:, 0] += steps[b] * moved[:, 1]
        want = reference.wrap_positions(moved, box[b], offset[b])
        np.testing.assert_allclose(after["positions"][b], want, rtol=0, atol=1e-12)


def test_aqs_records_each_minimum(rng):
    # the harmonic law: every minimum reaches the tolerance (law (9)'s may end at a recount, tested above)
    sim = _jammed(rng, "harmonic", systems=1)
    series = aqs_shear(sim, strain=0.02, strain_step=0.01, force_tolerance=1e-6)
    assert series["strain"].shape == (3, 1)
    np.testing.assert_allclose(series["strain"][:, 0], [0.0, 0.01, 0.02], atol=1e-15)
    assert series["converged"].all() and (series["max_force"] < 1e-6).all()
    assert series["stress"].shape == (3, 1, 3, 3) and series["fire_steps"].shape == (3, 1)
    # at rest the stress is its contact part (symmetric); the dissipative part, of the residual w, is negligible
    contact, dissipative = series["stress_contact"][:, 0], series["stress_dissipative"][:, 0]
    np.testing.assert_allclose(contact[:, 0, 1], contact[:, 1, 0], rtol=0, atol=1e-12 * np.abs(contact).max())
    assert np.abs(dissipative).max() < 1e-3 * np.abs(contact).max()


def test_bad_input_names_the_setting_and_its_range(rng):
    with pytest.raises(ValueError, match=r"FireConfig.shrink must be in \(0, 1\), got 1.5"):
        FireConfig(shrink=1.5)
    with pytest.raises(ValueError, match="FireConfig.dt_max must be finite and >= dt_start, got 0.01"):
        FireConfig(dt_max=0.01)
    sim = _jammed(rng, "harmonic", systems=1)
    with pytest.raises(ValueError, match="force_tolerance must be a finite number > 0, got 0"):
        fire_minimize(sim, force_tolerance=0)
    with pytest.raises(ValueError, match="max_steps must be an integer >= 1, got 0"):
        fire_minimize(sim, max_steps=0)
    with pytest.raises(ValueError, match=r"strain_step must be a finite number in \(0, strain\], got 0.5"):
        aqs_shear(sim, strain=0.1, strain_step=0.5)
    with pytest.raises(ValueError, match=r"strain_step must be a scalar or have shape \(1,\)"):
        affine_strain(sim, [0.1, 0.2])
