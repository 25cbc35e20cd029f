"""The execution plan (warpfoam/plan.py): every "auto" decided in one place,
as documented, followed by the engine, printed and saved."""

import subprocess
import sys
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

import warpfoam as wf
from warpfoam.construction import fcc_system
from warpfoam.plan import ExecutionPlan, Tuning, resolve_plan


def fake_device(cuda):
    # a GPU needs no driver to be planned for: the plan reads what kind of device it is
    return SimpleNamespace(is_cuda=cuda, is_cpu=not cuda, alias="cuda:0" if cuda else "cpu")


def plan_for(n_bubbles, n_systems=1, cuda=True, **engine):
    _, radii, box_length = fcc_system(n_bubbles, 0.9, "wide", 0)
    return resolve_plan(wf.EngineConfig(**engine), fake_device(cuda), n_systems=n_systems, n_per_system=n_bubbles,
                        box_lengths=np.full(n_systems, box_length), radius_max=float(radii.max()))


def test_the_gpu_defaults_at_the_three_benchmark_sizes():
    # N = 256, one system: 32 lanes a bubble in the per-step kernels, system
    # blocks (one thread a bubble) with packed points and the all-pairs build
    # inside the blocks; the host decides; graphs
    small = plan_for(256)
    assert (small.lanes, small.sum_block, small.fast_math, small.skin) == (32, 0, True, 0.3)
    assert (small.list_build, small.list_layout, small.list_rebuilds) == ("all-pairs", "columns", "host")
    assert small.system_blocks and small.block_rebuilds and small.graphs and small.packed_blocks
    assert not small.packed_steps and not small.fold_heun and small.sort_interval == 0
    # 512 systems of 256: one lane a bubble (131072 in all), warp sums in
    # blocks of 128; system blocks still; the device decides the rebuilds
    batch = plan_for(256, 512)
    assert (batch.lanes, batch.sum_block, batch.skin) == (1, 128, 0.3)
    assert (batch.list_build, batch.list_rebuilds) == ("all-pairs", "device")
    assert batch.system_blocks and batch.graphs and batch.fold_heun and not batch.packed_steps
    # N = 702464: no system blocks; the per-step kernels step with the
    # device's decisions: the longer skin, cell bins, the folded Heun step
    # over packed points, conditional builds in graphs, a sort every 1000 steps
    large = plan_for(702464)
    assert (large.lanes, large.sum_block, large.skin) == (1, 128, 0.45)
    assert (large.list_build, large.list_layout, large.list_rebuilds) == ("cells", "columns", "device")
    assert not large.system_blocks and not large.block_rebuilds and not large.packed_blocks
    assert large.packed_steps and large.fold_heun and large.graphs and large.sort_interval == 1000


def test_the_cpu_defaults_and_what_a_config_fixes():
    cpu = plan_for(256, cuda=False)
    assert (cpu.lanes, cpu.sum_block, cpu.fast_math, cpu.skin, cpu.list_build) == (1, 0, False, 0.3, "grid")
    assert cpu.system_blocks and cpu.graphs and not cpu.block_rebuilds and cpu.list_rebuilds == "host"
    assert not (cpu.packed_steps or cpu.packed_blocks or cpu.fold_heun)
    # skin 0 is the plain path: no graphs, no system blocks
    plain = plan_for(256, skin=0.0, graph=True)
    assert plain.skin == 0.0 and not plain.graphs and not plain.system_blocks
    # what a config names is what the plan holds
    fixed = plan_for(702464, skin=0.2, list_build="grid", graph=False, sort_interval=7, partner_lanes=4,
                     fast_math=False, block_sums=False)
    assert (fixed.skin, fixed.list_build, fixed.list_rebuilds, fixed.graphs) == (0.2, "grid", "host", False)
    assert (fixed.sort_interval, fixed.lanes, fixed.fast_math, fixed.sum_block) == (7, 4, False, 0)
    assert fixed.list_layout == "rows"  # several lanes read a bubble's row together
    # a choice of Tuning changes the decisions that rest on it
    assert not plan_for(702464, tuning=Tuning(fold_heun=False)).packed_steps
    assert plan_for(702464, tuning=Tuning(device_rebuilds=False)).list_rebuilds == "host"
    assert plan_for(256, 512, tuning=Tuning(sum_block_threads=64)).sum_block == 64


def test_the_engine_follows_its_plan(device):
    spec = wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=2)
    for engine in ({}, dict(skin=0.0), dict(list_rebuilds="device", system_blocks=False, skin=0.4)):
        sim = wf.Simulation.from_specs([spec, spec], wf.EngineConfig(device=device, **engine))
        plan = sim.plan
        assert isinstance(plan, ExecutionPlan) and (plan.n_systems, plan.n_per_system) == (2, 108)
        assert (sim.lanes, sim.sum_block, sim.fast_math, sim.skin) == (plan.lanes, plan.sum_block,
                                                                       plan.fast_math, plan.skin)
        nl = sim.neighbour_list
        assert (nl.method, nl.layout, nl.skin) == (plan.list_build, plan.list_layout, plan.skin)
        assert sim.device_rebuilds == (plan.list_rebuilds == "device")
        assert (sim.block_rebuilds, sim.sort_interval) == (plan.block_rebuilds, plan.sort_interval)
        # every field in its table, one line each
        lines = plan.table().splitlines()
        assert len(lines) == len(plan.to_dict()) and all(line.split()[0] in plan.to_dict() for line in lines)


