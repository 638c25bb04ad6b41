# shellcheck shell=bash disable=SC2034  # res, bin, work and NCU are for the scripts that source this
# What the Nsight Compute scripts (ncu_source.sh, ncu_memory.sh, ncu_walk.sh) share; sourced from the
# repository root with NCU_RES set to their results folder's name under $OUT. Sets res, bin,
# work and NCU (exits 2 without ncu); env.sh puts NVRTC on LD_LIBRARY_PATH.
# shellcheck source=scripts/gpu/env.sh
. scripts/gpu/env.sh
res=$OUT/$NCU_RES
mkdir -p "$res"
NCU=$(command -v ncu || ls /usr/local/cuda*/bin/ncu 2>/dev/null | head -n1)
[ -n "$NCU" ] || { echo "$(basename "$0"): no ncu" >&2; exit 2; }
"$NCU" --version | tail -n1

# ncu_bench TAG LOG NCU_ARGS…: gpu_bench (2 repeats, 2 frames; its results tagged TAG under
# $res) under Nsight Compute with NCU_ARGS, all output into LOG; at most 150 s. Variables set
# on the call (VOLT_BENCH_VOLT, VOLT_NVRTC_LINEINFO) reach the benchmark.
ncu_bench() {
  local tag=$1 log=$2
  shift 2
  VOLT_GPU_OUT=$res VOLT_GPU_WORK=$work VOLT_BENCH_TAG=$tag VOLT_BENCH_REPEATS=2 \
    VOLT_BENCH_FRAMES=2 timeout 150 "$NCU" "$@" "$bin/volt-render-lib-tests" --ignored --exact \
    backend::cuda::gpu_tests::tests::gpu_bench --nocapture --test-threads 1 >"$log" 2>&1
}
