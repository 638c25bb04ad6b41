#!/usr/bin/env bash
# The speed/accuracy measurements behind docs/ACCURACY.md (issue 6).
#
#   scripts/bench/trade_files.sh [OUTDIR]          (default: docs/accuracy)
#
# For each data set (a real CT volume, a real ocean volume, a synthetic ocean, and a synthetic
# float volume for stored precision) it ingests the source once as the main file (64³ bricks,
# uncompressed) and once per file-level knob:
#   brick size   --brick 16, 32, 128                      (vs 64)
#   codec        --codec zstd:1, zstd:3, zstd:9, zstd:19   (lossless: time and size only)
#   precision    --quantize u16, u8                        (missing voxels as the missing
#                                                          code, format 1.1: docs/FORMAT.md §7)
# timing each ingest (OUTDIR/NAME/ingest.md), then runs
#   volt-render trade MAIN --scene docs/accuracy/scenes/NAME.json --knob … --variant FILE…
# which renders a level-0 f64 reference per frame, every render-time knob value one at a time
# (pixel error, step, early termination, cache), and every variant file at the defaults, and
# writes OUTDIR/NAME/{trade.json,trade.md,error_vs_time.svg,estimate_vs_measured.svg} plus the
# reference image. zstd variants must come out bit-identical to the main file
# ("identical to default": yes); trade checks that.
#
# Environment: SIZE (256x256), REPEAT (2: ray-casting time is the faster of two renders),
# WORK (scratch folder, default target/bench-trade), DATA (../shared/data), BIN
# (target/release; built if missing).
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
out=${1:-$here/docs/accuracy}
work=${WORK:-$here/target/bench-trade}
data=${DATA:-$here/../shared/data}
bin=${BIN:-$here/target/release}
size=${SIZE:-256x256}
repeat=${REPEAT:-2}
scenes=$here/docs/accuracy/scenes
[ -x "$bin/volt-brick" ] && [ -x "$bin/volt-render" ] ||
  (cd "$here" && cargo build --release -p volt-brick -p volt-render)
mkdir -p "$out" "$work"

{
  echo "# Machine and date of the measurements"
  echo
  echo "- date: $(date -u +%Y-%m-%dT%H:%MZ)"
  echo "- cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //') ($(nproc) threads available)"
  echo "- memory: $(free -g | awk '/Mem:/ {print $2}') GiB"
  echo "- tools: $("$bin/volt-render" --version), $("$bin/volt-brick" --version), release build, CPU backend"
  echo "- image $size, repeat $repeat"
} >"$out/MACHINE.md"

# ingest NAME LABEL ARGS…: times `volt-brick ARGS… -o WORK/NAME/LABEL.volt`, appends a row to
# OUTDIR/NAME/ingest.md; a refused ingest is recorded with its reason.
ingest() {
  local name=$1 label=$2
  shift 2
  local f=$work/$name/$label.volt
  [ "$label" = main ] && f=$work/$name/$name.volt
  mkdir -p "$work/$name" "$out/$name"
  local t0 t1
  t0=$(date +%s.%N)
  if "$bin/volt-brick" "$@" -o "$f" --force --progress never 2>"$work/$name/$label.err"; then
    t1=$(date +%s.%N)
    printf '| %s | %.2f | %.2f |\n' "$label" "$(echo "$t1 - $t0" | bc)" \
      "$(echo "$(stat -c %s "$f") / 1048576" | bc -l)" >>"$out/$name/ingest.md"
    return 0
  else
    local why
    why=$(sed 's/^volt-brick: error: //; s/^writing [^:]*: //; s/|/\//g' "$work/$name/$label.err" | head -c 300)
    printf '| %s | refused | %s |\n' "$label" "$why" >>"$out/$name/ingest.md"
    rm -f "$f"
    return 1
  fi
}

# dataset NAME SCENE "KNOBS" SOURCE-ARGS…: the main file, the variants, then trade.
dataset() {
  local name=$1 scene=$2 knobs=$3
  shift 3
  mkdir -p "$out/$name"
  printf '| file | ingest s | file MiB |\n|---|---:|---:|\n' >"$out/$name/ingest.md"
  ingest "$name" main "$@" --brick 64
  local variants=()
  for b in 16 32 128; do
    ingest "$name" "brick$b" "$@" --brick "$b" && variants+=(--variant "$work/$name/brick$b.volt")
  done
  for l in 1 3 9 19; do
    ingest "$name" "zstd$l" "$@" --brick 64 --codec "zstd:$l" &&
      variants+=(--variant "$work/$name/zstd$l.volt")
  done
  for q in u16 u8; do
    ingest "$name" "$q" "$@" --brick 64 --quantize "$q" &&
      variants+=(--variant "$work/$name/$q.volt")
  done
  local k=()
  for x in $knobs; do k+=(--knob "$x"); done
  "$bin/volt-render" trade "$work/$name/$name.volt" --scene "$scenes/$scene.json" --size "$size" \
    "${k[@]}" "${variants[@]}" --repeat "$repeat" --images --out "$work/$name/trade" \
    >/dev/null
  cp "$work/$name/trade/"{trade.json,trade.md,error_vs_time.svg,estimate_vs_measured.svg} "$out/$name/"
  cp "$work/$name/trade/images/reference.png" "$out/$name/reference.png"
  echo "trade_files: $name done" >&2
}

render_knobs="pixel-error=0.5,1,2,4,8 step=0.25,0.5,1,2 early-termination=off,0.999,0.99,0.95"

dataset ct-walnut walnut "$render_knobs cache=2,4,8" \
  ingest "$data/voreen_walnut/walnut.raw" --dims 128,96,114 --dtype u16
dataset ocean-mitgcm ocean "$render_knobs cache=1,2,4" \
  ingest "$data/mitgcm_global_ocean/lev_t.bin" --dims 90,40,180 --dtype f32 --endian big --missing 0
dataset synth-ocean synth-ocean "$render_knobs cache=4,8,16,32" \
  synth ocean --dims 480,320,48
dataset synth-spheres spheres "pixel-error=1,4" \
  synth spheres --dims 160,160,160
echo "trade_files: wrote $out" >&2
