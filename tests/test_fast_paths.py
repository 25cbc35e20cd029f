"""The optimised paths (Verlet list with skin, graph replay, batching) give the
trajectories of the plain path (list rebuilt at every evaluation, every
kernel launched from Python).
Engines here run with ``guard=False``: the states are random packings
whose first steps move bubbles further than the blow-up guard allows, and
what is compared is arithmetic. That the guard changes no result, on every
path, is tested in test_guard.py.
"""

import numpy as np
import pytest

import warpfoam as wf

PLAIN = dict(skin=0.0, graph=False)


def sheared(device, precision, *, steps=300, rate=1.0, n=108, specs=None, law="approximate", integrator="heun",
            **engine):
    cfg = wf.EngineConfig(guard=False, device=device, precision=precision, dt=0.02, law=law, integrator=integrator, **engine)
    specs = specs or [wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=3)]
    sim = wf.Simulation.from_specs(specs, cfg)
    sim.relax(150, time_step=0.05, max_displacement=0.02)
    sim.set_shear_rate(rate)
    sim.step(steps)
    return sim


_PLAIN_RUNS = {}


def plain_sheared(device, law, integrator):
    """(strain, positions, observe()) of the plain path's run of
    test_fast_path_equals_plain_path_float64, made once a process: it is
    the reference of every fast path there."""
    key = (device, law, integrator)
    if key not in _PLAIN_RUNS:
        sim = sheared(device, "float64", law=law, integrator=integrator, **PLAIN)
        _PLAIN_RUNS[key] = (float(sim.systems.strain.numpy()[0]), sim.positions_host().copy(),
                            {k: np.array(v, copy=True) for k, v in sim.observe().items()})
    return _PLAIN_RUNS[key]


@pytest.mark.parametrize("law", ["approximate", "harmonic"])
@pytest.mark.parametrize("integrator", ["heun", "euler"])
@pytest.mark.parametrize("fast", [dict(skin=0.3, graph=False, system_blocks=False),
                                  dict(skin=0.3, graph=True, system_blocks=False),
                                  dict(skin=0.05, graph=True, system_blocks=False),
                                  dict(skin=1.0, graph=True, system_blocks=False),
                                  dict(skin=0.3, system_blocks=True, packed_gathers=False, block_rebuilds=False),
                                  dict(skin=0.05, system_blocks=True, packed_gathers=False, block_rebuilds=False),
                                  dict(skin=0.3, graph=True, system_blocks=False, list_layout="columns"),
                                  dict(skin=0.05, system_blocks=True, list_layout="columns", packed_gathers=False,
                                       block_rebuilds=False),
                                  dict(skin=0.05, system_blocks=True, packed_gathers=True, block_rebuilds=False),
                                  dict(skin=0.05, system_blocks=True, block_rebuilds=True),
                                  dict(skin=0.3, system_blocks=True, block_rebuilds=True, list_layout="rows"),
                                  dict(skin=0.05, graph=True, system_blocks=False, packed_gathers=True),
                                  dict(skin=0.3, graph=False, system_blocks=False, packed_gathers=True,
                                       list_layout="columns"),
                                  dict(skin=0.3, graph=False, system_blocks=False, list_rebuilds="device"),
                                  dict(skin=0.05, graph=True, system_blocks=False, list_rebuilds="device",
                                       list_layout="columns"),
                                  dict(skin=0.3, graph=True, system_blocks=False, list_build="cells")],
                         ids=["verlet", "verlet+graph", "thin-skin+graph", "wide-skin+graph", "system-blocks",
                              "thin-skin+system-blocks", "columns+graph", "columns+thin-skin+system-blocks",
                              "packed+thin-skin+system-blocks", "thin-skin+system-blocks+rebuilds",
                              "rows+system-blocks+rebuilds", "packed+thin-skin+graph", "packed+columns",
                              "device-rebuilds", "device-rebuilds+thin-skin+graph", "cells+graph"])
