"""The paper, reproduced: Gardiner, Dlugogorski & Jameson (2000), Figs. 3–10,
the narrow foam's memory and the size check, from studies
(:mod:`warpfoam.study`), with a report of each claim's numbers.

Five studies make every figure (``reproduction_studies``):

* ``steady_low`` / ``steady_high``: the flow curves (Figs. 6–7), φ ≤ 0.7 from
  γ̇τ_d = 1e-5 and φ > 0.7 from 1e-4, to 10, both size distributions, several
  seeds, each run sheared from its relaxed FCC start with every record kept
  from strain 0: the first ``transient_strain`` of strain is the start-up
  (Figs. 3–5 at φ = 0.95 and γ̇τ_d = 0.1 and 0.01; Fig. 8's maximum stress at
  the lowest rate), the rest the steady state (Figs. 6–9; Fig. 8's τ0 from the
  Bingham fit). The first record of each run is the unsheared, relaxed foam
  (Fig. 9's marks, Fig. 10's unsheared P(n)).
* ``contacts``: φ = 0.95, wide, one rate, with frames that keep each bubble's
  contact number: n against radius (Fig. 10), sheared and unsheared.
* ``memory``: the narrow foam at φ = 0.95, γ̇τ_d = 0.01, from its relaxed FCC
  start, and after a pre-shear and a second relaxation.
* ``size``: N = 256, 500, 1372 at φ = 0.9 over four rates.

``warpfoam reproduce [--quick | --full]`` runs them (batched on a GPU, one run
a core on the CPU), collects them, draws the figures and writes
``REPORT.md``. The presets: ``quick`` (small systems and strains, a few
minutes on a CPU: checks the pipeline, not the physics), ``default`` (what
docs/figures/ and docs/REPRODUCTION.md come from; on a GPU), ``full`` (the
paper's long strains at the lowest rates).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np

from .analysis import mason_yield_stress

#: φ at and below which the flow curves start at the lowest rate (the paper: 1e-5 for φ ≤ 0.7)
LOW_PHI_MAX = 0.7


@dataclasses.dataclass(frozen=True, kw_only=True)
class Preset:
    """The sizes of a reproduction."""

    name: str
    n_bubbles: int = 256
    phis_low: tuple = (0.60, 0.65, 0.70)
    phis_high: tuple = (0.75, 0.80, 0.85, 0.90, 0.95)
    rates_low: tuple = (1e-5, 1e-4, 1e-3, 1e-2, 0.1, 1.0, 10.0)
    rates_high: tuple = (1e-4, 1e-3, 1e-2, 0.1, 1.0, 10.0)
    distributions: tuple = ("wide", "narrow")
    seeds: int = 4
    #: the recorded strain (start-up included) by rate: ``strain`` at and
    #: above ``slow_rate``, ``slow_strain`` below
    strain: float = 11.0
    slow_strain: float = 3.0
    slow_rate: float = 1e-3
    transient_strain: float = 1.0
    strain_per_record: float = 0.01
    #: Δt = min(0.02, strain_per_step/γ̇τ_d): 0.02 at γ̇τ_d ≤ 0.5. At γ̇τ_d = 1
    #: a Δt of 0.02 (0.02 of strain a step) blows up the narrow foam at φ = 0.95
    #: (seed 3: a bubble moved by 0.33 <R> in one evaluation); 0.01 of strain does not
    strain_per_step: float = 0.01
    min_every: int = 10
    equilibrate_steps: int = 20000
    precision: str = "float32"
    fit_rates: tuple = (0.0, 0.1)
    #: Fig. 10's run: its rate and the strain between frames
    contacts_rate: float = 0.01
    contacts_frame_strain: float = 0.1
    #: the memory check: the rate, the pre-shear's rate and strain
    memory_rate: float = 0.01
    preshear_rate: float = 0.1
    preshear_strain: float = 2.0
    sizes: tuple = (256, 500, 1372)
    size_phi: float = 0.9
    size_rates: tuple = (1e-3, 1e-2, 0.1, 1.0)
    size_seeds: int = 2


PRESETS = {
    "quick": Preset(name="quick", n_bubbles=108, phis_low=(0.60,), phis_high=(0.80, 0.95),
                    rates_low=(0.01, 0.1, 1.0), rates_high=(0.01, 0.1, 1.0), seeds=2, strain=2.0, slow_strain=2.0,
                    transient_strain=0.5, equilibrate_steps=3000, precision="float64", fit_rates=(0.0, 1.0),
                    preshear_strain=1.0, sizes=(108, 256), size_rates=(0.1,), size_seeds=1),
    "default": Preset(name="default"),
    "full": Preset(name="full", strain=11.0, slow_strain=11.0),
}


# --- the studies ------------------------------------------------------------------

def _base(p: Preset, n_bubbles=None, distribution="wide") -> dict:
    return {
        "system": {"n_bubbles": n_bubbles or p.n_bubbles, "distribution": distribution, "seed": 0},
        "record": {"observables": ["stress", "energy", "contacts", "histogram"], "checkpoint_every": "auto"},
        "run": {"precision": p.precision, "plot": False},
        "protocol": [{"kind": "equilibrate", "tolerance": 1e-3, "max_steps": p.equilibrate_steps},
                     {"kind": "shear", "shear_rate": 0.1, "strain": p.strain, "warmup_strain": 0.0}],
    }


def _rules(p: Preset, strain=None) -> dict:
    out = {"dt": {"max": 0.02, "strain_per_step": p.strain_per_step},
           "record": {"strain_per_record": p.strain_per_record, "min_every": p.min_every},
           "warmup_strain": {"default": 0.0}}
    if strain is None:
        out["strain"] = {"default": p.strain, "below": [[p.slow_rate, p.slow_strain]]}
    return out


def reproduction_studies(p: Preset) -> dict:
    """The study dicts (``study_from_dict``'s input) of preset ``p``, by name."""
    seeds = f"0..{p.seeds - 1}"
    collect = {"transient_strain": p.transient_strain, "fit_rates": list(p.fit_rates)}
    out = {}
    for name, phis, rates in (("steady_low", p.phis_low, p.rates_low), ("steady_high", p.phis_high, p.rates_high)):
        if not phis:
            continue
        out[name] = {"study": dict(name=name, **_rules(p)), "base": _base(p), "collect": collect,
                     "axes": {"system.gas_fraction": list(phis), "system.distribution": list(p.distributions),
                              "protocol.shear_rate": list(rates), "system.seed": seeds}}
    # Fig. 10: frames with contact numbers, from the relaxed state on
    base = _base(p)
    every = max(1, round(p.contacts_frame_strain / (p.contacts_rate * 0.02)))
    base["record"].update(contact_numbers=True, trajectory_every=every)
    base["protocol"][1].update(shear_rate=p.contacts_rate)
    out["contacts"] = {"study": dict(name="contacts", **_rules(p)), "base": base, "collect": collect,
                       "axes": {"system.gas_fraction": [0.95], "system.seed": seeds}}
    # the narrow foam's memory: from the relaxed FCC start, and pre-sheared then relaxed
    fcc = _base(p, distribution="narrow")
    fcc["protocol"][1].update(shear_rate=p.memory_rate)
    out["memory_fcc"] = {"study": dict(name="memory_fcc", **_rules(p)), "base": fcc, "collect": collect,
                         "axes": {"system.gas_fraction": [0.95], "system.seed": seeds}}
    pre = _base(p, distribution="narrow")
    pre["protocol"] = [pre["protocol"][0],
                       {"kind": "shear", "shear_rate": p.preshear_rate, "strain": p.preshear_strain,
                        "warmup_strain": 0.0},
                       dict(pre["protocol"][0]),
                       {"kind": "shear", "shear_rate": p.memory_rate, "strain": p.strain, "warmup_strain": 0.0}]
    rules = _rules(p, strain=False)
    out["memory_preshear"] = {"study": dict(name="memory_preshear", **rules), "base": pre, "collect": collect,
                              "axes": {"system.gas_fraction": [0.95], "system.seed": seeds}}
    size = _base(p)
    out["size"] = {"study": dict(name="size", **_rules(p)), "base": size, "collect": collect,
                   "axes": {"system.n_bubbles": list(p.sizes), "system.gas_fraction": [p.size_phi],
                            "protocol.shear_rate": list(p.size_rates), "system.seed": f"0..{p.size_seeds - 1}"}}
    return out


def load_studies(p: Preset, base_dir="."):
    from .study import study_from_dict

    return {name: study_from_dict(copy.deepcopy(data), source=f"<reproduce {p.name}: {name}>", base_dir=base_dir)
            for name, data in reproduction_studies(p).items()}


# --- reading runs -----------------------------------------------------------------

def shear_start(f, first_record_step) -> int:
    """The step at which a run's last shear stage began: its last
    equilibration's end (the provenance's last "equilibrated" event), else its
    first record. (Where an equilibration ends on a record's step, that
    record — the relaxed, unsheared state — is filed under the equilibration.)"""
    from .h5md import read_provenance

    ends = [int(e["step"]) for e in read_provenance(f).get("events", []) if e.get("kind") == "equilibrated"]
    return ends[-1] if ends and ends[-1] <= first_record_step else int(first_record_step)


def shear_records(path, scene) -> dict | None:
    """The records of a run's last recorded shear segment from the state it
    started from: ``strain`` (from its start), ``minus_tau_xy``, ``n1``, ``n2``,
    ``energy``, ``mean_contacts``, ``mu2``, ``P_n`` (records × n), ``rate``,
    ``start_step``. The first record is the unsheared state."""
    import h5py

    from .h5md import shear_stress_entry
    from .runner import plan

    segments = plan(scene)
    index = max((i for i, s in enumerate(segments) if s.mode == "shear" and s.record), default=None)
    if index is None:
        return None
    with h5py.File(path, "r") as f:
        obs = f["observables"]
        segment, steps = obs["segment"]["value"][()], obs["segment"]["step"][()]
        mine = np.nonzero(segment == index)[0]
        if len(mine) == 0:
            return None
        start = shear_start(f, int(steps[mine[0]]))
        rows = np.nonzero((segment == index) | (steps == start))[0]
        rows = rows[steps[rows] >= start]

        def read(name):
            return np.asarray(obs[name]["value"][()][rows], dtype=np.float64) if name in obs else None

        tau = read("shear_stress") if shear_stress_entry(f) == (1, 0) else obs["stress"]["value"][()][rows, 1, 0]
        strain = read("strain")
        return {"strain": np.abs(strain - strain[0]), "minus_tau_xy": -np.asarray(tau, dtype=np.float64),
                "n1": read("n1"), "n2": read("n2"), "energy": read("energy_per_bubble"),
                "mean_contacts": read("mean_contacts"), "mu2": read("contact_variance"),
                "P_n": read("contact_histogram"),  # the file holds P(n), each record summing to 1
                "rate": float(segments[index].shear_rate), "start_step": start}


def contact_frames(path) -> dict:
    """Frames of a run: (F, N) contact numbers, (N,) radii, (F,) steps."""
    import h5py

    with h5py.File(path, "r") as f:
        part = f["particles/bubbles"]
        return {"n": part["contact_number/value"][()], "radii": part["radius"][()]
                if "radius" in part else part["radius/value"][()], "step": part["contact_number/step"][()]}


def _runs(folder, study):
    from .study import RUN_FILE, study_states

    out = []
    for s in study_states(folder, study):
        if s["state"] == "done":
            out.append(dict(s, path=os.path.join(folder, s["dir"], RUN_FILE)))
    return out


def _mean_sd(values):
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if len(values) == 0:
        return math.nan, math.nan, 0
    return float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else math.nan, len(values)


# --- running it -------------------------------------------------------------------

def run_reproduction(preset: Preset, out, executor_factory, *, device=None, quiet=False, stream=None,
                     only=None) -> dict:
    """Run (or go on with) every study of ``preset`` under ``out``; returns
    {name: (study, folder, summary, wall_s)}."""
    from .study import run_study

    stream = stream or sys.stderr
    studies = load_studies(preset)
    done = {}
    for name, study in studies.items():
        if only and name not in only:
            continue
        t0 = time.perf_counter()
        summary = run_study(study, out, executor_factory, device=device, quiet=quiet, stream=stream)
        wall = time.perf_counter() - t0
        done[name] = (study, summary["folder"], summary, add_wall(out, name, wall))
        if summary["exit_code"] >= 128:  # interrupted (a signal): the studies after it wait for the next call
            break
    return done


WALLS_FILE = "walls.json"


def add_wall(out, name, wall) -> dict:
    """Add one call's ``wall`` seconds to study ``name``'s total in
    ``<out>/walls.json`` (a reproduction run in parts costs the sum of its
    parts); returns {"wall_s": total, "calls": how many}."""
    path = os.path.join(out, WALLS_FILE)
    walls = {}
    if os.path.exists(path):
        with open(path) as f:
            walls = json.load(f)
    entry = walls.get(name, {"wall_s": 0.0, "calls": 0})
    entry = {"wall_s": entry["wall_s"] + wall, "calls": entry["calls"] + 1}
    walls[name] = entry
    os.makedirs(out, exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(walls, f, indent=1)
    os.replace(path + ".tmp", path)
    return entry


# --- the data behind the figures ----------------------------------------------------

class Data:
    """Everything the figures and the report read, from the studies' folders."""

    def __init__(self, preset: Preset, folders: dict, studies: dict, startup: bool = True):
        from .study import collect_study

        self.preset = preset
        #: whether each run's records begin at the start of its shear (a
        #: study with a warm-up before its records has no start-up, nor an
        #: unsheared first record)
        self.has_startup = startup
        self.tables = {}
        self.runs = {}
        for name, folder in folders.items():
            self.tables[name] = collect_study(folder, studies[name])
            self.runs[name] = _runs(folder, studies[name])
        self._records = {}

    def records(self, run):
        if run["path"] not in self._records:
            self._records[run["path"]] = shear_records(run["path"], run["scene"])
        return self._records[run["path"]]

    def steady_runs(self):
        return [r for name in ("steady_low", "steady_high") for r in self.runs.get(name, [])]

    def steady_groups(self):
        """Group rows of the flow-curve studies, each with its runs' mean
        time-series standard deviation of −τ_xy and η (``*_fluct``)."""
        out = []
        for name in ("steady_low", "steady_high"):
            if name not in self.tables:
                continue
            rows = self.tables[name]["rows"]
            runs = [r for r in rows if r["level"] == "run"]
            for g in (r for r in rows if r["level"] == "group"):
                members = [r for r in runs if r["group"] == g["id"]]
                g = dict(g, minus_tau_xy_fluct=float(np.nanmean([r["minus_tau_xy_std"] for r in members])),
                         eta_fluct=float(np.nanmean([r["eta_std"] for r in members])))
                out.append(g)
        return out

    def bingham(self):
        return [b for name in ("steady_low", "steady_high") if name in self.tables
                for b in self.tables[name]["bingham"]]

    def startup(self, phi, rate, distribution, name="steady"):
        """The start-up records (strain ≤ the transient) of the runs at
        (φ, rate, distribution)."""
        if not self.has_startup:
            return []
        runs = self.steady_runs() if name == "steady" else self.runs.get(name, [])
        out = []
        for r in runs:
            sc = r["scene"]
            if (math.isclose(sc.system.gas_fraction, phi) and _dist(sc) == distribution
                    and math.isclose(abs(self.records(r)["rate"]), rate)):
                out.append(self.records(r))
        return out

    def lowest_rate(self, phi):
        return min(self.preset.rates_low if phi <= LOW_PHI_MAX + 1e-9 else self.preset.rates_high)


def _dist(scene) -> str:
    d = scene.system.distribution
    return d if isinstance(d, str) else "custom"


def _stack(series, key, upto=None):
    """Records of several runs on their common strains (the shortest run's)."""
    n = min(len(s[key]) for s in series)
    strain = series[0]["strain"][:n]
    values = np.array([s[key][:n] for s in series])
    if upto is not None:
        keep = strain <= upto + 1e-9
        strain, values = strain[keep], values[:, keep]
    return strain, values


# --- figures ------------------------------------------------------------------------

COLOURS = {"wide": "tab:blue", "narrow": "tab:red"}


def _figure(*shape, size=(11, 4.2)):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(*shape, figsize=size, squeeze=False)
    return plt, fig, axes


def _save(plt, fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig_startup(data: Data, out, key, ylabel, filename, title, rates=(0.1, 0.01), subtract_start=False):
    plt, fig, axes = _figure(1, len(rates))
    upto = 2.0 if data.preset.name != "quick" else data.preset.strain
    for ax, rate in zip(axes[0], rates):
        for dist in data.preset.distributions:
            series = data.startup(0.95, rate, dist)
            if not series:
                continue
            strain, values = _stack(series, key, upto)
            if subtract_start:
                values = values - values[:, :1]
            for v in values:
                ax.plot(strain, v, color=COLOURS.get(dist, "k"), alpha=0.25, lw=0.7)
            ax.plot(strain, values.mean(axis=0), color=COLOURS.get(dist, "k"), lw=1.8,
                    label=f"{dist} (mean of {len(values)})")
        ax.set_xlabel("strain γ")
        ax.set_ylabel(ylabel)
        ax.set_title(f"φ = 0.95, γ̇τ_d = {rate:g}, N = {data.preset.n_bubbles}")
        ax.axhline(0, color="0.7", lw=0.5)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    return _save(plt, fig, os.path.join(out, filename))


def fig_normal(data: Data, out, rates=(0.1, 0.01)):
    plt, fig, axes = _figure(1, len(rates))
    upto = 2.0 if data.preset.name != "quick" else data.preset.strain
    for ax, rate in zip(axes[0], rates):
        for dist in data.preset.distributions:
            series = data.startup(0.95, rate, dist)
            if not series:
                continue
            for key, style in (("n1", "-"), ("n2", "--")):
                strain, values = _stack(series, key, upto)
                for v in values:
                    ax.plot(strain, v, color=COLOURS[dist], alpha=0.2, lw=0.6, ls=style)
                ax.plot(strain, values.mean(axis=0), color=COLOURS[dist], lw=1.8, ls=style,
                        label=f"{key.upper()} {dist}")
        ax.set_xlabel("strain γ")
        ax.set_ylabel("N1 (solid), N2 (dashed) [σ/⟨R⟩]")
        ax.set_title(f"φ = 0.95, γ̇τ_d = {rate:g}, N = {data.preset.n_bubbles}")
        ax.axhline(0, color="0.7", lw=0.5)
        ax.legend(fontsize=8)
    fig.suptitle("Fig. 4: normal stress differences N1 = τxx − τyy, N2 = τyy − τzz after the onset of shear",
                 fontsize=10)
    return _save(plt, fig, os.path.join(out, "fig04_startup_normal_stresses.png"))


def fig_flow(data: Data, out, key, ylabel, filename, title, fits=False):
    groups = data.steady_groups()
    dists = [d for d in data.preset.distributions if any(g["distribution"] == d for g in groups)]
    plt, fig, axes = _figure(1, max(1, len(dists)))
    phis = sorted({g["gas_fraction"] for g in groups})
    cmap = plt.get_cmap("viridis")
    for ax, dist in zip(axes[0], dists):
        for i, phi in enumerate(phis):
            rows = sorted((g for g in groups if g["distribution"] == dist and math.isclose(g["gas_fraction"], phi)),
                          key=lambda g: g["rate_tau_d"])
            if not rows:
                continue
            colour = cmap(i / max(1, len(phis) - 1))
            x = np.array([g["rate_tau_d"] for g in rows])
            y = np.array([g[f"{key}_mean"] for g in rows])
            sd = np.array([g[f"{key}_fluct"] for g in rows])
            sem = np.array([g[f"{key}_sem"] for g in rows])
            # the paper's bars: the fluctuations' standard deviation (thin); the standard error of the mean (thick)
            lower = np.minimum(sd, y * 0.999)
            ax.errorbar(x, y, yerr=[lower, sd], color=colour, lw=0.8, capsize=2, alpha=0.5)
            ax.errorbar(x, y, yerr=sem, color=colour, lw=1.6, capsize=0, marker="o", ms=3.5, label=f"φ = {phi:g}")
            if fits:
                fit = next((b for b in data.bingham() if b["distribution"] == dist
                            and math.isclose(b["gas_fraction"], phi)), None)
                if fit is not None and np.isfinite(fit["tau0"]) and fit["tau0"] > 0:
                    xx = np.logspace(np.log10(x.min()), np.log10(max(fit["fit_rate_high"], x.min() * 10)), 50)
                    ax.plot(xx, fit["tau0"] + fit["k"] * xx, color=colour, lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("γ̇τ_d")
        ax.set_ylabel(ylabel)
        ax.set_title(f"distribution {'(1) wide' if dist == 'wide' else '(2) narrow'}, N = {data.preset.n_bubbles}")
        ax.legend(fontsize=7, ncol=2)
    fig.suptitle(title, fontsize=10)
    return _save(plt, fig, os.path.join(out, filename))


def max_startup_stress(data: Data):
    """{(φ, distribution): (mean, sd, n, rate)} of the largest −τ_xy before the
    transient's end at the lowest rate of each φ."""
    out = {}
    for r in data.steady_runs() if data.has_startup else ():
        sc = r["scene"]
        phi, dist = sc.system.gas_fraction, _dist(sc)
        rec = data.records(r)
        if rec is None or not math.isclose(abs(rec["rate"]), data.lowest_rate(phi)):
            continue
        early = rec["strain"] <= data.preset.transient_strain + 1e-9
        out.setdefault((phi, dist), []).append(float(np.max(rec["minus_tau_xy"][early])))
    return {k: _mean_sd(v) + (data.lowest_rate(k[0]),) for k, v in out.items()}


def fig_yield(data: Data, out):
    plt, fig, axes = _figure(1, 1, size=(6.5, 4.8))
    ax = axes[0][0]
    phis = np.linspace(0.625, 1.0, 200)
    ax.plot(phis, mason_yield_stress(phis), color="k", lw=1, label="Mason et al.: 0.51(φ − 0.62)²")
    ax.set_xlim(0.58, 1.0)
    peaks = max_startup_stress(data)
    for dist in data.preset.distributions:
        fits = sorted((b for b in data.bingham() if b["distribution"] == dist), key=lambda b: b["gas_fraction"])
        x = np.array([b["gas_fraction"] for b in fits])
        y = np.array([b["tau0"] for b in fits])
        e = np.array([b["tau0_err"] for b in fits])
        ok = np.isfinite(y) & (y > 0)
        ax.errorbar(x[ok], y[ok], yerr=e[ok], color=COLOURS[dist], marker="o", ls="none", capsize=2,
                    label=f"τ0 (Bingham fit, γ̇τ_d ≤ {data.preset.fit_rates[1]:g}), {dist}")
        pk = sorted((k[0], v) for k, v in peaks.items() if k[1] == dist)
        if pk:
            ax.errorbar([p for p, _ in pk], [v[0] for _, v in pk], yerr=[np.nan_to_num(v[1]) for _, v in pk],
                        color=COLOURS[dist], marker="^", mfc="none", ls="none", capsize=2,
                        label=f"maximum start-up stress (lowest rate), {dist}")
    ax.set_yscale("log")
    ax.set_ylim(bottom=1e-4)
    ax.set_xlabel("gas fraction φ")
    ax.set_ylabel("stress [σ/⟨R⟩]")
    ax.set_title(f"Fig. 8: dynamic yield stress and maximum stress, N = {data.preset.n_bubbles}", fontsize=10)
    ax.legend(fontsize=7)
    return _save(plt, fig, os.path.join(out, "fig08_yield_stress.png"))


def unsheared(data: Data, phi=0.95):
    """{distribution: (⟨n⟩ mean, μ2 mean, P(n) mean)} of the relaxed foams (first record of each run)."""
    out = {}
    for r in data.steady_runs() if data.has_startup else ():
        sc = r["scene"]
        if not math.isclose(sc.system.gas_fraction, phi):
            continue
        rec = data.records(r)
        out.setdefault(_dist(sc), []).append((rec["mean_contacts"][0], rec["mu2"][0], rec["P_n"][0]))
    return {d: (float(np.mean([v[0] for v in vs])), float(np.mean([v[1] for v in vs])),
                np.mean([v[2] for v in vs], axis=0), len(vs)) for d, vs in out.items()}


def fig_contacts(data: Data, out, phi=0.95):
    plt, fig, axes = _figure(1, 2)
    groups = [g for g in data.steady_groups() if math.isclose(g["gas_fraction"], phi)]
    rest = unsheared(data, phi)
    for ax, key, label in ((axes[0][0], "mean_contacts", "⟨n⟩"), (axes[0][1], "mu2", "μ2")):
        for dist in data.preset.distributions:
            rows = sorted((g for g in groups if g["distribution"] == dist), key=lambda g: g["rate_tau_d"])
            if not rows:
                continue
            x = [g["rate_tau_d"] for g in rows]
            ax.errorbar(x, [g[f"{key}_mean"] for g in rows], yerr=[g[f"{key}_sem"] for g in rows],
                        color=COLOURS[dist], marker="o", ms=4, capsize=2, label=f"sheared, {dist}")
            if dist in rest:  # the paper's arrows on the axis: the relaxed foam's value
                value = rest[dist][0 if key == "mean_contacts" else 1]
                ax.axhline(value, color=COLOURS[dist], ls="--", lw=1, label=f"unsheared, {dist}")
                ax.plot([x[0] / 2.5], [value], marker="<", color=COLOURS[dist], ms=8)
        ax.set_xscale("log")
        ax.set_xlabel("γ̇τ_d")
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    fig.suptitle(f"Fig. 9: contacts under shear, φ = {phi:g}, N = {data.preset.n_bubbles}", fontsize=10)
    return _save(plt, fig, os.path.join(out, "fig09_contacts_vs_rate.png"))


def contacts_by_radius(data: Data):
    """Per run of the contacts study: unsheared and sheared (n, R) samples."""
    unsh, sh = [], []
    for r in data.runs.get("contacts", []):
        frames = contact_frames(r["path"])
        start = data.records(r)["start_step"]
        rate, dt = abs(r["scene"].protocol[-1].shear_rate), r["scene"].dynamics.dt
        radii = np.asarray(frames["radii"]).reshape(-1)
        for i, step in enumerate(frames["step"]):
            into = (step - start) * rate * dt
            if step == start:
                unsh.append((frames["n"][i], radii))
            elif into >= data.preset.transient_strain - 1e-9:
                sh.append((frames["n"][i], radii))
    return unsh, sh


def fig_pn(data: Data, out, phi=0.95, dist="wide"):
    plt, fig, axes = _figure(1, 2)
    ax = axes[0][0]
    rate = data.preset.contacts_rate
    rest = unsheared(data, phi).get(dist)
    group = next((g for g in data.steady_groups() if math.isclose(g["gas_fraction"], phi)
                  and g["distribution"] == dist and math.isclose(g["rate_tau_d"], rate)), None)
    if rest is not None:
        n = np.arange(len(rest[2]))
        ax.bar(n - 0.2, rest[2], width=0.4, color="0.6", label="unsheared (relaxed)")
    if group is not None:
        pn = [(int(k[2:]), group[k]) for k in group if k.startswith("P_") and np.isfinite(group[k])]
        ax.bar([k + 0.2 for k, _ in pn], [v for _, v in pn], width=0.4, color=COLOURS[dist],
               label=f"sheared, γ̇τ_d = {rate:g} (time average)")
    seen = [len(rest[2]) - 1 - np.argmax(np.asarray(rest[2])[::-1] > 0)] if rest is not None else []
    if group is not None:
        seen += [k for k, v in pn if v > 0]
    if seen:  # the histogram's bins run far past the largest n seen
        ax.set_xlim(-1, max(seen) + 2)
    ax.set_xlabel("contacts n")
    ax.set_ylabel("P(n)")
    ax.set_title(f"Fig. 10: P(n), φ = {phi:g}, distribution (1), N = {data.preset.n_bubbles}", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[0][1]
    unsh, sh = contacts_by_radius(data)
    for samples, colour, label in ((unsh, "0.4", "unsheared"), (sh, COLOURS[dist], f"sheared, γ̇τ_d = {rate:g}")):
        if not samples:
            continue
        n = np.concatenate([s[0] for s in samples]).astype(float)
        radius = np.concatenate([s[1] for s in samples])
        edges = np.quantile(radius, np.linspace(0, 1, 9))
        mid, mean, err = [], [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (radius >= lo) & (radius <= hi)
            if sel.sum() > 1:
                mid.append(radius[sel].mean())
                mean.append(n[sel].mean())
                err.append(n[sel].std(ddof=1) / math.sqrt(sel.sum() / max(1, len(samples))))
        ax.errorbar(mid, mean, yerr=err, color=colour, marker="o", capsize=2, label=label)
    ax.set_xlabel("bubble radius R/⟨R⟩")
    ax.set_ylabel("mean contacts n")
    ax.set_title("contacts by bubble size (octiles of R)", fontsize=9)
    ax.legend(fontsize=7)
    return _save(plt, fig, os.path.join(out, "fig10_contact_distribution.png"))


def fig_memory(data: Data, out):
    plt, fig, axes = _figure(1, 2)
    upto = 2.0 if data.preset.name != "quick" else data.preset.strain
    for ax, name, label in ((axes[0][0], "memory_fcc", "relaxed from the FCC start"),
                            (axes[0][1], "memory_preshear", "pre-sheared, then relaxed")):
        series = [data.records(r) for r in data.runs.get(name, [])]
        if not series:
            continue
        strain, values = _stack(series, "minus_tau_xy", upto)
        for v in values:
            ax.plot(strain, v, lw=0.8, alpha=0.6)
        ax.plot(strain, values.mean(axis=0), color="k", lw=1.6, label=f"mean of {len(values)}")
        ax.set_xlabel("strain γ")
        ax.set_ylabel("−τ_xy [σ/⟨R⟩]")
        ax.set_title(f"narrow, φ = 0.95, γ̇τ_d = {data.preset.memory_rate:g}: {label}", fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle("The narrow foam's memory: stick-slip from the crystal, none after pre-shear", fontsize=10)
    return _save(plt, fig, os.path.join(out, "fig_memory_narrow.png"))


def size_rows(data: Data):
    rows = data.tables.get("size", {}).get("rows", [])
    return sorted((r for r in rows if r["level"] == "group"), key=lambda r: (r["n_bubbles"], r["rate_tau_d"]))


def fig_size(data: Data, out):
    plt, fig, axes = _figure(1, 2)
    rows = size_rows(data)
    for ax, key, label in ((axes[0][0], "minus_tau_xy", "−τ_xy [σ/⟨R⟩]"), (axes[0][1], "mean_contacts", "⟨n⟩")):
        for n in sorted({r["n_bubbles"] for r in rows}):
            sel = [r for r in rows if r["n_bubbles"] == n]
            ax.errorbar([r["rate_tau_d"] for r in sel], [r[f"{key}_mean"] for r in sel],
                        yerr=[r[f"{key}_sem"] for r in sel], marker="o", capsize=2, label=f"N = {n}")
        ax.set_xscale("log")
        if key == "minus_tau_xy":
            ax.set_yscale("log")
        ax.set_xlabel("γ̇τ_d")
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
    fig.suptitle(f"Size check: φ = {data.preset.size_phi:g}, distribution (1)", fontsize=10)
    return _save(plt, fig, os.path.join(out, "fig_size_check.png"))


def draw_figures(data: Data, out) -> list[str]:
    os.makedirs(out, exist_ok=True)
    return [
        fig_startup(data, out, "minus_tau_xy", "−τ_xy [σ/⟨R⟩]", "fig03_startup_shear_stress.png",
                    "Fig. 3: shear stress after the onset of shear (seeds faint, their mean bold)"),
        fig_normal(data, out),
        fig_startup(data, out, "energy", "excess energy per bubble [σ⟨R⟩²]",
                    "fig05_startup_energy.png", "Fig. 5: excess surface energy per bubble after the onset of shear "
                    "(less its unsheared value)",
                    subtract_start=True),
        fig_flow(data, out, "minus_tau_xy", "−τ_xy [σ/⟨R⟩]", "fig06_flow_curves.png",
                 "Fig. 6: steady shear stress (bars: fluctuations' s.d., thin; standard error, thick; "
                 "dotted: Bingham fits)", fits=True),
        fig_flow(data, out, "eta", "η = −τ_xy/γ̇ [σ τ_d/⟨R⟩]", "fig07_viscosity.png",
                 "Fig. 7: viscosity (bars as Fig. 6)"),
        fig_yield(data, out),
        fig_contacts(data, out),
        fig_pn(data, out),
        fig_memory(data, out),
        fig_size(data, out),
    ]


# --- the report -----------------------------------------------------------------------

def _power_exponent(strain, values, upto):
    """The exponent p of |y − y(0)| ∝ γ^p over (0.15, 0.75)·upto (log–log least squares)."""
    y = np.abs(values - values[0])
    sel = (strain > 0.15 * upto) & (strain < 0.75 * upto) & (y > 0)
    if sel.sum() < 4:
        return math.nan
    return float(np.polyfit(np.log(strain[sel]), np.log(y[sel]), 1)[0])


def _fmt(x, digits=3):
    return "nan" if x is None or not np.isfinite(x) else f"{x:.{digits}g}"


def claims(data: Data) -> list[dict]:
    """Each claim of the paper with the numbers measured here and a verdict
    by the rule stated in ``rule``: "agrees", "disagrees" or "not shown"."""
    p = data.preset
    out = []
    fits = [b for b in data.bingham() if np.isfinite(b["tau0"])]  # series with too few rates have no fit

    # 1. Bingham above phi_c, none at 0.6
    lines, good_high, bad_low = [], [], []
    for b in sorted(fits, key=lambda b: (b["distribution"], b["gas_fraction"])):
        sig = b["tau0"] / b["tau0_err"] if b["tau0_err"] and np.isfinite(b["tau0_err"]) else math.nan
        lines.append(f"φ = {b['gas_fraction']:g} ({b['distribution']}): τ0 = {_fmt(b['tau0'])} ± "
                     f"{_fmt(b['tau0_err'], 2)} ({_fmt(sig, 2)}σ), k = {_fmt(b['k'])}, χ²/dof = "
                     f"{_fmt(b['chi2_red'], 2)}, p = {_fmt(b['p_value'], 2)} ({b['quality']})")
        if b["gas_fraction"] > 0.62:
            good_high.append(sig > 3 and b["quality"] == "good")
        elif b["gas_fraction"] <= 0.6 + 1e-9:
            bad_low.append(not (sig > 3 and b["quality"] == "good"))
    out.append({"claim": "Bingham behaviour τ = τ0 + kγ̇ above φ_c ≈ 0.62; none at φ = 0.6",
                "rule": f"agrees when every fit above 0.62 has τ0 > 3σ and p ≥ 0.01 over γ̇τ_d ≤ {p.fit_rates[1]:g}, "
                        "and no fit at 0.6 does",
                "numbers": lines,
                "verdict": ("not shown" if not good_high else
                            "agrees" if all(good_high) and (not bad_low or all(bad_low)) else "disagrees")})

    # 2. time averages independent of the distribution
    groups = data.steady_groups()
    pulls, rel = [], []
    for g in groups:
        if g["distribution"] != "wide":
            continue
        other = next((h for h in groups if h["distribution"] == "narrow" and math.isclose(h["gas_fraction"],
                      g["gas_fraction"]) and math.isclose(h["rate_tau_d"], g["rate_tau_d"])), None)
        if other is None:
            continue
        d = g["minus_tau_xy_mean"] - other["minus_tau_xy_mean"]
        s = math.hypot(g["minus_tau_xy_sem"], other["minus_tau_xy_sem"])
        pulls.append(d / s if s > 0 else math.nan)
        rel.append(d / g["minus_tau_xy_mean"])
    pulls, rel = np.array(pulls), np.array(rel)
    within = float(np.mean(np.abs(pulls) < 3)) if len(pulls) else math.nan
    out.append({"claim": "time-averaged stresses do not depend on the size distribution",
                "rule": "agrees when ≥ 90 % of the (φ, γ̇) pairs differ by < 3 standard errors",
                "numbers": [f"{len(pulls)} pairs: {100 * within:.0f} % within 3σ; median |wide − narrow|/wide = "
                            f"{_fmt(np.median(np.abs(rel)) if len(rel) else math.nan, 2)}, largest "
                            f"{_fmt(np.max(np.abs(rel)) if len(rel) else math.nan, 2)}; median pull "
                            f"{_fmt(np.median(pulls) if len(pulls) else math.nan, 2)}"],
                "verdict": "not shown" if not len(pulls) else "agrees" if within >= 0.9 else "disagrees"})

    # 3-4. tau0 near Mason even at high phi; the maximum stress diverging from it. The paper's Fig. 8
    # does not say which distribution it shows: each is judged
    peaks = max_startup_stress(data)
    for dist in p.distributions:
        lines, ratios_t0, ratios_max = [], [], []
        for b in sorted((b for b in fits if b["distribution"] == dist), key=lambda b: b["gas_fraction"]):
            mason = float(mason_yield_stress(b["gas_fraction"]))
            if mason <= 0:
                continue
            peak = peaks.get((b["gas_fraction"], dist), (math.nan,))[0]
            ratios_t0.append((b["gas_fraction"], b["tau0"] / mason))
            ratios_max.append((b["gas_fraction"], peak / mason))
            lines.append(f"φ = {b['gas_fraction']:g}: Mason {_fmt(mason)}; τ0 = {_fmt(b['tau0'])} "
                         f"({_fmt(b['tau0'] / mason, 2)}×); maximum start-up stress {_fmt(peak)} "
                         f"({_fmt(peak / mason, 2)}×)")
        high = [r for phi, r in ratios_t0 if phi >= 0.85]
        out.append({"claim": f"τ0 follows Mason et al.'s 0.51(φ − 0.62)² even at high φ ({dist})",
                    "rule": "agrees when τ0/Mason is within 0.5–2 at every φ ≥ 0.85",
                    "numbers": lines,
                    "verdict": "not shown" if not high else "agrees" if all(0.5 <= r <= 2 for r in high)
                    else "disagrees"})
        mx = [(phi, r) for phi, r in ratios_max if np.isfinite(r)]
        grows = len(mx) >= 3 and mx[-1][1] > mx[len(mx) // 2][1] * 1.2
        out.append({"claim": f"the maximum (yield) stress diverges from Mason's line at high φ ({dist})",
                    "rule": "agrees when max/Mason grows by > 20 % from the middle φ to the highest",
                    "numbers": [", ".join(f"φ = {phi:g}: {_fmt(r, 2)}×" for phi, r in mx)],
                    "verdict": "not shown" if len(mx) < 3 else "agrees" if grows else "disagrees"})

    # 5. yield stress vs steady stress, wide and narrow
    lines, ratio = [], {}
    for rate in (0.1, 0.01):
        for dist in p.distributions:
            series = data.startup(0.95, rate, dist)
            if not series:
                continue
            peak = [float(np.max(s["minus_tau_xy"][s["strain"] <= p.transient_strain + 1e-9])) for s in series]
            steady = [float(np.mean(s["minus_tau_xy"][s["strain"] >= p.transient_strain])) for s in series]
            r = float(np.mean(peak) / np.mean(steady))
            ratio[(rate, dist)] = r
            lines.append(f"γ̇τ_d = {rate:g}, {dist}: maximum {_fmt(np.mean(peak))}, steady {_fmt(np.mean(steady))}, "
                         f"ratio {_fmt(r, 3)} ({len(series)} seeds)")
    ok = [ratio.get((rate, "narrow"), math.nan) > ratio.get((rate, "wide"), math.nan) for rate in (0.1, 0.01)
          if (rate, "wide") in ratio and (rate, "narrow") in ratio]
    out.append({"claim": "the yield stress is only slightly above the steady stress for the wide distribution, "
                         "well above it for the narrow one",
                "rule": "agrees when the narrow foam's maximum/steady ratio exceeds the wide foam's at each rate",
                "numbers": lines, "verdict": "not shown" if not ok else "agrees" if all(ok) else "disagrees"})

    # 6. N1, N2, energy parabolic before yield, tau linear
    lines, exps = [], {}
    for dist in p.distributions:
        series = data.startup(0.95, 0.01, dist) or data.startup(0.95, 0.1, dist)
        if not series:
            continue
        strain, tau = _stack(series, "minus_tau_xy", p.transient_strain)
        mean_tau = tau.mean(axis=0)
        yield_strain = float(strain[int(np.argmax(mean_tau))])
        for key in ("minus_tau_xy", "n1", "n2", "energy"):
            s, v = _stack(series, key, p.transient_strain)
            exps[(dist, key)] = _power_exponent(s, v.mean(axis=0), yield_strain)
        lines.append(f"{dist} (γ̇τ_d = {abs(series[0]['rate']):g}, yield strain {yield_strain:.3g}): exponents of "
                     f"|y − y(0)| ∝ γ^p: τ {_fmt(exps[(dist, 'minus_tau_xy')], 2)}, N1 {_fmt(exps[(dist, 'n1')], 2)}, "
                     f"N2 {_fmt(exps[(dist, 'n2')], 2)}, energy {_fmt(exps[(dist, 'energy')], 2)}")
    par = [exps[(d, k)] for d in p.distributions for k in ("n1", "energy") if (d, k) in exps]
    lin = [exps[(d, "minus_tau_xy")] for d in p.distributions if (d, "minus_tau_xy") in exps]
    out.append({"claim": "before yield τ_xy rises about linearly, N1, N2 and the energy parabolically",
                "rule": "agrees when τ's exponent is 0.7–1.3 and N1's and the energy's are 1.6–2.4 (N2 reported)",
                "numbers": lines,
                "verdict": "not shown" if not par else "agrees" if all(1.6 <= e <= 2.4 for e in par)
                and all(0.7 <= e <= 1.3 for e in lin) else "disagrees"})

    # 7. rate-independent viscosity at high rates
    lines, flat = [], []
    for dist in p.distributions:
        for phi in sorted({g["gas_fraction"] for g in groups}):
            rows = sorted((g for g in groups if g["distribution"] == dist and math.isclose(g["gas_fraction"], phi)),
                          key=lambda g: g["rate_tau_d"])
            if len(rows) < 2:
                continue
            r = rows[-1]["eta_mean"] / rows[-2]["eta_mean"]
            flat.append(r)
            lines.append(f"{dist}, φ = {phi:g}: η({rows[-1]['rate_tau_d']:g}) / η({rows[-2]['rate_tau_d']:g}) = "
                         f"{_fmt(r, 3)}")
    out.append({"claim": "at high rates the viscosity no longer depends on the rate",
                "rule": "agrees when η at the two highest rates differ by < 25 % at every φ",
                "numbers": lines,
                "verdict": "not shown" if not flat else "agrees" if all(0.75 < r < 1.25 for r in flat) else
                "disagrees"})

    # 8-9. shear lowers <n>; mu2 up for narrow, down for wide (phi = 0.95)
    rest = unsheared(data, 0.95)
    lines, lower, mu = [], [], {}
    for dist in p.distributions:
        rows = sorted((g for g in groups if g["distribution"] == dist and math.isclose(g["gas_fraction"], 0.95)),
                      key=lambda g: g["rate_tau_d"])
        if not rows or dist not in rest:
            continue
        n0, m0 = rest[dist][0], rest[dist][1]
        lines.append(f"{dist}: unsheared ⟨n⟩ = {n0:.3f}, μ2 = {m0:.3f}; sheared " + ", ".join(
            f"γ̇τ_d {g['rate_tau_d']:g}: ⟨n⟩ {g['mean_contacts_mean']:.3f}, μ2 {g['mu2_mean']:.3f}" for g in rows))
        lower += [g["mean_contacts_mean"] < n0 for g in rows]
        mu[dist] = [g["mu2_mean"] - m0 for g in rows]
    out.append({"claim": "shear lowers the mean number of contacts ⟨n⟩, more so at higher rates",
                "rule": "agrees when ⟨n⟩ is below its unsheared value at every rate (φ = 0.95, both distributions)",
                "numbers": lines, "verdict": "not shown" if not lower else "agrees" if all(lower) else "disagrees"})
    ok = ("narrow" in mu and all(d > 0 for d in mu["narrow"])) and ("wide" in mu and all(d < 0 for d in mu["wide"]))
    out.append({"claim": "shear raises μ2 for the narrow distribution and lowers it for the wide one",
                "rule": "agrees when μ2 − μ2(unsheared) is > 0 at every rate for narrow and < 0 for wide",
                "numbers": [f"{d}: μ2 − μ2(unsheared) = " + ", ".join(_fmt(x, 2) for x in v) for d, v in mu.items()],
                "verdict": "not shown" if len(mu) < 2 else "agrees" if ok else "disagrees"})

    # 10. P(n) and n vs radius: large bubbles lose contacts
    unsh, sh = contacts_by_radius(data)
    verdict, lines = "not shown", []
    if unsh and sh:
        radius = np.concatenate([s[1] for s in unsh])
        hi, lo = np.quantile(radius, 0.75), np.quantile(radius, 0.25)

        def mean_n(samples, pick):
            return float(np.mean([n[pick(r)].mean() for n, r in samples]))

        d_big = mean_n(sh, lambda r: r >= hi) - mean_n(unsh, lambda r: r >= hi)
        d_small = mean_n(sh, lambda r: r <= lo) - mean_n(unsh, lambda r: r <= lo)
        lines.append(f"change of mean n under shear: largest quarter of bubbles {d_big:+.3f}, smallest quarter "
                     f"{d_small:+.3f} ({len(sh)} sheared frames, {len(unsh)} unsheared)")
        verdict = "agrees" if d_big < d_small else "disagrees"
    out.append({"claim": "sheared foams lose contacts mostly on large, many-sided bubbles (Fig. 10)",
                "rule": "agrees when the largest quarter of bubbles loses more contacts than the smallest quarter",
                "numbers": lines, "verdict": verdict})

    # 11. size independence
    rows = size_rows(data)
    lines, pulls = [], []
    sizes = sorted({r["n_bubbles"] for r in rows})
    for rate in sorted({r["rate_tau_d"] for r in rows}):
        at = {r["n_bubbles"]: r for r in rows if math.isclose(r["rate_tau_d"], rate)}
        if len(at) < 2:
            continue
        ref = at[sizes[-1]] if sizes[-1] in at else next(iter(at.values()))
        parts = []
        for n, r in sorted(at.items()):
            s = math.hypot(r["minus_tau_xy_sem"], ref["minus_tau_xy_sem"])
            pull = (r["minus_tau_xy_mean"] - ref["minus_tau_xy_mean"]) / s if s > 0 and r is not ref else 0.0
            if r is not ref:
                pulls.append(pull)
            parts.append(f"N = {n}: {_fmt(r['minus_tau_xy_mean'])} ± {_fmt(r['minus_tau_xy_sem'], 2)}")
        lines.append(f"γ̇τ_d = {rate:g}: " + "; ".join(parts))
    out.append({"claim": "N = 256, 500 and 1372 give the same time averages",
                "rule": "agrees when every size differs from the largest by < 3 standard errors",
                "numbers": lines + ([f"largest |pull| {_fmt(np.max(np.abs(pulls)), 2)}"] if pulls else []),
                "verdict": "not shown" if not pulls else "agrees" if np.max(np.abs(pulls)) < 3 else "disagrees"})

    # 12. memory of the narrow foam
    lines, over = [], {}
    for name in ("memory_fcc", "memory_preshear"):
        series = [data.records(r) for r in data.runs.get(name, [])]
        if not series:
            continue
        ratios, yields = [], []
        for s in series:
            early = s["strain"] <= p.transient_strain + 1e-9
            late = s["strain"] >= p.transient_strain
            ratios.append(float(np.max(s["minus_tau_xy"][early]) / np.mean(s["minus_tau_xy"][late])))
            yields.append(float(s["strain"][early][np.argmax(s["minus_tau_xy"][early])]))
        over[name] = float(np.mean(ratios))
        lines.append(f"{name.split('_')[1]}: maximum/steady {np.mean(ratios):.3f} (seeds {', '.join(f'{r:.2f}' for r in ratios)}); "
                     f"strain of the maximum {', '.join(f'{y:.3f}' for y in yields)}")
    out.append({"claim": "the narrow foam slips at well-defined strains from its relaxed crystal, not after pre-shear",
                "rule": "agrees when the overshoot (maximum/steady) from the FCC start exceeds the pre-sheared foam's "
                        "by > 10 %",
                "numbers": lines,
                "verdict": "not shown" if len(over) < 2 else "agrees"
                if over["memory_fcc"] > 1.1 * over["memory_preshear"] else "disagrees"})
    return out


def write_report(data: Data, path, figures, timings, device_text) -> str:
    lines = [f"# Reproduction report ({data.preset.name})", "",
             f"Devices: {device_text}. N = {data.preset.n_bubbles}, {data.preset.seeds} seeds, precision "
             f"{data.preset.precision}; each run sheared from its relaxed FCC start, the first "
             f"{data.preset.transient_strain:g} of strain the start-up (dropped from the averages).", "",
             "| study | runs | wall (s) | calls |", "| --- | --- | --- | --- |"]
    for name, (runs, wall, calls) in timings.items():
        lines.append(f"| {name} | {runs} | {wall:.1f} | {calls} |")
    total = sum(wall for _, wall, _ in timings.values())
    lines += ["", f"Wall in all: {total:.1f} s (each study's walls summed over the calls that ran it; "
              f"a study already done costs a call only the time to check it)."]
    lines += ["", "## Claims", ""]
    for c in claims(data):
        lines += [f"### {c['claim']}", "", f"**{c['verdict']}** — rule: {c['rule']}.", ""]
        lines += [f"- {n}" for n in c["numbers"]] + [""]
    lines += ["## Figures", ""] + [f"- {os.path.basename(f)}" for f in figures] + [""]
    text = "\n".join(lines)
    with open(path, "w") as f:
        f.write(text)
    return text


def reproduce(preset: Preset, out, executor_factory, *, figures_dir=None, device=None, quiet=False,
              stream=None) -> dict:
    """Run every study, collect, draw the figures (into ``figures_dir``,
    default ``<out>/figures``) and write ``<out>/REPORT.md``."""
    from .study import write_tables

    stream = stream or sys.stderr
    done = run_reproduction(preset, out, executor_factory, device=device, quiet=quiet, stream=stream)
    stopped = [s["exit_code"] for _, _, s, _ in done.values() if s["exit_code"] >= 128]
    if stopped:  # interrupted: no figures from studies half done
        return {"interrupted": stopped[0], "figures": [], "report": None, "failed": {}, "timings": {}}
    failed = {name: s for name, (_, _, s, _) in done.items() if s["exit_code"] != 0}
    folders = {name: folder for name, (_, folder, _, _) in done.items()}
    studies = {name: study for name, (study, _, _, _) in done.items()}
    data = Data(preset, folders, studies)
    for name, folder in folders.items():
        write_tables(folder, data.tables[name])
    figures_dir = figures_dir or os.path.join(out, "figures")
    figures = draw_figures(data, figures_dir)
    device_text = _device_text(device, folders, studies)
    timings = {name: (s["runs"], wall["wall_s"], wall["calls"]) for name, (_, _, s, wall) in done.items()}
    report = os.path.join(out, "REPORT.md")
    write_report(data, report, figures, timings, device_text)
    return {"figures": figures, "report": report, "failed": failed, "timings": timings}


def _device_text(device, folders, studies):
    """Where the runs ran: each done run's device (its file's saved plan),
    counted, with this call's device named."""
    import h5py

    counts = {}
    for name, folder in folders.items():
        for run in _runs(folder, studies[name]):
            try:
                with h5py.File(run["path"], "r") as f:
                    where = str(f["parameters/engine"].attrs["device"])
            except (OSError, KeyError):
                where = "unknown"
            counts[where] = counts.get(where, 0) + 1
    try:
        from .device import resolve_device
        from .study import expand

        here = resolve_device(device or expand(next(iter(studies.values())))[0].scene.run.device)
        names = {here.alias: f"{here.alias} ({here.name})"}
    except Exception:  # noqa: BLE001 - the report names what it can
        names = {}
    return ", ".join(f"{names.get(k, k)}: {n} runs" for k, n in sorted(counts.items(), key=lambda kv: -kv[1]))


#: the figures' file names, in draw_figures' order
FIGURES = ("fig03_startup_shear_stress.png", "fig04_startup_normal_stresses.png", "fig05_startup_energy.png",
           "fig06_flow_curves.png", "fig07_viscosity.png", "fig08_yield_stress.png", "fig09_contacts_vs_rate.png",
           "fig10_contact_distribution.png", "fig_memory_narrow.png", "fig_size_check.png")


def figure_names() -> tuple:
    return FIGURES
