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
