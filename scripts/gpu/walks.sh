#!/usr/bin/env bash
# The segments kernels' walk bounded to fewer registers (VOLT_SEG_WALK, render.rs SEG_WALKS)
# against the default walk: for each bounded walk, the GPU self-test and gpu_bench on the
# generated 512³ scene and on the ocean and u8 spheres volumes that run_all.sh leaves in
# /tmp/volt-gpu-work (run it first). Prints each run's paged/in-core lines and per-variant
# kernel times; writes $OUT/bench-walk-*.json. Needs .dev/bin (scripts/gpu/build.sh).
#
#   scripts/gpu/walks.sh [WALKS]     (default "r72 r64")
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
# shellcheck source=scripts/gpu/env.sh
. scripts/gpu/env.sh
export VOLT_GPU_OUT=$OUT VOLT_GPU_WORK=$work VOLT_KERNEL_CACHE=$work/kernel-cache
tests=$bin/volt-render-lib-tests
for w in ${1:-r72 r64}; do
  echo "== walk $w: self-test"
  VOLT_SEG_WALK=$w "$tests" --ignored --exact backend::cuda::gpu_tests::tests::gpu_selftest \
    --nocapture --test-threads 1 2>&1 | grep -E "PASSED|FAILED|volt_seg_walk"
  for v in generated "$work/ocean-1801x1197x80.volt" "$work/spheres-1024-u8.volt"; do
    name=$(basename "$v" .volt)
    [ "$v" = generated ] && v=""
    echo "== walk $w: bench $name"
    VOLT_SEG_WALK=$w VOLT_BENCH_VOLT=$v VOLT_BENCH_TAG="walk-$w-$name" timeout 300 "$tests" \
      --ignored --exact backend::cuda::gpu_tests::tests::gpu_bench --nocapture \
      --test-threads 1 2>&1 | grep -E "^1280|per variant"
  done
done