def test_fast_path_equals_plain_path_float64(device, law, integrator, fast):
    # γ̇ = 1 for 300 steps of 0.02: strain 6, so the offset wraps six times and
    # the list is rebuilt many times
    strain, positions, a = plain_sheared(device, law, integrator)
    quick = sheared(device, "float64", law=law, integrator=integrator, **fast)
    assert strain == pytest.approx(6.0)
    # sums run over contacts in ascending partner order either way, so the
    # trajectories agree to the last bit on the CPU and to round-off on a GPU
    tol = 0.0 if device == "cpu" else 1e-9
    np.testing.assert_allclose(quick.positions_host(), positions, rtol=0, atol=tol)
    b = quick.observe()
    for key in ("stress", "energy_per_bubble", "mean_contacts"):
        # on a GPU the float64 atomics of the per-system sums add ~10^3 parts
        # in no fixed order: a rounding of ~10^3 · 2^-52 of the largest part,
        # which a small component feels relative to the largest one
        atol = 1e-14 if device == "cpu" else 1e-11 * float(np.abs(a[key]).max())
        np.testing.assert_allclose(b[key], a[key], rtol=1e-12, atol=atol)


@pytest.mark.parametrize("integrator", ["heun", "euler"])
@pytest.mark.parametrize("skin,graph,blocks", [(0.05, False, False), (0.3, False, False), (0.05, True, False),
                                               (0.3, True, False), (0.05, False, True), (0.3, False, True)])
def test_no_contact_is_ever_missed_under_violent_motion(device, integrator, skin, graph, blocks):
    # a barely relaxed packing sheared hard with a large step: bubbles move
    # far per step; after every step the engine's contacts must be all of them
    from warpfoam.plot import contact_numbers_of

    cfg = wf.EngineConfig(guard=False, device=device, precision="float64", dt=0.05, skin=skin, graph=graph, integrator=integrator,
                          system_blocks=blocks)
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=108, gas_fraction=0.95, seed=8), cfg)
    sim.relax(20, time_step=0.05, max_displacement=0.05)
    sim.set_shear_rate(4.0)
    radii = sim.state()["radii"][0]
    for _ in range(60):
        sim.step(1)
        pos = sim.positions_host()[0]
        offset = float(sim.systems.offset64.numpy()[0])
        # the list as it stands must hold every pair in contact now
        nl = sim.neighbour_list
        lists, counts = nl.partners_host()
        listed = [set(lists[i, : counts[i]]) for i in range(108)]
        expected = contact_numbers_of(pos, radii, sim.box_length_host[0], offset)
        from warpfoam.box import np_le_min_image

        for i in range(108):
            d = np.linalg.norm(np_le_min_image(pos[i] - pos, sim.box_length_host[0], offset), axis=1)
            touching = set(np.nonzero((d < radii[i] + radii) & (np.arange(108) != i))[0])
            if int(nl.rebuild.numpy()[0]) == 0:  # a list not flagged as expired must be complete
                assert touching <= listed[i], (i, touching - listed[i])
        assert expected.sum() > 0


