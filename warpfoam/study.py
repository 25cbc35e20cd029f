"""Studies: a grid of runs (gas fractions × shear rates × distributions ×
seeds × N) as one unit of work.

A study file (TOML, reference in docs/studies.md) names a base scene, the
axes to vary and the rules that make low rates affordable (the strain, the
warm-up, Δt and the record interval as functions of the shear rate).
:func:`load_study` reads it, :func:`expand` makes each combination an
ordinary, validated scene whose id is the start of its
:func:`~warpfoam.scene.results_hash`, and :func:`run_study` runs the runs
that are not finished, each into ``<study>/runs/<id>/`` (``scene.toml``,
``run.h5md``, ``run.checkpoint.h5``, ``run.log``), through an
:class:`Executor`: :class:`ProcessExecutor` (one worker process per core,
the default) or :class:`DaskExecutor` (a ``dask.distributed`` cluster). The
driver alone writes ``<study>/index.json``; the state of every run is
derived from its files (a finished checkpoint is "done", a checkpoint whose
run blew up is "failed", anything else is resumed or started) whenever the
driver starts, so that a study killed at any moment goes on where its files
are. :func:`collect_study` gathers the steady-state averages into
``results.csv``/``results.h5`` and fits the Bingham form (``bingham.csv``);
:func:`plot_study` draws the flow curves, the viscosities and τ0(φ).
"""

from __future__ import annotations

import abc
import collections
import contextlib
import copy
import dataclasses
import datetime
import hashlib
import itertools
import json
import math
import os
import re
import signal
import socket
import sys
import threading
import time

from .eta import (PACE_WINDOW, RunWork, batch_seconds, eta_seconds, recent_pace, relax_fraction,
                  run_order)
from .progress import read_progress
from .scene import (NOT_IN_RESULTS, STAGES, DynamicsSection, Scene, SceneError, load_scene, results_hash,
                    scene_from_dict, stability_warnings)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: files of a run inside ``<study>/runs/<id>/``
SCENE_FILE = "scene.toml"
RUN_FILE = "run.h5md"
CHECKPOINT_FILE = "run.checkpoint.h5"
PROGRESS_FILE = "run.progress.json"  # a batch's word on where a run stands between checkpoints
LOG_FILE = "run.log"
FAILURE_FILE = "failure.json"
INDEX_FILE = "index.json"
STUDY_COPY = "study.toml"
STUDY_LOCK = "study.lock"
INDEX_FORMAT = 1
#: characters of the results hash that name a run
ID_LENGTH = 12
STATES = ("pending", "running", "done", "failed")

#: the scene's sections other than the protocol, and their dataclasses (read from Scene itself)
SECTION_CLASSES = {f.name: type(getattr(Scene(), f.name)) for f in dataclasses.fields(Scene)
                   if f.name not in ("protocol", "source")}
#: keys a study sets itself, never an axis
RESERVED_KEYS = {"run.output": "the study names every run's files itself"}
RATE_FIELDS = ("shear_rate", "shear_rates")
SEED_KEYS = ("system.seed",)


class StudyError(SceneError):
    """A study that cannot be expanded or run; ``str()`` is one line."""


# --- the study file ---------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class RateRule:
    """A value by shear rate: the value of the band with the smallest
    threshold above |γ̇| (``below``: (threshold, value) pairs), else
    ``default`` (None: the scene's own value)."""

    default: float | None
    below: tuple[tuple[float, float], ...] = ()

    def value(self, rate):
        r = abs(rate)
        for threshold, value in sorted(self.below):
            if r < threshold:
                return value
        return self.default

    def as_dict(self):
        return {"default": self.default, "below": [list(b) for b in self.below]}


@dataclasses.dataclass(frozen=True)
class DtRule:
    """Δt = min(max, strain_per_step / |γ̇|max) for the run's fastest rate."""

    max: float
    strain_per_step: float

    def value(self, fastest):
        if not fastest:
            return self.max
        dt = min(self.max, self.strain_per_step / fastest)
        while fastest * dt > self.strain_per_step:  # never past the rule by a rounding
            dt = math.nextafter(dt, 0.0)
        return dt

    def as_dict(self):
        return {"max": self.max, "strain_per_step": self.strain_per_step}


@dataclasses.dataclass(frozen=True)
class RecordRule:
    """record.every = max(min_every, round(strain_per_record / (|γ̇|max Δt)))."""

    strain_per_record: float
    min_every: int = 1

    def value(self, fastest, dt):
        if not fastest:
            return None
        return max(self.min_every, int(round(self.strain_per_record / (fastest * dt))))

    def as_dict(self):
        return {"strain_per_record": self.strain_per_record, "min_every": self.min_every}


@dataclasses.dataclass(frozen=True)
class CollectSettings:
    transient_strain: float = 1.0
    fit_rates: tuple[float, float] = (0.0, 0.1)

    def as_dict(self):
        return {"transient_strain": self.transient_strain, "fit_rates": list(self.fit_rates)}


@dataclasses.dataclass(frozen=True)
class Study:
    name: str
    source: str
    base: dict
    axes: tuple  # ((key, (values, ...)), ...)
    strain: RateRule | None = None
    warmup_strain: RateRule | None = None
    dt: DtRule | None = None
    record: RecordRule | None = None
    collect: CollectSettings = CollectSettings()
    text: str = ""

    def rules(self) -> dict:
        return {name: (None if rule is None else rule.as_dict())
                for name, rule in (("strain", self.strain), ("warmup_strain", self.warmup_strain),
                                   ("dt", self.dt), ("record", self.record))}


class _Table:
    """Reads one table of the study file, each key checked as it is taken."""

    def __init__(self, source, prefix, table):
        self.source, self.prefix = source, prefix
        if not isinstance(table, dict):
            raise StudyError(source, prefix, f"must be a table, got {table!r}")
        self.table, self.used = table, set()

    def fail(self, name, problem):
        raise StudyError(self.source, f"{self.prefix}.{name}" if name else self.prefix, problem)

    def number(self, name, default, *, low=0.0, low_open=True, required=False):
        self.used.add(name)
        if name not in self.table:
            if required:
                self.fail(name, "missing")
            return default
        value = self.table[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(name, f"must be a finite number, got {value!r}")
        if value < low or (low_open and value == low):
            self.fail(name, f"must be {'>' if low_open else '>='} {low:g}, got {value!r}")
        return float(value)

    def string(self, name, default):
        self.used.add(name)
        value = self.table.get(name, default)
        if not isinstance(value, str):
            self.fail(name, f"must be a string, got {value!r}")
        return value

    def done(self):
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            self.fail(unknown[0], f"unknown key; allowed here: {', '.join(sorted(self.used))}")


def _rate_rule(source, prefix, table, *, low_open):
    t = _Table(source, prefix, table)
    default = t.number("default", None, low_open=low_open)
    t.used.add("below")
    below = t.table.get("below", [])
    pairs = []
    if not isinstance(below, list):
        t.fail("below", f"must be a list of [rate, value] pairs, got {below!r}")
    for pair in below:
        ok = (isinstance(pair, list) and len(pair) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in pair))
        if not ok or pair[0] <= 0 or pair[1] < 0 or (low_open and pair[1] == 0):
            t.fail("below", f"must be a list of [rate > 0, value {'> 0' if low_open else '>= 0'}] pairs, got {pair!r}")
        pairs.append((float(pair[0]), float(pair[1])))
    t.done()
    if default is None and not pairs:
        t.fail("", "give a default, a list below = [[rate, value], ...], or both")
    return RateRule(default, tuple(sorted(pairs)))


def _deep_merge(base, over):
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _flatten_axes(table, prefix=""):
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from _flatten_axes(value, name + ".")
        else:
            yield name, value


_AXIS_KEY = re.compile(r"^(?:(" + "|".join(SECTION_CLASSES) + r")|protocol(?:\[(\d+)\])?)\.([A-Za-z_]\w*)$")


def _parse_axis_key(source, key, base):
    """(section, stage index or None, field) of an axis key, checked against
    the base scene; a one-line StudyError naming the key otherwise."""
    where = f"axes.{key}"
    m = _AXIS_KEY.match(key)
    if not m:
        raise StudyError(source, where, f"unknown key: an axis is section.key ({', '.join(SECTION_CLASSES)}) "
                                        "or protocol.key / protocol[i].key")
    section, index, field = m.group(1), m.group(2), m.group(3)
    if key in RESERVED_KEYS:
        raise StudyError(source, where, f"cannot be an axis: {RESERVED_KEYS[key]}")
    if section is not None:
        fields = [f.name for f in dataclasses.fields(SECTION_CLASSES[section])]
        if field not in fields:
            raise StudyError(source, where, f"unknown key; keys of [{section}]: {', '.join(fields)}")
        if field in NOT_IN_RESULTS.get(section, ()):
            raise StudyError(source, where, "changes no result (it is not part of a run's identity): "
                                            "set it in the base scene, not as an axis")
        return section, None, field
    stages = base.get("protocol")
    if not isinstance(stages, list) or not stages:
        raise StudyError(source, where, "the base scene has no [[protocol]] stage")
    if field == "kind":
        raise StudyError(source, where, "a stage's kind cannot be an axis (write one study per protocol)")

    def stage_fields(stage):
        cls = STAGES.get(stage.get("kind")) if isinstance(stage, dict) else None
        return [] if cls is None else [f.name for f in dataclasses.fields(cls) if f.name != "kind"]

    if index is not None:
        i = int(index)
        if i >= len(stages):
            raise StudyError(source, where, f"the base scene has {len(stages)} stages (protocol[0] to "
                                            f"protocol[{len(stages) - 1}])")
        if field not in stage_fields(stages[i]):
            raise StudyError(source, where, f"unknown key for a {stages[i].get('kind')!r} stage; its keys: "
                                            f"{', '.join(stage_fields(stages[i]))}")
        return "protocol", i, field
    if not any(field in stage_fields(s) for s in stages):
        kinds = sorted({s.get("kind") for s in stages if isinstance(s, dict)}, key=str)
        raise StudyError(source, where, f"no stage of the base scene ({', '.join(map(str, kinds))}) has this key")
    return "protocol", None, field


def _axis_values(source, key, value):
    where = f"axes.{key}"
    if isinstance(value, str):
        m = re.fullmatch(r"\s*(-?\d+)\s*\.\.\s*(-?\d+)\s*", value)
        if not m:
            raise StudyError(source, where, f"a string axis is an integer range 'a..b' (both included), got {value!r}")
        a, b = int(m.group(1)), int(m.group(2))
        if b < a:
            raise StudyError(source, where, f"empty range {value!r}")
        return tuple(range(a, b + 1))
    if not isinstance(value, list) or not value:
        raise StudyError(source, where, f"must be a non-empty list of values or a range 'a..b', got {value!r}")
    canon = [json.dumps(v, sort_keys=True) for v in value]
    if len(set(canon)) != len(canon):
        raise StudyError(source, where, f"gives a value twice: {value!r}")
    return tuple(value)


