"""Compile every CUDA kernel variant of the engine for a GPU architecture,
without a GPU (Warp's NVRTC runs on any machine): catches CUDA-only compile
errors before a GPU is at hand.

    python scripts/compile_cuda.py [--arch 90] [--out /tmp/warpfoam_cuda] [--jobs N] [--cubin]
                                   [--recorded FILE [--sample K]] [--record FILE]

By default each module is compiled to PTX: NVRTC's whole compile, in which
every error of the generated CUDA source shows. ``--cubin`` also assembles
the PTX into the GPU's machine code (ptxas, about a third more time), which
adds the checks of registers and shared memory against the architecture's
limits.

A module is named by Warp's hash of its generated code and options, so a
module whose hash compiled once compiles again (the same Warp, the same
NVRTC, the same input). ``--record FILE`` writes the hashes of every module
compiled (with the Warp version, the architecture and the target);
``--recorded FILE`` compiles only the modules whose hashes FILE lacks (every
module of a kernel changed since, every module when Warp or the arch
differs) and, with ``--sample K``, K of the recorded ones as well, drawn at
random (``--seed``): the test suite's check (tests/data/cuda_compiled_sm90.json,
recorded with ``--cubin``, which covers PTX as well).
"""

import argparse
import glob
import json
import os
import random
import tempfile

import warp as wp

from warpfoam.adaptive import adaptive_kernels
from warpfoam.blocks import block_step_kernel, pack_kernel
from warpfoam.box import _advance_kernel
from warpfoam.dynamics import dynamics_kernels
from warpfoam.forces import PARTNER_LANES, SUM_BLOCK, count_kernel, force_kernel
from warpfoam.guard import overlap_kernel, state_copy_kernel
from warpfoam.laws import ApproximateLaw, contact_law
from warpfoam.neighbours import ALL_PAIRS_LANES, all_pairs_kernel, cell_kernels, decide_build, neighbour_kernels
from warpfoam.observables import bubble_sums_kernel, dissipative_kernel
from warpfoam.ordering import _kernels as ordering_kernels
from warpfoam.quasistatic import _fire_kernels, _offset_kernel

#: Warp's block size where a launch names none
DEFAULT_BLOCK = 256

#: the engine's modules, whose variants --modules selects
MODULES = ("warpfoam.forces", "warpfoam.observables", "warpfoam.blocks", "warpfoam.dynamics",
           "warpfoam.neighbours", "warpfoam.box", "warpfoam.ordering", "warpfoam.guard", "warpfoam.adaptive",
           "warpfoam.quasistatic")


