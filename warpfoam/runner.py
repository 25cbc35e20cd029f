"""Running a scene: protocol stages, H5MD output, checkpoints, progress, profile.

The protocol is expanded into *segments* (a relaxation, a warm-up at a shear
rate, a recorded stretch at a shear rate, …), each a number of steps. The run
advances in chunks that end at the next event — a record, a trajectory frame,
a convergence check, a checkpoint every ``checkpoint_every`` steps, the end of
the segment, or at most ``CHUNK_BUBBLE_STEPS / N`` steps — so that every chunk
ends on a fixed step whatever happened before. A checkpoint stores the
engine's exact state and the position in the segment list; a resumed run
continues from it along the same chunks and, on the CPU, reproduces the
uninterrupted run bit for bit. With ``checkpoint_every = "auto"`` (the
default) a checkpoint is written at the end of the first chunk that ends
``checkpoint_seconds`` (30 s) of wall time after the last one: at a chunk's
end, so on the same fixed grid of steps. (The adaptive integrator's steps
end where chunks end, adaptive.py: its runs and resumes follow the same
grid, but a numeric ``checkpoint_every`` moves the grid, and so its
trajectory within its tolerance.)

Output is buffered and written to the H5MD file at checkpoints, at the end and
every ``flush_seconds`` of wall time, each time in one crash-safe session
(:func:`warpfoam.h5md.edit`): a run killed at any moment, or stopped by a full
disk, leaves the file as of its last complete write.

A run holds an exclusive lock (``fcntl.flock`` on ``<name>.lock`` in the
output folder, holding the PID and host) from before it looks at any file to
its end; the kernel releases it when the process dies however it dies, so a
killed run never blocks its resume. A second writer is refused
(:class:`LockedError`).

Errors are :class:`RunError` s with a one-line message and an ``exit_code``
(:data:`EXIT_CODES`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import math
import os
import platform
import signal
import socket
import sys
import threading
import time
import uuid

import h5py
import numpy as np

from . import __version__
from .guard import BlowUpError
from .h5md import (H5MDWriter, JournalError, create, element_lengths, file_crc, read_parameters, read_provenance,
                   recover, trim)
from .observables import ObservableSet
from .protocols import Equilibration
from .profiling import Profiler, observation_costs
from .progress import Progress
from .scene import Scene, SceneError, engine_config, results_hash, scene_from_dict, scene_from_toml, system_spec
from .simulation import Simulation

#: exit codes of ``warpfoam run``
EXIT_CODES = {
    0: "done",
    2: "bad input: a scene, an argument, an N whose arrays do not fit in memory, files that do not belong "
       "together, outputs that exist without --overwrite or --resume",
    3: "blow-up: the guard stopped the run; its last good state is checkpointed",
    4: "the output cannot be written (disk full, folder not writable or vanished); "
       "the files are kept as of their last complete write",
    5: "the run is locked by another live process",
    130: "interrupted (Ctrl-C, SIGINT); the run is checkpointed and resumable",
    143: "terminated (SIGTERM); the run is checkpointed and resumable",
}

#: the longest chunk, in bubble-steps (a chunk ends where the host can
#: checkpoint, flush or notice Ctrl-C)
CHUNK_BUBBLE_STEPS = 1 << 24

#: lower bounds of the memory a bubble takes (bytes): on the host while the
#: systems are built (and, on the CPU, the engine's arrays: about 850 B a
#: bubble measured at N = 256000 in float64), and on a GPU
HOST_BYTES_PER_BUBBLE = {"cpu": 400, "cuda": 200}
DEVICE_BYTES_PER_BUBBLE = 300


class RunError(Exception):
    """A run that cannot start or go on; the message is one line for the user."""

    exit_code = 2


class OutputError(RunError):
    """The output cannot be written (a full disk, a folder not writable or gone)."""

    exit_code = 4


class LockedError(RunError):
    """Another live process holds the run's lock."""

    exit_code = 5


class BlownUp(RunError):
    """The blow-up guard stopped the run (``cause``: the :class:`BlowUpError`)."""

    exit_code = 3


class Interrupted(RunError):
    """SIGINT or SIGTERM: the run stopped at a chunk's end with a checkpoint."""

    def __init__(self, message, signum=signal.SIGINT):
        super().__init__(message)
        self.exit_code = 128 + int(signum)


@dataclasses.dataclass(frozen=True)
class Segment:
    stage: int
    label: str
    mode: str  # "relax" or "shear"
    shear_rate: float
    steps: int
    record: bool
    strain: float = 0.0
    tolerance: float = 0.0
    time_step: float = 0.0
    max_displacement: float = 0.0
    check_every: int = 0


def _shear_steps(strain, rate, dt):
    return int(math.ceil(strain / (abs(rate) * dt) - 1e-9))


