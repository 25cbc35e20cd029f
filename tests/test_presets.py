"""Accuracy presets (warpfoam.presets): what each sets, in EngineConfig and in
scenes, and that each runs."""

import numpy as np
import pytest

import warpfoam as wf
from warpfoam.presets import ACCURACY, PRESETS, engine_settings, preset
from warpfoam.scene import SceneError, results_hash, scene_from_toml

SHEAR = '[[protocol]]\nkind = "shear"\nshear_rate = {rate}\nstrain = 0.01\n'


def test_each_preset_s_settings_and_time_step():
    assert ACCURACY == ("quick", "production", "accurate", "reference")
    assert engine_settings("production", 0.1) == {"law": "approximate", "precision": "float32",
                                                   "integrator": "heun", "dt": 0.02}
    # the time step follows the rate as the reproduction's does: min(0.02, 0.01/rate)
    assert preset("production").dt(3.0) == pytest.approx(0.01 / 3.0)
    assert preset("production").dt(-3.0) == pytest.approx(0.01 / 3.0)
    assert preset("production").dt(0.0) == 0.02
    assert preset("quick").dt(1e-3) == pytest.approx(0.04)
    assert preset("reference").dt(10.0) == pytest.approx(0.25 * 0.001)
    assert engine_settings("reference")["law"] == "rigorous" and engine_settings("reference")["precision"] == "float64"
    assert engine_settings("accurate")["law"] == "rigorous" and engine_settings("accurate")["precision"] == "float32"
    with pytest.raises(ValueError, match="accuracy must be one of"):
        preset("fast")


def test_engine_config_from_a_preset_and_overrides():
    c = wf.EngineConfig.preset("accurate", shear_rate=3.0)
    assert isinstance(c.law, wf.RigorousLaw) and c.precision == "float32" and c.dt == pytest.approx(0.01 / 3.0)
    c = wf.EngineConfig.preset("quick", shear_rate=0.1, dt=0.01, device="cpu")
    assert c.dt == 0.01 and c.device == "cpu" and isinstance(c.law, wf.ApproximateLaw)
    with pytest.raises(ValueError, match="accuracy must be one of"):
        wf.EngineConfig.preset("best")


def test_a_scene_s_preset_fills_what_it_leaves_out():
    s = scene_from_toml('[run]\naccuracy = "reference"\n' + SHEAR.format(rate=3.0))
    assert (s.law.name, s.run.precision, s.dynamics.integrator) == ("rigorous", "float64", "heun")
    assert s.dynamics.dt == pytest.approx(0.25 * 0.01 / 3.0)
    # what the scene gives wins
    s = scene_from_toml('[run]\naccuracy = "reference"\nprecision = "float32"\n[law]\nname = "approximate"\n'
                        '[dynamics]\ndt = 0.005\nintegrator = "euler"\n' + SHEAR.format(rate=3.0))
    assert (s.law.name, s.run.precision, s.dynamics.integrator, s.dynamics.dt) == ("approximate", "float32", "euler",
                                                                                   0.005)
    # the largest rate of a flow curve sets Δt
    s = scene_from_toml('[run]\naccuracy = "production"\n[[protocol]]\nkind = "flow_curve"\n'
                        'shear_rates = [0.01, 1.0, 10.0]\nstrain = 0.01\n')
    assert s.dynamics.dt == pytest.approx(0.001)
    # the resolved scene reads back the same, and hashes as the same settings written out do
    again = scene_from_toml(s.to_toml())
    assert again.to_dict() == s.to_dict()
    explicit = scene_from_toml('[dynamics]\ndt = 0.001\n[[protocol]]\nkind = "flow_curve"\n'
                               'shear_rates = [0.01, 1.0, 10.0]\nstrain = 0.01\n')
    assert results_hash(explicit) == results_hash(s)
    with pytest.raises(SceneError, match="run.accuracy.*'quick', 'production', 'accurate', 'reference'"):
        scene_from_toml('[run]\naccuracy = "fast"\n' + SHEAR.format(rate=0.1))


@pytest.mark.parametrize("name", list(PRESETS))
def test_each_preset_runs(device, name):
    cfg = wf.EngineConfig.preset(name, shear_rate=1.0, device=device, observables=wf.ObservableSet(stress=True))
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=32, gas_fraction=0.85, distribution="narrow", seed=1,
                                                 shear_rate=1.0), cfg)
    wf.equilibrate(sim, tolerance=1e-2, max_steps=2000, check_every=10, time_step=0.1)
    sim.set_shear_rate(1.0)
    steps = int(round(0.05 / (1.0 * cfg.dt)))
    sim.step(steps)
    o = sim.observe()
    assert np.all(np.isfinite(o["stress"])) and o["strain"][0] == pytest.approx(steps * cfg.dt, rel=1e-6)
    assert sim.dtype.__name__ == cfg.precision
