#!/usr/bin/env bash
# Two builds on the same GPU in one call: scripts/gpu/run_all.sh with the binaries in A, then
# in B (each built by `VOLT_GPU_BIN=DIR scripts/gpu/build.sh` from its commit), the
# generated volumes shared, and the lines to compare side by side: self-test results, and per
# benchmark volume the paged / in-core ratio and every render-kernel variant's time.
#
#   scripts/gpu/ab.sh A B          e.g. scripts/gpu/ab.sh .dev/bin-main .dev/bin
#                                  (carry both folders and .dev/data)
#
# Writes $OUT/a and $OUT/b (run_all.sh's outputs). Exit status: non-zero if either run_all.sh
# failed. Both self-test the variants this checkout's scripts/gpu/variants.sh lists: run it
# from the checkout of the build with more of them (a name the other build lacks fails there
# as an unknown kernel, which says nothing about that build).
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
[ $# -eq 2 ] || { echo "usage: scripts/gpu/ab.sh A B (folders of scripts/gpu/build.sh binaries)" >&2; exit 2; }
OUT=${OUT:-$PWD/target/gpu-out}
rc=0
for side in a b; do
  bin=$1
  [ "$side" = b ] && bin=$2
  mkdir -p "$OUT/$side"
  echo "== $side: $bin ($(date -u +%H:%M:%S) UTC)"
  OUT=$OUT/$side VOLT_GPU_BIN=$(cd "$bin" && pwd) \
    bash scripts/gpu/run_all.sh >/dev/null 2>&1
  r=$?
  echo "== $side: run_all.sh exit $r"
  [ "$r" -ne 0 ] && rc=$r
  grep -E '^(PASSED|FAILED)|^\[[a-z0-9-]+\] (FAIL|FAILED)|^overlap:|== [a-z0-9-]+: exit [^0]' "$OUT/$side/run_all.log"
  grep -E '^== bench-|^[0-9]+×[0-9]+ step .* ET on|^  render kernel per variant' "$OUT/$side/run_all.log"
done
exit $rc
