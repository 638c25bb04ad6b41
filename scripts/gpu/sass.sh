#!/usr/bin/env bash
# The kernels' SASS for sm_90 on this GPU-less machine, and each kernel's registers and spills:
# what ptxas makes of a kernel change, before any GPU time is spent on it.
#
#   scripts/gpu/sass.sh [KERNEL…]      (default: the default render kernel and the in-core one)
#
# Compiles every file of kernels/ with NVRTC as the renderer does (the compile test,
# backend::cuda::nvrtc::tests::every_kernel_compiles_for_sm_90, with VOLT_CUBIN_DIR), prints
# the ptxas report per kernel, and writes target/sass/KERNEL.sass (cuobjdump -sass) for each
# KERNEL named. Installs NVRTC (scripts/ci/nvrtc.sh) and the PyPI wheels nvidia-cuda-cuobjdump
# and nvidia-cuda-nvdisasm (VOLT_SASS_TOOLS, default 13.5.37: newer than NVRTC is fine, they
# only read sm_90) into target/sass/tools on first use; no driver, no GPU.
set -euo pipefail
cd "$(dirname "$0")/../.."
. scripts/ci/nvrtc.sh
out=target/sass
tools=$out/tools
mkdir -p "$out/cubin"
cuobjdump=$tools/nvidia/cu13/bin/cuobjdump
if [ ! -x "$cuobjdump" ] || [ ! -x "$tools/nvidia/cu13/bin/nvdisasm" ]; then
  # cuobjdump -sass runs nvdisasm, found beside it (NVDISASM_PATH below)
  python3 -m pip install -q --no-deps --only-binary=:all: --no-compile --disable-pip-version-check \
    --root-user-action=ignore --target "$tools" "nvidia-cuda-cuobjdump==${VOLT_SASS_TOOLS:-13.5.37}" \
    "nvidia-cuda-nvdisasm==${VOLT_SASS_TOOLS:-13.5.37}"
  chmod +x "$tools"/nvidia/cu13/bin/*
fi
export NVDISASM_PATH=$PWD/$tools/nvidia/cu13/bin
VOLT_CUBIN_DIR=$PWD/$out/cubin VOLT_REQUIRE_NVRTC=1 cargo test --release -q -p volt-render --lib -- \
  --exact backend::cuda::nvrtc::tests::every_kernel_compiles_for_sm_90 --nocapture >"$out/ptxas.log" 2>&1 ||
  { tail -n 40 "$out/ptxas.log" >&2; exit 1; }
# One line per kernel: name, registers, spill stores.
awk '/Compiling entry function/ { k = $0; sub(/.*function .\x27?/, "", k); sub(/\x27.*/, "", k) }
     /bytes spill stores/ { sp = $0; sub(/ bytes spill stores.*/, "", sp); sub(/.*, /, "", sp) }
     /Used [0-9]+ registers/ && k != "" { r = $0; sub(/.*Used /, "", r); sub(/ registers.*/, "", r);
       printf "%-34s %4s registers %5s bytes spilled\n", k, r, sp; k = "" }' "$out/ptxas.log"
[ $# -gt 0 ] || set -- volt_seg_march_r80_last volt_incore
for k in "$@"; do
  for c in "$out"/cubin/*.cubin; do
    if "$cuobjdump" -sass -fun "$k" "$c" >"$out/$k.sass" 2>/dev/null && grep -q "Function : $k" "$out/$k.sass"; then
      echo "$out/$k.sass: $(grep -c '/\*[0-9a-f]\{4,\}\*/' "$out/$k.sass") instructions"
      continue 2
    fi
  done
  rm -f "$out/$k.sass"
  echo "sass.sh: no kernel $k in kernels/" >&2
  exit 1
done
