import os
import sys
import zlib

import numpy as np
import pytest
import warp as wp

sys.path.insert(0, os.path.dirname(__file__))

wp.config.log_level = wp.LOG_WARNING
wp.init()


def _devices():
    devices = ["cpu"]
    if wp.is_cuda_available():
        devices.append("cuda:0")
    return devices


#: the longest tests (each a subprocess that builds many kernel variants),
#: collected first: pytest-xdist's workers then share the many short tests
#: out around them instead of one worker finishing alone on one of them
SLOW_FIRST = ("test_every_cuda_kernel_compiles_for_sm90",
              "test_the_quick_reproduction_draws_every_figure_and_judges_every_claim",
              "test_thread_blocks_give_the_one_thread_result", "test_every_example_scene_runs_without_a_trip")


def pytest_configure(config):
    # under pytest-xdist, the tests that share a module-scoped reference (an
    # xdist_group mark) run on one worker, so that it is computed once: the
    # controller schedules by group ("-n" alone means "--dist load") and
    # tells its workers, which name each test by its group
    if hasattr(config, "workerinput"):
        if config.workerinput.get("warpfoam_loadgroup"):
            config.option.loadgroup = True
    elif getattr(config.option, "dist", None) == "load":
        config.option.dist = "loadgroup"


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's: not there without it
def pytest_configure_node(node):
    """pytest-xdist's hook, on the controller, for each worker it starts."""
    node.workerinput["warpfoam_loadgroup"] = node.config.option.dist == "loadgroup"


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: getattr(item, "originalname", item.name) not in SLOW_FIRST)  # stable


@pytest.fixture(params=_devices())
def device(request):
    """Every engine test runs on the CPU and, when present, on CUDA."""
    return request.param


@pytest.fixture(params=["float32", "float64"])
def precision(request):
    return request.param


@pytest.fixture
def rng(request):
    # a fresh, reproducible stream per test
    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))


def tolerance(precision):
    """Relative tolerance of engine results against the float64 oracle."""
    return 2e-4 if precision == "float32" else 1e-10


def random_packing(rng, n_bubbles=108, gas_fraction=0.9, jitter=0.3, distribution="wide"):
    """A disordered, overlapping configuration: an FCC start with every
    bubble displaced at random by up to ``jitter`` mean radii."""
    from warpfoam.construction import fcc_system

    positions, radii, box_length = fcc_system(n_bubbles, gas_fraction, distribution, int(rng.integers(1 << 30)))
    positions = positions + rng.uniform(-jitter, jitter, size=positions.shape)
    return np.mod(positions, box_length), radii, box_length