@pytest.mark.parametrize("graph", [False, True])
@pytest.mark.parametrize("packed", [False, True])
def test_walks_that_integrate_and_visit_the_contacts_alone_give_the_same_steps(device, graph, packed):
    # Heun's predictor and corrector inside the force walks (fold_heun),
    # force walks over the count walk's contact masks (contact_masks), the
    # dissipative stress's moments from the count walk (moments_in_count)
    # and a walk compiled without the energy where only the stress is
    # wanted, against the separate integration kernels and walks over every
    # list entry: the same steps and sums, bit for bit on the CPU. A wide
    # distribution and a wide skin give bubbles of more than 32 list entries
    # (past the mask); the device decides the rebuilds (the fold's
    # condition), in graphs with conditional build nodes on a GPU.
    from warpfoam import forces
    from warpfoam.plan import Tuning

    wanted = wf.ObservableSet(stress=True, energy=True, contacts=True, max_force=True)
    stress_only = wf.ObservableSet(stress=True, energy=False, contacts=False, max_force=False)
    runs = {}
    for new in (False, True):
        tuning = Tuning(fold_heun=new, contact_masks=new, moments_in_count=new)
        cfg = wf.EngineConfig(guard=False, device=device, precision="float64", dt=0.02, skin=1.2, graph=graph,
                              system_blocks=False, partner_lanes=1, packed_gathers=packed, list_rebuilds="device",
                              tuning=tuning)
        sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=500, gas_fraction=0.9, seed=8, distribution="wide")],
                                       cfg)
        sim.relax(60, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate(0.7)
        sim.launch_counts.clear()
        sim.step(20)  # no sums wanted: the bare walks (at t too)
        sim.step(10, reduce=stress_only)
        moments = sim.bubbles.moment_d.numpy().copy()
        stress_steps = sim.reduced(stress_only)["stress"]
        sim.step(20, reduce=wanted)
        runs[new] = (sim, sim.reduced(wanted), sim.observe(wanted), stress_steps, moments)
    (old, old_steps, old_now, old_stress, old_moments), (new, new_steps, new_now, new_stress, new_moments) = (
        runs[False], runs[True])
    # the count walk gave the moments on the new path alone
    assert not np.any(old_moments) and np.all(np.isfinite(new_moments)) and np.any(new_moments)
    assert int(new.neighbour_list.neighbour_count.numpy().max()) > forces.MASK_BITS
    counts = new.launch_counts
    assert counts["heun_predict"] == counts["heun_correct"] == 0, counts
    assert min(counts["pair_forces_bare_correct_masked"], counts["pair_forces_bare_predict_masked"],
               counts["pair_forces_dissipative_predict_masked_moments"], counts["count_contacts_moments"],
               counts["pair_forces_dissipative_predict_masked_moments_without_energy"]) > 0, counts
    assert old.launch_counts["heun_correct"] > 0 and old.neighbour_list.builds == new.neighbour_list.builds
    exact = device == "cpu"
    for a, b in ((old.positions_host(), new.positions_host()), (old.velocities(), new.velocities()),
                 (old_steps["stress"], new_steps["stress"]), (old_now["stress"], new_now["stress"]),
                 (old_stress, new_stress),
                 (old_now["energy_per_bubble"], new_now["energy_per_bubble"]),
                 (old_now["mean_contacts"], new_now["mean_contacts"])):
        if exact:
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


def test_verlet_list_is_rebuilt_when_needed_and_not_more(device):
    plain = sheared(device, "float64", steps=200, **PLAIN)
    quick = sheared(device, "float64", steps=200, skin=0.3, graph=False, system_blocks=False)
    # plain: two builds per Heun step; Verlet: far fewer, but more than one
    assert plain.neighbour_list.builds >= 400
    assert 2 < quick.neighbour_list.builds < plain.neighbour_list.builds / 4


def test_fast_path_float32_stays_close(device):
    plain = sheared(device, "float32", steps=100, rate=0.1, **PLAIN)
    quick = sheared(device, "float32", steps=100, rate=0.1, skin=0.3, graph=True)
    np.testing.assert_allclose(quick.positions_host(), plain.positions_host(), rtol=0, atol=1e-4)


CHUNKED = [dict(graph=True, system_blocks=False), dict(system_blocks=True),
           dict(graph=False, system_blocks=False, list_rebuilds="device"),
           dict(graph=True, system_blocks=False, list_rebuilds="device")]
CHUNKED_IDS = ["graph", "system-blocks", "device-rebuilds", "device-rebuilds+graph"]


@pytest.mark.parametrize("path", CHUNKED, ids=CHUNKED_IDS)
def test_batched_fast_path_equals_single_plain(device, path):
    specs = [wf.SystemSpec(n_bubbles=108, gas_fraction=phi, seed=s, distribution=d)
             for phi, s, d in ((0.85, 1, "wide"), (0.95, 2, "narrow"), (0.8, 3, "wide"))]
    cfg_fast = wf.EngineConfig(guard=False, device=device, precision="float64", dt=0.02, skin=0.3, **path)
    # relaxed first: sheared straight from the lattice, the loosest system
    # amplifies a rounding of 1e-14 to O(1) within 30 steps (measured on the
    # CPU and an H200, scripts/dev/gpu_batch_check.py), which a GPU's fused
    # multiply-adds would then show as a difference of paths
    batch = wf.Simulation.from_specs(specs, cfg_fast)
    batch.relax(100, time_step=0.05, max_displacement=0.02)
    batch.set_shear_rate([0.5, 0.05, 2.0])
    batch.step(100)
    for b, spec in enumerate(specs):
        single = wf.Simulation.from_specs(spec, wf.EngineConfig(guard=False, device=device, precision="float64", dt=0.02, **PLAIN))
        single.relax(100, time_step=0.05, max_displacement=0.02)
        single.set_shear_rate([0.5, 0.05, 2.0][b])
        single.step(100)
        np.testing.assert_allclose(batch.positions_host()[b], single.positions_host()[0], rtol=0,
                                   atol=0.0 if device == "cpu" else 1e-9)


@pytest.mark.parametrize("law", ["approximate", "harmonic"])
def test_system_blocks_progress_per_system_and_cover_uncovered_steps(device, law):
    # a skin so thin that the lists of fast-sheared systems expire at the
    # predicted point of the first step after every build (evaluated there
    # over every partner), while a slowly sheared one's do not; each system
    # goes at its own pace, and every system ends where the plain path puts it
    specs = [wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=s) for s in (8, 9, 10)]
    rates = [0.5, 0.01, 1.0]

    def run(**engine):
        cfg = wf.EngineConfig(guard=False, device=device, precision="float64", dt=0.02, law=law, **engine)
        sim = wf.Simulation.from_specs(specs, cfg)
        sim.relax(150, time_step=0.05, max_displacement=0.02)
        sim.launch_counts.clear()
        sim.builds_before = sim.neighbour_list.builds
        sim.set_shear_rate(rates)
        sim.step(25)
        sim.step(15)
        return sim

    plain = run(**PLAIN)
    assert np.abs(plain.forces()).max() < 50  # a physical state, not a blown-up one
    for rebuilds in (False, True):
        blocks = run(skin=0.01, system_blocks=True, block_rebuilds=rebuilds)
        covered = blocks.flags.every_partner_steps.numpy()
        assert covered[0] > 10 and covered[2] > 10 and covered[1] < covered[0]
        # rebuilt inside the blocks: one launch per call of step(), and the
        # host builds only before each
        launches = blocks.launch_counts["heun_system_blocks"]
        assert launches == 2 if rebuilds else launches > 2, launches
        if rebuilds:
            assert blocks.launch_counts["build_list"] <= 2 < blocks.neighbour_list.builds - blocks.builds_before
        np.testing.assert_allclose(blocks.positions_host(), plain.positions_host(), rtol=0,
                                   atol=0.0 if device == "cpu" else 1e-9)
        np.testing.assert_array_equal(blocks.systems.strain.numpy(), plain.systems.strain.numpy())


