"""scripts/tradeoffs.py end to end on a tiny stretch: the table's numbers and
their error bars as the script computes them."""

import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_tradeoffs_measures_each_choice_against_the_reference(tmp_path):
    out = tmp_path / "t.json"
    proc = subprocess.run([sys.executable, "scripts/tradeoffs.py", "--seeds", "2", "--fractions", "0.9", "--rates", "3",
                           "--warmup", "0.01", "--strain", "0.04", "--choices", "law (9)", "Δt × 2",
                           "--json", str(out), "--plot", str(tmp_path / "t.png")],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    (case,) = r["cases"]
    assert set(case["choices"]) == {"reference", "law (9)", "Δt × 2"}
    ref, law9, coarse = (case["choices"][k] for k in ("reference", "law (9)", "Δt × 2"))
    # the reference at a quarter of the rate's Δt, the others at 1 and 2 times it
    assert ref["dt"] == law9["dt"] / 4 and coarse["dt"] == 2 * law9["dt"]
    assert ref["steps"] == 4 * law9["steps"] == 8 * coarse["steps"] > 0  # the same strain recorded
    # the reference against itself: no difference; law (9): its paired difference and error bar as defined
    for name, c in ref["compare"].items():
        assert c["diff"] == 0 and c["real"] is False
    values, reference = np.array(law9["values"]), np.array(ref["values"])
    d = values[:, 0] - reference[:, 0]
    c = law9["compare"]["minus_tau_xy"]
    assert c["diff"] == np.mean(d) and np.isclose(c["se"], np.std(d, ddof=1) / np.sqrt(2))
    assert np.isclose(c["relative"], np.mean(d) / abs(np.mean(reference[:, 0])))
    assert c["real"] == bool(abs(np.mean(d)) > 12.71 * c["se"])
    assert law9["seconds_per_strain"] > 0 and (tmp_path / "t.png").stat().st_size > 10_000
    assert "reference" in proc.stdout and "law (9)" in proc.stdout


def _case(rate, seconds, relative, real):
    """A case of a tradeoffs JSON: each choice's seconds a unit of strain and
    its −τ_xy difference (the other observables at zero)."""
    choices = {}
    for name in seconds:
        compare = {obs: {"relative": 0.0, "real": False} for obs in
                   ("minus_tau_xy", "n1", "mean_contacts", "mu2", "energy_per_bubble")}
        compare["minus_tau_xy"] = {"relative": relative[name], "real": real[name]}
        choices[name] = {"seconds_per_strain": seconds[name], "failure": None, "compare": compare}
    return {"gas_fraction": 0.8, "rate": rate, "choices": choices}


def test_the_summary_table_is_computed_from_the_json_files(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("tradeoffs", os.path.join(ROOT, "scripts", "tradeoffs.py"))
    tradeoffs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tradeoffs)
    errors = {"device_name": "NVIDIA H100 80GB HBM3", "cases": [
        _case(0.1, {"law (9)": 2.0, "Euler": 1.0}, {"law (9)": 0.01, "Euler": 0.02}, {"law (9)": True, "Euler": False}),
        _case(3.0, {"law (9)": 4.0, "Euler": 3.0}, {"law (9)": -0.005, "Euler": 0.03},
              {"law (9)": False, "Euler": True})]}
    costs = {"device_name": "cpu", "cases": [_case(0.1, {"law (9)": 1.0, "rigorous": 4.25}, {"law (9)": 0, "rigorous": 0},
                                                   {"law (9)": False, "rigorous": False})]}
    paths = []
    for k, data in enumerate((errors, costs)):
        paths.append(str(tmp_path / f"{k}.json"))
        with open(paths[-1], "w") as f:
            json.dump(data, f)
    table = tradeoffs.summary(paths).splitlines()
    assert table[0].startswith("| choice | cost ÷ law (9)'s: H100, γ̇τ_d = 0.1, 3 | cost ÷ law (9)'s: cpu, γ̇τ_d = 0.1 |")
    rows = {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in table[2:] if line.startswith("| ")}
    # Euler: 1/2 and 3/4 of law (9)'s cost; +2 % and +3 % in −τ_xy, real in one case of two
    assert rows["Euler"][:3] == ["0.50–0.75", "—", "+2.00 … +3.00 (1/2)"]
    assert rows["law (9)"][:3] == ["1.00", "1.00", "-0.50 … +1.00 (1/2)"]
    # a choice timed only in the second file: its cost there, no differences
    assert rows["rigorous"][:3] == ["—", "4.25", "—"]
