"""Where the time of system blocks goes: wall time per step, the blocks
kernel's device time per step (CUDA events), list builds and launches in the
timed steps, with the stress reduced every step and with nothing reduced.

    python scripts/dev/block_probe.py --device cuda:0 --batches 1 64 512
"""

import argparse


from kernel_times import timed_steps  # scripts/ is on the path when run as a script
from warpfoam import benchmark


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--n", type=int, default=256)
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 64, 512])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--no-blocks", action="store_true")
    args = parser.parse_args()
    benchmark.VARIANT["system_blocks"] = not args.no_blocks
    for batch in args.batches:
        sim, wanted = benchmark._prepared(args.n, batch, args.device, relax_steps=3000)
        for reduce in (wanted, None):
            builds, launches = sim.neighbour_list.builds, sim.launch_counts["heun_system_blocks"]
            every = int(sim.flags.every_partner_steps.numpy().sum())
            wall, per = timed_steps(sim, args.steps, reduce)
            per = {name: ms / args.steps * 1e3 for name, (ms, _) in per.items()}
            top = sorted(per.items(), key=lambda kv: -kv[1])[:4]
            print(f"N={args.n} B={batch} stress={reduce is not None:d} wall {wall:7.1f} us/step  "
                  f"device {sum(per.values()):7.1f} us/step  builds {(sim.neighbour_list.builds - builds) / 2} "
                  f"launches {(sim.launch_counts['heun_system_blocks'] - launches) / 2} "
                  f"every-partner {int(sim.flags.every_partner_steps.numpy().sum()) - every} | "
                  + ", ".join(f"{k} {v:.1f}" for k, v in top), flush=True)


if __name__ == "__main__":
    main()
