#!/usr/bin/env bash
# The test command (README, .ci/run): installs what the tests need when missing, then runs
# every test of the workspace. NVRTC (from a PyPI wheel, no GPU needed) makes the
# kernel-compile test compile every CUDA kernel for sm_90; it fails instead of skipping here.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --tests
# shellcheck source=/dev/null
. scripts/ci/nvrtc.sh
export VOLT_REQUIRE_NVRTC=1
# the end-to-end tests (tests/) run the real binaries: build them first (cargo builds a
# package's binaries for its own integration tests only)
cargo build --workspace --bins
cargo test --workspace "$@"