def study_from_dict(data: dict, source: str = "<study>", base_dir: str = ".", text: str = "") -> Study:
    """Validate plain data (as read from TOML) into a :class:`Study`: the
    axes are checked against the base scene and every run it expands to is
    validated as a scene (:func:`expand`)."""
    allowed = ("study", "base", "axes", "collect")
    if not isinstance(data, dict):
        raise StudyError(source, "<top>", "must be a table")
    for key in data:
        if key not in allowed:
            raise StudyError(source, key, f"unknown section; allowed: {', '.join(allowed)}")
    s = _Table(source, "study", data.get("study", {}))
    default_name = os.path.splitext(os.path.basename(source))[0] if source != "<study>" else "study"
    name = s.string("name", default_name)
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name):
        s.fail("name", f"must be a folder name (letters, digits, '.', '_', '-'), got {name!r}")
    base_file = s.string("base", "")
    rules = {}
    for key, low_open in (("strain", True), ("warmup_strain", False)):
        s.used.add(key)
        if key in s.table:
            rules[key] = _rate_rule(source, f"study.{key}", s.table[key], low_open=low_open)
    s.used.add("dt")
    if "dt" in s.table:
        t = _Table(source, "study.dt", s.table["dt"])
        rules["dt"] = DtRule(t.number("max", None, required=True), t.number("strain_per_step", None, required=True))
        t.done()
    s.used.add("record")
    if "record" in s.table:
        t = _Table(source, "study.record", s.table["record"])
        spr = t.number("strain_per_record", None, required=True)
        t.used.add("min_every")
        min_every = t.table.get("min_every", 1)
        if isinstance(min_every, bool) or not isinstance(min_every, int) or min_every < 1:
            t.fail("min_every", f"must be an integer >= 1, got {min_every!r}")
        rules["record"] = RecordRule(spr, min_every)
        t.done()
    s.done()

    base = {}
    if base_file:
        path = base_file if os.path.isabs(base_file) else os.path.join(base_dir, base_file)
        try:
            base = scene_dict_of_file(path)
        except SceneError as err:
            raise StudyError(source, "study.base", str(err)) from None
    inline = data.get("base", {})
    if not isinstance(inline, dict):
        raise StudyError(source, "base", "must be a table (the base scene's sections)")
    base = _deep_merge(base, inline)
    if not base:
        raise StudyError(source, "base", "no base scene: give study.base = \"scene.toml\" or [base.*] tables")
    try:
        scene_from_dict(base, source=f"{source}: base")
    except SceneError as err:
        raise StudyError(source, "base", f"{err.key}: {err.problem}") from None

    axes_table = data.get("axes", {})
    if not isinstance(axes_table, dict):
        raise StudyError(source, "axes", "must be a table of key = [values]")
    axes = []
    for key, value in _flatten_axes(axes_table):
        _parse_axis_key(source, key, base)
        axes.append((key, _axis_values(source, key, value)))
    fields = {key: _parse_axis_key(source, key, base)[2] for key, _ in axes}
    for rule, field, what in (("strain", "strain", "the strain rule (study.strain)"),
                              ("warmup_strain", "warmup_strain", "the warm-up rule (study.warmup_strain)")):
        clash = [k for k, f in fields.items() if f == field and k.startswith("protocol")]
        if rule in rules and clash:
            raise StudyError(source, f"axes.{clash[0]}", f"is set by {what}; drop one of them")
    if "dt" in rules and "dynamics.dt" in fields:
        raise StudyError(source, "axes.dynamics.dt", "is set by the Δt rule (study.dt); drop one of them")
    if "record" in rules and "record.every" in fields:
        raise StudyError(source, "axes.record.every", "is set by the record rule (study.record); drop one of them")

    c = _Table(source, "collect", data.get("collect", {}))
    transient = c.number("transient_strain", 1.0, low_open=False)
    c.used.add("fit_rates")
    fit = c.table.get("fit_rates", [0.0, 0.1])
    if (not isinstance(fit, list) or len(fit) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in fit)
            or fit[0] < 0 or fit[1] <= fit[0]):
        c.fail("fit_rates", f"must be [low, high] with 0 <= low < high (|γ̇|τ_d), got {fit!r}")
    c.done()
    study = Study(name=name, source=source, base=base, axes=tuple(axes), collect=CollectSettings(
        transient_strain=transient, fit_rates=(float(fit[0]), float(fit[1]))), text=text, **rules)
    expand(study)  # every run valid, no run twice
    return study


def scene_dict_of_file(path) -> dict:
    """A scene file's plain data (validated as a scene)."""
    load_scene(path)  # one-line errors for a missing, binary or invalid file
    with open(path, "rb") as f:
        return tomllib.loads(f.read().decode("utf-8"))