def test_system_blocks_grow_a_list_that_overflows_inside_a_block(device):
    # rebuilt inside system blocks with too small a capacity: the block stops
    # there, the host grows the list, and the run goes on exactly
    def run(**engine):
        cfg = wf.EngineConfig(guard=False, device=device, precision="float64", dt=0.02, **engine)
        sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=s) for s in (3, 4)],
                                       cfg)
        sim.relax(150, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate([0.5, 0.2])
        sim.step(5)
        sim.small_capacity = 0
        if engine.get("system_blocks"):
            sim.observe()  # a fresh list (the host's build), valid for the next steps
            sim.small_capacity = int(sim.neighbour_list.neighbour_count.numpy().min())  # below most bubbles' counts
            sim.neighbour_list.capacity = sim.small_capacity
        sim.step(60)
        return sim

    plain = run(**PLAIN)
    blocks = run(skin=0.05, system_blocks=True, block_rebuilds=True)
    assert blocks.neighbour_list.capacity > blocks.small_capacity
    assert blocks.launch_counts["heun_system_blocks"] >= 3  # stopped at the overflow, relaunched
    np.testing.assert_allclose(blocks.positions_host(), plain.positions_host(), rtol=0,
                               atol=0.0 if device == "cpu" else 1e-9)


@pytest.mark.parametrize("path", CHUNKED, ids=CHUNKED_IDS)
def test_overflow_inside_a_chunk_is_undone_and_redone(device, path):
    # a capacity far too small: the first build overflows; the chunk must be
    # rolled back, the list grown and the result still exact
    plain = sheared(device, "float64", steps=50, rate=0.2, **PLAIN)
    cfg = wf.EngineConfig(guard=False, device=device, precision="float64", dt=0.02, skin=0.3, **path)
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=3), cfg)
    sim.relax(150, time_step=0.05, max_displacement=0.02)
    sim.neighbour_list.capacity = 4
    sim.neighbour_list.rebuild.fill_(1)
    sim.set_shear_rate(0.2)
    sim.step(50)
    assert sim.neighbour_list.capacity > 4
    np.testing.assert_allclose(sim.positions_host(), plain.positions_host(), rtol=0,
                               atol=0.0 if device == "cpu" else 1e-9)


