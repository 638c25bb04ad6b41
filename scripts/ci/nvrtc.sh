# shellcheck shell=bash
# Sourced by .ci/run: makes NVRTC (CUDA's run-time compiler, no GPU needed) loadable so that the
# kernel-compile test (`backend::cuda::nvrtc::tests::every_kernel_compiles_for_sm_90`) can
# compile every kernel in kernels/ for sm_90 on a machine without a GPU.
#
# Installs the PyPI wheel nvidia-cuda-nvrtc (CUDA 13.0, the version of the GPU machines'
# driver 580) with pip into target/nvrtc (kept between runs, ignored by git) and prepends its
# lib folder to LD_LIBRARY_PATH. Only NVRTC is installed: no driver, no toolkit.
#
# Also makes sure a C++ compiler is there for the kernels' host-emulation test
# (backend/cuda/emulation.rs, which skips without one).
#
# Override the version with VOLT_NVRTC_VERSION, the folder with VOLT_NVRTC_DIR.
# Works sourced (exports into the caller) or run (then only checks the install).

volt_nvrtc_version=${VOLT_NVRTC_VERSION:-13.0.88}
volt_nvrtc_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
volt_nvrtc_dir=${VOLT_NVRTC_DIR:-$volt_nvrtc_root/target/nvrtc/$volt_nvrtc_version}
volt_nvrtc_lib=$volt_nvrtc_dir/nvidia/cu13/lib

if [ ! -f "$volt_nvrtc_lib/libnvrtc.so.13" ]; then
  if ! command -v python3 >/dev/null 2>&1 || ! python3 -m pip --version >/dev/null 2>&1; then
    # Debian's pip; `pip install --target` is allowed even where the system Python is
    # "externally managed".
    apt-get update -qq && apt-get install -y -qq python3-pip >/dev/null
  fi
  echo "nvrtc.sh: installing nvidia-cuda-nvrtc==$volt_nvrtc_version into $volt_nvrtc_dir" >&2
  python3 -m pip install -q --no-deps --only-binary=:all: --no-compile --disable-pip-version-check --root-user-action=ignore \
    --target "$volt_nvrtc_dir" "nvidia-cuda-nvrtc==$volt_nvrtc_version"
fi
if [ ! -f "$volt_nvrtc_lib/libnvrtc.so.13" ]; then
  echo "nvrtc.sh: $volt_nvrtc_lib/libnvrtc.so.13 missing after install" >&2
  # shellcheck disable=SC2317 # exit only when run rather than sourced
  return 1 2>/dev/null || exit 1
fi
if ! command -v c++ >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then
  apt-get update -qq && apt-get install -y -qq g++ >/dev/null || echo "nvrtc.sh: no g++; the emulation test will skip" >&2
fi
# libnvrtc dlopens libnvrtc-builtins.so.13.0 from the same search path.
export LD_LIBRARY_PATH="$volt_nvrtc_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
echo "nvrtc.sh: NVRTC $volt_nvrtc_version from $volt_nvrtc_lib" >&2
unset volt_nvrtc_version volt_nvrtc_root volt_nvrtc_dir volt_nvrtc_lib