def load_study(path) -> Study:
    """Read and validate a study file."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise StudyError(path, "<file>", "is a folder, not a study file")
    if not os.path.isfile(path):
        raise StudyError(path, "<file>", "no such file")
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise StudyError(path, "<file>", f"cannot be read as UTF-8 text: {err}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise StudyError(path, "<toml>", f"not valid TOML: {str(err).splitlines()[0]}") from None
    return study_from_dict(data, source=path, base_dir=os.path.dirname(os.path.abspath(path)), text=text)


# --- expansion --------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class RunSpec:
    run_id: str
    axes: dict
    scene: object  # warpfoam.scene.Scene
    scene_toml: str
    planned_steps: int
    derived: dict  # what the rules set: strain, warmup_strain, dt, every

    @property
    def planned_bubble_steps(self) -> int:
        return self.planned_steps * self.scene.system.n_bubbles

    @property
    def folder(self) -> str:
        return os.path.join("runs", self.run_id)

    def label(self) -> str:
        return axes_label(self.axes)


def axes_label(axes: dict) -> str:
    return ", ".join(f"{k}={json.dumps(v)}" for k, v in axes.items()) or "(no axes)"


def _stage_rates(stage) -> list:
    kind = stage.get("kind")
    if kind == "shear":
        rates = [stage.get("shear_rate", STAGES["shear"].shear_rate)]
    elif kind == "flow_curve":
        rates = stage.get("shear_rates", list(STAGES["flow_curve"].shear_rates))
        rates = rates if isinstance(rates, list) else []
    else:
        return []
    return [r for r in rates if isinstance(r, (int, float)) and not isinstance(r, bool) and r != 0]


def _apply_rules(data: dict, study: Study) -> dict:
    """Set what the study's rules set in one run's scene data; returns what they set."""
    derived = {}
    stages = [s for s in data.get("protocol", []) if isinstance(s, dict)]
    for name, rule in (("strain", study.strain), ("warmup_strain", study.warmup_strain)):
        if rule is None:
            continue
        for stage in stages:
            values = [rule.value(r) for r in _stage_rates(stage)]
            values = [v for v in values if v is not None]
            if values:
                stage[name] = max(values)  # a flow curve: every rate gets at least its rule's value
                derived.setdefault(name, []).append(stage[name])
    rates = [abs(r) for stage in stages for r in _stage_rates(stage)]
    fastest = max(rates) if rates else 0.0
    dynamics = data.setdefault("dynamics", {})
    if study.dt is not None:
        dynamics["dt"] = study.dt.value(fastest)
        derived["dt"] = dynamics["dt"]
    if study.record is not None:
        accuracy = (data.get("run") or {}).get("accuracy")
        if "dt" in dynamics or not accuracy:
            dt = dynamics.get("dt", DynamicsSection.dt)
        else:  # the scene's preset will give Δt for its fastest rate (scene._with_preset)
            from .presets import ACCURACY, preset

            dt = preset(accuracy).dt(fastest) if accuracy in ACCURACY else DynamicsSection.dt
        every = study.record.value(fastest, dt) if isinstance(dt, (int, float)) and dt > 0 else None
        if every is not None:
            record = data.setdefault("record", {})
            record["every"] = every
            derived["every"] = every
            ckpt = record.get("checkpoint_every", "auto")
            if ckpt not in ("auto", 0) and isinstance(ckpt, int) and ckpt % every:
                raise StudyError(study.source, "study.record",
                                 f"sets record.every = {every} for a run whose base has record.checkpoint_every = "
                                 f"{ckpt}, not a multiple of it: use checkpoint_every = \"auto\" in the base")
    return derived


def _set_axis(data, source, key, value, base):
    section, index, field = _parse_axis_key(source, key, base)
    value = copy.deepcopy(value)
    if section != "protocol":
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            raise StudyError(source, f"base.{section}", "must be a table")
        table[field] = value
        return
    stages = data["protocol"]
    targets = [stages[index]] if index is not None else stages
    for stage in targets:
        cls = STAGES.get(stage.get("kind")) if isinstance(stage, dict) else None
        if cls is not None and field in [f.name for f in dataclasses.fields(cls)]:
            stage[field] = value


def expand(study: Study) -> list[RunSpec]:
    """Every combination of the axes (the last axis varying fastest) as a
    validated scene; a StudyError names the first that is not valid."""
    from .runner import plan

    keys = [key for key, _ in study.axes]
    runs, seen = [], {}
    for combo in itertools.product(*[values for _, values in study.axes]):
        axes = dict(zip(keys, combo))
        data = copy.deepcopy(study.base)
        for key, value in axes.items():
            _set_axis(data, study.source, key, value, study.base)
        derived = _apply_rules(data, study)
        data.setdefault("run", {})
        if not isinstance(data["run"], dict):
            raise StudyError(study.source, "base.run", "must be a table")
        data["run"]["output"] = RUN_FILE
        label = axes_label(axes)
        try:
            scene = scene_from_dict(data, source=f"{study.source} [{label}]")
        except SceneError as err:
            raise StudyError(study.source, f"axes ({label})", f"{err.key}: {err.problem}") from None
        run_id = results_hash(scene)[:ID_LENGTH]
        if run_id in seen:
            raise StudyError(study.source, "axes", f"({label}) and ({seen[run_id]}) are the same run")
        seen[run_id] = label
        runs.append(RunSpec(run_id=run_id, axes=axes, scene=scene, scene_toml=scene.to_toml(),
                            planned_steps=sum(seg.steps for seg in plan(scene)), derived=derived))
    return runs


def study_warnings(study: Study, runs=None) -> list[str]:
    """The stability warnings of the expanded scenes, one line each (run id first)."""
    out = []
    for run in runs if runs is not None else expand(study):
        for line in stability_warnings(run.scene):
            out.append(f"run {run.run_id} ({run.label()}): {line.split('] ', 1)[-1]}")
    return out


# --- the state of a run, from its files -----------------------------------------

def run_state(run_dir, scene) -> dict:
    """What a run's files say: ``state`` (pending, done, failed), ``reason``,
    ``exit_code``, ``steps`` (of the checkpoint on disk) and ``resumable``.

    "done": the checkpoint says the run finished (its segment is past the
    plan's last, which is what makes the runner refuse to resume it: "this
    run has already finished"). "failed": the run blew up (the last event of
    its file's provenance), or the driver recorded a failure in
    ``failure.json`` for this very scene. Anything else is pending: resumed
    from its checkpoint, or started afresh.
    """
    import h5py

    from .runner import plan

    sha = results_hash(scene)
    checkpoint = os.path.join(run_dir, CHECKPOINT_FILE)
    output = os.path.join(run_dir, RUN_FILE)
    out = {"state": "pending", "reason": None, "exit_code": None, "steps": 0, "resumable": False}
    if os.path.exists(checkpoint):
        try:
            with h5py.File(checkpoint, "r") as f:
                segment, step = int(f.attrs["segment"]), int(f.attrs["step"])
                theirs = f.attrs.get("scene_sha256")
            theirs = theirs.decode() if isinstance(theirs, bytes) else theirs
        except Exception as err:  # noqa: BLE001 - any unreadable checkpoint
            out.update(reason=f"unreadable checkpoint ({type(err).__name__}); the run will say why")
            out["resumable"] = True
            return _failure_file(run_dir, sha, out)
        out["steps"] = step
        if theirs is not None and theirs != sha:
            out.update(state="failed", exit_code=2, reason=f"{checkpoint}: belongs to another scene")
            return out
        if segment >= len(plan(scene)):
            out.update(state="done", reason=None)
            return out
        out["resumable"] = True
        last = _last_event(output)
        if last is not None and last.get("kind") == "blow-up":
            out.update(state="failed", exit_code=3, resumable=False,
                       reason=f"blow-up: {last.get('message', 'the guard stopped the run')}")
            return out
        out["reason"] = f"interrupted at step {step}; resumes from its checkpoint"
    elif os.path.exists(output):
        finished = _finished_output(output, sha)
        if finished is not None:  # its checkpoint deleted (or not copied): the file says it finished
            out.update(state="done", reason=None, steps=finished)
            return out
        out["reason"] = "started, no checkpoint yet; starts again"
    return _failure_file(run_dir, sha, out)


def _finished_output(path, sha):
    """The step at which the H5MD file at ``path`` says its run finished, if
    it is the file of the scene with results hash ``sha`` and its last event
    is "finished"; else None. A finished run's checkpoint is redundant (the
    file holds every record), so a study whose checkpoints were deleted to
    save space, or copied without them, is still done."""
    prov = _provenance(path)
    events = prov.get("events") or []
    if prov.get("scene_sha256") != sha or not events or events[-1].get("kind") != "finished":
        return None
    return int(events[-1].get("step", 0))


def _failure_file(run_dir, sha, out):
    try:
        with open(os.path.join(run_dir, FAILURE_FILE)) as f:
            failure = json.load(f)
    except (OSError, ValueError):
        return out
    if failure.get("scene_sha256") == sha:
        out.update(state="failed", reason=failure.get("reason"), exit_code=failure.get("exit_code"))
    return out


def _provenance(path) -> dict:
    """The provenance of the H5MD file at ``path`` ({} where it is missing or unreadable: the runner judges it)."""
    import h5py

    from .h5md import read_provenance

    if not os.path.exists(path):
        return {}
    try:
        with h5py.File(path, "r") as f:
            return read_provenance(f)
    except Exception:  # noqa: BLE001 - unreadable: the runner will judge it
        return {}


def _last_event(path):
    events = _provenance(path).get("events", [])
    return events[-1] if events else None


def checkpoint_progress(run_dir):
    """(step, segment, k) of the checkpoint on disk, or None (cheap: three
    attributes; the checkpoint is replaced by a rename, never rewritten)."""
    import h5py

    try:
        with h5py.File(os.path.join(run_dir, CHECKPOINT_FILE), "r") as f:
            return int(f.attrs["step"]), int(f.attrs["segment"]), int(f.attrs["k"])
    except Exception:  # noqa: BLE001 - absent or being replaced
        return None


# --- one run: the task ------------------------------------------------------------

#: set in the worker processes of :class:`ProcessExecutor`
_IN_POOL_WORKER = False


def run_task(run_dir: str, device: str | None = None, fresh: bool = False, lock_poll: float = 2.0) -> dict:
    """Run (or resume, or recognise as finished) the run in ``run_dir``.

    Idempotent: a finished run returns "done" at once; an interrupted one
    resumes from its checkpoint; one started without a checkpoint starts
    again; ``fresh`` starts it again whatever is there (unless finished).
    A run locked by another live process is waited for (polling), then
    judged again. Never raises for a run that fails: returns a small dict,
    ``state`` ("done", "failed", "pending" when interrupted), ``reason``,
    ``exit_code``, ``steps``, ``bubble_steps`` (this attempt), ``wall_s``,
    ``host``, ``pid``. Top level, so that Dask and worker processes can
    import it.
    """
    t0 = time.perf_counter()
    base = {"host": socket.gethostname(), "pid": os.getpid()}

    def result(state, **extra):
        out = dict(base, state=state, reason=None, exit_code=None, steps=None, bubble_steps=0,
                   wall_s=time.perf_counter() - t0)
        out.update(extra)
        return out

    try:
        import warp as wp

        wp.config.quiet = True
        from .runner import Interrupted, LockedError
    except Exception as err:  # noqa: BLE001 - a worker without a working warpfoam
        return result("failed", exit_code=1, reason=f"cannot import warpfoam here: {type(err).__name__}: {err}")
    try:
        scene = load_scene(os.path.join(run_dir, SCENE_FILE))
    except SceneError as err:
        return result("failed", exit_code=2, reason=str(err))
    while True:
        status = run_state(run_dir, scene)
        if status["state"] == "done":
            return result("done", steps=status["steps"], already=True)
        try:
            with open(os.path.join(run_dir, LOG_FILE), "a") as log:
                runner = _runner_for(run_dir, scene, status, device, fresh, log, base)
                done = runner.run()
            return result("done", steps=done["steps"], bubble_steps=done["bubble_steps"])
        except LockedError:
            time.sleep(lock_poll)  # another live process runs it: wait, then look again
            continue
        except Interrupted as err:
            if _IN_POOL_WORKER and err.exit_code == 128 + signal.SIGTERM:
                os._exit(err.exit_code)  # checkpointed; the pool (or its driver) is going away
            return result("pending", exit_code=err.exit_code, reason=_one_line(err))
        except Exception as err:  # noqa: BLE001 - one run's failure must not stop the study
            return result("failed", **_failure_of(err, run_dir))


def _runner_for(run_dir, scene, status, device, fresh, log, base, handle_signals=True, **timing):
    """The Runner that resumes, restarts or starts the run in ``run_dir``,
    after a line in its log."""
    from .runner import Runner

    resume = status["resumable"] and not fresh
    overwrite = not resume and any(os.path.lexists(os.path.join(run_dir, name))
                                   for name in (RUN_FILE, CHECKPOINT_FILE, "run.png"))
    log.write(f"--- {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')} "
              f"{'resume' if resume else 'start'} on {base['host']} pid {base['pid']}\n")
    log.flush()
    return Runner(scene, run_dir, device=device, resume=resume, overwrite=overwrite, quiet=True, stream=log,
                  argv=["warpfoam", "study", "run_task", run_dir], handle_signals=handle_signals, **timing)


def _failure_of(err, run_dir) -> dict:
    """``exit_code`` and ``reason`` of a run that raised ``err``."""
    from .runner import RunError

    if isinstance(err, RunError):
        return {"exit_code": err.exit_code, "reason": _one_line(err)}
    if isinstance(err, (ValueError, MemoryError)):  # a set-up the engine refuses
        return {"exit_code": 2, "reason": _one_line(err) or type(err).__name__}
    if isinstance(err, OSError):
        return {"exit_code": 4, "reason": f"{getattr(err, 'filename', '') or run_dir}: "
                                          f"{err.strerror or _one_line(err)}"}
    return {"exit_code": 1, "reason": f"{type(err).__name__}: {_one_line(err)}"}


def run_batch_task(run_dirs: list[str], device: str | None = None, fresh=None, lock_poll: float = 2.0,
                   batch_by: str = "mixed") -> list[dict]:
    """Run the runs in ``run_dirs`` as one batch (``batch.py``: one engine
    for all, each run's files its own); returns :func:`run_task`'s dict for
    each, in order. Finished runs are recognised as such, interrupted ones
    resume from their checkpoints; runs that cannot share the engine of the
    first (another N or set-up under ``batch_by``), and runs locked by
    another process, are run after the batch by :func:`run_task`. Each run's
    ``wall_s`` is the batch's wall time (its runs advance together, as runs
    on several workers do), ``batch_size`` how many runs it held."""
    t0 = time.perf_counter()
    base = {"host": socket.gethostname(), "pid": os.getpid()}
    fresh = list(fresh) if fresh is not None else [False] * len(run_dirs)
    out = [None] * len(run_dirs)

    def result(state, **extra):
        entry = dict(base, state=state, reason=None, exit_code=None, steps=None, bubble_steps=0, wall_s=0.0)
        entry.update(extra)
        return entry

    try:
        import warp as wp

        wp.config.quiet = True
        from .batch import Batch, batch_key
        from .runner import Interrupted, LockedError
    except Exception as err:  # noqa: BLE001 - a worker without a working warpfoam
        return [result("failed", exit_code=1, reason=f"cannot import warpfoam here: {type(err).__name__}: {err}")
                for _ in run_dirs]
    members, alone, key = [], [], None
    # every run of a batch writes its file (~50 ms for a run's buffered
    # records) and its checkpoint at about the same chunk: at most this often,
    # so that the writes of B runs take no more than a few per cent of the time
    writes = dict(flush_seconds=max(5.0, BATCH_WRITE_SECONDS * len(run_dirs)),
                  checkpoint_seconds=max(30.0, BATCH_WRITE_SECONDS * len(run_dirs)))
    with contextlib.ExitStack() as logs:
        for i, run_dir in enumerate(run_dirs):
            try:
                scene = load_scene(os.path.join(run_dir, SCENE_FILE))
            except SceneError as err:
                out[i] = result("failed", exit_code=2, reason=str(err))
                continue
            status = run_state(run_dir, scene)
            if status["state"] == "done":
                out[i] = result("done", steps=status["steps"], already=True)
                continue
            mine = batch_key(scene, batch_by)
            if key is not None and mine != key:
                alone.append(i)
                continue
            key = mine
            try:
                log = logs.enter_context(open(os.path.join(run_dir, LOG_FILE), "a"))
                members.append((i, _runner_for(run_dir, scene, status, device, fresh[i], log, base,
                                               handle_signals=False, **writes)))
            except Exception as err:  # noqa: BLE001
                out[i] = result("failed", **_failure_of(err, run_dir))
        outcomes = []
        if members:
            try:
                outcomes = Batch([r for _, r in members]).run()
            except Exception as err:  # noqa: BLE001 - the batch as a whole could not run
                outcomes = [(None, err)] * len(members)
    wall = time.perf_counter() - t0
    terminated = False
    # each run's share of the batch's time, by its bubble-steps (for the ETA: a queued run of the same kind
    # costs what this one cost within its batch, not the whole batch's wall)
    work = [done.get("bubble_steps", 0) if err is None else 0 for done, err in outcomes]
    total = sum(work)
    for (i, runner), (done, err), mine in zip(members, outcomes, work):
        timing = {"wall_s": wall, "batch_size": len(members),
                  "cost_s": wall * mine / total if total > 0 else wall / max(1, len(members))}
        if err is None:
            out[i] = result("done", steps=done["steps"], bubble_steps=done["bubble_steps"], **timing)
        elif isinstance(err, LockedError):
            alone.append(i)
        elif isinstance(err, Interrupted):
            terminated |= err.exit_code == 128 + signal.SIGTERM
            out[i] = result("pending", exit_code=err.exit_code, reason=_one_line(err), **timing)
        else:
            out[i] = result("failed", **_failure_of(err, run_dirs[i]), **timing)
    if terminated and _IN_POOL_WORKER:
        os._exit(128 + signal.SIGTERM)  # checkpointed; the pool (or its driver) is going away
    for i in sorted(alone):
        out[i] = run_task(run_dirs[i], device, fresh[i], lock_poll)
    return out


def _one_line(text) -> str:
    lines = str(text).strip().splitlines()
    return lines[0] if lines else ""


# --- executors ----------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class RunTask:
    run_id: str
    run_dir: str  # absolute
    planned_bubble_steps: int
    n_bubbles: int
    device: str | None = None
    fresh: bool = False
    batch_key: str | None = None  # runs with the same key can share one engine (batch.py)


class Executor(abc.ABC):
    """Runs a study's runs. The driver hands it every run to do at once
    (:meth:`submit`, longest first) and takes the results as they come
    (:meth:`poll`); the executor decides where and how, so that one that
    packs runs of the same N into batches on a GPU fits the same slot.

    A result is :func:`run_task`'s dict; an executor adds none of its own
    states. ``slots`` is how many runs it advances at once (for the ETA).
    """

    description = "executor"
    slots = 1

    @abc.abstractmethod
    def submit(self, tasks: list[RunTask]) -> None:
        """Queue these runs (in this order of preference)."""

    @abc.abstractmethod
    def poll(self, timeout: float) -> list[tuple[RunTask, dict]]:
        """The results that came in, waiting at most ``timeout`` seconds for one."""

    def running(self) -> set[str]:
        """Ids of the runs under way now (as far as the executor knows)."""
        return set()

    def outstanding(self) -> int:
        """Runs submitted whose result has not been returned by :meth:`poll`."""
        return 0

    def interrupt(self) -> None:
        """Drop queued runs and ask the runs under way to checkpoint and stop."""

    def kill(self) -> None:
        """Stop everything at once (the files stay as of their last write)."""
        self.close()

    def close(self) -> None:
        """Release the workers."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _watch_parent(parent_pid, grace):
    while True:
        time.sleep(0.2)
        if os.getppid() != parent_pid:
            os.kill(os.getpid(), signal.SIGTERM)  # a run checkpoints at its chunk's end and exits
            time.sleep(grace)
            os._exit(143)


