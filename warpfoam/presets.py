"""Accuracy presets: the contact law, precision, integrator and time step
chosen together by name, from the measurement in docs/ACCURACY.md
(`scripts/tradeoffs.py`).

========== ============== ========= ========== ==============================
preset     law            precision integrator Δt
========== ============== ========= ========== ==============================
quick      (9)            float32   Heun       2 × min(0.02, 0.01/γ̇τ_d)
production (9)            float32   Heun       min(0.02, 0.01/γ̇τ_d)
accurate   rigorous (5–8) float32   Heun       min(0.02, 0.01/γ̇τ_d)
reference  rigorous (5–8) float64   Heun       ¼ × min(0.02, 0.01/γ̇τ_d)
========== ============== ========= ========== ==============================

γ̇τ_d is the largest shear rate the run takes (0.02 where it takes none).
``production`` is the paper's model at the reproduction's time step;
``reference`` is what the other presets are measured against; ``accurate``
is within 1 % of it on every time average measured, ``production`` is not:
law (9) itself differs from the rigorous law by 1–3 % in −τ_xy and the
energy (docs/ACCURACY.md has the numbers and their cost).
"""

from __future__ import annotations

import dataclasses

#: the presets' names, cheapest first
ACCURACY = ("quick", "production", "accurate", "reference")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Preset:
    """One preset: the law's name, the precision, the integrator and the
    factor of the rate's time step min(0.02, 0.01/γ̇τ_d)."""

    law: str
    precision: str
    integrator: str
    dt_factor: float

    def dt(self, shear_rate: float = 0.0) -> float:
        """Δt for a run whose largest |γ̇τ_d| is ``shear_rate``."""
        rate = abs(float(shear_rate))
        return self.dt_factor * (min(0.02, 0.01 / rate) if rate > 0 else 0.02)


PRESETS = {
    "quick": Preset(law="approximate", precision="float32", integrator="heun", dt_factor=2.0),
    "production": Preset(law="approximate", precision="float32", integrator="heun", dt_factor=1.0),
    "accurate": Preset(law="rigorous", precision="float32", integrator="heun", dt_factor=1.0),
    "reference": Preset(law="rigorous", precision="float64", integrator="heun", dt_factor=0.25),
}


def preset(name: str) -> Preset:
    """The preset called ``name`` (one of :data:`ACCURACY`)."""
    if name not in PRESETS:
        raise ValueError(f"accuracy must be one of {ACCURACY}, got {name!r}")
    return PRESETS[name]


def engine_settings(name: str, shear_rate: float = 0.0) -> dict:
    """EngineConfig keywords of preset ``name`` for a run whose largest
    |γ̇τ_d| is ``shear_rate``: law, precision, integrator, dt."""
    p = preset(name)
    return {"law": p.law, "precision": p.precision, "integrator": p.integrator, "dt": p.dt(shear_rate)}
