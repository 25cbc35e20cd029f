"""Registers and spills of the engine's main CUDA kernels for sm_90, without a GPU.

Warp's NVRTC writes each kernel's PTX; the CUDA toolkit's ``ptxas -v``
assembles it and reports registers, stack and spills — what decides how
many warps an SM holds. Give the root of a warpfoam tree (this one, or an
export of an earlier commit) to compare versions:

    python scripts/dev/ptx_registers.py [ROOT] [--ptxas /usr/local/cuda/bin/ptxas]

NVRTC may write a PTX version newer than the installed ptxas reads; the
header is then lowered to the ptxas version (the kernels use nothing newer).
"""

import argparse
import glob
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile

#: the kernels that the speed targets run (indices into compile_cuda.fast_variants())
KERNELS = {"system blocks (the default on a GPU)": 16, "predict walk, masked, moments (702464)": 15,
           "count walk with the moments (702464)": 14, "correct walk, masked (702464)": 10,
           "predict walk, masked": 9, "system blocks, unpacked": 24, "32-lane force walk": 0}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", nargs="?", default=os.path.join(os.path.dirname(__file__), "..", ".."))
    parser.add_argument("--ptxas", default=shutil.which("ptxas") or "/usr/local/cuda/bin/ptxas")
    args = parser.parse_args(argv)
    root = os.path.abspath(args.root)
    sys.path.insert(0, root)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    version = re.search(r"release (\d+)\.(\d+)", subprocess.run([args.ptxas, "--version"], capture_output=True,
                                                                text=True).stdout)
    # PTX ISA of a toolkit: CUDA 12.x reads 8.x, 13.x reads 9.x
    ptx_version = f"{int(version.group(1)) - 4}.{version.group(2)}" if version else None
    spec = importlib.util.spec_from_file_location("compile_cuda", os.path.join(root, "scripts", "compile_cuda.py"))
    compile_cuda = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compile_cuda)
    variants = compile_cuda.fast_variants()
    for name, index in KERNELS.items():
        kernel, block_dims = variants[index]
        kernel.module.options["block_dim"] = block_dims[0]
        out = tempfile.mkdtemp(prefix="warpfoam_ptx_")
        wp.compile_aot_module(kernel.module, arch=90, module_dir=out, use_ptx=True)
        for ptx in glob.glob(os.path.join(out, "*.ptx")):
            text = open(ptx).read()
            if ptx_version:
                text = re.sub(r"^\.version \d+\.\d+", f".version {ptx_version}", text, count=1, flags=re.M)
                open(ptx, "w").write(text)
            done = subprocess.run([args.ptxas, "-arch=sm_90", "-v", ptx, "-o", os.devnull], capture_output=True,
                                  text=True)
            report = [line.split("info    : ")[-1].strip() for line in done.stderr.splitlines()
                      if "registers" in line or "spill" in line]
            print(f"{name:<42} {kernel.key.rsplit('__', 1)[-1]:<62} {' ; '.join(report[-2:]) or done.stderr[-200:]}")
        shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
