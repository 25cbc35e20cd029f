"""How far a batch's trajectories drift from single systems' on a device, step
by step: the plain path on the device against the plain path on the CPU, and
the fast paths (graphs, system blocks) against the device's plain path, for
the batch of tests/test_fast_paths.py (violent start from the lattice) and
for the same systems relaxed first.

    python scripts/dev/gpu_batch_check.py --device cuda:0
"""

import argparse

import numpy as np

import warpfoam as wf

PLAIN = dict(skin=0.0, graph=False, system_blocks=False)
SPECS = [wf.SystemSpec(n_bubbles=108, gas_fraction=phi, seed=s, distribution=d)
         for phi, s, d in ((0.85, 1, "wide"), (0.95, 2, "narrow"), (0.8, 3, "wide"))]
RATES = [0.5, 0.05, 2.0]


def run(specs, device, path, steps, relaxed):
    sim = wf.Simulation.from_specs(specs, wf.EngineConfig(device=device, precision="float64", dt=0.02, **path))
    if relaxed:
        sim.relax(100, time_step=0.05, max_displacement=0.02)
    sim.set_shear_rate([RATES[SPECS.index(s)] for s in specs])
    sim.step(steps)
    return sim.positions_host()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    args = parser.parse_args()
    for relaxed in (False, True):
        for steps in (1, 10, 30, 100):
            cpu = [run([s], "cpu", PLAIN, steps, relaxed)[0] for s in SPECS]
            dev = [run([s], args.device, PLAIN, steps, relaxed)[0] for s in SPECS]
            line = [f"relaxed={relaxed:d} steps={steps:3d}"]
            line.append("dev-cpu " + " ".join(f"{np.abs(d - c).max():.1e}" for d, c in zip(dev, cpu)))
            for name, path in (("graph", dict(skin=0.3, graph=True, system_blocks=False)),
                               ("blocks", dict(skin=0.3, system_blocks=True)),
                               ("blocks1", dict(skin=0.3, system_blocks=True))):
                if name == "blocks1":  # each system alone as system blocks
                    got = [run([s], args.device, path, steps, relaxed)[0] for s in SPECS]
                else:
                    got = run(SPECS, args.device, path, steps, relaxed)
                line.append(f"{name}-dev " + " ".join(f"{np.abs(g - d).max():.1e}" for g, d in zip(got, dev)))
            print(" | ".join(line), flush=True)


if __name__ == "__main__":
    main()
