#!/usr/bin/env bash
# Ingest throughput against `cp` of the same file to the same disk (issue: volt-brick).
#
#   scripts/bench/ingest_vs_cp.sh [WORKDIR]     (VOLT_BRICK=PATH: time that binary instead)
#
# Makes two raw inputs with `volt-brick synth --raw` (an 1801×1197×80 f32 ocean-like field with
# NaN land, and a 1024³ u8 noise volume), warms the page cache for each (so cp and ingest both
# read from memory and both write to the same disk), then times, three times each and keeping
# the median: cp, `ingest --codec none`, `ingest --codec zstd`. Peak RSS from /usr/bin/time -v.
# Prints a table; the ratios are ingest time over cp time, and over the time of `cp` followed
# by `sync` of its copy ("durable cp"): ingest syncs its output before renaming it into place
# (a crash must not leave a half-written file under the final name), so that is the page cache
# treated the same for both. With the uncompressed output, also the time to write that many
# bytes from memory (dd), the floor under any ingest's time, without and with the sync.
# cpu_s is user + system time of the median-time run (on a loaded machine wall time swings, CPU time much less); the load average
# is printed before and after.
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
work=${1:-$here/target/bench-ingest}
mkdir -p "$work"
# VOLT_BRICK=path compares another build (a baseline) on the same inputs
bin=${VOLT_BRICK:-$here/target/release/volt-brick}
[ -x "$bin" ] || (cd "$here" && cargo build --release -p volt-brick)
[ -x /usr/bin/time ] || { echo "needs GNU time (apt-get install time)"; exit 1; }

ocean=$work/ocean_1801x1197x80_f32.raw
cube=$work/noise_1024_u8.raw
[ -f "$ocean" ] || "$bin" synth ocean --dims 1801,1197,80 --dtype f32 --raw -o "$ocean" --progress never
[ -f "$cube" ] || "$bin" synth noise --dims 1024,1024,1024 --dtype u8 --raw -o "$cube" --progress never

# shellcheck source=scripts/bench/timing.sh
. "$here/scripts/bench/timing.sh"

# ratios SECONDS: over this input's cp time, its durable cp time, and over that
ratios() { printf '%6.2f %6s %7.2f' "$(echo "$1 / $cp_s" | bc -l)" "$cps_s" "$(echo "$1 / $cps_s" | bc -l)"; }

echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
printf '%-24s %-22s %8s %6s %6s %6s %6s %6s %7s %10s\n' input run seconds cpu_s cp_s cp_cpu ratio cps_s durable peak_rss
for input in "$ocean" "$cube"; do
  name=$(basename "$input" .raw)
  case $name in
    ocean*) args=(--dims 1801,1197,80 --dtype f32) ;;
    *) args=(--dims 1024,1024,1024 --dtype u8) ;;
  esac
  cat "$input" >/dev/null
  # the median run by wall time, with its CPU time
  r=$(median3 "$work/copy" cp "$input" "$work/copy")
  read -r cp_s cp_cpu _ <<<"$r"
  r=$(median3 "$work/copy" sh -c 'cp "$1" "$2" && sync "$2"' sh "$input" "$work/copy")
  read -r cps_s _ <<<"$r"
  rm -f "$work/copy"
  for codec in none zstd; do
    r=$(median3 "$work/out.volt" "$bin" ingest "$input" -o "$work/out.volt" "${args[@]}" --codec $codec \
      --progress never)
    read -r t cpu m <<<"$r"
    size=$(stat -c %s "$work/out.volt")
    printf '%-24s %-22s %8s %6s %6s %6s %s %6d MiB  (out %d MiB)\n' "$name" "ingest --codec $codec" "$t" "$cpu" \
      "$cp_s" "$cp_cpu" "$(ratios "$t")" $((m / 1024)) $((size / 1048576))
    if [ "$codec" = none ]; then
      # The floor: writing the output's bytes alone, from memory (dd from /dev/zero), to the
      # same disk; no ingest can take less.
      mib=$(((size + 1048575) / 1048576))
      r=$(median3 "$work/floor" dd if=/dev/zero of="$work/floor" bs=1M count=$mib status=none)
      read -r fl_s _ <<<"$r"
      printf '%-24s %-22s %8s %6s %6s %6s %s   (writing %d MiB of zeros: the output alone)\n' "$name" "floor: write output" "$fl_s" "" \
        "$cp_s" "$cp_cpu" "$(ratios "$fl_s")" "$mib"
      r=$(median3 "$work/floor" dd if=/dev/zero of="$work/floor" bs=1M count=$mib conv=fsync status=none)
      read -r fl_s _ <<<"$r"
      rm -f "$work/floor"
      printf '%-24s %-22s %8s %6s %6s %6s %s   (the same, synced)\n' "$name" "floor: write + sync" "$fl_s" "" \
        "$cp_s" "$cp_cpu" "$(ratios "$fl_s")"
    fi
  done
  rm -f "$work/out.volt"
done
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
