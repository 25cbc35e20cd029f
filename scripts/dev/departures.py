"""Where warpfoam departs from the paper, and whether it matters: at φ = 0.95,
N = 256, γ̇τ_d = 0.1 and 0.01, both distributions, 3 seeds, strain 3 from the
relaxed FCC start —

* the clamp of n in fits (10)–(11) to Table 1's range [2, 20] against the
  widest range the fits allow, [1, 26];
* the equilibration: capped forward Euler (warpfoam's) against the model's
  own Heun steps at γ̇ = 0 after 500 capped steps (the paper does not say
  how it relaxed; Heun from the FCC start blows up in its first step);
* the stress entry: τ[y, x] (the traction, warpfoam's) against τ[x, y];

printing the start-up maximum of −τ_xy (strain ≤ 1), its steady mean (strain
1–3), ⟨n⟩, and the fraction of bubbles whose n lies outside [2, 20].

    python scripts/dev/departures.py [--json out.json]
"""

import argparse
import json

import numpy as np

import warpfoam as wf
from warpfoam.laws import ApproximateLaw
from warpfoam.observables import ObservableSet

PHI, N, SEEDS, STRAIN = 0.95, 256, (0, 1, 2), 3.0


def relaxed(dist, law, how):
    specs = [wf.SystemSpec(n_bubbles=N, gas_fraction=PHI, distribution=dist, seed=s) for s in SEEDS]
    config = wf.EngineConfig(law=law, dt=0.02, precision="float64", device="cpu",
                             observables=ObservableSet(histogram=True))
    sim = wf.Simulation.from_specs(specs, config)
    if how == "euler":
        status = wf.equilibrate(sim, tolerance=1e-3, max_steps=20000).status
    else:
        # the model's own Heun steps at zero shear, to the same tolerance; from
        # the FCC start they blow up at once (|w| dt = 0.42 <R> in the first
        # step at phi = 0.95), so 500 capped steps take the worst overlaps first
        sim.relax(500, time_step=0.1, max_displacement=0.02)
        sim.set_shear_rate(0.0)
        status = "max_steps"
        for _ in range(200):
            sim.step(100)
            if sim.observe()["max_force"].max() < 1e-3:
                status = "converged"
                break
    return sim, status


def measure(sim, rate):
    every = max(1, round(0.01 / (rate * 0.02)))
    s = wf.shear(sim, rate, strain=STRAIN, record_every=every)
    strain = np.abs(s["strain"] - s["strain"][0])
    tau_yx, tau_xy = -s["stress"][:, :, 1, 0], -s["stress"][:, :, 0, 1]
    early, late = strain[:, 0] <= 1.0, strain[:, 0] >= 1.0
    hist = s["contact_histogram"][late]  # P(n) of each record and system
    outside = float(np.mean(hist[..., :2].sum(-1) + hist[..., 21:].sum(-1)))
    per_seed = {"peak": tau_yx[early].max(axis=0), "steady": tau_yx[late].mean(axis=0),
                "peak_xy": tau_xy[early].max(axis=0), "steady_xy": tau_xy[late].mean(axis=0),
                "mean_contacts": s["mean_contacts"][late].mean(axis=0)}
    out = {"outside_2_20": outside}
    for key, values in per_seed.items():  # the mean over seeds and its standard error
        out[key] = float(values.mean())
        out[key + "_se"] = float(values.std(ddof=1) / np.sqrt(len(values)))
        out[key + "_seeds"] = [float(v) for v in values]
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None)
    parser.add_argument("--variants", default=None, help="comma-separated names (default: all)")
    args = parser.parse_args()
    variants = {"warpfoam": (ApproximateLaw(), "euler"), "n in [1, 26]": (ApproximateLaw(n_min=1, n_max=26), "euler"),
                "Heun relaxation": (ApproximateLaw(), "heun")}
    if args.variants:
        variants = {k: v for k, v in variants.items() if k in args.variants.split(",")}
    out = []
    for dist in ("wide", "narrow"):
        for name, (law, how) in variants.items():
            for rate in (0.1, 0.01):
                sim, status = relaxed(dist, law, how)
                row = dict(dist=dist, variant=name, rate=rate, relaxed=status, **measure(sim, rate))
                out.append(row)
                print(f"{dist:6s} {name:16s} rate {rate:<5g} relaxed {status:9s} "
                      f"peak {row['peak']:.4f}±{row['peak_se']:.4f} steady {row['steady']:.4f}±{row['steady_se']:.4f} "
                      f"(tau[x,y]: peak {row['peak_xy']:.4f} steady {row['steady_xy']:.4f}±{row['steady_xy_se']:.4f}) "
                      f"<n> {row['mean_contacts']:.3f}±{row['mean_contacts_se']:.3f} "
                      f"outside[2,20] {row['outside_2_20']:.2e}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
