"""Thread blocks against one thread a bubble (tests/test_fast_paths.py::
test_thread_blocks_give_the_one_thread_result): several lanes a bubble,
sums over warps, the folded Heun step, system blocks of many threads, each
against the one-thread result. On the CPU, real multi-thread blocks need
``wp.config.enable_cpu_blocks``, set here before anything is built.

    python tests/scripts/lanes.py DEVICE PART[,PART...]

Prints one JSON line: for each part, for each of its cases, the largest
differences found (a part that failed: {"error": its traceback}). The parts run in one process where they can: the kernel
variants they share are compiled once (one precompiled header, one compile
a variant), where a process a part compiles them again in each.
"""

import dataclasses
import json
import sys
import traceback

import numpy as np
import warp as wp

DEVICE = sys.argv[1]
PARTS = sys.argv[2].split(",")
wp.config.enable_cpu_blocks = DEVICE == "cpu"

import warpfoam as wf  # noqa: E402
from warpfoam.plan import Tuning  # noqa: E402
from warpfoam.simulation import Simulation  # noqa: E402

PART_NAMES = ("lanes", "warp_sums", "fold", "block_totals", "blocks", "uncovered", "end_of_step", "overflow",
              "block_sums")
unknown = set(PARTS) - set(PART_NAMES)
if unknown:
    sys.exit(f"unknown parts {sorted(unknown)}; the parts: {', '.join(PART_NAMES)}")

def run(lanes, law, skin):
    # four lanes read a list stored by columns, the others one stored by rows;
    # 32 lanes gather packed points
    cfg = wf.EngineConfig(guard=False, device=DEVICE, precision="float64", dt=0.02, law=law, skin=skin, graph=False,
                          partner_lanes=lanes, list_layout="columns" if lanes == 4 else "rows",
                          packed_gathers=lanes == 32)
    # a wide skin needs a larger box for the minimum image
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=108 if skin < 1 else 256, gas_fraction=0.9, seed=3), cfg)
    assert sim.lanes == lanes, sim.lanes
    sim.relax(50, time_step=0.05, max_displacement=0.02)
    sim.set_shear_rate(1.0)
    sim.step(60)
    obs = sim.observe()
    return sim, obs

out = {part: {} for part in PARTS}  # each part's cases

def part_lanes():
    for law in ("approximate", "harmonic"):
        # skin 1.5 lists hold more than 32 partners: lanes then take several each
        for skin in (0.3, 1.5):
            one, obs_one = run(1, law, skin)
            capacity = one.neighbour_list.capacity
            for lanes in (4, 32):
                many, obs_many = run(lanes, law, skin)
                out["lanes"][f"{law} {skin} {lanes}"] = dict(
                    capacity=capacity,
                    positions=float(np.abs(many.positions_host() - one.positions_host()).max()),
                    contacts=int(np.abs(many.contact_numbers() - one.contact_numbers()).max()),
                    **{k: float(np.max(np.abs(obs_many[k] - obs_one[k]) / (np.abs(obs_one[k]) + 1e-300)))
                       for k in ("stress", "energy_per_bubble", "mean_contacts", "max_force")})

def part_warp_sums():
    # the per-step kernels' per-system sums over warps against each bubble's own
    # atomics: a butterfly per entry, and transposed warp totals where no warp
    # reaches a second system (one system; systems of whole warps; where warps
    # straddle two, the butterflies stay)
    for sizes in ((500,), (256, 256), (500, 500)):
        res = []
        for sums, totals in ((False, False), (True, False), (True, True)):
            sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=k)
                                            for k, n in enumerate(sizes)],
                                           wf.EngineConfig(guard=False, device=DEVICE, precision="float64", dt=0.02, skin=0.3,
                                                           graph=False, system_blocks=False, partner_lanes=1,
                                                           block_sums=sums, tuning=Tuning(warp_totals=totals)))
            sim.relax(30, time_step=0.05, max_displacement=0.02)
            sim.set_shear_rate(0.5)
            wanted = wf.ObservableSet(stress=True, energy=True, contacts=False, max_force=False)
            sim.step(10, reduce=wanted)
            res.append((sim, sim.reduced(wanted)))
        a, oa = res[0]
        for name, (b, ob) in zip(("butterflies", "totals"), res[1:]):
            assert b.sum_block > 0 and a.sum_block == 0, (a.sum_block, b.sum_block)
            out["warp_sums"][f"warp sums {name} {sizes}"] = dict(
                capacity=0, positions=float(np.abs(a.positions_host() - b.positions_host()).max()),
                contacts=int(np.abs(a.contact_numbers() - b.contact_numbers()).max()),
                **{k: float(np.max(np.abs(ob[k] - oa[k])) / np.abs(oa[k]).max())
                   for k in ("stress_contact", "stress_dissipative", "energy_per_bubble")})

