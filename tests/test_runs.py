"""Runs from the command line: H5MD layout, plots, GSD, checkpoints, errors."""

import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from warpfoam.h5md import element_lengths, shear_stress_entry
from warpfoam.runner import Runner
from warpfoam.scene import scene_from_toml

SMALL = """
[system]
n_bubbles = 108
gas_fraction = 0.9
distribution = "wide"
seed = 7

[dynamics]
dt = 0.02

[record]
every = 10
observables = [{observables}]
trajectory_every = {trajectory_every}
contact_numbers = {contact_numbers}
checkpoint_every = {checkpoint_every}

[run]
device = "cpu"
plot = {plot}

[law]
name = "{law}"

[[protocol]]
kind = "equilibrate"
tolerance = 1e-3
max_steps = {max_steps}
check_every = 50

[[protocol]]
kind = "shear"
shear_rate = 0.1
strain = {strain}
"""


def small_scene(tmp_path, name="small", *, observables='"stress", "energy", "contacts", "max_force"',
                trajectory_every=50, contact_numbers="true", checkpoint_every=100, plot="false", law="approximate",
                max_steps=600, strain=0.6):
    text = SMALL.format(observables=observables, trajectory_every=trajectory_every,
                        contact_numbers=contact_numbers, checkpoint_every=checkpoint_every, plot=plot, law=law,
                        max_steps=max_steps, strain=strain)
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def warpfoam(*args, check=True, **kwargs):
    proc = subprocess.run([sys.executable, "-m", "warpfoam", *map(str, args)], capture_output=True, text=True,
                          **kwargs)
    if check and proc.returncode != 0:
        raise AssertionError(f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    scene = small_scene(tmp, plot="true")
    proc = warpfoam("run", scene, "--out", tmp / "out", "--profile")
    return tmp, tmp / "out" / "small.h5md", proc


def test_h5md_layout_group_by_group(finished_run):
    _, path, _ = finished_run
    with h5py.File(path, "r") as f:
        h5 = f["h5md"]
        assert tuple(h5.attrs["version"]) == (1, 1)
        assert "name" in h5["author"].attrs
        assert h5["creator"].attrs["name"] == "warpfoam" and h5["creator"].attrs["version"]
        bubbles = f["particles/bubbles"]
        box = bubbles["box"]
        assert box.attrs["dimension"] == 3
        assert [b.decode() if isinstance(b, bytes) else b for b in box.attrs["boundary"]] == ["periodic"] * 3
        edges = box["edges"]
        offset = box["lees_edwards_offset"]
        pos = bubbles["position"]
        n_frames = pos["step"].shape[0]
        assert n_frames >= 3
        for element, shape in ((edges, (3, 3)), (offset, ()), (pos, (108, 3)), (bubbles["contact_number"], (108,))):
            assert element["value"].shape == (n_frames,) + shape
            assert element["step"].shape == element["time"].shape == (n_frames,)
            assert element["value"].maxshape[0] is None and element["value"].chunks is not None
        # the sheared box matrix: rows a = (L,0,0), b = (Δ,L,0), c = (0,0,L)
        L = edges["value"][0][0, 0]
        for t in range(n_frames):
            m = edges["value"][t]
            np.testing.assert_array_equal(m, [[L, 0, 0], [offset["value"][t], L, 0], [0, 0, L]])
            assert 0.0 <= offset["value"][t] < L
        assert np.all(np.diff(pos["step"][()]) > 0)
        assert bubbles["radius"].shape == (108,)
        obs = f["observables"]
        for name in ("stress", "stress_contact", "stress_dissipative"):
            assert obs[name]["value"].shape[1:] == (3, 3)
        n_records = obs["stress"]["step"].shape[0]
        for name in ("shear_stress", "n1", "n2", "pressure", "energy_per_bubble", "mean_contacts", "strain"):
            assert obs[name]["value"].shape == (n_records,)
        # the file says which entry of the tensor shear_stress holds (the traction tau[y,x])
        a, b = shear_stress_entry(f)
        assert (a, b) == (1, 0) and obs["shear_stress"].attrs["entry"] == "stress[1, 0]"
        np.testing.assert_allclose(obs["shear_stress"]["value"][()], obs["stress"]["value"][:, a, b])
        np.testing.assert_allclose(obs["stress"]["value"][()],
                                   obs["stress_contact"]["value"][()] + obs["stress_dissipative"]["value"][()])
        assert np.all(np.diff(obs["stress"]["step"][()]) > 0)
        params = f["parameters"]
        for section in ("system", "law", "dynamics", "record", "run", "protocol", "versions"):
            assert section in params
        assert params["versions"].attrs["warpfoam"] and params["versions"].attrs["warp"]
        assert "[system]" in params["scene_toml"][()].decode()


def generic_h5md_reader(path):
    """What a reader that knows only H5MD does: find particle groups, their
    positions and their box."""
    out = {}
    with h5py.File(path, "r") as f:
        assert "h5md" in f
        for name, group in f["particles"].items():
            box = group["box"]
            edges = box["edges"]["value"][()] if isinstance(box["edges"], h5py.Group) else box["edges"][()]
            out[name] = (group["position"]["value"][()], edges, box.attrs["dimension"])
    return out


def test_generic_reader_finds_positions_and_box(finished_run):
    _, path, _ = finished_run
    found = generic_h5md_reader(path)
    positions, edges, dim = found["bubbles"]
    assert dim == 3 and positions.shape[1:] == (108, 3) and edges.shape[1:] == (3, 3)
    L = edges[:, 0, 0]
    assert np.all(positions >= 0) and np.all(positions < L[:, None, None])


def test_info_plot_and_gsd_export(finished_run, tmp_path):
    tmp, path, proc = finished_run
    # the run wrote its PNG and printed a profile
    assert (tmp / "out" / "small.png").stat().st_size > 10_000
    for phase in ("neighbours", "contacts", "forces", "integrate", "observables", "output", "other"):
        assert phase in proc.stdout
    assert "bubble-steps/s" in proc.stdout
    # and what each observable costs an observation
    assert "observation costs on cpu" in proc.stdout and "without stress" in proc.stdout
    info = warpfoam("info", path).stdout
    assert "N = 108" in info and "equilibrate -> shear" in info and "frames" in info
    png = tmp_path / "again.png"
    warpfoam("plot", path, "-o", png)
    assert png.stat().st_size > 10_000
    gsd_path = tmp_path / "t.gsd"
    warpfoam("export", path, "--gsd", "-o", gsd_path)
    import gsd.hoomd

    with h5py.File(path, "r") as f, gsd.hoomd.open(gsd_path, "r") as traj:
        pos = f["particles/bubbles/position/value"][()]
        off = f["particles/bubbles/box/lees_edwards_offset/value"][()]
        L = f["particles/bubbles/box/edges/value"][0][0, 0]
        radii = f["particles/bubbles/radius"][()]
        assert len(traj) == len(pos)
        for t, frame in enumerate(traj):
            lx, ly, lz, xy, xz, yz = frame.configuration.box
            assert lx == pytest.approx(L) and xy == pytest.approx(off[t] / L) and xz == yz == 0
            np.testing.assert_allclose(frame.particles.diameter, 2 * radii, rtol=1e-6)
            p = frame.particles.position.astype(np.float64)
            # inside the centred tilted box
            sx = (p[:, 0] - xy * p[:, 1]) / lx
            assert np.all(np.abs(sx) <= 0.5 + 1e-6) and np.all(np.abs(p[:, 1:] / L) <= 0.5 + 1e-6)
            # and the same points as in the H5MD file, up to a lattice vector (L,0,0)
            back = p + 0.5 * L
            dx = (back[:, 0] - pos[t][:, 0]) / L
            np.testing.assert_allclose(dx, np.round(dx), atol=1e-5)
            np.testing.assert_allclose(back[:, 1:], pos[t][:, 1:], atol=1e-4)


def test_quiet_and_progress(tmp_path):
    scene = small_scene(tmp_path, max_steps=200, strain=0.2, trajectory_every=0, checkpoint_every=0)
    loud = warpfoam("run", scene, "--out", tmp_path / "a")
    assert "ETA" in loud.stderr and "bubble-steps/s" in loud.stderr and "strain" in loud.stderr
    quiet = warpfoam("run", scene, "--out", tmp_path / "b", "--quiet")
    assert quiet.stdout == "" and "ETA" not in quiet.stderr


def test_scene_computes_only_what_it_asks(tmp_path):
    text = small_scene(tmp_path, observables='"stress"', trajectory_every=0, contact_numbers="false",
                       law="harmonic", strain=0.1).read_text()
    # shear only: an equilibrate stage would reduce max|F| for its convergence checks
    text = text[:text.index("[[protocol]]")] + '[[protocol]]\nkind = "shear"\nshear_rate = 0.1\nstrain = 0.1\n'
    scene = scene_from_toml(text)
    runner = Runner(scene, tmp_path / "o", quiet=True)
    runner.run()
    counts = runner.sim.launch_counts
    assert counts["count_contacts"] == 0  # the harmonic law counts inside the force loop
    assert counts["bubble_sums"] == 0  # no contact statistics, no max force asked for
    # the dissipative stress from the force walk: no walk of its own
    assert counts["dissipative_stress"] == 0
    # ... in a walk compiled without the pair energy, which nobody asked for
    assert counts["pair_forces_dissipative_without_energy"] > 0 and counts["pair_forces_dissipative"] == 0
    with h5py.File(runner.path, "r") as f:
        assert set(f["observables"]) == {"stress", "stress_contact", "stress_dissipative", "stress_symmetric",
                                         "shear_stress", "n1", "n2", "pressure", "viscosity", "strain",
                                         "shear_rate", "stage", "segment"}
        # no trajectory asked for: only the final configuration is kept
        assert f["particles/bubbles/position/step"].shape == (1,)
        assert "contact_number" not in f["particles/bubbles"]


# --- checkpoints and resume ------------------------------------------------

def read_everything(path):
    out = {}
    with h5py.File(path, "r") as f:
        for name in element_lengths(f):
            for ds in ("step", "time", "value"):
                out[f"{name}/{ds}"] = f[name][ds][()]
    return out


def final_state(checkpoint):
    with h5py.File(checkpoint, "r") as f:
        return {k: f["state"][k][()] for k in f["state"]}


def test_sigkill_and_resume_equals_uninterrupted_run(tmp_path):
    scene = small_scene(tmp_path, max_steps=800, strain=0.8, checkpoint_every=100)
    reference_dir, killed_dir = tmp_path / "ref", tmp_path / "killed"
    warpfoam("run", scene, "--out", reference_dir, "--quiet")

    proc = subprocess.Popen([sys.executable, "-m", "warpfoam", "run", str(scene), "--out", str(killed_dir),
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoint = killed_dir / "small.checkpoint.h5"
    deadline = time.time() + 120
    while not checkpoint.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.005)
    time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL

    # the file is readable and holds at least what the checkpoint covers
    with h5py.File(checkpoint, "r") as f:
        covered = __import__("json").loads(f.attrs["lengths"])
        killed_at = int(f["state/steps_done"][()])
    partial = read_everything(killed_dir / "small.h5md")
    reference = read_everything(reference_dir / "small.h5md")
    assert covered["observables/stress"] > 0
    for name, n in covered.items():
        for ds in ("step", "time", "value"):
            np.testing.assert_array_equal(partial[f"{name}/{ds}"][:n], reference[f"{name}/{ds}"][:n])
    assert killed_at < final_state(reference_dir / "small.checkpoint.h5")["steps_done"]

    warpfoam("run", scene, "--out", killed_dir, "--resume", "--quiet")
    resumed = read_everything(killed_dir / "small.h5md")
    assert resumed.keys() == reference.keys()
    for key in reference:
        np.testing.assert_array_equal(resumed[key], reference[key], err_msg=key)
    a, b = final_state(killed_dir / "small.checkpoint.h5"), final_state(reference_dir / "small.checkpoint.h5")
    for key in b:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_resume_refuses_a_finished_run_and_a_changed_scene(tmp_path):
    scene = small_scene(tmp_path, max_steps=100, strain=0.1, trajectory_every=0, checkpoint_every=0)
    warpfoam("run", scene, "--out", tmp_path / "o", "--quiet")
    again = warpfoam("run", scene, "--out", tmp_path / "o", "--resume", check=False)
    assert again.returncode == 2 and "already finished" in again.stderr
    other = small_scene(tmp_path, max_steps=100, strain=0.2, trajectory_every=0, checkpoint_every=0)
    changed = warpfoam("run", other, "--out", tmp_path / "o", "--resume", check=False)
    assert changed.returncode == 2 and "different scene" in changed.stderr


def test_resume_goes_on_with_the_skin_the_run_started_with(tmp_path):
    # a run whose checkpoint holds a number for the skin (what an older
    # default resolved to) resumes under the same scene that leaves the skin
    # to the engine ("auto"): the scene check passes and the run is found
    # finished; another number is another scene. The output records the
    # skin the engine used.
    auto = small_scene(tmp_path, "auto", max_steps=100, strain=0.1, trajectory_every=0, checkpoint_every=0)
    fixed = tmp_path / "auto_fixed.toml"
    fixed.write_text(auto.read_text().replace("dt = 0.02", "dt = 0.02\nskin = 0.3"))
    other = tmp_path / "auto_other.toml"
    other.write_text(auto.read_text().replace("dt = 0.02", "dt = 0.02\nskin = 0.2"))
    out = tmp_path / "o"
    (out).mkdir()
    warpfoam("run", fixed, "--out", out, "--quiet")
    (out / "auto_fixed.h5md").rename(out / "auto.h5md")
    (out / "auto_fixed.checkpoint.h5").rename(out / "auto.checkpoint.h5")
    again = warpfoam("run", auto, "--out", out, "--resume", check=False)
    assert again.returncode == 2 and "already finished" in again.stderr, again.stderr
    (out / "auto.h5md").rename(out / "auto_other.h5md")
    (out / "auto.checkpoint.h5").rename(out / "auto_other.checkpoint.h5")
    changed = warpfoam("run", other, "--out", out, "--resume", check=False)
    assert changed.returncode == 2 and "different scene" in changed.stderr, changed.stderr
    with h5py.File(out / "auto_other.h5md", "r") as f:
        assert f["parameters/dynamics"].attrs["skin"] == 0.3
        assert f["parameters/engine"].attrs["skin"] == 0.3  # what the engine used


# --- bad input at the command line ----------------------------------------

def snapshot(folder):
    return {p: (os.path.getmtime(p), open(p, "rb").read()) for p in map(str, folder.rglob("*")) if os.path.isfile(p)}


@pytest.mark.parametrize("case", ["unknown_key", "wrong_type", "out_of_range", "missing_file", "exists"])
def test_bad_scenes_exit_2_with_one_line(tmp_path, case):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("untouched")
    good = small_scene(tmp_path, max_steps=50, strain=0.05, trajectory_every=0, checkpoint_every=0)
    text = good.read_text()
    if case == "unknown_key":
        scene, expect = tmp_path / "s.toml", ["s.toml", "dynamics.dtt", "allowed keys here"]
        scene.write_text(text.replace("dt = 0.02", "dtt = 0.02"))
    elif case == "wrong_type":
        scene, expect = tmp_path / "s.toml", ["s.toml", "record.every", "must be an integer"]
        scene.write_text(text.replace("every = 10", 'every = "often"'))
    elif case == "out_of_range":
        scene, expect = tmp_path / "s.toml", ["s.toml", "system.gas_fraction", "must be in (0.0, 2.0]"]
        scene.write_text(text.replace("gas_fraction = 0.9", "gas_fraction = 3.5"))
    elif case == "missing_file":
        scene, expect = tmp_path / "absent.toml", ["absent.toml", "no such file"]
    else:
        scene = good
        (out / "small.h5md").write_text("precious data")
        expect = ["small.h5md", "exists", "--overwrite"]
    before = snapshot(out)
    proc = warpfoam("run", scene, "--out", out, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    lines = [ln for ln in lines if "CUDA" not in ln]  # Warp's own notice on machines without a GPU
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for word in expect:
        assert word in lines[0]
    assert snapshot(out) == before


def test_overwrite_replaces(tmp_path):
    scene = small_scene(tmp_path, max_steps=50, strain=0.05, trajectory_every=0, checkpoint_every=0)
    out = tmp_path / "o"
    out.mkdir()
    (out / "small.h5md").write_text("old")
    warpfoam("run", scene, "--out", out, "--overwrite", "--quiet")
    assert h5py.is_hdf5(out / "small.h5md")


def test_python_dash_m_lists_the_commands():
    # `warpfoam` is the same entry point (pyproject [project.scripts]); CI installs and runs it via the README
    proc = warpfoam("--help")
    for command in ("run", "info", "plot", "export", "bench"):
        assert command in proc.stdout
