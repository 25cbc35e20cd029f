"""Initial states: FCC lattice, polydisperse radii, box scaled to a gas fraction.

Following §2 of the paper: 4k³ bubbles on a face-centred-cubic lattice, radii
drawn from a normal distribution and assigned to sites at random, and the
lattice scaled so that the box holds the target gas fraction

    φ = Σ_i (4/3) π R_i³ / L³    (overlaps counted twice; φ > 1 is allowed).

Radii are in units of the mean radius ⟨R⟩: after drawing, they are rescaled
so that their *sample* mean is exactly 1 (so ⟨R⟩ is the sample mean of each
system, and F0 = σ⟨R⟩ = 1, τ_d = b⟨R⟩/F0 = 1).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True, kw_only=True)
class SizeDistribution:
    """A truncated normal distribution of bubble radii.

    Attributes:
        relative_width: standard deviation over mean, σ_R/⟨R⟩ (≥ 0).
        truncation: radii are drawn within mean ± ``truncation`` standard
            deviations (rejection sampling), and never below
            ``minimum_radius``.
        minimum_radius: floor on the drawn radius, in units of the mean
            (> 0), so that no radius is zero or negative.
    """

    relative_width: float = 0.25
    truncation: float = 3.0
    minimum_radius: float = 0.05

    def __post_init__(self):
        if not (self.relative_width >= 0.0 and math.isfinite(self.relative_width)) or self.relative_width > 1.0:
            raise ValueError(f"relative_width must be in [0, 1], got {self.relative_width!r}")
        if not self.truncation > 0.0:
            raise ValueError(f"truncation must be > 0 standard deviations, got {self.truncation!r}")
        if not 0.0 < self.minimum_radius < 1.0:
            raise ValueError(f"minimum_radius must be in (0, 1) mean radii, got {self.minimum_radius!r}")

    def sample(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """Draw ``count`` radii, rescaled to a sample mean of exactly 1."""
        lo = max(self.minimum_radius, 1.0 - self.truncation * self.relative_width)
        hi = 1.0 + self.truncation * self.relative_width
        radii = np.empty(0)
        while radii.size < count:
            draw = rng.normal(1.0, self.relative_width, size=2 * count + 16)
            radii = np.concatenate([radii, draw[(draw >= lo) & (draw <= hi)]])
        radii = radii[:count]
        return radii / radii.mean()


#: The paper's distribution (1): wide. Its width is shown only as a figure;
#: warpfoam uses a relative standard deviation of 0.25.
WIDE = SizeDistribution(relative_width=0.25)
#: The paper's distribution (2): narrow, relative standard deviation 0.05.
NARROW = SizeDistribution(relative_width=0.05)
#: Monodisperse bubbles (all radii 1).
MONODISPERSE = SizeDistribution(relative_width=0.0)

PRESETS = {"wide": WIDE, "narrow": NARROW, "monodisperse": MONODISPERSE}


def size_distribution(spec) -> SizeDistribution:
    """A :class:`SizeDistribution` from a preset name or an instance."""
    if isinstance(spec, SizeDistribution):
        return spec
    if isinstance(spec, str) and spec in PRESETS:
        return PRESETS[spec]
    raise ValueError(f"size distribution must be one of {sorted(PRESETS)} or a SizeDistribution, got {spec!r}")


def fcc_cells(n_bubbles: int) -> int:
    """k such that ``n_bubbles == 4 k³``; ValueError otherwise."""
    if isinstance(n_bubbles, bool) or not isinstance(n_bubbles, (int, np.integer)) or n_bubbles <= 0:
        raise ValueError(f"n_bubbles must be a positive integer 4k³ (4, 32, 108, 256, 500, …), got {n_bubbles!r}")
    k = round((n_bubbles / 4) ** (1.0 / 3.0))
    if 4 * k**3 != n_bubbles:
        k_lo = max(1, int(math.floor((n_bubbles / 4) ** (1.0 / 3.0) + 1e-9)))
        near = sorted({4 * k_lo**3, 4 * (k_lo + 1) ** 3})
        raise ValueError(f"n_bubbles must be 4k³ for an FCC lattice, got {n_bubbles}; nearest: {near}")
    return k


def fcc_lattice(k: int) -> np.ndarray:
    """Sites of a k×k×k FCC lattice of unit cubic cells, shape (4k³, 3)."""
    basis = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5], [0.0, 0.5, 0.5]])
    cells = np.stack(np.meshgrid(np.arange(k), np.arange(k), np.arange(k), indexing="ij"), axis=-1).reshape(-1, 3)
    # a quarter-cell shift keeps every site off the faces at 0 and L
    return (cells[:, None, :] + basis[None, :, :] + 0.25).reshape(-1, 3)


def box_length_for(radii: np.ndarray, gas_fraction: float) -> float:
    """Side L of the cube in which ``radii`` have gas fraction ``gas_fraction``."""
    return float((np.sum(4.0 / 3.0 * np.pi * radii**3) / gas_fraction) ** (1.0 / 3.0))


def validate_gas_fraction(gas_fraction) -> float:
    if isinstance(gas_fraction, bool) or not isinstance(gas_fraction, (int, float, np.floating)):
        raise ValueError(f"gas_fraction must be a number in (0, 2], got {gas_fraction!r}")
    if not (0.0 < float(gas_fraction) <= 2.0):
        raise ValueError(f"gas_fraction must be in (0, 2], got {gas_fraction!r}")
    return float(gas_fraction)


def fcc_system(n_bubbles: int, gas_fraction: float, distribution="wide", seed: int = 0):
    """One system on an FCC lattice.

    Returns:
        (positions (N, 3) in [0, L)³, radii (N,), box length L), all float64,
        lengths in mean radii.
    """
    k = fcc_cells(n_bubbles)
    gas_fraction = validate_gas_fraction(gas_fraction)
    dist = size_distribution(distribution)
    rng = np.random.default_rng(seed)
    radii = dist.sample(n_bubbles, rng)
    rng.shuffle(radii)  # random assignment of sizes to sites
    box_length = box_length_for(radii, gas_fraction)
    positions = fcc_lattice(k) * (box_length / k)
    return positions, radii, box_length


def validate_radii(radii) -> np.ndarray:
    radii = np.asarray(radii, dtype=np.float64)
    if radii.ndim != 1 or radii.size == 0:
        raise ValueError(f"radii must be a non-empty 1-D array, got shape {radii.shape}")
    bad = ~(np.isfinite(radii) & (radii > 0))
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"radii must be finite and > 0; radius[{i}] = {radii[i]!r}")
    return radii
