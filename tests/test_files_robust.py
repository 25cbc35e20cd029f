"""Files that survive what users do to them: a second writer, a full disk, a
damaged or foreign file before a resume, an export onto its input, folders
that cannot be written, Ctrl-C, a blow-up; every error one line with its
exit code, and the file as of its last complete write still readable and
resumable bit for bit."""

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

h5py = pytest.importorskip("h5py")
pytest.importorskip("tomli_w")

import numpy as np  # noqa: E402

from warpfoam import h5md  # noqa: E402
from warpfoam.cli import main as cli_main  # noqa: E402
from warpfoam.guard import BlowUpError  # noqa: E402
from warpfoam.h5md import element_lengths, read_provenance, shear_stress_entry  # noqa: E402
from warpfoam.runner import Interrupted, Runner  # noqa: E402
from warpfoam.scene import load_scene  # noqa: E402
from warpfoam.simulation import Simulation  # noqa: E402

SCENE = """
[system]
n_bubbles = 108
gas_fraction = 0.9
seed = {seed}

[record]
every = 10
trajectory_every = {trajectory_every}
contact_numbers = true
{checkpoint}

[run]
device = "cpu"
precision = "float64"
plot = false

[[protocol]]
kind = "equilibrate"
tolerance = {tolerance}
max_steps = {relax_steps}
check_every = 50

[[protocol]]
kind = "shear"
shear_rate = 0.1
strain = {strain}
"""


def write_scene(folder, name="s", *, seed=11, trajectory_every=20, checkpoint_every=20, tolerance=1e-3,
                relax_steps=300, strain=0.8):
    checkpoint = "" if checkpoint_every is None else f"checkpoint_every = {json.dumps(checkpoint_every)}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.toml"
    path.write_text(SCENE.format(seed=seed, trajectory_every=trajectory_every, checkpoint=checkpoint,
                                 tolerance=tolerance, relax_steps=relax_steps, strain=strain))
    return path


def elements(path):
    """Every time-dependent dataset of an H5MD file, by path."""
    out = {}
    with h5py.File(path, "r") as f:
        for name in element_lengths(f):
            for ds in ("step", "time", "value"):
                out[f"{name}/{ds}"] = f[name][ds][()]
    return out


def assert_same_run(path, reference):
    got, want = elements(path), elements(reference)
    assert got.keys() == want.keys()
    for key in want:
        assert got[key].dtype == want[key].dtype and got[key].tobytes() == want[key].tobytes(), key


def checkpoint_state(path):
    with h5py.File(path, "r") as f:
        return {k: f["state"][k][()] for k in f["state"]}


def assert_same_state(a, b):
    sa, sb = checkpoint_state(a), checkpoint_state(b)
    assert sa.keys() == sb.keys()
    for key in sb:
        assert np.asarray(sa[key]).tobytes() == np.asarray(sb[key]).tobytes(), key


def warpfoam(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "warpfoam", *map(str, args)], capture_output=True, text=True,
                          **kwargs)


def error_lines(stderr):
    """stderr without Warp's notice on machines without a GPU and without the progress bar."""
    return [ln for ln in stderr.strip().splitlines() if ln.strip() and "CUDA" not in ln and not ln.startswith("\r[")
            and not ln.startswith("warning:")]


