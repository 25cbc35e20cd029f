"""The rigorous law (5)-(8) against law (9): the engine's cost a step and the
time averages of a sheared foam, on one device.

    python scripts/dev/law_cost.py [--device cpu] [--seeds 2] [--strain 2]

Prints µs a step for each law (N = 256, φ = 0.9, γ̇τ_d = 0.1, Δt = 0.02;
the median of timed blocks after a warm-up), then −τ_xy, N1 and ⟨n⟩
averaged over strain 1 to --strain for each seed and law, from the same
relaxed start.
"""

import argparse
import time

import numpy as np

import warpfoam as wf


def build(law, seed, device):
    spec = wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, distribution="wide", seed=seed, shear_rate=0.1)
    cfg = wf.EngineConfig(law=law, dt=0.02, device=device, precision="float64",
                          observables=wf.ObservableSet(stress=True, contacts=True))
    return wf.Simulation.from_specs(spec, cfg)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--strain", type=float, default=2.0)
    args = parser.parse_args()
    for law in ("approximate", "rigorous"):
        sim = build(law, 0, args.device)
        sim.relax(3000, time_step=0.1, max_displacement=0.02)  # Heun steps from the FCC start blow up
        sim.step(200)
        blocks = []
        for _ in range(5):
            t0 = time.perf_counter()
            sim.step(500)
            sim.observe()
            blocks.append((time.perf_counter() - t0) / 500)
        print(f"{law:12s} {np.median(blocks) * 1e6:9.1f} µs a step (N = 256, {args.device}, float64)")
    steps_per_record, strain_per_step = 10, 0.1 * 0.02
    for seed in range(args.seeds):
        start = build("approximate", seed, args.device)
        start.relax(5000, time_step=0.1, max_displacement=0.02)
        state = start.checkpoint_state()
        for law in ("approximate", "rigorous"):
            sim = wf.Simulation.from_checkpoint_state(state, build(law, seed, args.device).config)
            sim.set_shear_rate(0.1)
            rows = []
            for k in range(int(round(args.strain / strain_per_step / steps_per_record))):
                sim.step(steps_per_record)
                if (k + 1) * steps_per_record * strain_per_step >= 1.0:
                    o = sim.observe()
                    s = o["stress"][0]
                    rows.append((-s[1, 0], s[0, 0] - s[1, 1], o["mean_contacts"][0]))
            m = np.mean(rows, axis=0)
            print(f"seed {seed} {law:12s} -tau_xy {m[0]:.4f}  N1 {m[1]:+.4f}  <n> {m[2]:.3f}  ({len(rows)} records)")


if __name__ == "__main__":
    main()
