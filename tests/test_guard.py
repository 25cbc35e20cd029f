"""The blow-up guard: each way a run leaves the model's range stops it, with its cause.

Cases of the issue that filed it: Δt = 0.1 at φ = 0.9 (law 9), φ = 1.5,
γ̇τ_d = 10 at Δt = 0.02 ran to the end with max|F| up to 4e15 and exit 0.
"""

import numpy as np
import pytest

import warpfoam as wf


def _batch(phi, dt, law="approximate", device="cpu", seeds=(0, 1), precision="float32", **config):
    cfg = wf.EngineConfig(law=law, dt=dt, precision=precision, device=device, **config)
    return wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=256, gas_fraction=phi, seed=s) for s in seeds], cfg)


@pytest.mark.parametrize("phi, dt, rate", [(0.9, 0.1, 0.1), (1.5, 0.02, 0.1), (0.9, 0.02, 10.0)],
                         ids=["dt0.1", "phi1.5", "rate10"])
def test_each_blow_up_stops_with_its_cause(device, phi, dt, rate):
    sim = _batch(phi, dt, device=device)
    wf.equilibrate(sim, tolerance=1e-3, max_steps=2000, time_step=0.1)
    start = sim.steps_done
    with pytest.raises(wf.BlowUpError) as caught:
        wf.shear(sim, rate, strain=2.0, record_every=10)
    err = caught.value
    assert err.cause in ("displacement", "non-finite", "overlap")
    assert start < err.step <= start + int(np.ceil(2.0 / (rate * dt)))
    assert 0 <= err.system < 2 and 0 <= err.bubble < 256
    assert err.value > err.limit or err.cause == "non-finite"
    assert f"step {err.step}, system {err.system}, bubble {err.bubble}" in str(err)
    # the state is the last one the guard saw as sound, and it is sound
    assert sim.steps_done == err.resumed_from < err.step
    assert np.all(np.isfinite(sim.observe()["energy_per_bubble"]))
    # and it is that state in full: the engine goes on from it as a fresh one would
    fresh = wf.Simulation.from_checkpoint_state(sim.checkpoint_state(), sim.config)
    a, b = sim.observe(), fresh.observe()
    for key in ("stress", "energy_per_bubble", "max_force", "mean_contacts"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    outcomes = []
    for engine in (sim, fresh):
        engine.set_shear_rate(rate)
        try:
            engine.step(20)
            outcomes.append(engine.positions_host())
        except wf.BlowUpError as again:  # these states stay violent: then both trip alike
            outcomes.append((again.step, again.system, again.bubble, again.cause, again.value))
    if isinstance(outcomes[0], tuple):
        assert outcomes[0] == outcomes[1]
    else:
        np.testing.assert_array_equal(outcomes[0], outcomes[1])


def test_without_the_guard_the_same_run_blows_up_silently():
    sim = _batch(0.9, 0.1, guard=False)
    wf.equilibrate(sim, tolerance=1e-3, max_steps=2000, time_step=0.1)
    series = wf.shear(sim, 0.1, strain=2.0, record_every=10)
    assert not np.all(np.isfinite(series["max_force"])) or series["max_force"].max() > 1e3


PATHS = {"blocks": dict(system_blocks=True), "graphs": dict(system_blocks=False, graph=True),
         "eager": dict(system_blocks=False, graph=False),
         "decided": dict(system_blocks=False, list_rebuilds="device"),
         "plain": dict(system_blocks=False, graph=False, skin=0.0)}


@pytest.mark.parametrize("path", list(PATHS))
def test_the_reported_step_is_the_first_bad_one(path):
    """One long call, well into a run (several launches of system blocks,
    chunks undone and replayed, device-decided builds), reports the step that
    calls of one step each find first."""
    def make():
        sim = _batch(0.9, 0.1, seeds=(3,), precision="float64", **PATHS[path])
        sim.relax(300, time_step=0.1, max_displacement=0.02)
        sim.set_shear_rate(0.1)
        return sim

    sim = make()
    with pytest.raises(wf.BlowUpError) as caught:
        sim.step(400)
    first = caught.value
    assert sim.steps_done == 300 and first.step > 350  # far from the call's first step
    sim = make()
    for k in range(301, 701):
        try:
            sim.step(1)
        except wf.BlowUpError as err:
            assert (err.step, err.system, err.bubble, err.cause) == (k, first.system, first.bubble, first.cause)
            assert err.value == first.value
            assert sim.steps_done == k - 1
            break
    else:
        pytest.fail("one step at a time never tripped")


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "plain"])
def test_non_finite_force_names_system_and_bubble(device, fast):
    """A NaN put into system 1, bubble 5 (in the given order, also after the
    bubbles were re-sorted in storage) is reported there; the state rolls back."""
    extra = {} if fast else dict(skin=0.0, graph=False, system_blocks=False)
    sim = _batch(0.9, 0.02, device=device, precision="float64", sort_interval=7 if fast else 0, **extra)
    sim.relax(300, time_step=0.1, max_displacement=0.02)  # the lattice start's overlaps would trip it
    sim.set_shear_rate(0.1)
    sim.step(10)
    before = sim.state()
    order = sim.bubble_order.host()
    storage = np.empty_like(order)
    storage[order] = np.arange(order.size)  # storage index of each given-order bubble
    flat = sim.bubbles.positions.numpy()
    flat[storage[256 + 5], 0] = np.nan
    sim.bubbles.positions.assign(flat)
    with pytest.raises(wf.BlowUpError, match=r"step 311, system 1, bubble 5: non-finite") as caught:
        sim.step(10)
    assert caught.value.cause == "non-finite" and caught.value.resumed_from == 310
    assert caught.value.detail == "position" and "its position is not finite" in str(caught.value)
    after = sim.state()
    assert np.isnan(after["positions"][1, 5, 0])  # rolled back to the (broken) state the call began with
    np.testing.assert_array_equal(np.delete(after["positions"].reshape(-1, 3), 256 + 5, axis=0),
                                  np.delete(before["positions"].reshape(-1, 3), 256 + 5, axis=0))


