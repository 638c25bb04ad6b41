#!/usr/bin/env bash
# The one script to run on the GPU machine. Needs the binaries that scripts/gpu/build.sh puts in
# .dev/bin/ (carry ".dev/bin"); builds nothing and installs nothing.
#
#   scripts/gpu/run_all.sh
#
# 1. the device (nvidia-smi) and where NVRTC was found;
# 2. the GPU self-test: CPU-vs-GPU parity (PSNR, max |Δ|), homogeneous slabs (1 − e^(−σL)),
#    traversal and texture-unit probes (backend/cuda/selftest.rs);
# 3. frames paged ahead (`--overlap`, the session's frame_then) byte-identical to frames one
#    after the other, with a roomy and a tight cache and with prefetch (gpu_tests.rs);
#    the CLI's own `volt-render selftest --require-gpu`, when that binary is there;
# 4. the benchmarks (backend/cuda/bench.rs): paging vs pinned cuMemcpy, paged vs in-core, the
#    per-frame split; on a generated 512³ volume (64³ and 128³ bricks), and on `volt-brick synth
#    ocean` and an uncompressed u8 `synth spheres` 1024³ when volt-brick is there.
# Writes under $OUT (default target/gpu-out): run_all.log, selftest.json, bench-*.json,
# images.tar.gz (images of failed parity checks, if any). Numbers are measured, never written
# in here. Exit status: 0 only if the self-test passed.
# VOLT_GPU_BIN=DIR runs the binaries in DIR instead of .dev/bin (another commit's build, carried
# beside it); scale.sh, session.sh and ncu_source.sh take it too.
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
# shellcheck source=scripts/gpu/env.sh
. scripts/gpu/env.sh
exec > >(tee -a "$OUT/run_all.log") 2>&1
export VOLT_GPU_OUT=$OUT VOLT_GPU_WORK=$work VOLT_KERNEL_CACHE=$work/kernel-cache
export RUST_BACKTRACE=1

echo "== run_all.sh $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(hostname)"
nvidia-smi --query-gpu=name,driver_version,memory.total,memory.used,temperature.gpu,clocks.sm,clocks.max.sm,power.draw \
  --format=csv 2>&1 || echo "nvidia-smi failed"
nproc 2>/dev/null | sed 's/^/cpus: /'
if [ ! -x "$bin/volt-render-lib-tests" ]; then
  echo "run_all.sh: $bin/volt-render-lib-tests missing: run scripts/gpu/build.sh here first and carry .dev/bin" >&2
  exit 2
fi

# NVRTC, found by env.sh.
if [ -n "$nvrtc_dir" ]; then
  echo "NVRTC: $nvrtc_dir"
else
  echo "NVRTC: libnvrtc.so.13 not found; the kernels cannot be compiled (the self-test will say so)"
fi
ldd "$bin/volt-render-lib-tests" | grep -i "not found" && echo "run_all.sh: missing shared libraries (above)"

run() { # name timeout command...
  local name=$1 t=$2
  shift 2
  echo
  echo "== $name: $*"
  local s=$SECONDS
  timeout "$t" "$@"
  local rc=$?
  echo "== $name: exit $rc after $((SECONDS - s)) s"
  return $rc
}

tests=$bin/volt-render-lib-tests
run selftest 300 "$tests" --ignored --exact backend::cuda::gpu_tests::tests::gpu_selftest \
  --nocapture --test-threads 1
