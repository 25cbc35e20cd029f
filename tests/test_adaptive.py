"""The adaptive Heun integrator: the closed form of two relaxing bubbles, a
fixed small Δt reproduced within the tolerance, each system of a batch on
its own steps, stretches that land on n·dt, the dt_min stop, checkpoints,
bad input."""

import math

import numpy as np
import pytest

import warpfoam as wf
from warpfoam.config import AdaptiveConfig
from warpfoam.construction import fcc_system
from warpfoam.scene import engine_config, scene_from_toml


def _pair(gap, device="cpu", precision="float64", **adaptive):
    """Two unit bubbles on the x axis, ``gap`` apart (centre to centre), at rest."""
    positions = np.array([[3.0, 4.0, 4.0], [3.0 + gap, 4.0, 4.0]])
    config = wf.EngineConfig(law="harmonic", integrator="adaptive", dt=0.5, precision=precision, device=device,
                             adaptive=AdaptiveConfig(**adaptive))
    return wf.Simulation(positions, np.ones(2), 8.0, config)


def _separation(sim):
    p = sim.positions_host()[0]
    return float(np.linalg.norm(p[1] - p[0]))


@pytest.mark.parametrize("tolerance", [1e-4, 1e-6])
def test_two_bubbles_relax_as_the_closed_form(device, precision, tolerance):
    """Harmonic law, n = 1 each, b = 1: d(d)/dt = 2ξ = 2 − d, so
    2 − d(t) = (2 − d0) e^(−t). The error estimate is smooth here: the
    steps grow as the force decays, and the error is far below the kept
    steps' tolerances added up: they bound Euler's local errors, and the
    kept positions are Heun's (a 50th of the sum: Euler's own steps would
    err by about their estimates)."""
    first = 1e-3
    sim = _pair(1.6, device, precision, tolerance=tolerance, dt_start=first)
    sim.step(8)  # t = 4
    kept, undone, changed = sim.adaptive.counts[0]
    assert sim.time == 4.0
    exact = 2.0 - 0.4 * math.exp(-4.0)
    assert abs(_separation(sim) - exact) <= 0.02 * kept * tolerance
    assert abs(_separation(sim) - exact) > 0  # an approximation, not a copy of the closed form
    assert changed == 0 and kept > 0
    assert sim.adaptive.time_steps[0] > 10 * first  # grown as the relaxation slowed
    # far fewer steps than fixed ones of the first
    assert kept < 0.25 * 4.0 / first


def test_a_tighter_tolerance_follows_the_closed_form_closer():
    errors = []
    for tolerance in (1e-4, 1e-6, 1e-8):
        sim = _pair(1.6, tolerance=tolerance)
        sim.step(4)
        errors.append(abs(_separation(sim) - (2.0 - 0.4 * math.exp(-2.0))))
    assert errors[0] > 10 * errors[1] > 100 * errors[2]


def _systems(systems=1, fractions=(0.9,)):
    """(positions, radii, box) of ``systems`` lattices of 108 bubbles, jittered."""
    rng = np.random.default_rng(7)
    built = [fcc_system(108, fractions[b % len(fractions)], "wide", seed=b) for b in range(systems)]
    positions = np.stack([b[0] + rng.uniform(-0.05, 0.05, b[0].shape) for b in built])
    return positions, np.stack([b[1] for b in built]), np.array([b[2] for b in built])


def _sheared(device="cpu", precision="float64", systems=1, fractions=(0.9,), rates=(0.1,), pick=None, **config):
    positions, radii, box = _systems(systems, fractions)
    rates = np.array([rates[b % len(rates)] for b in range(systems)])
    if pick is not None:  # system ``pick`` of the batch, alone
        positions, radii, box, rates = positions[pick:pick + 1], radii[pick:pick + 1], box[pick:pick + 1], rates[pick]
    config = wf.EngineConfig(precision=precision, device=device, **config)
    return wf.Simulation(positions, radii, box, config, shear_rate=rates)


