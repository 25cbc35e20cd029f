"""The adaptive Heun integrator against fixed steps at equal error
(docs/ACCURACY.md, "Adaptive steps").

    python scripts/adaptive_vs_fixed.py [--device cpu] [--seeds 2] [--fractions 0.8 0.95]
        [--rates 0.1 3] [--horizon 0.1] [--json FILE] [--plot FILE]

Each case (N = 256, wide, law (9), float64, a gas fraction φ and a rate
γ̇τ_d) relaxes its seeds, shears them for a strain of 0.3 at the rate's
default Δt = min(0.02, 0.01/γ̇τ_d) into steady flow, and from that one state
follows a strain of ``--horizon`` with fixed Heun steps (Δt × 2, 1, 1/2,
1/4, 1/8, 1/16, 1/32) and with the adaptive integrator (largest step ≤ 4 Δt, tolerances
1e-3 to 3e-6 ⟨R⟩), all seeds in one batch. The error of each: the RMS
distance of the bubbles from a run of Δt/256, at the end. The cost: force
evaluations a system (two a Heun step or attempt; for the adaptive steps
the mean of the systems' own attempts, what each would make alone — in a
batch every system is evaluated until the slowest arrives, recorded as
``batch_evaluations``) and the seconds of the stretch (the device named). A choice beats another where it reaches a
smaller error for fewer evaluations.
"""

import argparse
import json
import platform
import time

import numpy as np

import warpfoam as wf
from warpfoam.config import AdaptiveConfig

FIXED = (2.0, 1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125)
TOLERANCES = (1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6)


def default_dt(rate):
    return min(0.02, 0.01 / rate)


def flowing_start(fraction, rate, seeds, device):
    specs = [wf.SystemSpec(n_bubbles=256, gas_fraction=fraction, distribution="wide", seed=s, shear_rate=rate)
             for s in range(seeds)]
    config = wf.EngineConfig(precision="float64", device=device, dt=default_dt(rate))
    sim = wf.Simulation.from_specs(specs, config)
    wf.equilibrate(sim, tolerance=1e-3, max_steps=20000, check_every=10, time_step=0.1, max_displacement=0.02)
    sim.set_shear_rate(rate)
    sim.step(int(round(0.3 / (rate * config.dt))))
    return sim.checkpoint_state()


def follow(state, rate, duration, device, *, dt, integrator="heun", tolerance=None):
    """(positions at the end (B, N, 3), box lengths, evaluations a system, seconds, counts or None)."""
    adaptive = AdaptiveConfig(tolerance=tolerance) if tolerance is not None else AdaptiveConfig()
    config = wf.EngineConfig(precision="float64", device=device, dt=dt, integrator=integrator, adaptive=adaptive)
    sim = wf.Simulation.from_checkpoint_state(state, config)
    sim.set_shear_rate(rate)
    sim.observe()  # compiled, the list built, before the clock
    steps = int(round(duration / dt))
    if abs(steps * dt - duration) > 1e-9 * duration:
        raise ValueError(f"dt = {dt} does not divide the horizon {duration}")
    t0 = time.perf_counter()
    sim.step(steps)
    sim.positions_host()  # the device done
    seconds = time.perf_counter() - t0
    if integrator == "adaptive":
        counts = sim.adaptive.counts
        evaluations = 2.0 * float(np.mean(counts[:, 0] + counts[:, 1]))
        return sim.positions_host(), sim.box_length_host, evaluations, seconds, counts.tolist()
    return sim.positions_host(), sim.box_length_host, 2.0 * steps, seconds, None


