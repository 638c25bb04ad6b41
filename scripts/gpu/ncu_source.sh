#!/usr/bin/env bash
# Per-instruction Nsight Compute counters of the render kernels, to see where the paged
# kernel's extra warp instructions go (docs/BENCHMARKS.md, paged vs in-core):
#
#   scripts/gpu/ncu_source.sh [KERNELS]     (default "volt_seg_march_r80_last volt_render_ahead_run volt_render volt_incore")
#
# One launch of each kernel in gpu_bench's 512³ scene (ET on, the first launch of that kernel),
# compiled with -lineinfo (VOLT_NVRTC_LINEINFO=1), profiled with the SourceCounters,
# InstructionStats and WarpStateStats sections; the source page (per SASS instruction:
# executions, thread executions, stall samples) is exported as CSV. Writes $OUT/ncu-src/ and
# packs it into $OUT/ncu-src.tar.gz. Needs .dev/bin (scripts/gpu/build.sh) and ncu.
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
NCU_RES=ncu-src
# shellcheck source=scripts/gpu/ncu_env.sh
. scripts/gpu/ncu_env.sh
for k in ${1:-volt_seg_march_r80_last volt_render_ahead_run volt_render volt_incore}; do
  s=$SECONDS
  VOLT_NVRTC_LINEINFO=1 ncu_bench ncu-src "$res/$k.log" --section SourceCounters \
    --section InstructionStats --section WarpStateStats -k regex:"^$k\$" -c 1 -o "$res/$k" -f
  echo "ncu $k: exit $? after $((SECONDS - s)) s"
  "$NCU" --import "$res/$k.ncu-rep" --page source --csv --print-source sass >"$res/$k-sass.csv" 2>&1 ||
    "$NCU" --import "$res/$k.ncu-rep" --page source --csv >"$res/$k-sass.csv" 2>&1
  "$NCU" --import "$res/$k.ncu-rep" --page details >"$res/$k-details.txt" 2>&1
  echo "$k: $(wc -l <"$res/$k-sass.csv") source rows"
done
tar -czf "$OUT/ncu-src.tar.gz" -C "$OUT" ncu-src && ls -la "$OUT/ncu-src.tar.gz"
