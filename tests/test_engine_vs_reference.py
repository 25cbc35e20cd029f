"""One step of the Warp engine against the independent float64 NumPy oracle.

The states are deliberately violent random packings (every bubble displaced
by up to 0.3 ⟨R⟩), whose first steps move bubbles by more than the blow-up
guard allows: these tests compare arithmetic, with ``guard=False``; the guard
has its own (test_guard.py)."""

import numpy as np
import pytest

import warpfoam as wf
from warpfoam.box import np_le_min_image

import reference
from conftest import random_packing, tolerance


@pytest.mark.parametrize("law", ["approximate", "rigorous", "harmonic"])
@pytest.mark.parametrize("integrator", ["heun", "euler"])
@pytest.mark.parametrize("gas_fraction,strain", [(0.7, 0.0), (0.9, 0.31), (1.0, 0.5), (0.85, 0.9999)])
def test_one_step_equals_reference(device, precision, rng, law, integrator, gas_fraction, strain):
    positions, radii, box_length = random_packing(rng, 108, gas_fraction)
    rate, dt = 0.2, 0.01
    cfg = wf.EngineConfig(guard=False, law=law, integrator=integrator, dt=dt, precision=precision, device=device)
    sim = wf.Simulation(positions, radii, box_length, cfg, shear_rate=rate, strain=strain)
    start = sim.positions_host()[0]
    radii_used = sim.state()["radii"][0]
    offset = float(sim.systems.offset64.numpy()[0])
    obs = sim.observe()
    ref = reference.step(start, radii_used, box_length, offset, rate, dt, law=law, integrator=integrator)
    tol = tolerance(precision)

    # contact numbers exactly (float32: allow pairs at the edge of contact)
    n = sim.contact_numbers()[0]
    mismatch = np.nonzero(n != ref["contact_number"])[0]
    assert len(mismatch) <= (0 if precision == "float64" else 2)

    stress_scale = np.abs(ref["stress_contact"]).max() + 1e-300
    np.testing.assert_allclose(obs["stress_contact"][0], ref["stress_contact"], rtol=0, atol=10 * tol * stress_scale)
    diss_scale = np.abs(ref["stress_dissipative"]).max() + 1e-300
    np.testing.assert_allclose(obs["stress_dissipative"][0], ref["stress_dissipative"], rtol=0,
                               atol=10 * tol * diss_scale)
    np.testing.assert_allclose(obs["energy_per_bubble"][0] * len(radii), ref["energy"], rtol=10 * tol)

    sim.step(1)
    moved = sim.positions_host()[0]
    # positions compared through the minimum image (both are wrapped)
    new_offset = float(sim.systems.offset64.numpy()[0])
    assert new_offset == pytest.approx(ref["offset"], abs=1e-12)
    diff = np_le_min_image(moved - ref["positions"], box_length, new_offset)
    displacement = np.linalg.norm(ref["positions_unwrapped"] - start, axis=1).max()
    atol = (1e-5 * box_length if precision == "float32" else 1e-12 * box_length) + tol * displacement
    assert np.abs(diff).max() < atol
    # the step moved things at all (guards against comparing two no-ops)
    assert displacement > 1e-4
    # and the stored coordinates are inside [0, L)
    assert moved.min() >= 0.0 and moved.max() < box_length