def run_cli(capsys, *args):
    """``warpfoam`` in this process: (exit code, stderr lines that are errors)."""
    code = cli_main([str(a) for a in args])
    err = capsys.readouterr().err
    return code, [ln for ln in err.splitlines() if ln.startswith("warpfoam:")], err


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of the default test scene."""
    folder = tmp_path_factory.mktemp("reference")
    scene = write_scene(folder)
    Runner(load_scene(scene), folder / "out", quiet=True).run()
    return folder / "out" / "s.h5md"


def interrupt_after(monkeypatch, runner, calls):
    """Stop ``runner`` as Ctrl-C does, after ``calls`` calls of step/relax."""
    count = [0]
    for name in ("step", "relax"):
        real = getattr(Simulation, name)

        def wrapped(self, *args, _real=real, **kwargs):
            out = _real(self, *args, **kwargs)
            count[0] += 1
            if count[0] == calls:
                runner.stop_signal = signal.SIGINT
            return out

        monkeypatch.setattr(Simulation, name, wrapped)


def interrupted_run(tmp_path, monkeypatch, calls=25, **scene):
    """A run stopped part-way (checkpointed at a chunk's end): its scene and folder."""
    path = write_scene(tmp_path, **scene)
    runner = Runner(load_scene(path), tmp_path / "out", quiet=True)
    with monkeypatch.context() as m:
        interrupt_after(m, runner, calls)
        with pytest.raises(Interrupted):
            runner.run()
    return path, tmp_path / "out"


# --- a second writer --------------------------------------------------------

def wait_for(predicate, proc, timeout=120):
    deadline = time.time() + timeout
    while not predicate():
        assert proc.poll() is None, "the run ended too early"
        assert time.time() < deadline, "timed out"
        time.sleep(0.01)


def test_a_second_writer_is_refused_while_the_first_lives(tmp_path, reference):
    scene = write_scene(tmp_path, strain=40.0)  # long enough to outlive the test
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "warpfoam", "run", str(scene), "--out", str(out), "--quiet"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: (out / "s.checkpoint.h5").exists(), first)
        lock = (out / "s.lock").read_text()
        assert f"pid {first.pid}" in lock and "host" in lock
        for extra in (["--resume"], ["--overwrite"], []):
            second = warpfoam("run", scene, "--out", out, "--quiet", *extra)
            lines = error_lines(second.stderr)
            assert second.returncode == 5, second.stderr
            assert len(lines) == 1 and lines[0].startswith("warpfoam: error:") and f"process {first.pid}" in lines[0]
            assert "Traceback" not in second.stderr
            assert first.poll() is None  # the first goes on, untouched
        # its records never go backwards (no second writer interleaved)
        time.sleep(0.3)
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    with h5py.File(out / "s.h5md", "r") as f:
        for name in element_lengths(f):
            assert np.all(np.diff(f[name]["step"][()]) > 0), name
    # the killed holder leaves its lock file, which blocks nobody (the kernel dropped the flock)
    assert (out / "s.lock").exists()
    from warpfoam.runner import RunLock

    RunLock(str(out / "s.lock")).acquire().release()
    assert not (out / "s.lock").exists()


# --- a full disk ------------------------------------------------------------

def test_a_full_disk_injected_in_fallocate_stops_with_one_line_and_resumes(tmp_path, monkeypatch, capsys,
                                                                          reference):
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    calls = [0]

    def full(fd, offset, length):
        calls[0] += 1
        if calls[0] > 12:
            raise OSError(errno.ENOSPC, "No space left on device")
        return os.posix_fallocate(fd, offset, length)

    monkeypatch.setattr(h5md, "_fallocate", full)
    code, lines, err = run_cli(capsys, "run", scene, "--out", out, "--quiet")
    monkeypatch.undo()
    assert code == 4 and len(lines) == 1, err
    assert "No space left on device" in lines[0] and "--resume" in lines[0] and "Traceback" not in err
    assert not list(out.glob("*.tmp")) and not list(out.glob("*.journal"))
    partial = elements(out / "s.h5md")  # readable
    assert 0 < len(partial["observables/strain/step"]) < len(elements(reference)["observables/strain/step"])
    assert cli_main(["run", str(scene), "--out", str(out), "--quiet", "--resume"]) == 0
    assert_same_run(out / "s.h5md", reference)


@pytest.mark.parametrize("fail_at", [1, 2, 5, 9, 17, 40])
def test_a_write_failing_midway_leaves_the_last_complete_file(tmp_path, monkeypatch, capsys, reference, fail_at):
    """ENOSPC (or EIO) on the n-th write system call of the run, wherever it
    falls: a journal, a page of the H5MD file, a checkpoint."""
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    calls = [0]
    snapshots = []
    real_commit = h5md._Overlay.commit

    def commit(self, path):  # the file as each session found it
        snapshots.append(open(path, "rb").read())
        return real_commit(self, path)

    def pwrite(fd, data, offset):
        calls[0] += 1
        if calls[0] == fail_at + 3:  # the first three build the empty file
            raise OSError(errno.ENOSPC, "No space left on device")
        return os.pwrite(fd, data, offset)

    monkeypatch.setattr(h5md, "_pwrite", pwrite)
    monkeypatch.setattr(h5md._Overlay, "commit", commit)
    code, lines, err = run_cli(capsys, "run", scene, "--out", out, "--quiet")
    monkeypatch.undo()
    assert code == 4 and len(lines) == 1 and "No space left on device" in lines[0], err
    assert not list(out.glob("*.journal")) and not list(out.glob("*.tmp"))
    if snapshots and "H5MD file" in lines[0]:
        assert open(out / "s.h5md", "rb").read() == snapshots[-1]  # byte for byte as before the failed write
    elements(out / "s.h5md")  # readable
    if (out / "s.checkpoint.h5").exists():
        assert cli_main(["run", str(scene), "--out", str(out), "--quiet", "--resume"]) == 0
    else:
        assert "--resume" not in lines[0]
        assert cli_main(["run", str(scene), "--out", str(out), "--quiet", "--overwrite"]) == 0
    assert_same_run(out / "s.h5md", reference)


