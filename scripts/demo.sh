#!/usr/bin/env bash
# The Volt demo on an embedded default: synthesise an ocean-like volume with a NaN land mask,
# brick it into a .volt file, verify it, render a short orbit, and print where everything is.
#
#   bash scripts/demo.sh [OUTDIR]      (default: ./out/demo)
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
out=${1:-$here/out/demo}
mkdir -p "$out"
bash "$here/scripts/setup.sh"
cargo build --release --quiet --manifest-path "$here/Cargo.toml" -p volt-brick -p volt-render
bin=$here/target/release
"$bin/volt-brick" synth ocean --dims 480,320,48 --seed 7 -o "$out/ocean.volt" --codec zstd --force
"$bin/volt-brick" verify "$out/ocean.volt"
"$bin/volt-brick" info "$out/ocean.volt"
"$bin/volt-render" "$out/ocean.volt" -o "$out/frames/frame_%04d.png" \
  --scene "$here/scripts/demo-ocean.json" --stats "$out/stats.jsonl" --force
echo "frames: $out/frames/ (24 PNG files), per-frame stats: $out/stats.jsonl"
echo "volume: $out/ocean.volt"
