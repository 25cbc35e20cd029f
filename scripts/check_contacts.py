"""Contact numbers of the engine against an O(N²) NumPy count, on a device.

    python scripts/check_contacts.py --device cuda:0 --sizes 256 10976 --skins 0 0.3
"""

import argparse

import numpy as np

import warpfoam as wf
from warpfoam.plot import contact_numbers_of


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--sizes", nargs="+", type=int, default=[256])
    parser.add_argument("--skins", nargs="+", type=float, default=[0.0, 0.3])
    parser.add_argument("--relax", type=int, default=300)
    args = parser.parse_args()
    for n in args.sizes:
        for skin in args.skins:
            cfg = wf.EngineConfig(device=args.device, skin=skin, graph=False, dt=0.02)
            sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=n, gas_fraction=0.9, seed=0), cfg)
            sim.relax(args.relax, time_step=0.1, max_displacement=0.02)
            sim.observe()
            pos = sim.positions_host()[0]
            radii = sim.state()["radii"][0]
            L = sim.box_length_host[0]
            off = float(sim.offset.numpy()[0])
            n_ref = contact_numbers_of(pos, radii, L, off)
            n_eng = sim.contact_numbers()[0]
            bad = np.nonzero(n_ref != n_eng)[0]
            print(f"N={n} skin={skin} dims={sim.neighbour_list.dims} capacity={sim.neighbour_list.capacity} "
                  f"<n> engine {n_eng.mean():.3f} numpy {n_ref.mean():.3f} mismatches {len(bad)}"
                  + (f" e.g. bubble {bad[0]}: {n_eng[bad[0]]} vs {n_ref[bad[0]]} at {pos[bad[0]]}" if len(bad) else ""),
                  flush=True)


if __name__ == "__main__":
    main()