def _rms(a, b, box):
    d = a - b
    d -= box[:, None, None] * np.round(d / box[:, None, None])  # x may differ by a box across the sheared image
    return float(np.sqrt((d ** 2).sum(-1).mean())), float(np.abs(d).max())


def test_adaptive_reproduces_a_fixed_small_step_within_its_tolerance(device):
    """Law (9), sheared, contacts opening and closing: the adaptive run
    against fixed Heun steps of 1e-4 over t = 0.4; its deviation within
    the kept steps' tolerances, smaller for a tighter tolerance."""
    reference = _sheared(device, integrator="heun", dt=1e-4)
    reference.step(4000)
    deviations = []
    for tolerance in (1e-4, 1e-6):
        sim = _sheared(device, integrator="adaptive", dt=0.05, adaptive=AdaptiveConfig(tolerance=tolerance))
        sim.step(8)
        assert sim.time == pytest.approx(0.4, rel=1e-15)
        np.testing.assert_allclose(sim.systems.strain.numpy(), reference.systems.strain.numpy(), rtol=1e-12)
        kept, undone, changed = sim.adaptive.counts[0]
        assert changed > 0  # contacts did change: the case the cap is for
        rms, largest = _rms(sim.positions_host(), reference.positions_host(), sim.box_length_host)
        assert largest <= kept * tolerance
        deviations.append(rms)
    assert deviations[1] < 0.1 * deviations[0]


def test_each_system_of_a_batch_takes_its_own_steps():
    """φ = 0.8 at γ̇τ_d = 0.01 and φ = 0.95 at 1, in one batch: their steps
    differ, and each system's trajectory is the one it has alone (the same
    contacts summed in the same order, whichever system's expiry rebuilt
    the list)."""
    kw = dict(systems=2, fractions=(0.8, 0.95), rates=(0.01, 1.0), integrator="adaptive", dt=0.05,
              adaptive=AdaptiveConfig(tolerance=1e-5))
    batch = _sheared(**kw)
    batch.step(6)
    steps = batch.adaptive.counts[:, 0]
    assert steps[1] > 1.3 * steps[0]  # the denser, faster-sheared system needs more
    for b in range(2):
        alone = _sheared(pick=b, **kw)
        alone.step(6)
        np.testing.assert_allclose(alone.positions_host()[0], batch.positions_host()[b], rtol=0, atol=1e-12)
        assert alone.adaptive.counts[0, 0] == steps[b]


def test_stretches_land_on_n_dt_and_continue_from_a_checkpoint():
    """step(n) ends every system at n·dt (its last step cut to land there):
    two stretches are not one (the cut falls between them) but agree
    within the tolerance, and a run continued from a checkpoint is the
    uninterrupted one to the last bit (the controller's steps are saved)."""
    kw = dict(integrator="adaptive", dt=0.05, adaptive=AdaptiveConfig(tolerance=1e-5))
    whole = _sheared(systems=2, fractions=(0.85, 0.9), rates=(0.1, 0.3), **kw)
    whole.step(6)
    assert whole.time == pytest.approx(0.3, rel=1e-15)
    np.testing.assert_allclose(whole.systems.strain.numpy(), [0.03, 0.09], rtol=1e-12)
    first = _sheared(systems=2, fractions=(0.85, 0.9), rates=(0.1, 0.3), **kw)
    first.step(3)
    state = first.checkpoint_state()
    assert "adaptive_dt" in state and (state["adaptive_dt"] > 0).all()
    resumed = wf.Simulation.from_checkpoint_state(state, first.config)
    resumed.step(3)
    first.step(3)
    np.testing.assert_array_equal(resumed.positions_host(), first.positions_host())
    kept = whole.adaptive.counts[:, 0].max()
    assert _rms(first.positions_host(), whole.positions_host(), whole.box_length_host)[1] <= kept * 1e-5


