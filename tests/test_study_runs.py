"""Studies that run: on a Dask LocalCluster and in worker processes, the
same files and table as `warpfoam run` of each scene, bit for bit; a driver
or a worker killed mid-way, then the study again; a run that blows up."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from warpfoam.h5md import element_lengths, read_provenance

# on one pytest-xdist worker (tests/conftest.py schedules by group):
# the module's reference study is then run once, not once a worker
pytestmark = pytest.mark.xdist_group("study_runs")

STUDY = """
[study]
name = "{name}"

[study.strain]
default = 0.6

[study.warmup_strain]
default = 0.1

[base.system]
n_bubbles = 108
distribution = "wide"
seed = 3

[base.dynamics]
dt = 0.02

[base.record]
every = 20
observables = ["stress", "energy", "contacts", "histogram"]
checkpoint_every = 100

[base.run]
device = "cpu"
plot = false

[[base.protocol]]
kind = "equilibrate"
tolerance = 1e-3
max_steps = 200
check_every = 50

[[base.protocol]]
kind = "shear"
shear_rate = 0.1

[axes]
system.gas_fraction = {phis}
protocol.shear_rate = [0.015, 0.02]

[collect]
transient_strain = 0.2
"""


def write_study(folder, name="grid", phis="[0.85, 0.9]"):
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.toml"
    path.write_text(STUDY.format(name=name, phis=phis))
    return path


def warpfoam(*args, check=True, **kwargs):
    done = subprocess.run([sys.executable, "-m", "warpfoam", *map(str, args)], capture_output=True, text=True,
                          **kwargs)
    if check and done.returncode != 0:
        raise AssertionError(f"exit {done.returncode}\n{done.stdout}\n{done.stderr}")
    return done


def start(*args):
    return subprocess.Popen([sys.executable, "-m", "warpfoam", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def index_of(folder):
    with open(folder / "index.json") as f:
        return json.load(f)


def elements(path):
    """Every time-dependent dataset of an H5MD file (observables and the
    trajectory, the final positions among them), by path."""
    out = {}
    with h5py.File(path, "r") as f:
        for name in element_lengths(f):
            for ds in ("step", "time", "value"):
                out[f"{name}/{ds}"] = f[name][ds][()]
    return out


def events(path):
    with h5py.File(path, "r") as f:
        return [e["kind"] for e in read_provenance(f)["events"]]


def assert_same_run(path, reference):
    got, want = elements(path), elements(reference)
    assert got.keys() == want.keys()
    for key in want:
        assert got[key].dtype == want[key].dtype and got[key].tobytes() == want[key].tobytes(), (path, key)


def assert_same_study(folder, reference):
    """Every run's file as the reference's, and the same collected tables."""
    runs = index_of(reference)["runs"]
    assert sorted(r["id"] for r in index_of(folder)["runs"]) == sorted(r["id"] for r in runs)
    for run in runs:
        assert_same_run(folder / run["dir"] / "run.h5md", reference / run["dir"] / "run.h5md")
    warpfoam("collect", folder)
    for name in ("results.csv", "bingham.csv"):
        assert (folder / name).read_bytes() == (reference / name).read_bytes(), name
    with h5py.File(folder / "results.h5", "r") as a, h5py.File(reference / "results.h5", "r") as b:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                assert np.array_equal(obj[()], b[name][()], equal_nan=obj.dtype.kind == "f"), name
        a.visititems(visit)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The study's four scenes, each run one by one with `warpfoam run`, and
    the table `warpfoam collect` makes of them."""
    tmp = tmp_path_factory.mktemp("reference")
    study = write_study(tmp)
    warpfoam("study", study, "--out", tmp / "out", "--dry-run")  # the scenes and the index, nothing run
    folder = tmp / "out" / "grid"
    runs = index_of(folder)["runs"]
    assert len(runs) == 4 and all(r["state"] == "pending" for r in runs)
    for run in runs:
        warpfoam("run", folder / run["dir"] / "scene.toml", "--out", folder / run["dir"], "--quiet")
    done = warpfoam("collect", folder)
    assert "from 4 of 4 runs" in done.stdout, done.stdout
    return folder


