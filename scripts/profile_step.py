"""Where a step's time goes: the profile breakdown of the benchmark's step,
its kernels launched one by one (no graphs, no system blocks: the phases of
a step that a replayed graph or a system block makes in one launch). With
``--as-planned`` the engine as its plan runs it (what ``warpfoam run
--profile`` times).

    python scripts/profile_step.py --device cuda:0 --sizes 256 87808 --steps 200
"""

import argparse

from warpfoam import benchmark
from warpfoam.profiling import Profiler


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", nargs="+", type=int, default=[256, 1372])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--as-planned", action="store_true",
                        help="graphs and system blocks where the plan has them (default: kernel by kernel)")
    args = parser.parse_args()
    if not args.as_planned:
        benchmark.VARIANT.update(graph=False, system_blocks=False)
    for n in args.sizes:
        sim, wanted = benchmark._prepared(n, args.batch, args.device)
        sim.profiler = Profiler(sim.device)
        sim.step(args.steps, reduce=wanted)
        print(f"\nN = {n}, B = {args.batch}, {args.device}, {args.steps} steps "
              f"(list builds so far: {sim.neighbour_list.builds})")
        print(sim.profiler.table(args.steps * n * args.batch))


if __name__ == "__main__":
    main()