def test_bad_tuning_is_refused_by_name():
    with pytest.raises(ValueError, match="tuning fold_heun must be True or False"):
        Tuning(fold_heun=1)
    with pytest.raises(ValueError, match="sum_block_threads must be 64, 128 or 256"):
        Tuning(sum_block_threads=100)
    with pytest.raises(ValueError, match="grid_subdivision must be an integer >= 1"):
        Tuning(grid_subdivision=0)
    with pytest.raises(ValueError, match="tuning must be a warpfoam.plan.Tuning"):
        wf.EngineConfig(tuning={"fold_heun": False})


SCENE = """
[system]
n_bubbles = 108
gas_fraction = 0.9
seed = 1

[run]
device = "cpu"
plot = false
output = "out.h5md"

[record]
every = 10

[[protocol]]
kind = "shear"
shear_rate = 0.1
strain = 0.01
"""


def test_the_plan_is_printed_and_saved_in_the_output(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE)
    out = tmp_path / "out"
    shown = subprocess.run([sys.executable, "-m", "warpfoam", "run", str(scene), "--out", str(out), "--plan"],
                           capture_output=True, text=True)
    assert shown.returncode == 0, shown.stderr
    table = dict(line.split(None, 1) for line in shown.stdout.splitlines())
    assert table["n_per_system"] == "108" and table["list_build"] == "grid" and table["skin"] == "0.3"
    assert not out.exists()  # --plan runs nothing and writes nothing
    done = subprocess.run([sys.executable, "-m", "warpfoam", "run", str(scene), "--out", str(out), "--quiet"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    with h5py.File(out / "out.h5md", "r") as f:
        saved = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f["parameters/engine"].attrs.items()}
    assert set(saved) == set(table)
    for key, value in table.items():
        assert str(saved[key]) == value.strip(), key
    info = subprocess.run([sys.executable, "-m", "warpfoam", "info", str(out / "out.h5md")], capture_output=True,
                          text=True)
    assert info.returncode == 0, info.stderr
    engine = [line for line in info.stdout.splitlines() if line.startswith("engine: ")]
    assert engine == [f"engine: device cpu, precision float32, lanes 1, skin 0.3, list_build grid, list_rebuilds host, "
                      f"system_blocks {table['system_blocks'].strip()}, graphs {table['graphs'].strip()}"]


@pytest.mark.parametrize("engine", [dict(system_blocks=True), dict(system_blocks=False, graph=True)],
                         ids=["system-blocks", "graphs"])
def test_profiling_times_the_engine_that_runs(device, engine):
    # a profiled run makes the steps its plan says (system blocks, replayed
    # graphs), the same steps as without the profiler, and charges them to
    # the phase of the launches that made them
    from warpfoam.profiling import Profiler

    spec = wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=4)
    runs = []
    for profiled in (False, True):
        sim = wf.Simulation.from_specs(spec, wf.EngineConfig(device=device, dt=0.02, skin=0.3, **engine))
        sim.relax(20, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate(0.5)
        sim.profiler = Profiler(sim.device) if profiled else None
        sim.launch_counts.clear()
        sim.step(40)
        runs.append(sim)
    plain, profiled = runs
    seconds = profiled.profiler.seconds
    if engine["system_blocks"]:
        assert profiled.launch_counts["heun_system_blocks"] == plain.launch_counts["heun_system_blocks"] > 0
        assert seconds["system blocks"] > 0 and seconds["graph replays"] == 0
    else:
        assert profiled.launch_counts["heun_system_blocks"] == 0 and seconds["graph replays"] > 0
        assert seconds["forces"] < seconds["graph replays"]  # the eager steps, if any, are the few at expiries
    tol = 0.0 if device == "cpu" else 1e-6
    np.testing.assert_allclose(profiled.positions_host(), plain.positions_host(), rtol=0, atol=tol)
    # the table prints each phase's seconds: the phase that made the steps is not zero there
    rows = {line[:14].strip(): line[14:].split() for line in profiled.profiler.table(40 * 108).splitlines()}
    phase = "system blocks" if engine["system_blocks"] else "graph replays"
    assert float(rows[phase][0]) == pytest.approx(seconds[phase], abs=1e-3) and float(rows[phase][1]) > 0


def test_the_plan_of_a_scene_the_engine_would_refuse_is_refused_likewise(tmp_path):
    scene = tmp_path / "tiny.toml"
    scene.write_text(SCENE.replace("n_bubbles = 108", "n_bubbles = 4"))
    shown = subprocess.run([sys.executable, "-m", "warpfoam", "run", str(scene), "--plan"], capture_output=True,
                           text=True)
    assert shown.returncode == 2 and not shown.stdout
    assert "box_length of system 0 is" in shown.stderr and "minimum image needs L > 2(2 R_max + skin)" in shown.stderr


def test_observation_costs_time_each_observable_and_change_nothing():
    import re

    from warpfoam.profiling import EXTRAS, Profiler, observation_costs

    sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=108, seed=3)], wf.EngineConfig(device="cpu"))
    sim.relax(20, time_step=0.05, max_displacement=0.05)
    sim.profiler = profiler = Profiler(sim.device)
    before, steps = sim.positions_engine(), sim.steps_done
    wanted = wf.ObservableSet(stress=True, energy=False, histogram=False)
    table = observation_costs(sim, wanted, repeats=3)
    rows = {m.group(1).strip(): float(m.group(2)) for m in re.finditer(r"^(\D+?)\s+([\d.]+)", table, flags=re.M)}
    expected = {"the scene set", "the scene set again", "without stress", "with energy", "with histogram",
                "with dissipation", "without max_force"}
    assert expected <= set(rows) and len(EXTRAS) == 5 and all(v > 0 for v in rows.values())
    # timing observations advance nothing and are not charged to the run's profile
    np.testing.assert_array_equal(sim.positions_engine(), before)
    assert sim.steps_done == steps and sim.profiler is profiler and profiler.seconds["forces"] == 0.0