def test_a_study_on_a_local_dask_cluster_is_warpfoam_run_bit_for_bit(tmp_path, reference):
    study = write_study(tmp_path)
    done = warpfoam("study", study, "--out", tmp_path / "out", "--local-cluster", "2")
    folder = tmp_path / "out" / "grid"
    assert "on Dask on a local cluster (2 worker threads)" in done.stderr, done.stderr
    assert "4 runs: 4 done, 0 failed, 0 pending" in done.stdout
    index = index_of(folder)
    assert index["counts"] == {"pending": 0, "running": 0, "done": 4, "failed": 0}
    assert {r["state"] for r in index["runs"]} == {"done"} and all(r["attempts"] == 1 for r in index["runs"])
    assert_same_study(folder, reference)
    # the study again: nothing to do, nothing redone
    before = {r["id"]: events(folder / r["dir"] / "run.h5md") for r in index["runs"]}
    again = warpfoam("study", study, "--out", tmp_path / "out", "--local-cluster", "2")
    assert "4 done" in again.stdout and "to run on" not in again.stderr
    assert {r["id"]: events(folder / r["dir"] / "run.h5md") for r in index["runs"]} == before


def wait_for(predicate, timeout=120.0, what="a condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def mid_run(folder):
    """(run dir, pid of its process) of a run under way with a checkpoint
    past its start and well before its end, else None."""
    runs = folder / "runs"
    if not runs.exists():
        return None
    for run_dir in runs.iterdir():
        lock, ckpt = run_dir / "run.lock", run_dir / "run.checkpoint.h5"
        try:
            holder = dict(zip(*[iter(lock.read_text().split())] * 2))
            with h5py.File(ckpt, "r") as f:
                segment, k = int(f.attrs["segment"]), int(f.attrs["k"])
        except Exception:  # noqa: BLE001 - not there yet, or being replaced
            continue
        if segment == 2 and "pid" in holder and k <= 300:  # recording, at most a fifth of the way (1500 steps)
            return run_dir, int(holder["pid"])
    return None


def lock_holders(folder):
    out = []
    for lock in (folder / "runs").glob("*/run.lock"):
        try:
            holder = dict(zip(*[iter(lock.read_text().split())] * 2))
            out.append(int(holder["pid"]))
        except (OSError, KeyError, ValueError):
            continue
    return out


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie child of no one here counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][:1] != "Z"
    except OSError:
        return True


def done_runs(folder):
    out = []
    runs = folder / "runs"
    for run_dir in runs.iterdir() if runs.exists() else ():
        try:
            with h5py.File(run_dir / "run.checkpoint.h5", "r") as f:
                if int(f.attrs["segment"]) == 3:
                    out.append(run_dir.name)
        except Exception:  # noqa: BLE001
            continue
    return out


EXECUTORS = {"dask": ("--local-cluster", "2"), "processes": ("--workers", "2")}


@pytest.mark.parametrize("executor", ["dask", "processes"])
def test_a_killed_driver_leaves_a_study_that_goes_on_where_it_was(tmp_path, reference, executor):
    study = write_study(tmp_path)
    folder = tmp_path / "out" / "grid"
    driver = start("study", study, "--out", tmp_path / "out", *EXECUTORS[executor])
    try:
        # once a run is done and another is under way past a checkpoint
        found = wait_for(lambda: done_runs(folder) and mid_run(folder), what="a finished and a running run")
        finished = done_runs(folder)
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
    finally:
        if driver.poll() is None:
            driver.kill()
        driver.communicate()
    # its workers go with it (Dask's at once, ours at their run's next chunk), and the runs they
    # held are unlocked for the next driver
    wait_for(lambda: not any(alive(p) for p in lock_holders(folder)), what="the workers to go")
    finished = done_runs(folder)
    interrupted = found[0].name
    assert interrupted not in finished
    finished_events = {rid: events(folder / "runs" / rid / "run.h5md") for rid in finished}
    done = warpfoam("study", study, "--out", tmp_path / "out", *EXECUTORS[executor])
    assert "4 runs: 4 done, 0 failed, 0 pending" in done.stdout, done.stderr
    assert f"{4 - len(finished)} to run" in done.stderr, done.stderr
    for rid in finished:  # not redone
        assert events(folder / "runs" / rid / "run.h5md") == finished_events[rid]
    kinds = events(folder / "runs" / interrupted / "run.h5md")
    assert "resume" in kinds and kinds[-1] == "finished", kinds  # resumed from its checkpoint
    assert_same_study(folder, reference)