def test_deep_overlap_trips_overlap(device):
    """Two bubbles at ξ = 0.8 under Durian's bounded law: nothing runs away,
    yet the contact is past the model's range."""
    rng = np.random.default_rng(5)
    box_length = 12.0
    positions = rng.uniform(0.0, box_length, size=(40, 3))
    positions[1] = positions[0] + np.array([0.4, 0.0, 0.0])  # |r| = 0.4 = (1 − 0.8)(R0 + R1)
    radii = np.ones(40)
    strict = wf.GuardConfig(max_overlap=0.75)  # Durian's law has no limit of its own
    sim = wf.Simulation(positions, radii, box_length, wf.EngineConfig(law="harmonic", dt=0.001, device=device,
                                                                      precision="float64", guard=strict))
    with pytest.raises(wf.BlowUpError, match="overlap") as caught:
        sim.step(3)
    err = caught.value
    assert err.bubble in (0, 1) and err.step == 3 and err.limit == 0.75
    assert err.value == pytest.approx(1.0 - np.linalg.norm(positions[1] - positions[0]) / 2.0, abs=0.01)
    assert sim.steps_done == 0
    np.testing.assert_array_equal(sim.positions_host()[0], np.asarray(positions))
    # a looser limit, or the law's default (none for this law), lets it relax
    for guard in (wf.GuardConfig(max_overlap=0.9), wf.GuardConfig()):
        loose = wf.Simulation(positions, radii, box_length, wf.EngineConfig(
            law="harmonic", dt=0.001, device=device, precision="float64", guard=guard))
        loose.step(3)
        assert loose.steps_done == 3


def test_law_9_overlap_limit_is_the_default():
    assert _batch(0.9, 0.02).guard_max_overlap == 0.75
    assert _batch(0.9, 0.02, law="harmonic").guard_max_overlap is None


