"""A run killed with SIGKILL at random moments, again and again, and resumed
each time: after every kill the files are readable (once a write cut short
is rolled back, as the resume does first) and hold what the checkpoint
covers bit for bit; the run resumed to its end equals the uninterrupted one
bit for bit."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")
pytest.importorskip("tomli_w")

from test_files_robust import assert_same_run, assert_same_state, write_scene  # noqa: E402

from warpfoam import h5md  # noqa: E402
from warpfoam.runner import Runner  # noqa: E402
from warpfoam.scene import load_scene  # noqa: E402

KILLS = 22


def test_random_sigkills_and_resumes_equal_the_uninterrupted_run(tmp_path):
    # 300 relaxation steps and 1000 of shear, a record every 10 steps, a frame
    # every 20 and a checkpoint every 20: writes are frequent, so kills land
    # in them as well as in the steps, the start-up, the checks of a resume
    scene = write_scene(tmp_path, strain=2.0)
    reference = tmp_path / "ref"
    Runner(load_scene(scene), reference, quiet=True).run()
    ref = {}
    with h5py.File(reference / "s.h5md", "r") as f:
        for name in h5md.element_lengths(f):
            for ds in ("step", "time", "value"):
                ref[f"{name}/{ds}"] = f[name][ds][()]

    out = tmp_path / "out"
    h5, checkpoint = out / "s.h5md", out / "s.checkpoint.h5"
    rng = np.random.default_rng(2024)
    kills, attempts, journals, finished = 0, 0, 0, False
    at = []  # the checkpoint's step after each kill
    while kills < KILLS:
        attempts += 1
        assert attempts < 4 * KILLS, "the run keeps finishing or failing before it can be killed"
        resume = checkpoint.exists()
        args = [sys.executable, "-m", "warpfoam", "run", str(scene), "--out", str(out), "--quiet",
                "--resume" if resume else "--overwrite"]
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        # a quarter of the kills at any moment from the start (imports,
        # start-up), a quarter once it holds its lock (a resume's checks and
        # trim, building the systems), half once it has written a checkpoint
        # (steps and writes)
        u = rng.random()
        if u < 0.25:
            time.sleep(rng.uniform(0.0, 2.0))
        else:
            before = checkpoint.stat().st_mtime_ns if checkpoint.exists() else None
            if u < 0.5:
                ready = lambda: (out / "s.lock").exists()  # noqa: E731
            else:
                ready = lambda: checkpoint.exists() and checkpoint.stat().st_mtime_ns != before  # noqa: E731
            deadline = time.time() + 60
            while proc.poll() is None and time.time() < deadline:
                try:
                    if ready():
                        break
                except FileNotFoundError:  # replaced as we looked
                    pass
                time.sleep(0.002)
            time.sleep(rng.uniform(0.0, 0.4 if u < 0.5 else 0.12))
        if proc.poll() is not None:  # it ended first
            stderr = proc.stderr.read()
            assert proc.returncode == 0, stderr
            finished = True
            break
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
        kills += 1
        if checkpoint.exists():
            with h5py.File(checkpoint, "r") as f:
                at.append(int(f["state/steps_done"][()]))
        if not h5.exists():
            continue  # killed before it made the file
        journals += (out / "s.h5md.journal").exists()
        h5md.recover(h5)  # what the next resume does first, under its lock
        with h5py.File(h5, "r") as f:  # readable, every dataset
            have = {f"{name}/{ds}": f[name][ds][()] for name in h5md.element_lengths(f)
                    for ds in ("step", "time", "value")}
        if checkpoint.exists():
            with h5py.File(checkpoint, "r") as f:
                covered = json.loads(f.attrs["lengths"])
            for name, n in covered.items():
                for ds in ("step", "time", "value"):
                    key = f"{name}/{ds}"
                    assert have[key][:n].tobytes() == ref[key][:n].tobytes(), key
    assert kills >= 20 or finished
    if not finished:
        proc = subprocess.run([sys.executable, "-m", "warpfoam", "run", str(scene), "--out", str(out), "--quiet",
                               "--resume" if checkpoint.exists() else "--overwrite"], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
    assert kills >= 20, f"only {kills} kills before the run finished"
    assert_same_run(h5, reference / "s.h5md")
    assert_same_state(checkpoint, reference / "s.checkpoint.h5")
    with h5py.File(h5, "r") as f:
        events = h5md.read_provenance(f)["events"]
    assert events[-1]["kind"] == "finished" and sum(e["kind"] == "resume" for e in events) >= 1
    print(f"{kills} kills in {attempts} starts; {journals} left a journal to roll back; checkpoints at {at}")