@pytest.mark.parametrize("executor", ["dask", "processes"])
def test_a_killed_worker_loses_only_the_work_since_its_run_checkpointed(tmp_path, reference, executor):
    study = write_study(tmp_path)
    folder = tmp_path / "out" / "grid"
    driver = start("study", study, "--out", tmp_path / "out", *EXECUTORS[executor])
    try:
        run_dir, pid = wait_for(lambda: mid_run(folder), what="a run under way")
        os.kill(pid, signal.SIGKILL)  # the worker process running it
        out, err = driver.communicate(timeout=300)
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.communicate()
    assert driver.returncode == 0, err
    assert "4 runs: 4 done, 0 failed, 0 pending" in out, err
    kinds = events(run_dir / "run.h5md")
    assert kinds.count("start") == 1 and "resume" in kinds and kinds[-1] == "finished", kinds
    assert_same_study(folder, reference)
    entry = next(r for r in index_of(folder)["runs"] if r["id"] == run_dir.name)
    assert entry["state"] == "done"


def test_ctrl_c_checkpoints_the_runs_under_way_and_the_study_goes_on(tmp_path, reference):
    study = write_study(tmp_path)
    folder = tmp_path / "out" / "grid"
    driver = start("study", study, "--out", tmp_path / "out", "--workers", "2")
    try:
        wait_for(lambda: mid_run(folder), what="a run under way")
        os.kill(driver.pid, signal.SIGINT)
        out, err = driver.communicate(timeout=120)
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.communicate()
    assert driver.returncode == 130, err
    assert "interrupted; the runs under way checkpoint and stop" in err
    index = index_of(folder)
    assert index["counts"]["running"] == 0 and index["counts"]["failed"] == 0
    stopped = [r for r in index["runs"] if r["exit_code"] == 130]
    assert stopped and all(r["state"] == "pending" and "interrupted at step" in r["reason"] for r in stopped)
    for run in stopped:
        assert events(folder / run["dir"] / "run.h5md")[-1] == "interrupted"
    done = warpfoam("study", study, "--out", tmp_path / "out")
    assert "4 runs: 4 done" in done.stdout
    for run in stopped:
        assert "resume" in events(folder / run["dir"] / "run.h5md")
    assert_same_study(folder, reference)


@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM-batched"])
def test_a_signal_to_the_whole_process_group_checkpoints_every_run(tmp_path, reference, how):
    """Ctrl-C in a terminal, ``timeout`` and batch systems signal the driver
    and its workers at once: each run still checkpoints where it stopped
    (the driver's own stop request must not count as a second signal that
    stops a worker at once, in the middle of its checkpoint)."""
    sig = signal.SIGINT if how == "SIGINT" else signal.SIGTERM
    batch = ["--batch", "2"] if how.endswith("batched") else []
    study = write_study(tmp_path)
    folder = tmp_path / "out" / "grid"
    driver = subprocess.Popen([sys.executable, "-m", "warpfoam", "study", str(study), "--out", str(tmp_path / "out"),
                               "--workers", "2", *batch], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              start_new_session=True)
    try:
        wait_for(lambda: mid_run(folder), what="a run under way")
        os.killpg(driver.pid, sig)
        out, err = driver.communicate(timeout=120)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
            driver.communicate()
    assert driver.returncode == 128 + sig, err
    index = index_of(folder)
    assert index["counts"]["running"] == 0 and index["counts"]["failed"] == 0, index["counts"]
    stopped = [r for r in index["runs"] if r["state"] == "pending" and (folder / r["dir"] / "run.h5md").exists()]
    assert stopped, index["runs"]
    for run in stopped:  # stopped by the signal, with its checkpoint: no work since lost
        kinds = events(folder / run["dir"] / "run.h5md")
        assert kinds[-1] == "interrupted", kinds
    done = warpfoam("study", study, "--out", tmp_path / "out")
    assert "4 runs: 4 done" in done.stdout
    if batch:
        assert_same_study_to_round_off(folder, reference)
    else:
        assert_same_study(folder, reference)