def part_fold():
    # the folded Heun step (the device's decisions) over the contact masks, with
    # the dissipative stress's moments from the count walk and a walk without the
    # energy (a stress-only reduction), its sums over warps of blocks of 128,
    # against the separate kernels with each bubble's own atomics
    stress_only = wf.ObservableSet(stress=True, energy=False, contacts=False, max_force=False)
    for sizes in ((500,), (256, 256)):
        res = []
        for fold in (False, True):
            sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=k)
                                            for k, n in enumerate(sizes)],
                                           wf.EngineConfig(guard=False, device=DEVICE, precision="float64", dt=0.02, skin=0.3,
                                                           graph=False, system_blocks=False, partner_lanes=1,
                                                           block_sums=fold, list_rebuilds="device" if fold else "host",
                                                           tuning=Tuning(contact_masks=fold, moments_in_count=fold)))
            sim.relax(30, time_step=0.05, max_displacement=0.02)
            sim.set_shear_rate(0.5)
            sim.step(10, reduce=stress_only)
            res.append((sim, sim.reduced(stress_only)))
        (a, oa), (b, ob) = res
        assert b.sum_block > 0 and a.sum_block == 0, (a.sum_block, b.sum_block)
        assert b.launch_counts["count_contacts_moments"] == 10 and a.launch_counts["count_contacts_moments"] == 0
        out["fold"][f"fold masks moments warp sums {sizes}"] = dict(
            capacity=0, positions=float(np.abs(a.positions_host() - b.positions_host()).max()),
            contacts=int(np.abs(a.contact_numbers() - b.contact_numbers()).max()),
            **{k: float(np.max(np.abs(ob[k] - oa[k])) / np.abs(oa[k]).max())
               for k in ("stress_contact", "stress_dissipative")})

