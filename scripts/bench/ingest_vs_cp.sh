#!/usr/bin/env bash
# Ingest throughput against `cp` of the same file to the same disk (issue: volt-brick).
#
#   scripts/bench/ingest_vs_cp.sh [WORKDIR]
#
# Makes two raw inputs with `volt-brick synth --raw` (an 1801×1197×80 f32 ocean-like field with
# NaN land, and a 1024³ u8 noise volume), warms the page cache for each (so cp and ingest both
# read from memory and both write to the same disk), then times, three times each and keeping
# the median: cp, `ingest --codec none`, `ingest --codec zstd`. Peak RSS from /usr/bin/time -v.
# Prints a table; the ratios are ingest time over cp time.
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
work=${1:-$here/target/bench-ingest}
mkdir -p "$work"
bin=$here/target/release/volt-brick
[ -x "$bin" ] || (cd "$here" && cargo build --release -p volt-brick)
[ -x /usr/bin/time ] || { echo "needs GNU time (apt-get install time)"; exit 1; }

ocean=$work/ocean_1801x1197x80_f32.raw
cube=$work/noise_1024_u8.raw
[ -f "$ocean" ] || "$bin" synth ocean --dims 1801,1197,80 --dtype f32 --raw -o "$ocean" --progress never
[ -f "$cube" ] || "$bin" synth noise --dims 1024,1024,1024 --dtype u8 --raw -o "$cube" --progress never

median() { sort -n | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}'; }
# runs "$@" under GNU time; prints "seconds maxrss_kib"
timed() {
  /usr/bin/time -f '%e %M' -o "$work/t" "$@" >/dev/null 2>"$work/err" || { cat "$work/err"; exit 1; }
  cat "$work/t"
}

printf '%-34s %-22s %9s %9s %7s %10s\n' input run seconds cp_s ratio peak_rss
for input in "$ocean" "$cube"; do
  name=$(basename "$input" .raw)
  case $name in
    ocean*) args=(--dims 1801,1197,80 --dtype f32) ;;
    *) args=(--dims 1024,1024,1024 --dtype u8) ;;
  esac
  cat "$input" >/dev/null
  cps=(); for i in 1 2 3; do rm -f "$work/copy"; sync; cps+=("$(timed cp "$input" "$work/copy" | cut -d' ' -f1)"); done
  rm -f "$work/copy"
  cp_s=$(printf '%s\n' "${cps[@]}" | median)
  for codec in none zstd; do
    ts=(); rss=()
    for i in 1 2 3; do
      rm -f "$work/out.volt"; sync
      r=$(timed "$bin" ingest "$input" -o "$work/out.volt" "${args[@]}" --codec $codec --progress never)
      ts+=("${r% *}"); rss+=("${r#* }")
    done
    t=$(printf '%s\n' "${ts[@]}" | median)
    m=$(printf '%s\n' "${rss[@]}" | sort -n | tail -1)
    size=$(stat -c %s "$work/out.volt")
    printf '%-34s %-22s %9s %9s %7.2f %7d MiB  (out %d MiB)\n' "$name" "ingest --codec $codec" "$t" "$cp_s" \
      "$(echo "$t / $cp_s" | bc -l)" $((m / 1024)) $((size / 1048576))
  done
  rm -f "$work/out.volt"
done