def rms_error(positions, reference, box):
    d = positions - reference
    d -= box[:, None, None] * np.round(d / box[:, None, None])
    return float(np.sqrt((d ** 2).sum(-1).mean()))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.8, 0.95])
    parser.add_argument("--rates", type=float, nargs="+", default=[0.1, 3.0])
    parser.add_argument("--horizon", type=float, default=0.1, help="strain followed from the flowing state")
    parser.add_argument("--json", default="")
    parser.add_argument("--plot", default="")
    args = parser.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    device_name = wp.get_device(args.device).name if args.device != "cpu" else platform.processor() or "cpu"
    results = {"device": args.device, "device_name": device_name, "seeds": args.seeds, "horizon": args.horizon,
               "n_bubbles": 256, "cases": []}
    for fraction in args.fractions:
        for rate in args.rates:
            dt = default_dt(rate)
            duration = args.horizon / rate
            state = flowing_start(fraction, rate, args.seeds, args.device)
            reference, box, *_ = follow(state, rate, duration, args.device, dt=dt / 256)
            case = {"gas_fraction": fraction, "rate": rate, "dt": dt, "duration": duration, "fixed": [],
                    "adaptive": []}
            for factor in FIXED:
                p, _, evaluations, seconds, _ = follow(state, rate, duration, args.device, dt=dt * factor)
                row = {"dt": dt * factor, "error": rms_error(p, reference, box), "evaluations": evaluations,
                       "seconds": seconds}
                case["fixed"].append(row)
                print(f"φ={fraction:<5g} γ̇τ_d={rate:<5g} fixed    Δt={dt * factor:<9.4g} error {row['error']:.3e}"
                      f"  evaluations {evaluations:7.0f}  {seconds:7.3f} s", flush=True)
            for tolerance in TOLERANCES:
                largest = duration / np.ceil(duration / (4 * dt) - 1e-9)  # ≤ 4Δt, dividing the horizon
                p, _, evaluations, seconds, counts = follow(state, rate, duration, args.device, dt=largest,
                                                            integrator="adaptive", tolerance=tolerance)
                counts = np.array(counts)
                row = {"tolerance": tolerance, "error": rms_error(p, reference, box), "evaluations": evaluations,
                       "batch_evaluations": 2.0 * float(counts[:, :2].sum(axis=1).max()),
                       "seconds": seconds, "kept": counts[:, 0].tolist(), "undone": counts[:, 1].tolist(),
                       "contacts_changed": counts[:, 2].tolist()}
                case["adaptive"].append(row)
                print(f"φ={fraction:<5g} γ̇τ_d={rate:<5g} adaptive tol={tolerance:<7.1g} error {row['error']:.3e}"
                      f"  evaluations {evaluations:7.0f}  {seconds:7.3f} s  undone "
                      f"{counts[:, 1].sum() / max(1, counts[:, :2].sum()):.0%}, attempts with a contact change "
                      f"{counts[:, 2].sum() / max(1, counts[:, :2].sum()):.0%}", flush=True)
            results["cases"].append(case)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    if args.plot:
        plot(results, args.plot)


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = results["cases"]
    fig, axes = plt.subplots(1, len(cases), figsize=(4.2 * len(cases), 3.8), squeeze=False)
    for ax, case in zip(axes[0], cases):
        fixed, adaptive = case["fixed"], case["adaptive"]
        ax.loglog([r["evaluations"] for r in fixed], [r["error"] for r in fixed], "o-", color="C0",
                  label="fixed Δt")
        for r in fixed:
            ax.annotate(f"{r['dt'] / case['dt']:g}Δt", (r["evaluations"], r["error"]), fontsize=7,
                        textcoords="offset points", xytext=(3, 3), color="C0")
        ax.loglog([r["evaluations"] for r in adaptive], [r["error"] for r in adaptive], "s-", color="C3",
                  label="adaptive")
        for r in adaptive:
            ax.annotate(f"{r['tolerance']:g}", (r["evaluations"], r["error"]), fontsize=7,
                        textcoords="offset points", xytext=(3, -9), color="C3")
        ax.set_title(f"φ = {case['gas_fraction']:g}, γ̇τ_d = {case['rate']:g}", fontsize=10)
        ax.set_xlabel("force evaluations per system")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel(f"RMS position error after strain {results['horizon']:g} (⟨R⟩)")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"adaptive Heun against fixed steps, N = 256, law (9), float64 ({results['device_name']})",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
