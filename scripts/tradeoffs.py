"""Speed against accuracy: what each choice costs a unit of strain and how far
its time averages lie from a reference's, on fixed cases (docs/ACCURACY.md).

    python scripts/tradeoffs.py [--device cpu] [--seeds 4] [--fractions 0.8 0.95]
        [--rates 1e-3 0.1 3] [--warmup 0.5] [--strain 1.5] [--choices NAME ...]
        [--json FILE] [--plot FILE]
    python scripts/tradeoffs.py --summary ERRORS.json [COSTS.json ...]

Each case (N = 256, wide, a gas fraction φ, a rate γ̇τ_d) relaxes its seeds
once (law (9), float64) and shears every choice from that same state, all
seeds in one engine (a batch of systems): a warm-up strain, then a record at
every 0.01 of strain. For each choice and case: the seconds a unit of
recorded strain cost (the whole batch, and a system's share; the device
named), and for each time average (−τ_xy, N1, ⟨n⟩, μ2, energy per bubble)
its mean over the seeds and its difference from the reference's, seed by
seed (the same start, so the pairs share their noise early on), with the
standard error of that difference over the seeds. A difference is called
real only where it exceeds its 95 % interval (Student's t over the seeds).

The reference: the rigorous law (5)-(8), float64, Heun, Δt a quarter of the
default; "reference Δt/2" halves that again, to show that halving it changes
nothing at the precision the seeds allow. The default Δt of a rate is
min(0.02, 0.01/γ̇τ_d), as in `warpfoam reproduce`.

``--summary`` measures nothing: it prints docs/ACCURACY.md's table from
earlier JSON files, a row a choice: its cost ÷ law (9)'s in each file (the
range over that file's cases), then, from the first file, each time
average's difference from the reference (the range over the cases, in %
of the reference's mean, N1's of its −τ_xy) and in how many cases it is real.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

import warpfoam as wf

#: each choice: the engine's law, precision, integrator and Δt (a factor of the rate's default; the adaptive
#: integrator's largest step), and the adaptive integrator's tolerance
CHOICES = {
    "reference": dict(law="rigorous", precision="float64", integrator="heun", dt_factor=0.25),
    "reference Δt/2": dict(law="rigorous", precision="float64", integrator="heun", dt_factor=0.125),
    "law (9)": dict(law="approximate", precision="float64", integrator="heun", dt_factor=1.0),
    "law (9) float32": dict(law="approximate", precision="float32", integrator="heun", dt_factor=1.0),
    "Table 1": dict(law=("approximate", "table"), precision="float64", integrator="heun", dt_factor=1.0),
    "n clamped to [1, 26]": dict(law=("approximate", "wide"), precision="float64", integrator="heun",
                                 dt_factor=1.0),
    "rigorous": dict(law="rigorous", precision="float64", integrator="heun", dt_factor=1.0),
    "rigorous float32": dict(law="rigorous", precision="float32", integrator="heun", dt_factor=1.0),
    "Euler": dict(law="approximate", precision="float64", integrator="euler", dt_factor=1.0),
    "Euler Δt/2": dict(law="approximate", precision="float64", integrator="euler", dt_factor=0.5),
    "Δt × 2": dict(law="approximate", precision="float64", integrator="heun", dt_factor=2.0),
    "Δt / 2": dict(law="approximate", precision="float64", integrator="heun", dt_factor=0.5),
    # the adaptive integrator: Δt the largest step (and the records' unit)
    "adaptive 1e-3": dict(law="approximate", precision="float64", integrator="adaptive", dt_factor=4.0,
                          tolerance=1e-3),
    "adaptive 1e-4": dict(law="approximate", precision="float64", integrator="adaptive", dt_factor=4.0,
                          tolerance=1e-4),
}
OBSERVABLES = ("minus_tau_xy", "n1", "mean_contacts", "mu2", "energy_per_bubble")
#: Student's t at 97.5 % for 1-10 degrees of freedom (the 95 % interval's half-width in standard errors)
T975 = (12.71, 4.30, 3.18, 2.78, 2.57, 2.45, 2.36, 2.31, 2.26, 2.23)


def default_dt(rate):
    return min(0.02, 0.01 / rate)


def make_law(spec):
    if isinstance(spec, tuple):
        name, variant = spec
        if variant == "table":
            return wf.ApproximateLaw(constants="table")
        return wf.ApproximateLaw(n_min=1, n_max=26)
    return spec


def config_of(choice, rate, device):
    c = CHOICES[choice]
    return wf.EngineConfig(law=make_law(c["law"]), precision=c["precision"], integrator=c["integrator"],
                           dt=default_dt(rate) * c["dt_factor"], device=device,
                           adaptive=wf.config.AdaptiveConfig(tolerance=c.get("tolerance", 1e-4)),
                           observables=wf.ObservableSet(stress=True, contacts=True, energy=True))


def relaxed_start(fraction, rate, seeds, device):
    specs = [wf.SystemSpec(n_bubbles=256, gas_fraction=fraction, distribution="wide", seed=s, shear_rate=rate)
             for s in range(seeds)]
    sim = wf.Simulation.from_specs(specs, config_of("law (9)", rate, device))
    wf.equilibrate(sim, tolerance=1e-3, max_steps=20000, check_every=10, time_step=0.1, max_displacement=0.02)
    # the exact state (for an engine of the same precision) and the plain one (positions in the user's order)
    return sim.checkpoint_state(), (sim.positions_host(), sim.state()["radii"], sim.box_length_host.copy())


def shear(state, choice, rate, device, warmup, strain):
    """(time averages of each system, seconds of the recorded stretch, steps (the adaptive
    integrator's: attempts), failure or None)."""
    config = config_of(choice, rate, device)
    exact, (positions, radii, box_length) = state
    if config.precision == "float64":
        sim = wf.Simulation.from_checkpoint_state(exact, config)
    else:  # the same positions, rounded to the engine's precision
        sim = wf.Simulation(positions, radii, box_length, config, shear_rate=rate)
    sim.set_shear_rate(rate)
    dt = config.dt
    every = max(1, int(0.01 / (rate * dt) + 0.5))  # a record each 0.01 of strain, to the nearest step
    try:
        sim.step(int(round(warmup / (rate * dt))))
        sim.observe()
        records = int(round(strain / (rate * dt * every)))
        rows = []
        attempted = sim.adaptive.counts[:, :2].sum(axis=1)  # the adaptive integrator's attempts so far
        t0 = time.perf_counter()
        for _ in range(records):
            sim.step(every)
            o = sim.observe()
            rows.append([-o["shear_stress"], o["n1"], o["mean_contacts"], o["contact_variance"],
                         o["energy_per_bubble"]])
        seconds = time.perf_counter() - t0
    except wf.BlowUpError as err:
        return None, 0.0, 0, str(err).splitlines()[0]
    steps = records * every
    if config.integrator == "adaptive":  # its steps: the attempts of the batch's slowest system
        steps = int((sim.adaptive.counts[:, :2].sum(axis=1) - attempted).max())
    return np.mean(np.array(rows), axis=0).T, seconds, steps, None  # (systems, observables)


def compare(values, reference):
    """Per observable: the choice's mean, its difference from the reference
    seed by seed (mean, standard error; both also relative to the
    reference's mean, N1's to the reference's −τ_xy: N1 passes through
    zero), and whether it is real."""
    out = {}
    for k, name in enumerate(OBSERVABLES):
        d = values[:, k] - reference[:, k]
        n = len(d)
        se = float(np.std(d, ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
        scale = abs(float(np.mean(reference[:, 0 if name == "n1" else k])))
        t = T975[min(n - 1, len(T975)) - 1] if n > 1 else float("inf")
        out[name] = {"mean": float(np.mean(values[:, k])), "diff": float(np.mean(d)), "se": se,
                     "relative": float(np.mean(d) / scale) if scale > 0 else float("nan"),
                     "relative_se": se / scale if scale > 0 else float("nan"),
                     "real": bool(n > 1 and abs(np.mean(d)) > t * se)}
    return out


def summary(paths) -> str:
    """The markdown table of ``--summary`` (module docstring)."""
    files = []
    for path in paths:
        with open(path) as f:
            files.append(json.load(f))

    def rates(results):
        return ", ".join(f"{r:g}" for r in sorted({c["rate"] for c in results["cases"]}))

    def span(values, fmt):
        lo, hi = min(values), max(values)
        return fmt.format(lo) if fmt.format(lo) == fmt.format(hi) else f"{fmt.format(lo)} … {fmt.format(hi)}"

    def cost(results, choice):
        ratios = [c["choices"][choice]["seconds_per_strain"] / c["choices"]["law (9)"]["seconds_per_strain"]
                  for c in results["cases"] if choice in c["choices"] and "law (9)" in c["choices"]
                  and not c["choices"][choice]["failure"]]
        return span(ratios, "{:.2f}").replace(" … ", "–") if ratios else "—"

    def device(results):
        name = results["device_name"]
        return next((card for card in ("H100", "H200") if card in name), name)

    head = ["choice"] + [f"cost ÷ law (9)'s: {device(r)}, γ̇τ_d = {rates(r)}" for r in files]
    head += [{"minus_tau_xy": "−τ_xy", "n1": "N1 (of −τ_xy)", "mean_contacts": "⟨n⟩", "mu2": "μ2",
              "energy_per_bubble": "energy"}[o] + " (%)" for o in OBSERVABLES]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    names = [c for c in CHOICES if c != "reference" and any(c in case["choices"] for r in files for case in r["cases"])]
    for choice in names:
        row = [choice] + [cost(r, choice) for r in files]
        compared = [c["choices"][choice]["compare"] for c in files[0]["cases"]
                    if choice in c["choices"] and c["choices"][choice].get("compare")]
        for obs in OBSERVABLES:
            if not compared:
                row.append("—")
                continue
            real = sum(c[obs]["real"] for c in compared)
            row.append(f"{span([c[obs]['relative'] * 100 for c in compared], '{:+.2f}')} ({real}/{len(compared)})")
        lines.append("| " + " | ".join(row) + " |")
    cases = ", ".join(f"φ = {c['gas_fraction']:g} γ̇τ_d = {c['rate']:g}" for c in files[0]["cases"])
    lines.append(f"\nDifferences from the reference: {device(files[0])} ({paths[0]}; {cases}): the range over the "
                 "cases, and in how many the difference is real.")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.8, 0.95])
    parser.add_argument("--rates", type=float, nargs="+", default=[1e-3, 0.1, 3.0])
    parser.add_argument("--warmup", type=float, default=0.5, help="strain sheared before the records")
    parser.add_argument("--strain", type=float, default=1.5, help="strain recorded")
    parser.add_argument("--choices", nargs="+", default=list(CHOICES), choices=list(CHOICES), metavar="NAME")
    parser.add_argument("--json", help="write every number here")
    parser.add_argument("--plot", help="draw cost against error per observable here (PNG)")
    parser.add_argument("--summary", nargs="+", metavar="JSON",
                        help="print the summary table of earlier runs' JSON files and exit (module docstring)")
    args = parser.parse_args(argv)
    if args.summary:
        print(summary(args.summary))
        return None
    if args.seeds < 2:
        parser.error(f"--seeds must be >= 2 (the error bars are over the seeds), got {args.seeds}")
    choices = ["reference"] + [c for c in args.choices if c != "reference"]
    results = {"device": args.device, "host": platform.node(), "seeds": args.seeds, "warmup": args.warmup,
               "strain": args.strain, "cases": []}
    try:
        import warp as wp

        results["device_name"] = wp.get_device(args.device).name
    except Exception:  # noqa: BLE001 - a name for the record only
        results["device_name"] = args.device
    for fraction in args.fractions:
        for rate in args.rates:
            state = relaxed_start(fraction, rate, args.seeds, args.device)
            case = {"gas_fraction": fraction, "rate": rate, "choices": {}}
            reference = None
            for choice in choices:
                values, seconds, steps, failure = shear(state, choice, rate, args.device, args.warmup, args.strain)
                entry = {"dt": config_of(choice, rate, args.device).dt, "steps": steps,
                         "seconds_per_strain": seconds / args.strain,
                         "seconds_per_strain_per_system": seconds / args.strain / args.seeds, "failure": failure}
                if values is not None:
                    entry["values"] = values.tolist()
                    if choice == "reference":
                        reference = values
                    entry["compare"] = compare(values, reference) if reference is not None else None
                case["choices"][choice] = entry
                print_row(fraction, rate, choice, entry)
            results["cases"].append(case)
            if args.json:  # after each case: a run cut short keeps what it measured
                with open(args.json, "w") as f:
                    json.dump(results, f, indent=1)
    if args.plot:
        plot(results, args.plot)
    return results


def print_row(fraction, rate, choice, entry):
    head = f"φ={fraction:<5g} γ̇τ_d={rate:<6g} {choice:22s} Δt={entry['dt']:<8.4g}"
    if entry["failure"]:
        print(f"{head} failed: {entry['failure']}", flush=True)
        return
    cost = f"{entry['seconds_per_strain_per_system'] * 1e6:12.0f} µs/strain/system"
    cmp = entry.get("compare") or {}
    parts = []
    for name in OBSERVABLES:
        c = cmp.get(name)
        if c is None:
            continue
        mark = "*" if c["real"] else " "
        parts.append(f"{name}={c['relative'] * 100:+6.2f}%±{c['relative_se'] * 100:4.2f}{mark}")
    print(f"{head} {cost}  " + " ".join(parts), flush=True)


def plot(results, path):
    """Cost against |error| per observable: one panel each, a colour per case,
    a marker per choice, filled where the difference is real."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, grid = plt.subplots(2, 3, figsize=(15, 9.5), constrained_layout=True)
    axes = grid.ravel()
    names = [c for c in CHOICES if c != "reference"]
    markers = dict(zip(names, "os^vD<>phX*P"))
    colours = plt.cm.tab10.colors
    cases = results["cases"]
    for ax, obs in zip(axes, OBSERVABLES):
        for ci, case in enumerate(cases):
            for choice in names:
                e = case["choices"].get(choice)
                if not e or not e.get("compare"):
                    continue
                c = e["compare"][obs]
                colour = colours[ci % len(colours)]
                ax.errorbar(e["seconds_per_strain_per_system"], max(abs(c["relative"]) * 100, 1e-4),
                            yerr=c["relative_se"] * 100, fmt=markers[choice], color=colour,
                            mfc=colour if c["real"] else "none", ms=7, elinewidth=0.8, alpha=0.9)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"seconds per unit strain per system ({results['device_name']})")
        scale = "−τ_xy" if obs == "n1" else obs
        ax.set_ylabel(f"|{obs} − reference| / reference {scale} (%)")
        ax.set_title(obs)
        ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
        ax.grid(True, which="both", alpha=0.3)
    legend = axes[-1]
    legend.axis("off")
    present = [n for n in names if any(n in case["choices"] for case in cases)]
    handles = [Line2D([], [], ls="none", marker=markers[n], color="k", mfc="none", label=n) for n in present]
    handles += [Line2D([], [], ls="none", marker="s", color=colours[i % len(colours)],
                       label=f"φ = {c['gas_fraction']:g}, γ̇τ_d = {c['rate']:g}") for i, c in enumerate(cases)]
    legend.legend(handles=handles, loc="center", fontsize=10, frameon=False)
    fig.suptitle(f"cost against error, {results['seeds']} seeds, N = 256 (filled: a real difference, beyond its "
                 f"95 % interval over the seeds; dashed: 1 %)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