def test_observe_with_device_rebuilds_grows_an_overflowing_list(device):
    # an observation outside the stepping's chunks, with a list that must be
    # rebuilt and outgrows its capacity: grown, and the observation exact
    def observed(**engine):
        cfg = wf.EngineConfig(guard=False, device=device, precision="float64", dt=0.02, skin=0.3, graph=False,
                              system_blocks=False, **engine)
        sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=3), cfg)
        sim.relax(50, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate(0.2)
        sim.step(20)
        sim.neighbour_list.capacity = 4
        sim.neighbour_list.rebuild.fill_(1)
        return sim, sim.observe()

    (host, a), (dev, b) = observed(list_rebuilds="host"), observed(list_rebuilds="device")
    assert dev.device_rebuilds and not host.device_rebuilds
    assert dev.neighbour_list.capacity > 4 and host.neighbour_list.capacity > 4
    np.testing.assert_allclose(dev.positions_host(), host.positions_host(), rtol=0,
                               atol=0.0 if device == "cpu" else 1e-9)
    for key in ("stress", "energy_per_bubble", "mean_contacts"):
        np.testing.assert_allclose(b[key], a[key], rtol=1e-12, atol=1e-14 if device == "cpu" else 1e-11)


@pytest.mark.parametrize("path", CHUNKED + [dict(graph=False, system_blocks=False)], ids=CHUNKED_IDS + ["eager"])
def test_reduce_every_step_matches_observe(device, path):
    # stress reduced inside the stepping equals an observation of the same state
    sim = sheared(device, "float64", steps=10, rate=0.1, **path)
    wanted = wf.ObservableSet(stress=True, energy=True, contacts=False, max_force=False)
    ref = sim.observe(wanted)
    twin = wf.Simulation.from_checkpoint_state(sim.checkpoint_state(), sim.config)
    twin.step(1, reduce=wanted)  # reduces at the state before the step
    got = twin.reduced(wanted)
    for key in ("stress_contact", "stress_dissipative", "energy_per_bubble"):
        np.testing.assert_allclose(got[key], ref[key], rtol=1e-12, atol=1e-15, err_msg=key)


_WALK_RUNS = {}


#: (mode, path, packed): every engine but the reference itself ("walk", eager, unpacked)
DISSIPATIVE_CASES = [(mode, path, packed) for mode in ("forces", "walk") for path in ("eager", "graph", "system-blocks")
                     for packed in (False, True) if (mode, path, packed) != ("walk", "eager", False)]


@pytest.mark.parametrize("mode,path,packed", DISSIPATIVE_CASES,
                         ids=[f"{m}-{p}-{'packed' if k else 'unpacked'}" for m, p, k in DISSIPATIVE_CASES])
@pytest.mark.parametrize("law", ["approximate", "harmonic"])
def test_dissipative_stress_without_its_own_walk_gives_the_walks_sums(device, law, mode, path, packed):
    # Heun with the stress reduced at every step: the dissipative stress at t
    # from the force walk's moments ("forces") or from a walk of its own
    # ("walk"; system blocks take it in the walk of the contacts at the
    # predicted point), against a walk of its own in eager per-step kernels
    # without packed points; a thin skin under fast shear makes lists expire
    # at predicted points (where system blocks evaluate over every partner)
    # the per-bubble sums too where they do not keep the steps off system blocks
    wanted = wf.ObservableSet(stress=True, energy=True, contacts=path != "system-blocks", max_force=False)

    def run(mode, path, packed):
        cfg = wf.EngineConfig(guard=False, device=device, precision="float64", dt=0.02, skin=0.1, law=law,
                              graph=path == "graph", system_blocks=path == "system-blocks", dissipative_stress=mode,
                              packed_gathers=packed)
        sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=s) for s in (3, 4)],
                                       cfg)
        sim.relax(100, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate([0.3, 0.05])
        out = []
        for _ in range(40):
            sim.step(1, reduce=wanted)
            out.append(sim.reduced(wanted))
        return sim, out

    key = (device, law, wanted)
    if key not in _WALK_RUNS:  # the reference, shared by the variants
        _WALK_RUNS[key] = run("walk", "eager", False)
    (sim, got), (walk, ref) = run(mode, path, packed), _WALK_RUNS[key]
    counts = sim.launch_counts
    if path == "system-blocks":
        assert counts["heun_system_blocks"] > 0
    elif mode == "forces":  # no walk of its own, anywhere
        assert counts["dissipative_stress"] == 0, counts
    elif path == "eager":  # a walk of its own at every step
        assert counts["dissipative_stress"] == 40, counts
    assert walk.launch_counts["dissipative_stress"] == 40
    # the same trajectory; the stress's sums in another order ("forces": the
    # pairs' w_j moved into bubble j's own term): equal to float64 round-off
    tol = 0.0 if device == "cpu" else 1e-9
    np.testing.assert_allclose(sim.positions_host(), walk.positions_host(), rtol=0, atol=tol)
    keys = ("stress_dissipative", "stress_contact", "energy_per_bubble") + (("mean_contacts",) if wanted.contacts
                                                                           else ())
    for a, b in zip(got, ref):
        for key in keys:
            # only the dissipative stress is summed in another order ("forces"); on a GPU every sum may be
            exact = device == "cpu" and (mode == "walk" or key != "stress_dissipative")
            atol = 0.0 if exact else 1e-12 * float(np.abs(b[key]).max())
            np.testing.assert_allclose(a[key], b[key], rtol=0, atol=atol, err_msg=key)


@pytest.mark.skipif(not __import__("warp").is_cuda_available(), reason="compares the CPU with a CUDA device")
def test_long_plain_relaxation_agrees_across_devices():
    # the benchmark's relaxation, long enough for rounding to decorrelate the
    # two runs: the contact statistics must still agree (see PERFORMANCE.md)
    def run(device):
        cfg = wf.EngineConfig(guard=False, device=device, skin=0.0, graph=False, dt=0.02)
        sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, seed=0), cfg)
        wf.equilibrate(sim, tolerance=1e-3, max_steps=3000, check_every=250, time_step=0.05)
        return sim.observe()["mean_contacts"][0]

    assert abs(run("cpu") - run("cuda:0")) < 0.3