def part_block_totals():
    # system blocks' sums of the force walk in one transposed butterfly against a
    # butterfly per entry (Tuning.block_warp_totals)
    res = []
    for totals in (False, True):
        sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, seed=k) for k in (1, 2)],
                                       wf.EngineConfig(guard=False, device=DEVICE, precision="float64", dt=0.02, skin=0.3,
                                                       system_blocks=True, block_sums=True,
                                                       tuning=Tuning(block_warp_totals=totals)))
        sim.relax(30, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate(0.5)
        wanted = wf.ObservableSet(stress=True, energy=True, contacts=False, max_force=False)
        sim.step(20, reduce=wanted)
        assert sim.launch_counts["heun_system_blocks"] > 0
        res.append((sim, sim.reduced(wanted)))
    (a, oa), (b, ob) = res
    out["block_totals"]["block warp totals"] = dict(
        capacity=0, positions=float(np.abs(a.positions_host() - b.positions_host()).max()),
        contacts=int(np.abs(a.contact_numbers() - b.contact_numbers()).max()),
        **{k: float(np.max(np.abs(ob[k] - oa[k])) / np.abs(oa[k]).max())
           for k in ("stress_contact", "stress_dissipative", "energy_per_bubble")})

def part_blocks():
    # system blocks with real multi-thread blocks (barriers between phases), one
    # thread a bubble (the 500 bubbles take two rounds of 256 threads)
    for law in ("approximate", "harmonic"):
        cfg = dict(device=DEVICE, precision="float64", dt=0.02, law=law, skin=0.3)
        engines = [dict(system_blocks=False), dict(system_blocks=True, list_layout="columns", packed_gathers=True),
                   dict(system_blocks=True, block_rebuilds=True, block_sums=True),
                   # the dissipative stress from a walk of its own, with the contacts at r*
                   dict(system_blocks=True, dissipative_stress="walk")]
        runs = []
        for engine in engines:
            sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=n) for n in (500, 500)],
                                           wf.EngineConfig(guard=False, graph=False, **engine, **cfg))
            sim.relax(30, time_step=0.05, max_displacement=0.02)
            sim.set_shear_rate([1.0, 0.2])
            wanted = wf.ObservableSet(stress=True, energy=True, contacts=False, max_force=False)
            builds = sim.neighbour_list.builds
            sim.step(80, reduce=wanted)
            sim.timed_builds = sim.neighbour_list.builds - builds
            runs.append((sim, sim.reduced(wanted)))
        # the dissipative stress of a walk of its own, per-step, as the reference of every engine's
        walk = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=n) for n in (500, 500)],
                                        wf.EngineConfig(guard=False, graph=False, system_blocks=False, dissipative_stress="walk",
                                                        **cfg))
        walk.relax(30, time_step=0.05, max_displacement=0.02)
        walk.set_shear_rate([1.0, 0.2])
        walk.step(80, reduce=wanted)
        ow = walk.reduced(wanted)["stress_dissipative"]
        a, oa = runs[0]
        for engine, (b, ob) in zip(engines[1:], runs[1:]):
            assert b.launch_counts["heun_system_blocks"] > 0
            if b.block_rebuilds:  # the lists expired and were rebuilt inside one launch
                assert b.launch_counts["heun_system_blocks"] == 1 and b.timed_builds > 2, (
                    b.launch_counts, b.timed_builds)
            out["blocks"][f"blocks {law} {engine}"] = dict(
                capacity=0, positions=float(np.abs(a.positions_host() - b.positions_host()).max()),
                contacts=int(np.abs(a.contact_numbers() - b.contact_numbers()).max()), max_force=0.0,
                mean_contacts=0.0, **{k: float(np.max(np.abs(ob[k] - oa[k]) / (np.abs(oa[k]) + 1e-300)))
                                      for k in ("stress", "energy_per_bubble")},
                dissipative_vs_walk=float(np.abs(ob["stress_dissipative"] - ow).max() / np.abs(ow).max()))

def part_uncovered():
    # violent motion: predicted points the list does not cover, evaluated over every
    # partner by many threads, and systems that progress each at its own pace
    for law in ("approximate", "harmonic"):
        runs = []
        for blocks, rebuilds in ((False, False), (True, False), (True, True)):
            # (with rebuilds inside the blocks, also the warp sums)
            sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=500, gas_fraction=0.9, seed=s) for s in (8, 9)],
                                           wf.EngineConfig(guard=False, device=DEVICE, precision="float64", dt=0.02, law=law,
                                                           skin=0.01 if blocks else 0.0, graph=False,
                                                           system_blocks=blocks,
                                                           block_rebuilds=rebuilds, block_sums=rebuilds))
            sim.relax(150, time_step=0.05, max_displacement=0.02)
            sim.set_shear_rate([1.0, 0.01])
            wanted = wf.ObservableSet(stress=True, energy=True, contacts=False, max_force=False)
            sim.step(20, reduce=wanted)
            runs.append((sim, sim.reduced(wanted)))
        a, oa = runs[0]
        assert np.abs(a.forces()).max() < 50, np.abs(a.forces()).max()
        for b, ob in runs[1:]:
            assert b.flags.every_partner_steps.numpy()[0] > 5, b.flags.every_partner_steps.numpy()
            out["uncovered"][f"uncovered steps {law} rebuilds {b.block_rebuilds}"] = dict(
                capacity=0, positions=float(np.abs(a.positions_host() - b.positions_host()).max()),
                contacts=int(np.abs(a.contact_numbers() - b.contact_numbers()).max()), max_force=0.0, mean_contacts=0.0,
                strain=float(np.abs(a.systems.strain.numpy() - b.systems.strain.numpy()).max()),
                **{k: float(np.max(np.abs(ob[k] - oa[k])) / np.abs(oa[k]).max()) for k in ("stress", "energy_per_bubble")})

