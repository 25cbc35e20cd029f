"""Statistics of steady shear: the steady part of a run, block averages, the
Bingham fit. NumPy only (no SciPy), so that the package needs nothing more.

The rules, stated once (docs/studies.md repeats them):

* **transient**: of each recorded shear segment (one rate of a run), the
  records taken before the foam has been sheared by ``transient_strain`` *at
  that rate* are dropped. The strain counts from the start of the rate,
  warm-up included: a record at strain s into the recorded stretch, after a
  warm-up of w, is kept when w + s >= transient_strain. With a warm-up at
  least as long as the transient, nothing recorded is dropped.
* **block averaging** (Flyvbjerg & Petersen 1989): the kept series is
  averaged in pairs, level after level; at level k (blocks of B = 2^k
  records, m blocks) the standard error of the mean is
  SE(B) = std(blocks, ddof=1) / sqrt(m). The block length used is the
  smallest B with B^3 > 2 n (SE(B)/SE(1))^4 (Lee et al., Phys. Rev. E 83,
  066706 (2011), eq. 14; the rule of pyblock) among the levels with at least
  ``MIN_BLOCKS`` blocks. Where no level passes (the series is shorter than a
  few correlation times), the largest SE over those levels is reported and
  the result is flagged ``converged = False``: a lower bound, not an error
  bar to trust.
* **across seeds**: the mean of the runs' means, their standard deviation
  (ddof = 1: the paper's error bars are standard deviations) and the standard
  error sd/sqrt(n_seeds), but at least sqrt(Σ SE_i²)/n_seeds, what the runs'
  own block errors give the mean (with few seeds the means can agree by
  chance). With one seed the standard error is the run's block SE and the
  standard deviation is NaN.
* **Bingham fit** (eq. 14, τ = τ0 + k γ̇): weighted least squares over the
  rates in a stated range, weights 1/σ² from the seed groups' standard
  errors; parameter covariance (XᵀWX)⁻¹, multiplied by the reduced χ² when
  it is above 1. The fit is ``poor`` when the χ² p-value is below
  ``POOR_P_VALUE`` (0.01), ``untested`` with fewer than 3 rates (no degree
  of freedom left), and the yield stress is ``resolved`` when τ0 > 2 σ(τ0).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

#: fewest blocks a blocking level may have to be used
MIN_BLOCKS = 4
#: a Bingham fit whose χ² p-value is below this is "poor"
POOR_P_VALUE = 0.01
#: Mason, Bibette & Weitz (1996): τ0 ≈ 0.51 (σ/R)(φ − 0.62)² above φ_c = 0.62
MASON_PREFACTOR = 0.51
MASON_PHI_C = 0.62


def mason_yield_stress(phi):
    """Mason et al.'s static yield stress 0.51 (φ − 0.62)² (σ/⟨R⟩), 0 below φ_c."""
    phi = np.asarray(phi, dtype=float)
    return MASON_PREFACTOR * np.where(phi > MASON_PHI_C, phi - MASON_PHI_C, 0.0) ** 2


# --- block averaging ----------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class BlockResult:
    mean: float
    sem: float          # standard error of the mean at the chosen block length
    std: float          # standard deviation of the series (ddof = 1)
    n: int              # records
    block: int          # records per block at the chosen level (0: not computed)
    converged: bool     # the block-length rule was met


def blocking_levels(x) -> list[tuple[int, int, float]]:
    """(block length B, blocks m, SE(B)) for every level with m >= 2."""
    y = np.asarray(x, dtype=np.float64)
    out = []
    block = 1
    while len(y) >= 2:
        m = len(y)
        out.append((block, m, float(np.std(y, ddof=1) / math.sqrt(m))))
        half = m // 2
        y = 0.5 * (y[0:2 * half:2] + y[1:2 * half:2])
        block *= 2
    return out


