"""Neighbour search against an O(N²) brute force, at the box's faces and
edges and at awkward offsets; the y boundary against the interior."""

import numpy as np
import pytest

import warpfoam as wf
from warpfoam.plan import Tuning
from warpfoam.box import np_le_min_image

import reference


def brute_force_pairs(positions, radii, box_length, offset, skin):
    pairs = set()
    n = len(positions)
    for i in range(n):
        d = np_le_min_image(positions[i] - positions, box_length, offset)
        dist = np.linalg.norm(d, axis=1)
        for j in np.nonzero(dist < radii[i] + radii + skin)[0]:
            if j != i:
                pairs.add((i, int(j)))
    return pairs


def engine_pairs(sim):
    lists, counts = sim.neighbour_list.partners_host()
    return {(i, int(j)) for i in range(sim.n_total) for j in lists[i, : counts[i]]}


def boundary_configuration(rng, box_length):
    """Bubbles at faces, edges, corners, exactly 0 and just below L."""
    below = np.nextafter(box_length, 0.0)
    special = [0.0, below, 0.5 * box_length, 1e-7, box_length - 1e-6]
    points = [[x, y, z] for x in special for y in special for z in special]
    points = np.array(points)
    # and random ones concentrated near faces
    extra = rng.uniform(0, box_length, size=(150, 3))
    extra[:50, 1] = rng.choice([rng.uniform(0, 1.0), rng.uniform(box_length - 1.0, box_length)], size=50)
    extra[50:100, 0] = rng.uniform(box_length - 1.5, box_length, size=50)
    return np.concatenate([points, extra])


@pytest.mark.parametrize("build,layout,subdivision", [
    ("grid", "rows", 1), ("all-pairs", "rows", 1), ("grid", "columns", 1), ("all-pairs", "columns", 1),
    # cells of a half and a third of a reach: a query spans up to 5 and 7 cells an axis
    ("grid", "rows", 2), ("grid", "columns", 3),
    # cell bins: the same queries, over the cells of fixed-capacity bins
    ("cells", "rows", 1), ("cells", "columns", 1), ("cells", "rows", 2), ("cells", "columns", 3)])
@pytest.mark.parametrize("offset_fraction", [0.0, 1.0 / 3.0, 0.5, "below"])
def test_neighbour_list_equals_brute_force(device, precision, rng, offset_fraction, build, layout, subdivision):
    box_length = 9.0
    positions = boundary_configuration(rng, box_length)
    radii = rng.uniform(0.4, 1.3, size=len(positions))
    if offset_fraction == "below":
        offset = float(np.nextafter(box_length, 0.0))
    else:
        offset = offset_fraction * box_length
    skin = 0.2
    sim = wf.Simulation(positions, radii, box_length,
                        wf.EngineConfig(precision=precision, device=device, skin=skin, list_build=build,
                                        list_layout=layout, tuning=Tuning(grid_subdivision=subdivision)),
                        strain=offset / box_length)
    engine_offset = float(sim.systems.offset.numpy()[0])
    sim.observe()
    stored = sim.positions_host()[0]
    # compare on the coordinates the engine holds (after its own wrapping)
    expected = brute_force_pairs(stored, radii, box_length, engine_offset, skin)
    found = engine_pairs(sim)
    if precision == "float64":
        assert found == expected
    else:
        # float32: pairs within rounding of the cut may differ, nothing else
        for i, j in found ^ expected:
            d = np.linalg.norm(np_le_min_image(stored[i] - stored[j], box_length, engine_offset))
            assert abs(d - (radii[i] + radii[j] + skin)) < 1e-4
    # the contact numbers follow from the same pairs, strict inequality
    contacts = brute_force_pairs(stored, radii, box_length, engine_offset, 0.0)
    n = np.zeros(len(positions), dtype=int)
    for i, _ in contacts:
        n[i] += 1
    if precision == "float64":
        np.testing.assert_array_equal(sim.contact_numbers()[0], n)


