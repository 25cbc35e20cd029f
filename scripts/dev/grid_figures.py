"""Figures 6–9 and the claims they carry from a finished flow-curve study
that is not one of `warpfoam reproduce`'s (e.g. scenes/studies/paper_grid.toml:
a warm-up before the records, so no start-up and no unsheared record).

    python scripts/dev/grid_figures.py STUDY_FOLDER --out docs/figures --prefix cpu_grid_
"""

import argparse
import os

from warpfoam.reproduce import Data, Preset, claims, fig_contacts, fig_flow, fig_yield
from warpfoam.study import load_study, read_index


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder")
    parser.add_argument("--out", required=True)
    parser.add_argument("--prefix", default="")
    args = parser.parse_args()
    index = read_index(args.folder)
    study = load_study(os.path.join(args.folder, "study.toml"))
    axes = dict(index["axes"])
    rates = tuple(sorted(axes["protocol.shear_rate"]))
    preset = Preset(name="grid", n_bubbles=int(index["base"]["system"]["n_bubbles"]), phis_low=(),
                    phis_high=tuple(axes["system.gas_fraction"]), rates_high=rates,
                    distributions=(index["base"]["system"]["distribution"],),
                    fit_rates=tuple(index["collect"]["fit_rates"]),
                    transient_strain=float(index["collect"]["transient_strain"]))
    data = Data(preset, {"steady_high": args.folder}, {"steady_high": study}, startup=False)
    os.makedirs(args.out, exist_ok=True)
    made = [fig_flow(data, args.out, "minus_tau_xy", "−τ_xy [σ/⟨R⟩]", f"{args.prefix}fig06_flow_curves.png",
                     "Fig. 6: steady shear stress (bars: fluctuations' s.d., thin; standard error, thick; dotted: "
                     "Bingham fits)", fits=True),
            fig_flow(data, args.out, "eta", "η = −τ_xy/γ̇ [σ τ_d/⟨R⟩]", f"{args.prefix}fig07_viscosity.png",
                     "Fig. 7: viscosity (bars as Fig. 6)"),
            fig_yield(data, args.out), fig_contacts(data, args.out)]
    for old, new in ((made[2], f"{args.prefix}fig08_yield_stress.png"),
                     (made[3], f"{args.prefix}fig09_contacts_vs_rate.png")):
        os.replace(old, os.path.join(args.out, new))
    for c in claims(data):
        if c["verdict"] != "not shown":
            print(f"## {c['claim']}\n{c['verdict']}: {c['rule']}")
            for line in c["numbers"]:
                print("  -", line)


if __name__ == "__main__":
    main()