def part_end_of_step():
    # a list that expires only at the end of a step (code 2m + 1): every thread of a
    # system block must finish that step, the box included. One bubble's recorded
    # displacement is set so that its end-of-step test alone trips.
    for law in ("approximate", "harmonic"):
        for n_systems in (1, 2):
            base = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=256, gas_fraction=0.95, seed=s)
                                             for s in range(1, n_systems + 1)],
                                            wf.EngineConfig(guard=False, device=DEVICE, precision="float64", dt=0.02, law=law,
                                                            skin=0.3, graph=False, system_blocks=False))
            base.relax(20, time_step=0.05, max_displacement=0.02)
            state = base.checkpoint_state()
            state["shear_rate"] = np.full(n_systems, 0.0)

            def make(blocks, rebuilds=False):
                sim = Simulation.from_checkpoint_state(state, wf.EngineConfig(guard=False,
                    device=DEVICE, precision="float64", dt=0.02, law=law, skin=0.3, graph=False,
                    system_blocks=blocks, block_rebuilds=rebuilds))
                sim.observe()  # builds the list
                return sim

            probe = make(False)
            probe.step(1)
            target = 255  # the last thread of the block
            w0, w1 = probe.bubbles.nonaffine_start.numpy()[target], probe.bubbles.nonaffine.numpy()[target]
            trigger = probe.neighbour_list.trigger
            u = (w1 - w0) / np.linalg.norm(w1 - w0)
            d = (trigger / 2 - 0.25 * np.linalg.norm(w1 - w0) * 0.02) * u - w0 * 0.02
            runs = []
            for blocks in (False, True):
                sim = make(blocks)
                disp = np.zeros((sim.n_total, 3))
                disp[target] = d
                sim.neighbour_list.displacement.assign(disp)
                sim.step(1)
                runs.append(sim)
            a, b = runs
            assert b.launch_counts["heun_system_blocks"] > 0
            code = b.flags.system_expired.numpy()[target // 256]
            assert code == 3, b.flags.system_expired.numpy()  # expired at the end of its first step (code 2·1 + 1)
            out["end_of_step"][f"end-of-step expiry {law} B={n_systems}"] = dict(
                capacity=0, positions=float(np.abs(a.positions_host() - b.positions_host()).max()),
                contacts=0, max_force=0.0, mean_contacts=0.0, stress=0.0, energy_per_bubble=0.0,
                strain=float(np.abs(a.systems.strain.numpy() - b.systems.strain.numpy()).max()))
            # the same expiry with the list rebuilt inside the block, where bubble
            # 0's partners outgrow the capacity: thread 0 finds the overflow first,
            # and every thread must still see the expiry that sent it to rebuild
            runs = []
            for blocks in (False, True):
                sim = make(blocks, rebuilds=blocks)
                disp = np.zeros((sim.n_total, 3))
                disp[target] = d
                sim.neighbour_list.displacement.assign(disp)
                small = int(sim.neighbour_list.neighbour_count.numpy()[0]) - 1
                if blocks:
                    sim.neighbour_list.capacity = small
                sim.step(3)
                runs.append(sim)
            a, b = runs
            assert b.neighbour_list.capacity > small and b.launch_counts["heun_system_blocks"] >= 2
            out["end_of_step"][f"end-of-step expiry, overflow in the block {law} B={n_systems}"] = dict(
                capacity=0, positions=float(np.abs(a.positions_host() - b.positions_host()).max()),
                contacts=0, max_force=0.0, mean_contacts=0.0, stress=0.0, energy_per_bubble=0.0,
                strain=float(np.abs(a.systems.strain.numpy() - b.systems.strain.numpy()).max()))

def part_overflow():
    # a list rebuilt inside real multi-thread blocks that outgrows its capacity:
    # the block stops there for the host to grow the list (lists expire at the
    # ends of steps as well as at predicted points under this shear)
    for law in ("approximate", "harmonic"):
        runs = []
        for blocks in (False, True):
            sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, seed=s) for s in (5, 6)],
                                           wf.EngineConfig(guard=False, device=DEVICE, precision="float64", dt=0.02, law=law,
                                                           skin=0.05 if blocks else 0.0, graph=False,
                                                           system_blocks=blocks, block_rebuilds=blocks,
                                                           block_sums=blocks))
            sim.relax(100, time_step=0.05, max_displacement=0.02)
            sim.set_shear_rate([0.5, 0.2])
            sim.step(5)
            small = 0
            if blocks:
                sim.observe()  # a fresh list, valid for the next steps
                small = int(sim.neighbour_list.neighbour_count.numpy().min())
                sim.neighbour_list.capacity = small
                sim.launch_counts.clear()
            sim.step(40)
            runs.append((sim, small))
        (a, _), (b, small) = runs
        assert b.neighbour_list.capacity > small and b.launch_counts["heun_system_blocks"] >= 2, (
            b.neighbour_list.capacity, small, b.launch_counts)
        out["overflow"][f"overflow in blocks {law}"] = dict(
            capacity=0, positions=float(np.abs(a.positions_host() - b.positions_host()).max()),
            contacts=int(np.abs(a.contact_numbers() - b.contact_numbers()).max()), max_force=0.0, mean_contacts=0.0,
            stress=0.0, energy_per_bubble=0.0, strain=float(np.abs(a.systems.strain.numpy() - b.systems.strain.numpy()).max()))