def plan(scene: Scene) -> list[Segment]:
    """The protocol as a flat list of segments."""
    dt = scene.dynamics.dt
    out = []
    for k, stage in enumerate(scene.protocol):
        if stage.kind == "equilibrate":
            out.append(Segment(k, "equilibrate", "relax", 0.0, stage.max_steps, True, tolerance=stage.tolerance,
                               time_step=stage.time_step, max_displacement=stage.max_displacement,
                               check_every=stage.check_every))
            continue
        rates = (stage.shear_rate,) if stage.kind == "shear" else stage.shear_rates
        for rate in rates:
            if stage.warmup_strain > 0:
                out.append(Segment(k, f"{stage.kind} {rate:g} warm-up", "shear", rate,
                                   _shear_steps(stage.warmup_strain, rate, dt), False, strain=stage.warmup_strain))
            out.append(Segment(k, f"{stage.kind} {rate:g}", "shear", rate, _shear_steps(stage.strain, rate, dt),
                               True, strain=stage.strain))
    return out


def _next_multiple(value, every):
    return (value // every + 1) * every


def _first_line(err) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def _reason(err) -> str:
    if isinstance(err, OSError) and err.strerror:
        return err.strerror
    return _first_line(err)


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _available_host_memory() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


class RunLock:
    """An exclusive ``flock`` on ``path`` (created if missing, holding the
    holder's PID, host and start time; removed on release)."""

    def __init__(self, path):
        self.path = path
        self.fd = None

    def acquire(self):
        for _ in range(20):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise OutputError(f"{self.path}: cannot create the run's lock file: {_reason(err)}") from None
            try:
                import fcntl

                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 512, 0).decode(errors="replace").split()
                os.close(fd)
                info = dict(zip(holder[0::2], holder[1::2]))
                who = (f"process {info['pid']} on {info.get('host', '?')} (since {info.get('since', '?')})"
                       if "pid" in info else "another process")
                raise LockedError(f"{self.path}: the run is in use by {who}; wait for it to end or stop it")
            except OSError as err:
                os.close(fd)
                raise OutputError(f"{self.path}: cannot lock: {_reason(err)}") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # its holder removed it as we opened it: take the new one
                os.close(fd)
                continue
            with contextlib.suppress(OSError):  # the lock is the flock; its text only informs
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"pid {os.getpid()}\nhost {socket.gethostname()}\nsince {_utc_now()}\n".encode(), 0)
            self.fd = fd
            return self
        raise OutputError(f"{self.path}: cannot take the lock (it keeps being replaced)")

    def release(self):
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.remove(self.path)
        os.close(self.fd)
        self.fd = None


def drive_alone(loop):
    """Run a :meth:`Runner.loop` on the engine it builds; returns its result."""
    request = next(loop)
    while True:
        if request[0] == "attach":
            reply = request[1]
        else:
            _, sim, _, _, mode, steps, time_step, max_displacement = request
            try:
                if mode == "relax":
                    sim.relax(steps, time_step=time_step, max_displacement=max_displacement)
                else:
                    sim.step(steps)
            except BlowUpError as err:
                try:
                    request = loop.throw(err)
                except StopIteration as end:
                    return end.value
                continue
            reply = steps
        try:
            request = loop.send(reply)
        except StopIteration as end:
            return end.value


