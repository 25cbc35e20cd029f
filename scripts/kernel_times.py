"""Device time of each kernel and memory operation of the benchmark's step,
from CUDA events (``wp.timing_begin``), next to the wall time per step.

    python scripts/kernel_times.py --device cuda:0 --sizes 256 87808 702464

Kernels are launched one by one (no graphs) so that each is timed on its own;
the sum of their device times against the wall time says how much of a step
is launch latency and host work.

``--profile-steps K`` then runs K more steps between ``cuProfilerStart`` and
``cuProfilerStop``, so that a profiler started with ``--profile-from-start
off`` (Nsight Compute: ``scripts/dev/gpu_profile.sh``) sees those steps alone.
"""

import argparse
import collections
import ctypes
import time

import warp as wp

from warpfoam import benchmark


def timed_steps(sim, steps, reduce):
    """(wall µs per step of ``steps`` steps, {kernel: [device ms, calls]} of
    ``steps`` more, from CUDA events)."""
    wp.synchronize_device(sim.device)
    t0 = time.perf_counter()
    sim.step(steps, reduce=reduce)
    wp.synchronize_device(sim.device)
    wall = (time.perf_counter() - t0) / steps * 1e6
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    sim.step(steps, reduce=reduce)
    per = collections.defaultdict(lambda: [0.0, 0])
    for r in wp.timing_end():
        name = r.name.split("__")[-1] if "__" in r.name else r.name
        per[name][0] += r.elapsed
        per[name][1] += 1
    return wall, per


def profiled_steps(sim, steps, reduce):
    """``steps`` steps inside the CUDA profiler's range (driver API)."""
    cuda = ctypes.CDLL("libcuda.so.1")
    wp.synchronize_device(sim.device)
    with wp.ScopedDevice(sim.device):
        if cuda.cuProfilerStart() != 0:
            raise RuntimeError("cuProfilerStart failed")
        sim.step(steps, reduce=reduce)
        wp.synchronize_device(sim.device)
        cuda.cuProfilerStop()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--sizes", nargs="+", type=int, default=[256, 87808])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--profile-steps", type=int, default=0,
                        help="then this many steps inside cuProfilerStart/Stop")
    parser.add_argument("--no-block-sums", action="store_true", help="each bubble adds its own per-system sums")
    parser.add_argument("--dissipative-stress", choices=("forces", "walk"), default=None,
                        help="how the dissipative stress is reduced (default: the engine's)")
    parser.add_argument("--list-rebuilds", choices=("auto", "host", "device"), default=None,
                        help="who decides the list's rebuilds (default: the engine's)")
    parser.add_argument("--packed-gathers", action="store_true", help="every walk gathers (x, y, z, R) points")
    benchmark.add_tuning_flags(parser)
    args = parser.parse_args()
    benchmark.apply_tuning_flags(args, parser)
    benchmark.VARIANT["graph"] = False
    if args.dissipative_stress:
        benchmark.VARIANT["dissipative_stress"] = args.dissipative_stress
    if args.list_rebuilds:
        benchmark.VARIANT["list_rebuilds"] = args.list_rebuilds
    if args.no_block_sums:
        benchmark.VARIANT["block_sums"] = False
    if args.packed_gathers:
        benchmark.VARIANT["packed_gathers"] = True
    for n in args.sizes:
        sim, wanted = benchmark._prepared(n, args.batch, args.device, relax_steps=3000)
        builds = sim.neighbour_list.builds
        wall, per = timed_steps(sim, args.steps, wanted)
        total = sum(v[0] for v in per.values()) * 1e3 / args.steps
        print(f"N = {n} x B = {args.batch}: wall {wall:.1f} us/step (eager), device {total:.1f} us/step, "
              f"{sim.neighbour_list.builds - builds} list builds in {2 * args.steps} steps")
        for name, (ms, count) in sorted(per.items(), key=lambda kv: -kv[1][0]):
            print(f"  {name:<40} {ms * 1e3 / args.steps:9.2f} us/step  {count / args.steps:5.2f} calls/step")
        if args.profile_steps:
            profiled_steps(sim, args.profile_steps, wanted)


if __name__ == "__main__":
    main()