def _mount_tmpfs(folder, size):
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    folder.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True)
    return proc.returncode == 0


def test_a_full_tmpfs_stops_with_one_line_and_the_file_resumes(tmp_path):
    # a trajectory that grows the file by a few of its (large) chunks
    scene = write_scene(tmp_path, trajectory_every=4, strain=1.6)
    Runner(load_scene(scene), tmp_path / "ref", quiet=True).run()
    reference = tmp_path / "ref" / "s.h5md"
    disk = tmp_path / "disk"
    # a little less room than the whole run needs, more than its first write
    size = os.path.getsize(reference) - 200 * 1024
    if not _mount_tmpfs(disk, size):
        pytest.skip("cannot mount a tmpfs here (needs root); the injected ENOSPC tests cover the code")
    try:
        proc = warpfoam("run", scene, "--out", disk / "out", "--quiet")
        lines = error_lines(proc.stderr)
        assert proc.returncode == 4, proc.stderr
        assert len(lines) == 1 and "No space left on device" in lines[0] and "Traceback" not in proc.stderr
        shutil.copytree(disk / "out", tmp_path / "moved")
    finally:
        subprocess.run(["umount", str(disk)], check=True)
    moved = tmp_path / "moved"
    elements(moved / "s.h5md")  # readable as it was left
    assert warpfoam("run", scene, "--out", moved, "--quiet", "--resume").returncode == 0
    assert_same_run(moved / "s.h5md", reference)


# --- what a resume checks before it changes anything -------------------------

def _refused(capsys, scene, out, *words):
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, lines, err = run_cli(capsys, "run", scene, "--out", out, "--quiet", "--resume")
    assert code == 2 and len(lines) == 1, err
    for word in words:
        assert word in lines[0], lines[0]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing changed
    return lines[0]


def test_resume_refuses_another_runs_file(tmp_path, monkeypatch, capsys):
    scene, out = interrupted_run(tmp_path / "a", monkeypatch)
    other_scene, other = interrupted_run(tmp_path / "b", monkeypatch, seed=12)
    shutil.copy(other / "s.h5md", out / "s.h5md")
    _refused(capsys, scene, out, "another run", "nothing was changed")
    # the same with the other run's checkpoint instead
    scene, out = interrupted_run(tmp_path / "c", monkeypatch)
    shutil.copy(other / "s.checkpoint.h5", out / "s.checkpoint.h5")
    _refused(capsys, scene, out, "different scene")


