"""Bubbles sorted by cell (ordering.py): a relabelling that follows space,
invisible in every result, and a run that sorts follows the plain path."""

import numpy as np
import pytest
import warp as wp

import warpfoam as wf
from warpfoam.ordering import MORTON_BITS, BubbleOrder, _kernels

PLAIN = dict(skin=0.0, graph=False, sort_interval=0)


def morton_oracle(positions, box_length, n_per_system):
    """Morton keys in NumPy: system in the high bits, then z y x interleaved."""
    cells = 2**MORTON_BITS
    b = np.arange(len(positions)) // n_per_system
    c = np.clip(np.floor(positions * (cells / box_length[b])[:, None]).astype(np.int64), 0, cells - 1)
    code = np.zeros(len(positions), dtype=np.int64)
    for bit in range(MORTON_BITS):
        for axis in range(3):
            code |= ((c[:, axis] >> bit) & 1) << (3 * bit + axis)
    return (b.astype(np.int64) << (3 * MORTON_BITS)) | code


def test_morton_keys_match_numpy(device, rng):
    n, lengths = 200, np.array([7.5, 13.0, 21.25])
    pos = np.concatenate([rng.uniform(0, L, size=(n, 3)) for L in lengths])
    pos[0] = [0.0, 0.0, 0.0]
    pos[1] = np.nextafter(lengths[0], 0) * np.ones(3)  # the last cell, not past it
    keys_kernel = _kernels(wp.float64)[0]
    keys = wp.zeros(3 * n, dtype=wp.int64, device=device)
    values = wp.zeros(3 * n, dtype=wp.int32, device=device)
    wp.launch(keys_kernel, dim=3 * n, inputs=[wp.array(pos, dtype=wp.vec3d, device=device),
                                             wp.array(lengths, dtype=wp.float64, device=device), n],
              outputs=[keys, values], device=device)
    np.testing.assert_array_equal(keys.numpy(), morton_oracle(pos, lengths, n))
    assert keys.numpy()[1] & ((1 << 3 * MORTON_BITS) - 1) == (1 << 3 * MORTON_BITS) - 1


def shuffled_batch(device, precision, n=256, seeds=(3, 4), **engine):
    """Systems whose bubbles are stored in a random order (no spatial order).
    Unrelaxed lattice starts: their first sheared steps move bubbles further
    than the blow-up guard allows, and what the tests compare is arithmetic."""
    cfg = wf.EngineConfig(device=device, precision=precision, dt=0.02, guard=False, **engine)
    base = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=s) for s in seeds], cfg)
    state = base.state()
    order = np.random.default_rng(7).permutation(n)
    return wf.Simulation(state["positions"][:, order], state["radii"][:, order], state["box_length"], cfg)


