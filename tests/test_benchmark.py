"""The benchmark keeps working (smoke mode) and compares like with like."""

import json
import subprocess
import sys

import numpy as np

import warpfoam as wf
from warpfoam.benchmark import numpy_step


def test_numpy_step_is_the_engines_step(rng):
    # the NumPy/SciPy step the benchmark times is the same step as the engine's
    specs = wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, seed=4)
    sim = wf.Simulation.from_specs(specs, wf.EngineConfig(device="cpu", precision="float64", dt=0.02, graph=False))
    sim.relax(200, time_step=0.05, max_displacement=0.02)
    sim.set_shear_rate(0.01)
    sim.step(37)  # a non-trivial offset
    state = sim.state()
    pos, strain, stress = numpy_step(state["positions"][0], state["radii"][0], state["box_length"][0],
                                     state["strain"][0], shear_rate=0.01, dt=0.02)
    obs = sim.observe(wf.ObservableSet(stress=True, energy=False, contacts=False, max_force=False))
    np.testing.assert_allclose(stress, obs["stress"][0], rtol=1e-10, atol=1e-14)
    sim.step(1)
    np.testing.assert_allclose(pos, sim.positions_host()[0], rtol=0, atol=1e-10)
    assert strain == sim.systems.strain.numpy()[0]


def test_smoke_mode_runs_and_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "scripts/bench.py", "--smoke", "--devices", "cpu", "--json", str(out)],
                          capture_output=True, text=True, cwd=__import__("os").path.dirname(__file__) + "/..")
    assert proc.returncode == 0, proc.stderr
    assert "bubble-st/s" in proc.stdout and "speed-up over NumPy/SciPy" in proc.stdout
    data = json.loads(out.read_text())
    assert data["meta"]["step"]["phi"] == 0.9
    rows = data["rows"]
    assert {r["device"] for r in rows} >= {"cpu", "numpy/scipy (cpu, float64)"}
    assert all(r["bubble_steps_per_s"] > 0 for r in rows)


def test_smoke_mode_with_a_shuffled_start_sorts_it(tmp_path):
    # the sorting benchmark's own flags: a shuffled start, sorted every 2 steps
    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "scripts/bench.py", "--smoke", "--devices", "cpu", "--no-numpy",
                           "--shuffled", "--sort", "2", "--json", str(out)],
                          capture_output=True, text=True, cwd=__import__("os").path.dirname(__file__) + "/..")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["meta"]["start"] == {"shuffled": True} and data["meta"]["variant"]["sort_interval"] == 2
    rows = data["rows"]
    assert rows and all(r["shuffled"] and r["sorts"] >= 2 for r in rows)
