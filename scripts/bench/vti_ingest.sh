#!/usr/bin/env bash
# Ingest of VTK XML image data (.vti) against the same volume as a raw file: what the .vti
# reader costs in time and memory (issue: volt-brick, inputs).
#
#   scripts/bench/vti_ingest.sh [N] [WORKDIR]     (default N = 512; VOLT_BRICK=PATH: that binary;
#                                                  PIECES=P: the .pvti sets' pieces, default 8;
#                                                  MEMORY=SIZE: --memory, default 256M)
#
# Makes an N³ f32 raw volume (`volt-brick synth spheres --raw`), writes it with VTK's own writer
# (python3 vtk, `pip install vtk numpy`) as an appended raw .vti and as an appended zlib .vti
# (32 KiB blocks, VTK's default), warms the page cache, then times `ingest --codec none
# --memory MEMORY` of each, three times, keeping the median; peak RSS from GNU time. The raw
# .vti is read in place (by offset, as a raw file is), the zlib one inflated block by block.
# The same volume as two parallel images (.pvti, vtkXMLPImageDataWriter, PIECES pieces, raw
# and zlib) is ingested the same way: one volume from its pieces.
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
n=${1:-512}
work=${2:-$here/target/bench-vti}
pieces=${PIECES:-8}
memory=${MEMORY:-256M}
mkdir -p "$work"
bin=${VOLT_BRICK:-$here/target/release/volt-brick}
[ -x "$bin" ] || (cd "$here" && cargo build --release -p volt-brick)
[ -x /usr/bin/time ] || { echo "needs GNU time (apt-get install time)"; exit 1; }
python3 -c 'import vtk, numpy' 2>/dev/null || { echo "needs python3 vtk and numpy (pip install vtk numpy)"; exit 1; }

raw=$work/spheres_${n}_f32.raw
[ -f "$raw" ] || "$bin" synth spheres --dims "$n,$n,$n" --dtype f32 --raw -o "$raw" --progress never
if [ ! -f "$work/appended-raw.vti" ] || [ ! -f "$work/appended-zlib.vti" ]; then
  python3 - "$raw" "$n" "$work" <<'PY'
import sys, numpy as np, vtk
from vtk.util import numpy_support as ns
raw, n, work = sys.argv[1], int(sys.argv[2]), sys.argv[3]
v = np.fromfile(raw, np.float32)
im = vtk.vtkImageData()
im.SetDimensions(n, n, n)
a = ns.numpy_to_vtk(v, deep=0)
a.SetName("f")
im.GetPointData().SetScalars(a)
for name, zlib in (("appended-raw.vti", False), ("appended-zlib.vti", True)):
    w = vtk.vtkXMLImageDataWriter()
    w.SetFileName(f"{work}/{name}")
    w.SetInputData(im)
    w.SetDataModeToAppended()
    w.SetEncodeAppendedData(0)
    w.SetHeaderTypeToUInt64()
    if zlib:
        w.SetCompressorTypeToZLib()
    else:
        w.SetCompressorTypeToNone()
    assert w.Write() == 1
print("VTK", vtk.vtkVersion.GetVTKVersion())
PY
fi
if [ "$(cat "$work/pieces" 2>/dev/null)" != "$pieces" ]; then
  rm -f "$work"/parallel-*
  python3 - "$work" "$pieces" <<'PY'
import sys, vtk
work, pieces = sys.argv[1], int(sys.argv[2])
for name, zlib in (("parallel-raw.pvti", False), ("parallel-zlib.pvti", True)):
    r = vtk.vtkXMLImageDataReader()  # hands the writer each piece's extent
    r.SetFileName(f"{work}/appended-raw.vti")
    w = vtk.vtkXMLPImageDataWriter()
    w.SetFileName(f"{work}/{name}")
    w.SetInputConnection(r.GetOutputPort())
    w.SetNumberOfPieces(pieces)
    w.SetStartPiece(0)
    w.SetEndPiece(pieces - 1)
    w.SetDataModeToAppended()
    w.SetEncodeAppendedData(0)
    w.SetHeaderTypeToUInt64()
    if zlib:
        w.SetCompressorTypeToZLib()
    else:
        w.SetCompressorTypeToNone()
    assert w.Write() == 1
PY
  echo "$pieces" >"$work/pieces"
fi

timed() {
  /usr/bin/time -f '%e %M %U %S' -o "$work/t" "$@" >/dev/null 2>"$work/err" || { cat "$work/err"; exit 1; }
  awk '{printf "%s %s %.2f\n", $1, $2, $3 + $4}' "$work/t"
}
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg); $(nproc) cores; $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2)"
printf '%-22s %10s %8s %7s %10s\n' input size_MiB seconds cpu_s peak_rss
for input in "$raw" "$work/appended-raw.vti" "$work/appended-zlib.vti" "$work/parallel-raw.pvti" \
  "$work/parallel-zlib.pvti"; do
  args=(--codec none --memory "$memory" --progress never)
  case $input in *.raw) args+=(--dims "$n,$n,$n" --dtype f32) ;; esac
  files=("$input")
  case $input in *.pvti) files+=("${input%.pvti}"_*.vti) ;; esac
  cat "${files[@]}" >/dev/null
  runs=()
  for i in 1 2 3; do
    rm -f "$work/out.volt"; sync
    runs+=("$(timed "$bin" ingest "$input" -o "$work/out.volt" "${args[@]}")")
  done
  mid=$(printf '%s\n' "${runs[@]}" | sort -n | sed -n 2p)
  read -r t _ cpu <<<"$mid"
  m=$(printf '%s\n' "${runs[@]}" | cut -d' ' -f2 | sort -n | tail -1)
  size=$(cat "${files[@]}" | wc -c)
  printf '%-22s %10d %8s %7s %6d MiB\n' "$(basename "$input")" $((size / 1048576)) "$t" "$cpu" $((m / 1024))
done
rm -f "$work/out.volt"
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