@pytest.mark.parametrize("build,subdivision", [("grid", 2), ("grid", 3), ("cells", 1), ("cells", 2), ("cells", 3)])
def test_grid_subdivision_gives_the_same_list(device, build, subdivision):
    # a system of 2048 sheared bubbles (4 cells a reach wide an axis): finer
    # cells, and the cell bins, find the hash grid's partners, stored in the same order
    def listed(build="grid", subdivision=1):
        cfg = wf.EngineConfig(device=device, precision="float64", dt=0.02, skin=0.3, list_build=build,
                              system_blocks=False, graph=False, tuning=Tuning(grid_subdivision=subdivision))
        sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=2048, gas_fraction=0.9, seed=5), cfg)
        sim.relax(20, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate(0.5)
        sim.step(30)
        sim.neighbour_list.build(sim.bubbles.positions, sim.bubbles.radii, sim.systems.box_length, sim.systems.offset, sim.systems.strain)
        return sim.neighbour_list

    coarse = listed()
    fine = listed(build, subdivision)
    assert fine.method == build
    assert coarse.dims >= 4 and fine.grid_dims == subdivision * coarse.dims == subdivision * fine.dims
    (a, na), (b, nb) = coarse.partners_host(), fine.partners_host()
    np.testing.assert_array_equal(na, nb)
    assert na.min() > 0
    for i in range(len(na)):
        assert np.array_equal(a[i, :na[i]], b[i, :nb[i]]), i


@pytest.mark.parametrize("build,layout", [("grid", "rows"), ("all-pairs", "columns"), ("cells", "columns")])
def test_list_grows_when_it_overflows(device, build, layout):
    # a dense cluster of tiny bubbles around big ones: more partners than the initial capacity
    rng = np.random.default_rng(5)
    positions = rng.uniform(4.0, 6.0, size=(200, 3))
    radii = np.full(200, 0.5)
    sim = wf.Simulation(positions, radii, 14.0, wf.EngineConfig(device=device, precision="float64", law="harmonic",
                                                                skin=0.0, list_build=build, list_layout=layout))
    nl = sim.neighbour_list
    if build == "cells":
        # bins of 2: ~7 bubbles a cell in the cluster outgrow them too
        import warp as wp
        nl.cell_bubbles = wp.zeros((nl.n_cells, 2), dtype=wp.int32, device=nl.device)
    sim.observe()
    assert nl.capacity > 32
    if build == "cells":
        assert nl.cell_bubbles.shape[1] == nl.cell_capacity > 2
    expected = brute_force_pairs(sim.positions_host()[0], radii, 14.0, 0.0, 0.0)
    assert engine_pairs(sim) == expected




@pytest.mark.parametrize("cpu_blocks", [False, True], ids=["one-lane", "32-lanes"])
def test_all_pairs_build_gives_the_grid_list_in_the_same_order(device, cpu_blocks):
    import subprocess
    import sys
    from pathlib import Path

    if device != "cpu" and cpu_blocks:
        pytest.skip("CPU blocks are a CPU setting")
    script = Path(__file__).parent / "scripts" / "all_pairs.py"
    done = subprocess.run([sys.executable, str(script), device, "blocks" if cpu_blocks else "one-lane"],
                          capture_output=True, text=True, timeout=3600)  # only a hung process: a loaded machine takes minutes
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert lines[-1] == "same"
    lanes = {int(line.split()[1]) for line in lines[:-1]}
    assert lanes == ({32} if cpu_blocks or device != "cpu" else {1})


def test_list_build_auto_and_bad_values():
    from types import SimpleNamespace

    from warpfoam.neighbours import ALL_PAIRS_AUTO_MAX_CELLS, list_build_method

    cpu, gpu = SimpleNamespace(is_cuda=False), SimpleNamespace(is_cuda=True)
    assert list_build_method(gpu, ALL_PAIRS_AUTO_MAX_CELLS) == "all-pairs"
    assert list_build_method(gpu, ALL_PAIRS_AUTO_MAX_CELLS + 1) == "grid"
    assert list_build_method(gpu, ALL_PAIRS_AUTO_MAX_CELLS + 1, device_decides=True) == "cells"
    assert list_build_method(cpu, 3) == "grid"
    assert list_build_method(cpu, 3, device_decides=True) == "cells"
    assert list_build_method(cpu, 3, "all-pairs") == "all-pairs"
    # the benchmark's N = 256 gets 3 cells an axis (all-pairs on a GPU), 1372 more
    for n, cells in ((256, 3), (1372, 5)):
        sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=0),
                                       wf.EngineConfig(device="cpu"))
        assert sim.neighbour_list.dims == cells, (n, sim.neighbour_list.dims)
    with pytest.raises(ValueError, match="list_build must be one of"):
        wf.EngineConfig(list_build="bins")
    with pytest.raises(ValueError, match="list_build must be one of"):
        list_build_method(cpu, 3, "brute")
    with pytest.raises(ValueError, match="list_layout must be 'auto' or one of"):
        wf.EngineConfig(list_layout="transposed")