selftest_rc=$?
# The same checks with the render kernel's other variants (RenderKernel), so that the
# benchmark's fastest variant is known to be correct too.
# shellcheck source=scripts/gpu/variants.sh
. scripts/gpu/variants.sh
for k in ${VOLT_KERNEL_VARIANTS#* }; do  # the default (the first) ran above
  VOLT_RENDER_KERNEL=$k run selftest-$k 120 "$tests" --ignored --exact \
    backend::cuda::gpu_tests::tests::gpu_selftest --nocapture --test-threads 1 |
    grep -E '^(FAIL|PASSED|FAILED)' | sed "s/^/[$k] /"
done

# The pager's DMA from a registered file mapping against staging, block for block.
run direct 120 "$tests" --ignored --exact backend::cuda::gpu_tests::tests::gpu_direct_paging_equals_staging \
  --nocapture --test-threads 1
# Frames paged ahead (--overlap) against frames one after the other, byte for byte.
run overlap 120 "$tests" --ignored --exact backend::cuda::gpu_tests::tests::gpu_overlap_frames_identical \
  --nocapture --test-threads 1

if [ -x "$bin/volt-render" ] && "$bin/volt-render" --help 2>/dev/null | grep -q selftest; then
  run cli-selftest 300 "$bin/volt-render" selftest --require-gpu --dir "$work/cli-selftest"
fi

# Benchmarks: the generated volume (512³ f32, 64³ bricks, smooth field with a NaN island).
VOLT_BENCH_TAG=generated run bench-generated 420 "$tests" --ignored --exact \
  backend::cuda::gpu_tests::tests::gpu_bench --nocapture --test-threads 1
# The ocean-like file (flat, NaN land) when volt-brick is there and time is left in a
# 10-minute call (synth takes ~15 s on 16 cores, the benchmarks about a minute).
if [ -x "$bin/volt-brick" ] && [ "$SECONDS" -lt "${VOLT_OCEAN_DEADLINE_S:-330}" ]; then
  ocean=$work/ocean-1801x1197x80.volt
  if [ ! -f "$ocean" ]; then
    run synth-ocean 300 "$bin/volt-brick" synth ocean --dims 1801,1197,80 -o "$ocean" --progress never
  fi
  if [ -f "$ocean" ]; then
    VOLT_BENCH_TAG=ocean VOLT_BENCH_VOLT=$ocean run bench-ocean 420 "$tests" --ignored --exact \
      backend::cuda::gpu_tests::tests::gpu_bench --nocapture --test-threads 1
  fi
fi

# The same volume in 128³ bricks (8× fewer leaves, about half the lookups per ray): how
# much of the paged kernel's extra time is per leaf rather than per sample.
if [ "$SECONDS" -lt "${VOLT_OCEAN_DEADLINE_S:-330}" ]; then
  VOLT_BENCH_TAG=b128 VOLT_BENCH_BRICK=128 VOLT_BENCH_FRAMES=12 run bench-b128 300 "$tests" --ignored \
    --exact backend::cuda::gpu_tests::tests::gpu_bench --nocapture --test-threads 1
fi

# An uncompressed u8 file (the integer path: raw bricks by DMA, converted by volt_pager_typed;
# GPU run 30): paging measured in f32 texels, so it can pass the f32 cuMemcpy (synth ~10 s).
if [ -x "$bin/volt-brick" ] && [ "$SECONDS" -lt "${VOLT_OCEAN_DEADLINE_S:-330}" ]; then
  u8=$work/spheres-1024-u8.volt
  if [ ! -f "$u8" ]; then
    run synth-u8 120 "$bin/volt-brick" synth spheres --dims 1024,1024,1024 --dtype u8 -o "$u8" \
      --progress never
  fi
  if [ -f "$u8" ]; then
    VOLT_BENCH_TAG=u8 VOLT_BENCH_VOLT=$u8 run bench-u8 300 "$tests" --ignored --exact \
      backend::cuda::gpu_tests::tests::gpu_bench --nocapture --test-threads 1
  fi
fi

if [ -d "$OUT/selftest-images" ] && [ -n "$(ls -A "$OUT/selftest-images" 2>/dev/null)" ]; then
  tar -czf "$OUT/images.tar.gz" -C "$OUT" selftest-images && rm -rf "$OUT/selftest-images"
fi
rm -rf "$OUT/selftest-images"

echo
echo "== summary"
echo "self-test exit status: $selftest_rc (0 = every check passed)"
grep -E '^FAIL ' "$OUT/run_all.log" || echo "no failed checks listed"
grep -E '^(PASSED|FAILED): ' "$OUT/run_all.log" || true
grep -E '^(paging|frames|[0-9]+×[0-9]+ step)' "$OUT/run_all.log" || true
ls -la "$OUT"
exit $selftest_rc
