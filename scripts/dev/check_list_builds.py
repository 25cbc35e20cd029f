"""Hunt for a rare wrong neighbour-list build: after every step of the plain
path (list rebuilt at every evaluation), compare the engine's contact numbers
with an O(N²) NumPy count, and stop at the first disagreement that is not
rounding.

A pair whose gap |r_ij| − (R_i + R_j) is within ``--rounding`` (relative) of
zero may be counted either way by float32 arithmetic; such disagreements are
counted and reported, not failed.

    python scripts/dev/check_list_builds.py --device cuda:0 --steps 6000

The benchmark's protocol (docs/bench/HISTORY.md, "Open problem"): 400 capped
relaxation steps, then shear at γ̇ = 0.01 with Δt = 0.02.
"""

import argparse

import numpy as np

import warpfoam as wf
from warpfoam.box import np_le_min_image
from warpfoam.plot import contact_numbers_of


def borderline_gap(i, pos, radii, L, offset):
    """Smallest relative |gap| between bubble i and any other bubble."""
    d = np_le_min_image(pos[i] - pos, L, offset)
    s = radii[i] + radii
    gap = np.abs(np.linalg.norm(d, axis=1) - s) / s
    gap[i] = np.inf
    return float(gap.min())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--n-bubbles", type=int, default=256)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--every", type=int, default=1, help="check every this many steps")
    parser.add_argument("--rounding", type=float, default=1e-6, help="relative gap counted as rounding")
    args = parser.parse_args()
    cfg = wf.EngineConfig(device=args.device, dt=0.02, skin=0.0, graph=False)
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=args.n_bubbles, gas_fraction=0.9, seed=0), cfg)
    sim.relax(400, time_step=0.05, max_displacement=0.02)
    sim.set_shear_rate(0.01)
    radii = sim.state()["radii"][0]
    L = sim.box_length_host[0]
    borderline = 0
    for step in range(0, args.steps, args.every):
        sim.step(args.every)
        sim.observe(wf.ObservableSet(stress=False, energy=False, contacts=True, max_force=False))
        pos = sim.positions_host()[0]
        offset = float(sim.systems.offset.numpy()[0])
        engine = sim.contact_numbers()[0]
        reference = contact_numbers_of(pos, radii, L, offset)
        bad = np.nonzero(engine != reference)[0]
        gaps = [borderline_gap(i, pos, radii, L, offset) for i in bad]
        if len(bad) and max(gaps) > args.rounding:
            i = bad[int(np.argmax(gaps))]
            print(f"step {step + args.every}: {len(bad)} bubbles disagree; bubble {i} at {pos[i]}, "
                  f"engine {engine[i]} vs {reference[i]}, nearest relative gap {max(gaps):.3g}, "
                  f"offset {offset:.6g}, L {L:.6g}", flush=True)
            return 1
        if len(bad):
            borderline += 1
            print(f"step {step + args.every}: {len(bad)} bubbles disagree at a pair within "
                  f"{max(gaps):.2g} of contact (rounding)", flush=True)
        if (step // args.every) % 500 == 0:
            print(f"step {step + args.every}: <n> = {engine.mean():.4f}, all {len(engine)} agree", flush=True)
    print(f"no disagreement beyond rounding in {args.steps} steps ({borderline} steps with a pair within "
          f"{args.rounding} of contact counted differently); final <n> = {engine.mean():.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
