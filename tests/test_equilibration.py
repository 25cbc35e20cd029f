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
    if device == "cpu":
        np.testing.assert_array_equal(a.relax_window(), expect)  # the same forces, to the bit
    else:
        np.testing.assert_allclose(a.relax_window(), expect, rtol=1e-12)
    np.testing.assert_array_equal(b.relax_window(), expect)
    assert np.all(a.relax_window() == 0.0)  # each read begins a fresh window
    # a sample at the end of the window is no bound on it
    assert np.any(expect > b.observe(ONLY_FORCE)["max_force"])


def test_cycling_forces_never_count_as_converged():
    """Windows whose samples dip below the tolerance but whose largest values
    do not: the rule waits, damps, and names the cycle."""
    rule = Equilibration(1e-3, 0.1, patience=5, halvings=2)
    statuses = [rule.update([0.078]) for _ in range(40)]
    assert "converged" not in statuses
    # the first window sets the low; five stalled windows a halving, twice; five more: the verdict
    assert statuses.index("limit_cycle") == 15 and set(statuses[:15]) == {None}
    assert rule.time_step == pytest.approx(0.025)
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


def test_a_window_under_way_goes_through_a_checkpoint():
    sim = _sim((0, 1))
    sim.relax(150, time_step=0.1, max_displacement=0.02)
    again = Simulation.from_checkpoint_state(sim.checkpoint_state(), sim.config)
    window = sim.relax_window()
    assert np.all(window > 0.0)
    np.testing.assert_array_equal(again.relax_window(), window)


def test_non_finite_forces_are_no_limit_cycle():
    assert Equilibration(1e-3, 0.1).update([1e-4, np.nan]) == "non_finite"


def test_max_steps_status():
    sim = _sim((2,))
    result = wf.equilibrate(sim, tolerance=1e-9, max_steps=300, time_step=0.1)
    assert result.status == "max_steps" and not result.converged and result.steps == 300


# --- in a run -------------------------------------------------------------------

import signal  # noqa: E402
import textwrap  # noqa: E402

import h5py  # noqa: E402

from warpfoam.h5md import read_provenance  # noqa: E402
from warpfoam.runner import Interrupted, Runner  # noqa: E402
from warpfoam.scene import load_scene  # noqa: E402
from warpfoam.simulation import Simulation  # noqa: E402

RUN = """
[system]
n_bubbles = 256
gas_fraction = 0.9
seed = {seed}
[record]
every = 50
observables = ["energy", "contacts", "max_force"]
checkpoint_every = 150
[run]
device = "cpu"
precision = "{precision}"
plot = false
[[protocol]]
kind = "equilibrate"
tolerance = 1e-3
max_steps = {max_steps}
[[protocol]]
kind = "shear"
shear_rate = 0.1
strain = 0.1
"""


def _write(tmp_path, name="eq", seed=0, precision="float32", max_steps=30000):
    path = tmp_path / f"{name}.toml"
    path.write_text(textwrap.dedent(RUN.format(seed=seed, precision=precision, max_steps=max_steps)))
    return load_scene(path)


def _events(path):
    with h5py.File(path, "r") as f:
        return [e for e in read_provenance(f)["events"] if e["kind"] == "equilibrated"]


def test_a_run_says_how_its_equilibration_ended(tmp_path):
    import io

    stream = io.StringIO()
    # float32, seed 10: the halvings run out after 24000 steps, max|F| still 0.07
    Runner(_write(tmp_path, "cycle", seed=10), tmp_path / "a", quiet=True, stream=stream).run()
    (event,) = _events(tmp_path / "a" / "cycle.h5md")
    assert event["status"] == "limit_cycle" and event["max_force"] >= 1e-3 and event["time_step"] < 0.1
    assert "limit cycle" in stream.getvalue() and "not at rest" in stream.getvalue()
    stream = io.StringIO()
    Runner(_write(tmp_path, "rest", seed=1, precision="float64"), tmp_path / "b", quiet=True, stream=stream).run()
    (event,) = _events(tmp_path / "b" / "rest.h5md")
    assert event["status"] == "converged" and event["max_force"] < 1e-3
    from warpfoam.h5md import summary

    assert "equilibration (stage 0): converged after" in summary(tmp_path / "b" / "rest.h5md")
    assert "equilibration (stage 0): limit_cycle after" in summary(tmp_path / "a" / "cycle.h5md")
    assert "warning" not in stream.getvalue()
    with h5py.File(tmp_path / "b" / "rest.h5md", "r") as f:
        stage = f["observables/stage/value"][()]
        time = f["observables/stage/time"][()]
        assert np.all(time[stage == 0] == 0.0) and time[-1] > 0.0  # relaxation is not physical time


def test_an_interrupted_equilibration_resumes_bit_for_bit(tmp_path, monkeypatch):
    """Stopped between two convergence checks (a checkpoint mid-window, after
    the damped stage has halved the step), the resumed run makes the same
    decisions as the uninterrupted one, to the last bit."""
    scene = _write(tmp_path, seed=2)  # halved at its 123rd relaxation call of 172
    Runner(scene, tmp_path / "ref", quiet=True).run()
    (ref_event,) = _events(tmp_path / "ref" / "eq.h5md")
    assert ref_event["time_step"] < 0.1  # the case exercises the halving
    runner = Runner(scene, tmp_path / "out", quiet=True)
    real, calls = Simulation.relax, [0]

    def relax(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == 135:  # well after the halving, between checks
            assert kwargs["time_step"] < 0.1
            runner.stop_signal = signal.SIGINT
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Simulation, "relax", relax)
    with pytest.raises(Interrupted):
        runner.run()
    monkeypatch.setattr(Simulation, "relax", real)
    with h5py.File(tmp_path / "out" / "eq.checkpoint.h5", "r") as f:
        assert int(f["state/steps_done"][()]) % 100 != 0  # mid-window
    Runner(scene, tmp_path / "out", quiet=True, resume=True).run()
    (event,) = _events(tmp_path / "out" / "eq.h5md")
    assert {k: event[k] for k in ("status", "steps", "max_force", "time_step")} == \
        {k: ref_event[k] for k in ("status", "steps", "max_force", "time_step")}
    with h5py.File(tmp_path / "ref" / "eq.h5md", "r") as a, h5py.File(tmp_path / "out" / "eq.h5md", "r") as b:
        for name in a["observables"]:
            for ds in ("step", "time", "value"):
                np.testing.assert_array_equal(a[f"observables/{name}/{ds}"][()], b[f"observables/{name}/{ds}"][()])
        np.testing.assert_array_equal(a["particles/bubbles/position/value"][()], b["particles/bubbles/position/value"][()])
