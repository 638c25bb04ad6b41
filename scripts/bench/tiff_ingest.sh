#!/usr/bin/env bash
# Ingest of TIFF stacks against the same volume as a raw file: what the TIFF reader costs in
# time and memory (issue: volt-brick, inputs).
#
#   scripts/bench/tiff_ingest.sh [WORKDIR]     (VOLT_BRICK=PATH: that binary;
#                                               MEMORY=SIZE: --memory, default 256M)
#
# Makes the 1801×1197×80 f32 ocean-like raw volume of ingest_vs_cp.sh (`volt-brick synth ocean
# --raw`, NaN land), writes it with tifffile (`pip install tifffile imagecodecs numpy`) as a
# multi-page TIFF four ways: uncompressed in one block (read in place, mappable),
# uncompressed in 256×256 tiles (positioned reads of parts of tiles), Deflate with the
# floating-point predictor in strips of 16 rows, a folder of 80 single-page LZW
# files (the horizontal predictor needs integers: the volume as u16, scaled), and a multi-file
# OME-TIFF of 80 uncompressed single-plane files (`ome/z00.ome.tif`…), each with the whole
# OME-XML and one TiffData per plane naming its file, as Bio-Formats writes them; warms the page
# cache, then times `ingest --codec none --memory MEMORY` of each, three times, keeping the
# median; peak RSS from GNU time.
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
work=${1:-$here/target/bench-tiff}
memory=${MEMORY:-256M}
mkdir -p "$work"
bin=${VOLT_BRICK:-$here/target/release/volt-brick}
[ -x "$bin" ] || (cd "$here" && cargo build --release -p volt-brick)
[ -x /usr/bin/time ] || { echo "needs GNU time (apt-get install time)"; exit 1; }
python3 -c 'import tifffile, imagecodecs, numpy' 2>/dev/null ||
  { echo "needs python3 tifffile, imagecodecs and numpy (pip install tifffile imagecodecs numpy)"; exit 1; }

dims=1801,1197,80
raw=$work/ocean_1801x1197x80_f32.raw
raw16=$work/ocean_1801x1197x80_u16.raw
[ -f "$raw" ] || "$bin" synth ocean --dims $dims --dtype f32 --raw -o "$raw" --progress never
python3 - "$raw" "$raw16" "$work" <<'PY'
import os, sys, numpy as np, tifffile
raw, raw16, work = sys.argv[1:4]
v = np.fromfile(raw, np.float32).reshape(80, 1197, 1801)
mb = dict(photometric="minisblack")
if not os.path.exists(f"{work}/plain.tif"):
    tifffile.imwrite(f"{work}/plain.tif", v, **mb)
if not os.path.exists(f"{work}/tiled.tif"):
    tifffile.imwrite(f"{work}/tiled.tif", v, tile=(256, 256), **mb)
if not os.path.exists(f"{work}/deflate.tif"):
    tifffile.imwrite(f"{work}/deflate.tif", v, compression="zlib", predictor=3,
                     rowsperstrip=16, **mb)
if not os.path.exists(f"{work}/lzw/z79.tif"):
    lo, hi = np.nanmin(v), np.nanmax(v)
    u = np.where(np.isnan(v), 0, (v - lo) / (hi - lo) * 65534 + 1).astype(np.uint16)
    u.tofile(raw16)
    os.makedirs(f"{work}/lzw", exist_ok=True)
    for k in range(80):
        tifffile.imwrite(f"{work}/lzw/z{k}.tif", u[k], compression="lzw", predictor=2, **mb)
if not os.path.exists(f"{work}/ome/z79.ome.tif"):
    os.makedirs(f"{work}/ome", exist_ok=True)
    ns = 'xmlns="http://www.openmicroscopy.org/Schemas/OME/2016-06"'
    uuid = lambda k: f"00000000-0000-4000-8000-{k:012x}"
    td = "".join(f'<TiffData FirstZ="{k}" IFD="0" PlaneCount="1"><UUID FileName="z{k:02d}.ome.tif">'
                 f'urn:uuid:{uuid(k)}</UUID></TiffData>' for k in range(80))
    for k in range(80):
        xml = (f'<?xml version="1.0" encoding="UTF-8"?><OME {ns} UUID="urn:uuid:{uuid(k)}">'
               f'<Image ID="Image:0"><Pixels ID="Pixels:0" DimensionOrder="XYZCT" Type="float" '
               f'SizeX="1801" SizeY="1197" SizeZ="80" SizeC="1" SizeT="1">{td}</Pixels></Image></OME>')
        tifffile.imwrite(f"{work}/ome/z{k:02d}.ome.tif", v[k], metadata=None, description=xml, **mb)
print("tifffile", tifffile.__version__)
PY

# shellcheck source=scripts/bench/timing.sh
. "$here/scripts/bench/timing.sh"
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg); $(nproc) cores; $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2)"
printf '%-22s %10s %8s %7s %10s\n' input size_MiB seconds cpu_s peak_rss
for input in "$raw" "$work/plain.tif" "$work/tiled.tif" "$work/deflate.tif" "$raw16" "$work/lzw" \
  "$work/ome/z00.ome.tif"; do
  args=(--codec none --memory "$memory" --progress never)
  case $input in
    *_f32.raw) args+=(--dims $dims --dtype f32) ;;
    *_u16.raw) args+=(--dims $dims --dtype u16) ;;
  esac
  if [ -d "$input" ]; then files=("$input"/*.tif); else files=("$input"); fi
  case $input in */ome/*) files=("$work"/ome/*.tif) ;; esac
  cat "${files[@]}" >/dev/null
  r=$(median3 "$work/out.volt" "$bin" ingest "$input" -o "$work/out.volt" "${args[@]}")
  read -r t cpu m <<<"$r"
  size=$(cat "${files[@]}" | wc -c)
  printf '%-22s %10d %8s %7s %6d MiB\n' "$(basename "$input")" $((size / 1048576)) "$t" "$cpu" $((m / 1024))
done
rm -f "$work/out.volt"
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
