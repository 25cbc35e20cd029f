"""Studies without running the engine: the study file, its expansion and its
errors, the statistics (blocking, the Bingham fit, χ²) and the ETA."""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpfoam.analysis import (across_seeds, block_average, bingham_fit, chi2_sf, linear_fit,
                               mason_yield_stress)
from warpfoam.scene import STABLE_STEPS, results_hash, scene_from_toml
from warpfoam.study import (RUN_FILE, StudyError, eta_seconds, expand, load_study, study_from_dict,
                            study_warnings)

STUDIES = Path(__file__).parent.parent / "scenes" / "studies"

BASE = {
    "system": {"n_bubbles": 108, "gas_fraction": 0.9, "seed": 0},
    "record": {"every": 10},
    "run": {"device": "cpu", "plot": False},
    "protocol": [{"kind": "equilibrate", "max_steps": 100}, {"kind": "shear", "shear_rate": 0.1, "strain": 1.0}],
}


def make(axes, **sections):
    data = {"study": {"name": "t"}, "base": BASE, "axes": axes}
    data.update(sections)
    return study_from_dict(data, source="t.toml")


def test_the_example_study_expands_into_its_four_scenes():
    study = load_study(STUDIES / "flow_curve_2x2.toml")
    runs = expand(study)
    assert [r.axes for r in runs] == [{"system.gas_fraction": phi, "protocol.shear_rate": rate}
                                      for phi in (0.8, 0.9) for rate in (0.01, 0.1)]
    assert len({r.run_id for r in runs}) == 4
    for run in runs:
        scene = run.scene
        assert scene.system.gas_fraction == run.axes["system.gas_fraction"]
        shear = scene.protocol[1]
        assert shear.shear_rate == run.axes["protocol.shear_rate"]
        assert shear.strain == (2.0 if shear.shear_rate < 0.03 else 3.0)  # the strain rule
        assert shear.warmup_strain == 0.5
        assert scene.run.output == RUN_FILE
        # the id is the results hash of the scene file the study writes, read back
        assert run.run_id == results_hash(scene_from_toml(run.scene_toml))[:12]
    assert study_warnings(study, runs) == []


def test_the_paper_grid_is_192_valid_runs_each_stable_at_its_rate():
    study = load_study(STUDIES / "paper_grid.toml")
    runs = expand(study)
    assert len(runs) == 8 * 6 * 4 and len({r.run_id for r in runs}) == 192
    assert study_warnings(study, runs) == []  # no dt or gdot dt past what was measured stable
    limit = STABLE_STEPS["approximate"]["strain_per_step"]
    for run in runs:
        rate = run.scene.protocol[1].shear_rate
        dt = run.scene.dynamics.dt
        assert abs(rate) * dt <= limit and dt <= 0.02
        assert run.scene.protocol[1].strain == (2.0 if rate < 1e-3 else 10.0)
        assert run.scene.protocol[1].warmup_strain == 1.0
        every = run.scene.record.every
        assert every == max(10, round(0.01 / (rate * dt)))
    by_rate = {r.scene.protocol[1].shear_rate: r for r in runs}
    assert by_rate[10.0].scene.dynamics.dt == pytest.approx(0.002)
    assert {r.scene.system.seed for r in runs} == {0, 1, 2, 3}


def test_axes_take_lists_and_integer_ranges_and_stage_indices():
    study = make({"system": {"seed": "0..2"}, "protocol[1].shear_rate": [0.1, 0.2]})
    runs = expand(study)
    assert [(r.scene.system.seed, r.scene.protocol[1].shear_rate) for r in runs] == [
        (s, g) for s in (0, 1, 2) for g in (0.1, 0.2)]
    dist = make({"system.distribution": ["wide", {"relative_width": 0.1}]})
    widths = [expand(dist)[k].scene.system.distribution for k in (0, 1)]
    assert widths[0] == "wide" and widths[1].relative_width == 0.1


