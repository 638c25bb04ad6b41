#!/usr/bin/env bash
# Frame time against volume size on the GPU (issue: CUDA backend, benchmark 2).
#
#   scripts/gpu/scale.sh [SIZES]        (default "512 1024 2048 2560")
#
# For each size N: `volt-brick synth spheres --dims N,N,N --dtype u8` straight into a .volt
# file (64³ bricks), then `volt-render --backend cuda` at 1920×1080 with a low-opacity
# transfer function and a 4 GiB cache along a 24-frame orbit, with per-frame stats, once
# with --overlap off and once on (next frame's cut and uploads while the GPU renders). Prints,
# per size and mode: median render ms (frames 4..23, after the cut has filled the cache; the
# host time from launch to image, and the render kernel's device time and the device wait
# before it, the stats' device_times),
# median cut/page ms, median whole-frame wall time (the stats' wall_ms), and the cut's bricks
# per level (which show the work bounded by the screen, not the volume); at the end, how much
# the whole frames and the render kernel vary across the sizes. Needs .dev/bin
# (scripts/gpu/build.sh). Deletes each volume after use (the machine's disk is 64 GB).
# VOLT_SCALE_KERNELS="split-r96 ahead4-run …" renders each size once more (overlap on) with each of those
# render kernel variants (VOLT_RENDER_KERNEL) and checks their frames equal the default's.
# VOLT_SCALE_PAGER="low same" renders each size once more (overlap on, default kernel) per pager
# stream priority named (VOLT_PAGER_PRIORITY, see PagerPriority) and checks the frames too;
# names may repeat ("low same low same") to alternate the runs.
# VOLT_SCALE_ALT_BIN=DIR renders each size once more (overlap on) with DIR's volt-render (another
# commit's build carried beside .dev/bin) and checks its frames equal the default's.
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
# shellcheck source=scripts/gpu/env.sh
. scripts/gpu/env.sh
sizes=${1:-512 1024 2048 2560}
# shellcheck source=scripts/gpu/variants.sh
. scripts/gpu/variants.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
for k in ${VOLT_SCALE_KERNELS:-}; do
  # Renderer::new refuses a name it does not know too, but only after a volume is made:
  # checked here first.
  case " $VOLT_KERNEL_VARIANTS " in
    *" $k "*) ;;
    *) echo "scale.sh: unknown render kernel '$k' in VOLT_SCALE_KERNELS" >&2; exit 2 ;;
  esac
done
for p in ${VOLT_SCALE_PAGER:-}; do
  case $p in low | same) ;; *) echo "scale.sh: unknown pager priority '$p' in VOLT_SCALE_PAGER" >&2; exit 2 ;; esac
done
pagers=""
for p in ${VOLT_SCALE_PAGER:-}; do pagers="$pagers pager-$p"; done
alt_bin=${VOLT_SCALE_ALT_BIN:-}
if [ -n "$alt_bin" ] && [ ! -x "$alt_bin/volt-render" ]; then
  echo "scale.sh: no $alt_bin/volt-render (VOLT_SCALE_ALT_BIN)" >&2
  exit 2
fi
for n in $sizes; do
  v=$work/spheres_$n.volt
  s=$SECONDS
  "$bin/volt-brick" synth spheres --dims $n,$n,$n --dtype u8 -o "$v" --memory 16G --progress never --force \
    || { echo "synth $n failed"; continue; }
  echo "synth+ingest $n³: $((SECONDS - s)) s, $(du -h "$v" | cut -f1)"
  # Twice: the next frame's cut and uploads after this frame's render (--overlap off), and
  # while the GPU renders it (--overlap on, the default); the frames must be byte-identical.
  for ov in off on ${VOLT_SCALE_KERNELS:-} $pagers ${alt_bin:+alt}; do
    kernel="" mode=$ov prio="" exe=$bin/volt-render label=""
    case $ov in
      off | on) ;;
      pager-*) prio=${ov#pager-} mode=on label="pager priority $prio, " ;;
      alt) exe=$alt_bin/volt-render mode=on label="binaries $alt_bin, " ;;
      *) kernel=$ov mode=on label="kernel $kernel, " ;;
    esac
    st=$OUT/scale-$n-overlap-$ov.jsonl
    # a repeated name keeps its last run's stats and frames (none of an earlier run's left)
    rm -rf "$st" "$work/frames_$n-$ov"
    env ${kernel:+VOLT_RENDER_KERNEL=$kernel} ${prio:+VOLT_PAGER_PRIORITY=$prio} "$exe" "$v" -o "$work/frames_$n-$ov/f_%03d.png" --backend cuda --size 1920x1080 \
      --cache 4096 --orbit 24:25 --opacity 0:0,40:0,128:0.01,255:0.04 --stats "$st" --force \
      --progress never --overlap $mode || echo "render $n ($ov) failed"
    python3 - "$st" "$n" "${label}overlap $mode" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