@pytest.mark.parametrize("law", ["approximate", "harmonic"])
def test_never_trips_in_the_papers_range(law):
    """φ 0.6–0.95, γ̇τ_d 1e-5–10 at Δt = min(0.02, 0.05/γ̇τ_d), both
    distributions: no trip even at half the default displacement limit (and,
    for law (9), its overlap limit)."""
    guard = wf.GuardConfig(max_step_fraction=0.5)
    for phi in (0.6, 0.95):
        for rate in (1e-5, 1.0, 10.0):
            dt = min(0.02, 0.05 / rate)
            cfg = wf.EngineConfig(law=law, dt=dt, device="cpu", guard=guard)
            sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=256, gas_fraction=phi, seed=1, distribution=d)
                                            for d in ("wide", "narrow")], cfg)
            wf.equilibrate(sim, tolerance=1e-3, max_steps=2000, time_step=0.1)
            wf.shear(sim, rate, steps=int(min(5.0 / (rate * dt), 800)), record_every=200)


def test_guard_config_errors():
    with pytest.raises(ValueError, match=r"guard.max_overlap must be in \(0, 1\), got 1.5"):
        wf.GuardConfig(max_overlap=1.5)
    with pytest.raises(ValueError, match=r"guard.max_step_fraction must be in \(0, 1\], got 0"):
        wf.GuardConfig(max_step_fraction=0)
    with pytest.raises(ValueError, match="guard must be a GuardConfig, True or False, got 'on'"):
        wf.EngineConfig(guard="on")
    assert wf.EngineConfig(guard=False).guard.enabled is False


@pytest.mark.parametrize("path", list(PATHS))
def test_guard_changes_no_result(device, path):
    """On a sound run the guarded engine gives the unguarded one's
    trajectory and observables to the last bit, on every step driver. On a
    GPU the stress is a sum of float64 atomics, whose order (and so its last
    bits) changes from one run to the next whatever the guard does: there
    the stress is compared to 1e-12 of its largest entry, the trajectory
    and max |F| (a maximum: any order) still to the last bit."""
    runs = []
    for guard in (True, False):
        sim = _batch(0.85, 0.02, device=device, precision="float64", guard=guard, **PATHS[path])
        sim.relax(300, time_step=0.1, max_displacement=0.02)
        series = wf.shear(sim, 0.05, steps=60, record_every=20)
        runs.append((sim.positions_host(), series["max_force"], series["stress"]))
    (positions, max_force, stress), (positions_off, max_force_off, stress_off) = runs
    np.testing.assert_array_equal(positions, positions_off)
    np.testing.assert_array_equal(max_force, max_force_off)
    if device == "cpu":
        np.testing.assert_array_equal(stress, stress_off)
    else:
        np.testing.assert_allclose(stress, stress_off, rtol=0, atol=1e-12 * np.abs(stress_off).max())


# --- scenes and the command ---------------------------------------------------

import subprocess  # noqa: E402
import sys  # noqa: E402
import textwrap  # noqa: E402
from pathlib import Path  # noqa: E402

import h5py  # noqa: E402

from warpfoam.scene import SceneError, scene_from_toml, stability_warnings  # noqa: E402

SCENE = """
[system]
n_bubbles = 256
gas_fraction = {phi}
seed = 0
[law]
name = "{law}"
[dynamics]
dt = {dt}
[run]
device = "cpu"
plot = false
[[protocol]]
kind = "equilibrate"
tolerance = 1e-3
max_steps = {relax}
[[protocol]]
kind = "shear"
shear_rate = {rate}
strain = {strain}
"""


def _scene(phi=0.9, dt=0.02, rate=0.1, strain=2.0, law="approximate", relax=2000):
    return textwrap.dedent(SCENE.format(phi=phi, dt=dt, rate=rate, strain=strain, law=law, relax=relax))


