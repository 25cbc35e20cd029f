"""How often the Verlet list is rebuilt, and why, on a device (diagnostic)."""

import sys

import numpy as np

import warpfoam.benchmark as bench

device = sys.argv[1] if len(sys.argv) > 1 else "cpu"
for n, b in ((256, 1), (256, 16), (10976, 1)):
    for graph in (False, True):
        bench.VARIANT.clear()
        bench.VARIANT["graph"] = graph
        sim, wanted = bench._prepared(n, b, device, relax_steps=1000)
        b0 = sim.neighbour_list.builds
        sim.step(100, reduce=wanted)
        disp = np.linalg.norm(sim.neighbour_list.displacement.numpy(), axis=1).reshape(b, n)
        print(f"N={n} B={b} graph={graph}: builds in 100 steps {sim.neighbour_list.builds - b0}, "
              f"max|disp| {disp.max():.3g}, strain since build "
              f"{np.abs(sim.strain.numpy() - sim.neighbour_list.strain_at_build.numpy()).max():.3g}, "
              f"rebuild flag {int(sim.neighbour_list.rebuild.numpy()[0])}, max|F| {sim.observe()['max_force'].max():.3g}",
              flush=True)
