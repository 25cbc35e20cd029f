"""Scenes: one run described in a TOML file, parsed into frozen dataclasses.

A scene has the sections ``[system]``, ``[law]``, ``[dynamics]``,
``[record]``, ``[run]`` and an ordered list of ``[[protocol]]`` stages. Every
key is validated; an unknown key, a wrong type or a value out of range raises
:class:`SceneError`, whose message names the file, the key and what is
allowed. See ``docs/scenes.md`` for the full reference and ``scenes/`` for
examples.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from .construction import PRESETS, SizeDistribution, fcc_cells

OBSERVABLE_NAMES = ("stress", "energy", "contacts", "histogram", "max_force", "dissipation")
DEFAULT_OBSERVABLES = ("stress", "energy", "contacts", "max_force")


class SceneError(ValueError):
    """A scene that cannot be run; ``str()`` is one line: file: key: problem."""

    def __init__(self, source: str, key: str, problem: str):
        self.source, self.key, self.problem = source, key, problem
        super().__init__(f"{source}: {key}: {problem}")


# --- the sections ---------------------------------------------------------

@dataclasses.dataclass(frozen=True, kw_only=True)
class SystemSection:
    n_bubbles: int = 256
    gas_fraction: float = 0.9
    distribution: str | SizeDistribution = "wide"
    seed: int = 0


@dataclasses.dataclass(frozen=True, kw_only=True)
class LawSection:
    name: str = "approximate"
    n_min: int = 2
    n_max: int = 20
    constants: str = "fit"


@dataclasses.dataclass(frozen=True, kw_only=True)
class DynamicsSection:
    integrator: str = "heun"
    dt: float = 0.02
    skin: float | str = "auto"
    tolerance: float = 1e-4  # the adaptive integrator's (config.AdaptiveConfig), ⟨R⟩ a step


@dataclasses.dataclass(frozen=True, kw_only=True)
class RecordSection:
    every: int = 10
    observables: tuple[str, ...] = DEFAULT_OBSERVABLES
    trajectory_every: int = 0
    contact_numbers: bool = False
    checkpoint_every: int | str = "auto"


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunSection:
    device: str = "auto"
    precision: str = "float32"
    output: str = ""
    plot: bool = True
    accuracy: str = ""  # a preset (warpfoam.presets) that supplied the law, precision, integrator, Δt not given


@dataclasses.dataclass(frozen=True, kw_only=True)
class GuardSection:
    """The blow-up guard (warpfoam.guard): ``max_overlap`` 0 takes the law's own limit."""

    enabled: bool = True
    max_overlap: float = 0.0
    max_step_fraction: float = 1.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class EquilibrateStage:
    kind: str = "equilibrate"
    tolerance: float = 1e-4
    max_steps: int = 50_000
    time_step: float = 0.1
    max_displacement: float = 0.02
    check_every: int = 100


@dataclasses.dataclass(frozen=True, kw_only=True)
class ShearStage:
    kind: str = "shear"
    shear_rate: float = 0.1
    strain: float = 1.0
    warmup_strain: float = 0.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class FlowCurveStage:
    kind: str = "flow_curve"
    shear_rates: tuple[float, ...] = (1.0, 0.1, 0.01)
    strain: float = 1.0
    warmup_strain: float = 0.5


STAGES = {"equilibrate": EquilibrateStage, "shear": ShearStage, "flow_curve": FlowCurveStage}


@dataclasses.dataclass(frozen=True, kw_only=True)
class Scene:
    system: SystemSection = SystemSection()
    law: LawSection = LawSection()
    dynamics: DynamicsSection = DynamicsSection()
    record: RecordSection = RecordSection()
    run: RunSection = RunSection()
    guard: GuardSection = GuardSection()
    protocol: tuple = (EquilibrateStage(), ShearStage())
    source: str = dataclasses.field(default="<scene>", compare=False)

    def to_dict(self) -> dict:
        """The resolved scene as plain TOML-able data (every key explicit)."""
        out = {}
        for name in ("system", "law", "dynamics", "record", "run", "guard"):
            section = dataclasses.asdict(getattr(self, name))
            out[name] = {k: _plain(v) for k, v in section.items()}
        if not out["run"]["accuracy"]:
            del out["run"]["accuracy"]  # no preset: the key is not written
        if out["dynamics"]["integrator"] != "adaptive":
            del out["dynamics"]["tolerance"]  # the adaptive integrator's alone
        out["protocol"] = [{k: _plain(v) for k, v in dataclasses.asdict(s).items()} for s in self.protocol]
        return out

    def to_toml(self) -> str:
        import tomli_w  # only needed to write scenes

        return tomli_w.dumps(self.to_dict())

    def output_name(self) -> str:
        """The H5MD file's name: ``run.output``, else the scene file's stem
        with ``.h5md`` (the extension MDAnalysis recognises)."""
        if self.run.output:
            return self.run.output
        return self.output_stem() + ".h5md"

    def output_stem(self) -> str:
        if self.run.output:
            return os.path.splitext(self.run.output)[0]
        return os.path.splitext(os.path.basename(self.source))[0] if self.source != "<scene>" else "run"


