"""Hunt for a rare wrong neighbour-list build: after every step of the plain
path (list rebuilt at every evaluation), compare the engine's contact numbers
with an O(N²) NumPy count, and stop at the first disagreement.

    python scripts/check_list_builds.py --device cuda:0 --steps 6000

The benchmark's protocol (docs/PERFORMANCE.md, "Open problem"): 400 capped
relaxation steps, then shear at γ̇ = 0.01 with Δt = 0.02.
"""

import argparse

import numpy as np

import warpfoam as wf
from warpfoam.plot import contact_numbers_of


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--n-bubbles", type=int, default=256)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--every", type=int, default=1, help="check every this many steps")
    args = parser.parse_args()
    cfg = wf.EngineConfig(device=args.device, dt=0.02, skin=0.0, graph=False)
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=args.n_bubbles, gas_fraction=0.9, seed=0), cfg)
    sim.relax(400, time_step=0.05, max_displacement=0.02)
    sim.set_shear_rate(0.01)
    radii = sim.state()["radii"][0]
    L = sim.box_length_host[0]
    for step in range(0, args.steps, args.every):
        sim.step(args.every)
        sim.observe(wf.ObservableSet(stress=False, energy=False, contacts=True, max_force=False))
        pos = sim.positions_host()[0]
        offset = float(sim.offset.numpy()[0])
        engine = sim.contact_numbers()[0]
        reference = contact_numbers_of(pos, radii, L, offset)
        bad = np.nonzero(engine != reference)[0]
        if len(bad):
            i = bad[0]
            print(f"step {step + args.every}: {len(bad)} bubbles disagree; bubble {i} at {pos[i]}, "
                  f"engine {engine[i]} vs {reference[i]}, offset {offset:.6g}, L {L:.6g}", flush=True)
            return 1
        if (step // args.every) % 500 == 0:
            print(f"step {step + args.every}: <n> = {engine.mean():.4f}, all {len(engine)} agree", flush=True)
    print(f"no disagreement in {args.steps} steps; final <n> = {engine.mean():.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
