"""Registers, local (spill) memory and resident blocks per SM of the engine's
kernels on a GPU, from the CUDA driver (cuFuncGetAttribute and the occupancy
calculator), after a few steps of the benchmark's state have loaded them.

    python scripts/dev/kernel_registers.py --device cuda:0 --n 256 --batch 2
"""

import argparse
import ctypes

import warp as wp

from warpfoam import benchmark
from warpfoam.blocks import block_step_kernel, block_threads
from warpfoam.forces import count_kernel, force_kernel
from warpfoam.neighbours import ALL_PAIRS_LANES, all_pairs_kernel

NUM_REGS, LOCAL_BYTES, SHARED_BYTES = 4, 3, 1


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--n", type=int, default=256)
    parser.add_argument("--batch", type=int, default=2)
    # each on or off, or the engine's default where neither is given
    for name in ("packed-gathers", "block-sums", "block-rebuilds"):
        parser.add_argument(f"--{name}", action="store_true")
        parser.add_argument(f"--no-{name}", action="store_true")
    parser.add_argument("--dissipative-stress", choices=("forces", "walk"), default=None)
    benchmark.add_tuning_flags(parser)
    args = parser.parse_args()
    benchmark.apply_tuning_flags(args, parser)
    for name in ("block_sums", "block_rebuilds", "packed_gathers"):
        if getattr(args, name):
            benchmark.VARIANT[name] = True
        elif getattr(args, "no_" + name):
            benchmark.VARIANT[name] = False
    if args.dissipative_stress:
        benchmark.VARIANT["dissipative_stress"] = args.dissipative_stress
    cuda = ctypes.CDLL("libcuda.so.1")
    for blocks in (True, False):
        benchmark.VARIANT["system_blocks"] = blocks
        sim, wanted = benchmark._prepared(args.n, args.batch, args.device, relax_steps=50, warmup=20)
        packed = sim.packed_steps
        in_forces = sim.config.tuning.dissipative_stress == "forces"
        # threads a block: the lanes of one bubble, or whole blocks of one lane a bubble (warp sums)
        threads = sim.lanes if sim.lanes > 1 else (sim.sum_block or 256)
        kernels = {"pair_forces": (force_kernel(sim.dtype, sim.law, sim.lanes, sim.sum_block, sim.fast_math, packed,
                                                False, sim.plan.tuning.warp_totals), threads),
                   "pair_forces_bare": (force_kernel(sim.dtype, sim.law, sim.lanes, sim.sum_block, sim.fast_math,
                                                     packed, False, sim.plan.tuning.warp_totals,
                                                     False), threads),
                   "count_contacts": (count_kernel(sim.dtype, sim.law, sim.lanes, sim.fast_math, packed), threads)}
        if in_forces:  # the force walk that also gives the dissipative stress (the stress-reducing evaluation)
            kernels["pair_forces_dissipative"] = (force_kernel(sim.dtype, sim.law, sim.lanes, sim.sum_block,
                                                               sim.fast_math, packed, True,
                                                               sim.plan.tuning.warp_totals),
                                                  threads)
        packed = sim.packed_blocks
        if blocks:
            kernels = {"heun_system_blocks": (block_step_kernel(sim.dtype, sim.law, sim.fast_math, packed,
                                                                sim.block_rebuilds, sim.config.tuning.block_sums, in_forces,
                                                                sim.plan.tuning.block_warp_totals),
                                              block_threads(sim.n_per_system, sim.device))}
        if sim.neighbour_list.method == "all-pairs":
            kernels["build_list_all_pairs"] = (all_pairs_kernel(sim.dtype, ALL_PAIRS_LANES), ALL_PAIRS_LANES)
        for name, (kernel, threads) in kernels.items():
            if not kernel.module.execs:
                print(f"{name:22s} not loaded at this size (the one-lane walks of large systems: read their "
                      "registers from scripts/compile_cuda.py --cubin's cubins or scripts/dev/gpu_profile.sh)", flush=True)
            for (_, block_dim), module_exec in kernel.module.execs.items():
                try:
                    function = ctypes.c_void_p(module_exec.get_kernel_hooks(kernel).forward)
                except Exception:  # not compiled into this block size's module
                    continue
                values = {}
                for key, attribute in (("registers", NUM_REGS), ("local bytes", LOCAL_BYTES),
                                       ("shared bytes", SHARED_BYTES)):
                    out = ctypes.c_int()
                    cuda.cuFuncGetAttribute(ctypes.byref(out), attribute, function)
                    values[key] = out.value
                resident = ctypes.c_int()
                cuda.cuOccupancyMaxActiveBlocksPerMultiprocessor(ctypes.byref(resident), function, threads,
                                                                 ctypes.c_size_t(0))
                print(f"{name:22s} module block_dim {block_dim:4d}  launched with {threads:4d} threads: "
                      + ", ".join(f"{k} {v}" for k, v in values.items())
                      + f", resident blocks/SM {resident.value}", flush=True)


if __name__ == "__main__":
    wp.init()
    main()
