"""Running a scene: protocol stages, H5MD output, checkpoints, progress, profile.

The protocol is expanded into *segments* (a relaxation, a warm-up at a shear
rate, a recorded stretch at a shear rate, …), each a number of steps. The run
advances in chunks that end at the next event — a record, a trajectory frame,
a convergence check, a checkpoint or the end of the segment — so that every
event falls on a fixed step whatever happened before. A checkpoint stores the
engine's exact state and the position in the segment list; a resumed run
continues from it along the same chunks and, on the CPU, reproduces the
uninterrupted run bit for bit.

Output is buffered and written to the H5MD file at checkpoints, at the end and
every ``flush_seconds`` of wall time; the file is opened only for those writes
and closed in between, so a run killed while computing leaves a consistent
file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import time

import h5py
import numpy as np

from . import __version__
from .h5md import H5MDWriter, trim
from .observables import ObservableSet
from .profiling import Profiler
from .progress import Progress
from .scene import Scene, engine_config, scene_from_toml, system_spec
from .simulation import Simulation


class RunError(Exception):
    """A run that cannot start; the message is one line for the user."""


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


class Runner:
    """Runs one scene into ``out_dir``.

    Args:
        scene: a validated :class:`~warpfoam.scene.Scene`.
        out_dir: folder for ``<name>.h5``, ``<name>.checkpoint.h5`` and
            ``<name>.png``; created if missing.
        device: overrides the scene's ``run.device``.
        overwrite: replace existing output files (otherwise they are an error).
        resume: continue from the checkpoint in ``out_dir``.
        quiet: no progress bar.
        profile: time the phases and print the breakdown at the end.
        flush_seconds: at most this long between writes of buffered output.
    """

    def __init__(self, scene: Scene, out_dir, *, device=None, overwrite=False, resume=False, quiet=False,
                 profile=False, flush_seconds=5.0, stream=None):
        self.scene = scene
        self.out_dir = os.fspath(out_dir)
        self.device = device
        self.overwrite, self.resume, self.quiet, self.profile = overwrite, resume, quiet, profile
        self.flush_seconds = flush_seconds
        self.stream = stream or sys.stderr
        name = scene.output_name()
        stem = name[:-3]
        self.path = os.path.join(self.out_dir, name)
        self.checkpoint_path = os.path.join(self.out_dir, stem + ".checkpoint.h5")
        self.plot_path = os.path.join(self.out_dir, stem + ".png")
        self.segments = plan(scene)
        self.sim = None  # the engine, once running (for inspection)
        self._check_files()

    def _check_files(self):
        if self.resume:
            for p in (self.path, self.checkpoint_path):
                if not os.path.isfile(p):
                    raise RunError(f"{p}: cannot resume: file not found")
            if self.overwrite:
                raise RunError("--resume and --overwrite exclude each other")
            return
        if self.overwrite:
            return
        for p in (self.path, self.checkpoint_path, self.plot_path):
            if os.path.exists(p):
                raise RunError(f"{p}: exists; pass --overwrite to replace it or --resume to continue it")

    # --- checkpoints ----------------------------------------------------

    def _write_checkpoint(self, sim, segment, k, lengths):
        tmp = self.checkpoint_path + ".tmp"
        with h5py.File(tmp, "w") as f:
            state = f.create_group("state")
            for key, value in sim.checkpoint_state().items():
                state.create_dataset(key, data=value)
            f.attrs["segment"] = segment
            f.attrs["k"] = k
            f.attrs["scene_toml"] = self.scene.to_toml()
            f.attrs["lengths"] = json.dumps(lengths)
            f.attrs["warpfoam"] = __version__
        os.replace(tmp, self.checkpoint_path)  # atomic: the old one stays valid until now

    def _read_checkpoint(self):
        try:
            with h5py.File(self.checkpoint_path, "r") as f:
                state = {key: f["state"][key][()] for key in f["state"]}
                attrs = dict(f.attrs)
        except OSError as err:
            raise RunError(f"{self.checkpoint_path}: unreadable checkpoint ({err})") from None
        saved = scene_from_toml(attrs["scene_toml"])
        if self.scene.dynamics.skin == "auto" and saved == dataclasses.replace(
                self.scene, dynamics=dataclasses.replace(self.scene.dynamics, skin=saved.dynamics.skin)):
            # the skin changes only the speed: a run whose scene leaves it to
            # the engine goes on with the skin it started with (a number where
            # an older default resolved it so)
            self.scene = saved
        if saved != self.scene:
            raise RunError(f"{self.checkpoint_path}: was written by a different scene; "
                           f"resume with the scene that started it")
        return state, int(attrs["segment"]), int(attrs["k"]), json.loads(attrs["lengths"])

    # --- the run --------------------------------------------------------

    def run(self):
        import warp as wp

        os.makedirs(self.out_dir, exist_ok=True)
        if self.resume:
            state, seg_index, k, lengths = self._read_checkpoint()  # may take the checkpoint's skin
        config = engine_config(self.scene, self.device)
        rec = self.scene.record
        if self.resume:
            if seg_index >= len(self.segments):
                raise RunError(f"{self.checkpoint_path}: this run has already finished")
            try:
                trim(self.path, lengths)
            except OSError as err:
                raise RunError(f"{self.path}: unreadable output file ({err})") from None
            sim = Simulation.from_checkpoint_state(state, config)
            writer = H5MDWriter.reopen(self.path, contact_numbers=rec.contact_numbers)
        else:
            sim = Simulation.from_specs(system_spec(self.scene), config)
            seg_index, k = 0, 0
            for p in (self.path, self.checkpoint_path, self.plot_path):
                if os.path.exists(p):
                    os.remove(p)
            writer = H5MDWriter(
                self.path, n_bubbles=sim.n_per_system, radii=sim.state()["radii"][0],
                parameters=self.scene.to_dict(), scene_toml=self.scene.to_toml(),
                versions={"warpfoam": __version__, "warp": wp.config.version}, engine={"skin": sim.skin},
                position_dtype=np.float32 if self.scene.run.precision == "float32" else np.float64,
                contact_numbers=rec.contact_numbers)
        self.sim = sim
        profiler = Profiler(sim.device) if self.profile else None
        sim.profiler = profiler
        progress = Progress(quiet=self.quiet, stream=self.stream)
        wanted = config.observables
        only_force = ObservableSet(stress=False, energy=False, contacts=False, max_force=True)
        records, frames = [], []
        last_flush = time.perf_counter()
        first_step = sim.steps_done
        planned = sum(s.steps for s in self.segments)

        def output_phase():
            return profiler.phase("output") if profiler else contextlib.nullcontext()

        def take_record(segment_index):
            seg = self.segments[segment_index]
            obs = sim.observe(wanted)
            record = {"step": sim.steps_done, "time": sim.time}
            for key, value in obs.items():
                if key != "time":
                    record[key] = value[0]
            record["shear_rate"] = sim.shear_rate_host[0]
            record["stage"] = np.int32(seg.stage)
            record["segment"] = np.int32(segment_index)
            records.append(record)

        def take_frame():
            with output_phase():
                frame = {"step": sim.steps_done, "time": sim.time, "positions": sim.positions_engine().reshape(-1, 3),
                         "box_length": float(sim.box_length_host[0]), "offset": float(sim.offset64.numpy()[0])}
                if rec.contact_numbers:
                    frame["contact_number"] = sim.contact_numbers()[0]
                frames.append(frame)

        def flush():
            nonlocal last_flush
            with output_phase():
                if records or frames:
                    with writer:
                        writer.write_observables(records)
                        writer.write_frames(frames)
                    records.clear()
                    frames.clear()
                last_flush = time.perf_counter()

        def checkpoint(segment_index, k_now):
            flush()
            with output_phase():
                self._write_checkpoint(sim, segment_index, k_now, writer.lengths())

        def report(segment_index, k_now, force):
            seg = self.segments[segment_index]
            done_steps = sim.steps_done - first_step
            unit, done, total = (("strain", k_now * abs(seg.shear_rate) * self.scene.dynamics.dt, seg.strain)
                                 if seg.mode == "shear" else ("step", k_now, seg.steps))
            progress.update(label=f"{segment_index + 1}/{len(self.segments)} {seg.label}", done=done, total=total,
                            unit=unit, fraction=min(1.0, done_steps / max(planned, 1)),
                            bubble_steps=done_steps * sim.n_total, force=force)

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
                    if sim.observe(only_force)["max_force"][0] < seg.tolerance:
                        end_segment = True
            if end_segment:
                if seg.mode == "relax" and k >= seg.steps:
                    max_force = sim.observe(only_force)["max_force"][0]
                    if max_force >= seg.tolerance:
                        self.stream.write(f"\nwarning: equilibration stopped after {seg.steps} steps with "
                                          f"max|F| = {max_force:.3g} >= tolerance {seg.tolerance:g}\n")
                planned -= seg.steps - k
                report(seg_index, k, force=True)
                seg_index, k = seg_index + 1, 0
                continue
            bounds = [seg.steps]
            if seg.record:
                bounds.append(_next_multiple(k, rec.every))
            if rec.trajectory_every:
                bounds.append(_next_multiple(k, rec.trajectory_every))
            if seg.mode == "relax":
                bounds.append(_next_multiple(k, seg.check_every))
            if rec.checkpoint_every:
                bounds.append(k + _next_multiple(sim.steps_done, rec.checkpoint_every) - sim.steps_done)
            chunk = min(bounds) - k
            if seg.mode == "relax":
                sim.relax(chunk, time_step=seg.time_step, max_displacement=seg.max_displacement)
            else:
                sim.step(chunk)
            k += chunk
            if rec.checkpoint_every and sim.steps_done % rec.checkpoint_every == 0:
                checkpoint(seg_index, k)
            elif time.perf_counter() - last_flush > self.flush_seconds:
                flush()
            report(seg_index, k, force=False)
        progress.close()
        # the final state, recorded once; its configuration is kept as a frame
        # even without a trajectory (one copy, which the checkpoint needs anyway)
        take_record(len(self.segments) - 1)
        take_frame()
        checkpoint(len(self.segments), 0)
        result = {"path": self.path, "checkpoint": self.checkpoint_path, "steps": sim.steps_done,
                  "bubble_steps": (sim.steps_done - first_step) * sim.n_total}
        if self.scene.run.plot:
            from .plot import plot_file

            with output_phase():
                plot_file(self.path, self.plot_path)
            result["plot"] = self.plot_path
        if profiler is not None:
            result["profile"] = profiler.table(result["bubble_steps"])
        return result