def part_block_sums():
    # per-system sums added over warps (warps straddle systems of 500 and of 108;
    # blocks of 128 threads hold up to two systems of 108) against each bubble
    # adding its own: at one state, and in Heun steps that reduce the stress
    # (the dissipative stress from the force walk, or from a walk of its own)
    # (systems of 256: whole warps, none reaches a second system, and the second sums are skipped)
    for n, dissipative in ((500, "forces"), (108, "forces"), (108, "walk"), (256, "forces")):
        sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=s) for s in (1, 2, 3)],
                                       wf.EngineConfig(guard=False, device=DEVICE, precision="float64", dt=0.02, skin=0.3,
                                                       graph=False, system_blocks=False, partner_lanes=1,
                                                       block_sums=True, dissipative_stress=dissipative))
        sim.relax(30, time_step=0.05, max_displacement=0.02)
        sim.set_shear_rate([0.3, 0.1, 1.0])
        sim.step(5)
        assert sim.sum_block == 128, sim.sum_block
        wanted = wf.ObservableSet(stress=True, energy=True, contacts=False, max_force=False)
        state = sim.checkpoint_state()
        blocked = sim.observe(wanted)
        sim.step(3, reduce=wanted)
        blocked_step = sim.reduced(wanted)
        twin = Simulation.from_checkpoint_state(state, sim.config)
        twin.plan = dataclasses.replace(twin.plan, sum_block=0)  # each bubble adds its own
        single = twin.observe(wanted)
        twin.step(3, reduce=wanted)
        single_step = twin.reduced(wanted)
        assert (sim.launch_counts["dissipative_stress"] > 0) == (dissipative == "walk"), sim.launch_counts
        out["block_sums"][f"block sums {n} {dissipative}"] = dict(
            capacity=0, positions=float(np.abs(sim.positions_host() - twin.positions_host()).max()), contacts=0,
            max_force=0.0, mean_contacts=0.0,
            **{k: max(float(np.max(np.abs(blocked[k] - single[k])) / np.abs(single[k]).max()),
                       float(np.max(np.abs(blocked_step[k] - single_step[k])) / np.abs(single_step[k]).max()))
               for k in ("stress", "energy_per_bubble")})

# each part alone: one that fails reports its traceback, the others still run
for part in PARTS:
    try:
        globals()[f"part_{part}"]()
    except Exception:  # noqa: BLE001 - reported, with the traceback, in the part's results
        out[part] = {"error": traceback.format_exc()}

print(json.dumps(out))