class Runner:
    """Runs one scene into ``out_dir``.

    Args:
        scene: a validated :class:`~warpfoam.scene.Scene`.
        out_dir: folder for ``<name>.h5md``, ``<name>.checkpoint.h5``,
            ``<name>.png`` and, while running, ``<name>.lock``; created if
            missing.
        device: overrides the scene's ``run.device``.
        overwrite: replace existing output files (otherwise they are an error).
        resume: continue from the checkpoint in ``out_dir``.
        quiet: no progress bar.
        profile: time the phases and print the breakdown at the end.
        flush_seconds: at most this long between writes of buffered output.
        checkpoint_seconds: with ``checkpoint_every = "auto"``, at most about
            this long (plus a chunk) between checkpoints.
        argv: the command line, for the file's provenance (default
            ``sys.argv``).
        handle_signals: turn SIGINT/SIGTERM into a checkpoint and
            :class:`Interrupted` at the next chunk's end (main thread only).

    The checks of the files, the lock and the run itself happen in
    :meth:`run`; errors are :class:`RunError` s.
    """

    def __init__(self, scene: Scene, out_dir, *, device=None, overwrite=False, resume=False, quiet=False,
                 profile=False, flush_seconds=5.0, checkpoint_seconds=30.0, stream=None, argv=None,
                 handle_signals=True):
        self.scene = scene
        self.out_dir = os.fspath(out_dir)
        self.device = device
        self.overwrite, self.resume, self.quiet, self.profile = overwrite, resume, quiet, profile
        self.flush_seconds = flush_seconds
        self.checkpoint_seconds = checkpoint_seconds
        self.stream = stream or sys.stderr
        self.argv = list(sys.argv if argv is None else argv)
        self.handle_signals = handle_signals
        stem = scene.output_stem()
        self.path = os.path.join(self.out_dir, scene.output_name())
        self.checkpoint_path = os.path.join(self.out_dir, stem + ".checkpoint.h5")
        self.plot_path = os.path.join(self.out_dir, stem + ".png")
        self.lock_path = os.path.join(self.out_dir, stem + ".lock")
        # where a batch says how far the run is between its checkpoints (batch.py)
        self.progress_path = os.path.join(self.out_dir, stem + ".progress.json")
        if resume and not scene.run.output and not os.path.exists(self.path):
            legacy = os.path.join(self.out_dir, stem + ".h5")  # the default name before .h5md
            if os.path.exists(legacy):
                self.path = legacy
        self.segments = plan(scene)
        self.sim = None  # the engine, once running (for inspection)
        self.stop_signal = None  # set by SIGINT/SIGTERM: stop at the next chunk's end
        self._writing = False
        self._abort_pending = False
        self._checkpoint_step = None  # step of the last checkpoint this process wrote or resumed from
        #: host-side state of the run loop that a resume needs to go on bit for
        #: bit (JSON-able; stored in every checkpoint, restored on resume)
        self.loop_state = {}

    # --- messages -------------------------------------------------------

    def resume_command(self) -> str:
        scene = self.scene.source if self.scene.source != "<scene>" else "SCENE"
        return f"warpfoam run {scene} --out {self.out_dir} --resume"

    def _checkpoint_status(self):
        """(step, finished) of the checkpoint on disk, or None."""
        try:
            with h5py.File(self.checkpoint_path, "r") as f:
                return int(f["state/steps_done"][()]), int(f.attrs["segment"]) >= len(self.segments)
        except Exception:
            return None

    def _resume_hint(self) -> str:
        status = self._checkpoint_status()
        if status is None or status[1]:
            return ""
        return f"; continue with: {self.resume_command()} (checkpoint at step {status[0]})"

    # --- checks ---------------------------------------------------------

    def _check_memory(self):
        from .device import resolve_device

        n = self.scene.system.n_bubbles
        try:
            device = resolve_device(engine_config(self.scene, self.device).device)
        except ValueError:
            return  # the engine names the problem
        kind = "cpu" if device.is_cpu else "cuda"
        need = n * HOST_BYTES_PER_BUBBLE[kind]
        have = _available_host_memory()
        where = f"{self.scene.source}: system.n_bubbles = {n}"
        if have is not None and need > have:
            raise RunError(f"{where}: its arrays need at least {need / 2**30:.3g} GiB of memory, "
                           f"{have / 2**30:.3g} GiB are available")
        if device.is_cuda:
            free = getattr(device, "free_memory", None)
            if free and n * DEVICE_BYTES_PER_BUBBLE > free:
                raise RunError(f"{where}: its arrays need at least {n * DEVICE_BYTES_PER_BUBBLE / 2**30:.3g} GiB "
                               f"on {device.alias}, {free / 2**30:.3g} GiB are free")

    def _check_files(self):
        if self.resume:
            if self.overwrite:
                raise RunError("--resume and --overwrite exclude each other")
            for p in (self.path, self.checkpoint_path):
                if not os.path.isfile(p):
                    extra = ""
                    if p == self.checkpoint_path and os.path.isfile(self.path):
                        extra = "; the run wrote no checkpoint: start it again with --overwrite"
                    raise RunError(f"{p}: cannot resume: file not found{extra}")
            return
        if self.overwrite:
            return
        for p in (self.path, self.checkpoint_path, self.plot_path):
            if os.path.exists(p):
                status = self._checkpoint_status()
                if status is not None and not status[1]:
                    more = f" or --resume to continue it (checkpoint at step {status[0]})"
                elif status is not None:
                    more = " (the run has finished)"
                else:
                    more = ""
                raise RunError(f"{p}: exists; pass --overwrite to replace it{more}")

    # --- checkpoints ----------------------------------------------------

    def _write_checkpoint(self, sim, segment, k, writer, meta):
        with create(self.checkpoint_path) as f:  # a temporary file, then an atomic rename
            state = f.create_group("state")
            for key, value in sim.checkpoint_state().items():
                state.create_dataset(key, data=value)
            f.attrs["segment"] = segment
            f.attrs["k"] = k
            f.attrs["scene_toml"] = self.scene.to_toml()
            f.attrs["loop_state"] = json.dumps(self.loop_state)
            f.attrs["lengths"] = json.dumps(writer.lengths())
            f.attrs["crc"] = json.dumps(writer.crc)
            f.attrs["step"] = sim.steps_done
            f.attrs["run_id"] = meta["run_id"]
            f.attrs["scene_sha256"] = meta["scene_sha256"]
            f.attrs["warpfoam"] = __version__
            f.attrs["format"] = 2
        self._checkpoint_step = sim.steps_done

    def _read_checkpoint(self):
        try:
            with h5py.File(self.checkpoint_path, "r") as f:
                state = {key: f["state"][key][()] for key in f["state"]}
                attrs = {key: (v.decode() if isinstance(v, bytes) else v) for key, v in f.attrs.items()}
            segment, k = int(attrs["segment"]), int(attrs["k"])
            lengths = json.loads(attrs["lengths"])
            saved = scene_from_toml(attrs["scene_toml"])
        except Exception as err:  # unreadable, not a checkpoint, damaged
            raise RunError(f"{self.checkpoint_path}: unreadable checkpoint ({_first_line(err)})") from None
        saved = dataclasses.replace(saved, source=self.scene.source)
        # how often it checkpoints changes no result (chunks end on a fixed grid
        # of steps, and on the CPU how the steps are chunked changes no bit):
        # the run goes on with the scene's setting (so that a run started with
        # checkpoint_every = 0, the old default, resumes under "auto")
        saved = dataclasses.replace(saved, record=dataclasses.replace(
            saved.record, checkpoint_every=self.scene.record.checkpoint_every))
        if self.scene.dynamics.skin == "auto" and saved == dataclasses.replace(
                self.scene, dynamics=dataclasses.replace(self.scene.dynamics, skin=saved.dynamics.skin)):
            # the skin changes only the speed: a run whose scene leaves it to
            # the engine goes on with the skin it started with (a number where
            # an older default resolved it so)
            self.scene = saved
        if saved != self.scene:
            raise RunError(f"{self.checkpoint_path}: was written by a different scene; "
                           f"resume with the scene that started it")
        step = int(attrs.get("step", state["steps_done"]))
        if step != int(state["steps_done"]):
            raise RunError(f"{self.checkpoint_path}: damaged (its step {step} is not its state's "
                           f"{int(state['steps_done'])})")
        meta = {"run_id": attrs.get("run_id"), "scene_sha256": attrs.get("scene_sha256"), "step": step,
                "crc": json.loads(attrs["crc"]) if "crc" in attrs else None, "scene_toml": attrs["scene_toml"],
                "loop_state": json.loads(attrs.get("loop_state", "{}"))}
        return state, segment, k, lengths, meta

    def _verify_output(self, lengths, meta):
        """Check, reading only, that the H5MD file is the one the checkpoint
        left: the same run and scene, the checkpoint's step recorded, at
        least the rows it covers and those rows unchanged. Returns their CRCs."""
        path, ckpt = self.path, self.checkpoint_path
        try:
            with h5py.File(path, "r") as f:
                prov = read_provenance(f)
                if meta["run_id"] is not None or prov.get("run_id") is not None:
                    if prov.get("run_id") != meta["run_id"]:
                        raise RunError(f"{path}: belongs to another run than {ckpt} (run id "
                                       f"{prov.get('run_id')} against {meta['run_id']}); nothing was changed")
                    if prov.get("scene_sha256") != meta["scene_sha256"]:
                        raise RunError(f"{path}: its scene hash differs from {ckpt}'s; nothing was changed")
                    if meta["step"] not in prov.get("checkpoint_step", []):
                        raise RunError(f"{path}: does not record the checkpoint at step {meta['step']} "
                                       f"({ckpt}): they do not belong together; nothing was changed")
                    try:  # the scene stored in parameters/, every attribute read back
                        stored = results_hash(scene_from_dict(read_parameters(f)))
                    except SceneError:
                        stored = None
                    if stored != meta["scene_sha256"]:
                        raise RunError(f"{path}: its parameters/ are not the scene of {ckpt} (the file was "
                                       f"changed or damaged); nothing was changed")
                else:  # files from before run ids: the scene texts must agree
                    text = f["parameters/scene_toml"][()]
                    text = text.decode() if isinstance(text, bytes) else str(text)
                    if text != meta["scene_toml"]:
                        raise RunError(f"{path}: was written by another scene than {ckpt}; nothing was changed")
                have = element_lengths(f)
                for name, n in lengths.items():
                    if have.get(name, -1) < n:
                        raise RunError(f"{path}: {name} has {max(have.get(name, 0), 0)} rows where {ckpt} "
                                       f"covers {n}: not the file the checkpoint left; nothing was changed")
                    if n and int(f[name]["step"][n - 1]) > meta["step"]:
                        raise RunError(f"{path}: {name} holds step {int(f[name]['step'][n - 1])} before the "
                                       f"checkpoint's step {meta['step']}; nothing was changed")
                crc = file_crc(f, lengths)
        except RunError:
            raise
        except Exception as err:  # HDF5 cannot read it: damaged or not HDF5
            raise RunError(f"{path}: unreadable output file ({_first_line(err)}); it cannot be resumed, "
                           f"nothing was changed") from None
        if meta["crc"] is not None:
            bad = sorted(key for key, value in meta["crc"].items() if crc.get(key) != value)
            if bad:
                raise RunError(f"{path}: {bad[0]} is not what {ckpt} recorded (the file was changed or damaged); "
                               f"nothing was changed")
        return crc

    # --- provenance -----------------------------------------------------

    def _event(self, kind, sim, **extra):
        import warp as wp

        record = {"kind": kind, "time": _utc_now(), "argv": self.argv, "host": socket.gethostname(),
                  "pid": os.getpid(), "device": str(sim.device), "device_name": str(sim.device.name),
                  "step": int(sim.steps_done), "warpfoam": __version__, "warp": str(wp.config.version),
                  "python": platform.python_version(), "numpy": np.__version__, "h5py": h5py.__version__,
                  "hdf5": h5py.version.hdf5_version}
        record.update(extra)
        return record

    # --- signals --------------------------------------------------------

    def _on_signal(self, signum, frame):
        if self.stop_signal is None:
            self.stop_signal = signum
            return
        if signum == signal.SIGINT:  # a second Ctrl-C: stop at once (after a write under way)
            if self._writing:
                self._abort_pending = True
            else:
                raise KeyboardInterrupt

    @contextlib.contextmanager
    def _signals(self):
        if not self.handle_signals or threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    @contextlib.contextmanager
    def _output(self, what, path, writer=None):
        """Around every write: signals wait, OSError becomes OutputError."""
        self._writing = True
        try:
            yield
        except OSError as err:
            held = ""
            if writer is not None:
                steps = [n for n in writer.lengths().values()]
                held = f"; {self.path} is kept as of its last complete write" if any(steps) else ""
            raise OutputError(f"{path}: cannot write {what}: {_reason(err)}{held}{self._resume_hint()}") from None
        finally:
            self._writing = False
            if self._abort_pending:
                self._abort_pending = False
                raise KeyboardInterrupt

    # --- the run --------------------------------------------------------

    def run(self):
        """Run (or resume) the scene; returns a dict with the paths, the
        steps, the bubble-steps and, when profiled, the profile table."""
        with self.session():
            return drive_alone(self.loop())

    @contextlib.contextmanager
    def session(self):
        """The checks, the output folder, the lock and the signal handlers
        around a run (:meth:`run`, or a batch of runs, ``batch.py``)."""
        self._check_memory()
        try:
            os.makedirs(self.out_dir, exist_ok=True)
        except OSError as err:
            raise OutputError(f"{self.out_dir}: cannot create the output folder: {_reason(err)}") from None
        if not os.path.isdir(self.out_dir):
            raise OutputError(f"{self.out_dir}: not a folder")
        lock = RunLock(self.lock_path).acquire()
        try:
            self._check_files()
            with self._signals():
                try:
                    yield self
                except MemoryError:
                    raise RunError(f"{self.scene.source}: system.n_bubbles = {self.scene.system.n_bubbles}: "
                                   f"out of memory") from None
        finally:
            lock.release()

    def _make_sim(self, build):
        try:
            return build()
        except MemoryError:
            raise RunError(f"{self.scene.source}: system.n_bubbles = {self.scene.system.n_bubbles}: its arrays "
                           f"do not fit in memory") from None
        except RuntimeError as err:
            if "alloc" in str(err).lower() or "memory" in str(err).lower():
                raise RunError(f"{self.scene.source}: system.n_bubbles = {self.scene.system.n_bubbles}: its "
                               f"arrays do not fit in memory ({_first_line(err)})") from None
            raise

    def loop(self):
        """The run as a generator of requests to its engine, driven by
        :func:`drive_alone` (one engine of its own) or by a batch
        (``batch.py``: one engine for several runs). It yields

        - ``("attach", sim)`` once, with the engine it built (one system, from
          the scene or the checkpoint), and goes on with the engine it is
          sent (the same, or a view of one system of a batch's engine);
        - ``("advance", sim, segment, k, mode, steps, time_step,
          max_displacement)`` for each chunk: ``mode`` "relax" or "shear", at
          most ``steps`` steps from step ``k`` of ``segment``. It is sent the
          number of steps made (1 to ``steps``; 0 only where a batch stops
          it), or thrown the engine's :class:`BlowUpError`.

        A chunk cut short ends where it ends: the records, frames and checks
        lie on the fixed grid of steps whatever the chunks (and on the CPU
        how the steps are chunked changes no bit). It returns :meth:`run`'s
        dict.
        """
        import warp as wp

        if self.resume:
            try:
                recover(self.path)  # a write cut short by a kill: back to the last complete one
            except JournalError as err:
                raise RunError(str(err)) from None
            except OSError as err:
                raise OutputError(f"{self.path}: cannot roll back an interrupted write: {_reason(err)}") from None
            state, seg_index, k, lengths, meta = self._read_checkpoint()  # may take the checkpoint's skin
        config = engine_config(self.scene, self.device)
        rec = self.scene.record
        if self.resume:
            if seg_index >= len(self.segments):
                raise RunError(f"{self.checkpoint_path}: this run has already finished")
            crc = self._verify_output(lengths, meta)  # before anything changes
            sim = self._make_sim(lambda: Simulation.from_checkpoint_state(state, config))
            if meta["run_id"] is None:  # a run from before run ids: it gets one now
                meta = dict(meta, run_id=uuid.uuid4().hex, scene_sha256=results_hash(self.scene))
            with self._output("the trimmed file", self.path):
                trim(self.path, lengths, checkpoint_step=meta["step"], event=self._event("resume", sim),
                     provenance={"run_id": meta["run_id"], "scene_sha256": meta["scene_sha256"]})
            writer = H5MDWriter.reopen(self.path, contact_numbers=rec.contact_numbers, crc=crc)
            self._checkpoint_step = meta["step"]
            self.loop_state = meta["loop_state"]
        else:
            sim = self._make_sim(lambda: Simulation.from_specs(system_spec(self.scene), config))
            seg_index, k = 0, 0
            meta = {"run_id": uuid.uuid4().hex, "scene_sha256": results_hash(self.scene)}
            with self._output("the output files", self.out_dir):
                for p in (self.path, self.checkpoint_path, self.plot_path, self.path + ".journal",
                          self.path + ".tmp", self.checkpoint_path + ".tmp", self.progress_path):
                    if os.path.lexists(p):
                        os.remove(p)
                start = self._event("start", sim)
                writer = H5MDWriter(
                    self.path, n_bubbles=sim.n_per_system, radii=sim.state()["radii"][0],
                    parameters=self.scene.to_dict(), scene_toml=self.scene.to_toml(),
                    versions={"warpfoam": __version__, "warp": wp.config.version,
                              "python": platform.python_version(), "numpy": np.__version__,
                              "h5py": h5py.__version__, "hdf5": h5py.version.hdf5_version},
                    engine=sim.plan.to_dict(),
                    position_dtype=np.float32 if self.scene.run.precision == "float32" else np.float64,
                    contact_numbers=rec.contact_numbers,
                    provenance={"run_id": meta["run_id"], "scene_sha256": meta["scene_sha256"],
                                "started": start["time"], "start": start})
        sim = yield ("attach", sim)
        self.sim = sim
        profiler = Profiler(sim.device) if self.profile else None
        sim.profiler = profiler
        progress = Progress(quiet=self.quiet, stream=self.stream)
        wanted = config.observables
        only_contacts = ObservableSet(stress=False, energy=False, contacts=False, max_force=False)
        records, frames = [], []
        last_flush = last_checkpoint = time.perf_counter()
        first_step = sim.steps_done
        planned = sum(s.steps for s in self.segments)
        every_steps = rec.checkpoint_every if rec.checkpoint_every != "auto" else 0
        auto_checkpoints = rec.checkpoint_every == "auto"
        chunk_cap = max(1, CHUNK_BUBBLE_STEPS // max(1, sim.n_total))
        evaluated_at = [None]  # the step at which the engine last evaluated the forces for the host
        # the last steps the file holds: a resumed run that starts where its
        # last records were taken (a checkpoint after a blow-up at a chunk's
        # start) takes them once
        written = {"records": -1, "frames": -1}
        if self.resume:
            with h5py.File(self.path, "r") as f:
                for name, n in element_lengths(f).items():
                    if n:
                        kind = "records" if name.startswith("observables/") else "frames"
                        written[kind] = max(written[kind], int(f[name]["step"][n - 1]))

        def output_phase():
            return profiler.phase("output") if profiler else contextlib.nullcontext()

        def take_record(segment_index):
            seg = self.segments[segment_index]
            obs = sim.observe(wanted)
            evaluated_at[0] = sim.steps_done
            record = {"step": sim.steps_done, "time": sim.time}
            for key, value in obs.items():
                if key != "time":
                    record[key] = value[0]
            record["shear_rate"] = sim.shear_rate_host[0]
            record["stage"] = np.int32(seg.stage)
            record["segment"] = np.int32(segment_index)
            if record["step"] <= written["records"]:
                return
            if records and records[-1]["step"] == record["step"]:
                # the same state where a stage ends early and the next begins:
                # one record, of the segment that starts there
                records[-1] = record
            else:
                records.append(record)

        def take_frame():
            if sim.steps_done <= written["frames"]:
                return
            with output_phase():
                if rec.contact_numbers and evaluated_at[0] != sim.steps_done:
                    sim.observe(only_contacts)  # n_i of this configuration, not of the step's last evaluation
                    evaluated_at[0] = sim.steps_done
                frame = {"step": sim.steps_done, "time": sim.time, "positions": sim.positions_engine().reshape(-1, 3),
                         "box_length": float(sim.box_length_host[0]), "offset": float(sim.offsets_host()[0])}
                if rec.contact_numbers:
                    frame["contact_number"] = sim.contact_numbers()[0]
                if frames and frames[-1]["step"] == frame["step"]:
                    frames[-1] = frame
                else:
                    frames.append(frame)

        def flush(checkpoint_step=None, event=None):
            nonlocal last_flush
            with output_phase(), self._output("the H5MD file", self.path, writer):
                if records or frames or checkpoint_step is not None or event is not None:
                    with writer:
                        writer.write_observables(records)
                        writer.write_frames(frames)
                        if checkpoint_step is not None:
                            writer.add_checkpoint(checkpoint_step)
                        if event is not None:
                            writer.add_event(event)
                    if records:
                        written["records"] = records[-1]["step"]
                    if frames:
                        written["frames"] = frames[-1]["step"]
                    records.clear()
                    frames.clear()
                last_flush = time.perf_counter()

        def checkpoint(segment_index, k_now, event=None):
            nonlocal last_checkpoint
            flush(checkpoint_step=sim.steps_done, event=event)
            with output_phase(), self._output("the checkpoint", self.checkpoint_path, writer):
                self._write_checkpoint(sim, segment_index, k_now, writer, meta)
            last_checkpoint = time.perf_counter()

        def report(segment_index, k_now, force):
            seg = self.segments[segment_index]
            done_steps = sim.steps_done - first_step
            unit, done, total = (("strain", k_now * abs(seg.shear_rate) * self.scene.dynamics.dt, seg.strain)
                                 if seg.mode == "shear" else ("step", k_now, seg.steps))
            progress.update(label=f"{segment_index + 1}/{len(self.segments)} {seg.label}", done=done, total=total,
                            unit=unit, fraction=min(1.0, done_steps / max(planned, 1)),
                            bubble_steps=done_steps * sim.n_total, force=force)

        rules = {}

        def relax_rule(segment_index):
            """The convergence rule of this relaxation segment (protocols.Equilibration),
            taken from the loop state where a resumed run left it."""
            if segment_index not in rules:
                seg = self.segments[segment_index]
                saved = self.loop_state.get("equilibration")
                if saved is not None and saved["segment"] == segment_index:
                    rules[segment_index] = Equilibration.from_state(saved["rule"])
                else:
                    rules[segment_index] = Equilibration(seg.tolerance, seg.time_step)
            return rules[segment_index]

        def equilibration_check(segment_index, k_now, final=False):
            """One window of the relaxation: the largest max|F| of its steps
            (reduced on the device) and of the state reached. Returns the
            rule's verdict ("converged", "limit_cycle") or None."""
            rule = relax_rule(segment_index)
            saved = self.loop_state.get("equilibration")
            if saved is not None and saved["segment"] == segment_index and saved.get("k") == k_now:
                return saved["status"]  # made before the checkpoint this run resumed from (a blow-up's)
            window = rule.window_of(sim, first=k_now == 0)  # nothing of this segment before its start
            status = rule.update(window)
            self.loop_state["equilibration"] = {"segment": segment_index, "k": k_now, "rule": rule.state(),
                                                "status": status, "window": float(window[0])}
            return status

        def equilibration_end(segment_index, k_now):
            """How the relaxation ended, in the file (a provenance event) and,
            unless at rest, on the stream."""
            seg = self.segments[segment_index]
            rule = relax_rule(segment_index)
            status = self.loop_state.get("equilibration", {}).get("status")
            if status is None:  # the budget ran out between checks: judge the last window
                status = equilibration_check(segment_index, k_now) or "max_steps"
            window = self.loop_state["equilibration"]["window"]
            if status == "limit_cycle":
                self.stream.write(f"\nwarning: equilibration (stage {seg.stage}) ended in a limit cycle after "
                                  f"{k_now} steps: max|F| = {window:.3g} over the last window >= tolerance "
                                  f"{seg.tolerance:g} (relaxation step halved to {rule.time_step:g}); the state is "
                                  f"not at rest (docs/engine.md, Equilibration)\n")
            elif status in ("max_steps", "non_finite"):
                self.stream.write(f"\nwarning: equilibration (stage {seg.stage}) stopped after {k_now} steps with "
                                  f"max|F| = {window:.3g} over the last window >= tolerance {seg.tolerance:g}\n")
            flush(event=self._event("equilibrated", sim, stage=int(seg.stage), status=status, steps=int(k_now),
                                    max_force=float(window), tolerance=float(seg.tolerance),
                                    time_step=float(rule.time_step)))
            self.loop_state.pop("equilibration", None)
            rules.pop(segment_index, None)

        def stop(segment_index, k_now, kind, **extra):
            """Checkpoint where the run stands (unless just done) and say so."""
            event = self._event(kind, sim, **extra)
            if self._checkpoint_step == sim.steps_done and not records and not frames:
                flush(event=event)
            else:
                checkpoint(segment_index, k_now, event=event)
            progress.close()

        try:
            while seg_index < len(self.segments):
                seg = self.segments[seg_index]
                sim.set_shear_rate(seg.shear_rate)
                end_segment = k >= seg.steps
                if not end_segment:
                    if seg.record and k % rec.every == 0:
                        take_record(seg_index)
                    if rec.trajectory_every and k % rec.trajectory_every == 0:
                        take_frame()
                    if seg.mode == "relax" and k % seg.check_every == 0:
                        if equilibration_check(seg_index, k) is not None:
                            end_segment = True
                if end_segment:
                    if seg.mode == "relax":
                        equilibration_end(seg_index, k)
                    planned -= seg.steps - k
                    report(seg_index, k, force=True)
                    seg_index, k = seg_index + 1, 0
                    continue
                bounds = [seg.steps, _next_multiple(k, chunk_cap)]
                if seg.record:
                    bounds.append(_next_multiple(k, rec.every))
                if rec.trajectory_every:
                    bounds.append(_next_multiple(k, rec.trajectory_every))
                if seg.mode == "relax":
                    bounds.append(_next_multiple(k, seg.check_every))
                if every_steps:
                    bounds.append(k + _next_multiple(sim.steps_done, every_steps) - sim.steps_done)
                chunk = min(bounds) - k
                steps_before = sim.steps_done
                time_step = relax_rule(seg_index).time_step if seg.mode == "relax" else 0.0
                try:
                    done = yield ("advance", sim, seg_index, k, seg.mode, chunk, time_step, seg.max_displacement)
                except BlowUpError as err:
                    # the engine kept the last good state, sim.steps_done - steps_before steps into the chunk
                    k += sim.steps_done - steps_before
                    stop(seg_index, k, "blow-up", message=str(err), cause=err.cause)
                    raise BlownUp(f"{err}; that state is checkpointed in {self.checkpoint_path}") from err
                k += done
                now = time.perf_counter()
                if not done:
                    pass  # a batch stopping this run: nothing new to write
                elif every_steps and sim.steps_done % every_steps == 0:
                    checkpoint(seg_index, k)
                elif auto_checkpoints and now - last_checkpoint >= self.checkpoint_seconds:
                    checkpoint(seg_index, k)
                elif now - last_flush > self.flush_seconds:
                    flush()
                if self.stop_signal is not None:
                    signum = self.stop_signal
                    stop(seg_index, k, "interrupted", signal=signal.Signals(signum).name)
                    what = "interrupted" if signum == signal.SIGINT else "terminated"
                    raise Interrupted(f"{what} at step {sim.steps_done}; continue with: {self.resume_command()}",
                                      signum)
                report(seg_index, k, force=False)
            progress.close()
            # the final state, recorded once; its configuration is kept as a frame
            # even without a trajectory (one copy, which the checkpoint needs anyway)
            take_record(len(self.segments) - 1)
            take_frame()
            checkpoint(len(self.segments), 0, event=self._event("finished", sim))
        finally:
            progress.close()
        result = {"path": self.path, "checkpoint": self.checkpoint_path, "steps": sim.steps_done,
                  "bubble_steps": (sim.steps_done - first_step) * sim.n_total}
        if self.scene.run.plot:
            from .plot import plot_file

            partial = os.path.join(self.out_dir, "." + os.path.basename(self.plot_path) + ".partial.png")
            try:
                with output_phase():
                    plot_file(self.path, partial)
                    os.replace(partial, self.plot_path)
            except OSError as err:
                with contextlib.suppress(OSError):
                    os.remove(partial)
                raise OutputError(f"{self.plot_path}: cannot write the plot: {_reason(err)}; the run has finished "
                                  f"({self.path}); draw it later with: warpfoam plot {self.path}") from None
            result["plot"] = self.plot_path
        if profiler is not None:
            result["profile"] = (profiler.table(result["bubble_steps"]) + "\n\n"
                                 + observation_costs(sim, config.observables))
        return result
