"""The quasi-static limit against the slowest dynamics: athermal quasi-static
shear (an affine strain step, then FIRE to a force tolerance) and the model's
dynamics at low rates, from the same relaxed states (docs/ACCURACY.md).

    python scripts/quasistatic.py [--device cpu] [--seeds 2] [--gas-fraction 0.95]
        [--strain 0.6] [--strain-step 0.01] [--rates 1e-3 1e-2] [--json FILE] [--plot FILE]

N = 256, wide distribution, law (9), float64. Each seed's FCC start is
relaxed (``equilibrate``, max |F| < 1e-6) once; AQS and each rate start from
that state. Printed for each: the peak of −τ_xy (the yield stress of Fig. 3)
and its mean over the second half of the strain, the mean over the seeds
with their spread; the AQS minima that did not reach the tolerance are
counted (law (9)'s forces jump as contacts form: quasistatic.fire_minimize).
"""

import argparse
import dataclasses
import json
import time

import numpy as np

import warpfoam as wf
from warpfoam.quasistatic import aqs_shear


def relaxed(seed, args):
    spec = wf.SystemSpec(n_bubbles=256, gas_fraction=args.gas_fraction, distribution="wide", seed=seed)
    sim = wf.Simulation.from_specs(spec, wf.EngineConfig(precision="float64", device=args.device))
    wf.equilibrate(sim, tolerance=1e-6, max_steps=100_000, time_step=0.1)
    return sim.checkpoint_state(), sim.config


def dynamics(state, config, rate, strain):
    dt = min(0.02, 0.01 / rate)
    sim = wf.Simulation.from_checkpoint_state(state, dataclasses.replace(config, dt=dt))
    every = max(1, int(round(0.01 / (rate * dt))))
    series = wf.shear(sim, rate, strain=strain, record_every=every)
    return series["strain"][:, 0], -series["shear_stress"][:, 0]


def summarise(strain, stress, total):
    late = strain >= total / 2
    return float(stress.max()), float(stress[late].mean())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--gas-fraction", type=float, default=0.95)
    parser.add_argument("--strain", type=float, default=0.6)
    parser.add_argument("--strain-step", type=float, default=0.01)
    parser.add_argument("--tolerance", type=float, default=1e-5, help="FIRE's force tolerance (F0)")
    parser.add_argument("--rates", type=float, nargs="+", default=[1e-3, 1e-2])
    parser.add_argument("--json")
    parser.add_argument("--plot")
    args = parser.parse_args()
    out = {"device": args.device, "gas_fraction": args.gas_fraction, "strain": args.strain,
           "strain_step": args.strain_step, "tolerance": args.tolerance, "runs": []}
    for seed in range(args.seeds):
        state, config = relaxed(seed, args)
        t0 = time.perf_counter()
        sim = wf.Simulation.from_checkpoint_state(state, config)
        aqs = aqs_shear(sim, strain=args.strain, strain_step=args.strain_step, force_tolerance=args.tolerance)
        seconds = time.perf_counter() - t0
        curve = (aqs["strain"][:, 0], -aqs["shear_stress"][:, 0])
        out["runs"].append({"seed": seed, "protocol": "AQS", "strain": curve[0].tolist(), "stress": curve[1].tolist(),
                            "seconds": seconds, "unconverged": int((~aqs["converged"]).sum()),
                            "fire_steps": int(aqs["fire_steps"].sum()),
                            "residual_max": float(aqs["max_force"].max()),
                            "recounted": aqs["recounted"][:, 0].tolist()})
        print(f"seed {seed} AQS: peak {curve[1].max():.4f}, late mean {summarise(*curve, args.strain)[1]:.4f}, "
              f"{out['runs'][-1]['unconverged']} of {len(curve[0])} minima above the tolerance "
              f"(largest residual {out['runs'][-1]['residual_max']:.2g}), {seconds:.0f} s", flush=True)
        for rate in args.rates:
            t0 = time.perf_counter()
            s, tau = dynamics(state, config, rate, args.strain)
            out["runs"].append({"seed": seed, "protocol": f"{rate:g}", "strain": s.tolist(), "stress": tau.tolist(),
                                "seconds": time.perf_counter() - t0})
            peak, late = summarise(s, tau, args.strain)
            print(f"seed {seed} γ̇τ_d = {rate:g}: peak {peak:.4f}, late mean {late:.4f}, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
    out["summary"] = {}
    for protocol in ["AQS"] + [f"{r:g}" for r in args.rates]:
        runs = [r for r in out["runs"] if r["protocol"] == protocol]
        peaks, lates = zip(*(summarise(np.array(r["strain"]), np.array(r["stress"]), args.strain) for r in runs))
        out["summary"][protocol] = {"peak": float(np.mean(peaks)), "peak_spread": float(np.ptp(peaks)),
                                    "late": float(np.mean(lates)), "late_spread": float(np.ptp(lates))}
        print(f"{protocol:>6}: peak −τ_xy {np.mean(peaks):.4f} (spread {np.ptp(peaks):.4f}), "
              f"mean over γ ≥ {args.strain / 2:g}: {np.mean(lates):.4f} (spread {np.ptp(lates):.4f})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7.5, 5), constrained_layout=True)
        colours = {"AQS": "k"}
        palette = iter(plt.cm.viridis(np.linspace(0.15, 0.85, len(args.rates))))
        for r in args.rates:
            colours[f"{r:g}"] = next(palette)
        for run in out["runs"]:
            label = (("AQS (FIRE)" if run["protocol"] == "AQS" else f"γ̇τ_d = {run['protocol']}")
                     if run["seed"] == 0 else None)
            ax.plot(run["strain"], run["stress"], color=colours[run["protocol"]], lw=1.6 if run["protocol"] == "AQS"
                    else 1.0, ls="-" if run["seed"] == 0 else "--", label=label)
        ax.set_xlabel("strain γ")
        ax.set_ylabel("−τ_xy")
        ax.set_title(f"start-up shear, φ = {args.gas_fraction:g}, N = 256, wide, law (9): quasi-static against "
                     f"dynamics\n(seeds: solid 0, dashed 1)", fontsize=10)
        ax.legend()
        ax.grid(alpha=0.3)
        fig.savefig(args.plot, dpi=120)


if __name__ == "__main__":
    main()