def build_all_variants():
    """(kernel, block sizes) of every kernel variant the engine may launch,
    each once (a module of its own, see ``device.engine_kernel``), with the
    block size it is launched with: a bubble's lanes where several threads
    share a bubble (tiles), the block of the per-system sums where it has
    one, else Warp's default. System blocks take their block size at run
    time (``wp.block_dim()``), which changes no code: one size suffices."""
    built = []

    def add(kernels, block_dims=(DEFAULT_BLOCK,)):
        for kernel in kernels if isinstance(kernels, tuple) else (kernels,):
            if all(kernel is not k for k, _ in built):
                built.append((kernel, block_dims))

    # every variant of law (9), the default law
    law = contact_law("approximate")
    for dtype in (wp.float32, wp.float64):
        for lanes, sum_block in ((1, 0), (1, SUM_BLOCK), (PARTNER_LANES, 0)):
            dims = (lanes,) if lanes > 1 else (sum_block or DEFAULT_BLOCK,)
            add(force_kernel(dtype, law, lanes, sum_block), dims)
            add(count_kernel(dtype, law, lanes), dims)
            if lanes == 1:  # contact masks
                add(count_kernel(dtype, law, lanes, masked=True), dims)
                add(count_kernel(dtype, law, lanes, masked=True, moments=True), dims)  # with the stress's moments
                add(force_kernel(dtype, law, lanes, sum_block, False, False, True, heun=1, masked=True), dims)
                add(force_kernel(dtype, law, lanes, sum_block, False, False, True, heun=1, masked=True,
                        with_energy=False, moments=True), dims)  # the stress alone, the moments given
                add(force_kernel(dtype, law, lanes, sum_block, False, True, with_sums=False, heun=2, masked=True,
                                 with_energy=False), dims)
            add(dissipative_kernel(dtype, lanes, sum_block), dims)
            for packed in (False, True):
                add(force_kernel(dtype, law, lanes, sum_block, False, packed), dims)
                # with the dissipative stress; with no sums
                add(force_kernel(dtype, law, lanes, sum_block, False, packed, True), dims)
                add(force_kernel(dtype, law, lanes, sum_block, False, packed, with_sums=False, with_energy=False),
                    dims)
            if lanes == 1:  # the walks that make a Heun step's halves
                add(force_kernel(dtype, law, lanes, sum_block, False, False, True, heun=1), dims)
                add(force_kernel(dtype, law, lanes, sum_block, False, False, with_sums=False, heun=2,
                                 with_energy=False), dims)
        add(block_step_kernel(dtype, law))
        add(block_step_kernel(dtype, law, False, False, False, True, True))  # dissipative from the forces
        add(block_step_kernel(dtype, law, False, True))  # packed gathers
        add(block_step_kernel(dtype, law, False, False, True))  # rebuilds inside the blocks
    # the harmonic law (no count walk: its force walks count n themselves) in a force walk of each kind
    # and a system block: the walks' source is the same for every law
    harmonic = contact_law("harmonic")
    for dtype in (wp.float32, wp.float64):
        for lanes, sum_block in ((1, 0), (1, SUM_BLOCK), (PARTNER_LANES, 0)):
            dims = (lanes,) if lanes > 1 else (sum_block or DEFAULT_BLOCK,)
            add(force_kernel(dtype, harmonic, lanes, sum_block), dims)
        add(force_kernel(dtype, harmonic, 1, SUM_BLOCK, False, True, True), (SUM_BLOCK,))  # packed, dissipative
        add(force_kernel(dtype, harmonic, 1, SUM_BLOCK, False, False, True, heun=1), (SUM_BLOCK,))
        add(force_kernel(dtype, harmonic, 1, SUM_BLOCK, False, False, with_sums=False, heun=2, with_energy=False),
            (SUM_BLOCK,))
        add(block_step_kernel(dtype, harmonic, False, True, False, True, True))  # packed, dissipative from the forces
    # the rigorous law's pair function (its root solve) in a walk of each kind: the walks' source is the
    # same for every law, so one of each shows that it compiles
    rigorous = contact_law("rigorous")
    for dtype in (wp.float32, wp.float64):
        add(force_kernel(dtype, rigorous, 1, SUM_BLOCK), (SUM_BLOCK,))
        add(force_kernel(dtype, rigorous, PARTNER_LANES, 0), (PARTNER_LANES,))
        add(block_step_kernel(dtype, rigorous, False, False, False, True, True))
    # Table 1's terms (a chain of comparisons) in the walk that evaluates them for every partner
    table = contact_law(ApproximateLaw(constants="table"))
    for dtype in (wp.float32, wp.float64):
        add(force_kernel(dtype, table, PARTNER_LANES, 0), (PARTNER_LANES,))
    for dtype in (wp.float32, wp.float64):
        add(dynamics_kernels(dtype))
        add(neighbour_kernels(dtype))
        add(cell_kernels(dtype))
        add(all_pairs_kernel(dtype, ALL_PAIRS_LANES), (ALL_PAIRS_LANES,))
        add(all_pairs_kernel(dtype, 1))
        add(_advance_kernel(dtype))
        add(bubble_sums_kernel(dtype))
        add(pack_kernel(dtype))
        add(ordering_kernels(dtype))
        add(overlap_kernel(dtype))
        add(state_copy_kernel(dtype))
        add(adaptive_kernels(dtype))
        add(_fire_kernels(dtype))
        add(_offset_kernel(dtype))
    add(decide_build)  # the one kernel written at module level (no variants)
    return built


