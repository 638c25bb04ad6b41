#!/usr/bin/env bash
# Builds, on this (GPU-less) machine, what scripts/gpu/run_all.sh runs on the GPU machine, into
# .dev/bin/ (ignored by git; carry it with the run):
#   volt-render-lib-tests   the volt-render library's test binary: the GPU self-test and the
#                           GPU benchmarks are #[ignore]d tests in it (backend/cuda/gpu_tests.rs)
#   volt-render, volt-brick release binaries, when they build (the CLI's own `selftest`)
# Nothing CUDA is needed here: kernels are compiled by NVRTC on the GPU machine at start-up.
# VOLT_GPU_BIN=DIR builds into DIR instead (another commit's build beside the default one, for
# run_all.sh's and scale.sh's VOLT_GPU_BIN / VOLT_SCALE_ALT_BIN).
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${VOLT_GPU_BIN:-.dev/bin}
mkdir -p "$bin"
json=$(cargo test --release -p volt-render --lib --no-run --message-format=json)
exe=$(printf '%s\n' "$json" | grep '"reason":"compiler-artifact"' | grep '"test":true' |
  grep -o '"executable":"[^"]*"' | tail -n1 | cut -d'"' -f4)
if [ -z "$exe" ] || [ ! -x "$exe" ]; then
  echo "build.sh: could not find the volt-render library test binary" >&2
  exit 1
fi
cp -f "$exe" "$bin/volt-render-lib-tests"
# volt-brick without NetCDF input: the GPU machine has no libnetcdf (and NetCDF is not needed
# there); its own target folder keeps the default build in target/release as it is.
if cargo build --release -p volt-render 2>"$bin/cargo-build.log" &&
  cargo build --release -p volt-brick --no-default-features --target-dir target/gpu-build \
    2>>"$bin/cargo-build.log"; then
  cp -f target/release/volt-render target/gpu-build/release/volt-brick "$bin/"
else
  echo "build.sh: release binaries did not build (see $bin/cargo-build.log); run_all.sh runs without them" >&2
  rm -f "$bin/volt-render" "$bin/volt-brick"
fi
# The real volumes of docs/ACCURACY.md, for the GPU columns of `volt-render trade`
# (scripts/gpu/session.sh), named after their scenes in docs/accuracy/scenes.
data=${DATA:-../shared/data}
mkdir -p .dev/data
if [ -x "$bin/volt-brick" ] && [ -d "$data" ]; then
  "$bin/volt-brick" ingest "$data/voreen_walnut/walnut.raw" --dims 128,96,114 --dtype u16 \
    -o .dev/data/walnut.volt --force --progress never
  "$bin/volt-brick" ingest "$data/mitgcm_global_ocean/lev_t.bin" --dims 90,40,180 --dtype f32 \
    --endian big --missing 0 -o .dev/data/ocean.volt --force --progress never
fi
# Smaller to carry; the binaries keep their symbols' names for panics.
for f in "$bin/volt-render-lib-tests" "$bin/volt-render" "$bin/volt-brick"; do
  if [ -f "$f" ]; then strip --strip-debug "$f" 2>/dev/null || true; fi
done
du -sh "$bin"/* .dev/data/* >&2
echo "build.sh: done; run on the GPU machine with carry [\"$bin\", \".dev/data\"]: scripts/gpu/session.sh" >&2