def _worker_main(conn, parent_pid, grace):
    """A worker process of :class:`ProcessExecutor`: runs tasks sent over ``conn``."""
    global _IN_POOL_WORKER
    _IN_POOL_WORKER = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the runs (the runner's handler), not the idle loop
    threading.Thread(target=_watch_parent, args=(parent_pid, grace), daemon=True).start()
    try:
        conn.send({"ready": os.getpid()})
    except (BrokenPipeError, OSError):
        return
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        out = run_batch_task(**message) if "run_dirs" in message else run_task(**message)
        try:
            conn.send(out)
        except (BrokenPipeError, OSError):
            return


class _Worker:
    def __init__(self, ctx, grace):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, os.getpid(), grace), daemon=True,
                                name="warpfoam-study-worker")
        self.proc.start()
        child.close()
        self.task = None  # the tasks it runs (a list: one run, or a batch)
        self.ready = False  # it said so: it started (a worker that dies before cannot run anything)


#: "auto" batch size on a GPU: runs of up to this many bubbles in all in one
#: engine (N = 256: 512 systems, the batch of the benchmark's throughput
#: target, docs/PERFORMANCE.md), and only runs of N <= BATCH_MAX_N (larger
#: systems fill a GPU alone)
BATCH_AUTO_BUBBLES = 1 << 17
BATCH_MAX_N = 2048


def _check_batch(batch, batch_by) -> int:
    from .batch import BATCH_BY

    if batch_by not in BATCH_BY:
        raise StudyError("--batch-by", "value", f"must be one of {', '.join(BATCH_BY)}, got {batch_by!r}")
    if batch is None:
        return 1
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise StudyError("--batch", "value", f"must be an integer >= 1 (1: no batches), got {batch!r}")
    return batch


#: seconds between the writes of a batch's runs, per run in the batch (see
#: run_batch_task): a kill loses at most about this much of the batch's work
BATCH_WRITE_SECONDS = 1.0
#: runs of a batch under --batch auto on a GPU (then at most BATCH_AUTO_BUBBLES bubbles)
BATCH_AUTO = 512


def resolve_batch(setting, runs, device=None) -> int:
    """The batch size for ``--batch`` (``"auto"``, ``"off"`` or a number):
    "auto" is BATCH_AUTO where the runs run on a GPU (``device``, else the
    first run's ``run.device``), else 1 (one run a worker)."""
    text = str(setting).strip().lower()
    if text == "off":
        return 1
    if text != "auto":
        try:
            value = int(text)
        except ValueError:
            value = 0
        if value < 1:
            raise StudyError("--batch", "value", f"must be auto, off or an integer >= 1, got {setting!r}")
        return value
    if not runs:
        return 1
    from .device import resolve_device

    try:
        target = resolve_device(device or runs[0].scene.run.device)
    except (ValueError, RuntimeError):
        return 1  # the runs will say what is wrong with the device
    return BATCH_AUTO if target.is_cuda else 1