def fast_variants():
    """(kernel, block sizes) of the fast-math kernels, each in a module of its
    own (float32 only; the source is that of the variants above, so one law
    suffices to show that the fast modules build)."""
    law = contact_law("approximate")
    return [(force_kernel(wp.float32, law, PARTNER_LANES, 0, True), (PARTNER_LANES,)),
            (force_kernel(wp.float32, law, 1, 0, True), (256,)),
            (force_kernel(wp.float32, law, 1, 0, True, True), (256,)),
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, False, True), (SUM_BLOCK,)),
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, False, True, True), (SUM_BLOCK,)),  # warp totals
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, False, False, True, False), (SUM_BLOCK,)),  # no sums
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, False, True, True, True, 1), (SUM_BLOCK,)),  # predict
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, False, False, True, False, 2), (SUM_BLOCK,)),  # correct
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, False, True, True, True, 1, masked=True),
             (SUM_BLOCK,)),  # predict over the contact masks
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, False, False, True, False, 2, masked=True),
             (SUM_BLOCK,)),  # correct over the contact masks
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, False, False, True, False, 1, masked=True),
             (SUM_BLOCK,)),  # predict without sums (steps that reduce nothing)
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, True, True, True, True, 1, masked=True),
             (SUM_BLOCK,)),  # predict into packed points
            (count_kernel(wp.float32, law, 1, True, masked=True), (256,)),
            (count_kernel(wp.float32, law, 1, True, masked=True, moments=True), (256,)),  # with the moments
            (force_kernel(wp.float32, law, 1, SUM_BLOCK, True, False, True, True, True, 1, masked=True,
                          with_energy=False, moments=True), (SUM_BLOCK,)),  # the stress alone, the moments given
            (block_step_kernel(wp.float32, law, True, True, True, True, True, True), (256,)),  # the same
            (force_kernel(wp.float32, law, PARTNER_LANES, 0, True, False, True), (PARTNER_LANES,)),
            (block_step_kernel(wp.float32, law, True, True, True, True, True), (256,)),
            (count_kernel(wp.float32, law, 1, True, True), (256,)),
            (dissipative_kernel(wp.float32, 1, 0, True, True), (256,)),
            (count_kernel(wp.float32, law, PARTNER_LANES, True), (PARTNER_LANES,)),
            (dissipative_kernel(wp.float32, PARTNER_LANES, 0, True), (PARTNER_LANES,)),
            (block_step_kernel(wp.float32, law, True), (256,)),
            (block_step_kernel(wp.float32, law, True, False, True), (256,)),
            (block_step_kernel(wp.float32, law, True, True), (256,))]


def compile_module(module, block_dim, arch, target, cubin=False):
    module.options["block_dim"] = block_dim
    wp.compile_aot_module(module, arch=arch, module_dir=target, use_ptx=not cubin)
    return glob.glob(os.path.join(target, "*.cubin" if cubin else "*.ptx"))


def _init_worker():
    wp.config.quiet = True
    wp.init()
    build_all_variants()


def _compile_task(task, arch, out, cubin):
    """One (kind, number, block size) of the work list, in a worker process:
    the module of one variant, or of one fast-math variant."""
    kind, number, block_dim = task
    kernel = (build_all_variants() if kind == "variant" else fast_variants())[number][0]
    if kind == "fast":
        assert kernel.module.options["fast_math"], kernel.key
    built = compile_module(kernel.module, block_dim, arch, os.path.join(out, f"{kind}{number}_{block_dim}"), cubin)
    return f"{_line(kind, kernel, block_dim, arch)} ({', '.join(os.path.basename(c) for c in built)})"


def _line(kind, kernel, block_dim, arch):
    """The start of a variant's line of output: its module, block size and kernel."""
    label = kernel.func.__module__ if kind == "variant" else "fast math"
    return f"{label:<22} block {block_dim:4d}: {kernel.key.rsplit('__', 1)[-1]} compiled for sm_{arch}"