def test_sorting_is_invisible_in_results(device, precision):
    sim = shuffled_batch(device, precision, sort_interval=0)
    sim.relax(20, time_step=0.05, max_displacement=0.02)
    before = {"positions": sim.positions_host(), "radii": sim.state()["radii"]}
    obs_before = sim.observe()
    forces, contacts = sim.forces(), sim.contact_numbers()
    sim.sort_bubbles()
    order = sim.bubble_order.host()
    n = sim.n_per_system
    # a permutation that keeps every system in its own range …
    assert sorted(order.tolist()) == list(range(2 * n))
    np.testing.assert_array_equal(order // n, np.arange(2 * n) // n)
    assert np.any(order != np.arange(2 * n))
    # … into Morton order: the keys of the storage order never decrease
    stored = sim.bubbles.positions.numpy().astype(np.float64)
    keys = morton_oracle(stored, sim.box_length_host, n)
    assert np.all(np.diff(keys) >= 0)
    # and nothing a user reads changes: positions bit for bit, forces to round-off
    np.testing.assert_array_equal(sim.positions_host(), before["positions"])
    np.testing.assert_array_equal(sim.state()["radii"], before["radii"])
    np.testing.assert_array_equal(sim.forces(), forces)  # the arrays were permuted, not recomputed
    obs = sim.observe()
    np.testing.assert_array_equal(sim.contact_numbers(), contacts)
    rtol = 1e-5 if precision == "float32" else 1e-12
    np.testing.assert_allclose(sim.forces(), forces, rtol=rtol, atol=rtol * np.abs(forces).max())
    for key in ("stress", "energy_per_bubble", "mean_contacts"):
        np.testing.assert_allclose(obs[key], obs_before[key], rtol=rtol, atol=1e-12, err_msg=key)


@pytest.mark.parametrize("path", [dict(graph=False, system_blocks=False), dict(graph=True, system_blocks=False),
                                  dict(system_blocks=True)], ids=["eager", "graph", "system-blocks"])
def test_sorted_run_follows_plain_path_float64(device, path):
    # γ̇ = 1 for 300 steps of 0.02 (the offset wraps six times, the list is
    # rebuilt many times), a sort every 23 steps from a shuffled order
    def run(**engine):
        sim = shuffled_batch(device, "float64", n=108, **engine)
        sim.relax(100, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate(1.0)
        sim.step(150)
        sim.step(150)
        return sim

    plain = run(**PLAIN)
    quick = run(skin=0.3, sort_interval=23, **path)
    assert quick.bubble_order.sorts == 1 + (100 + 300 - 1) // 23
    assert plain.bubble_order.sorts == 0
    assert quick.systems.strain.numpy()[0] == pytest.approx(6.0)
    # the sorted run sums partners in another order: equal to round-off only
    np.testing.assert_allclose(quick.positions_host(), plain.positions_host(), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(quick.contact_numbers(), plain.contact_numbers())
    a, b = plain.observe(), quick.observe()
    for key in ("stress", "energy_per_bubble", "mean_contacts"):
        np.testing.assert_allclose(b[key], a[key], rtol=1e-9, atol=1e-12, err_msg=key)


def test_checkpoint_of_a_sorted_run_continues_bit_for_bit(device, tmp_path):
    import h5py

    cfg = dict(sort_interval=40, graph=False, system_blocks=False)
    sim = shuffled_batch(device, "float32", n=108, **cfg)
    sim.set_shear_rate(0.3)
    sim.step(75)  # sorted at steps 0 and 40; the next sort falls at 80
    # through an HDF5 file, as the runner's checkpoints go
    with h5py.File(tmp_path / "c.h5", "w") as f:
        for key, value in sim.checkpoint_state().items():
            f.create_dataset(f"state/{key}", data=value)
    with h5py.File(tmp_path / "c.h5", "r") as f:
        state = {key: f["state"][key][()] for key in f["state"]}
    np.testing.assert_array_equal(state["positions"].reshape(sim.positions_host().shape), sim.positions_engine())
    twin = wf.Simulation.from_checkpoint_state(state, sim.config)
    twin.set_shear_rate(0.3)
    # restored in the storage order it ran in, read back in the given order
    np.testing.assert_array_equal(twin.bubble_order.host(), sim.bubble_order.host())
    np.testing.assert_array_equal(twin.bubbles.positions.numpy(), sim.bubbles.positions.numpy())
    np.testing.assert_array_equal(twin.positions_host(), sim.positions_host())
    np.testing.assert_array_equal(twin.state()["radii"], sim.state()["radii"])
    for s in (sim, twin):
        s.step(30)
        s.step(30)
    assert sim.bubble_order.sorts == 4 and twin.bubble_order.sorts == 2
    np.testing.assert_array_equal(twin.bubble_order.host(), sim.bubble_order.host())
    np.testing.assert_array_equal(twin.positions_host(), sim.positions_host())


def test_sort_interval_auto_and_bad_values():
    small = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=256), wf.EngineConfig(device="cpu"))
    assert small.sort_interval == 0
    big = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=4 * 13**3), wf.EngineConfig(device="cpu"))
    assert big.sort_interval == 1000
    for bad in (-1, 2.5, True, "often"):
        with pytest.raises(ValueError, match="sort_interval"):
            wf.EngineConfig(sort_interval=bad)


def test_a_stored_order_must_keep_systems_apart():
    order = BubbleOrder(n_systems=2, n_per_system=4, dtype=wp.float32, device="cpu")
    order.set([3, 2, 1, 0, 4, 5, 7, 6])
    with pytest.raises(ValueError, match="bubble_order"):
        order.set([4, 1, 2, 3, 0, 5, 6, 7])  # bubble 4 of system 1 stored in system 0
    with pytest.raises(ValueError, match="bubble_order"):
        order.set([0, 0, 1, 2, 4, 5, 6, 7])
