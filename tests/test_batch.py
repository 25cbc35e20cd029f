"""Batches (warpfoam/batch.py): several runs in one engine, each getting the
files and the results it gets alone — equilibrations that end at different
steps, systems at different shear rates stopping at their own strains, a
blow-up in one system, a batch killed and resumed — and the batch keys."""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import tomli_w

from warpfoam.batch import Batch, batch_key, join_states, slice_state
from warpfoam.h5md import element_lengths, read_provenance
from warpfoam.runner import Runner
from warpfoam.scene import scene_from_dict

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def scene(phi, seed, rate, *, distribution="wide", precision="float64", tolerance=0.4, strain=0.3, dt=0.02,
          n=108, device="cpu", checkpoint_every=100):
    return scene_from_dict({
        "system": {"n_bubbles": n, "gas_fraction": phi, "seed": seed, "distribution": distribution},
        "dynamics": {"dt": dt},
        "record": {"every": 10, "observables": ["stress", "energy", "contacts", "histogram"],
                   "checkpoint_every": checkpoint_every, "trajectory_every": 40},
        "run": {"device": device, "plot": False, "precision": precision,
                "output": f"r_{phi}_{seed}_{rate}.h5md"},
        "protocol": [{"kind": "equilibrate", "tolerance": tolerance, "max_steps": 400, "check_every": 50},
                     {"kind": "shear", "shear_rate": rate, "strain": strain, "warmup_strain": 0.05}],
    })


#: four systems: other gas fractions, seeds, a narrow distribution, and rates
#: a decade apart (each stops at its own strain); their equilibrations end at
#: different steps
MIXED = [dict(phi=0.85, seed=0, rate=0.05), dict(phi=0.9, seed=1, rate=0.05, distribution="narrow"),
         dict(phi=0.95, seed=2, rate=0.1), dict(phi=0.8, seed=3, rate=0.01)]


def make(spec, **kw):
    spec = dict(spec, **kw)
    return scene(spec.pop("phi"), spec.pop("seed"), spec.pop("rate"), **spec)


def datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        for name in element_lengths(f):
            for ds in ("step", "time", "value"):
                out[f"{name}/{ds}"] = f[name][ds][()]
        out["parameters"] = f["parameters/scene_toml"][()]
        out["events"] = [(e["kind"], e.get("step"), e.get("status"), e.get("steps")) for e in
                         read_provenance(f)["events"] if e["kind"] != "resume"]
    return out


def assert_same_results(path, reference, same_scene=True):
    """The same records, frames and events (and scene); every value the same
    to round-off (the physical time is summed over other chunks, to its last
    bits)."""
    got, want = datasets(path), datasets(reference)
    if not same_scene:  # the same but for its output's name
        del got["parameters"], want["parameters"]
    assert got.keys() == want.keys()
    for key, value in want.items():
        if key.endswith("/time"):
            np.testing.assert_allclose(got[key], value, rtol=1e-13, atol=0, err_msg=key)
        elif isinstance(value, np.ndarray) and value.dtype.kind == "f":
            assert got[key].shape == value.shape, key
            np.testing.assert_allclose(got[key], value, rtol=1e-12, atol=1e-13, err_msg=key)
        else:
            assert np.array_equal(got[key], value) if isinstance(value, np.ndarray) else got[key] == value, key


def run_alone(scenes, folder):
    for s in scenes:
        Runner(s, folder, quiet=True).run()


def test_one_system_state_survives_joining_and_slicing():
    from warpfoam.simulation import EngineConfig, Simulation, SystemSpec

    config = EngineConfig(dt=0.02, precision="float64", device="cpu")
    sims = [Simulation.from_specs(SystemSpec(n_bubbles=108, gas_fraction=phi, seed=s, shear_rate=g), config)
            for phi, s, g in ((0.85, 0, 0.1), (0.9, 1, 0.0), (0.95, 2, 0.3))]
    for k, sim in enumerate(sims):
        sim.relax(20 + k, time_step=0.02, max_displacement=0.05)  # other clocks, a relaxation window under way
        sim.step(3)
    states = [sim.checkpoint_state() for sim in sims]
    joined = join_states(states)
    assert joined["positions"].shape == (324, 3) and joined["n_systems"] == 3
    for b, state in enumerate(states):
        back = slice_state(joined, b, 108, steps_done=int(state["steps_done"]), time=float(state["time"]))
        assert back.keys() == state.keys()
        for key, value in state.items():
            assert np.array_equal(np.asarray(back[key]), np.asarray(value)), key


def test_a_batch_gives_each_run_the_files_it_gets_alone(tmp_path):
    scenes = [make(s) for s in MIXED]
    run_alone(scenes, tmp_path / "alone")
    batch = Batch([Runner(s, tmp_path / "batch", quiet=True, handle_signals=False) for s in scenes])
    outcomes = batch.run()
    assert all(err is None for _, err in outcomes), outcomes
    ends = set()
    for s in scenes:
        name = s.output_name()
        assert_same_results(tmp_path / "batch" / name, tmp_path / "alone" / name)
        ends.add([e for e in datasets(tmp_path / "alone" / name)["events"] if e[0] == "equilibrated"][0][3])
        with h5py.File(tmp_path / "batch" / (s.output_stem() + ".checkpoint.h5"), "r") as f:
            assert int(f["state/n_systems"][()]) == 1  # a checkpoint of its own, resumable alone
    # the equilibrations ended at different steps and the rates differ: the
    # batch split and joined its engine (more than the one it started with)
    assert len(ends) > 1 and batch.cohorts_built > 2


