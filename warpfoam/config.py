"""The engine's configuration: the systems to build (:class:`SystemSpec`)
and the static parameters of the engine (:class:`EngineConfig`: the
physics, the precision, the device, the skin, the observables, the guard;
how it runs is its ``tuning``, plan.Tuning, whose "auto" settings the
execution plan decides)."""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math

from .construction import SizeDistribution
from .device import resolve_precision
from .guard import GuardConfig
from .laws import ApproximateLaw, contact_law
from .observables import ObservableSet
from .plan import SPEED_SETTINGS, Tuning

INTEGRATORS = ("heun", "euler", "adaptive")


def finite_positive(value) -> bool:
    """A real number (not a bool) that is finite and > 0."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and value > 0 and math.isfinite(value)


def require(config, name: str, ok: bool, allowed: str):
    """Raise ValueError naming ``config``'s class, the field and its allowed range, unless ``ok``."""
    if not ok:
        raise ValueError(f"{type(config).__name__}.{name} must be {allowed}, got {getattr(config, name)!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class AdaptiveConfig:
    """The step-size control of the adaptive Heun integrator (adaptive.py).

    Each system of a batch takes its own steps Δt_b ≤ ``EngineConfig.dt``.
    A step's error estimate is the largest difference between Heun's and
    Euler's position of its bubbles, e_b = max_i ½|v_i* − v_i| Δt_b (⟨R⟩;
    it costs nothing beyond the step). A step with e_b ≤ ``tolerance`` is
    kept; the next is Δt_b × ``safety`` √(tolerance / e_b), held within
    [``shrink``, ``grow``] × Δt_b, and not grown where a contact number
    changed in the step (its velocities jumped: the estimate then
    measures the jump, not the smooth error it scales by).

    Attributes:
        tolerance: the largest error estimate of a kept step (⟨R⟩, > 0).
        dt_start: the first step of each system (τ_d, > 0; None: dt / 4).
        dt_min: a step that must fall below this stops the run with
            :class:`BlowUpError` (cause "step size"; τ_d, > 0).
        safety: in (0, 1) (below 1: a step made again is shorter than the one undone).
        grow: largest growth of one step (> 1).
        shrink: largest cut of one step, in (0, 1).
    """

    tolerance: float = 1e-4
    dt_start: float | None = None
    dt_min: float = 1e-6
    safety: float = 0.9
    grow: float = 2.0
    shrink: float = 0.2

    def __post_init__(self):
        require(self, "tolerance", finite_positive(self.tolerance), "a finite number > 0")
        require(self, "dt_start", self.dt_start is None or finite_positive(self.dt_start), "None or a finite number > 0")
        require(self, "dt_min", finite_positive(self.dt_min), "a finite number > 0")
        require(self, "safety", finite_positive(self.safety) and self.safety < 1, "in (0, 1)")
        require(self, "grow", finite_positive(self.grow) and self.grow > 1, "a finite number > 1")
        require(self, "shrink", finite_positive(self.shrink) and self.shrink < 1, "in (0, 1)")


@dataclasses.dataclass(frozen=True, kw_only=True)
class SystemSpec:
    """One system of a batch, built on an FCC lattice (§2).

    Attributes:
        n_bubbles: 4k³ (256, 500, 1372, …).
        gas_fraction: φ in (0, 2].
        distribution: "wide", "narrow", "monodisperse" or a SizeDistribution.
        seed: seeds the radii and their assignment to sites.
        shear_rate: initial γ̇ in 1/τ_d (protocols set it as they go).
    """

    n_bubbles: int = 256
    gas_fraction: float = 0.9
    distribution: str | SizeDistribution = "wide"
    seed: int = 0
    shear_rate: float = 0.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class EngineConfig:
    """Static parameters of the engine (not state).

    Attributes:
        law: "approximate" (eq. 9), "harmonic", or a law object.
        integrator: "heun" (the paper's trapezoidal predictor–corrector),
            "euler", or "adaptive": Heun with each system's step set from
            its own error estimate (``adaptive``, adaptive.py).
        dt: time step in τ_d (> 0). For "adaptive", the largest step, and
            the unit of ``Simulation.step``: step(n) advances every system
            by n·dt of time in as many steps as its tolerance needs.
        adaptive: the adaptive integrator's :class:`AdaptiveConfig`.
        drag: the drag constant b in units of F0 τ_d/⟨R⟩ (> 0; 1 by the
            choice of units).
        skin: extra reach of the Verlet list beyond contact (≥ 0, in ⟨R⟩);
            the list is rebuilt only when a pair left out could have come
            into contact. 0 rebuilds it at every evaluation (the plain path).
            "auto" (the default): 0.45 where the per-step kernels step
            with the device's decisions (``list_rebuilds``: large systems on
            a GPU, not system blocks), else 0.3;
            ``Simulation.skin`` says which. Any skin gives the same
            trajectory up to the order of the sums.
        precision: "float32" or "float64".
        device: "cpu", "cuda:0", … or "auto" / None.
        observables: what :meth:`Simulation.observe` reduces.
        guard: the blow-up guard (guard.py): a :class:`GuardConfig`, or
            True / False for the default limits / none. Where it trips,
            ``step`` and ``relax`` raise :class:`BlowUpError` with the state
            rolled back to the start of the stretch of steps in which it
            tripped.
        tuning: how the engine runs (plan.py, :class:`Tuning`): its speed
            settings, "auto" by default, and its implementation choices, the
            fastest measured; none changes the results beyond the order of
            floating-point sums. Each speed setting may also be given as a
            keyword here (``EngineConfig(graph=False)``: graphs off), which
            replaces the tuning's own; read them as ``config.tuning.graph``.

    Every "auto" is decided by :func:`~warpfoam.plan.resolve_plan` for the
    systems at hand; ``Simulation.plan`` holds the result.
    """

    law: object = dataclasses.field(default_factory=ApproximateLaw)
    integrator: str = "heun"
    dt: float = 0.01
    adaptive: AdaptiveConfig = dataclasses.field(default_factory=AdaptiveConfig)
    drag: float = 1.0
    skin: float | str = "auto"
    precision: str = "float32"
    device: str | None = None
    observables: ObservableSet = dataclasses.field(default_factory=ObservableSet)
    guard: GuardConfig | bool = dataclasses.field(default_factory=GuardConfig)
    tuning: Tuning = dataclasses.field(default_factory=Tuning)

    def __getattr__(self, name):
        if name in SPEED_SETTINGS:
            raise AttributeError(f"EngineConfig.{name} is a speed setting of its tuning: read config.tuning.{name}")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __post_init__(self):
        object.__setattr__(self, "law", contact_law(self.law))
        if not isinstance(self.tuning, Tuning):
            raise ValueError(f"tuning must be a warpfoam.plan.Tuning, got {self.tuning!r}")
        if isinstance(self.guard, bool):
            object.__setattr__(self, "guard", GuardConfig(enabled=self.guard))
        if not isinstance(self.guard, GuardConfig):
            raise ValueError(f"guard must be a GuardConfig, True or False, got {self.guard!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {self.integrator!r}")
        if not isinstance(self.adaptive, AdaptiveConfig):
            raise ValueError(f"adaptive must be a warpfoam.config.AdaptiveConfig, got {self.adaptive!r}")
        if self.integrator == "adaptive" and not self.adaptive.dt_min < self.dt:
            raise ValueError(f"adaptive.dt_min must be < dt (the largest adaptive step) = {self.dt!r}, got "
                             f"{self.adaptive.dt_min!r}")
        for name in ("dt", "drag"):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, (int, float))
                    or not (value > 0 and math.isfinite(value))):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        skin = self.skin
        if skin != "auto" and (isinstance(skin, bool) or not isinstance(skin, (int, float))
                               or not 0 <= skin < math.inf):
            raise ValueError(f"skin must be 'auto' or a finite number >= 0, got {self.skin!r}")
        resolve_precision(self.precision)
        if self.tuning.list_rebuilds == "device" and self.skin == 0:
            raise ValueError("list_rebuilds='device' needs skin > 0 (skin = 0 rebuilds at every evaluation)")

    @classmethod
    def preset(cls, accuracy: str, *, shear_rate: float = 0.0, **overrides):
        """An engine set up by an accuracy preset (``warpfoam.presets``:
        "quick", "production", "accurate", "reference"): its law, precision,
        integrator and Δt for a run whose largest |γ̇τ_d| is ``shear_rate``;
        ``overrides`` (any other field too) win over the preset's."""
        from .presets import engine_settings

        return cls(**{**engine_settings(accuracy, shear_rate), **overrides})


def _with_speed_keywords(cls):
    """``cls(graph=False, …)`` as shorthand for ``cls(tuning=Tuning(graph=False, …))``
    (the speed settings of plan.Tuning; given with a ``tuning``, they replace its own)."""
    init = cls.__init__

    @functools.wraps(init)
    def __init__(self, **kwargs):
        speed = {name: kwargs.pop(name) for name in SPEED_SETTINGS if name in kwargs}
        if speed:
            tuning = kwargs.get("tuning", Tuning())
            if not isinstance(tuning, Tuning):
                raise ValueError(f"tuning must be a warpfoam.plan.Tuning, got {tuning!r}")
            kwargs["tuning"] = dataclasses.replace(tuning, **speed)
        init(self, **kwargs)

    signature = inspect.signature(init)
    extra = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None) for name in SPEED_SETTINGS]
    __init__.__signature__ = signature.replace(parameters=[*signature.parameters.values(), *extra])
    cls.__init__ = __init__
    return cls


_with_speed_keywords(EngineConfig)
