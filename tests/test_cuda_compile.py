"""Every CUDA kernel variant compiles, with or without a GPU (Warp's NVRTC
needs no driver): CUDA-only compile errors show up on the CPU-only CI. Each
module is compiled by NVRTC and assembled into sm_90 machine code by ptxas
(its register and shared-memory limits checked too).

A module is named by Warp's hash of its generated code and options: the
modules whose hashes tests/data/cuda_compiled_sm90.json records compiled
for sm_90 with this Warp (written by `scripts/compile_cuda.py --cubin
--record` after a compile of all of them, and by nothing else), and compile
again the same. The test compiles every module it does not record (each
kernel changed since, every module under another Warp) and 12 of the
recorded ones, drawn afresh each day (the seed is printed): over time every
entry is compiled again."""

import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).parent.parent
RECORD = ROOT / "tests" / "data" / "cuda_compiled_sm90.json"


def test_every_cuda_kernel_compiles_for_sm90(tmp_path):
    script = ROOT / "scripts" / "compile_cuda.py"
    done = subprocess.run([sys.executable, str(script), "--arch", "90", "--cubin", "--out", str(tmp_path),
                           "--recorded", str(RECORD), "--sample", "12", "--seed", time.strftime("%Y%m%d")],
                          capture_output=True, text=True, timeout=3600)  # only a hung process
    assert done.returncode == 0, done.stderr[-3000:]
    lines = [line for line in done.stdout.splitlines() if "compiled for sm_90" in line]
    assert any(line.startswith("warpfoam.blocks") and "block  256" in line for line in lines), done.stdout
    assert any(line.startswith("warpfoam.forces") and "block   32" in line for line in lines), done.stdout
    for module in ("warpfoam.adaptive", "warpfoam.quasistatic", "warpfoam.guard", "warpfoam.dynamics"):
        assert any(line.startswith(module) for line in lines), (module, done.stdout)
    now = [line for line in lines if not line.endswith(f"(its hash recorded in {RECORD})")]
    total, compiled = map(int, re.search(r"^(\d+) modules: (\d+) compiled now", done.stdout, re.M).groups())
    assert total == len(lines) and compiled == len(now) >= 12  # every module: compiled now or recorded
    assert len(list(tmp_path.glob("*/*.cubin"))) == compiled
