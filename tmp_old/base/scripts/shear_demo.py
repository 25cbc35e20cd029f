"""A small start-up-of-shear run on the CPU: 256 bubbles at φ = 0.9.

Relaxes the FCC start at γ̇ = 0, shears at γ̇τ_d = 0.1 to a strain of 2 and
prints the stress response (the paper's Figs. 3–5 in miniature).

    python scripts/shear_demo.py [--device cpu] [--precision float32]
"""

import argparse
import time

import numpy as np

import warpfoam as wf


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="float32", choices=["float32", "float64"])
    parser.add_argument("--strain", type=float, default=2.0)
    args = parser.parse_args()

    config = wf.EngineConfig(dt=0.02, device=args.device, precision=args.precision)
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, distribution="wide", seed=1), config)
    t0 = time.perf_counter()
    relaxed = wf.equilibrate(sim, tolerance=1e-3, max_steps=20_000, check_every=500, time_step=0.1)
    t1 = time.perf_counter()
    print(f"equilibrated: converged={relaxed.converged} after {relaxed.steps} steps, "
          f"max|F| = {relaxed.max_force[0]:.2e} ({t1 - t0:.1f} s)")
    series = wf.shear(sim, 0.1, strain=args.strain, record_every=25)
    t2 = time.perf_counter()
    print(f"sheared to strain {series['strain'][-1, 0]:.2f} in {series['step'][-1] - series['step'][0]} steps ({t2 - t1:.1f} s)\n")
    print(f"{'strain':>7} {'tau_xy':>10} {'N1':>10} {'N2':>10} {'E/bubble':>10} {'<n>':>6}")
    for k in range(0, len(series["step"]), 2):
        print(f"{series['strain'][k, 0]:7.3f} {series['shear_stress'][k, 0]:10.5f} {series['n1'][k, 0]:10.5f} "
              f"{series['n2'][k, 0]:10.5f} {series['energy_per_bubble'][k, 0]:10.5f} {series['mean_contacts'][k, 0]:6.2f}")
    late = series["strain"][:, 0] >= 1.0
    if late.any():
        print(f"\nsteady state (strain >= 1): <tau_xy> = {np.mean(series['shear_stress'][late, 0]):.5f} sigma/<R>, "
              f"viscosity = {np.mean(series['viscosity'][late, 0]):.4f}")


if __name__ == "__main__":
    main()
