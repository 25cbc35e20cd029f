"""What fast single-precision math costs in accuracy on a GPU: forces at one
state and a sheared trajectory, float32 with IEEE math and with fast math,
each against float64 on the same device from the same state.

    python scripts/dev/fast_math_error.py --device cuda:0
"""

import argparse

import numpy as np


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--n", type=int, default=1372)
    parser.add_argument("--steps", type=int, default=500)
    args = parser.parse_args()
    import warpfoam as wf
    from warpfoam import benchmark

    start, _ = benchmark._prepared(args.n, 1, args.device, precision="float64", relax_steps=2000)
    state = start.state()
    runs = {}
    for name, precision, fast in (("float64", "float64", False), ("float32 IEEE", "float32", False),
                                  ("float32 fast", "float32", True)):
        cfg = wf.EngineConfig(device=args.device, precision=precision, dt=benchmark.DT, fast_math=fast)
        sim = wf.Simulation(state["positions"], state["radii"], state["box_length"], cfg,
                            strain=state["strain"], shear_rate=benchmark.RATE)
        assert sim.fast_math == (fast and sim.device.is_cuda)
        sim.observe()
        force = sim.forces().copy()
        sim.step(args.steps)
        runs[name] = (force, sim.positions_host(), sim.observe()["stress"])
    f64, r64, s64 = runs["float64"]
    scale = np.abs(f64).max()
    for name in ("float32 IEEE", "float32 fast"):
        f32, r32, s32 = runs[name]
        print(f"{name}, N={args.n}: force error max {np.abs(f32 - f64).max() / scale:.2e} (of max |F|), rms "
              f"{np.sqrt(np.mean((f32 - f64) ** 2)) / np.sqrt(np.mean(f64 ** 2)):.2e}; after {args.steps} steps "
              f"max |dr| {np.abs(r32 - r64).max():.2e}, stress_xy {s32[0, 0, 1]:.6f} (float64 {s64[0, 0, 1]:.6f})",
              flush=True)


if __name__ == "__main__":
    main()