def test_list_rebuilds_auto_and_bad_values():
    from types import SimpleNamespace

    from warpfoam.plan import GRAPH_AUTO_MAX, resolve_plan

    def decides(n_total, cuda=True, **engine):
        # the plan of one system of n_total bubbles at phi = 0.9 on a GPU (or the CPU) of no driver
        device = SimpleNamespace(is_cuda=cuda, is_cpu=not cuda, alias="cuda:0" if cuda else "cpu")
        box = (4.0 / 3.0 * np.pi * n_total / 0.9) ** (1.0 / 3.0)
        plan = resolve_plan(wf.EngineConfig(**engine), device, n_systems=1, n_per_system=n_total,
                            box_lengths=np.array([box]), radius_max=1.5)
        return plan.list_rebuilds == "device"

    # "auto": the device on a GPU above the host-decided graphs' range, with
    # graphs or without (a graph holds its builds in conditional nodes)
    assert decides(GRAPH_AUTO_MAX + 1)
    assert not decides(GRAPH_AUTO_MAX)
    assert not decides(GRAPH_AUTO_MAX + 1, cuda=False)
    assert decides(GRAPH_AUTO_MAX + 1, graph=True)
    assert decides(GRAPH_AUTO_MAX + 1, graph=False)
    assert not decides(GRAPH_AUTO_MAX + 1, skin=0.0)
    assert not decides(GRAPH_AUTO_MAX + 1, list_build="grid")
    assert decides(GRAPH_AUTO_MAX + 1, dissipative_stress="walk")
    assert decides(10, cuda=False, list_rebuilds="device")
    assert not decides(GRAPH_AUTO_MAX + 1, list_rebuilds="host")
    with pytest.raises(ValueError, match="list_rebuilds must be one of"):
        wf.EngineConfig(list_rebuilds="gpu")
    with pytest.raises(ValueError, match="needs skin > 0"):
        wf.EngineConfig(list_rebuilds="device", skin=0.0)
    with pytest.raises(ValueError, match="cannot skip a hash-grid build"):
        wf.EngineConfig(list_rebuilds="device", list_build="grid")
    with pytest.raises(ValueError, match="dissipative_stress must be one of"):
        wf.EngineConfig(list_rebuilds="device", dissipative_stress="fused")  # no longer a setting
    # a build the device cannot skip is refused where it is asked for
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=256, seed=1), wf.EngineConfig(device="cpu",
                                                                                           list_build="grid"))
    nl = sim.neighbour_list
    with pytest.raises(ValueError, match="cannot skip a 'grid' build"):
        nl.launch_build(sim.bubbles.positions, sim.bubbles.radii, sim.systems.box_length, sim.systems.offset, sim.systems.strain, guard=nl.building)


def test_list_layout_auto_is_columns_where_one_thread_walks_a_bubble(device):
    def layout(**engine):
        sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=1),
                                       wf.EngineConfig(device=device, **engine))
        return sim.neighbour_list.layout, sim.lanes

    # system blocks step a small system wherever they may run
    assert layout()[0] == "columns"
    # per-step kernels only: columns for one lane a bubble (the CPU), rows
    # for the many lanes of a small system on a GPU
    got, lanes = layout(system_blocks=False)
    assert got == ("columns" if lanes == 1 else "rows"), (got, lanes)
    assert layout(system_blocks=False, partner_lanes=1)[0] == "columns"
    assert layout(list_layout="rows")[0] == "rows"


