#!/usr/bin/env bash
# Volt's CPU backend against VTK's CPU ray caster (issue: "the CPU backend renders a 256³ u8
# volume at 1024×1024 with a sample distance of 0.5 voxel at least 2× faster than VTK's
# vtkFixedPointVolumeRayCastMapper").
#
#   scripts/bench/cpu_vs_vtk.sh [WORKDIR]          (default target/bench-vtk)
#
# Environment:
#   VOLUME=spheres|noise   the synthetic volume (default spheres, see below)
#   FRAMES=7               timed frames per renderer (median reported)
#   ROUNDS=1               rounds of (VTK, then Volt); each renderer's round of lowest median
#                          counts (this VM's speed drifts by up to 30 % between minutes, and
#                          alternating rounds gives both renderers the same chances)
#   THREADS=$(nproc)       VTK threads (vtkMultiThreader global maximum); Volt uses all cores
#   SHADING=0              1: gradient shading on both sides (Volt's defaults: ambient 0.3,
#                          diffuse 0.7, specular 0.2, power 32, headlight; VTK the same
#                          coefficients with its per-voxel encoded normals), files *_shaded*
#   PYTHON=python3
#
# What it does:
#  1. makes (if absent) WORKDIR/$VOLUME_256_u8.raw with `volt-brick synth $VOLUME --dims
#     256,256,256 --dtype u8 --raw` and ingests it with `volt-brick ingest` into a .volt;
#  2. VTK (scripts/bench/vtk_compare.py render): offscreen vtkFixedPointVolumeRayCastMapper,
#     SampleDistance 0.5, AutoAdjustSampleDistances off, ImageSampleDistance 1,
#     LockSampleDistanceToInputSpacing off, linear interpolation, no shading, default early ray
#     termination; 1 first frame + 2 warm-up frames untimed, then FRAMES timed Render() calls;
#  3. Volt (volt-render --backend cpu --step 0.5): a scene with one keyframe shown for FRAMES+1
#     identical frames (frame 0 pages the bricks in and is discarded), no shading, early
#     termination at 0.99 opacity; per frame = cut_ms + page_ms + table_ms + render_ms from the
#     --stats JSON lines; plus the whole-process wall time;
#  (steps 2 and 3 are repeated ROUNDS times, alternating; each renderer's round of lowest
#  median is the one reported, and every round's median is printed)
#  4. prints a table, the ratio VTK/Volt (medians; also of the fastest frames and of CPU time
#     per frame, for a loaded machine), and the similarity of the two images (mean absolute
#     difference over RGB, 0..255, over all pixels and over the non-background ones).
#
# Same on both sides: 1024×1024, the camera below (written in Volt's convention, voxel i spans
# [i, i+1); vtk_compare.py shifts it by −0.5 for VTK, whose voxel centres are at integer
# positions), fov 30°, opacity 0:0, 40:0, 128:0.05, 255:0.2 per voxel (Volt's unit_length 1 =
# VTK's ScalarOpacityUnitDistance 1), viridis over [0, 255] with the same 52 control points,
# interpolated in RGB, black background.
#
# Volume: `spheres` (default) is soft-edged spheres in empty space, ~11 % of the voxels above
# the opacity threshold — like CT (air around the object), and both renderers skip empty space
# (VTK with its min-max volume, Volt with empty/constant bricks and macro cells). `noise` (fractal
# noise in [0, 1] → 24..231, every voxel visible) is the dense case: every ray accumulates
# until early termination.
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
work=${1:-$here/target/bench-vtk}
volume=${VOLUME:-spheres}
frames=${FRAMES:-7}
rounds=${ROUNDS:-1}
threads=${THREADS:-$(nproc)}
py=${PYTHON:-python3}
shading=${SHADING:-0}
case $shading in
  0) shade_json=false; vtk_shade=; tag=$volume ;;
  1) shade_json=true; vtk_shade=--shade; tag=${volume}_shaded ;;
  *) echo "cpu_vs_vtk.sh: SHADING must be 0 or 1, not '$shading'" >&2; exit 2 ;;
