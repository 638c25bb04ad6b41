#!/usr/bin/env bash
# Nsight Compute memory counters of the render kernels: does the paged kernel lose to the
# in-core marcher in the texture cache (hit rate, sectors), in local memory (its leaf queue
# lives there) or in occupancy?
#
#   scripts/gpu/ncu_memory.sh [KERNELS]     (default "volt_incore volt_render_ahead_run volt_seg_march_r80_last volt_seg_walk")
#
# One launch of each kernel in gpu_bench's 512³ scene (1280×720, step 0.5, early termination
# on: the kernel's first launch there), with the SpeedOfLight, Occupancy, LaunchStats,
# MemoryWorkloadAnalysis (with its tables: L1/TEX per access kind, L2, device memory) and
# WarpStateStats sections. Writes $OUT/ncu-mem/KERNEL.txt (the details page) and prints a
# summary of the rows that answer the question. Needs .dev/bin (scripts/gpu/build.sh) and ncu.
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
NCU_RES=ncu-mem
# shellcheck source=scripts/gpu/ncu_env.sh
. scripts/gpu/ncu_env.sh
for k in ${1:-volt_incore volt_render_ahead_run volt_seg_march_r80_last volt_seg_walk}; do
  s=$SECONDS
  ncu_bench ncu-mem "$res/$k.txt" --section SpeedOfLight --section Occupancy \
    --section LaunchStats --section MemoryWorkloadAnalysis \
    --section MemoryWorkloadAnalysis_Tables --section WarpStateStats -k regex:"^$k\$" -c 1
  echo "== $k: ncu exit $? after $((SECONDS - s)) s"
  grep -E "Duration|Registers Per Thread|Achieved Occupancy|Theoretical Occupancy|Local Memory|L1/TEX Hit Rate|L2 Hit Rate|Mem(ory)? Throughput|L1/TEX Cache Throughput|Texture|Local|Stall|Warp Cycles Per Issued|Dynamic Shared|Shared Memory Configuration|Driver Shared" \
    "$res/$k.txt" | sed 's/  */ /g' | head -n 60
done
