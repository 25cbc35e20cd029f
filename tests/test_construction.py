"""Initial states: FCC sites, radii, gas fraction, reproducibility."""

import numpy as np
import pytest

import warpfoam as wf
from warpfoam.construction import NARROW, WIDE, fcc_lattice


@pytest.mark.parametrize("n", [4, 32, 108, 256, 500, 1372])
def test_fcc_sites_and_gas_fraction(n):
    positions, radii, box_length = wf.fcc_system(n, 0.87, "wide", seed=3)
    assert positions.shape == (n, 3) and radii.shape == (n,)
    assert positions.min() >= 0.0 and positions.max() < box_length
    phi = np.sum(4.0 / 3.0 * np.pi * radii**3) / box_length**3
    assert phi == pytest.approx(0.87, rel=1e-12)
    assert radii.mean() == pytest.approx(1.0, rel=1e-12)
    # FCC: every site has 12 nearest neighbours at a/√2 (periodic)
    k = round((n / 4) ** (1 / 3))
    a = box_length / k
    if n >= 32:
        d = positions[:, None, :] - positions[None, :, :]
        d -= box_length * np.round(d / box_length)
        dist = np.linalg.norm(d, axis=-1)
        assert np.all(np.sum(np.abs(dist - a / np.sqrt(2)) < 1e-9, axis=1) == 12)


def test_lattice_sites_are_distinct():
    sites = fcc_lattice(3)
    assert len(np.unique(np.round(sites, 9), axis=0)) == 108


def test_reproducible_and_seeded():
    a = wf.fcc_system(256, 0.9, "wide", seed=7)
    b = wf.fcc_system(256, 0.9, "wide", seed=7)
    c = wf.fcc_system(256, 0.9, "wide", seed=8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[1], c[1])


@pytest.mark.parametrize("dist,width", [(WIDE, 0.25), (NARROW, 0.05)])
def test_distribution_widths_and_truncation(dist, width):
    radii = dist.sample(20000, np.random.default_rng(0))
    # truncation at ±3σ trims the tails a little: the width falls just under σ
    assert 0.95 * width < radii.std() / radii.mean() < width
    assert radii.min() > 0 and radii.max() <= (1 + 3 * width) / (1 - 0.01)
    assert radii.mean() == pytest.approx(1.0, rel=1e-12)


def test_sizes_assigned_at_random():
    positions, radii, _ = wf.fcc_system(500, 0.9, "wide", seed=1)
    # radius is uncorrelated with lattice order
    assert abs(np.corrcoef(np.arange(500), radii)[0, 1]) < 0.15