@pytest.mark.parametrize("axes, sections, where", [
    ({"system.gas_fractoin": [0.8]}, {}, "axes.system.gas_fractoin: unknown key"),
    ({"sytem.seed": [1]}, {}, "axes.sytem.seed: unknown key"),
    ({"protocol[5].shear_rate": [0.1]}, {}, "axes.protocol[5].shear_rate: the base scene has 2 stages"),
    ({"protocol.shear_rates": [[0.1]]}, {}, "axes.protocol.shear_rates: no stage of the base scene"),
    ({"protocol[0].shear_rate": [0.1]}, {}, "axes.protocol[0].shear_rate: unknown key for a 'equilibrate' stage"),
    ({"run.device": ["cpu", "cuda"]}, {}, "axes.run.device: changes no result"),
    ({"run.output": ["a.h5md"]}, {}, "axes.run.output: cannot be an axis"),
    ({"system.seed": "3..1"}, {}, "axes.system.seed: empty range"),
    ({"system.seed": "a..b"}, {}, "axes.system.seed: a string axis is an integer range"),
    ({"system.seed": []}, {}, "axes.system.seed: must be a non-empty list"),
    ({"system.seed": [1, 1]}, {}, "axes.system.seed: gives a value twice"),
    ({"system.gas_fraction": [0.9, 2.5]}, {}, "system.gas_fraction=2.5): system.gas_fraction: must be in"),
    ({"protocol.strain": [1.0]}, {"study": {"strain": {"default": 2.0}}}, "is set by the strain rule"),
    ({}, {"study": {"strain": {"below": [[0.1]]}}}, "study.strain.below: must be a list of [rate > 0"),
    ({}, {"study": {"dt": {"max": 0.02}}}, "study.dt.strain_per_step: missing"),
    ({}, {"study": {"record": {"strain_per_record": 0.01, "min_every": 0}}}, "study.record.min_every: must be"),
    ({}, {"collect": {"fit_rates": [0.1, 0.01]}}, "collect.fit_rates: must be [low, high]"),
    ({}, {"study": {"nmae": "x"}}, "study.nmae: unknown key"),
])
def test_a_bad_study_is_one_line_naming_the_key(axes, sections, where):
    data = {"study": {"name": "t"}, "base": BASE, "axes": axes}
    for key, value in sections.items():
        data[key] = {**data.get(key, {}), **value}
    with pytest.raises(StudyError) as caught:
        study_from_dict(data, source="t.toml")
    message = str(caught.value)
    assert "\n" not in message and message.startswith("t.toml: ") and where in message, message


def test_a_flow_curve_stage_gets_the_largest_strain_its_rates_are_given():
    base = dict(BASE, protocol=[{"kind": "flow_curve", "shear_rates": [1.0, 1e-4], "strain": 1.0}])
    study = study_from_dict({"base": base, "study": {"strain": {"default": 10.0, "below": [[1e-3, 2.0]]},
                                                     "dt": {"max": 0.02, "strain_per_step": 0.02}}},
                            source="fc.toml")
    (run,) = expand(study)
    assert run.scene.protocol[0].strain == 10.0 and run.scene.dynamics.dt == pytest.approx(0.02)


def test_the_record_rule_takes_the_accuracy_preset_s_time_step():
    # the base leaves dt to its preset: a record every 0.01 of strain at the preset's Δt for each rate
    base = dict(BASE, run={"accuracy": "reference"},
                protocol=[{"kind": "shear", "shear_rate": 0.1, "strain": 1.0}])
    study = study_from_dict({"base": base, "axes": {"protocol.shear_rate": [0.1, 3.0]},
                             "study": {"record": {"strain_per_record": 0.01, "min_every": 1}}}, source="p.toml")
    for run in expand(study):
        rate = run.scene.protocol[0].shear_rate
        dt = 0.25 * min(0.02, 0.01 / rate)
        assert run.scene.dynamics.dt == pytest.approx(dt) and run.scene.law.name == "rigorous"
        assert run.scene.record.every == round(0.01 / (rate * dt))


def test_the_command_refuses_a_bad_study_with_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[base.system]\nn_bubbles = 108\n[[base.protocol]]\nkind = "shear"\n'
                    '[axes]\nsystem.gas_fractoin = [0.8, 0.9]\n')
    done = subprocess.run([sys.executable, "-m", "warpfoam", "study", str(path), "--out", str(tmp_path)],
                          capture_output=True, text=True)
    lines = [line for line in done.stderr.splitlines() if line.startswith("warpfoam:")]
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert "axes.system.gas_fractoin: unknown key" in lines[0] and "Traceback" not in done.stderr
    assert not (tmp_path / "bad").exists()


# --- statistics ----------------------------------------------------------------------------

def ar1(rng, n, rho, size):
    """AR(1) series of unit stationary variance: its mean's true standard error
    is about sqrt((1 + rho) / (1 - rho) / n)."""
    noise = rng.normal(size=(size, n)) * math.sqrt(1 - rho ** 2)
    x = np.empty((size, n))
    x[:, 0] = rng.normal(size=size)
    for t in range(1, n):
        x[:, t] = rho * x[:, t - 1] + noise[:, t]
    return x


