"""Compile every CUDA kernel variant of the engine for a GPU architecture,
without a GPU (Warp's NVRTC runs on any machine): catches CUDA-only compile
errors before a GPU is at hand.

    python scripts/compile_cuda.py [--arch 90] [--out /tmp/warpfoam_cubins] [--jobs N]
"""

import argparse
import glob
import os
import tempfile

import warp as wp

from warpfoam.blocks import block_step_kernel, pack_kernel
from warpfoam.box import _advance_kernel
from warpfoam.dynamics import dynamics_kernels
from warpfoam.forces import PARTNER_LANES, SUM_BLOCK, count_kernel, force_kernel
from warpfoam.guard import overlap_kernel, state_copy_kernel
from warpfoam.laws import contact_law
from warpfoam.neighbours import ALL_PAIRS_LANES, all_pairs_kernel, cell_kernels, neighbour_kernels
from warpfoam.observables import bubble_sums_kernel, dissipative_kernel
from warpfoam.ordering import _kernels as ordering_kernels

#: module -> block sizes it is launched with (256 is Warp's default)
BLOCK_DIMS = {
    "warpfoam.forces": (256, PARTNER_LANES),
    "warpfoam.observables": (256, PARTNER_LANES),
    "warpfoam.blocks": (32, 128, 256),
    "warpfoam.dynamics": (256,),
    "warpfoam.neighbours": (256, ALL_PAIRS_LANES),
    "warpfoam.box": (256,),
    "warpfoam.ordering": (256,),
    "warpfoam.guard": (256,),
}


def build_all_variants():
    for law in ("approximate", "harmonic"):
        law = contact_law(law)
        for dtype in (wp.float32, wp.float64):
            for lanes, sum_block in ((1, 0), (1, SUM_BLOCK), (PARTNER_LANES, 0)):
                force_kernel(dtype, law, lanes, sum_block)
                count_kernel(dtype, law, lanes)
                if lanes == 1 and law.needs_contact_numbers:  # contact masks
                    count_kernel(dtype, law, lanes, masked=True)
                    count_kernel(dtype, law, lanes, masked=True, moments=True)  # with the stress's moments
                    force_kernel(dtype, law, lanes, sum_block, False, False, True, heun=1, masked=True)
                    force_kernel(dtype, law, lanes, sum_block, False, False, True, heun=1, masked=True,
                                 with_energy=False, moments=True)  # the stress alone, the moments given
                    force_kernel(dtype, law, lanes, sum_block, False, True, with_sums=False, heun=2, masked=True,
                                 with_energy=False)
                dissipative_kernel(dtype, lanes, sum_block)
                dissipative_kernel(dtype, lanes, sum_block, False, False, True)  # with the contacts
                for packed in (False, True):
                    force_kernel(dtype, law, lanes, sum_block, False, packed)
                    force_kernel(dtype, law, lanes, sum_block, False, packed, True)  # with the dissipative stress
                    # no sums
                    force_kernel(dtype, law, lanes, sum_block, False, packed, with_sums=False, with_energy=False)
                if lanes == 1:  # the walks that make a Heun step's halves
                    force_kernel(dtype, law, lanes, sum_block, False, False, True, heun=1)
                    force_kernel(dtype, law, lanes, sum_block, False, False, with_sums=False, heun=2, with_energy=False)
            block_step_kernel(dtype, law)
            block_step_kernel(dtype, law, False, False, False, True, True)  # dissipative from the forces
            block_step_kernel(dtype, law, False, True)  # packed gathers
            block_step_kernel(dtype, law, False, False, True)  # rebuilds inside the blocks
    for dtype in (wp.float32, wp.float64):
        dynamics_kernels(dtype)
        neighbour_kernels(dtype)
        cell_kernels(dtype)
        all_pairs_kernel(dtype, ALL_PAIRS_LANES)
        all_pairs_kernel(dtype, 1)
        _advance_kernel(dtype)
        bubble_sums_kernel(dtype)
        pack_kernel(dtype)
        ordering_kernels(dtype)
        overlap_kernel(dtype)
        state_copy_kernel(dtype)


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
            (dissipative_kernel(wp.float32, 1, 0, True, True, True), (256,)),
            (count_kernel(wp.float32, law, PARTNER_LANES, True), (PARTNER_LANES,)),
            (dissipative_kernel(wp.float32, PARTNER_LANES, 0, True), (PARTNER_LANES,)),
            (block_step_kernel(wp.float32, law, True), (256,)),
            (block_step_kernel(wp.float32, law, True, False, True), (256,)),
            (block_step_kernel(wp.float32, law, True, True), (256,))]


def compile_module(module, block_dim, arch, target):
    module.options["block_dim"] = block_dim
    wp.compile_aot_module(module, arch=arch, module_dir=target, use_ptx=False)
    return glob.glob(os.path.join(target, "*.cubin"))


def _init_worker():
    wp.config.quiet = True
    wp.init()
    build_all_variants()


def _compile_task(task, arch, out):
    """One (kind, key, block size) of the work list, in a worker process:
    a module of every variant, or the fast-math module of one variant."""
    kind, key, block_dim = task
    if kind == "module":
        module = wp.get_module(key)
        cubins = compile_module(module, block_dim, arch, os.path.join(out, f"{key}_{block_dim}"))
        return (f"{key:<22} block {block_dim:4d}: {len(module.kernels)} kernels (every variant) compiled for "
                f"sm_{arch} ({', '.join(os.path.basename(c) for c in cubins)})")
    kernel = fast_variants()[key][0]
    assert kernel.module.options["fast_math"], kernel.key
    cubins = compile_module(kernel.module, block_dim, arch, os.path.join(out, f"fast{key}_{block_dim}"))
    return (f"fast math {kernel.key.rsplit('__', 1)[-1]:<12} block {block_dim:4d}: 1 kernel compiled for "
            f"sm_{arch} ({', '.join(os.path.basename(c) for c in cubins)})")


def main(argv=None):
    import concurrent.futures
    import multiprocessing

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", type=int, default=90)
    parser.add_argument("--out", default=None)
    parser.add_argument("--modules", nargs="*", default=list(BLOCK_DIMS))
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="compiling processes (default: one a core)")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be an integer >= 1, got {args.jobs}")
    wp.config.quiet = True
    wp.init()
    build_all_variants()
    out = args.out or tempfile.mkdtemp(prefix="warpfoam_cubins_")
    tasks = [("module", name, block_dim) for name in args.modules for block_dim in BLOCK_DIMS[name]]
    tasks += [("fast", number, block_dim) for number, (_, block_dims) in enumerate(fast_variants())
              for block_dim in block_dims]
    # the modules are independent: one process a core, each loading the
    # variants itself, the longest tasks (whole modules) first
    with concurrent.futures.ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=_init_worker) as pool:
        lines = list(pool.map(_compile_task, tasks, [args.arch] * len(tasks), [out] * len(tasks)))
    for line in lines:
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