def test_resume_refuses_an_older_copy_of_its_file(tmp_path, monkeypatch, capsys):
    path = write_scene(tmp_path)
    out = tmp_path / "out"
    runner = Runner(load_scene(path), out, quiet=True)
    copies = []
    real = Runner._write_checkpoint

    def keep_copy(self, *args, **kwargs):
        copies.append((out / "s.h5md").read_bytes())
        return real(self, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(Runner, "_write_checkpoint", keep_copy)
        interrupt_after(m, runner, 40)
        with pytest.raises(Interrupted):
            runner.run()
    (out / "s.h5md").write_bytes(copies[len(copies) // 2])  # a backup from before the last checkpoint
    _refused(capsys, path, out, "s.h5md", "nothing was changed")


def test_resume_refuses_changed_parameters(tmp_path, monkeypatch, capsys):
    scene, out = interrupted_run(tmp_path, monkeypatch)
    with h5py.File(out / "s.h5md", "r+") as f:
        f["parameters/system"].attrs["gas_fraction"] = 0.95
    _refused(capsys, scene, out, "parameters/ are not the scene", "nothing was changed")


def test_resume_refuses_a_truncated_file(tmp_path, monkeypatch, capsys):
    scene, out = interrupted_run(tmp_path, monkeypatch)
    data = (out / "s.h5md").read_bytes()
    (out / "s.h5md").write_bytes(data[:len(data) // 2])
    _refused(capsys, scene, out, "unreadable output file", "nothing was changed")
    (out / "s.checkpoint.h5").write_bytes((out / "s.checkpoint.h5").read_bytes()[:3000])
    _refused(capsys, scene, out, "unreadable checkpoint")


def test_resume_refuses_garbage_in_the_kept_rows(tmp_path, monkeypatch, capsys):
    scene, out = interrupted_run(tmp_path, monkeypatch)
    with h5py.File(out / "s.h5md", "r") as f:
        offset = f["particles/bubbles/position/value"].id.get_chunk_info(0).byte_offset
    garbage = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    with open(out / "s.h5md", "r+b") as f:
        f.seek(offset)
        f.write(garbage)
    _refused(capsys, scene, out, "particles/bubbles/position/value", "changed or damaged")


def test_resume_refuses_garbage_in_the_metadata(tmp_path, monkeypatch, capsys):
    scene, out = interrupted_run(tmp_path, monkeypatch)
    with open(out / "s.h5md", "r+b") as f:
        f.seek(0)
        f.write(b"\xa5" * 4096)  # the superblock and the root group
    _refused(capsys, scene, out, "unreadable output file")


@pytest.mark.parametrize("seed", range(4))
def test_garbage_anywhere_is_refused_or_harmless(tmp_path, monkeypatch, capsys, reference, seed):
    """4 KiB of garbage at a random place: the resume refuses (nothing
    changed) or, where the bytes were unused, gives the uninterrupted run."""
    scene, out = interrupted_run(tmp_path, monkeypatch)
    size = os.path.getsize(out / "s.h5md")
    offset = int(np.random.default_rng(seed).integers(0, size - 4096))
    with open(out / "s.h5md", "r+b") as f:
        f.seek(offset)
        f.write(np.random.default_rng(seed + 100).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    before = (out / "s.h5md").read_bytes()
    code, lines, err = run_cli(capsys, "run", scene, "--out", out, "--quiet", "--resume")
    if code == 0:
        assert_same_run(out / "s.h5md", reference)
    else:
        assert code == 2 and len(lines) == 1, err
        assert (out / "s.h5md").read_bytes() == before


def test_a_write_cut_short_is_rolled_back_by_the_journal(tmp_path):
    """A process killed in the middle of bringing a session to the file (here:
    it exits at the n-th write) leaves the journal; recover() restores the
    file byte for byte, which then opens."""
    path = tmp_path / "f.h5"
    with h5md.create(path) as f:
        f.create_dataset("x", shape=(0, 50), maxshape=(None, 50), chunks=(64, 50), dtype="f8")
    code = ("import os, sys, numpy as np\n"
            "from warpfoam import h5md\n"
            "n = [0]\n"
            "def pw(fd, data, offset):\n"
            "    n[0] += 1\n"
            "    if n[0] == int(sys.argv[2]):\n"
            "        os._exit(9)\n"
            "    return os.pwrite(fd, data, offset)\n"
            "h5md._pwrite = pw\n"
            "with h5md.edit(sys.argv[1]) as f:\n"
            "    x = f['x']; x.resize(x.shape[0] + 100, axis=0); x[-100:] = 7.0\n"
            "    f.create_dataset(f'y{len(f)}', data=np.arange(5000.0))\n")
    for k in range(3):  # three complete sessions first
        assert subprocess.run([sys.executable, "-c", code, str(path), "1000000"]).returncode == 0
    good = path.read_bytes()
    for fail_at in (1, 2, 3, 4, 6):
        proc = subprocess.run([sys.executable, "-c", code, str(path), str(fail_at)])
        assert proc.returncode == 9
        if fail_at > 1:
            assert (tmp_path / "f.h5.journal").exists()
        h5md.recover(path)
        assert path.read_bytes() == good and not (tmp_path / "f.h5.journal").exists()
        with h5py.File(path, "r") as f:
            assert f["x"].shape == (300, 50) and "y3" in f and "y4" not in f


# --- export -------------------------------------------------------------------

@contextlib.contextmanager
def read_only(folder):
    """``folder`` not writable: by its mode where that binds (not root), else
    as a read-only bind mount of itself (root), else the test is skipped."""
    os.chmod(folder, 0o500)
    try:
        if not os.access(folder, os.W_OK):
            yield
            return
    finally:
        os.chmod(folder, 0o700)
    if os.geteuid() != 0 or subprocess.run(["mount", "--bind", str(folder), str(folder)],
                                           capture_output=True).returncode != 0:
        pytest.skip("no way to make a folder read-only here")
    try:
        if subprocess.run(["mount", "-o", "remount,bind,ro", str(folder)], capture_output=True).returncode != 0:
            pytest.skip("no read-only bind mount here")
        yield
    finally:
        subprocess.run(["umount", str(folder)], check=True)

def test_export_refuses_to_overwrite_its_input(tmp_path, reference, capsys):
    h5 = tmp_path / "x.h5md"
    shutil.copy(reference, h5)
    data = h5.read_bytes()
    os.symlink(h5, tmp_path / "alias.gsd")
    for target in (h5, tmp_path / "alias.gsd", tmp_path / "." / "x.h5md"):
        code, lines, err = run_cli(capsys, "export", h5, "--gsd", "-o", target, "--overwrite")
        assert code == 2 and len(lines) == 1 and "is the input file" in lines[0], err
        assert h5.read_bytes() == data
    # a write that fails leaves an existing output as it was and no partial file
    gsd_path = tmp_path / "ro" / "x.gsd"
    gsd_path.parent.mkdir()
    gsd_path.write_bytes(b"old")
    with read_only(gsd_path.parent):
        code, lines, err = run_cli(capsys, "export", h5, "--gsd", "-o", gsd_path, "--overwrite")
        assert code == 4 and len(lines) == 1 and "cannot write" in lines[0], err
    assert gsd_path.read_bytes() == b"old" and os.listdir(gsd_path.parent) == ["x.gsd"]


# --- errors that used to be tracebacks -----------------------------------------

def test_help_lists_the_exit_codes(capsys):
    with pytest.raises(SystemExit):
        cli_main(["run", "--help"])
    text = capsys.readouterr().out
    for code in ("0", "2", "3", "4", "5", "130"):
        assert f"  {code:>3}  " in text


def test_an_output_folder_that_cannot_be_made(tmp_path, capsys):
    scene = write_scene(tmp_path)
    (tmp_path / "file").write_text("not a folder")
    code, lines, err = run_cli(capsys, "run", scene, "--out", tmp_path / "file" / "out", "--quiet")
    assert code == 4 and len(lines) == 1 and "cannot create the output folder" in lines[0], err
    assert "Traceback" not in err


def test_an_output_folder_that_is_not_writable(tmp_path, capsys):
    scene = write_scene(tmp_path)
    out = tmp_path / "ro"
    out.mkdir()
    with read_only(out):
        code, lines, err = run_cli(capsys, "run", scene, "--out", out, "--quiet")
        assert code == 4 and len(lines) == 1 and "lock" in lines[0], err
        assert "Traceback" not in err


def test_an_output_folder_that_vanishes(tmp_path, monkeypatch, capsys):
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    count = [0]
    real = Simulation.step

    def step(self, *args, **kwargs):
        count[0] += 1
        if count[0] == 5:
            shutil.rmtree(out)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Simulation, "step", step)
    code, lines, err = run_cli(capsys, "run", scene, "--out", out, "--quiet")
    assert code == 4 and len(lines) == 1 and "No such file or directory" in lines[0], err
    assert "Traceback" not in err


def test_a_binary_scene_file(tmp_path, capsys):
    for name, data in (("bin.toml", bytes(range(256)) * 8), ("nul.toml", b"[system]\x00\n")):
        path = tmp_path / name
        path.write_bytes(data)
        code, lines, err = run_cli(capsys, "run", path, "--out", tmp_path / "out")
        assert code == 2 and len(lines) == 1 and "not a text file" in lines[0], err
    assert not (tmp_path / "out").exists()


def test_an_n_whose_arrays_cannot_fit(tmp_path, capsys):
    path = write_scene(tmp_path)
    path.write_text(path.read_text().replace("n_bubbles = 108", "n_bubbles = 13500000000"))
    code, lines, err = run_cli(capsys, "run", path, "--out", tmp_path / "out", "--quiet")
    assert code == 2 and len(lines) == 1 and "system.n_bubbles" in lines[0] and "memory" in lines[0], err
    assert not (tmp_path / "out").exists()


# --- Ctrl-C ----------------------------------------------------------------------

def test_ctrl_c_leaves_a_resumable_file_and_says_how(tmp_path):
    # checkpoint_every left to "auto": Ctrl-C checkpoints wherever a chunk ends
    scene = write_scene(tmp_path, checkpoint_every=None, strain=1.6)
    reference_dir = tmp_path / "ref"
    Runner(load_scene(scene), reference_dir, quiet=True).run()
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "warpfoam", "run", str(scene), "--out", str(out), "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (out / "s.h5md").exists(), proc)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    lines = error_lines(stderr)
    assert len(lines) == 1 and "Traceback" not in stderr
    assert lines[0].startswith("warpfoam: error: interrupted at step ")
    assert lines[0].endswith(f"continue with: warpfoam run {scene} --out {out} --resume")
    with h5py.File(out / "s.h5md", "r") as f:
        assert read_provenance(f)["events"][-1]["kind"] == "interrupted"
    assert warpfoam("run", scene, "--out", out, "--quiet", "--resume").returncode == 0
    assert_same_run(out / "s.h5md", reference_dir / "s.h5md")
    assert_same_state(out / "s.checkpoint.h5", reference_dir / "s.checkpoint.h5")


def test_a_second_ctrl_c_stops_at_once_and_leaves_the_last_complete_write(tmp_path, monkeypatch, reference):
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    runner = Runner(load_scene(scene), out, quiet=True)
    count = [0]
    real = Simulation.step

    def step(self, *args, **kwargs):
        count[0] += 1
        if count[0] == 30:
            runner._on_signal(signal.SIGINT, None)  # the first asks for a stop at the chunk's end
            runner._on_signal(signal.SIGINT, None)  # the second stops at once
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Simulation, "step", step)
    with pytest.raises(KeyboardInterrupt):
        runner.run()
    monkeypatch.undo()
    assert not (out / "s.lock").exists() and not list(out.glob("*.journal"))
    elements(out / "s.h5md")
    assert cli_main(["run", str(scene), "--out", str(out), "--quiet", "--resume"]) == 0
    assert_same_run(out / "s.h5md", reference)


def test_auto_checkpoints_land_on_chunk_ends_and_resume_bit_for_bit(tmp_path, monkeypatch):
    scene = write_scene(tmp_path, checkpoint_every=None)
    assert load_scene(scene).record.checkpoint_every == "auto"
    reference_dir = tmp_path / "ref"
    Runner(load_scene(scene), reference_dir, quiet=True).run()
    out = tmp_path / "out"
    for calls in (7, 19, 33):  # stop three times, each after some chunks; checkpoints every 0.05 s meanwhile
        runner = Runner(load_scene(scene), out, quiet=True, resume=out.exists(), checkpoint_seconds=0.05)
        with monkeypatch.context() as m:
            interrupt_after(m, runner, calls)
            with pytest.raises(Interrupted):
                runner.run()
    Runner(load_scene(scene), out, quiet=True, resume=True).run()
    assert_same_run(out / "s.h5md", reference_dir / "s.h5md")
    with h5py.File(out / "s.h5md", "r") as f:
        prov = read_provenance(f)
    # (how the equilibration ended is an event of its own, where it ended)
    assert [e["kind"] for e in prov["events"] if e["kind"] != "equilibrated"] == [
        "start", "interrupted", "resume", "interrupted", "resume", "interrupted", "resume", "finished"]
    assert [e["kind"] for e in prov["events"]].count("equilibrated") == 1
    assert prov["checkpoint_step"] == sorted(set(prov["checkpoint_step"]))


def test_the_loop_state_goes_through_the_checkpoint(tmp_path, monkeypatch):
    path = write_scene(tmp_path)
    runner = Runner(load_scene(path), tmp_path / "out", quiet=True)
    runner.loop_state = {"window": [1.5, 2.5], "time_step": 0.05}
    with monkeypatch.context() as m:
        interrupt_after(m, runner, 10)
        with pytest.raises(Interrupted):
            runner.run()
    again = Runner(load_scene(path), tmp_path / "out", quiet=True, resume=True)
    with monkeypatch.context() as m:
        interrupt_after(m, again, 1)
        with pytest.raises(Interrupted):
            again.run()
    # (beside what the equilibration's rule keeps there itself)
    assert {k: again.loop_state[k] for k in ("window", "time_step")} == {"window": [1.5, 2.5], "time_step": 0.05}


def test_resume_is_suggested_only_where_it_works(tmp_path, monkeypatch, capsys):
    # finished: no --resume
    scene = write_scene(tmp_path, relax_steps=100, strain=0.1)
    Runner(load_scene(scene), tmp_path / "done", quiet=True).run()
    code, lines, _ = run_cli(capsys, "run", scene, "--out", tmp_path / "done", "--quiet")
    assert code == 2 and "--resume" not in lines[0] and "finished" in lines[0]
    # an output without its checkpoint (as a run killed before its first leaves it): no --resume either
    (tmp_path / "nock").mkdir()
    shutil.copy(tmp_path / "done" / "s.h5md", tmp_path / "nock" / "s.h5md")
    code, lines, _ = run_cli(capsys, "run", scene, "--out", tmp_path / "nock", "--quiet")
    assert code == 2 and "--resume" not in lines[0]
    code, lines, _ = run_cli(capsys, "run", scene, "--out", tmp_path / "nock", "--quiet", "--resume")
    assert code == 2 and "wrote no checkpoint" in lines[0] and "--overwrite" in lines[0]
    # a checkpoint part-way: --resume, with its step
    scene, out = interrupted_run(tmp_path / "part", monkeypatch)
    code, lines, _ = run_cli(capsys, "run", scene, "--out", out, "--quiet")
    assert code == 2 and "--resume to continue it (checkpoint at step" in lines[0]


# --- the blow-up guard in a run ---------------------------------------------------

def test_a_real_blow_up_exits_3_with_its_state_checkpointed(tmp_path, capsys):
    scene = write_scene(tmp_path, strain=2.0)  # at phi = 1.5 the shear's first steps move bubbles too far
    scene.write_text(scene.read_text().replace("gas_fraction = 0.9", "gas_fraction = 1.5"))
    out = tmp_path / "out"
    code, lines, err = run_cli(capsys, "run", scene, "--out", out, "--quiet")
    assert code == 3 and len(lines) == 1 and "blow-up at step" in lines[0] and "checkpointed" in lines[0], err
    state = checkpoint_state(out / "s.checkpoint.h5")
    with h5py.File(out / "s.h5md", "r") as f:
        events = read_provenance(f)["events"]
        steps = f["observables/strain/step"][()]
    assert events[-1]["kind"] == "blow-up" and events[-1]["step"] == int(state["steps_done"])
    assert steps[-1] <= state["steps_done"] and np.all(np.isfinite(state["positions"]))


@pytest.mark.parametrize("advance", [0, 3])
def test_a_blow_up_checkpoints_the_state_the_engine_kept(tmp_path, monkeypatch, capsys, reference, advance):
    """Simulation.step raising BlowUpError after ``advance`` good steps of its
    chunk: the runner counts them, flushes, checkpoints that state and exits
    3; the checkpoint resumes to the uninterrupted run (here the 'blow-up'
    is injected, so the resumed run goes through)."""
    scene = write_scene(tmp_path)
    out = tmp_path / "out"
    count = [0]
    real = Simulation.step

    def step(self, n=1, **kwargs):
        count[0] += 1
        if count[0] == 20:
            before = self.steps_done
            real(self, advance, **kwargs) if advance else None
            raise BlowUpError(step=before + advance + 1, system=0, bubble=5, cause="overlap", value=0.9, limit=0.75,
                              resumed_from=self.steps_done)
        return real(self, n, **kwargs)

    monkeypatch.setattr(Simulation, "step", step)
    code, lines, err = run_cli(capsys, "run", scene, "--out", out, "--quiet")
    monkeypatch.undo()
    assert code == 3 and len(lines) == 1 and "blow-up at step" in lines[0], err
    with h5py.File(out / "s.checkpoint.h5", "r") as f:
        stopped = int(f["state/steps_done"][()])
    with h5py.File(out / "s.h5md", "r") as f:
        assert read_provenance(f)["events"][-1]["kind"] == "blow-up"
        assert stopped in read_provenance(f)["checkpoint_step"]
        assert f["observables/strain/step"][-1] <= stopped
    assert cli_main(["run", str(scene), "--out", str(out), "--quiet", "--resume"]) == 0
    assert_same_run(out / "s.h5md", reference)


# --- provenance, stage boundaries, conventions -----------------------------------

def test_provenance_records_the_device_used_and_each_resume(tmp_path, monkeypatch):
    path = write_scene(tmp_path)
    path.write_text(path.read_text().replace('device = "cpu"', 'device = "auto"'))
    out = tmp_path / "out"
    runner = Runner(load_scene(path), out, quiet=True, device="cpu", argv=["warpfoam", "run", str(path),
                                                                           "--device", "cpu"])
    with monkeypatch.context() as m:
        interrupt_after(m, runner, 20)
        with pytest.raises(Interrupted):
            runner.run()
    Runner(load_scene(path), out, quiet=True, resume=True, device="cpu", argv=["warpfoam", "again"]).run()
    with h5py.File(out / "s.h5md", "r") as f:
        assert f["parameters/run"].attrs["device"] == "auto"  # the scene's
        prov = read_provenance(f)
        versions = dict(f["parameters/versions"].attrs)
    events = [e for e in prov["events"] if e["kind"] != "equilibrated"]  # how the relaxation ended: its own event
    kinds = [e["kind"] for e in events]
    assert kinds == ["start", "interrupted", "resume", "finished"]
    start, resume = events[0], events[2]
    assert start["device"] == resume["device"] == "cpu"  # the one used
    assert start["argv"] == ["warpfoam", "run", str(path), "--device", "cpu"] and resume["argv"] == ["warpfoam", "again"]
    assert start["time"].endswith("+00:00") and start["time"] <= resume["time"]
    assert start["host"] and start["step"] == 0 and resume["step"] > 0
    for key in ("warpfoam", "warp", "python", "numpy", "h5py", "hdf5"):
        assert start[key] and versions[key]
    assert len(prov["run_id"]) == 32 and len(prov["scene_sha256"]) == 64


@pytest.mark.parametrize("relax_only", [False, True])
def test_no_step_is_written_twice_at_a_stage_boundary(tmp_path, relax_only):
    # a tolerance the relaxation meets at its first check (step 50): its last
    # record and frame are the next stage's first
    path = write_scene(tmp_path, tolerance=5.0, trajectory_every=50)
    text = path.read_text()
    if relax_only:
        text = text[:text.rindex("[[protocol]]")]
    path.write_text(text)
    out = tmp_path / "out"
    Runner(load_scene(path), out, quiet=True).run()
    with h5py.File(out / "s.h5md", "r") as f:
        for name in element_lengths(f):
            steps = f[name]["step"][()]
            assert np.all(np.diff(steps) > 0), (name, steps)
        steps, segments = f["observables/segment/step"][()], f["observables/segment/value"][()]
    converged = steps[np.flatnonzero(segments == 0)[-1]] + 10
    if not relax_only:
        assert segments[list(steps).index(converged)] == 1  # the boundary state is the shear's first record


def test_files_say_which_stress_entry_shear_stress_holds(tmp_path, reference, capsys):
    with h5py.File(reference, "r") as f:
        a, b = shear_stress_entry(f)
        assert (a, b) == (1, 0)
        assert f["parameters/conventions"].attrs["shear_stress"] == "stress[1, 0]"
        for name in ("shear_stress", "viscosity"):
            assert f[f"observables/{name}"].attrs["entry"] == "stress[1, 0]"
            assert "traction tau[y,x]" in f[f"observables/{name}"].attrs["convention"]
        np.testing.assert_array_equal(f["observables/shear_stress/value"][()], f["observables/stress/value"][:, a, b])
    assert shear_stress_entry(str(reference)) == (1, 0)
    code = cli_main(["info", str(reference)])
    assert code == 0 and "shear_stress: stress[1, 0], traction tau[y,x]" in capsys.readouterr().out
    # a file of the layout written before the marker: tau[x,y], still read by info, plot and export
    old = tmp_path / "old.h5"
    shutil.copy(reference, old)
    with h5py.File(old, "r+") as f:
        for group in ("conventions", "provenance", "units"):
            del f[f"parameters/{group}"]
        for name in ("shear_stress", "viscosity"):
            for key in ("entry", "convention"):
                del f[f"observables/{name}"].attrs[key]

        def units_back(name, obj):
            if "reduced_unit" in obj.attrs:
                obj.attrs["unit"] = obj.attrs["reduced_unit"]
                del obj.attrs["reduced_unit"]

        f.visititems(units_back)
    assert shear_stress_entry(str(old)) == (0, 1)
    assert cli_main(["info", str(old)]) == 0
    out = capsys.readouterr().out
    assert "shear_stress: stress[0, 1], tau[x,y]" in out and "without parameters/conventions" in out
    assert cli_main(["plot", str(old), "-o", str(tmp_path / "old.png")]) == 0
    assert cli_main(["export", str(old), "--gsd", "-o", str(tmp_path / "old.gsd")]) == 0


def test_a_run_under_the_old_default_name_resumes_under_it(tmp_path, monkeypatch, reference):
    scene, out = interrupted_run(tmp_path, monkeypatch)
    (out / "s.h5md").rename(out / "s.h5")  # <name>.h5 was the default before .h5md
    Runner(load_scene(scene), out, quiet=True, resume=True).run()
    assert not (out / "s.h5md").exists()
    assert_same_run(out / "s.h5", reference)


def test_a_run_from_before_run_ids_resumes(tmp_path, monkeypatch, reference):
    """A checkpoint and file without run id, CRCs or checkpoint list (as
    written before them) resume, checked by their scene texts, to the
    uninterrupted run; the file gets a run id then."""
    scene, out = interrupted_run(tmp_path, monkeypatch)
    with h5py.File(out / "s.checkpoint.h5", "r+") as f:
        for key in ("run_id", "scene_sha256", "crc", "step", "format"):
            del f.attrs[key]
        f.attrs["scene_toml"] = f.attrs["scene_toml"].replace("checkpoint_every = 20", "checkpoint_every = 0")
    with h5py.File(out / "s.h5md", "r+") as f:
        del f["parameters/provenance"]
        text = f["parameters/scene_toml"][()].decode().replace("checkpoint_every = 20", "checkpoint_every = 0")
        del f["parameters/scene_toml"]
        f["parameters"].create_dataset("scene_toml", data=text, dtype=h5py.string_dtype())
    Runner(load_scene(scene), out, quiet=True, resume=True).run()
    assert_same_run(out / "s.h5md", reference)
    with h5py.File(out / "s.h5md", "r") as f:
        assert len(read_provenance(f)["run_id"]) == 32