def test_finished_runs_without_their_checkpoints_are_done_and_not_redone(tmp_path, reference):
    """A finished run's H5MD file holds every record: with its checkpoint
    deleted (to save space, or the files copied without them) the run is
    still done, unless its file is another scene's."""
    import shutil

    from warpfoam.scene import load_scene
    from warpfoam.study import run_state

    folder = tmp_path / "out" / "grid"
    shutil.copytree(reference, folder)
    study = write_study(tmp_path)
    warpfoam("study", study, "--out", tmp_path / "out", "--dry-run")
    before = {}
    for run in index_of(folder)["runs"]:
        (folder / run["dir"] / "run.checkpoint.h5").unlink()
        before[run["dir"]] = (folder / run["dir"] / "run.h5md").read_bytes()
        scene = load_scene(folder / run["dir"] / "scene.toml")
        assert run_state(folder / run["dir"], scene)["state"] == "done"
        text = (folder / run["dir"] / "scene.toml").read_text()
        (tmp_path / "other.toml").write_text(re.sub(r"shear_rate = \S+", "shear_rate = 0.5", text))
        other = load_scene(tmp_path / "other.toml")
        assert run_state(folder / run["dir"], other)["state"] == "pending"
    done = warpfoam("study", study, "--out", tmp_path / "out")
    assert "4 runs: 4 done" in done.stdout, done.stderr
    for rdir, data in before.items():
        assert (folder / rdir / "run.h5md").read_bytes() == data  # not redone, not rewritten


def test_a_run_that_blows_up_is_reported_and_the_others_finish(tmp_path):
    # at phi = 1.5 the first sheared steps move bubbles past the guard's limits
    study = write_study(tmp_path, name="boom", phis="[0.9, 1.5]")
    folder = tmp_path / "out" / "boom"
    done = warpfoam("study", study, "--out", tmp_path / "out", "--workers", "2", check=False)
    assert done.returncode == 1, done.stderr
    assert "4 runs: 2 done, 2 failed, 0 pending" in done.stderr, done.stderr
    failed_lines = [line for line in done.stderr.splitlines() if line.startswith("  failed ")]
    assert len(failed_lines) == 2 and all("exit 3: " in line and "blow-up" in line for line in failed_lines)
    index = index_of(folder)
    by_phi = {}
    for run in index["runs"]:
        by_phi.setdefault(run["axes"]["system.gas_fraction"], []).append(run)
    assert {r["state"] for r in by_phi[0.9]} == {"done"}
    for run in by_phi[1.5]:
        assert run["state"] == "failed" and run["exit_code"] == 3 and "blow-up at step" in run["reason"]
    # started again: the failures are judged from the files (the blow-up in
    # the provenance), not redone, and the finished runs are left alone
    stamps = {r["id"]: os.stat(folder / r["dir"] / "run.h5md").st_mtime_ns for r in index["runs"]}
    again = warpfoam("study", study, "--out", tmp_path / "out", "--workers", "2", check=False)
    assert again.returncode == 1 and "to run on" not in again.stderr and "2 failed" in again.stderr
    assert {r["id"]: os.stat(folder / r["dir"] / "run.h5md").st_mtime_ns for r in index["runs"]} == stamps
    assert {r["id"]: r["state"] for r in index_of(folder)["runs"]} == {r["id"]: r["state"] for r in index["runs"]}
    # collect takes the two that finished and names the two left out, with why
    collected = warpfoam("collect", folder)
    assert "from 2 of 4 runs" in collected.stdout
    assert collected.stderr.count("left out") == 2 and "blow-up" in collected.stderr
    # --retry-failed runs them again from the start: they blow up again, the others stay as they are
    retried = warpfoam("study", study, "--out", tmp_path / "out", "--retry-failed", check=False)
    assert retried.returncode == 1 and "2 to run" in retried.stderr and "2 failed" in retried.stderr
    for run in by_phi[1.5]:
        assert events(folder / run["dir"] / "run.h5md").count("start") == 1  # started afresh, not resumed
    for run in by_phi[0.9]:
        assert os.stat(folder / run["dir"] / "run.h5md").st_mtime_ns == stamps[run["id"]]


