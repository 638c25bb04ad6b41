#!/usr/bin/env bash
# Frame time against volume size on the GPU (issue: CUDA backend, benchmark 2).
#
#   scripts/gpu/scale.sh [SIZES]        (default "512 1024 2048 2560")
#
# For each size N: `volt-brick synth spheres --dims N,N,N --dtype u8` straight into a .volt
# file (64³ bricks), then `volt-render --backend cuda` at 1920×1080 with a low-opacity
# transfer function and a 4 GiB cache along a 24-frame orbit, with per-frame stats. Prints,
# per size: median render ms (frames 4..23, after the cut has filled the cache), median
# cut/page ms, frames per second of rendering alone and of whole frames, and the cut's bricks
# per level (which show the work bounded by the screen, not the volume). Needs .dev/bin
# (scripts/gpu/build.sh). Deletes each volume after use (the machine's disk is 64 GB).
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
OUT=${OUT:-$PWD/target/gpu-out}
mkdir -p "$OUT"
bin=$PWD/.dev/bin
work=${VOLT_GPU_WORK:-/tmp/volt-gpu-work}
mkdir -p "$work"
sizes=${1:-512 1024 2048 2560}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
for n in $sizes; do
  v=$work/spheres_$n.volt
  s=$SECONDS
  "$bin/volt-brick" synth spheres --dims $n,$n,$n --dtype u8 -o "$v" --memory 16G --progress never --force \
    || { echo "synth $n failed"; continue; }
  echo "synth+ingest $n³: $((SECONDS - s)) s, $(du -h "$v" | cut -f1)"
  st=$OUT/scale-$n.jsonl
  rm -f "$st"
  "$bin/volt-render" "$v" -o "$work/frames_$n/f_%03d.png" --backend cuda --size 1920x1080 \
    --cache 4096 --orbit 24:25 --opacity 0:0,40:0,128:0.01,255:0.04 --stats "$st" --force --progress never \
    || echo "render $n failed"
  python3 - "$st" "$n" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
n = sys.argv[2]
tail = rows[4:] or rows
med = lambda k: statistics.median(r[k] for r in tail)
r, c, p, t = med("render_ms"), med("cut_ms"), med("page_ms"), med("table_ms")
up = statistics.median(r["uploads"] for r in tail)
lvl = tail[-1]["cut_per_level"]
print(f"size {n}³: render {r:.2f} ms ({1000/r:.0f} fps), cut {c:.2f} ms, page {p:.2f} ms, table {t:.2f} ms, "
      f"whole frame {r+c+p+t:.2f} ms ({1000/(r+c+p+t):.0f} fps), uploads/frame {up:.0f}, "
      f"resident {tail[-1]['resident']}/{tail[-1]['blocks']}, samples {tail[-1]['render']['samples']}, cut per level {lvl}")
PY
  rm -rf "$v" "$work/frames_$n"
done