LANES_PARTS = ("lanes", "warp_sums", "fold", "block_totals", "blocks", "uncovered", "end_of_step", "overflow",
               "block_sums")


@pytest.fixture(scope="module")
def lanes_results():
    """tests/scripts/lanes.py's cases, every part in one process a device
    (the variants the parts share compiled once), run on first use."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).parent / "scripts" / "lanes.py"
    results = {}

    def run(device):
        if device not in results:
            # the timeout only stops a hung process: a loaded machine takes minutes
            done = subprocess.run([sys.executable, str(script), device, ",".join(LANES_PARTS)], capture_output=True,
                                  text=True, timeout=3600)
            results[device] = (done.returncode, done.stderr[-3000:],
                               json.loads(done.stdout.strip().splitlines()[-1]) if done.returncode == 0 else None)
        return results[device]

    return run


@pytest.mark.xdist_group("lanes")  # one worker runs the parts' process, once
@pytest.mark.parametrize("part", LANES_PARTS)
def test_thread_blocks_give_the_one_thread_result(device, part, lanes_results):
    # several threads per bubble (the GPU's default for small systems) and
    # system blocks of many threads (500 bubbles: 256 threads, two bubbles
    # each, barriers between phases) against
    # one thread per bubble: the same
    # trajectories up to the order of the sums; and per-system sums reduced
    # over blocks of bubbles equal each bubble's own atomics. The CPU runs real
    # multi-thread blocks only with enable_cpu_blocks, set in a fresh process
    # (tests/scripts/lanes.py, every part in one process).
    code, stderr, parts = lanes_results(device)
    assert code == 0, stderr
    results = parts[part]
    assert "error" not in results, results.get("error")  # the part's traceback
    assert results, "the part ran no case"
    if part == "lanes":
        assert any(r["capacity"] > 32 for r in results.values())
    for name, r in results.items():
        assert r["positions"] < 1e-9, (name, r)
        assert r["contacts"] == 0, (name, r)
        for key in ("stress", "energy_per_bubble", "mean_contacts", "max_force", "strain", "dissipative_vs_walk",
                    "stress_contact", "stress_dissipative"):
            assert r.get(key, 0.0) < 1e-9, (name, key, r)




def test_warp_sums_and_block_rebuilds_stay_inside_their_arrays():
    # Warp's debug mode checks every index; an access out of bounds aborts
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).parent / "scripts" / "bounds.py"
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=3600)
    assert done.returncode == 0 and "in bounds" in done.stdout, (done.stdout[-2000:], done.stderr[-3000:])


def test_fast_math_is_single_precision_on_gpus_only(device):
    import warp as wp

    from warpfoam.device import fast_math_for

    cpu = wp.get_device("cpu")
    assert not fast_math_for("auto", cpu, wp.float32) and not fast_math_for(True, cpu, wp.float32)
    with pytest.raises(ValueError, match="fast_math must be"):
        wf.EngineConfig(guard=False, fast_math="yes")
    with pytest.raises(ValueError, match="fast_math must be"):
        fast_math_for(1, cpu, wp.float32)
    # one start for all three: relaxed from the lattice in float64 (each
    # precision relaxing on its own would amplify its rounding differently;
    # on an H100 fast math then ended 8 % away in force after 100 steps)
    start = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, seed=4),
                                     wf.EngineConfig(guard=False, device=device, precision="float64"))
    start.relax(300, time_step=0.05, max_displacement=0.02)
    state = start.state()
    runs = {}
    for precision, fast in (("float64", True), ("float32", False), ("float32", True)):
        cfg = wf.EngineConfig(guard=False, device=device, precision=precision, dt=0.02, fast_math=fast)
        sim = wf.Simulation(state["positions"], state["radii"], state["box_length"], cfg, shear_rate=0.1)
        assert sim.fast_math == (fast and precision == "float32" and device != "cpu")
        sim.observe()
        force = sim.forces().copy()
        sim.step(200)
        runs[precision, fast] = force, sim.positions_host()
    (f64, r64), (f_ieee, r_ieee), (f_fast, r_fast) = runs["float64", True], runs["float32", False], runs["float32", True]
    if device == "cpu":  # no fast math on the CPU: the same kernels, bit for bit
        np.testing.assert_array_equal(f_fast, f_ieee)
        np.testing.assert_array_equal(r_fast, r_ieee)
        return
    # the fast kernels are really compiled so (and compute differently)...
    import warp as wp

    from warpfoam.forces import force_kernel

    law = wf.EngineConfig().law
    assert force_kernel(wp.float32, law, 32, 0, True).module.options["fast_math"]
    assert not force_kernel(wp.float32, law, 32, 0, False).module.options["fast_math"]
    assert np.any(f_fast != f_ieee)
    # ...but float32's own rounding of the overlaps dominates: fast math adds
    # at most as much again to the forces, and the trajectories stay as close
    scale = np.abs(f64).max()
    error_ieee, error_fast = np.abs(f_ieee - f64).max() / scale, np.abs(f_fast - f64).max() / scale
    assert error_ieee < 1e-3 and error_fast < 2 * error_ieee, (error_ieee, error_fast)
    assert np.abs(r_fast - r64).max() < 1e-3 and np.abs(r_ieee - r64).max() < 1e-3


def test_auto_packs_points_and_rebuilds_in_blocks_on_gpus_only(device):
    spec = wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=3)
    auto = wf.Simulation.from_specs(spec, wf.EngineConfig(guard=False, device=device))
    assert (auto.packed_blocks, auto.packed_steps) == (device != "cpu", False)
    assert auto.block_rebuilds == (device != "cpu")
    for setting in (True, False):
        assert wf.Simulation.from_specs(spec, wf.EngineConfig(guard=False, device=device, block_rebuilds=setting)).block_rebuilds \
            is setting
    on = wf.Simulation.from_specs(spec, wf.EngineConfig(guard=False, device=device, packed_gathers=True))
    off = wf.Simulation.from_specs(spec, wf.EngineConfig(guard=False, device=device, packed_gathers=False))
    assert (on.packed_blocks, on.packed_steps, off.packed_blocks, off.packed_steps) == (True, True, False, False)
    assert off.bubbles.points is None and on.bubbles.points.shape == (108,)
    # the same trajectory whichever walks gather packed points
    for sim in (on, off):
        sim.relax(50, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate(0.5)
        sim.step(40)
    np.testing.assert_allclose(on.positions_host(), off.positions_host(), rtol=0,
                               atol=0.0 if device == "cpu" else 1e-5)
