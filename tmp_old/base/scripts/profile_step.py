"""Where a step's time goes: the profile breakdown of the benchmark's step.

    python scripts/profile_step.py --device cuda:0 --sizes 256 87808 --steps 200
"""

import argparse

from warpfoam.benchmark import _prepared
from warpfoam.profiling import Profiler


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", nargs="+", type=int, default=[256, 1372])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--steps", type=int, default=100)
    args = parser.parse_args()
    for n in args.sizes:
        sim, wanted = _prepared(n, args.batch, args.device)
        sim.profiler = Profiler(sim.device)  # eager launches, synchronised per phase
        sim.step(args.steps, reduce=wanted)
        print(f"\nN = {n}, B = {args.batch}, {args.device}, {args.steps} steps "
              f"(list builds so far: {sim.neighbour_list.builds})")
        print(sim.profiler.table(args.steps * n * args.batch))


if __name__ == "__main__":
    main()
