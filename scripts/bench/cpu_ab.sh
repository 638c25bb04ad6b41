#!/usr/bin/env bash
# Same-run A/B of volt-render binaries on the CPU backend: the bench scenes of cpu_vs_vtk.sh
# (256³ u8 spheres and noise, 1024×1024, step 0.5, 8 frames of one camera), each binary in turn,
# ROUNDS times; per binary and volume the fastest `render_ms` of frames 1.. over all rounds
# (frame 0 pages the bricks in), and the md5 of the last frame, so that a change that should
# leave images alone can be seen to.
#
#   scripts/bench/cpu_ab.sh ROUNDS BIN...          (e.g. 3 old/volt-render target/release/volt-render)
#
# Environment: THREADS=1 (RAYON_NUM_THREADS), WORK=target/bench-vtk (where cpu_vs_vtk.sh left
# the volumes and scenes; run it once first), SHADING=1 for the scenes with gradient shading
# (scene_*_shaded.json, from SHADING=1 cpu_vs_vtk.sh).
#
# Why the fastest of several alternated rounds: this 2-core VM's speed drifts by up to 30 %
# between minutes, so only binaries run in the same minutes compare, and the minimum is the
# least disturbed.
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
work=${WORK:-$here/target/bench-vtk}
rounds=${1:?usage: cpu_ab.sh ROUNDS BIN...}
shift
suffix=
[ "${SHADING:-0}" = 1 ] && suffix=_shaded
[ $# -ge 1 ] || { echo "usage: cpu_ab.sh ROUNDS BIN..." >&2; exit 2; }
for v in spheres noise; do
  [ -f "$work/${v}_256_u8.volt" ] && [ -f "$work/scene_$v$suffix.json" ] || {
    echo "cpu_ab.sh: $work/${v}_256_u8.volt or scene_$v$suffix.json missing: run SHADING=${SHADING:-0} VOLUME=$v scripts/bench/cpu_vs_vtk.sh once" >&2
    exit 1
  }
done
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for r in $(seq "$rounds"); do
  for i in $(seq $#); do
    bin=${!i}
    for v in noise spheres; do
      RAYON_NUM_THREADS=${THREADS:-1} "$bin" "$work/${v}_256_u8.volt" --scene "$work/scene_$v$suffix.json" \
        --backend cpu --step 0.5 -o "$out/f_%02d.png" --stats "$out/stats.jsonl" --progress never --force \
        >/dev/null 2>"$out/err" || { cat "$out/err" >&2; exit 1; }
      python3 - "$out/stats.jsonl" "$i" "$bin" "$v" "$(md5sum "$(ls "$out"/f_*.png | tail -1)" | cut -c1-12)" <<'EOF' >>"$out/rows"
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
print(sys.argv[2], sys.argv[3], sys.argv[4], min(r["render_ms"] for r in rows if r["frame"] > 0), sys.argv[5])
EOF
      rm -f "$out/stats.jsonl" "$out"/f_*.png
    done
  done
done
echo "fastest render_ms of frames 1.. over $rounds round(s), ${THREADS:-1} thread(s)${suffix:+, shaded}:"
sort -k1,1n -k3,3 "$out/rows" | awk '{k=$1" "$2" "$3; if(!(k in m)||$4<m[k]){m[k]=$4}; h[k]=$5; o[k]=NR}
  END {for (k in m) printf "%s %s\n", o[k], k" "m[k]" "h[k]}' | sort -n | cut -d' ' -f2- \
  | awk '{printf "  %-40s %-8s %9.1f ms   md5 %s\n", $2, $3, $4, $5}'