esac
mkdir -p "$work"
brick=$here/target/release/volt-brick
render=$here/target/release/volt-render
[ -x /usr/bin/time ] || { echo "cpu_vs_vtk.sh: needs GNU time (apt-get install time)" >&2; exit 1; }
tm="/usr/bin/time -f %e,%U,%S"   # wall, user, system seconds of a whole process
[ -x "$brick" ] && [ -x "$render" ] || (cd "$here" && cargo build --release -p volt-brick -p volt-render)
"$py" -c "import vtk" 2>/dev/null || {
  echo "cpu_vs_vtk.sh: the vtk Python package is missing: $py -m pip install vtk" >&2; exit 1; }

# The camera (Volt world = voxel index space here): three-quarter view from azimuth 45°,
# elevation 30°, at the distance where the bounding sphere just fits the 30° field of view
# (r / sin 15° = 221.7 / 0.2588 = 856.6), looking at the centre.
pos=652.6,-396.6,556.3
look=128,128,128
up=0,0,1
fov=30
opacity=0:0,40:0,128:0.05,255:0.2
W=1024 H=1024

raw=$work/${volume}_256_u8.raw
vol=$work/${volume}_256_u8.volt
[ -f "$raw" ] || "$brick" synth "$volume" --dims 256,256,256 --dtype u8 --raw -o "$raw" --progress never
[ -f "$vol" ] || "$brick" ingest "$raw" -o "$vol" --dims 256,256,256 --dtype u8 --progress never

scene=$work/scene_${tag}.json
cat >"$scene" <<EOF
{
  "image": { "width": $W, "height": $H, "background": [0, 0, 0, 1] },
  "camera": {
    "keyframes": [
      { "position": [${pos}], "look_at": [${look}], "up": [${up}], "fov_y_deg": $fov, "frames": $((frames + 1)) }
    ]
  },
  "transfer_function": {
    "colormap": "viridis",
    "range": [0, 255],
    "opacity": [$(echo "$opacity" | sed 's/\([^:,]*\):\([^,]*\)/[\1, \2]/g')],
    "unit_length": 1
  },
  "shading": { "enabled": $shade_json },
  "quality": { "step": 0.5, "early_termination": 0.99 }
}
EOF

echo "== $(date -Is)  $(nproc) cores  load average: $(cut -d' ' -f1-3 /proc/loadavg)  volume: $volume  shading: $shade_json"

vtk_png=$work/vtk_${tag}.png
outdir=$work/volt_${tag}
for r in $(seq "$rounds"); do
  # --- VTK ---
  $tm -o "$work/vtk_r$r.time" "$py" "$here/scripts/bench/vtk_compare.py" render "$raw" --dims 256,256,256 --size ${W}x${H} \
    --position "$pos" --look-at "$look" --up "$up" --fov-y-deg $fov --step 0.5 \
    --opacity "$opacity" --colormap viridis --range 0,255 --threads "$threads" \
    --warmup 2 --frames "$frames" --png "$vtk_png" --json "$work/vtk_${tag}_r$r.json" $vtk_shade \
    > "$work/vtk.out" 2> "$work/vtk.err" || { cat "$work/vtk.err" "$work/vtk.out" >&2; exit 1; }

  # --- Volt ---
  rm -rf "$outdir"; mkdir -p "$outdir"
  stats=$work/volt_${tag}_stats_r$r.jsonl
  rm -f "$stats"   # volt-render --stats appends to an existing file
  $tm -o "$work/volt_r$r.time" "$render" "$vol" --scene "$scene" --backend cpu --step 0.5 -o "$outdir/frame_%02d.png" \
    --stats "$stats" --progress never --force > "$work/volt.out" 2> "$work/volt.err" \
    || { cat "$work/volt.err" >&2; exit 1; }
done
volt_png=$outdir/frame_$(printf %02d "$frames").png

echo "== load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
"$py" - "$work" "$tag" "$rounds" "$frames" <<'EOF'
import json, statistics, sys
work, volume, rounds, n = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
tot = lambda r: r["cut_ms"] + r["page_ms"] + r["table_ms"] + r["render_ms"]
times = lambda path: map(float, open(path).read().split()[-1].split(","))
def vtk_round(r):
    return json.loads(open(f"{work}/vtk_{volume}_r{r}.json").read()), tuple(times(f"{work}/vtk_r{r}.time"))
def volt_round(r):
    rows = [json.loads(l) for l in open(f"{work}/volt_{volume}_stats_r{r}.jsonl") if l.strip()]
    rows.sort(key=lambda x: x["frame"])
    return rows, tuple(times(f"{work}/volt_r{r}.time"))