def block_average(x, min_blocks: int = MIN_BLOCKS) -> BlockResult:
    """Mean and its standard error by blocking (the module's rule)."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return BlockResult(math.nan, math.nan, math.nan, 0, 0, False)
    mean = float(np.mean(x))
    if n == 1:
        return BlockResult(mean, math.nan, math.nan, 1, 0, False)
    std = float(np.std(x, ddof=1))
    levels = [lv for lv in blocking_levels(x) if lv[1] >= min_blocks]
    if not levels:
        return BlockResult(mean, std / math.sqrt(n), std, n, 1, False)
    se1 = levels[0][2]
    if se1 == 0.0:
        return BlockResult(mean, 0.0, std, n, 1, True)
    for block, _, se in levels:
        if block ** 3 > 2 * n * (se / se1) ** 4:
            return BlockResult(mean, se, std, n, block, True)
    block, _, se = max(levels, key=lambda lv: lv[2])
    return BlockResult(mean, se, std, n, block, False)


# --- across seeds -------------------------------------------------------------

def across_seeds(means, sems) -> tuple[float, float, float]:
    """(mean, standard error, standard deviation) over seeds (the module's
    rule): the standard error is sd/sqrt(n), but never less than what the
    runs' own block errors give the mean, sqrt(Σ sem_i²)/n (with few seeds
    the spread of the means can be small by chance)."""
    means = np.asarray(means, dtype=float)
    sems = np.asarray(sems, dtype=float)
    ok = np.isfinite(means)
    means, sems = means[ok], sems[ok]
    if len(means) == 0:
        return math.nan, math.nan, math.nan
    if len(means) == 1:
        return float(means[0]), float(sems[0]), math.nan
    sd = float(np.std(means, ddof=1))
    within = float(np.sqrt(np.sum(sems ** 2)) / len(means)) if np.all(np.isfinite(sems)) else 0.0
    return float(np.mean(means)), max(sd / math.sqrt(len(means)), within), sd


# --- χ² and the Bingham fit ---------------------------------------------------

def _gamma_q(a: float, x: float) -> float:
    """Regularised upper incomplete gamma Q(a, x) (series below a + 1, else a
    continued fraction; Numerical Recipes §6.2)."""
    if x <= 0:
        return 1.0
    lg = math.lgamma(a)
    if x < a + 1:
        term = total = 1.0 / a
        ap = a
        for _ in range(10000):
            ap += 1
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-15:
                break
        return max(0.0, 1.0 - total * math.exp(-x + a * math.log(x) - lg))
    tiny = 1e-300
    b = x + 1 - a
    c = 1 / tiny
    d = 1 / b
    h = d
    for i in range(1, 10000):
        an = -i * (i - a)
        b += 2
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1 / d
        delta = d * c
        h *= delta
        if abs(delta - 1) < 1e-15:
            break
    return math.exp(-x + a * math.log(x) - lg) * h


def chi2_sf(chi2: float, dof: int) -> float:
    """P(χ²_dof > chi2), the p-value of a χ² with ``dof`` degrees of freedom."""
    if dof <= 0 or not math.isfinite(chi2):
        return math.nan
    return _gamma_q(0.5 * dof, 0.5 * chi2)


def linear_fit(x, y, sigma=None) -> dict:
    """Weighted least squares y = a + b x (weights 1/σ²; unweighted where σ is
    missing, zero or not finite anywhere). Returns a, b, their covariance
    (scaled by the reduced χ² when above 1, and always when unweighted), χ²,
    degrees of freedom, reduced χ², p-value and whether it was weighted."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    n = len(x)
    weighted = sigma is not None and np.all(np.isfinite(sigma)) and np.all(np.asarray(sigma, dtype=float) > 0)
    w = 1.0 / np.asarray(sigma, dtype=float) ** 2 if weighted else np.ones(n)
    design = np.stack([np.ones(n), x], axis=1)
    sw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(design * sw[:, None], y * sw, rcond=None)
    a, b = float(coef[0]), float(coef[1])
    resid = y - (a + b * x)
    chi2 = float(np.sum(w * resid ** 2))
    dof = n - 2
    try:
        cov = np.linalg.inv(design.T @ (design * w[:, None]))
    except np.linalg.LinAlgError:
        cov = np.full((2, 2), math.nan)
    red = chi2 / dof if dof > 0 else math.nan
    if dof > 0 and (not weighted or red > 1):
        cov = cov * red
    return {"intercept": a, "slope": b, "cov": cov, "chi2": chi2 if weighted else math.nan, "dof": dof,
            "chi2_red": red if weighted else math.nan, "p_value": chi2_sf(chi2, dof) if weighted else math.nan,
            "weighted": bool(weighted)}


