"""Every CUDA kernel variant compiles, with or without a GPU (Warp's NVRTC
needs no driver): CUDA-only compile errors show up on the CPU-only CI. Each
module is compiled to PTX, the whole of NVRTC's compile (every error of the
generated source); `scripts/compile_cuda.py --cubin` assembles machine code
too (ptxas's register and shared-memory limits), a third longer."""

import subprocess
import sys
from pathlib import Path


def test_every_cuda_kernel_compiles_for_sm90(tmp_path):
    script = Path(__file__).parent.parent / "scripts" / "compile_cuda.py"
    done = subprocess.run([sys.executable, str(script), "--arch", "90", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=3600)  # only a hung process
    assert done.returncode == 0, done.stderr[-3000:]
    lines = [line for line in done.stdout.splitlines() if "compiled for sm_90" in line]
    assert any(line.startswith("warpfoam.blocks") and "block  256" in line for line in lines), done.stdout
    assert any(line.startswith("warpfoam.forces") and "block   32" in line for line in lines), done.stdout
    for module in ("warpfoam.adaptive", "warpfoam.quasistatic", "warpfoam.guard", "warpfoam.dynamics"):
        assert any(line.startswith(module) for line in lines), (module, done.stdout)
    assert len(list(tmp_path.glob("*/*.ptx"))) == len(lines)
