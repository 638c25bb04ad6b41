# shellcheck shell=bash disable=SC2034  # res, bin, work and NCU are for the scripts that source this
# What the Nsight Compute scripts (ncu_source.sh, ncu_memory.sh, ncu_walk.sh) share; sourced from the
# repository root with NCU_RES set to their results folder's name under $OUT. Sets res, bin,
# work and NCU (exits 2 without ncu), and puts the toolkit's NVRTC on LD_LIBRARY_PATH.
OUT=${OUT:-$PWD/target/gpu-out}
res=$OUT/$NCU_RES
mkdir -p "$res"
bin=${VOLT_GPU_BIN:-$PWD/.dev/bin}
work=${VOLT_GPU_WORK:-/tmp/volt-gpu-work}
mkdir -p "$work"
NCU=$(command -v ncu || ls /usr/local/cuda*/bin/ncu 2>/dev/null | head -n1)
[ -n "$NCU" ] || { echo "$(basename "$0"): no ncu" >&2; exit 2; }
for d in /usr/local/cuda/lib64 /usr/local/cuda/targets/x86_64-linux/lib; do
  [ -e "$d/libnvrtc.so.13" ] && export LD_LIBRARY_PATH="$d${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" && break
done
"$NCU" --version | tail -n1