def test_blocking_gives_error_bars_that_cover_the_true_mean(rng):
    n, rho = 4096, 0.9
    series = ar1(rng, n, rho, 400)
    results = [block_average(x) for x in series]
    true_se = math.sqrt((1 + rho) / (1 - rho) / n)
    sems = np.array([r.sem for r in results])
    assert all(r.converged for r in results)
    assert np.median(sems) == pytest.approx(true_se, rel=0.15)  # the naive SE would be 4.4x smaller
    inside = np.mean([abs(r.mean) < 1.96 * r.sem for r in results])
    assert 0.88 < inside < 0.99, inside
    # a series shorter than its correlation length: flagged, not trusted
    assert not block_average(ar1(rng, 64, 0.995, 1)[0]).converged
    assert block_average([1.0]).n == 1 and math.isnan(block_average([]).mean)


def test_the_bingham_fit_recovers_tau0_and_k_with_error_bars_that_cover_them(rng):
    tau0, k = 0.08, 1.7
    rates = np.array([1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1])
    sigma = 0.004 + 0.02 * rates
    inside0 = inside_k = 0
    pulls = []
    trials = 2000
    for _ in range(trials):
        tau = tau0 + k * rates + rng.normal(size=len(rates)) * sigma
        fit = bingham_fit(rates, tau, sigma, (0.0, 0.1))
        assert fit["n_points"] == 6 and fit["dof"] == 4 and fit["weighted"]
        inside0 += abs(fit["tau0"] - tau0) < fit["tau0_err"]
        inside_k += abs(fit["k"] - k) < fit["k_err"]
        pulls.append((fit["tau0"] - tau0) / fit["tau0_err"])
    # 1-sigma coverage: 68 % where the covariance is used as is, a little more
    # where it is scaled up by a reduced chi2 above 1
    assert 0.65 < inside0 / trials < 0.80 and 0.65 < inside_k / trials < 0.80, (inside0, inside_k)
    assert abs(np.mean(pulls)) < 0.1  # unbiased
    fit = bingham_fit(rates, tau0 + k * rates, sigma)
    assert fit["tau0"] == pytest.approx(tau0, rel=1e-9) and fit["k"] == pytest.approx(k, rel=1e-9)
    assert fit["quality"] == "ok" and fit["yield_stress"] == "resolved"


def test_the_bingham_fit_says_where_it_is_poor_untested_or_impossible(rng):
    rates = np.geomspace(1e-4, 0.1, 6)
    sigma = np.full(6, 0.002)
    # phi = 0.6-like: a power law without a yield stress is no Bingham fluid
    power = 0.5 * rates ** 0.5 + rng.normal(size=6) * sigma
    fit = bingham_fit(rates, power, sigma)
    assert fit["quality"] == "poor" and fit["p_value"] < 0.01
    two = bingham_fit(rates[:2], power[:2], sigma[:2])
    assert two["quality"] == "untested" and two["dof"] == 0
    assert bingham_fit(rates[:1], power[:1], sigma[:1])["quality"] == "no_fit"
    # the fit range is honoured (inclusive): rates above it are left out
    ranged = bingham_fit(np.append(rates, 10.0), np.append(power, 50.0), np.append(sigma, 1.0), (0.0, 0.1))
    assert ranged["n_points"] == 6 and ranged["rate_max"] == pytest.approx(0.1)
    assert linear_fit([0, 1, 2], [1, 3, 5], None)["weighted"] is False


def test_chi2_p_values_match_scipy():
    stats = pytest.importorskip("scipy.stats")
    for dof in (1, 2, 3, 4, 7, 20, 60):
        for x in (0.01, 0.5, 1.0, 3.0, 10.0, 40.0, 100.0):
            assert chi2_sf(x, dof) == pytest.approx(stats.chi2.sf(x, dof), rel=1e-9, abs=1e-300)
    assert math.isnan(chi2_sf(1.0, 0))


def test_seed_groups_take_the_spread_of_their_means_but_no_less_than_the_runs_own_errors():
    mean, sem, sd = across_seeds([1.0, 1.2, 1.4, 1.6], [0.01] * 4)
    assert mean == pytest.approx(1.3) and sd == pytest.approx(np.std([1.0, 1.2, 1.4, 1.6], ddof=1))
    assert sem == pytest.approx(sd / 2)
    # two seeds that agree by chance: the runs' block errors bound the group's
    mean, sem, sd = across_seeds([0.10655, 0.10648], [0.0023, 0.0009])
    assert sd < 1e-4 and sem == pytest.approx(math.sqrt(0.0023 ** 2 + 0.0009 ** 2) / 2)
    assert across_seeds([2.0], [0.1]) == (2.0, 0.1, pytest.approx(math.nan, nan_ok=True))
    assert math.isnan(across_seeds([math.nan], [0.1])[0])


def test_mason_line():
    assert mason_yield_stress(0.6) == 0.0
    assert mason_yield_stress(0.72) == pytest.approx(0.51 * 0.1 ** 2)


# --- the ETA -----------------------------------------------------------------------------

