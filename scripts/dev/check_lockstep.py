"""Step a run on one device and, from the same state, on the CPU plain path;
compare after every block of steps. A block that departs by more than
round-off locates the step that goes wrong.

    python scripts/dev/check_lockstep.py --device cuda:0 --steps 6000 --out /tmp/out

The protocol is the benchmark's (docs/PERFORMANCE.md): 400 capped relaxation
steps, then shear at γ̇ = 0.01 with Δt = 0.02. The device run uses the
engine configuration given (``--skin``, ``--graph``); the CPU reference is
the plain path in the same precision. The state before the first bad block
is saved to ``--out``/lockstep_bad.npz.
"""

import argparse
import os

import numpy as np

import warpfoam as wf
from warpfoam.box import np_le_min_image


def copy_state(src, dst):
    # positions through the given order: the two may store their bubbles in different orders
    dst.bubbles.positions.assign(src.positions_engine().reshape(-1, 3)[dst.bubble_order.host()])
    for name in ("strain", "offset64", "offset"):
        getattr(dst.systems, name).assign(getattr(src.systems, name).numpy())
    dst.time = src.time


def departure(a, b):
    L = a.box_length_host[0]
    off = float(a.systems.offset64.numpy()[0])
    d = np_le_min_image(a.positions_host()[0] - b.positions_host()[0], L, off)
    return float(np.abs(d).max())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--n-bubbles", type=int, default=256)
    parser.add_argument("--relax", type=int, default=400)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--skin", type=float, default=0.0)
    parser.add_argument("--graph", action="store_true")
    parser.add_argument("--precision", default="float32")
    parser.add_argument("--tolerance", type=float, default=1e-3)
    parser.add_argument("--out", default=os.environ.get("OUT", "."))
    args = parser.parse_args()
    spec = wf.SystemSpec(n_bubbles=args.n_bubbles, gas_fraction=0.9, seed=0)
    dev = wf.Simulation.from_specs(spec, wf.EngineConfig(device=args.device, dt=0.02, skin=args.skin,
                                                         graph=args.graph, precision=args.precision))
    ref = wf.Simulation.from_specs(spec, wf.EngineConfig(device="cpu", dt=0.02, skin=0.0, graph=False,
                                                         precision=args.precision))
    phases = [("relax", args.relax), ("shear", args.steps)]
    worst = {}
    for phase, n in phases:
        if phase == "shear":
            dev.set_shear_rate(0.01)
            ref.set_shear_rate(0.01)
        worst[phase] = 0.0
        for start in range(0, n, args.every):
            k = min(args.every, n - start)
            before = dev.checkpoint_state()
            copy_state(dev, ref)
            if phase == "relax":
                dev.relax(k, time_step=0.05, max_displacement=0.02)
                ref.relax(k, time_step=0.05, max_displacement=0.02)
            else:
                dev.step(k)
                ref.step(k)
            gap = departure(dev, ref)
            worst[phase] = max(worst[phase], gap)
            if gap > args.tolerance:
                path = os.path.join(args.out, "lockstep_bad.npz")
                after = {f"{who}_{name}": value for who, sim in (("dev", dev), ("ref", ref))
                         for name, value in (("positions", sim.positions_host()[0]),
                                             ("contacts", sim.contact_numbers()[0]),
                                             ("forces", sim.forces()[0]),
                                             ("neighbour_count", sim.neighbour_list.neighbour_count.numpy()))}
                np.savez(path, phase=phase, step=start + k, **before, **after)
                # a race would not repeat itself: step again from the same state
                repeats = []
                for _ in range(3):
                    again = wf.Simulation.from_checkpoint_state(before, dev.config)
                    if phase == "relax":
                        again.relax(k, time_step=0.05, max_displacement=0.02)
                    else:
                        again.set_shear_rate(0.01)
                        again.step(k)
                    repeats.append(departure(again, dev))
                print(f"repeats from the saved state depart from the first device run by {repeats}", flush=True)
                print(f"{phase} step {start + k}: the {args.device} run departs from the CPU by {gap:.3g} "
                      f"(contacts {dev.contact_numbers().sum()} vs {ref.contact_numbers().sum()}); "
                      f"state before saved to {path}", flush=True)
                return 1
            if (start // args.every) % max(1, 500 // args.every) == 0:
                n_mean = dev.contact_numbers().mean()
                print(f"{phase} step {start + k}: worst departure so far {worst[phase]:.3g}, <n> = {n_mean:.4f}",
                      flush=True)
    print(f"no departure beyond {args.tolerance} (worst: relax {worst['relax']:.3g}, shear {worst['shear']:.3g}); "
          f"final <n> = {dev.contact_numbers().mean():.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