def batch_limit(n_bubbles: int, batch: int) -> int:
    """How many runs of N bubbles one batch takes under the setting ``batch``
    (the most runs; batches hold at most BATCH_AUTO_BUBBLES bubbles)."""
    if n_bubbles > BATCH_MAX_N:
        return 1
    return max(1, min(batch, BATCH_AUTO_BUBBLES // max(1, n_bubbles)))


def _take_batch(queue, batch) -> list:
    """The next task of ``queue`` and, up to ``batch`` in all, the queued
    tasks that can share its engine (the same ``batch_key``), in queue order."""
    first = queue.popleft()
    limit = batch_limit(first.n_bubbles, batch) if first.batch_key else 1
    if limit <= 1:
        return [first]
    taken, kept = [first], collections.deque()
    while queue and len(taken) < limit:
        task = queue.popleft()
        (taken if task.batch_key == first.batch_key else kept).append(task)
    queue.extendleft(reversed(kept))
    return taken


def with_batch_keys(tasks, batch_by) -> list:
    """``tasks`` with their ``batch_key`` under ``batch_by`` (from each run's scene)."""
    from .batch import batch_key

    out = []
    for task in tasks:
        try:
            key = batch_key(load_scene(os.path.join(task.run_dir, SCENE_FILE)), batch_by)
        except SceneError:
            key = None  # runs alone, and says why
        out.append(dataclasses.replace(task, batch_key=key))
    return out


class ProcessExecutor(Executor):
    """One worker process per slot on this machine (``spawn``ed, each running
    one run at a time; by default as many as there are cores), or, with
    ``batch`` > 1, each running batches of up to ``batch`` runs that can share
    an engine (``batch.py``; under ``batch_by``, "rate" or "mixed"): the
    default on a GPU, one worker. A worker
    that dies (killed, out of memory) loses only its run's work since that
    run's last checkpoint: the run is queued again and resumes, up to
    ``max_deaths`` deaths a run, after which it is reported failed.

    Workers die with the driver: a worker whose parent is gone stops its run
    at the next chunk's end with a checkpoint (SIGTERM to itself) and exits.
    """

    def __init__(self, workers: int | None = None, *, max_deaths: int = 3, grace: float = 120.0,
                 batch: int | None = None, batch_by: str = "mixed"):
        import multiprocessing

        self.workers = max(1, int(workers or os.cpu_count() or 1))
        self.batch = _check_batch(batch, batch_by)
        self.batch_by = batch_by
        # runs advanced at once (the ETA's): a batch's runs advance together
        self.slots = self.workers * self.batch
        self.description = f"{self.workers} worker process{'es' if self.workers != 1 else ''} on this machine"
        if self.batch > 1:
            self.description += f", batches of up to {self.batch} runs ({batch_by})"
        self._ctx = multiprocessing.get_context("spawn")
        self._grace = grace
        self._max_deaths = max_deaths
        self._queue = collections.deque()
        self._workers: list[_Worker] = []
        self._deaths = collections.Counter()
        self._stopping = False
        self._startup_failures = 0

    def submit(self, tasks):
        self._queue.extend(with_batch_keys(tasks, self.batch_by) if self.batch > 1 else tasks)
        self._dispatch()

    def _dispatch(self):
        while self._queue and not self._stopping:
            idle = next((w for w in self._workers if w.task is None and w.proc.is_alive()), None)
            if idle is None:
                self._workers = [w for w in self._workers if w.proc.is_alive() or w.task is not None]
                if len(self._workers) >= self.workers:
                    return
                idle = _Worker(self._ctx, self._grace)
                self._workers.append(idle)
            tasks = _take_batch(self._queue, self.batch)
            if len(tasks) == 1:
                message = {"run_dir": tasks[0].run_dir, "device": tasks[0].device, "fresh": tasks[0].fresh}
            else:
                message = {"run_dirs": [t.run_dir for t in tasks], "device": tasks[0].device,
                           "fresh": [t.fresh for t in tasks], "batch_by": self.batch_by}
            try:
                idle.conn.send(message)
            except (BrokenPipeError, OSError):
                self._queue.extendleft(reversed(tasks))
                idle.proc.join(timeout=1)
                self._workers.remove(idle)
                continue
            idle.task = tasks

    def poll(self, timeout):
        from multiprocessing.connection import wait

        busy = [w for w in self._workers if w.task is not None]
        if not busy:
            if not self._queue:
                return []
            self._dispatch()
            busy = [w for w in self._workers if w.task is not None]
        ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=timeout)
        out = []
        for w in busy:
            if w.conn not in ready and w.proc.sentinel not in ready:
                continue
            message = None
            while message is None and w.conn.poll():
                try:
                    received = w.conn.recv()
                except (EOFError, OSError):
                    break
                if isinstance(received, dict) and "ready" in received and "state" not in received:
                    w.ready, self._startup_failures = True, 0
                    continue
                message = received
            if message is not None:
                tasks, w.task = w.task, None
                out.extend(zip(tasks, message if isinstance(message, list) else [message]))
                continue
            if w.proc.is_alive():
                continue  # only its start was said
            # the worker died with its runs under way (or before it started)
            tasks, w.task = w.task, None
            w.proc.join(timeout=5)
            code = w.proc.exitcode
            self._workers.remove(w)
            how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit status {code}"
            if not w.ready:
                self._queue.extendleft(reversed(tasks))  # they never ran: no death of the runs'
                self._startup_failures += 1
                if self._startup_failures >= 3:
                    self._stopping = True
                    raise StudyError("--workers", "start", f"the worker processes die as they start ({how}; "
                                     f"their error is on stderr above). A Python script that runs a study must "
                                     f"do so under `if __name__ == \"__main__\":` (workers are spawned and "
                                     f"import the main module)")
                continue
            again = []
            for task in tasks:
                self._deaths[task.run_id] += 1
                if self._deaths[task.run_id] >= self._max_deaths or self._stopping:
                    reason = (f"its worker process died {self._deaths[task.run_id]} times (last: {how})"
                              if not self._stopping else f"its worker process stopped ({how})")
                    out.append((task, {"state": "pending" if self._stopping else "failed", "exit_code": None
                                       if self._stopping else 1, "reason": reason, "steps": None, "bubble_steps": 0,
                                       "wall_s": 0.0, "worker_died": True}))
                else:
                    again.append(task)  # resumes from its checkpoint on the next free worker
            self._queue.extendleft(reversed(again))
        self._dispatch()
        return out

    def running(self):
        return {t.run_id for w in self._workers if w.task is not None for t in w.task}

    def outstanding(self):
        return len(self._queue) + sum(len(w.task) for w in self._workers if w.task is not None)

    def interrupt(self):
        self._stopping = True
        self._queue.clear()
        for w in self._workers:
            if w.task is not None and w.proc.is_alive():
                try:
                    # SIGTERM: the runs checkpoint at their chunk's end. Not SIGINT: a signal to the whole
                    # process group (Ctrl-C, timeout, a batch system) has reached the worker already, and
                    # a second SIGINT would stop it at once, without its checkpoint
                    os.kill(w.proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass

    def kill(self):
        self._queue.clear()
        for w in self._workers:
            if w.proc.is_alive():
                w.proc.kill()
        for w in self._workers:
            w.proc.join(timeout=5)
        self._workers = []

    def close(self):
        self._queue.clear()
        for w in self._workers:
            if w.task is None:
                try:
                    w.conn.send(None)
                except (BrokenPipeError, OSError):
                    pass
            elif w.proc.is_alive():
                w.proc.terminate()  # SIGTERM: the run checkpoints at its chunk's end
        deadline = time.monotonic() + self._grace
        for w in self._workers:
            w.proc.join(timeout=max(0.0, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(timeout=5)
            w.conn.close()
        self._workers = []


def check_cards(cards) -> list[str]:
    """The GPU cards of ``--gpus`` (indices or UUIDs, as CUDA_VISIBLE_DEVICES
    names them), each once, else a StudyError naming them."""
    cards = [str(c).strip() for c in cards]
    if not cards or any(not c for c in cards) or len(set(cards)) != len(cards):
        raise StudyError("--gpus", ",".join(cards), "must be all or name each card once, as CUDA_VISIBLE_DEVICES "
                                                    "does (indices or UUIDs, comma-separated: 0,1)")
    return cards


def gpu_cluster(cards):
    """A Dask cluster here of one single-threaded worker process a GPU card:
    worker ``gpu-<card>`` sees only its card (``CUDA_VISIBLE_DEVICES=<card>``,
    set before the process starts, so its ``cuda:0`` is that card) and has the
    Dask resource ``GPU=1`` (batch tasks ask for it). ``cards``: the cards'
    indices or UUIDs, as ``CUDA_VISIBLE_DEVICES`` names them."""
    import logging

    from dask.distributed import Nanny, Scheduler, SpecCluster

    cards = check_cards(cards)
    workers = {f"gpu-{card}": {"cls": Nanny, "options": {"nthreads": 1, "resources": {"GPU": 1},
                                                          "env": {"CUDA_VISIBLE_DEVICES": card}}}
               for card in cards}
    return SpecCluster(workers=workers, scheduler={"cls": Scheduler, "options": {"dashboard_address": None}},
                       silence_logs=logging.ERROR)


class DaskExecutor(Executor):
    """Runs on a ``dask.distributed`` cluster: one task a run, keyed
    ``warpfoam-run-<id>``, the longest first (Dask priorities). The workers
    must import this warpfoam and see the study folder at the same path (a
    shared file system). A worker that dies is replaced by Dask, which gives
    its task to another worker: the run resumes from its checkpoint (the
    lock died with the process). After ``distributed.scheduler.allowed-failures``
    deaths (3 by default) Dask gives up on the task (KilledWorker) and the
    run is reported failed.

    ``scheduler``: the address of a running scheduler (tcp://host:8786), or
    a ``distributed.Client``; ``local_workers``: start a LocalCluster of that
    many single-threaded worker processes here instead; ``gpu_cards``: start
    one single-threaded worker process a card here instead, each pinned to
    its card (``CUDA_VISIBLE_DEVICES``: the card is its ``cuda:0``) and a GPU
    worker (the resource ``GPU=1``), see :func:`gpu_cluster`.

    With ``batch`` > 1, runs that can share an engine go as batch tasks
    (:func:`run_batch_task`, keyed ``warpfoam-batch-<hash of the run ids>``,
    up to ``batch`` runs each): GPU workers take batches, CPU workers single
    runs. Workers started with the Dask resource ``GPU`` (``dask worker
    --resources GPU=1``) are the GPU workers: where the cluster has any, batch
    tasks ask for ``GPU=1`` and the single runs go to the others; where it
    has none, batch tasks go anywhere.
    """

    def __init__(self, scheduler=None, local_workers: int | None = None, *, batch: int | None = None,
                 batch_by: str = "mixed", gpu_cards=None):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise StudyError("--scheduler/--local-cluster", "dask", "needs dask.distributed: "
                             "pip install 'warpfoam[dask]'") from None
        self.cluster = None
        self._own_client = True
        if scheduler is not None and not isinstance(scheduler, str):
            self.client, self._own_client = scheduler, False
        elif scheduler is not None:
            self.client = Client(scheduler)
        elif gpu_cards is not None:
            self.cluster = gpu_cluster(gpu_cards)
            self.client = Client(self.cluster)
        else:
            import logging

            self.cluster = LocalCluster(n_workers=int(local_workers or os.cpu_count() or 1), threads_per_worker=1,
                                        processes=True, dashboard_address=None, silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
        threads = max(1, sum(self.client.nthreads().values()))
        self.batch, self.batch_by = _check_batch(batch, batch_by), batch_by
        self.slots = threads * self.batch  # runs advanced at once (the ETA's): a batch's runs advance together
        where = "a local cluster" if self.cluster is not None else f"the scheduler {self.client.scheduler.address}"
        if gpu_cards is not None:
            where = f"a local cluster of one worker a GPU (cards {', '.join(map(str, gpu_cards))})"
        self.description = f"Dask on {where} ({threads} worker thread{'s' if threads != 1 else ''})"
        if self.batch > 1:
            self.description += f", batches of up to {self.batch} runs ({batch_by})"
        self._futures = {}  # key -> (future, task)
        self._last_processing = (0.0, set())

    def _gpu_resources(self):
        try:
            workers = self.client.scheduler_info()["workers"].values()
        except Exception:  # noqa: BLE001
            return None
        return {"GPU": 1} if any(w.get("resources", {}).get("GPU") for w in workers) else None

    def submit(self, tasks):
        if self.batch > 1:
            queue, groups = collections.deque(with_batch_keys(tasks, self.batch_by)), []
            while queue:
                groups.append(_take_batch(queue, self.batch))
        else:
            groups = [[task] for task in tasks]
        resources = self._gpu_resources() if self.batch > 1 else None
        for rank, group in enumerate(groups):
            if len(group) == 1:
                task = group[0]
                key = f"warpfoam-run-{task.run_id}"
                future = self.client.submit(run_task, task.run_dir, task.device, task.fresh, key=key, pure=False,
                                            priority=len(groups) - rank)
            else:
                ids = ",".join(t.run_id for t in group)
                key = f"warpfoam-batch-{hashlib.sha256(ids.encode()).hexdigest()[:16]}"
                future = self.client.submit(run_batch_task, [t.run_dir for t in group], group[0].device,
                                            [t.fresh for t in group], batch_by=self.batch_by, key=key, pure=False,
                                            priority=len(groups) - rank, resources=resources)
            self._futures[key] = (future, group)

    def poll(self, timeout):
        deadline = time.monotonic() + timeout
        while True:
            out = []
            for key, (future, group) in list(self._futures.items()):
                if not future.done():
                    continue
                del self._futures[key]
                if future.status == "finished":
                    try:
                        got = future.result()
                        out.extend(zip(group, got if isinstance(got, list) else [got]))
                    except Exception as err:  # noqa: BLE001
                        out.extend((task, _task_failure(err)) for task in group)
                elif future.status == "cancelled":
                    out.extend((task, {"state": "pending", "reason": "cancelled", "exit_code": None, "steps": None,
                                       "bubble_steps": 0, "wall_s": 0.0}) for task in group)
                else:
                    out.extend((task, _task_failure(future.exception())) for task in group)
                future.release()
            if out or time.monotonic() >= deadline or not self._futures:
                return out
            time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))

    def running(self):
        now = time.monotonic()
        if now - self._last_processing[0] > 2.0:
            try:
                keys = {str(k) for ks in self.client.processing().values() for k in ks}
            except Exception:  # noqa: BLE001 - the scheduler is busy or gone: keep the last answer
                keys = self._last_processing[1]
            self._last_processing = (now, keys)
        keys = self._last_processing[1]
        return {task.run_id for key, (_, group) in self._futures.items() if key in keys for task in group}

    def outstanding(self):
        return sum(len(group) for _, group in self._futures.values())

    def interrupt(self):
        futures = [f for f, _ in self._futures.values()]
        if futures:
            self.client.cancel(futures)

    def close(self):
        try:
            if self._own_client:
                self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()


def _task_failure(err) -> dict:
    name = type(err).__name__
    if name == "KilledWorker":
        reason = f"its Dask worker died too many times (KilledWorker: {_one_line(err)})"
    else:
        reason = f"the task raised {name}: {_one_line(err)}"
    return {"state": "failed", "exit_code": 1, "reason": reason, "steps": None, "bubble_steps": 0, "wall_s": 0.0}


# --- progress ------------------------------------------------------------------------

class StudyProgress:
    """One line on stderr: runs done / running / failed, bubble-steps/s, ETA
    (the style of warpfoam.progress)."""

    def __init__(self, *, quiet=False, stream=None, interval=1.0):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.interval = interval
        self._last = 0.0
        self._width = 0
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        if not self._tty:
            self.interval = max(interval, 30.0)

    def update(self, *, name, counts, total, fraction, rate, eta, force=False):
        if self.quiet:
            return
        now = time.perf_counter()
        if not force and now - self._last < self.interval:
            return
        self._last = now
        bar = 24
        filled = int(round(bar * min(max(fraction, 0.0), 1.0)))
        eta_text = "--:--" if eta is None else _clock(eta)
        line = (f"[{'#' * filled}{'.' * (bar - filled)}] study {name}: {counts['done']}/{total} done, "
                f"{counts['running']} running, {counts['failed']} failed | ETA {eta_text} | {rate:.3g} bubble-steps/s")
        if self._tty:
            self.stream.write("\r" + line + " " * max(0, self._width - len(line)))
            self._width = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self):
        if not self.quiet and self._tty and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


def _clock(seconds):
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60:02d}:{rest % 60:02d}"


# --- the driver ----------------------------------------------------------------------

def study_folder(study: Study, out) -> str:
    return os.path.join(os.fspath(out), study.name)


def _utc_now():
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _write_atomic(path, text):
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def read_index(folder) -> dict:
    path = os.path.join(folder, INDEX_FILE)
    with open(path) as f:
        return json.load(f)


def _plain_json(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _plain_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain_json(v) for v in value]
    return value


class _Driver:
    def __init__(self, study, folder, runs, stream, quiet):
        self.study, self.folder, self.runs = study, folder, runs
        self.stream, self.quiet = stream, quiet
        self.entries = collections.OrderedDict()
        previous = {}
        try:
            previous = {r["id"]: r for r in read_index(folder).get("runs", [])}
        except (OSError, ValueError, KeyError, TypeError):
            pass
        self.previous = previous

    def prepare(self):
        """Write every run's scene and judge its files."""
        for run in self.runs:
            run_dir = os.path.join(self.folder, run.folder)
            os.makedirs(run_dir, exist_ok=True)
            scene_path = os.path.join(run_dir, SCENE_FILE)
            existing = None
            if os.path.exists(scene_path):
                with open(scene_path) as f:
                    existing = f.read()
            if existing != run.scene_toml:
                # the same results hash, other keys that change no result (device, plot, skin,
                # checkpoint_every): the runner resumes only under the scene that started it
                status = run_state(run_dir, run.scene)
                if existing is None or not status["resumable"]:
                    _write_atomic(scene_path, run.scene_toml)
            status = run_state(run_dir, load_scene(scene_path))
            old = self.previous.get(run.run_id, {})
            self.entries[run.run_id] = {
                "id": run.run_id, "dir": run.folder, "axes": _plain_json(run.axes), "state": status["state"],
                "reason": status["reason"], "exit_code": status["exit_code"], "derived": _plain_json(run.derived),
                "n_bubbles": run.scene.system.n_bubbles, "planned_steps": run.planned_steps,
                "planned_bubble_steps": run.planned_bubble_steps, "steps": status["steps"],
                "bubble_steps": status["steps"] * run.scene.system.n_bubbles,
                "wall_s": float(old.get("wall_s") or 0.0), "attempts": int(old.get("attempts") or 0),
                "host": old.get("host"), "updated": old.get("updated"), "_resumable": status["resumable"],
                "_work": RunWork.of(run.scene),
                "_progress": checkpoint_progress(run_dir) if status["resumable"] or status["state"] != "pending"
                else None}

    def counts(self):
        c = collections.Counter(e["state"] for e in self.entries.values())
        return {s: c.get(s, 0) for s in STATES}

    def write_index(self):
        runs = [{k: v for k, v in e.items() if not k.startswith("_")} for e in self.entries.values()]
        data = {"format": INDEX_FORMAT, "study": self.study.name, "source": os.path.abspath(self.study.source)
                if self.study.source != "<study>" else None, "updated": _utc_now(), "counts": self.counts(),
                "axes": [[k, _plain_json(list(v))] for k, v in self.study.axes], "rules": self.study.rules(),
                "collect": self.study.collect.as_dict(), "base": _plain_json(self.study.base), "runs": runs}
        _write_atomic(os.path.join(self.folder, INDEX_FILE), json.dumps(data, indent=1, allow_nan=False) + "\n")


def run_study(study: Study, out, executor_factory=None, *, device=None, retry_failed=False, dry_run=False,
              quiet=False, stream=None, progress_interval=1.0) -> dict:
    """Run every run of ``study`` that is not finished, into
    ``<out>/<study.name>/``; returns a summary (``folder``, ``counts``,
    ``failed``: [(id, label, exit code, reason)], ``exit_code``: 0 when every
    run is done, 1 when some failed or are left pending, 130/143 when
    interrupted).

    ``executor_factory``: a callable giving an :class:`Executor` (default:
    :class:`ProcessExecutor` with one worker per core), called only when
    there is something to run.
    """
    from .runner import LockedError, OutputError, RunLock

    stream = stream or sys.stderr
    runs = expand(study)
    folder = study_folder(study, out)
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{folder}: cannot create the study folder: {err.strerror or err}") from None
    lock = RunLock(os.path.join(folder, STUDY_LOCK))
    try:
        lock.acquire()
    except LockedError as err:
        raise LockedError(str(err).replace("the run is in use", "the study is in use")) from None
    driver = _Driver(study, folder, runs, stream, quiet)
    try:
        if study.text:
            _write_atomic(os.path.join(folder, STUDY_COPY), study.text)
        driver.prepare()
        if retry_failed:
            for entry in driver.entries.values():
                if entry["state"] == "failed":
                    try:
                        os.remove(os.path.join(folder, entry["dir"], FAILURE_FILE))
                    except FileNotFoundError:
                        pass
                    entry["_fresh"] = True
                    entry["state"] = "pending"
        driver.write_index()
        if dry_run:
            return _summary(driver, 0)
        return _drive(driver, executor_factory, device, quiet, stream, progress_interval)
    finally:
        lock.release()


class _Stop(BaseException):  # not an Exception: an `except Exception` on its way must not take it for an error
    def __init__(self, signum):
        self.signum = signum


def _drive(driver, executor_factory, device, quiet, stream, progress_interval):
    study, folder, entries = driver.study, driver.folder, driver.entries
    todo = [e for e in entries.values() if e["state"] in ("pending", "running")]
    if not todo:
        return _summary(driver, 0)
    for e in todo:
        e["state"] = "pending"
        if e.get("_fresh"):
            e["_progress"] = None
    order = run_order([(e["id"], e["_work"].kind, e["_work"].left(e["_progress"] if e["_resumable"] else None, 1.0))
                       for e in todo])
    todo = [entries[rid] for rid in order]
    tasks = [RunTask(run_id=e["id"], run_dir=os.path.abspath(os.path.join(folder, e["dir"])),
                     planned_bubble_steps=e["planned_bubble_steps"], n_bubbles=e["n_bubbles"], device=device,
                     fresh=bool(e.get("_fresh"))) for e in todo]
    by_id = {t.run_id: t for t in tasks}
    # the progress model: each run's position in its plan from its checkpoints
    progress_of = {rid: e["_progress"] for rid, e in entries.items()}
    for e in todo:
        if not e["_resumable"] or e.get("_fresh"):
            progress_of[e["id"]] = None  # starts again from step 0
    start_steps = {rid: (progress_of[rid][0] if progress_of[rid] else 0) for rid in by_id}
    works = {rid: e["_work"] for rid, e in entries.items()}
    started, seen_time, finished_busy = {}, {}, {}  # when each run was first seen running, its checkpoint's time
    session_start = time.time()
    seen_steps = {}  # each run's (time, step) of the positions seen in this session
    batch_cost = {}  # run -> (its batch, its cost model, when written, its seconds left then) from its progress file
    costless = set()  # runs whose batch has no cost model yet: the ETA is unknown until it has one
    last_cost = [0.0, None]  # (when written, the cost model) of the newest batch file seen: prices queued batches
    progress = StudyProgress(quiet=quiet, stream=stream, interval=progress_interval)
    executor = (executor_factory or ProcessExecutor)()
    slots = max(1, min(executor.slots, len(tasks)))  # at most this many advanced at once: the rate's parallelism
    batched = getattr(executor, "batch", 1) > 1
    lanes = max(1, int(getattr(executor, "workers", 0) or slots // max(1, getattr(executor, "batch", 1))))  # batches at once
    # run -> the key of the runs it can share a batch with (queued batches, for the ETA)
    batch_keys = ({t.run_id: t.batch_key for t in with_batch_keys(tasks, getattr(executor, "batch_by", "mixed"))
                   if t.batch_key is not None} if batched else {})
    if not quiet:
        stream.write(f"study {study.name}: {len(entries)} runs, {len(todo)} to run on {executor.description}; "
                     f"index in {os.path.join(folder, INDEX_FILE)}\n")
        stream.flush()
    last_index = last_poll_files = 0.0
    interrupted = None
    previous_handlers = {}
    # a signal stops the loop where it lands (a wait for a worker included) and is also noted, so that one
    # swallowed on its way (h5py can turn an exception raised inside it into another error) is acted on at
    # the next poll; once the runs are being stopped, another stops them at once
    caught = {"signal": None, "stopping": False}
    if threading.current_thread() is threading.main_thread():
        def on_signal(signum, frame):
            if caught["stopping"]:
                raise KeyboardInterrupt
            if caught["signal"] is None:
                caught["signal"] = signum
            raise _Stop(signum)
        previous_handlers = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}

    def check_signal():
        if caught["signal"] is not None:
            raise _Stop(caught["signal"])

    def note_progress(rid):
        run_dir = os.path.join(folder, entries[rid]["dir"])
        p = checkpoint_progress(run_dir)
        seen = None
        if p is not None:
            try:
                seen = os.stat(os.path.join(run_dir, CHECKPOINT_FILE)).st_mtime
            except OSError:
                pass
        # a batch's runs checkpoint seldom; their progress files, of this session, say more
        live = read_progress(os.path.join(run_dir, PROGRESS_FILE), since=session_start)
        costless.discard(rid)  # only the newest file says whether the run's batch has timed a chunk yet
        if live is not None:
            # the batch's model and seconds left, even where a checkpoint as new gives the position
            if live["cost"] is not None and live["mtime"] >= last_cost[0]:
                # the newest of each part of the model: a new batch's first file lacks what it has not timed
                merged = dict(last_cost[1] or {})
                merged.update({k: v for k, v in live["cost"].items() if v is not None})
                last_cost[:] = [live["mtime"], merged]
            if live["left"] is not None:
                batch_cost[rid] = (live["batch"], live["cost"], live["mtime"], live["left"])
            else:
                batch_cost.pop(rid, None)  # an earlier batch's seconds say nothing of this one
                if live["batch"] is not None:  # its batch has not yet timed a chunk past its first (compiling)
                    costless.add(rid)
            if p is None or live["step"] > p[0]:
                p, seen = (live["step"], live["segment"], live["k"]), live["mtime"]
        if p is not None:
            if seen is not None:
                if seen != seen_time.get(rid):
                    history = seen_steps.setdefault(rid, [])
                    history.append((seen, p[0]))
                    # recent_pace reads the last PACE_WINDOW seconds and one position before them
                    while len(history) > 2 and history[1][0] < seen - PACE_WINDOW:
                        del history[0]
                seen_time[rid] = seen
            progress_of[rid] = p
            entries[rid]["steps"] = p[0]
            entries[rid]["bubble_steps"] = p[0] * works[rid].n_bubbles

    def apply(task, res):
        e = entries[task.run_id]
        e["attempts"] += 1
        e["wall_s"] = float(e["wall_s"]) + float(res.get("wall_s") or 0.0)
        e["host"] = res.get("host", e.get("host"))
        e["updated"] = _utc_now()
        state = res.get("state", "failed")
        e["state"], e["reason"], e["exit_code"] = state, res.get("reason"), res.get("exit_code")
        note_progress(task.run_id)
        # a batched run's share of its batch's wall (its elapsed wall is the whole batch's)
        busy = res.get("cost_s", res.get("wall_s")) or 0.0
        finished_busy[task.run_id] = finished_busy.get(task.run_id, 0.0) + float(busy)
        started.pop(task.run_id, None)
        costless.discard(task.run_id)
        batch_cost.pop(task.run_id, None)
        if state == "failed":
            failure = {"scene_sha256": results_hash(load_scene(os.path.join(task.run_dir, SCENE_FILE))),
                       "exit_code": e["exit_code"], "reason": e["reason"], "time": e["updated"],
                       "host": e["host"]}
            if e["exit_code"] != 3:  # a blow-up is in the run's own file
                _write_atomic(os.path.join(task.run_dir, FAILURE_FILE), json.dumps(failure, indent=1) + "\n")
            if not quiet:
                progress.close()
                code = "" if e["exit_code"] is None else f" (exit {e['exit_code']})"
                stream.write(f"study {study.name}: run {task.run_id} ({axes_label(e['axes'])}) failed{code}: "
                             f"{e['reason']}\n")
                stream.flush()

    def show(force=False):
        now = time.time()
        running = executor.running()
        for rid in by_id:
            e = entries[rid]
            if e["state"] in ("pending", "running"):
                e["state"] = "running" if rid in running else "pending"
                if rid in running:
                    started.setdefault(rid, now)
        fraction_relaxed = relax_fraction([works[rid].relax_seen(p) for rid, p in progress_of.items()
                                           if p is not None])
        finished, under_way, queued = [], [], []
        batches = {}  # batch id -> (when its newest file was written, its cost model, its seconds left then)
        batched_runs = 0
        to_batch = collections.defaultdict(list)  # batch key -> its runs not yet in a batch with a cost model
        done_work = 0.0
        total_left = 0.0
        for rid, task in by_id.items():
            step = progress_of[rid][0] if progress_of[rid] else 0
            work = max(0, step - start_steps[rid]) * task.n_bubbles
            state = entries[rid]["state"]
            kind = works[rid].kind
            if rid in finished_busy:
                finished.append((kind, work, finished_busy[rid]))
                done_work += work
                continue
            if state not in ("pending", "running"):
                continue
            left = works[rid].left(progress_of[rid], fraction_relaxed)
            total_left += left
            if rid in started:
                seen_at = seen_time.get(rid, 0.0)
                if seen_at > started[rid]:  # a checkpoint of this session
                    done_work += work
                    if rid in batch_cost and rid in running:
                        batch, cost, written, seconds = batch_cost[rid]
                        batched_runs += 1
                        if batch not in batches or written > batches[batch][0]:  # the newest file's
                            batches[batch] = (written, cost, seconds)
                        continue
                    if rid in costless and last_cost[1] is not None and rid in batch_keys:
                        # a new batch, its first chunks not yet timed: priced as the batch before it, from the
                        # position its file gave (the time since that file is the time already spent)
                        to_batch[batch_keys[rid]].append((rid, now - seen_at))
                        continue
                    done, busy = recent_pace(seen_steps.get(rid, []), task.n_bubbles)
                    if done <= 0:
                        done, busy = work, seen_at - started[rid]
                    under_way.append((kind, left, now - seen_at, True, done, busy))
                elif batched and last_cost[1] is not None and rid in batch_keys:
                    to_batch[batch_keys[rid]].append((rid, now - started[rid]))
                else:
                    under_way.append((kind, left, now - started[rid], False, 0.0, 0.0))
            elif batched and last_cost[1] is not None and rid in batch_keys:
                to_batch[batch_keys[rid]].append((rid, 0.0))
            else:
                queued.append((kind, left))
        batch_times = [seconds - (now - written) for written, _, seconds in batches.values()]
        queued_batch_times, unpriced = [], False
        for runs in to_batch.values():
            limit = batch_limit(by_id[runs[0][0]].n_bubbles, getattr(executor, "batch", 1))
            for i in range(0, len(runs), max(1, limit)):
                group = runs[i:i + max(1, limit)]
                pieces = {rid: works[rid].pieces(progress_of[rid], fraction_relaxed) for rid, _ in group}
                ahead = [(pieces[rid], works[rid].n_bubbles) for rid, _ in group]
                # a batch under way (its runs in it) has started and its cohort is built
                mode = next((pieces[rid][0][0] for rid, _ in group
                             if rid in running and progress_of[rid] is not None and pieces[rid]), None)
                seconds = batch_seconds(ahead, last_cost[1], under_way=mode)
                if seconds is None:
                    unpriced = True  # a mode no batch has timed yet
                    continue
                queued_batch_times.append(seconds - max(since for _, since in group))
        eta = (eta_seconds(finished, under_way, queued, slots, batched=batched, batch_times=batch_times,
                           batched_runs=batched_runs, queued_batch_times=queued_batch_times, lanes=lanes)
               if (under_way or queued or batch_times or queued_batch_times) else 0.0)
        if unpriced or (costless & running and last_cost[1] is None):
            eta = None  # a batch is compiling its kernels, or has not yet timed a mode it has work in
        # this session's bubble-steps over its seconds: finished runs and what the running ones showed
        rate = done_work / (now - session_start) if now > session_start else 0.0
        progress.update(name=study.name, counts=driver.counts(), total=len(entries),
                        fraction=done_work / (done_work + total_left) if done_work + total_left > 0 else 1.0,
                        rate=rate, eta=eta, force=force)

    try:
        try:
            executor.submit(tasks)
            while executor.outstanding():
                check_signal()
                got = executor.poll(0.5)
                for task, res in got:
                    apply(task, res)
                check_signal()
                now = time.perf_counter()
                if now - last_poll_files > 5.0:  # the runs under way, from their checkpoints
                    for rid in executor.running():
                        note_progress(rid)
                    last_poll_files = now
                show(force=bool(got))
                if got or now - last_index > 10.0:
                    driver.write_index()
                    last_index = now
        except (KeyboardInterrupt, _Stop) as stop:
            caught["stopping"] = True
            interrupted = signal.SIGINT if isinstance(stop, KeyboardInterrupt) else stop.signum
            progress.close()
            if not quiet:
                stream.write(f"study {study.name}: interrupted; the runs under way checkpoint and stop "
                             f"(again to stop at once)\n")
                stream.flush()
            stopping = set(executor.running())
            try:
                executor.interrupt()
                deadline = time.monotonic() + 300
                while executor.outstanding() and time.monotonic() < deadline:
                    for task, res in executor.poll(0.5):
                        apply(task, res)
            except (KeyboardInterrupt, _Stop):
                executor.kill()
            # the runs this stopped: what their files say (a pool worker asked to stop leaves with its runs
            # checkpointed, and says no more), and the signal that stopped them
            for rid in stopping:
                e = entries[rid]
                if e["state"] not in ("pending", "running"):
                    continue
                task = by_id[rid]
                try:
                    status = run_state(task.run_dir, load_scene(os.path.join(task.run_dir, SCENE_FILE)))
                except Exception:  # noqa: BLE001 - an unreadable scene: the index keeps what it had
                    continue
                if status["state"] in ("done", "failed"):  # it ended before the stop reached it
                    e["state"], e["exit_code"], e["reason"] = status["state"], status["exit_code"], status["reason"]
                    e["steps"] = status["steps"] or e.get("steps")
                else:
                    e["state"], e["exit_code"] = "pending", 128 + int(interrupted)
                    e["reason"] = status["reason"] or e["reason"]
    finally:
        progress.close()
        try:
            executor.close()
        finally:
            for sig, handler in previous_handlers.items():
                signal.signal(sig, handler)
            for e in entries.values():
                if e["state"] == "running":
                    e["state"] = "pending"
            driver.write_index()
    code = 0
    if interrupted is not None:
        code = 128 + int(interrupted)
    return _summary(driver, code)


def _summary(driver, code):
    counts = driver.counts()
    failed = [(e["id"], axes_label(e["axes"]), e["exit_code"], e["reason"]) for e in driver.entries.values()
              if e["state"] == "failed"]
    if code == 0 and (counts["failed"] or counts["pending"] or counts["running"]):
        code = 1
    return {"folder": driver.folder, "counts": counts, "failed": failed, "exit_code": code,
            "runs": len(driver.entries),
            "planned_bubble_steps": sum(e["planned_bubble_steps"] for e in driver.entries.values())}


def study_states(folder, study: Study | None = None) -> list[dict]:
    """Each run of a study folder with its state judged from its files
    (``study``: the study, else the runs listed in its index)."""
    if study is not None:
        runs = [(r.run_id, r.folder, r.axes) for r in expand(study)]
    else:
        runs = [(r["id"], r["dir"], r["axes"]) for r in read_index(folder)["runs"]]
    out = []
    for run_id, rel, axes in runs:
        run_dir = os.path.join(folder, rel)
        scene_path = os.path.join(run_dir, SCENE_FILE)
        if not os.path.exists(scene_path):
            out.append({"id": run_id, "dir": rel, "axes": axes, "state": "pending", "reason": "not started",
                        "exit_code": None, "scene": None})
            continue
        scene = load_scene(scene_path)
        status = run_state(run_dir, scene)
        out.append({"id": run_id, "dir": rel, "axes": axes, "state": status["state"], "reason": status["reason"],
                    "exit_code": status["exit_code"], "scene": scene})
    return out


def resolve_study(target, out=None):
    """(folder, study or None) of a study folder or a study file; a study
    file's folder is ``<out>/<name>`` (``out`` default: the current folder)."""
    target = os.fspath(target)
    if os.path.isdir(target):
        if not os.path.isfile(os.path.join(target, INDEX_FILE)):
            raise StudyError(target, "<folder>", f"not a study folder (no {INDEX_FILE}); run `warpfoam study` first")
        return target, None
    study = load_study(target)
    folder = study_folder(study, out or ".")
    if not os.path.isfile(os.path.join(folder, INDEX_FILE)):
        raise StudyError(target, "<folder>", f"{folder}: no study folder there (no {INDEX_FILE}); run "
                                             f"`warpfoam study {target} --out {out or '.'}` first, or pass --out")
    return folder, study


# --- collecting ---------------------------------------------------------------------

def _distribution_text(dist) -> str:
    if isinstance(dist, str):
        return dist
    if dataclasses.is_dataclass(dist):
        dist = dataclasses.asdict(dist)
    return json.dumps(dist, sort_keys=True, separators=(",", ":"))


def _canon(value) -> str:
    return json.dumps(_plain_json(value), sort_keys=True, separators=(",", ":"))


def _rate_axis(key):
    return key.rsplit(".", 1)[-1] in RATE_FIELDS


COVERED_AXES = ("system.n_bubbles", "system.gas_fraction", "system.distribution", "system.seed")


def collect_study(folder, study: Study | None = None) -> dict:
    """Steady-state averages of every finished run of a study folder, per
    run and per group of seeds, and the Bingham fits (analysis.py's rules).

    Returns {"columns", "rows" (list of dicts), "P_n" ({"mean","sem","std"}:
    arrays rows × bins), "bingham_columns", "bingham", "missing" (runs not
    done: id, state, reason), "settings"}.
    """
    import numpy as np

    from .analysis import OBSERVABLES, across_seeds, bingham_fit, block_average, mason_yield_stress, steady_segments

    if study is not None:
        settings = study.collect
        axis_keys = [k for k, _ in study.axes]
    else:
        index = read_index(folder)
        c = index.get("collect", {})
        settings = CollectSettings(transient_strain=float(c.get("transient_strain", 1.0)),
                                   fit_rates=tuple(c.get("fit_rates", (0.0, 0.1))))
        axis_keys = [k for k, _ in index.get("axes", [])]
    extra_axes = [k for k in axis_keys if k not in COVERED_AXES and not _rate_axis(k)]
    states = study_states(folder, study)
    missing = [{"id": s["id"], "state": s["state"], "reason": s["reason"], "axes": s["axes"]}
               for s in states if s["state"] != "done"]
    run_rows, run_pn = [], []
    for s in states:
        if s["state"] != "done":
            continue
        scene = s["scene"]
        path = os.path.join(folder, s["dir"], RUN_FILE)
        for seg in steady_segments(path, scene, settings.transient_strain):
            rate = seg["shear_rate"]
            group_key = [(k, _canon(s["axes"][k])) for k in axis_keys if k not in SEED_KEYS and not _rate_axis(k)]
            group_key += [("stage", str(seg["stage"])), ("shear_rate", repr(rate))]
            fit_key = group_key[:-1]
            row = {"level": "run", "id": s["id"], "group": "g" + hashlib.sha1(_canon(group_key).encode()).hexdigest()[:10],
                   "n_runs": 1, "n_bubbles": scene.system.n_bubbles, "gas_fraction": scene.system.gas_fraction,
                   "distribution": _distribution_text(scene.system.distribution), "seed": str(scene.system.seed),
                   "shear_rate": rate, "rate_tau_d": abs(rate), "stage": seg["stage"], "segment": str(seg["segment"])}
            for k in extra_axes:
                row[k] = _canon(s["axes"][k]) if not isinstance(s["axes"][k], (int, float, str)) else s["axes"][k]
            row.update(strain_recorded=seg["strain_recorded"], warmup_strain=seg["warmup_strain"],
                       strain_used=seg["strain_used"], n_records=seg["n_records"])
            first = True
            for name in OBSERVABLES:
                values = seg["series"].get(name)
                if values is None or len(values) == 0:
                    row.update({f"{name}_mean": math.nan, f"{name}_sem": math.nan, f"{name}_std": math.nan})
                    continue
                b = block_average(values)
                row.update({f"{name}_mean": b.mean, f"{name}_sem": b.sem, f"{name}_std": b.std})
                if first:  # the block length of -tau_xy, the first observable
                    row["block"], row["block_converged"] = b.block, b.converged
                    first = False
            row.setdefault("block", 0)
            row.setdefault("block_converged", False)
            pn = seg["series"].get("P_n")
            if pn is not None and len(pn):
                blocks = [block_average(pn[:, j]) for j in range(pn.shape[1])]
                run_pn.append(np.array([[b.mean, b.sem, b.std] for b in blocks]))
            else:
                run_pn.append(None)
            row["_group_key"], row["_fit_key"] = group_key, fit_key
            run_rows.append(row)

    # groups of seeds, in order of first appearance
    groups = collections.OrderedDict()
    for i, row in enumerate(run_rows):
        groups.setdefault(row["group"], []).append(i)
    group_rows, group_pn = [], []
    for gid, members in groups.items():
        rows = [run_rows[i] for i in members]
        first = rows[0]
        g = {k: first[k] for k in ("n_bubbles", "gas_fraction", "distribution", "shear_rate", "rate_tau_d", "stage")}
        g.update(level="group", id=gid, group=gid, n_runs=len(rows), seed=";".join(r["seed"] for r in rows),
                 segment="")
        for k in extra_axes:
            g[k] = first[k]
        g.update(strain_recorded=first["strain_recorded"], warmup_strain=first["warmup_strain"],
                 strain_used=float(np.mean([r["strain_used"] for r in rows])),
                 n_records=int(sum(r["n_records"] for r in rows)), block=0,
                 block_converged=all(r["block_converged"] for r in rows))
        for name in OBSERVABLES:
            mean, sem, sd = across_seeds([r[f"{name}_mean"] for r in rows], [r[f"{name}_sem"] for r in rows])
            g.update({f"{name}_mean": mean, f"{name}_sem": sem, f"{name}_std": sd})
        pns = [run_pn[i] for i in members if run_pn[i] is not None]
        if pns:
            width = max(p.shape[0] for p in pns)
            means = np.array([np.pad(p[:, 0], (0, width - p.shape[0])) for p in pns])
            sems = np.array([np.pad(p[:, 1], (0, width - p.shape[0])) for p in pns])
            stats = [across_seeds(means[:, j], sems[:, j]) for j in range(width)]
            group_pn.append(np.array(stats))
        else:
            group_pn.append(None)
        g["_fit_key"] = first["_fit_key"]
        group_rows.append(g)

    # Bingham fits per series (every axis but the rate and the seed)
    series = collections.OrderedDict()
    for g in group_rows:
        series.setdefault(_canon(g["_fit_key"]), []).append(g)
    bingham = []
    for key, rows in series.items():
        rows = sorted(rows, key=lambda r: r["rate_tau_d"])
        fit = bingham_fit([r["rate_tau_d"] for r in rows], [r["minus_tau_xy_mean"] for r in rows],
                          [r["minus_tau_xy_sem"] for r in rows], settings.fit_rates)
        first = rows[0]
        b = {"series": "s" + hashlib.sha1(key.encode()).hexdigest()[:10], "n_bubbles": first["n_bubbles"],
             "gas_fraction": first["gas_fraction"], "distribution": first["distribution"], "stage": first["stage"]}
        for k in extra_axes:
            b[k] = first[k]
        b.update(fit_rate_low=settings.fit_rates[0], fit_rate_high=settings.fit_rates[1],
                 rate_min=fit["rate_min"], rate_max=fit["rate_max"], n_points=fit["n_points"], tau0=fit["tau0"],
                 tau0_err=fit["tau0_err"], k=fit["k"], k_err=fit["k_err"], cov_tau0_k=fit["cov"], chi2=fit["chi2"],
                 dof=fit["dof"], chi2_red=fit["chi2_red"], p_value=fit["p_value"], weighted=fit["weighted"],
                 quality=fit["quality"], yield_stress=fit["yield_stress"],
                 mason_tau0=float(mason_yield_stress(first["gas_fraction"])))
        bingham.append(b)

    columns = (["level", "id", "group", "n_runs", "n_bubbles", "gas_fraction", "distribution", "seed", "shear_rate",
                "rate_tau_d", "stage", "segment"] + extra_axes
               + ["strain_recorded", "warmup_strain", "strain_used", "n_records", "block", "block_converged"]
               + [f"{name}_{stat}" for name in OBSERVABLES for stat in ("mean", "sem", "std")])
    rows = run_rows + group_rows
    pn_all = run_pn + group_pn
    width = max([p.shape[0] for p in pn_all if p is not None] or [0])
    last = 0
    for p in pn_all:
        if p is not None:
            nz = np.nonzero(p[:, 0] > 0)[0]
            if len(nz):
                last = max(last, int(nz[-1]) + 1)
    pn = {stat: np.full((len(rows), width), np.nan) for stat in ("mean", "sem", "std")}
    for i, p in enumerate(pn_all):
        if p is not None:
            for j, stat in enumerate(("mean", "sem", "std")):
                pn[stat][i, :p.shape[0]] = p[:, j]
    for i, row in enumerate(rows):
        for n in range(last):
            row[f"P_{n}"] = pn["mean"][i, n]
    columns += [f"P_{n}" for n in range(last)]
    bingham_columns = list(bingham[0].keys()) if bingham else ["series"]
    for row in rows:
        row.pop("_group_key", None)
        row.pop("_fit_key", None)
    return {"columns": columns, "rows": rows, "P_n": pn, "bingham_columns": bingham_columns, "bingham": bingham,
            "missing": missing, "settings": settings, "runs": len(states)}


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):  # a NumPy scalar
        value = value.item()
        if isinstance(value, bool):
            return "true" if value else "false"
    if isinstance(value, float):
        return repr(float(value)) if math.isfinite(value) else ("nan" if value != value else repr(float(value)))
    return str(value)


def _csv_text(columns, rows) -> str:
    import csv
    import io

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    return buf.getvalue()


RULES_TEXT = {
    "transient": "records of a recorded shear segment taken before the foam has been sheared by transient_strain "
                 "at that rate (warm-up included) are dropped",
    "blocks": "Flyvbjerg-Petersen blocking; block length: the smallest B = 2^k (at least 4 blocks) with "
              "B^3 > 2 n (SE(B)/SE(1))^4 (Lee et al. 2011); where none passes, the largest SE, "
              "block_converged = false",
    "seeds": "group mean of the runs' means, sem = max(sd/sqrt(n_seeds), sqrt(sum of the runs' SE^2)/n_seeds), "
             "std = sd over seeds (ddof 1); one seed: sem = the run's block SE, std = nan",
    "bingham": "weighted least squares tau = tau0 + k rate over fit_rates (inclusive), weights 1/sem^2, "
               "covariance scaled by chi2_red where > 1; quality poor where p < 0.01, untested with < 3 rates",
}


def write_tables(folder, tables) -> list[str]:
    """results.csv, bingham.csv and results.h5 in the study folder (each
    through a temporary file and a rename)."""
    import h5py
    import numpy as np

    paths = []
    for name, columns, rows in (("results.csv", tables["columns"], tables["rows"]),
                                ("bingham.csv", tables["bingham_columns"], tables["bingham"])):
        path = os.path.join(folder, name)
        _write_atomic(path, _csv_text(columns, rows))
        paths.append(path)
    path = os.path.join(folder, "results.h5")
    tmp = f"{path}.{os.getpid()}.tmp"
    with h5py.File(tmp, "w") as f:
        settings = tables["settings"]
        f.attrs["transient_strain"] = settings.transient_strain
        f.attrs["fit_rates"] = np.array(settings.fit_rates)
        for key, text in RULES_TEXT.items():
            f.attrs[f"rule_{key}"] = text
        for group_name, columns, rows in (("table", tables["columns"], tables["rows"]),
                                          ("bingham", tables["bingham_columns"], tables["bingham"])):
            g = f.create_group(group_name)
            g.attrs["columns"] = json.dumps(columns)
            for c in columns:
                values = [row.get(c) for row in rows]
                if all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                       for v in values) and values:
                    g.create_dataset(c, data=np.array(values, dtype=np.float64))
                elif all(isinstance(v, bool) for v in values) and values:
                    g.create_dataset(c, data=np.array(values, dtype=bool))
                else:
                    g.create_dataset(c, data=[_cell(v) for v in values], dtype=h5py.string_dtype())
        pn = f.create_group("table/P_n")
        pn.attrs["note"] = "P(n): fraction of bubbles with n contacts, one row per table row, column n"
        for stat, values in tables["P_n"].items():
            pn.create_dataset(stat, data=values)
    os.replace(tmp, path)
    paths.append(path)
    return paths


