"""`warpfoam reproduce --quick` end to end on the CPU: every study runs, every
figure and the report are written, each claim with its numbers and a
verdict; the figures are not overwritten without --overwrite; the presets'
studies are valid."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from warpfoam.reproduce import FIGURES, PRESETS, load_studies
from warpfoam.study import expand


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_expands_into_valid_scenes(name):
    studies = load_studies(PRESETS[name])
    assert {"steady_low", "steady_high", "contacts", "memory_fcc", "memory_preshear", "size"} <= set(studies)
    runs = {key: expand(study) for key, study in studies.items()}
    p = PRESETS[name]
    assert len(runs["steady_high"]) == len(p.phis_high) * len(p.rates_high) * len(p.distributions) * p.seeds
    for run in runs["steady_low"] + runs["steady_high"]:
        shear = run.scene.protocol[-1]
        assert shear.warmup_strain == 0.0  # the start-up is recorded: Figs. 3-5 and 8 read it
        assert abs(shear.shear_rate) * run.scene.dynamics.dt <= 0.02 + 1e-12
    if name == "default":
        lowest = {r.scene.system.gas_fraction: min(x.scene.protocol[-1].shear_rate for x in runs["steady_low"])
                  for r in runs["steady_low"]}
        assert set(lowest.values()) == {1e-5}  # the paper: 1e-5 for phi <= 0.7, 1e-4 above
        assert min(r.scene.protocol[-1].shear_rate for r in runs["steady_high"]) == 1e-4
        assert sorted({r.scene.system.n_bubbles for r in runs["size"]}) == [256, 500, 1372]


def steady_low_done(out):
    try:
        with open(out / "steady_low" / "index.json") as f:
            return json.load(f)["counts"]["done"] >= 1
    except (OSError, ValueError, KeyError):
        return False


def test_the_quick_reproduction_draws_every_figure_and_judges_every_claim(tmp_path):
    out, figures = tmp_path / "quick", tmp_path / "figures"
    cmd = [sys.executable, "-m", "warpfoam", "reproduce", "--quick", "--out", str(out), "--figures", str(figures),
           "--quiet", "--workers", "2"]
    # stopped by a signal to its whole process group (timeout, a batch system) during the first study: it
    # stops there, with no figures and no report, and the same command goes on from where it was
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not steady_low_done(out) and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        os.killpg(first.pid, signal.SIGTERM)
        _, err = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            os.killpg(first.pid, signal.SIGKILL)
            first.communicate()
    assert first.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert "interrupted; run the same command again" in err
    # stopped in its first study (or, on a slow start, the next): never as far as the last
    assert not (out / "REPORT.md").exists() and not (out / "size").exists() and not figures.exists()
    assert json.loads((out / "walls.json").read_text())["steady_low"]["calls"] == 1
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    for name in FIGURES:
        path = figures / name
        assert path.stat().st_size > 10_000, name  # a drawn figure, not an empty canvas
    report = (out / "REPORT.md").read_text()
    assert re.search(r"^\| steady_low \| \d+ \| [\d.]+ \| 2 \|$", report, flags=re.M), report  # its two calls
    assert re.search(r"^\| size \| \d+ \| [\d.]+ \| 1 \|$", report, flags=re.M), report
    verdicts = re.findall(r"^\*\*(agrees|disagrees|not shown)\*\* — rule: ", report, flags=re.M)
    assert len(verdicts) == report.count("\n### ") == 14
    # the claims the quick sizes can show are shown, each with its numbers
    assert verdicts.count("not shown") <= 2, report
    # again: the runs are done, the figures exist and are kept
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 2 and "exists; pass --overwrite" in again.stderr
    redraw = subprocess.run(cmd + ["--overwrite"], capture_output=True, text=True)
    assert redraw.returncode == 0, redraw.stderr[-2000:]
