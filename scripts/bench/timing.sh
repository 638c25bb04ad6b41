# shellcheck shell=bash
# Timing helpers of the ingest benchmarks (ingest_vs_cp.sh, vti_ingest.sh), sourced with
# $work set to a scratch folder (its files t and err are overwritten).

# timed CMD…: one run under GNU time; prints "seconds max_rss_kib cpu_seconds" (CPU: user +
# system). Fails, showing CMD's stderr, if CMD does.
timed() {
  /usr/bin/time -f '%e %M %U %S' -o "$work/t" "$@" >/dev/null 2>"$work/err" || { cat "$work/err" >&2; return 1; }
  awk '{printf "%s %s %.2f\n", $1, $2, $3 + $4}' "$work/t"
}

# median3 OUTPUT CMD…: three runs of CMD, OUTPUT removed and the disk synced before each;
# prints "seconds cpu_seconds max_rss_kib": the median run by wall time with its CPU time, and
# the largest peak RSS of the three. Fails if a run does: call it as `r=$(median3 …)` under
# `set -e` (a failure inside `read <<<"$(…)"` would go unseen).
median3() {
  local output=$1 runs=() i
  shift
  for i in 1 2 3; do
    rm -f "$output"; sync
    runs+=("$(timed "$@")") || return 1
  done
  local t rss cpu
  read -r t rss cpu <<<"$(printf '%s\n' "${runs[@]}" | sort -n | sed -n 2p)"
  rss=$(printf '%s\n' "${runs[@]}" | cut -d' ' -f2 | sort -n | tail -1)
  echo "$t $cpu $rss"
}