def simulate_study(rng, slots, kinds, replicas, checkpoint_seconds=30.0, overhead=1.5):
    """A grid as the driver sees it, in simulated time: ``kinds`` rates, each
    run ``replicas`` times (gas fractions × seeds), N = 256; a run is an
    equilibration (planned 20000 steps, of which each run takes a random
    fraction) and a shear stretch whose length spans decades over the
    rates; a relaxation step costs 0.7 of a shear step, the fast rates' many
    records up to 3× more a step, each run's speed varies by ±20 % (its φ)
    and each run costs ``overhead`` seconds besides (start-up, files). Runs
    are handed out as the driver does (run_order) to ``slots`` workers; the
    driver sees a run's progress only at its checkpoints (every
    ``checkpoint_seconds``). Yields (time, true seconds left, the driver's
    ETA) at tenths of the study's duration."""
    from warpfoam.study import RunWork, relax_fraction, run_order

    n = 256
    kind_shear = np.geomspace(300, 1.5e6, kinds).astype(int)
    kind_cost = np.geomspace(3.0, 1.0, kinds)  # a shear step's cost: records weigh most at the fast rates
    runs = [(k, r) for k in range(kinds) for r in range(replicas)]
    count = len(runs)
    speed = 1e6 * rng.uniform(0.8, 1.2, size=count)  # bubble-steps/s of a worker on plain shear steps
    shear = np.array([kind_shear[k] for k, _ in runs])
    cost_step = np.array([kind_cost[k] for k, _ in runs])
    relax_max = 20000
    used = (relax_max * rng.uniform(0.05, 1.0, size=count)).astype(int)
    works = [RunWork((relax_max, int(s)), (True, False), n, every=int(k)) for (k, _), s in zip(runs, shear)]
    relax_time = 0.7 * used * n / speed
    shear_rate = speed / cost_step  # bubble-steps/s in the shear stretch
    cost = overhead + relax_time + shear * n / shear_rate  # seconds of each run
    order = run_order([(i, works[i].kind, works[i].left(None, 1.0)) for i in range(count)])
    free = np.zeros(slots)
    start = np.zeros(count)
    for i in order:
        w = int(np.argmin(free))
        start[i] = free[w]
        free[w] += cost[i]
    end = start + cost
    total = end.max()

    def checkpoint_at(i, t):
        """(time of the last checkpoint the driver can see, its (step, segment, k)), or None."""
        if t >= end[i]:
            return end[i], (int(used[i] + shear[i]), 2, 0)
        if t < start[i]:
            return None
        seen = start[i] + math.floor((t - start[i]) / checkpoint_seconds) * checkpoint_seconds
        into = seen - start[i] - overhead / 2  # half the overhead before the first step
        if seen <= start[i] or into < 0:
            return None
        if into < relax_time[i]:
            k = int(into * speed[i] / (0.7 * n))
            return seen, (k, 0, k)
        k = min(int(shear[i]) - 1, int((into - relax_time[i]) * shear_rate[i] / n))
        return seen, (int(used[i]) + k, 1, k)

    for tenth in range(1, 10):
        t = total * tenth / 10
        seen = [checkpoint_at(i, t) for i in range(count)]
        fraction = relax_fraction([works[i].relax_seen(c[1]) for i, c in enumerate(seen) if c is not None])
        finished, running, queued = [], [], []
        for i, c in enumerate(seen):
            kind = works[i].kind
            if t >= end[i]:
                finished.append((kind, c[1][0] * n, cost[i]))
            elif t >= start[i]:
                left = works[i].left(c[1] if c else None, fraction)
                if c is not None:
                    running.append((kind, left, t - c[0], True, c[1][0] * n, c[0] - start[i]))
                else:
                    running.append((kind, left, t - start[i], False, 0.0, 0.0))
            else:
                queued.append((kind, works[i].left(None, fraction)))
        yield t, total - t, eta_seconds(finished, running, queued, min(slots, count))


@pytest.mark.parametrize("slots, overhead", [(2, 1.5), (16, 1.5), (2, 5.0), (16, 5.0)])
def test_the_eta_is_right_within_a_factor_of_two_once_a_tenth_is_done(rng, slots, overhead):
    ratios = []
    for _ in range(200):
        grid = simulate_study(rng, slots, kinds=int(rng.integers(2, 7)), replicas=int(rng.integers(1, 5 * slots)),
                              overhead=overhead)
        for t, true_left, eta in grid:
            if true_left < 120 or t < 60 or eta is None:  # within a checkpoint or two of the start or the end
                continue
            ratios.append(eta / true_left)
    assert len(ratios) > 100  # studies long enough to judge
    assert 0.5 <= min(ratios) and max(ratios) <= 2.0, (min(ratios), max(ratios))