#: keys that do not change a run's results, left out of :func:`results_hash`:
#: where it runs, whether it plots, the Verlet skin (speed only) and how often
#: it checkpoints
NOT_IN_RESULTS = {"run": ("device", "plot", "accuracy"), "dynamics": ("skin",), "record": ("checkpoint_every",),
                  "guard": ("enabled", "max_overlap", "max_step_fraction")}


#: keys added after scenes were first hashed, and their defaults: left out of
#: the hash at their default, so that earlier runs' hashes (their files',
#: their studies') stay what they were
ADDED_KEYS = {"law": {"constants": "fit"}, "dynamics": {"tolerance": 1e-4}}


def results_hash(scene: Scene) -> str:
    """sha256 of the resolved scene as canonical JSON, without the keys of
    :data:`NOT_IN_RESULTS` (nor those of :data:`ADDED_KEYS` at their
    defaults): two scenes with the same hash compute the same run."""
    data = scene.to_dict()
    for section, defaults in ADDED_KEYS.items():
        for key, default in defaults.items():
            if data.get(section, {}).get(key, default) == default:
                data.get(section, {}).pop(key, None)
    for section, keys in NOT_IN_RESULTS.items():
        for key in keys:
            data[section].pop(key, None)
        if not data[section]:
            del data[section]  # (scenes written before the section existed hash as before)
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _plain(value):
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, dict):  # a SizeDistribution after asdict
        return dict(value)
    return value


# --- parsing and validation -----------------------------------------------