@pytest.mark.parametrize("gas_fraction,strain", [(0.9, 0.31), (0.85, 0.9999)])
def test_one_step_with_table_1_equals_reference(device, precision, rng, gas_fraction, strain):
    # law (9) with c(n), alpha(n) from Table 1 itself, interpolated in n (the reference's own table)
    positions, radii, box_length = random_packing(rng, 108, gas_fraction)
    rate, dt = 0.2, 0.01
    cfg = wf.EngineConfig(guard=False, law=wf.ApproximateLaw(constants="table"), dt=dt, precision=precision,
                          device=device)
    sim = wf.Simulation(positions, radii, box_length, cfg, shear_rate=rate, strain=strain)
    start = sim.positions_host()[0]
    offset = float(sim.systems.offset64.numpy()[0])
    obs = sim.observe()
    ref = reference.step(start, sim.state()["radii"][0], box_length, offset, rate, dt, law="table")
    tol = tolerance(precision)
    assert np.sum(sim.contact_numbers()[0] != ref["contact_number"]) <= (0 if precision == "float64" else 2)
    scale = np.abs(ref["stress_contact"]).max()
    np.testing.assert_allclose(obs["stress_contact"][0], ref["stress_contact"], rtol=0, atol=10 * tol * scale)
    np.testing.assert_allclose(obs["energy_per_bubble"][0] * len(radii), ref["energy"], rtol=10 * tol)
    # Table 1 is not the fits: the same state under law (9)'s fits differs by per cent, far beyond round-off
    fit = reference.step(start, sim.state()["radii"][0], box_length, offset, rate, dt, law="approximate")
    assert np.abs(fit["stress_contact"] - ref["stress_contact"]).max() > max(1e-2, 100 * tol) * scale
    sim.step(1)
    diff = np_le_min_image(sim.positions_host()[0] - ref["positions"], box_length, float(sim.systems.offset64.numpy()[0]))
    displacement = np.linalg.norm(ref["positions_unwrapped"] - start, axis=1).max()
    assert displacement > 1e-4
    assert np.abs(diff).max() < (1e-5 * box_length if precision == "float32" else 1e-12 * box_length) + tol * displacement


def test_velocities_equal_reference(device, rng):
    positions, radii, box_length = random_packing(rng, 108, 0.95)
    sim = wf.Simulation(positions, radii, box_length, wf.EngineConfig(guard=False, precision="float64", device=device),
                        shear_rate=0.05, strain=0.77)
    sim.observe()
    ref = reference.evaluate(sim.positions_host()[0], radii, box_length, float(sim.systems.offset64.numpy()[0]), 0.05)
    np.testing.assert_allclose(sim.forces()[0], ref["force"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sim.velocities()[0], ref["velocity"], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("law", ["approximate", "rigorous", "harmonic"])
def test_forces_sum_to_zero(device, precision, rng, law):
    positions, radii, box_length = random_packing(rng, 256, float(rng.uniform(0.7, 1.1)))
    sim = wf.Simulation(positions, radii, box_length, wf.EngineConfig(guard=False, law=law, precision=precision, device=device),
                        strain=float(rng.uniform()))
    sim.observe()
    f = sim.forces()[0]
    scale = np.abs(f).sum()
    assert scale > 0
    eps = np.finfo(np.float32 if precision == "float32" else np.float64).eps
    assert np.abs(f.sum(axis=0)).max() < 10 * eps * scale


def test_multi_step_trajectory_tracks_reference(device, rng):
    # 40 Heun steps in float64 across boundary crossings stay on the oracle's path
    positions, radii, box_length = random_packing(rng, 108, 0.9)
    rate, dt = 0.5, 0.02
    sim = wf.Simulation(positions, radii, box_length, wf.EngineConfig(guard=False, precision="float64", dt=dt, device=device))
    sim.relax(300, time_step=0.05, max_displacement=0.02)  # a start the dynamics can follow at this Δt
    sim.set_shear_rate(rate)
    ref_pos, ref_off = sim.positions_host()[0], float(sim.systems.offset64.numpy()[0])
    radii = sim.state()["radii"][0]
    for _ in range(40):
        out = reference.step(ref_pos, radii, box_length, ref_off, rate, dt)
        ref_pos, ref_off = out["positions"], out["offset"]
    start = sim.positions_host()[0]
    sim.step(40)
    assert np.abs(np_le_min_image(sim.positions_host()[0] - start, box_length, ref_off)).max() > 0.1
    diff = np_le_min_image(sim.positions_host()[0] - ref_pos, box_length, ref_off)
    assert np.abs(diff).max() < 1e-9
