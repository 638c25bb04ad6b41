#!/usr/bin/env bash
# Where the default render kernel's time goes: device time of the walk (`volt_seg_walk`) and
# of the march (`volt_seg_march_r80_last`), one launch each under Nsight Compute with the clocks as
# they are (`--clock-control none`, so the durations compare with gpu_bench's timings of the
# in-core marcher), in gpu_bench's scenes (1280×720, step 0.5, early termination on: the
# default kernel's first launch there).
#
#   scripts/gpu/ncu_walk.sh [VOLT_FILES]     (default: the generated 512³ scene only)
#
# Each VOLT_FILE (e.g. the ocean and u8 spheres volumes that run_all.sh leaves in
# /tmp/volt-gpu-work) is benchmarked as VOLT_BENCH_VOLT; "generated" names the 512³ scene.
# Writes $OUT/ncu-walk/NAME.txt and prints each kernel's duration, registers and achieved
# occupancy. Needs .dev/bin (scripts/gpu/build.sh) and ncu.
set -uo pipefail
# the volumes' paths as given, before the cd below
vols=()
for v in ${1:-generated}; do
  if [ "$v" = generated ]; then vols+=("$v"); else vols+=("$(realpath "$v")"); fi
done
cd "$(dirname "$0")/../.." || exit 2
NCU_RES=ncu-walk
# shellcheck source=scripts/gpu/ncu_env.sh
. scripts/gpu/ncu_env.sh
for v in "${vols[@]}"; do
  name=$(basename "$v" .volt)
  vol=$v
  [ "$v" = generated ] && vol=""  # gpu_bench takes an empty VOLT_BENCH_VOLT as unset
  s=$SECONDS
  VOLT_BENCH_VOLT=$vol ncu_bench "ncu-walk-$name" "$res/$name.txt" --clock-control none \
    --section SpeedOfLight --section Occupancy --section LaunchStats \
    -k regex:'^(volt_seg_walk|volt_seg_march_r80_last)$' -c 2
  echo "== $name: ncu exit $? after $((SECONDS - s)) s"
  grep -E "^  volt_|Duration|Registers Per Thread|Achieved Occupancy" "$res/$name.txt" |
    sed 's/  */ /g' | head -n 30
done
