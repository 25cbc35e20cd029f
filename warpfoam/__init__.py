"""warpfoam: the 3D bubble-dynamics model of sheared wet foams in NVIDIA Warp."""

__version__ = "0.1.0"

from .guard import BlowUpError, GuardConfig  # noqa: E402
from .construction import MONODISPERSE, NARROW, WIDE, SizeDistribution, fcc_system  # noqa: E402
from .laws import ApproximateLaw, HarmonicLaw, RigorousLaw  # noqa: E402
from .observables import ObservableSet  # noqa: E402
from .protocols import equilibrate, shear  # noqa: E402
from .config import EngineConfig, SystemSpec  # noqa: E402
from .simulation import Simulation  # noqa: E402
from .presets import ACCURACY, PRESETS  # noqa: E402

__all__ = [
    "ACCURACY", "PRESETS", "ApproximateLaw", "BlowUpError", "EngineConfig", "GuardConfig", "HarmonicLaw", "MONODISPERSE", "NARROW", "ObservableSet",
    "RigorousLaw", "Simulation",
    "SizeDistribution", "SystemSpec", "WIDE", "equilibrate", "fcc_system", "shear",
]
