"""Equilibration that is really at rest: judged on every step of a window, limit cycles named."""

import numpy as np
import pytest

import warpfoam as wf
from warpfoam.observables import ObservableSet
from warpfoam.protocols import Equilibration

ONLY_FORCE = ObservableSet(stress=False, energy=False, contacts=False, max_force=True)


def _sim(seed, precision="float64", device="cpu", phi=0.9):
    cfg = wf.EngineConfig(law="approximate", dt=0.02, precision=precision, device=device)
    return wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=256, gas_fraction=phi, seed=s) for s in seed], cfg)


def test_window_is_the_largest_force_of_every_step(device):
    """relax_window() after n steps is the largest max|F| of the states the n
    steps started from, as one-step calls with an observation before each find it."""
    a, b = _sim((0, 1), device=device), _sim((0, 1), device=device)
    a.relax(400, time_step=0.1, max_displacement=0.02)  # into the stretch where max|F| goes up and down
    b.relax(400, time_step=0.1, max_displacement=0.02)
    a.relax_window(), b.relax_window()
    sampled = []
    for _ in range(30):
        sampled.append(b.observe(ONLY_FORCE)["max_force"])
        b.relax(1, time_step=0.1, max_displacement=0.02)
    a.relax(30, time_step=0.1, max_displacement=0.02)
    expect = np.max(sampled, axis=0)
    np.testing.assert_allclose(a.relax_window(), expect, rtol=1e-12)
    assert np.all(b.relax_window() == np.max(sampled[1:] + [sampled[0]], axis=0))
    assert np.all(a.relax_window() == 0.0)  # each read begins a fresh window
    # a sample at the end of the window is no bound on it
    assert np.any(expect > b.observe(ONLY_FORCE)["max_force"])


def test_cycling_forces_never_count_as_converged():
    """Windows whose samples dip below the tolerance but whose largest values
    do not: the rule waits, damps, and names the cycle."""
    rule = Equilibration(1e-3, 0.1, patience=5, halvings=2)
    statuses = [rule.update([0.078]) for _ in range(40)]
    assert "converged" not in statuses
    assert statuses[-1] == "limit_cycle" or "limit_cycle" in statuses
    assert rule.time_step == pytest.approx(0.025)  # two halvings, then the verdict
    falling = Equilibration(1e-3, 0.1, patience=5)
    values = 0.1 * 0.85 ** np.arange(60)
    statuses = [falling.update([v, v / 2]) for v in values]
    first = int(np.argmax(values < 1e-3))  # the first window whose worst system is below the tolerance
    assert statuses[first] == "converged" and falling.time_step == 0.1
    assert all(s is None for s in statuses[:first])


def test_equilibrate_converges_and_stays_at_rest():
    sim = _sim((1,))
    result = wf.equilibrate(sim, tolerance=1e-6, max_steps=40_000, time_step=0.1)
    assert result.converged and result.status == "converged" and result.max_force[0] < 1e-6
    assert sim.time == 0.0 and sim.steps_done == result.steps  # relaxation is not physical time
    sim.relax(200, time_step=0.1, max_displacement=0.02)
    assert sim.relax_window()[0] < 1e-6


def test_float32_contact_edge_limit_cycle_is_reported():
    """Law (9) in float32 at φ = 0.9, seed 1: a bubble at the edge of a contact
    switches between two force states (c̄, ᾱ jump with n) and max|F| swings
    between 1e-3 and 0.08 for ever. It is reported as a limit cycle, early,
    with the window's max|F| — not as converged at a dip."""
    sim = _sim((1,), precision="float32")
    result = wf.equilibrate(sim, tolerance=1e-3, max_steps=60_000, time_step=0.1)
    assert result.status == "limit_cycle" and not result.converged
    assert result.steps < 60_000 and result.max_force[0] >= 1e-3
    assert result.time_step < 0.1  # the damped stage ran first


def test_max_steps_status():
    sim = _sim((2,))
    result = wf.equilibrate(sim, tolerance=1e-9, max_steps=300, time_step=0.1)
    assert result.status == "max_steps" and not result.converged and result.steps == 300
