"""Benchmark of the paper's step on CPU and CUDA; see warpfoam/benchmark.py."""

import sys

from warpfoam.benchmark import main

if __name__ == "__main__":
    sys.exit(main())