def assert_same_study_to_round_off(folder, reference):
    """Every run's file as the reference's (the physical time to its last
    bits: a batch sums it over other chunks) and the same tables."""
    runs = index_of(reference)["runs"]
    for run in runs:
        got = elements(folder / run["dir"] / "run.h5md")
        want = elements(reference / run["dir"] / "run.h5md")
        assert got.keys() == want.keys()
        for key in want:
            if key.endswith("/time"):
                np.testing.assert_allclose(got[key], want[key], rtol=1e-13, atol=0, err_msg=key)
            else:
                assert got[key].dtype == want[key].dtype and got[key].tobytes() == want[key].tobytes(), key
    warpfoam("collect", folder)
    for name in ("results.csv", "bingham.csv"):
        assert (folder / name).read_bytes() == (reference / name).read_bytes(), name


@pytest.mark.parametrize("executor", [["--workers", "1"], ["--local-cluster", "2"]], ids=["process", "dask"])
def test_a_batched_study_gives_each_run_its_result_alone(tmp_path, reference, executor):
    """Runs packed into batches (as on a GPU, here on the CPU): each run's
    records, frames and the tables as `warpfoam run` of its scene gives."""
    study = write_study(tmp_path)
    done = warpfoam("study", study, "--out", tmp_path / "out", *executor, "--batch", "4")
    assert "batches of up to 4 runs (mixed)" in done.stderr, done.stderr
    assert "4 runs: 4 done, 0 failed, 0 pending" in done.stdout
    folder = tmp_path / "out" / "grid"
    index = index_of(folder)
    assert all(r["state"] == "done" and r["attempts"] == 1 for r in index["runs"])
    assert_same_study_to_round_off(folder, reference)
    for run in index["runs"]:  # one engine for the four: each was told so in its log
        log = (folder / run["dir"] / "run.log").read_text()
        assert log.count("--- ") == 1


def test_one_worker_a_gpu_each_pinned_to_its_card(tmp_path, reference):
    """--gpus: a Dask cluster of one single-threaded worker a card, each
    seeing its card alone (CUDA_VISIBLE_DEVICES, set before the worker
    starts) and holding the resource GPU=1, which batches ask for. Shown here
    on the CPU (two cards named, the runs on the CPU): the same files and
    tables as `warpfoam run`; on a machine with GPUs each worker's cuda:0 is
    its card."""
    from warpfoam.study import DaskExecutor, StudyError, gpu_cluster

    executor = DaskExecutor(gpu_cards=["0", "1"], batch=2)
    try:
        # (a function that reads the worker's own environment: os.environ.get would carry this process's)
        seen = executor.client.run(lambda: __import__("os").environ.get("CUDA_VISIBLE_DEVICES"))
        assert sorted(seen.values()) == ["0", "1"], seen
        workers = executor.client.scheduler_info()["workers"].values()
        assert [w["nthreads"] for w in workers] == [1, 1]
        assert all(w["resources"] == {"GPU": 1} for w in workers) and executor._gpu_resources() == {"GPU": 1}
        assert "one worker a GPU (cards 0, 1)" in executor.description
    finally:
        executor.close()
    with pytest.raises(StudyError, match="name each card once"):
        gpu_cluster(["0", "0"])
    study = write_study(tmp_path)
    done = warpfoam("study", study, "--out", tmp_path / "out", "--gpus", "0,1", "--device", "cpu", "--batch", "2")
    assert "one worker a GPU (cards 0, 1)" in done.stderr, done.stderr
    assert "4 runs: 4 done, 0 failed, 0 pending" in done.stdout
    assert_same_study_to_round_off(tmp_path / "out" / "grid", reference)
    for bad, message in ((["--gpus", "0,,1"], "--gpus: 0,,1: must be all or name each card once"),
                         (["--gpus", "0", "--workers", "2"], "--workers and --gpus exclude each other")):
        refused = warpfoam("study", study, "--out", tmp_path / "again", *bad, check=False)
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr


def test_collected_contact_distributions_are_probabilities(reference):
    """P(n) of every run and group sums to 1 (the file holds P(n) itself)."""
    with h5py.File(reference / "results.h5", "r") as f:
        mean = f["table/P_n/mean"][()]
    assert mean.shape[0] == 8 and np.all(np.isfinite(mean.sum(axis=1)))
    np.testing.assert_allclose(np.nansum(mean, axis=1), 1.0, rtol=1e-12)
