#!/usr/bin/env bash
# Nsight Compute over one eager step of the benchmark's state: each kernel
# matching KERNELS is replayed and its counters read (speed of light, memory
# tables, warp stalls, occupancy, launch and scheduler statistics). The
# kernels' CUDA-event times of 30 steps come first (kernel_times.py), then
# one step inside cuProfilerStart/Stop. Results in $OUT: profile.ncu-rep,
# raw.csv (every metric, one row a kernel), details.txt, kernel_times.txt.
# SIZE, FLAGS (kernel_times.py's), KERNELS, LIMIT override.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv | tee "$OUT/gpu.txt"
NCU=$(command -v ncu || ls /opt/nvidia/nsight-compute/*/ncu 2>/dev/null | head -1)
echo "ncu: $NCU"
KERNELS=${KERNELS:-"count_contacts|pair_forces|build_list_cells|bin_bubbles|heun|decide_build|reset_tracking|restart_tracking"}
timeout "${LIMIT:-400}" "$NCU" --profile-from-start off --clock-control none --cache-control none \
  -k "regex:$KERNELS" \
  --section SpeedOfLight --section MemoryWorkloadAnalysis_Tables --section WarpStateStats \
  --section Occupancy --section LaunchStats --section SchedulerStats --section ComputeWorkloadAnalysis \
  --section InstructionStats \
  -o "$OUT/profile" -f \
  python3 scripts/kernel_times.py --sizes "${SIZE:-702464}" --steps 30 --profile-steps 1 ${FLAGS:-} \
  > "$OUT/kernel_times.txt" 2>&1
echo "ncu rc $?"
grep -v "^==PROF==" "$OUT/kernel_times.txt" | grep -E "N = |us/step" | head -30
"$NCU" -i "$OUT/profile.ncu-rep" --page raw --csv > "$OUT/raw.csv" 2>&1
"$NCU" -i "$OUT/profile.ncu-rep" --page details > "$OUT/details.txt" 2>&1
grep -E "^  [a-z_]+.*\(|Duration|Memory Throughput|DRAM Throughput|L1/TEX Hit|L2 Hit|Compute \(SM\) Th|Achieved Occ|Registers Per|Warp Cycles Per Issued" "$OUT/details.txt" | head -120