# --- plots -------------------------------------------------------------------------

def plot_study(folder, png_path, study: Study | None = None, tables=None) -> str:
    """Flow curves (−τ_xy against γ̇τ_d, log–log, one curve per series, error
    bars: the standard deviation over seeds, else the block SE, with the
    Bingham fit dashed over its range), viscosities η(γ̇τ_d), and τ0 against
    φ with Mason et al.'s 0.51(φ − 0.62)²."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from .analysis import MASON_PHI_C, mason_yield_stress

    tables = tables or collect_study(folder, study)
    groups = [r for r in tables["rows"] if r["level"] == "group"]
    by_series = collections.OrderedDict()
    for b in tables["bingham"]:
        by_series[(b["n_bubbles"], b["gas_fraction"], b["distribution"], b["stage"])] = b
    series = collections.OrderedDict()
    for g in groups:
        series.setdefault((g["n_bubbles"], g["gas_fraction"], g["distribution"], g["stage"]), []).append(g)
    multi = {k[0] for k in series} | {k[2] for k in series}
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.5))
    name = os.path.basename(os.path.normpath(folder))
    fig.suptitle(f"warpfoam study {name}: {len(groups)} points from {sum(g['n_runs'] for g in groups)} runs "
                 f"(error bars: sd over seeds, else block SE)", fontsize=10)
    cmap = plt.get_cmap("viridis")
    phis = sorted({k[1] for k in series})
    colour = {phi: cmap(0.85 * i / max(1, len(phis) - 1)) for i, phi in enumerate(phis)}
    for key, rows in series.items():
        rows = sorted(rows, key=lambda r: r["rate_tau_d"])
        x = np.array([r["rate_tau_d"] for r in rows])
        label = f"phi = {key[1]:g}" + (f", N = {key[0]}, {key[2]}" if len(multi) > 2 else "")
        for ax, col in ((axes[0], "minus_tau_xy"), (axes[1], "eta")):
            y = np.array([r[f"{col}_mean"] for r in rows])
            err = np.array([r[f"{col}_std"] if np.isfinite(r[f"{col}_std"]) else r[f"{col}_sem"] for r in rows])
            ok = np.isfinite(y) & (y > 0)
            ax.errorbar(x[ok], y[ok], yerr=np.where(np.isfinite(err[ok]), err[ok], 0), fmt="o-", ms=4, capsize=3,
                        color=colour[key[1]], label=label, lw=1)
        fit = by_series.get(key)
        if fit is not None and np.isfinite(fit["tau0"]):
            xs = np.geomspace(max(fit["rate_min"], x[x > 0].min() if (x > 0).any() else 1e-6), fit["rate_max"], 50)
            ys = fit["tau0"] + fit["k"] * xs
            style = "--" if fit["quality"] != "poor" else ":"
            axes[0].plot(xs[ys > 0], ys[ys > 0], style, color=colour[key[1]], lw=1)
    for ax, ylabel in ((axes[0], "-tau_xy / (sigma/<R>)"), (axes[1], "eta = -tau_xy / rate  (sigma tau_d/<R>)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("shear rate * tau_d")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, which="both")
        if ax.lines:
            ax.legend(fontsize=7)
    axes[0].set_title("flow curves (dashed: Bingham fit, dotted where poor)", fontsize=9)
    axes[1].set_title("viscosity", fontsize=9)
    ax = axes[2]
    fits = [b for b in tables["bingham"] if np.isfinite(b["tau0"])]
    if fits:
        for quality, marker, fill in (("ok", "o", True), ("untested", "s", True), ("poor", "o", False)):
            chosen = [b for b in fits if b["quality"] == quality]
            if chosen:
                ax.errorbar([b["gas_fraction"] for b in chosen], [b["tau0"] for b in chosen],
                            yerr=[b["tau0_err"] for b in chosen], fmt=marker, capsize=3, ms=6,
                            mfc=None if fill else "none", color="C0", label=f"Bingham fit ({quality})")
        phi = np.linspace(min(min(b["gas_fraction"] for b in fits), MASON_PHI_C) - 0.02,
                          max(b["gas_fraction"] for b in fits) + 0.02, 200)
        ax.plot(phi, mason_yield_stress(phi), "k--", lw=1, label="Mason et al.: 0.51 (phi - 0.62)^2")
        ax.axhline(0, color="grey", lw=0.5)
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no Bingham fit (fewer than 2 rates in the fit range)", ha="center", va="center",
                transform=ax.transAxes)
    lo, hi = tables["settings"].fit_rates
    ax.set_xlabel("gas fraction phi")
    ax.set_ylabel("tau0 / (sigma/<R>)")
    ax.set_title(f"yield stress: tau = tau0 + k rate over {lo:g} <= rate tau_d <= {hi:g}", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path