def module_key(kernel, block_dim):
    """The name of a variant's module at a block size: Warp's hash of its
    generated code and options."""
    kernel.module.options["block_dim"] = block_dim
    return f"{kernel.module.name}/{block_dim}/{kernel.module.get_module_hash(block_dim).hex()}"


def record_header(arch, cubin):
    return {"warp": wp.__version__, "arch": arch, "target": "cubin" if cubin else "ptx"}


def read_record(path, arch, cubin):
    """The module keys FILE records as compiled for this Warp, architecture
    and target (a cubin record covers PTX too), else none."""
    with open(path) as f:
        record = json.load(f)
    header = {k: record.get(k) for k in ("warp", "arch", "target")}
    wanted = record_header(arch, cubin)
    if header == wanted or (not cubin and header == dict(wanted, target="cubin")):
        return set(record["modules"])
    return set()


def main(argv=None):
    import concurrent.futures
    import multiprocessing

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", type=int, default=90)
    parser.add_argument("--out", default=None)
    parser.add_argument("--modules", nargs="*", default=list(MODULES), choices=MODULES,
                        help="the engine modules whose variants to compile (default: all)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="compiling processes (default: one a core)")
    parser.add_argument("--cubin", action="store_true",
                        help="assemble each module into machine code too (ptxas), not PTX alone")
    parser.add_argument("--recorded", metavar="FILE", default=None,
                        help="skip the modules FILE records as compiled (same Warp, arch and target)")
    parser.add_argument("--sample", metavar="K", type=int, default=0,
                        help="with --recorded: compile K of the recorded modules too, drawn at random")
    parser.add_argument("--seed", type=int, default=None,
                        help="the sample's seed (default: a fresh one, printed)")
    parser.add_argument("--record", metavar="FILE", default=None,
                        help="write the hashes of the modules compiled (and of those recorded) to FILE")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be an integer >= 1, got {args.jobs}")
    if args.sample < 0:
        parser.error(f"--sample must be an integer >= 0, got {args.sample}")
    wp.config.quiet = True
    wp.init()
    variants = build_all_variants()
    out = args.out or tempfile.mkdtemp(prefix="warpfoam_cuda_")
    tasks = [("variant", number, block_dim) for number, (kernel, block_dims) in enumerate(variants)
             if kernel.func.__module__ in args.modules for block_dim in block_dims]
    fast = fast_variants()
    tasks += [("fast", number, block_dim) for number, (_, block_dims) in enumerate(fast)
              for block_dim in block_dims]
    keys = [module_key((variants if kind == "variant" else fast)[number][0], block_dim)
            for kind, number, block_dim in tasks]
    recorded = read_record(args.recorded, args.arch, args.cubin) if args.recorded else set()
    known = [i for i, key in enumerate(keys) if key in recorded]
    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(1 << 31)
    sample = set(random.Random(seed).sample(known, min(args.sample, len(known))))
    todo = [i for i, key in enumerate(keys) if key not in recorded or i in sample]
    # the modules are independent: one process a core, each building the
    # variants itself
    with concurrent.futures.ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=_init_worker) as pool:
        compiled = dict(zip(todo, pool.map(_compile_task, [tasks[i] for i in todo], [args.arch] * len(todo),
                                           [out] * len(todo), [args.cubin] * len(todo))))
    for i, (kind, number, block_dim) in enumerate(tasks):
        if i in compiled:
            print(compiled[i])
        else:
            kernel = (variants if kind == "variant" else fast)[number][0]
            print(f"{_line(kind, kernel, block_dim, args.arch)} earlier (its hash recorded in {args.recorded})")
    print(f"{len(tasks)} modules: {len(compiled)} compiled now ({len(sample)} of them a sample of the recorded, "
          f"seed {seed}), "
          f"{len(tasks) - len(compiled)} recorded as compiled (Warp {wp.__version__}, sm_{args.arch}, "
          f"{'cubin' if args.cubin else 'ptx'})")
    if args.record:
        with open(args.record, "w") as f:
            json.dump(dict(record_header(args.arch, args.cubin), modules=sorted(set(keys))), f, indent=0)
            f.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