def simulate_batch(rng, kinds, replicas, fixed_share, chunk_share, end_factor, finish_factor,
                   compile_share=0.1, progress_seconds=2.0):
    """One batch of a grid as its engine would see it, in simulated time:
    ``kinds`` rates, ``replicas`` runs each, N = 256; each run an
    equilibration (10-step chunks, a convergence check each; planned 20000
    steps, a random number taken) and a shear stretch whose length spans
    decades over the rates, recorded about 1100 times (every 10 steps at
    least). The batch relaxes every run first, then shears them together,
    each chunk ending at the records of the run that records most often;
    the cohort shrinks as runs end. A chunk costs c + steps × (a + b ×
    bubbles stepped): of a 10-step chunk of the whole batch, the share
    ``chunk_share`` is c (a launch and host read; most of it on a GPU), the
    rest steps, of which ``fixed_share`` is a (0: a cost proportional to
    the bubbles, a CPU; 1: one that does not fall as runs end, a GPU far
    from full); a relaxation step costs half a shear step. A chunk's end
    costs e a member, ``end_factor`` times its steps at the first chunk;
    a run's end ``finish_factor`` such chunks (its last record, checkpoint,
    plot); a new cohort 5 c. The first chunk of each mode also compiles,
    ``compile_share`` of the longest run's shear. Each cost ±10 % at
    random. The batch fits its cost (eta.StepCost) and writes its seconds
    left (Batch.seconds_left) every ``progress_seconds``: what the driver
    sees. Yields (time, true seconds left, the driver's ETA or None, the
    fraction of the work done) at tenths of the batch's duration."""
    seed = int(rng.integers(1 << 62))
    args = (kinds, replicas, fixed_share, chunk_share, end_factor, finish_factor, compile_share, progress_seconds)
    # once for the duration and the times of the writes, then again (the same draws) for the driver's views,
    # the batch's model read only at the writes the driver reads at a tenth (the last before it)
    duration, writes, _, _ = _batch_in_simulated_time(np.random.default_rng(seed), *args, wanted=())
    tenths = [duration * k / 10 for k in range(1, 10)]
    last = {max((i for i, w in enumerate(writes) if w <= x), default=None) for x in tenths} - {None}
    _, writes, views, planned = _batch_in_simulated_time(np.random.default_rng(seed), *args, wanted=last)
    count = planned.size
    for until in tenths:
        seen = [i for i, w in enumerate(writes) if w <= until]
        if not seen:
            continue  # nothing seen yet: the driver shows no ETA
        at, steps, left = views[seen[-1]]
        done = steps.sum() / planned.sum()  # the progress bar's fraction (work: all runs are N = 256)
        if left is None:  # compiling, or the shear not yet timed: the driver shows no ETA
            yield until, duration - until, None, done
            continue
        eta = eta_seconds([], [], [], count, batched=True, batched_runs=count, batch_times=[left - (until - at)])
        yield until, duration - until, eta, done


