"""The all-pairs list build against the hash grid's (tests/test_neighbours.py::
test_all_pairs_build_gives_the_grid_list_in_the_same_order): every build
method and layout gives the same partners in the same order. On the CPU,
real 32-lane blocks need ``wp.config.enable_cpu_blocks``, set here before
anything is built.

    python tests/scripts/all_pairs.py DEVICE (blocks|one-lane)

Prints each trial's lanes and pair count, then "same".
"""

import sys

import numpy as np
import warp as wp

DEVICE, CPU_BLOCKS = sys.argv[1], sys.argv[2] == "blocks"
wp.config.enable_cpu_blocks = CPU_BLOCKS
import warpfoam as wf  # noqa: E402

rng = np.random.default_rng(11)
for trial, n in enumerate((61, 300, 333)):
    # a batch of boxes of different sides and offsets: lanes past the end of
    # a system, rounds with no hit and with 32, capacity overflow and regrowth
    L = np.array([8.0, 9.5, 11.0])
    pos = rng.uniform(0, 1, (3, n, 3)) * L[:, None, None]
    pos[0, : n // 4, 1] = rng.uniform(0, 0.5, n // 4)  # crowd the y face of the first box
    radii = rng.uniform(0.5, 1.4, (3, n))
    lists = []
    for build, layout in (("grid", "rows"), ("all-pairs", "rows"), ("all-pairs", "columns"), ("grid", "columns"),
                          ("cells", "rows"), ("cells", "columns")):
        sim = wf.Simulation(pos, radii, L, wf.EngineConfig(device=DEVICE, precision="float64", skin=0.5,
                                                          list_build=build, list_layout=layout),
                            strain=[0.0, 0.37, 0.9999])
        sim.observe()
        nl = sim.neighbour_list
        assert nl.method == build
        rows, counts = nl.partners_host()
        lists.append([list(rows[i, : c]) for i, c in enumerate(counts)])
        lanes = nl.lanes
    assert all(other == lists[0] for other in lists[1:]), trial
    print(trial, lanes, sum(map(len, lists[0])))
print("same")