@pytest.mark.parametrize("law", ["approximate", "harmonic"])
@pytest.mark.parametrize("offset", [0.0, 2.5, 5.0, 9.999])
def test_pair_across_y_boundary_equals_interior_pair(device, law, offset):
    # the same relative geometry, once in the interior and once straddling y = 0/L
    box_length = 10.0
    separation = np.array([0.7, 1.1, -0.4])
    interior = np.array([[4.0, 5.0, 5.0], [4.0, 5.0, 5.0] + separation])
    # bubble 1 sits just above y = L: its real position wraps to the bottom,
    # shifted in x by −offset (the image below)
    straddle = np.array([[4.0, 9.6, 5.0], [4.0, 9.6, 5.0] + separation])
    cfg = wf.EngineConfig(law=law, precision="float64", device=device)
    results = []
    for pos in (interior, straddle):
        sim = wf.Simulation(pos, [1.0, 0.9], box_length, cfg, shear_rate=0.3, strain=offset / box_length)
        obs = sim.observe()
        results.append((sim, obs))
    (a, oa), (b, ob) = results
    assert b.positions_host()[0][1][1] < 1.0, "bubble 1 must have been wrapped to the bottom"
    np.testing.assert_allclose(b.forces(), a.forces(), rtol=1e-12, atol=1e-14)
    for key in ("stress_contact", "stress_dissipative", "energy_per_bubble"):
        np.testing.assert_allclose(ob[key], oa[key], rtol=1e-12, atol=1e-15)
    # velocities differ only by the streaming flow at the wrapped height
    assert a.contact_numbers().tolist() == [[1, 1]] == b.contact_numbers().tolist()


def test_no_contacts_moves_with_the_flow(device, precision):
    # φ = 0.1 on a lattice: nothing touches
    positions, radii, box_length = wf.fcc_system(108, 0.1, "wide", 3)
    rate = 0.37
    sim = wf.Simulation(positions, radii, box_length, wf.EngineConfig(device=device, precision=precision),
                        shear_rate=rate, strain=0.3)
    obs = sim.observe()
    pos = sim.positions_host()[0]
    v = sim.velocities()[0]
    assert np.all(sim.contact_numbers() == 0)
    np.testing.assert_array_equal(v[:, 1:], 0.0)
    f32 = np.float32 if precision == "float32" else np.float64
    np.testing.assert_array_equal(v[:, 0], (f32(rate) * pos[:, 1].astype(f32)).astype(np.float64))
    assert np.all(obs["stress"] == 0.0)
    assert obs["energy_per_bubble"][0] == 0.0
    # and a step is exactly affine (no contacts form in one small step)
    sim.step(1)
    assert np.all(sim.contact_numbers() == 0)


def test_against_oracle_contacts(rng):
    # the oracle and the engine agree on contact numbers of a random packing
    positions, radii, box_length = __import__("conftest").random_packing(rng)
    sim = wf.Simulation(positions, radii, box_length, wf.EngineConfig(precision="float64"), strain=0.37)
    sim.observe()
    ref = reference.evaluate(sim.positions_host()[0], radii, box_length, float(sim.systems.offset64.numpy()[0]), 0.0)
    np.testing.assert_array_equal(sim.contact_numbers()[0], ref["contact_number"])


def test_wrap_shifts_x_only_with_a_y_crossing(device):
    # y just below L (where y/L may round to 1) and just above 0 or L:
    # x moves by −k·Δ exactly when y is wrapped by k boxes
    import warp as wp

    from warpfoam.box import box_funcs
    from warpfoam.device import vec3_type

    funcs = box_funcs(wp.float32)
    vec3 = vec3_type(wp.float32)

    @wp.kernel
    def wrap_all(p: wp.array(dtype=vec3), L: float, off: float, out: wp.array(dtype=vec3)):
        i = wp.tid()
        out[i] = funcs.le_wrap(p[i], L, off)

    L, off = np.float32(10.6), np.float32(3.3)
    ys = [np.nextafter(L, 0, dtype=np.float32) * f for f in (1.0,)]
    ys += [np.float32(L) - np.float32(k) * np.spacing(L) for k in range(0, 6)]
    ys += [np.float32(L) + np.float32(k) * np.spacing(L) for k in range(1, 4)]
    ys += [np.float32(-k) * np.spacing(np.float32(1.0)) for k in range(1, 4)] + [np.float32(0.0)]
    pts = np.array([[5.0, y, 5.0] for y in ys], dtype=np.float32)
    out = wp.zeros(len(pts), dtype=vec3, device=device)
    wp.launch(wrap_all, len(pts), [wp.array(pts, dtype=vec3, device=device), float(L), float(off)], [out],
              device=device)
    got = out.numpy()
    for p, q in zip(pts, got):
        assert 0.0 <= q[1] < L and 0.0 <= q[0] < L
        k = round((float(p[1]) - float(q[1])) / float(L))  # boxes crossed in y
        dx = (float(p[0]) - k * float(off) - float(q[0])) % float(L)
        assert min(dx, float(L) - dx) < 1e-4, (p, q, k)