def bingham_fit(rates, tau, sigma, rate_range=(0.0, 0.1)) -> dict:
    """The Bingham form τ = τ0 + k γ̇ (eq. 14) fitted to the points whose
    |γ̇| lies in ``rate_range`` (inclusive), by :func:`linear_fit`.

    Returns tau0, tau0_err, k, k_err, cov (τ0, k), chi2, dof, chi2_red,
    p_value, n_points, rate_min/rate_max (of the points used), weighted, and
    ``quality``: "poor" (p-value < POOR_P_VALUE), "ok", "untested" (2 points:
    no degree of freedom to test the form) or "no_fit" (fewer than 2), and
    ``yield_stress``: "resolved" where τ0 > 2 σ(τ0), else "unresolved".
    """
    rates = np.abs(np.asarray(rates, dtype=float))
    tau = np.asarray(tau, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    lo, hi = rate_range
    use = (rates >= lo) & (rates <= hi) & np.isfinite(tau)
    out = {"n_points": int(use.sum()), "rate_min": float(rates[use].min()) if use.any() else math.nan,
           "rate_max": float(rates[use].max()) if use.any() else math.nan}
    nan = math.nan
    if use.sum() < 2 or len(np.unique(rates[use])) < 2:
        out.update(tau0=nan, tau0_err=nan, k=nan, k_err=nan, cov=nan, chi2=nan, dof=int(use.sum()) - 2,
                   chi2_red=nan, p_value=nan, weighted=False, quality="no_fit", yield_stress="unresolved")
        return out
    fit = linear_fit(rates[use], tau[use], sigma[use])
    cov = fit["cov"]
    tau0_err, k_err = float(math.sqrt(cov[0, 0])), float(math.sqrt(cov[1, 1]))
    if fit["dof"] <= 0:
        quality = "untested"
    elif not fit["weighted"]:
        quality = "untested"  # no error bars to test the residuals against
    else:
        quality = "poor" if fit["p_value"] < POOR_P_VALUE else "ok"
    out.update(tau0=fit["intercept"], tau0_err=tau0_err, k=fit["slope"], k_err=k_err, cov=float(cov[0, 1]),
               chi2=fit["chi2"], dof=fit["dof"], chi2_red=fit["chi2_red"], p_value=fit["p_value"],
               weighted=fit["weighted"], quality=quality,
               yield_stress="resolved" if fit["intercept"] > 2 * tau0_err else "unresolved")
    return out


# --- the steady part of a run -------------------------------------------------

#: the collected observables: column name -> how it is read
OBSERVABLES = ("minus_tau_xy", "eta", "n1", "n2", "mean_contacts", "mu2", "energy_per_bubble")


def steady_segments(path, scene, transient_strain: float) -> list[dict]:
    """The steady records of every recorded shear segment of a run's H5MD
    file (the transient rule of this module).

    Returns one dict per recorded shear segment: ``segment`` (index in the
    run's plan), ``stage``, ``shear_rate``, ``strain_recorded`` (the planned
    recorded strain), ``warmup_strain``, ``strain_used`` (strain spanned by
    the kept records), ``n_records`` (kept) and ``series``: each name of
    :data:`OBSERVABLES` that the file holds -> its kept values, plus
    ``P_n`` (records × bins) where the histogram was recorded.
    """
    import h5py

    from .h5md import shear_stress_entry
    from .runner import plan

    segments = plan(scene)
    out = []
    with h5py.File(path, "r") as f:
        obs = f["observables"]
        if "segment" not in obs or "strain" not in obs:
            return []
        seg_of = obs["segment"]["value"][()]
        strain = obs["strain"]["value"][()]
        entry = shear_stress_entry(f)

        def read(name):
            return obs[name]["value"][()] if name in obs else None

        if entry == (1, 0) and "shear_stress" in obs:
            tau = read("shear_stress")
        elif "stress" in obs:
            tau = obs["stress"]["value"][:, 1, 0]  # τ[y, x], the traction (older files stored τ[x, y] as shear_stress)
        else:
            tau = None
        columns = {"minus_tau_xy": None if tau is None else -tau, "n1": read("n1"), "n2": read("n2"),
                   "mean_contacts": read("mean_contacts"), "mu2": read("contact_variance"),
                   "energy_per_bubble": read("energy_per_bubble")}
        hist = read("contact_histogram")
        for index, seg in enumerate(segments):
            if seg.mode != "shear" or not seg.record:
                continue
            rows = np.nonzero(seg_of == index)[0]
            if len(rows) == 0:
                continue
            prev = segments[index - 1] if index > 0 else None
            warm = (prev.strain if prev is not None and not prev.record and prev.mode == "shear"
                    and prev.stage == seg.stage and prev.shear_rate == seg.shear_rate else 0.0)
            into = np.abs(strain[rows] - strain[rows[0]])
            keep = rows[warm + into >= transient_strain - 1e-12]
            series = {}
            for name, values in columns.items():
                if values is not None:
                    series[name] = np.asarray(values[keep], dtype=np.float64)
            if "minus_tau_xy" in series:
                series["eta"] = series["minus_tau_xy"] / abs(seg.shear_rate)
            if hist is not None:
                series["P_n"] = np.asarray(hist[keep], dtype=np.float64)  # the file holds P(n) itself
            used = float(np.ptp(strain[keep])) if len(keep) else 0.0
            out.append({"segment": index, "stage": seg.stage, "shear_rate": float(seg.shear_rate),
                        "strain_recorded": float(seg.strain), "warmup_strain": float(warm), "strain_used": used,
                        "n_records": int(len(keep)), "series": series})
    return out