class _Section:
    """Reads one table, checking each key as it is taken."""

    def __init__(self, source, prefix, table):
        self.source, self.prefix = source, prefix
        if not isinstance(table, dict):
            raise SceneError(source, prefix, f"must be a table, got {type(table).__name__}")
        self.table = dict(table)
        self.used = set()

    def key(self, name):
        return f"{self.prefix}.{name}"

    def fail(self, name, problem):
        raise SceneError(self.source, self.key(name), problem)

    def get(self, name, default, kind):
        self.used.add(name)
        value = self.table.get(name, default)
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                self.fail(name, f"must be a number, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                self.fail(name, f"must be finite, got {value!r}")
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(name, f"must be an integer, got {value!r}")
        elif kind is bool:
            if not isinstance(value, bool):
                self.fail(name, f"must be true or false, got {value!r}")
        elif kind is str:
            if not isinstance(value, str):
                self.fail(name, f"must be a string, got {value!r}")
        return value

    def number(self, name, default, *, low=None, high=None, low_open=False, kind=float):
        value = self.get(name, default, kind)
        lo_ok = low is None or (value > low if low_open else value >= low)
        hi_ok = high is None or value <= high
        if not (lo_ok and hi_ok):
            lo = "" if low is None else ("(" if low_open else "[") + f"{low}"
            hi = "∞)" if high is None else f"{high}]"
            self.fail(name, f"must be in {lo}, {hi}, got {value!r}")
        return value

    def number_or_auto(self, name, default, **limits):
        """``number``, or the string "auto" (the engine's choice)."""
        if self.table.get(name, default) == "auto":
            self.used.add(name)
            return "auto"
        if isinstance(self.table.get(name), str):
            self.fail(name, f"must be 'auto' or a number, got {self.table[name]!r}")
        return self.number(name, default, **limits)

    def choice(self, name, default, allowed):
        value = self.get(name, default, str)
        if value not in allowed:
            self.fail(name, f"must be one of {', '.join(repr(a) for a in allowed)}, got {value!r}")
        return value

    def done(self):
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            allowed = ", ".join(sorted(self.used))
            self.fail(unknown[0], f"unknown key; allowed keys here: {allowed}")


def _system(source, table):
    s = _Section(source, "system", table)
    n = s.get("n_bubbles", SystemSection.n_bubbles, int)
    try:
        fcc_cells(n)
    except ValueError as err:
        s.fail("n_bubbles", str(err).replace("n_bubbles ", ""))
    phi = s.number("gas_fraction", SystemSection.gas_fraction, low=0.0, low_open=True, high=2.0)
    s.used.add("distribution")
    dist = s.table.get("distribution", SystemSection.distribution)
    if isinstance(dist, str):
        if dist not in PRESETS:
            s.fail("distribution", f"must be one of {', '.join(repr(p) for p in PRESETS)} or a table "
                                   f"{{relative_width, truncation, minimum_radius}}, got {dist!r}")
    elif isinstance(dist, dict):
        d = _Section(source, "system.distribution", dist)
        width = d.number("relative_width", 0.25, low=0.0, high=1.0)
        trunc = d.number("truncation", 3.0, low=0.0, low_open=True)
        rmin = d.number("minimum_radius", 0.05, low=0.0, low_open=True, high=0.99)
        d.done()
        dist = SizeDistribution(relative_width=width, truncation=trunc, minimum_radius=rmin)
    else:
        s.fail("distribution", f"must be a preset name or a table, got {dist!r}")
    seed = s.number("seed", SystemSection.seed, low=0, kind=int)
    s.done()
    return SystemSection(n_bubbles=n, gas_fraction=phi, distribution=dist, seed=seed)


def _law(source, table):
    s = _Section(source, "law", table)
    name = s.choice("name", LawSection.name, ("approximate", "rigorous", "harmonic"))
    n_min = s.number("n_min", LawSection.n_min, low=1, high=26, kind=int)
    n_max = s.number("n_max", LawSection.n_max, low=1, high=26, kind=int)
    if n_min > n_max:
        s.fail("n_max", f"must be >= law.n_min = {n_min}, got {n_max}")
    constants = s.choice("constants", LawSection.constants, ("fit", "table"))
    if constants != "fit" and name == "harmonic":
        s.fail("constants", f"is c(n), α(n)'s source: law.name = 'harmonic' has none (only 'approximate' and "
                            f"'rigorous' take it), got {constants!r}")
    s.done()
    return LawSection(name=name, n_min=n_min, n_max=n_max, constants=constants)


def _dynamics(source, table):
    s = _Section(source, "dynamics", table)
    integrator = s.choice("integrator", DynamicsSection.integrator, ("heun", "euler", "adaptive"))
    if "tolerance" in s.table and integrator != "adaptive":
        s.fail("tolerance", f"is the adaptive integrator's: it needs dynamics.integrator = 'adaptive', got "
                            f"{integrator!r}")
    out = DynamicsSection(
        integrator=integrator,
        dt=s.number("dt", DynamicsSection.dt, low=0.0, low_open=True, high=10.0),
        skin=s.number_or_auto("skin", DynamicsSection.skin, low=0.0, high=5.0),
        tolerance=s.number("tolerance", DynamicsSection.tolerance, low=0.0, low_open=True, high=1.0),
    )
    s.done()
    return out


def _record(source, table):
    s = _Section(source, "record", table)
    every = s.number("every", RecordSection.every, low=1, kind=int)
    s.used.add("observables")
    names = s.table.get("observables", list(RecordSection.observables))
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        s.fail("observables", f"must be a list of names from {', '.join(OBSERVABLE_NAMES)}, got {names!r}")
    for n in names:
        if n not in OBSERVABLE_NAMES:
            s.fail("observables", f"unknown observable {n!r}; allowed: {', '.join(OBSERVABLE_NAMES)}")
    out = RecordSection(
        every=every,
        observables=tuple(n for n in OBSERVABLE_NAMES if n in names),
        trajectory_every=s.number("trajectory_every", 0, low=0, kind=int),
        contact_numbers=s.get("contact_numbers", False, bool),
        checkpoint_every=_checkpoint_every(s),
    )
    s.done()
    return out


def _checkpoint_every(s):
    if s.table.get("checkpoint_every", "auto") == "auto":
        s.used.add("checkpoint_every")
        return "auto"
    if isinstance(s.table.get("checkpoint_every"), str):
        s.fail("checkpoint_every", f"must be 'auto' or an integer >= 0, got {s.table['checkpoint_every']!r}")
    return s.number("checkpoint_every", 0, low=0, kind=int)


def _run(source, table):
    s = _Section(source, "run", table)
    device = s.get("device", RunSection.device, str)
    if not (device in ("auto", "cpu", "cuda") or (device.startswith("cuda:") and device[5:].isdigit())):
        s.fail("device", f"must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    precision = s.choice("precision", RunSection.precision, ("float32", "float64"))
    output = s.get("output", "", str)
    if output and (os.path.isabs(output) or os.sep in output or not output.endswith((".h5md", ".h5"))
                   or output in (".h5md", ".h5") or output.endswith(".checkpoint.h5")):
        s.fail("output", f"must be a file name ending in .h5md or .h5 (placed in --out DIR), got {output!r}")
    accuracy = ""
    if "accuracy" in s.table:
        from .presets import ACCURACY

        accuracy = s.choice("accuracy", "production", ACCURACY)
    out = RunSection(device=device, precision=precision, output=output, plot=s.get("plot", True, bool),
                     accuracy=accuracy)
    s.done()
    return out


def _with_preset(scene, data):
    """``scene`` with what its accuracy preset supplies: the law's name, the
    precision, the integrator and Δt, each where the scene does not give it;
    Δt for the largest shear rate of its protocol."""
    from .presets import preset

    p = preset(scene.run.accuracy)
    rate = max((abs(r) for stage in scene.protocol for r in _stage_rates(stage)), default=0.0)
    given = {section: set(data.get(section, {}) or {}) for section in ("law", "run", "dynamics")}
    law = scene.law if "name" in given["law"] else dataclasses.replace(scene.law, name=p.law)
    run = scene.run if "precision" in given["run"] else dataclasses.replace(scene.run, precision=p.precision)
    dynamics = scene.dynamics
    if "integrator" not in given["dynamics"]:
        dynamics = dataclasses.replace(dynamics, integrator=p.integrator)
    if "dt" not in given["dynamics"]:
        dynamics = dataclasses.replace(dynamics, dt=p.dt(rate))
    return dataclasses.replace(scene, law=law, run=run, dynamics=dynamics)


def _guard(source, table):
    s = _Section(source, "guard", table)
    out = GuardSection(
        enabled=s.get("enabled", True, bool),
        max_overlap=s.number("max_overlap", 0.0, low=0.0, high=0.99),
        max_step_fraction=s.number("max_step_fraction", 1.0, low=0.0, low_open=True, high=1.0),
    )
    s.done()
    return out


def _stage(source, index, table):
    prefix = f"protocol[{index}]"
    if not isinstance(table, dict):
        raise SceneError(source, prefix, "must be a table")
    kind = table.get("kind")
    if kind not in STAGES:
        raise SceneError(source, f"{prefix}.kind", f"must be one of {', '.join(repr(k) for k in STAGES)}, got {kind!r}")
    s = _Section(source, prefix, table)
    s.used.add("kind")
    if kind == "equilibrate":
        out = EquilibrateStage(
            tolerance=s.number("tolerance", 1e-4, low=0.0, low_open=True),
            max_steps=s.number("max_steps", 50_000, low=1, kind=int),
            time_step=s.number("time_step", 0.1, low=0.0, low_open=True, high=10.0),
            max_displacement=s.number("max_displacement", 0.02, low=0.0, low_open=True, high=1.0),
            check_every=s.number("check_every", 100, low=1, kind=int),
        )
    elif kind == "shear":
        rate = s.number("shear_rate", 0.1)
        if rate == 0.0:
            s.fail("shear_rate", "must be non-zero (use an equilibrate stage for γ̇ = 0)")
        out = ShearStage(shear_rate=rate, strain=s.number("strain", 1.0, low=0.0, low_open=True),
                         warmup_strain=s.number("warmup_strain", 0.0, low=0.0))
    else:
        s.used.add("shear_rates")
        rates = s.table.get("shear_rates", list(FlowCurveStage.shear_rates))
        if (not isinstance(rates, list) or not rates
                or not all(isinstance(r, (int, float)) and not isinstance(r, bool) for r in rates)):
            s.fail("shear_rates", f"must be a non-empty list of numbers, got {rates!r}")
        if any(r == 0 or not math.isfinite(r) for r in rates):
            s.fail("shear_rates", f"must all be finite and non-zero, got {rates!r}")
        out = FlowCurveStage(shear_rates=tuple(float(r) for r in rates),
                             strain=s.number("strain", 1.0, low=0.0, low_open=True),
                             warmup_strain=s.number("warmup_strain", 0.5, low=0.0))
    s.done()
    return out


SECTIONS = ("system", "law", "dynamics", "record", "run", "guard", "protocol")


def scene_from_dict(data: dict, source: str = "<scene>") -> Scene:
    """Validate plain data (as read from TOML) into a :class:`Scene`."""
    if not isinstance(data, dict):
        raise SceneError(source, "<top>", "must be a table")
    for key in data:
        if key not in SECTIONS:
            raise SceneError(source, key, f"unknown section; allowed: {', '.join(SECTIONS)}")
    stages = data.get("protocol", None)
    if stages is None:
        raise SceneError(source, "protocol", "missing: give at least one [[protocol]] stage")
    if not isinstance(stages, list) or not stages:
        raise SceneError(source, "protocol", "must be a non-empty array of tables [[protocol]]")
    scene = Scene(
        system=_system(source, data.get("system", {})),
        law=_law(source, data.get("law", {})),
        dynamics=_dynamics(source, data.get("dynamics", {})),
        record=_record(source, data.get("record", {})),
        run=_run(source, data.get("run", {})),
        guard=_guard(source, data.get("guard", {})),
        protocol=tuple(_stage(source, k, t) for k, t in enumerate(stages)),
        source=source,
    )
    if scene.run.accuracy:
        scene = _with_preset(scene, data)
    every = scene.record.checkpoint_every
    if every != "auto" and every and every % scene.record.every:
        raise SceneError(source, "record.checkpoint_every",
                         f"must be a multiple of record.every = {scene.record.every}, got {scene.record.checkpoint_every}")
    _check_step_counts(scene)
    return scene


#: the most steps one stage (or one rate of a flow curve) may take: 1e9 steps
#: of N = 256 are about five hours on an H100 and months on a CPU
MAX_STAGE_STEPS = 10**9

#: Δt and γ̇Δt past which a scene is warned, from runs measured stable (N =
#: 256, φ = 0.95, 3 seeds, strain 3, the guard watching; docs/engine.md, "The
#: blow-up guard"): law (9) was stable at Δt = 0.07 and tripped at 0.1
#: (γ̇τ_d = 0.1); it tripped at γ̇Δt = 0.06 at γ̇τ_d = 3 and was stable at
#: 0.075 at γ̇τ_d = 10 — 0.02 is a conservative bound below the trip, not the
#: largest stable value. Durian's law was stable to Δt = 1 and γ̇Δt = 0.5
STABLE_STEPS = {"approximate": {"dt": 0.05, "strain_per_step": 0.02},
                # the same faces' stiffness, split between the two bubbles: not measured apart, law (9)'s bounds
                "rigorous": {"dt": 0.05, "strain_per_step": 0.02},
                "harmonic": {"dt": 1.0, "strain_per_step": 0.5}}
#: a strain of this much per step moves the Lees–Edwards image by a whole box
#: in a step or two: no law's dynamics can work there
MAX_STRAIN_PER_STEP = 1.0


def _stage_rates(stage):
    if stage.kind == "shear":
        return [stage.shear_rate]
    if stage.kind == "flow_curve":
        return list(stage.shear_rates)
    return []


def _check_step_counts(scene: Scene):
    """Refuse a stage whose steps are beyond any budget, or whose strain per
    step cannot work; the key and the numbers in the message."""
    dt = scene.dynamics.dt
    for index, stage in enumerate(scene.protocol):
        prefix = f"protocol[{index}]"
        if stage.kind == "equilibrate":
            if stage.max_steps > MAX_STAGE_STEPS:
                raise SceneError(scene.source, f"{prefix}.max_steps",
                                 f"must be <= {MAX_STAGE_STEPS:.0e}, got {stage.max_steps}")
            continue
        key = "shear_rate" if stage.kind == "shear" else "shear_rates"
        for rate in _stage_rates(stage):
            per_step = abs(rate) * dt
            if per_step >= MAX_STRAIN_PER_STEP:
                raise SceneError(scene.source, f"{prefix}.{key}",
                                 f"a strain of {per_step:g} per step (|shear_rate| {abs(rate):g} x dynamics.dt "
                                 f"{dt:g}) cannot work; it must be < {MAX_STRAIN_PER_STEP:g}")
            for what, strain in (("strain", stage.strain), ("warmup_strain", stage.warmup_strain)):
                steps = strain / per_step if per_step > 0 else math.inf  # a rate below the float range
                if steps > MAX_STAGE_STEPS:
                    raise SceneError(scene.source, f"{prefix}.{what}",
                                     f"{what} {strain:g} at |shear_rate| {abs(rate):g} with dt {dt:g} is "
                                     f"{steps:.3g} steps; at most {MAX_STAGE_STEPS:.0e} are allowed")


def stability_warnings(scene: Scene) -> list[str]:
    """One line for each stage whose Δt or γ̇Δt is past what was measured
    stable for the scene's law (``STABLE_STEPS``): the run may still work,
    and the blow-up guard stops it if it does not. None for the adaptive
    integrator, whose dt is only its largest step (it shortens its own)."""
    limits = STABLE_STEPS.get(scene.law.name)
    if limits is None or scene.dynamics.integrator == "adaptive":
        return []
    dt = scene.dynamics.dt
    out = []
    if dt > limits["dt"] and any(stage.kind != "equilibrate" for stage in scene.protocol):
        out.append(f"{scene.source}: dynamics.dt = {dt:g} is longer than the {limits['dt']:g} measured stable for "
                   f"law {scene.law.name!r}; the blow-up guard stops the run if it runs away")
    for index, stage in enumerate(scene.protocol):
        for rate in _stage_rates(stage):
            if abs(rate) * dt > limits["strain_per_step"]:
                out.append(f"{scene.source}: protocol[{index}]: shear_rate {rate:g} x dt {dt:g} = "
                           f"{abs(rate) * dt:g} strain per step is more than the {limits['strain_per_step']:g} "
                           f"measured stable for law {scene.law.name!r}: use dt <= "
                           f"{limits['strain_per_step'] / abs(rate):.3g}")
    return out


def load_scene(path) -> Scene:
    """Read and validate a scene file."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise SceneError(path, "<file>", "is a folder, not a scene file")
    if not os.path.isfile(path):
        raise SceneError(path, "<file>", "no such file")
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as err:
        raise SceneError(path, "<file>", f"cannot be read: {err.strerror or err}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SceneError(path, "<file>", "not a text file (a scene is TOML text in UTF-8)") from None
    if "\x00" in text:
        raise SceneError(path, "<file>", "not a text file (it holds NUL bytes; a scene is TOML text)")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(path, "<toml>", f"not valid TOML: {str(err).splitlines()[0]}") from None
    return scene_from_dict(data, source=path)


def scene_from_toml(text: str, source: str = "<scene>") -> Scene:
    return scene_from_dict(tomllib.loads(text), source=source)


def engine_config(scene: Scene, device: str | None = None):
    """The :class:`~warpfoam.config.EngineConfig` a scene asks for."""
    from .guard import GuardConfig
    from .laws import ApproximateLaw, HarmonicLaw, RigorousLaw
    from .observables import ObservableSet
    from .config import AdaptiveConfig, EngineConfig

    laws = {"approximate": ApproximateLaw, "rigorous": RigorousLaw}
    law = (laws[scene.law.name](n_min=scene.law.n_min, n_max=scene.law.n_max, constants=scene.law.constants)
           if scene.law.name in laws else HarmonicLaw())
    wanted = set(scene.record.observables)
    observables = ObservableSet(**{name: name in wanted for name in OBSERVABLE_NAMES})
    g = scene.guard
    guard = GuardConfig(enabled=g.enabled, max_overlap=g.max_overlap or None, max_step_fraction=g.max_step_fraction)
    return EngineConfig(law=law, integrator=scene.dynamics.integrator, dt=scene.dynamics.dt,
                        adaptive=AdaptiveConfig(tolerance=scene.dynamics.tolerance), skin=scene.dynamics.skin, precision=scene.run.precision,
                        device=device or scene.run.device, observables=observables, guard=guard)


def system_spec(scene: Scene):
    from .config import SystemSpec

    s = scene.system
    return SystemSpec(n_bubbles=s.n_bubbles, gas_fraction=s.gas_fraction, distribution=s.distribution, seed=s.seed)