vtks = [vtk_round(r) for r in range(1, rounds + 1)]
volts = [volt_round(r) for r in range(1, rounds + 1)]
if rounds > 1:
    print("rounds (median ms): VTK " + " ".join(f"{statistics.median(v['frame_ms']):.1f}" for v, _ in vtks)
          + "  |  Volt " + " ".join(f"{statistics.median([tot(x) for x in rows[1:]]):.1f}" for rows, _ in volts))
v, (vtk_wall, vtk_u, vtk_s) = min(vtks, key=lambda p: statistics.median(p[0]["frame_ms"]))
rows, (volt_wall, volt_u, volt_s) = min(volts, key=lambda p: statistics.median([tot(x) for x in p[0][1:]]))
first, timed = rows[0], rows[1:]
vt = [tot(r) for r in timed]
vr = [r["render_ms"] for r in timed]
vm, vvm = statistics.median(v["frame_ms"]), statistics.median(vt)
f = lambda xs: " ".join(f"{x:.0f}" for x in xs)
print(f"{'renderer':<52} {'median ms':>10} {'min':>8} {'max':>8} {'first':>8} {'process s':>10}")
print(f"{'VTK ' + v['vtk'] + ' FixedPointVolumeRayCast (' + str(v['threads']) + ' thr)':<52} {vm:>10.1f} "
      f"{min(v['frame_ms']):>8.1f} {max(v['frame_ms']):>8.1f} {v['first_ms']:>8.1f} {vtk_wall:>10.2f}")
print(f"{'  (mapper GetTimeToDraw)':<52} {v['median_draw_ms']:>10.1f}")
print(f"{'volt-render --backend cpu (cut+page+table+render)':<52} {vvm:>10.1f} {min(vt):>8.1f} "
      f"{max(vt):>8.1f} {tot(first):>8.1f} {volt_wall:>10.2f}")
print(f"{'  (render_ms only)':<52} {statistics.median(vr):>10.1f}")
print(f"  VTK frames ms:  {f(v['frame_ms'])}")
print(f"  volt frames ms: {f(vt)}   (frame 0, paging: {tot(first):.0f})")
print(f"  volt process: {volt_wall:.2f} s for {len(rows)} frames = {volt_wall / len(rows) * 1e3:.0f} ms/frame incl. startup "
      f"and paging; VTK process {vtk_wall:.2f} s for {n + 3} frames incl. python, volume load")
print(f"  process CPU use (user+sys / wall): VTK {(vtk_u + vtk_s) / vtk_wall:.2f} cores, volt {(volt_u + volt_s) / volt_wall:.2f} cores")
volt_cpu = (volt_u + volt_s) * 1e3 / len(rows)
print(f"  CPU time per frame (all threads; less sensitive to other load): VTK {v['cpu_ms_per_frame']:.0f} ms (timed frames), "
      f"volt {volt_cpu:.0f} ms (whole process / {len(rows)} frames)  ->  ratio {v['cpu_ms_per_frame'] / volt_cpu:.2f}")
print(f"  ratio of fastest frames VTK/volt = {min(v['frame_ms']) / min(vt):.2f}")
r = timed[-1]["render"]
print(f"  volt: samples {r['samples']}, rays hit {r['rays_hit']}, early terminated {r['early_terminated']}, "
      f"cut per level {timed[-1]['cut_per_level']}")
ratio = vm / vvm
print(f"ratio VTK/volt = {ratio:.2f}  ->  {'MEETS' if ratio >= 2 else 'does NOT meet'} '>= 2x faster than VTK'")
EOF
echo "images: $vtk_png  $volt_png"
"$py" "$here/scripts/bench/vtk_compare.py" compare "$vtk_png" "$volt_png" 2>/dev/null \
  | "$py" -c 'import json,sys; d=json.load(sys.stdin); print("similarity: mean |diff| RGB %.2f /255 (non-background %.2f), PSNR %.1f dB, pixels >16 off %.2f %%, silhouette IoU %.3f" % (d["mean_abs_diff_rgb"], d["mean_abs_diff_rgb_foreground"], d["psnr_db"], 100*d["pixels_over_16"], d["foreground_iou"]))'