def test_a_step_below_dt_min_trips_the_guard_and_rolls_back():
    """A tolerance no step can meet: the run stops with cause "step size",
    the state (and the controller's steps and counts) that of the start of
    the stretch, the step numbered as a step of dt — with the guard off too."""
    for guard in (True, False):
        sim = _sheared(integrator="adaptive", dt=0.05, guard=guard,
                       adaptive=AdaptiveConfig(tolerance=1e-15, dt_min=1e-3, dt_start=0.01))
        before, steps, counts = sim.positions_host(), sim.adaptive.time_steps, sim.adaptive.counts
        assert steps[0] == 0.01
        with pytest.raises(wf.BlowUpError, match="step size") as err:
            sim.step(2)
        assert err.value.cause == "step size" and err.value.value < 1e-3 and err.value.limit == 1e-3
        assert err.value.step == 1 and err.value.resumed_from == 0
        np.testing.assert_array_equal(sim.positions_host(), before)
        np.testing.assert_array_equal(sim.adaptive.time_steps, steps)
        np.testing.assert_array_equal(sim.adaptive.counts, counts)
        assert sim.time == 0.0


def test_observables_reduced_at_the_end_of_the_stretch():
    kw = dict(integrator="adaptive", dt=0.05, adaptive=AdaptiveConfig(tolerance=1e-5))
    sim = _sheared(**kw)
    wanted = wf.ObservableSet(stress=True, contacts=True)
    sim.step(2, reduce=wanted)
    reduced = sim.reduced(wanted)
    observed = sim.observe(wanted)  # evaluated again at the same state
    np.testing.assert_allclose(reduced["stress"], observed["stress"], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("field, value, allowed", [
    ("tolerance", 0.0, "a finite number > 0"), ("tolerance", math.inf, "a finite number > 0"),
    ("dt_start", -1.0, "None or a finite number > 0"), ("dt_min", 0.0, "a finite number > 0"),
    ("safety", 1.0, r"in \(0, 1\)"), ("grow", 1.0, "a finite number > 1"), ("shrink", 1.0, r"in \(0, 1\)"),
])
def test_bad_adaptive_settings_name_the_field_and_the_range(field, value, allowed):
    with pytest.raises(ValueError, match=f"AdaptiveConfig.{field} must be {allowed}"):
        AdaptiveConfig(**{field: value})
    with pytest.raises(ValueError, match="adaptive must be a warpfoam.config.AdaptiveConfig"):
        wf.EngineConfig(adaptive={"tolerance": 1e-3})


def test_a_scene_chooses_the_adaptive_integrator():
    scene = scene_from_toml('[system]\nn_bubbles = 108\n[dynamics]\nintegrator = "adaptive"\ndt = 0.05\n'
                            'tolerance = 3e-5\n[[protocol]]\nkind = "shear"\nshear_rate = 0.1\nstrain = 0.01\n')
    config = engine_config(scene, device="cpu")
    assert config.integrator == "adaptive" and config.adaptive.tolerance == 3e-5 and config.dt == 0.05
    assert scene_from_toml(scene.to_toml()).dynamics == scene.dynamics
    with pytest.raises(ValueError, match="dynamics.tolerance.*needs dynamics.integrator = 'adaptive'"):
        scene_from_toml('[dynamics]\ntolerance = 1e-4\n[[protocol]]\nkind = "shear"\nshear_rate = 0.1\n'
                        'strain = 0.01\n')


def test_the_device_deciding_the_list_s_builds_changes_nothing():
    """Where the plan has the device decide the rebuilds (large systems on a
    GPU), the adaptive integrator's host decides them: the same steps."""
    kw = dict(systems=2, fractions=(0.85, 0.9), rates=(0.1, 0.3), integrator="adaptive", dt=0.05,
              adaptive=AdaptiveConfig(tolerance=1e-5))
    host = _sheared(**kw)
    device = _sheared(list_rebuilds="device", **kw)
    assert device.device_rebuilds and not host.device_rebuilds
    host.step(4)
    device.step(4)
    np.testing.assert_array_equal(device.adaptive.counts, host.adaptive.counts)
    np.testing.assert_allclose(device.positions_host(), host.positions_host(), rtol=0, atol=1e-12)


def test_with_a_tolerance_nothing_fails_it_is_fixed_heun_to_the_last_bit(precision):
    """Every step kept at Δt = dt (the first one dt, a tolerance no
    estimate reaches, one step of dt a call): the fixed Heun step of the
    same engine, eager, bit for bit — predictor, the box at t + Δt, the
    corrector, the tracking from a list built at r*."""
    kw = dict(systems=2, fractions=(0.85, 0.9), rates=(0.1, 0.3), precision=precision, dt=0.02, graph=False,
              system_blocks=False, skin=0.05)
    fixed = _sheared(integrator="heun", **kw)
    adaptive = _sheared(integrator="adaptive", adaptive=AdaptiveConfig(tolerance=1e300, dt_start=0.02), **kw)
    for _ in range(20):
        fixed.step(1)
        adaptive.step(1)
    np.testing.assert_array_equal(adaptive.positions_engine(), fixed.positions_engine())
    np.testing.assert_array_equal(adaptive.systems.strain.numpy(), fixed.systems.strain.numpy())
    assert adaptive.neighbour_list.builds > 2  # rebuilds happened along the way
    np.testing.assert_array_equal(adaptive.adaptive.counts[:, :2], [[20, 0], [20, 0]])


def test_a_thin_skin_gives_the_steps_of_a_list_rebuilt_at_every_evaluation():
    """Skin 0.05 (rebuilds at t and at r*, undone steps after a rebuild at
    r*) against skin 0 (the list built at every evaluation): the same
    contacts at every evaluation, so the same steps and trajectories."""
    kw = dict(systems=3, fractions=(0.85, 0.9, 0.95), rates=(0.1, 0.3, 1.0), integrator="adaptive", dt=0.05,
              adaptive=AdaptiveConfig(tolerance=3e-5))
    thin, plain = _sheared(skin=0.05, **kw), _sheared(skin=0.0, **kw)
    thin.step(6)
    plain.step(6)
    assert thin.adaptive.counts[:, 1].sum() > 0  # steps were undone
    np.testing.assert_array_equal(thin.adaptive.counts, plain.adaptive.counts)
    np.testing.assert_allclose(thin.positions_host(), plain.positions_host(), rtol=0, atol=1e-12)


def _control(error, changed, dt, proposed, time_end=1.0, tolerance=1e-4, dt_min=1e-6, dt_max=0.1):
    """One launch of the controller on systems given by their (e_b, changed, Δt_b, proposed step)."""
    import warp as wp

    from warpfoam.adaptive import adaptive_kernels

    control = adaptive_kernels(wp.float64)[3]
    b = len(error)

    def f64(values):
        return wp.array(np.asarray(values, dtype=np.float64), dtype=wp.float64, device="cpu")

    out = dict(time=f64(np.zeros(b)), kept=wp.zeros(b, dtype=wp.int32, device="cpu"), dt_next=f64(np.zeros(b)),
               proposed=f64(proposed), counts=wp.zeros((b, 3), dtype=wp.int32, device="cpu"),
               strain=f64(np.ones(b)), offset=f64(np.zeros(b)), offset_compute=f64(np.zeros(b)),
               rebuild=wp.zeros(1, dtype=wp.int32, device="cpu"), guard=wp.zeros(4, dtype=wp.int32, device="cpu"),
               guard_value=f64([0.0]))
    wp.launch(control, dim=b, inputs=[f64(error), wp.array(np.asarray(changed, dtype=np.int32), device="cpu"), f64(dt),
                                      wp.float64(time_end), wp.float64(tolerance), wp.float64(dt_min),
                                      wp.float64(dt_max), wp.float64(0.9), wp.float64(2.0), wp.float64(0.2), 0,
                                      f64(np.full(b, 8.0)), f64(np.zeros(b)), 108],
              outputs=list(out.values()), device="cpu")
    return {k: v.numpy() for k, v in out.items()}


def test_the_controller_grows_cuts_and_holds_as_documented():
    h, tol = 0.01, 1e-4
    out = _control(error=[tol / 4, tol / 4, 4 * tol, tol / 10, tol / 4, 0.0, 4 * tol],
                   changed=[0, 1, 1, 1, 0, 0, 0], dt=[h, h, h, h, h, h, 2e-6], proposed=[h, h, h, 4 * h, h, h, 2e-6])
    np.testing.assert_array_equal(out["kept"], [1, 1, 0, 1, 1, 1, 0])
    np.testing.assert_allclose(out["dt_next"][:6], [
        h * 0.9 * 2.0,  # smooth: 0.9 √(tol/e)
        h,  # a contact changed: not grown
        h * 0.9 / 4,  # a contact changed and undone: cut in proportion to e
        4 * h,  # a step cut short to land, a contact changed: back to the step it was cut from, no further
        h * 1.8, 2 * h,  # e = 0: grown by the most allowed
    ], rtol=1e-12)
    np.testing.assert_allclose(out["time"][:6], [h, h, 0.0, h, h, h], rtol=1e-15)
    np.testing.assert_array_equal(out["counts"][:, 2], [0, 1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(out["strain"][[2, 6]], [0.0, 0.0])  # undone: the strain of t (strain_start)
    # the last: undone at a step that would have to fall below dt_min: it stops, and trips the guard
    assert out["dt_next"][6] == 0.0 and out["guard"][0] == 1 and out["guard"][3] == 5 and out["guard"][2] == 6 * 108
    # a step cut to land on the end, and the system then waits
    end = _control(error=[tol / 4], changed=[0], dt=[0.3], proposed=[0.5], time_end=0.3, dt_max=1.0)
    assert end["time"][0] == 0.3 and end["dt_next"][0] == 0.0 and end["proposed"][0] == pytest.approx(0.54)


ADAPTIVE_SCENE = """
[system]
n_bubbles = 108
gas_fraction = 0.9
seed = 2

[dynamics]
integrator = "adaptive"
dt = 0.05
tolerance = 1e-4

[record]
every = 2
checkpoint_every = 20

[run]
device = "cpu"
precision = "float64"
plot = false

[[protocol]]
kind = "equilibrate"
tolerance = 1e-3
max_steps = 100

[[protocol]]
kind = "shear"
shear_rate = 0.1
strain = 1.5
"""


def test_a_run_killed_in_its_adaptive_shear_resumes_bit_for_bit(tmp_path):
    """`warpfoam run` of an adaptive scene, SIGKILLed once a checkpoint of its
    shear stage is written, resumed: the same file as the uninterrupted run
    (its chunks end on the same grid of steps, and the checkpoint holds each
    system's next step)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import h5py

    from warpfoam.h5md import element_lengths

    scene = tmp_path / "adaptive.toml"
    scene.write_text(ADAPTIVE_SCENE)
    run = [sys.executable, "-m", "warpfoam", "run", str(scene), "--quiet", "--out"]
    done = subprocess.run(run + [str(tmp_path / "ref")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    killed = tmp_path / "killed"
    proc = subprocess.Popen(run + [str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoint, step = killed / "adaptive.checkpoint.h5", 0
    deadline = time.time() + 600
    while step < 160 and proc.poll() is None and time.time() < deadline:  # the shear starts by step 100
        try:
            with h5py.File(checkpoint, "r") as f:
                step = int(f.attrs["step"])
        except (OSError, KeyError):  # not there yet, or replaced as we looked
            pass
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = subprocess.run(run + [str(killed), "--resume"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]

    def elements(path):
        with h5py.File(path, "r") as f:
            return {f"{name}/{ds}": f[name][ds][()] for name in element_lengths(f) for ds in ("step", "time", "value")}

    a, b = elements(killed / "adaptive.h5md"), elements(tmp_path / "ref" / "adaptive.h5md")
    assert a.keys() == b.keys()
    for key in b:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)  # NaN (viscosity at rest) equal to NaN
