"""Bad input raises ValueError naming the value and the allowed range."""

import numpy as np
import pytest

import warpfoam as wf
from warpfoam.construction import SizeDistribution


@pytest.mark.parametrize("phi", [0.0, -0.5, 2.5, float("nan")])
def test_bad_gas_fraction(phi):
    with pytest.raises(ValueError, match=r"gas_fraction must be in \(0, 2\], got"):
        wf.fcc_system(256, phi)


@pytest.mark.parametrize("n", [0, 100, 255, -4, 3])
def test_n_not_fcc(n):
    with pytest.raises(ValueError, match=f"n_bubbles.*{n}"):
        wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=n), wf.EngineConfig(device="cpu"))


def test_n_error_suggests_neighbours():
    with pytest.raises(ValueError, match=r"nearest: \[108, 256\]"):
        wf.fcc_system(200, 0.9)


@pytest.mark.parametrize("radius", [0.0, -1.0, float("inf")])
def test_non_positive_radius(radius):
    radii = np.ones(4)
    radii[2] = radius
    with pytest.raises(ValueError, match=r"radius\[2\]"):
        wf.Simulation(np.random.default_rng(0).uniform(0, 20, (4, 3)), radii, 20.0, wf.EngineConfig(device="cpu"))


@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan"), float("inf")])
def test_bad_dt(dt):
    with pytest.raises(ValueError, match="dt must be a finite number > 0, got"):
        wf.EngineConfig(dt=dt)


def test_unknown_device():
    with pytest.raises(ValueError, match=r"unknown device 'tpu:0'; available devices: cpu"):
        wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=108), wf.EngineConfig(device="tpu:0"))


def test_other_bad_config():
    with pytest.raises(ValueError, match="integrator must be one of"):
        wf.EngineConfig(integrator="rk4")
    with pytest.raises(ValueError, match="precision must be one of"):
        wf.EngineConfig(precision="float16")
    with pytest.raises(ValueError, match="skin must be 'auto' or a finite number >= 0, got -1.0"):
        wf.EngineConfig(skin=-1.0)
    with pytest.raises(ValueError, match="skin must be 'auto' or a finite number >= 0, got 'wide'"):
        wf.EngineConfig(skin="wide")
    with pytest.raises(ValueError, match="partner_lanes must be 'auto' or a power of two from 1 to 64, got 3"):
        wf.EngineConfig(partner_lanes=3)
    with pytest.raises(ValueError, match="system_blocks must be 'auto', True or False, got 'yes'"):
        wf.EngineConfig(system_blocks="yes")
    # 1 == True in Python: an integer must not pass for a boolean
    with pytest.raises(ValueError, match="system_blocks must be 'auto', True or False, got 1"):
        wf.EngineConfig(system_blocks=1)
    with pytest.raises(ValueError, match="graph must be 'auto', True or False, got 0"):
        wf.EngineConfig(graph=0)
    with pytest.raises(ValueError, match="fast_math must be 'auto', True or False, got 1"):
        wf.EngineConfig(fast_math=1)
    with pytest.raises(ValueError, match="packed_gathers must be 'auto', True or False, got 'yes'"):
        wf.EngineConfig(packed_gathers="yes")
    with pytest.raises(ValueError, match="block_sums must be True or False, got 1"):
        wf.EngineConfig(block_sums=1)
    with pytest.raises(ValueError, match="block_rebuilds must be 'auto', True or False, got 1"):
        wf.EngineConfig(block_rebuilds=1)
    with pytest.raises(ValueError, match=r"dissipative_stress must be one of \('forces', 'walk'\), "
                                         r"got 'pairs'"):
        wf.EngineConfig(dissipative_stress="pairs")
    with pytest.raises(ValueError, match="partner_lanes must be 'auto' or a power of two"):
        wf.EngineConfig(partner_lanes=4.0)
    with pytest.raises(TypeError, match="block_lanes"):  # system blocks walk with one thread a bubble
        wf.EngineConfig(block_lanes=2)
    with pytest.raises(ValueError, match="relative_width must be in"):
        SizeDistribution(relative_width=-0.1)
    with pytest.raises(ValueError, match="size distribution must be one of"):
        wf.fcc_system(108, 0.9, "bimodal")


def test_box_too_small_for_minimum_image():
    # 32 wide-distributed bubbles at φ = 0.9: L < 2(2 R_max)
    with pytest.raises(ValueError, match=r"box_length of system 0 is .* the minimum image needs L >"):
        wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=4, gas_fraction=0.9), wf.EngineConfig(device="cpu"))


def test_bad_steps_and_shear():
    sim = wf.Simulation.from_specs(wf.SystemSpec(n_bubbles=108, gas_fraction=0.5), wf.EngineConfig(device="cpu"))
    with pytest.raises(ValueError, match="number of steps must be an integer >= 0, got -1"):
        sim.step(-1)
    with pytest.raises(ValueError, match=r"shear_rate must be a scalar or have shape \(1,\)"):
        sim.set_shear_rate([0.1, 0.2])
    with pytest.raises(ValueError, match="give exactly one of strain= or steps="):
        wf.shear(sim, 0.1)
    with pytest.raises(ValueError, match="a strain needs a non-zero shear_rate"):
        wf.shear(sim, 0.0, strain=1.0)
    with pytest.raises(ValueError, match="tolerance must be"):
        wf.equilibrate(sim, tolerance=0.0)


def test_skin_auto_is_resolved_per_engine():
    # "auto": SKIN_AUTO where the host decides the rebuilds or system blocks
    # may step the systems, SKIN_AUTO_DEVICE where the per-step kernels step
    # with the device's decisions (large systems on a GPU; here asked for),
    # and a number as given; the neighbour list takes the resolved skin
    from warpfoam import plan

    spec = wf.SystemSpec(n_bubbles=256, gas_fraction=0.9, seed=1)
    host = wf.Simulation.from_specs(spec, wf.EngineConfig(device="cpu", list_rebuilds="host", system_blocks=False))
    device = wf.Simulation.from_specs(spec, wf.EngineConfig(device="cpu", list_rebuilds="device",
                                                            system_blocks=False))
    blocks = wf.Simulation.from_specs(spec, wf.EngineConfig(device="cpu", list_rebuilds="device"))
    given = wf.Simulation.from_specs(spec, wf.EngineConfig(device="cpu", skin=0.2, system_blocks=False,
                                                           list_rebuilds="device"))
    assert wf.EngineConfig().skin == "auto"
    assert host.skin == host.neighbour_list.skin == plan.SKIN_AUTO == 0.3
    assert device.skin == device.neighbour_list.skin == plan.SKIN_AUTO_DEVICE == 0.45
    assert blocks.skin == 0.3 and blocks.plan.system_blocks
    assert given.skin == given.neighbour_list.skin == 0.2
    # packed gathers "auto": GPUs only (on the CPU they were slower)
    assert not (device.packed_steps or host.packed_steps or blocks.packed_steps)
    # the default on the CPU, where the host decides: 0.3
    assert wf.Simulation.from_specs(spec, wf.EngineConfig(device="cpu")).skin == 0.3