def _batch_in_simulated_time(rng, kinds, replicas, fixed_share, chunk_share, end_factor, finish_factor,
                             compile_share, progress_seconds, wanted):
    """simulate_batch's batch: (duration, times of its writes, {write: (time, steps of each run, seconds
    left)} for the writes ``wanted``, each run's planned steps)."""
    import types

    from warpfoam.batch import Batch
    from warpfoam.eta import RunWork, StepCost

    n = 256
    relax_max, check = 20000, 10
    shear = np.repeat(np.geomspace(300, 1.5e6, kinds).astype(int), replicas)
    count = shear.size
    used = check * rng.integers(50, relax_max // check, size=count)  # each run's relaxation: it converges there
    every = np.maximum(10, shear // 1100)
    works = [RunWork((relax_max, int(s)), (True, False), n, every=int(k), chunks=(check, int(k)))
             for s, k in zip(shear, every)]
    chunk10 = 1e-2 * rng.uniform(0.5, 2.0)  # seconds of a 10-step shear chunk of the whole batch
    c = chunk_share * chunk10
    step = (1 - chunk_share) * chunk10 / 10
    a, b = fixed_share * step, (1 - fixed_share) * step / (count * n)
    e = end_factor * chunk10 / count
    finish, rebuild = finish_factor * chunk10, 5 * c
    compile_seconds = compile_share * shear.max() * step
    cost = StepCost()
    members = [types.SimpleNamespace(work=w, position=(0, 0, 0), active=True) for w in works]
    batch = types.SimpleNamespace(cost=cost, members=members, _mode=None)
    t, written, writes, views = 0.0, -1.0, [], {}
    pos = np.zeros(count, dtype=np.int64)  # each run's steps in its current mode
    steps_done = np.zeros(count, dtype=np.int64)
    for mode, length in (("relax", used), ("shear", shear)):
        pos[:] = 0
        alive = length > 0
        compiled, new_cohort = False, False
        while alive.any():
            grid = check if mode == "relax" else every[alive].min()
            steps = int(min(grid - pos[alive].min() % grid, (length[alive] - pos[alive]).min()))
            stepped = int(alive.sum())
            jitter = rng.uniform(0.9, 1.1, size=3)
            seconds = (c + steps * (a + b * stepped * n) * (0.5 if mode == "relax" else 1.0)) * jitter[0]
            build = rebuild * jitter[2] if new_cohort else 0.0
            if not compiled:
                seconds += compile_seconds
            pos[alive] += steps
            steps_done[alive] += steps
            ended = alive & (pos >= length)
            end = e * stepped * jitter[1] + (finish * ended.sum() if mode == "shear" else 0.0)
            cost.add(stepped * n, steps, seconds, mode=mode, members=stepped, end_seconds=end,
                     finished=int(ended.sum()) if mode == "shear" else 0, first=new_cohort,
                     compiling=not compiled, build_seconds=build)
            batch._mode = mode
            compiled, new_cohort = True, bool(ended.any())
            alive &= ~ended
            t += seconds + end + build
            if t - written >= progress_seconds:
                if len(writes) in wanted:
                    for i, m in enumerate(members):
                        relaxing = mode == "relax" and pos[i] < length[i]
                        m.position = (int(steps_done[i]), 0 if relaxing else 1,
                                      int(pos[i]) if relaxing or mode == "shear" else 0)
                        m.active = not (mode == "shear" and pos[i] >= length[i])
                    views[len(writes)] = (t, steps_done.copy(), Batch.seconds_left(batch))
                writes.append(t)
                written = t
    return t, writes, views, used + shear


@pytest.mark.parametrize("fixed_share", [0.0, 0.9, 1.0])
@pytest.mark.parametrize("chunk_share, end_factor, finish_factor", [(0.0, 0.0, 0.0), (0.2, 5.0, 50.0),
                                                                     (0.9, 3.0, 500.0)])
def test_a_batch_s_eta_is_right_within_a_factor_of_two_once_a_tenth_is_done(rng, fixed_share, chunk_share,
                                                                            end_factor, finish_factor):
    # the paper's grid in one batch: each rate 10x the steps of the next, the same number of runs at each
    # (replicas: gas fractions x seeds); its first chunks compile the kernels; its chunks cost mostly
    # their launches and host reads (a GPU) or their steps (a CPU); its chunks' ends and its runs' ends
    # (records, checkpoints, plots) cost as much as their steps or far more
    ratios = []
    for _ in range(8):
        grid = simulate_batch(rng, kinds=int(rng.integers(2, 7)), replicas=int(rng.integers(1, 40)),
                              fixed_share=fixed_share, chunk_share=chunk_share, end_factor=end_factor,
                              finish_factor=finish_factor)
        for t, true_left, eta, done in grid:
            if done < 0.1 or true_left < 10 * 2.0:  # before a tenth of the work, or within a few files of the end
                continue
            assert eta is not None, (t, done)  # the compilation and the relaxations are long past
            ratios.append(eta / true_left)
    assert len(ratios) > 20
    assert 0.5 <= min(ratios) and max(ratios) <= 2.0, (min(ratios), max(ratios))


def test_a_batch_s_cost_fit_recovers_its_parts():
    from warpfoam.eta import StepCost

    cost = StepCost()
    assert cost.fit() is None
    cost.add(1000, 10, 30.0, mode="shear", compiling=True)  # a first advance: its kernels' compilation
    assert cost.fit() is None  # says nothing of the steps to come
    cost.add(1000, 10, 0.5, mode="shear", members=4, end_seconds=0.2)
    fit = cost.fit()
    assert fit["relax"] is None  # not seen, and not guessed from the shear
    assert fit["shear"] == pytest.approx([0.0, 0.05, None, 0.05, 1000.0])  # one size, one length: the pace a step
    cost = StepCost()
    c, a, b, e = 2e-3, 2e-5, 3e-9, 1e-3
    for n in (256, 2560, 25600):
        for steps in (10, 100, 1000):
            cost.add(n, steps, c + steps * (a + b * n), mode="relax", members=n // 256, end_seconds=e * (n // 256))
    # three runs end in a chunk of 10 members: 0.4 s each beyond the others' records
    cost.add(2560, 100, c + 100 * (a + b * 2560), mode="relax", members=10, end_seconds=7 * e + 3 * 0.4,
             finished=3)
    # a new cohort: built in 0.05 s, its first chunk 0.1 s dearer than the fit
    cost.add(256, 10, c + 10 * (a + b * 256) + 0.1, mode="relax", members=1, first=True, build_seconds=0.05)
    cost.started(3.0, 10)
    fit = cost.fit()
    assert fit["relax"][:4] == pytest.approx([c, a, b, e])
    assert fit["finish"] == pytest.approx(0.4)
    assert fit["rebuild"] == pytest.approx(0.15)
    assert fit["start"] == pytest.approx(0.3)
    # a later batch in the same process knows a run's end, a cohort's build and the relaxation from the first
    later = StepCost(prior=fit)
    later.add(256, 10, 0.01, mode="shear", members=1)
    assert later.fit()["finish"] == pytest.approx(0.4) and later.fit()["relax"] == fit["relax"]
    # on a CPU (a chunk's cost mostly its steps'), the shear is priced from the relaxation until timed
    cpu = StepCost(shear_per_relax=2.0)
    cpu.add(2560, 10, 0.3, mode="relax", members=10, end_seconds=0.01)
    assert cpu.fit()["shear"] == pytest.approx([0.0, 0.06, None, 0.001, 2560.0])
    # negative parts are not fitted: a chunk cost that falls with its steps is read as its mean pace
    cost = StepCost()
    cost.add(256, 10, 1.0, mode="shear")
    cost.add(256, 1000, 0.5, mode="shear")
    c0, a0, b0, _, _ = cost.fit()["shear"]
    assert min(c0, a0) >= 0 and b0 is None


def test_batch_seconds_plays_the_batch_s_future():
    from warpfoam.eta import batch_seconds

    model = {"relax": None, "shear": [0.0, 1.0, 0.01, 0.0, 200.0], "finish": 0.0, "rebuild": 0.0, "start": 0.0}
    # two runs: 10 steps of both (2 × 100 bubbles), then 5 of the longer alone
    runs = [([("shear", 15, 1)], 100), ([("shear", 10, 1)], 100)]
    assert batch_seconds(runs, model, under_way="shear") == pytest.approx(10 * 3.0 + 5 * 2.0)
    # with chunk ends: c = 0.2 s and e = 0.5 s a member every 2 steps while both run, every 5 once alone
    model["shear"] = [0.2, 1.0, 0.01, 0.5, 200.0]
    runs = [([("shear", 15, 5)], 100), ([("shear", 10, 2)], 100)]
    assert batch_seconds(runs, model, under_way="shear") == pytest.approx(
        10 * 3.0 + 5 * 2.0 + (0.2 + 0.5 * 2) * 10 / 2 + (0.2 + 0.5 * 1) * 5 / 5)
    # relaxations first: one run relaxes 20 steps (a chunk each 10) while the other waits; then both shear;
    # each run's end, each new cohort (the relaxation's end, the shear's start), and the batch's start
    model = {"relax": [0.0, 0.5, 0.0, 0.0, 100.0], "shear": [0.0, 1.0, 0.0, 0.0, 200.0], "finish": 2.0,
             "rebuild": 3.0, "start": 0.25}
    runs = [([("relax", 20, 10), ("shear", 4, 4)], 100), ([("shear", 6, 6)], 100)]
    assert batch_seconds(runs, model) == pytest.approx(20 * 0.5 + 6 * 1.0 + 2 * 2.0 + 3.0 * (1 + 1 + 1) + 0.5)
    # the cohort under way needs no new build
    assert batch_seconds(runs, model, under_way="relax") == pytest.approx(10 + 6 + 4 + 3.0 * 2)
    # a mode the model has not timed: no answer rather than a guess
    model["shear"] = None
    assert batch_seconds(runs, model) is None
    # the bubbles stepped never differed: the geometric mean of a cost a step that stays and one that falls
    model = {"relax": None, "shear": [0.0, 1.0, None, 0.0, 200.0], "finish": 0.0, "rebuild": 0.0, "start": 0.0}
    runs = [([("shear", 20, 1)], 100), ([("shear", 10, 1)], 100)]
    keep, scale = 20 * 1.0, 10 * 1.0 + 10 * 0.5
    assert batch_seconds(runs, model, under_way="shear") == pytest.approx(math.sqrt(keep * scale))


def test_queued_batches_start_on_the_first_lane_free():
    # one lane: a batch under way for 10 s, then each queued batch after it
    assert eta_seconds([], [], [], 1, batched=True, batch_times=[10.0], batched_runs=4,
                       queued_batch_times=[5.0, 3.0], lanes=1) == pytest.approx(18.0)
    # two lanes: the queued batches share the one that is free
    assert eta_seconds([], [], [], 2, batched=True, batch_times=[10.0], batched_runs=4,
                       queued_batch_times=[5.0, 3.0], lanes=2) == pytest.approx(10.0)
    assert eta_seconds([], [], [], 2, batched=True, batch_times=[1.0, 2.0], batched_runs=4,
                       queued_batch_times=[5.0, 3.0, 4.0], lanes=2) == pytest.approx(max(1 + 5, 2 + 4 + 3))


def test_batches_take_queued_runs_that_share_an_engine_in_queue_order():
    import collections

    from warpfoam.study import BATCH_AUTO_BUBBLES, RunTask, _take_batch, batch_limit, resolve_batch

    def task(i, key, n=256):
        return RunTask(run_id=f"r{i}", run_dir=f"/x/r{i}", planned_bubble_steps=1, n_bubbles=n, batch_key=key)

    queue = collections.deque([task(0, "a"), task(1, "b"), task(2, "a"), task(3, "a"), task(4, None), task(5, "a")])
    assert [t.run_id for t in _take_batch(queue, 3)] == ["r0", "r2", "r3"]
    assert [t.run_id for t in queue] == ["r1", "r4", "r5"]  # the others keep their places
    assert [t.run_id for t in _take_batch(queue, 3)] == ["r1"]
    assert [t.run_id for t in _take_batch(queue, 3)] == ["r4"]  # no key (its scene said why): alone
    assert batch_limit(256, 10_000) == BATCH_AUTO_BUBBLES // 256 and batch_limit(256, 7) == 7
    assert batch_limit(4000, 512) == 1  # a system that fills a GPU alone
    assert resolve_batch("off", []) == 1 and resolve_batch("12", []) == 12
    cpu_runs = expand(load_study(Path(__file__).parent.parent / "scenes" / "studies" / "flow_curve_2x2.toml"))
    assert resolve_batch("auto", cpu_runs, device="cpu") == 1  # the CPU: one run a worker
    for bad in ("0", "-3", "many"):
        with pytest.raises(StudyError, match="--batch: .*must be auto, off or an integer >= 1"):
            resolve_batch(bad, cpu_runs)


def test_a_batch_s_progress_file_carries_its_model_and_seconds_left(tmp_path):
    from warpfoam.eta import StepCost
    from warpfoam.progress import read_progress, write_progress

    cost = StepCost()
    cost.add(2560, 100, 0.02, mode="shear", members=10, end_seconds=0.001)
    path = str(tmp_path / "run.progress.json")
    write_progress(path, step=1200, segment=1, k=200, batch="b1", cost=cost.fit(), left=42.5)
    p = read_progress(path)
    assert (p["step"], p["segment"], p["k"], p["batch"], p["left"]) == (1200, 1, 200, "b1", 42.5)
    assert p["cost"]["shear"] == pytest.approx(cost.fit()["shear"]) and p["cost"]["relax"] is None
    # a batch not yet timed: no model, no seconds left; a file of an earlier version (a list): neither
    write_progress(path, step=10, segment=0, k=10, batch="b2")
    assert read_progress(path)["cost"] is None and read_progress(path)["left"] is None
    (tmp_path / "run.progress.json").write_text('{"step": 5, "segment": 0, "k": 5, "batch": "b", "cost": [1e-3, null, 0]}')
    assert read_progress(path)["cost"] is None and read_progress(path)["left"] is None
    # only files written since a time count
    assert read_progress(path, since=os.path.getmtime(path) + 10) is None


def test_a_signal_that_lands_inside_a_call_that_swallows_it_still_stops_the_study(tmp_path):
    # h5py (the driver reads checkpoints every few seconds) can turn an exception raised inside it into another
    # error, which the caller takes for a file being replaced: the driver notes its signals and acts on them
    # between polls, so none is lost there
    import signal
    import time

    from warpfoam.study import Executor, run_study

    class Swallowing(Executor):
        polls = 0

        def submit(self, tasks):
            self.tasks = list(tasks)

        def poll(self, timeout):
            Swallowing.polls += 1
            if Swallowing.polls == 2:
                try:
                    os.kill(os.getpid(), signal.SIGINT)  # lands here, in a library that swallows everything
                    time.sleep(0.05)
                except BaseException:  # noqa: BLE001 - the library's
                    pass
            if Swallowing.polls < 20:
                return []
            done, self.tasks = self.tasks, []
            return [(t, {"state": "pending", "wall_s": 0.0}) for t in done]

        def running(self):
            return {t.run_id for t in self.tasks}

        def outstanding(self):
            return len(self.tasks)

        def interrupt(self):
            Swallowing.asked_at = Swallowing.polls

    summary = run_study(make({"system.gas_fraction": [0.8, 0.9]}), tmp_path, Swallowing, quiet=True)
    assert summary["exit_code"] == 130
    assert Swallowing.asked_at == 2  # the runs were asked to stop right after that poll, not when they came back
    assert signal.getsignal(signal.SIGINT) is not None  # the handlers are put back