@pytest.mark.parametrize("strain, rate, key", [(1e300, 0.1, "protocol[1].strain"), (1.0, 1e-300, "protocol[1].strain"),
                                               (1.0, 60.0, "protocol[1].shear_rate")])
def test_absurd_stages_are_refused(strain, rate, key):
    with pytest.raises(SceneError) as caught:
        scene_from_toml(_scene(strain=strain, rate=rate), source="s.toml")
    assert caught.value.key == key and "s.toml" in str(caught.value)
    assert "\n" not in str(caught.value)


def test_steps_past_the_measured_stable_range_warn():
    assert stability_warnings(scene_from_toml(_scene())) == []
    assert stability_warnings(scene_from_toml(_scene(law="harmonic", dt=0.5, rate=0.5))) == []
    (line,) = stability_warnings(scene_from_toml(_scene(dt=0.1)))
    assert "dynamics.dt = 0.1" in line and "0.05" in line
    (line,) = stability_warnings(scene_from_toml(_scene(rate=10.0)))
    assert "protocol[1]" in line and "use dt <= 0.002" in line


def test_every_example_scene_runs_without_a_trip(tmp_path):
    for path in sorted(Path(__file__).parent.parent.joinpath("scenes").glob("*.toml")):
        done = subprocess.run([sys.executable, "-m", "warpfoam", "run", str(path), "--out", str(tmp_path / path.stem),
                               "--quiet", "--device", "cpu"], capture_output=True, text=True)
        assert done.returncode == 0, (path, done.stderr)
        ours = [line for line in done.stderr.splitlines() if line.startswith(("warpfoam:", "warning:"))]
        assert ours == [], (path, done.stderr)


def test_a_blow_up_exits_3_with_its_cause_and_keeps_the_last_sound_state(tmp_path):
    scene = tmp_path / "boom.toml"
    scene.write_text(_scene(dt=0.1, relax=1500))
    done = subprocess.run([sys.executable, "-m", "warpfoam", "run", str(scene), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True)
    assert done.returncode == 3, done.stderr
    errors = [line for line in done.stderr.splitlines() if line.startswith("warpfoam: error:")]
    assert len(errors) == 1 and "Traceback" not in done.stderr
    assert "blow-up at step" in errors[0] and ("displacement" in errors[0] or "non-finite" in errors[0])
    assert "warpfoam: warning:" in done.stderr  # the scene's dt was past the stable range, and it said so
    step = int(errors[0].split("the state is kept at step ")[1].split()[0])
    with h5py.File(tmp_path / "out" / "boom.checkpoint.h5", "r") as f:
        assert int(f["state/steps_done"][()]) == step
        assert np.all(np.isfinite(f["state/positions"][()]))
    with h5py.File(tmp_path / "out" / "boom.h5md", "r") as f:
        assert int(f["observables/max_force/step"][-1]) <= step
        assert np.all(np.isfinite(f["observables/max_force/value"][()]))


def test_the_scenes_guard_section():
    from warpfoam.scene import engine_config, results_hash

    plain = scene_from_toml(_scene())
    assert engine_config(plain).guard == wf.GuardConfig()
    off = scene_from_toml(_scene() + "\n[guard]\nenabled = false\n")
    assert engine_config(off).guard.enabled is False
    custom = scene_from_toml(_scene() + "\n[guard]\nmax_overlap = 0.6\nmax_step_fraction = 0.5\n")
    assert engine_config(custom).guard == wf.GuardConfig(max_overlap=0.6, max_step_fraction=0.5)
    # the guard changes no result: the same run, whatever its limits
    assert results_hash(plain) == results_hash(off) == results_hash(custom)
    with pytest.raises(SceneError, match=r"guard.max_step_fraction: must be in \(0.0, 1.0\], got 2.0"):
        scene_from_toml(_scene() + "\n[guard]\nmax_step_fraction = 2.0\n")
    with pytest.raises(SceneError, match="guard.limit: unknown key"):
        scene_from_toml(_scene() + "\n[guard]\nlimit = 1\n")
