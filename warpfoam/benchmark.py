"""The benchmark: the paper's step, timed on every device, against NumPy/SciPy.

The step: steady shear at φ = 0.9, γ̇τ_d = 0.01, law (9), Heun, Δt = 0.02,
the stress tensor reduced on the device at every step; the wide size
distribution; after a relaxation of the lattice start (to max|F| < 1e-3, at
most 3000 steps, fewer for large systems on the CPU) and a warm-up of 50
steps under shear. Reported: µs per step and bubble-steps per second (bubbles × steps /
s), the median of several timed blocks, and the best block (on a shared
machine whose neighbours steal time, the closer estimate of the code's own
cost; the NumPy ratio is given both ways). On the CPU the same step is also
timed in float64 NumPy/SciPy (cKDTree neighbours, vectorised forces) and the
ratio printed.

    python scripts/bench.py [--devices cpu cuda:0] [--json out.json] [--smoke]
    warpfoam bench …
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time

import numpy as np

from .box import np_le_min_image, np_le_wrap
from .laws import ApproximateLaw
from .plan import Tuning

PHI, RATE, DT = 0.9, 0.01, 0.02
SIZES = (256, 1372, 10976, 87808, 702464)
BATCHES = (16, 128, 512)


# --- the NumPy/SciPy step -------------------------------------------------

def numpy_pairs(positions, radii, box_length, offset):
    """Contacting pairs (i < j) and their min-image separations, via cKDTree
    with ghost copies of the bubbles near the y faces (sheared images)."""
    from scipy.spatial import cKDTree

    L = box_length
    cutoff = 2.0 * radii.max()
    low = np.nonzero(positions[:, 1] < cutoff)[0]
    high = np.nonzero(positions[:, 1] >= L - cutoff)[0]
    shift = np.array([offset, L, 0.0])
    points = np.concatenate([positions, positions[low] + shift, positions[high] - shift])
    owner = np.concatenate([np.arange(len(positions)), low, high])
    points[:, 0] %= L
    points[:, 2] %= L
    points[:, 1] += cutoff
    # periodic in x and z; y is spread over a box three times L so it never wraps
    tree = cKDTree(points, boxsize=[L, 3.0 * L + 4.0 * cutoff, L])
    found = tree.query_pairs(cutoff, output_type="ndarray")
    i, j = owner[found[:, 0]], owner[found[:, 1]]
    keep = i != j
    i, j = np.minimum(i[keep], j[keep]), np.maximum(i[keep], j[keep])
    key = np.unique(i * len(positions) + j)
    i, j = key // len(positions), key % len(positions)
    d = np_le_min_image(positions[i] - positions[j], L, offset)
    dist = np.linalg.norm(d, axis=1)
    touch = dist < radii[i] + radii[j]
    return i[touch], j[touch], d[touch], dist[touch]


_LAW9 = ApproximateLaw()


def numpy_evaluate(positions, radii, box_length, offset, shear_rate, law=_LAW9):
    """Contacts, forces, non-affine velocities and the contact stress."""
    n_bubbles = len(positions)
    i, j, d, dist = numpy_pairs(positions, radii, box_length, offset)
    n = np.bincount(i, minlength=n_bubbles) + np.bincount(j, minlength=n_bubbles)
    s = radii[i] + radii[j]
    magnitude, _ = law.np_pair(radii[i], radii[j], n[i], n[j], (s - dist) / s)
    f = d * (magnitude / dist)[:, None]
    force = np.zeros((n_bubbles, 3))
    for k in range(3):
        force[:, k] = np.bincount(i, weights=f[:, k], minlength=n_bubbles) - np.bincount(
            j, weights=f[:, k], minlength=n_bubbles)
    nonaffine = np.where(n[:, None] > 0, force / np.maximum(n, 1)[:, None], 0.0)
    stress = np.einsum("pa,pb->ab", d, f) / box_length**3
    return nonaffine, stress, (i, j, d)


def numpy_step(positions, radii, box_length, strain, shear_rate=RATE, dt=DT):
    """One Heun step as the engine takes it, in float64 NumPy/SciPy; the
    stress (contact and dissipative parts) of the state at the start.

    Returns (positions, strain, stress (3, 3))."""
    L = box_length
    offset = L * (strain - math.floor(strain))
    w0, stress_c, (i, j, d) = numpy_evaluate(positions, radii, L, offset, shear_rate)
    rel = w0[j] - w0[i]
    rel[:, 0] -= shear_rate * d[:, 1]
    stress = stress_c + np.einsum("pa,pb->ab", d, rel) / L**3
    v0 = w0.copy()
    v0[:, 0] += shear_rate * positions[:, 1]
    strain_new = strain + shear_rate * dt
    offset_new = L * (strain_new - math.floor(strain_new))
    predicted = np_le_wrap(positions + v0 * dt, L, offset_new)
    w1, _, _ = numpy_evaluate(predicted, radii, L, offset_new, shear_rate)
    v1 = w1.copy()
    v1[:, 0] += shear_rate * (positions[:, 1] + v0[:, 1] * dt)
    return np_le_wrap(positions + 0.5 * (v0 + v1) * dt, L, offset_new), strain_new, stress


# --- timing ---------------------------------------------------------------

#: engine options of the timed variant (the defaults: Verlet list, graphs)
VARIANT = {}
#: the engine's implementation choices the timed variant overrides (plan.Tuning fields)
TUNING = {}
#: start from the lattice with the bubbles stored in a random order (as a long
#: run whose bubbles have mixed would be, unsorted)
START = {"shuffled": False}


def _prepared(n_bubbles, n_systems, device, precision="float32", relax_steps=3000, warmup=50):
    """The benchmark's state: relaxed towards equilibrium (max|F| < 1e-3 or
    ``relax_steps``, fewer for large systems on the CPU), then sheared."""
    import warpfoam as wf

    specs = [wf.SystemSpec(n_bubbles=n_bubbles, gas_fraction=PHI, distribution="wide", seed=s)
             for s in range(n_systems)]
    cfg = wf.EngineConfig(device=device, precision=precision, dt=DT, tuning=Tuning(**TUNING), **VARIANT)
    sim = wf.Simulation.from_specs(specs, cfg)
    if START["shuffled"]:
        state = sim.state()
        order = np.random.default_rng(12345).permutation(n_bubbles)
        sim = wf.Simulation(state["positions"][:, order], state["radii"][:, order], state["box_length"], cfg)
    if sim.device.is_cpu:
        relax_steps = min(relax_steps, max(50, int(3e7 / (n_bubbles * n_systems))))
    wf.equilibrate(sim, tolerance=1e-3, max_steps=relax_steps, check_every=250, time_step=0.05)
    sim.set_shear_rate(RATE)
    stress_only = wf.ObservableSet(stress=True, energy=False, contacts=False, max_force=False)
    sim.step(warmup, reduce=stress_only)
    return sim, stress_only


def time_engine(n_bubbles, n_systems, device, *, steps, repeats=3, relax_steps=3000):
    import warp as wp

    sim, wanted = _prepared(n_bubbles, n_systems, device, relax_steps=relax_steps)
    builds = sim.neighbour_list.builds
    blocks = []
    for _ in range(repeats):
        wp.synchronize_device(sim.device)
        t0 = time.perf_counter()
        sim.step(steps, reduce=wanted)
        wp.synchronize_device(sim.device)
        blocks.append((time.perf_counter() - t0) / steps)
    per_step = statistics.median(blocks)
    stress = sim.reduced(wanted)["stress"]  # the last reduction, to show it ran
    assert np.all(np.isfinite(stress)) and np.any(stress != 0), "no finite stress: the benchmark state is broken"
    return {
        "device": str(sim.device), "variant": dict(VARIANT), "shuffled": START["shuffled"],
        "packed_gathers": sim.config.tuning.packed_gathers, "packed_blocks": sim.packed_blocks,
        "packed_steps": sim.packed_steps, "dissipative_stress": sim.config.tuning.dissipative_stress,
        "device_rebuilds": sim.device_rebuilds, "skin": sim.skin,
        "block_rebuilds": sim.block_rebuilds, "block_sums": sim.config.tuning.block_sums,
        "fast_math": sim.fast_math, "guard": sim.config.guard.enabled,
        "list_build": sim.neighbour_list.method, "list_layout": sim.neighbour_list.layout,
        "grid_dims": sim.neighbour_list.grid_dims, "plan": sim.plan.to_dict(),
        "sorts": sim.bubble_order.sorts, "n_bubbles": n_bubbles, "n_systems": n_systems,
        "steps": steps,
        "us_per_step": per_step * 1e6, "bubble_steps_per_s": n_bubbles * n_systems / per_step,
        "us_per_step_best": min(blocks) * 1e6, "us_per_step_blocks": [b * 1e6 for b in blocks],
        "spread": (max(blocks) - min(blocks)) / per_step, "list_builds": sim.neighbour_list.builds,
        "timed_list_builds": sim.neighbour_list.builds - builds, "timed_steps": repeats * steps,
        "mean_contacts": float(np.mean(sim.contact_numbers())),
    }


def time_numpy(n_bubbles, *, steps, repeats=3):
    sim, _ = _prepared(n_bubbles, 1, "cpu", precision="float64")
    state = sim.state()
    pos, radii, L, strain = state["positions"][0], state["radii"][0], state["box_length"][0], state["strain"][0]
    pos, strain, _ = numpy_step(pos, radii, L, strain)  # warm-up: imports, caches
    blocks = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            pos, strain, _ = numpy_step(pos, radii, L, strain)
        blocks.append((time.perf_counter() - t0) / steps)
    per_step = statistics.median(blocks)
    return {"device": "numpy/scipy (cpu, float64)", "n_bubbles": n_bubbles, "n_systems": 1, "steps": steps,
            "us_per_step": per_step * 1e6, "bubble_steps_per_s": n_bubbles / per_step,
            "us_per_step_best": min(blocks) * 1e6, "spread": (max(blocks) - min(blocks)) / per_step}


#: benchmark flags of the engine's implementation choices: (flag, Tuning
#: field, kind, help) with kind "switch" (``--flag`` on, ``--no-flag`` off),
#: or the least integer allowed, or a tuple of the values allowed
TUNING_FLAGS = (
    ("warp-totals", "warp_totals", "switch", "the one-lane force walk sums its entries in one transposed butterfly"),
    ("block-warp-totals", "block_warp_totals", "switch",
     "system blocks sum the force walk's entries in one transposed butterfly"),
    ("grid-subdivision", "grid_subdivision", 1, "hash-grid cells per reach along each axis"),
    ("bare-walks", "bare_walks", "switch", "a force walk whose sums nobody wants is compiled without them"),
    ("conditional-builds", "conditional_builds", "switch",
     "builds the device decides sit in conditional nodes of captured CUDA graphs"),
    ("device-graphs", "device_graphs", "switch",
     "graph 'auto' replays graphs at every size where the device decides the rebuilds"),
    ("fold-heun", "fold_heun", "switch", "a Heun step's force walks also integrate (no integration kernels)"),
    ("contact-masks", "contact_masks", "switch", "the one-lane force walk visits the contacts the count walk found"),
    ("sum-block", "sum_block_threads", (64, 128, 256), "threads a block of the one-lane force walk on GPUs"),
    ("moments-in-count", "moments_in_count", "switch",
     "the count walk adds the dissipative stress's moments for the force walk that gives the stress"),
    ("condition-on-rebuild", "condition_on_rebuild", "switch",
     "a conditional build node reads the rebuild flag itself (no decision kernel)"),
)


def add_tuning_flags(parser):
    """The flags of TUNING_FLAGS (default: the engine's, ``plan.Tuning``)."""
    defaults = Tuning()
    for flag, field, kind, text in TUNING_FLAGS:
        where = f" (default: {getattr(defaults, field)})"
        if kind == "switch":
            parser.add_argument(f"--{flag}", dest=flag, action="store_const", const=True, default=None,
                                help=text + where)
            parser.add_argument(f"--no-{flag}", dest=flag, action="store_const", const=False, help="the opposite")
        elif isinstance(kind, tuple):
            parser.add_argument(f"--{flag}", dest=flag, type=int, choices=kind, default=None, help=text + where)
        else:
            parser.add_argument(f"--{flag}", dest=flag, type=int, default=None, help=text + where)


def apply_tuning_flags(args, parser):
    """The Tuning fields that ``args`` (from add_tuning_flags) name, into ``TUNING``."""
    for flag, field, kind, _ in TUNING_FLAGS:
        given = getattr(args, flag)
        if given is None:
            continue
        if isinstance(kind, int) and not isinstance(kind, bool) and given < kind:
            parser.error(f"--{flag} must be an integer >= {kind}, got {given}")
        TUNING[field] = given


def _ensemble_worker(args):
    n_bubbles, n_systems, steps, variant, tuning, start = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    VARIANT.update(variant)  # a spawned process starts from the module's defaults
    TUNING.update(tuning)
    START.update(start)
    result = time_engine(n_bubbles, n_systems, "cpu", steps=steps, repeats=1, relax_steps=500)
    return result["bubble_steps_per_s"]


def time_cpu_ensemble(n_bubbles, n_systems, *, steps, workers=None):
    """B systems spread over every core, one process each (Warp's CPU backend
    runs a launch on one thread)."""
    import concurrent.futures
    import multiprocessing

    workers = workers or os.cpu_count() or 1
    share = [n_systems // workers + (1 if k < n_systems % workers else 0) for k in range(workers)]
    share = [s for s in share if s]
    with concurrent.futures.ProcessPoolExecutor(len(share), mp_context=multiprocessing.get_context("spawn")) as pool:
        rates = list(pool.map(_ensemble_worker, [(n_bubbles, s, steps, dict(VARIANT), dict(TUNING), dict(START))
                                                for s in share]))
    total = sum(rates)
    return {"device": f"cpu x{len(share)} processes", "n_bubbles": n_bubbles, "n_systems": n_systems,
            "steps": steps, "us_per_step": n_bubbles * n_systems / total * 1e6, "bubble_steps_per_s": total,
            "spread": 0.0, "variant": dict(VARIANT), "tuning": dict(TUNING)}


def steps_for(n_total, device):
    """Enough steps for ~0.2 s (GPU) or ~1 s (CPU) per timed block."""
    if device == "cpu":
        return max(3, min(400, int(2e6 / n_total)))
    return max(20, min(2000, int(2e8 / n_total)))


def run(devices, sizes, batches, *, smoke=False, numpy_sizes=(256, 1372), cpu_max=87808, ensemble=True):
    rows = []
    for device in devices:
        for n in sizes:
            if device == "cpu" and n > cpu_max:
                continue
            rows.append(time_engine(n, 1, device, steps=3 if smoke else steps_for(n, device),
                                    repeats=1 if smoke else 5, relax_steps=20 if smoke else 3000))
            print(_row(rows[-1]), flush=True)
        for b in batches:
            if device == "cpu" and 256 * b > cpu_max:
                continue
            rows.append(time_engine(256, b, device, steps=3 if smoke else steps_for(256 * b, device),
                                    repeats=1 if smoke else 3, relax_steps=20 if smoke else 3000))
            print(_row(rows[-1]), flush=True)
    if "cpu" in devices:
        for n in numpy_sizes:
            rows.append(time_numpy(n, steps=2 if smoke else max(3, int(3e5 / n)), repeats=1 if smoke else 5))
            print(_row(rows[-1]), flush=True)
        if ensemble and not smoke:
            rows.append(time_cpu_ensemble(256, 16, steps=100))
            print(_row(rows[-1]), flush=True)
    return rows


def _row(r):
    return (f"{r['device']:<28} {r['n_bubbles']:>8} {r['n_systems']:>5} {r['us_per_step']:>12.1f} "
            f"{r['bubble_steps_per_s']:>12.3e}")


def summary(rows) -> str:
    lines = [f"{'device':<28} {'N':>8} {'B':>5} {'us/step':>12} {'bubble-st/s':>12}", "-" * 70]
    lines += [_row(r) for r in rows]
    for n in {r["n_bubbles"] for r in rows if r["device"].startswith("numpy")}:
        ref = [r for r in rows if r["device"].startswith("numpy") and r["n_bubbles"] == n]
        cpu = [r for r in rows if r["device"] == "cpu" and r["n_bubbles"] == n and r["n_systems"] == 1]
        if ref and cpu:
            lines.append(f"CPU speed-up over NumPy/SciPy at N = {n}: "
                         f"{ref[0]['us_per_step'] / cpu[0]['us_per_step']:.1f}x median, "
                         f"{ref[0]['us_per_step_best'] / cpu[0]['us_per_step_best']:.1f}x best block (one core each)")
    for dev in sorted({r["device"] for r in rows if not r["device"].startswith(("numpy", "cpu x"))}):
        pts = [(r["n_bubbles"], r["us_per_step"]) for r in rows
               if r["device"] == dev and r["n_systems"] == 1 and r["n_bubbles"] >= 1000]
        if len(pts) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            slope = np.polyfit(x, y, 1)[0]
            lines.append(f"{dev}: cost per step ~ N^{slope:.2f} for N = {pts[0][0]} … {pts[-1][0]}")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="warpfoam bench", description=__doc__.splitlines()[0])
    parser.add_argument("--devices", nargs="+", default=None, help="default: cpu and cuda:0 when present")
    parser.add_argument("--sizes", nargs="+", type=int, default=list(SIZES))
    parser.add_argument("--batches", nargs="*", type=int, default=list(BATCHES))
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--smoke", action="store_true", help="a few steps of the smallest cases (for CI)")
    parser.add_argument("--no-ensemble", action="store_true", help="skip the multi-process CPU ensemble")
    parser.add_argument("--cpu-max", type=int, default=87808,
                        help="largest system (bubbles in all) timed on the CPU (default 87808)")
    parser.add_argument("--no-numpy", action="store_true", help="skip the NumPy/SciPy reference")
    parser.add_argument("--skin", type=float, default=None, help="Verlet skin (0: rebuild every evaluation)")
    parser.add_argument("--no-graph", action="store_true", help="launch every kernel from Python")
    parser.add_argument("--graph", action="store_true",
                        help="replay steps from graphs in chunks at every size (default: up to 20 000 bubbles)")
    parser.add_argument("--lanes", type=int, default=None, help="threads per bubble in the neighbour loops")
    parser.add_argument("--no-blocks", action="store_true", help="no system blocks (one launch per kernel per step)")
    parser.add_argument("--blocks", action="store_true", help="system blocks wherever they apply (also on GPUs)")
    parser.add_argument("--block-sums", action="store_true", help="per-system sums added over warps before the atomics (system blocks; per-step kernels on GPUs; the default)")
    parser.add_argument("--no-block-sums", action="store_true", help="each bubble adds its own per-system sums")
    parser.add_argument("--sort", type=int, default=None,
                        help="steps between sorts of the bubbles by cell (0: never; default: the engine's auto)")
    parser.add_argument("--list-build", choices=("auto", "grid", "cells", "all-pairs"), default=None,
                        help="how the Verlet list is built (default: the engine's auto)")
    parser.add_argument("--list-rebuilds", choices=("auto", "host", "device"), default=None,
                        help="who decides the list's rebuilds at each evaluation (default: the engine's auto)")
    parser.add_argument("--list-layout", choices=("rows", "columns"), default=None,
                        help="how the Verlet list is stored (default: the engine's)")
    parser.add_argument("--packed-gathers", action="store_true",
                        help="every walk gathers (x, y, z, R) in one load per partner (default: system blocks on GPUs)")
    parser.add_argument("--no-packed-gathers", action="store_true", help="no walk gathers packed points")
    parser.add_argument("--dissipative-stress", choices=("forces", "walk"), default=None,
                        help="the dissipative stress from the force walk's sums (the default), or a walk of its own")
    parser.add_argument("--block-rebuilds", action="store_true",
                        help="system blocks rebuild an expired list themselves (the default)")
    parser.add_argument("--no-block-rebuilds", action="store_true",
                        help="system blocks stop where a list expires, for the host to rebuild it")
    add_tuning_flags(parser)
    parser.add_argument("--no-fast-math", action="store_true",
                        help="IEEE single-precision math on GPUs (default: fast math for float32 there)")
    parser.add_argument("--no-guard", action="store_true",
                        help="no blow-up guard (guard.py; on by default): to measure what it costs")
    parser.add_argument("--shuffled", action="store_true",
                        help="store the bubbles in a random order at the start (a well-mixed run)")
    args = parser.parse_args(argv)
    # flag -> engine setting: the flag's value, or a fixed one for a switch
    for flag, setting, fixed in (("skin", "skin", None), ("no_graph", "graph", False), ("graph", "graph", True),
                                 ("lanes", "partner_lanes", None), ("no_blocks", "system_blocks", False),
                                 ("blocks", "system_blocks", True), ("block_sums", "block_sums", True),
                                 ("sort", "sort_interval", None), ("no_fast_math", "fast_math", False),
                                 ("list_build", "list_build", None), ("list_layout", "list_layout", None),
                                 ("list_rebuilds", "list_rebuilds", None),
                                 ("packed_gathers", "packed_gathers", True),
                                 ("dissipative_stress", "dissipative_stress", None),
                                 ("block_rebuilds", "block_rebuilds", True),
                                 ("no_block_sums", "block_sums", False), ("no_block_rebuilds", "block_rebuilds", False),
                                 ("no_packed_gathers", "packed_gathers", False), ("no_guard", "guard", False)):
        given = getattr(args, flag)
        if fixed is None and given is not None:
            VARIANT[setting] = given
        elif fixed is not None and given:
            VARIANT[setting] = fixed
    apply_tuning_flags(args, parser)
    START["shuffled"] = args.shuffled
    import warp as wp

    from .device import init_warp

    init_warp()
    devices = args.devices or (["cpu", "cuda:0"] if wp.is_cuda_available() else ["cpu"])
    sizes, batches = args.sizes, args.batches
    if args.smoke:
        sizes, batches = [256], [2]
    numpy_sizes = () if args.no_numpy else ((256,) if args.smoke else (256, 1372))
    rows = run(devices, sizes, batches, smoke=args.smoke, numpy_sizes=numpy_sizes, ensemble=not args.no_ensemble,
               cpu_max=args.cpu_max)
    text = summary(rows)
    print(text)
    if args.json:
        meta = {"variant": dict(VARIANT), "tuning": dict(TUNING), "start": dict(START), "warp": wp.config.version, "python": sys.version.split()[0], "machine": platform.machine(),
                "devices": {d: wp.get_device(d).name for d in devices if not d.startswith("numpy")},
                "step": {"phi": PHI, "shear_rate": RATE, "dt": DT, "law": "approximate", "integrator": "heun",
                         "stress": "every step"}}
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)
    return 0
