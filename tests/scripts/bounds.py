"""Warp's debug mode checks every array index (tests/test_fast_paths.py::
test_warp_sums_and_block_rebuilds_stay_inside_their_arrays): per-step
kernels with warp sums over padded launches and warps that straddle
systems, and system blocks that rebuild their lists, on CPU blocks of many
threads. An access out of bounds aborts the process.

    python tests/scripts/bounds.py

Prints "in bounds".
"""

import warp as wp

wp.config.enable_cpu_blocks = True
wp.config.mode = "debug"  # every array index checked against its bounds
import warpfoam as wf  # noqa: E402

wanted = wf.ObservableSet(stress=True, energy=True, contacts=False, max_force=False)
# per-step kernels with warp sums: launches padded past the last bubble, warps
# that straddle systems (108 and 500 are not multiples of 32)
for n in (108, 500):
    sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=s) for s in (1, 2, 3)],
                                   wf.EngineConfig(guard=False, device="cpu", precision="float64", dt=0.02, graph=False,
                                                   system_blocks=False, partner_lanes=1, block_sums=True))
    assert sim.sum_block == 128
    sim.relax(5, time_step=0.05, max_displacement=0.02)
    sim.set_shear_rate(0.5)
    sim.step(3, reduce=wanted)
    sim.observe(wanted)
# system blocks with warp sums and lists rebuilt inside the blocks
sim = wf.Simulation.from_specs([wf.SystemSpec(n_bubbles=108, gas_fraction=0.9, seed=s) for s in (1, 2)],
                               wf.EngineConfig(guard=False, device="cpu", precision="float64", dt=0.02, skin=0.05,
                                               system_blocks=True, block_sums=True, block_rebuilds=True))
sim.relax(5, time_step=0.05, max_displacement=0.02)
sim.set_shear_rate(0.5)
sim.step(10, reduce=wanted)
assert sim.launch_counts["heun_system_blocks"] > 0
print("in bounds")
