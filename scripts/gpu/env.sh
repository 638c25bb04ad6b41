# shellcheck shell=bash disable=SC2034  # OUT, bin, work and nvrtc_dir are for the scripts that source this
# What the GPU-machine scripts share; sourced from the repository root. Sets OUT (default
# target/gpu-out), bin (VOLT_GPU_BIN, default .dev/bin) and work (VOLT_GPU_WORK, default
# /tmp/volt-gpu-work), creating OUT and work, and puts NVRTC (libnvrtc.so.13) on
# LD_LIBRARY_PATH: the toolkit's, else a pip wheel's (PyTorch brings nvidia-cuda-nvrtc), else
# the loader's; nvrtc_dir is where it was found, empty if nowhere.
OUT=${OUT:-$PWD/target/gpu-out}
mkdir -p "$OUT"
bin=${VOLT_GPU_BIN:-$PWD/.dev/bin}
work=${VOLT_GPU_WORK:-/tmp/volt-gpu-work}
mkdir -p "$work"
nvrtc_dir=""
for d in /usr/local/cuda/lib64 /usr/local/cuda/targets/x86_64-linux/lib /usr/local/cuda-13*/lib64; do
  if [ -e "$d/libnvrtc.so.13" ]; then nvrtc_dir=$d; break; fi
done
if [ -z "$nvrtc_dir" ]; then
  for py in python3 python; do
    d=$("$py" -c 'import nvidia, os; print(os.path.dirname(list(nvidia.__path__)[0]))' 2>/dev/null) || continue
    f=$(find "$d" -name 'libnvrtc.so.13*' 2>/dev/null | head -n1)
    if [ -n "$f" ]; then nvrtc_dir=$(dirname "$f"); break; fi
  done
fi
if [ -z "$nvrtc_dir" ]; then
  f=$(ldconfig -p 2>/dev/null | grep -o '/[^ ]*libnvrtc.so.13[^ ]*' | head -n1)
  [ -n "$f" ] && nvrtc_dir=$(dirname "$f")
fi
[ -n "$nvrtc_dir" ] && export LD_LIBRARY_PATH="$nvrtc_dir${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