def test_a_run_that_blows_up_in_a_batch_stops_alone(tmp_path):
    specs = [dict(phi=0.85, seed=0, rate=0.05), dict(phi=1.6, seed=1, rate=0.05), dict(phi=0.9, seed=2, rate=0.05)]
    scenes = [make(s) for s in specs]
    alone = []
    for s in scenes:
        try:
            Runner(s, tmp_path / "alone", quiet=True).run()
            alone.append(None)
        except Exception as err:  # noqa: BLE001
            alone.append(err)
    assert [type(e).__name__ for e in alone] == ["NoneType", "BlownUp", "NoneType"]
    outcomes = Batch([Runner(s, tmp_path / "batch", quiet=True, handle_signals=False) for s in scenes]).run()
    assert [type(e).__name__ for _, e in outcomes] == ["NoneType", "BlownUp", "NoneType"]
    # the same message: its step, system 0 and bubble in its own numbering
    assert str(outcomes[1][1]).replace("/batch/", "/alone/") == str(alone[1])
    for s in scenes:
        assert_same_results(tmp_path / "batch" / s.output_name(), tmp_path / "alone" / s.output_name())


def test_batch_keys_group_what_can_share_an_engine():
    base = scene(0.9, 0, 0.1)
    same_system_change = [scene(0.6, 5, 0.1), scene(0.9, 0, 0.1, distribution="narrow")]
    for other in same_system_change:
        assert batch_key(other, "rate") == batch_key(base, "rate")
        assert batch_key(other, "mixed") == batch_key(base, "mixed")
    other_rate = scene(0.9, 0, 0.01)
    assert batch_key(other_rate, "rate") != batch_key(base, "rate")
    assert batch_key(other_rate, "mixed") == batch_key(base, "mixed")
    for other in (scene(0.9, 0, 0.1, dt=0.01), scene(0.9, 0, 0.1, n=256), scene(0.9, 0, 0.1, precision="float32")):
        assert batch_key(other, "mixed") != batch_key(base, "mixed")
    with pytest.raises(ValueError, match="batch_by must be one of rate, mixed"):
        batch_key(base, "phi")


def test_a_batch_of_different_engines_is_refused(tmp_path):
    runners = [Runner(scene(0.9, 0, 0.1), tmp_path, quiet=True, handle_signals=False),
               Runner(scene(0.85, 1, 0.1, dt=0.01), tmp_path, quiet=True, handle_signals=False)]
    with pytest.raises(ValueError, match="engine set-up differs"):
        Batch(runners).run()


BATCH_SCRIPT = """
import sys
from warpfoam.study import run_batch_task
print(run_batch_task(sys.argv[1:]), flush=True)
"""


def test_a_killed_batch_resumes_each_run_from_its_checkpoint(tmp_path):
    from warpfoam.study import CHECKPOINT_FILE, RUN_FILE, SCENE_FILE, run_batch_task

    scenes = [make(s, strain=0.6) for s in MIXED]
    run_alone(scenes, tmp_path / "alone")
    dirs = []
    for i, s in enumerate(scenes):
        d = tmp_path / "batch" / f"run{i}"
        d.mkdir(parents=True)
        # a study's run folder: scene.toml, run.h5md, run.checkpoint.h5
        data = s.to_dict()
        data["run"]["output"] = RUN_FILE
        (d / SCENE_FILE).write_text(tomli_w.dumps(data))
        dirs.append(str(d))
    proc = subprocess.Popen([sys.executable, "-c", BATCH_SCRIPT, *dirs], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    # killed once every run has a checkpoint past its equilibration
    while time.monotonic() < deadline and proc.poll() is None:
        seen = []
        for d in dirs:
            try:
                with h5py.File(os.path.join(d, CHECKPOINT_FILE), "r") as f:
                    seen.append(int(f.attrs["segment"]) >= 1)
            except (OSError, KeyError):
                seen.append(False)
        if all(seen):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the batch finished before it could be killed: lengthen the runs"
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    results = run_batch_task(dirs)
    assert [r["state"] for r in results] == ["done"] * 4, results
    for d, s in zip(dirs, scenes):
        assert_same_results(os.path.join(d, RUN_FILE), tmp_path / "alone" / s.output_name(), same_scene=False)
        with h5py.File(os.path.join(d, RUN_FILE), "r") as f:
            kinds = [e["kind"] for e in read_provenance(f)["events"]]
        assert kinds.count("resume") == 1 and kinds[-1] == "finished", kinds
    # done is done: nothing run again
    again = run_batch_task(dirs)
    assert all(r["state"] == "done" and r.get("already") for r in again)
