"""What fast single-precision math costs in accuracy: forces at one state
and a sheared trajectory, float32 against float64 on the same device. Run it
once plain and once with --fast-math (the option is per compiled module, so
one process holds one kind) and compare the two lines.

    python scripts/fast_math_error.py --device cuda:0 [--fast-math]
"""

import argparse
import importlib

import numpy as np
import warp as wp


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--n", type=int, default=1372)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--fast-math", action="store_true")
    args = parser.parse_args()
    import warpfoam as wf
    from warpfoam import benchmark

    if args.fast_math:
        for name in ("blocks", "dynamics", "forces", "neighbours", "observables", "ordering"):
            wp.set_module_options({"fast_math": True}, module=importlib.import_module(f"warpfoam.{name}"))
    start, _ = benchmark._prepared(args.n, 1, args.device, precision="float64", relax_steps=2000)
    state = start.state()
    runs = {}
    for precision in ("float64", "float32"):
        cfg = wf.EngineConfig(device=args.device, precision=precision, dt=benchmark.DT)
        sim = wf.Simulation(state["positions"], state["radii"], state["box_length"], cfg,
                            strain=state["strain"], shear_rate=benchmark.RATE)
        sim.observe()
        force = sim.forces().copy()
        sim.step(args.steps)
        runs[precision] = (force, sim.positions_host(), sim.observe()["stress"])
    (f64, r64, s64), (f32, r32, s32) = runs["float64"], runs["float32"]
    scale = np.abs(f64).max()
    print(f"fast_math={args.fast_math:d} N={args.n}: force error max {np.abs(f32 - f64).max() / scale:.2e} "
          f"(of max |F|), rms {np.sqrt(np.mean((f32 - f64) ** 2)) / np.sqrt(np.mean(f64 ** 2)):.2e}; after "
          f"{args.steps} steps max |dr| {np.abs(r32 - r64).max():.2e}, stress_xy {s32[0, 0, 1]:.6f} vs "
          f"{s64[0, 0, 1]:.6f} (float64)", flush=True)


if __name__ == "__main__":
    main()