n, ov = sys.argv[2], sys.argv[3]
tail = rows[4:] or rows
med = lambda k: statistics.median(r[k] for r in tail)
r, c, p, t, w = med("render_ms"), med("cut_ms"), med("page_ms"), med("table_ms"), med("wall_ms")
up = statistics.median(r["uploads"] for r in tail)
ahead = sum(r["paged_ahead"] for r in tail)
lvl = tail[-1]["cut_per_level"]
walls = [r["wall_ms"] for r in tail]
dev = [r["device_times"] for r in tail if r.get("device_times")]
gpu = (f"kernel {statistics.median(d['kernel_ms'] for d in dev):.2f} ms after waiting "
       f"{statistics.median(d['wait_ms'] for d in dev):.2f} ms on the device, ") if dev else ""
print(f"size {n}³ {ov}: render {r:.2f} ms ({gpu}host from launch to image), cut {c:.2f} ms, page {p:.2f} ms, table {t:.2f} ms, "
      f"whole frame (wall) {w:.2f} ms ({1000/w:.0f} fps; min {min(walls):.2f}, max {max(walls):.2f}), "
      f"paged ahead {ahead}/{len(tail)}, uploads/frame {up:.0f}, "
      f"resident {tail[-1]['resident']}/{tail[-1]['blocks']}, samples {tail[-1]['render']['samples']}, cut per level {lvl}")
PY
  done
  if cmp -s <(cat "$work/frames_$n-off"/*.png) <(cat "$work/frames_$n-on"/*.png); then
    echo "size $n³: frames with and without overlap identical"
  else
    echo "size $n³: FRAMES DIFFER with overlap"
  fi
  # each variant once (a name may be repeated above to alternate runs; its frames are the last run's)
  for k in $(printf '%s\n' ${VOLT_SCALE_KERNELS:-} $pagers ${alt_bin:+alt} | awk '!seen[$0]++'); do
    if cmp -s <(cat "$work/frames_$n-on"/*.png) <(cat "$work/frames_$n-$k"/*.png); then
      echo "size $n³: $k frames identical to the default's"
    else
      echo "size $n³: $k FRAMES DIFFER from the default's"
    fi
    rm -rf "$work/frames_$n-$k"
  done
  rm -rf "$v" "$work/frames_$n-off" "$work/frames_$n-on"
done
# The requirement's figure: how much the whole frames (default kernel, overlap on) vary across
# the sizes run, and the same for the render kernel's device time.
python3 - "$OUT" $sizes <<'PY'
import json, os, statistics, sys
out, sizes = sys.argv[1], sys.argv[2:]
walls, kernels = {}, {}
for n in sizes:
    f = os.path.join(out, f"scale-{n}-overlap-on.jsonl")
    if not os.path.exists(f):
        continue
    rows = [json.loads(l) for l in open(f)]
    tail = rows[4:] or rows
    walls[n] = statistics.median(r["wall_ms"] for r in tail)
    dev = [r["device_times"]["kernel_ms"] for r in tail if r.get("device_times")]
    if dev:
        kernels[n] = statistics.median(dev)
for name, m in (("whole frames", walls), ("render kernel", kernels)):
    if len(m) >= 2:
        lo, hi = min(m.values()), max(m.values())
        print(f"spread of {name} (overlap on, default kernel) across {' '.join(f'{n}³' for n in m)}: "
              f"{lo:.2f}–{hi:.2f} ms, max/min − 1 = {100 * (hi / lo - 1):.0f} %")
PY
