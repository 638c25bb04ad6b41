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
# The .vti files once, the .pvti sets again when PIECES changes (VTK's own writers).
python3 - "$raw" "$n" "$work" "$pieces" <<'PY'
import glob, os, sys, numpy as np, vtk
from vtk.util import numpy_support as ns
raw, n, work, pieces = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])


def storage(w, zlib):
    w.SetDataModeToAppended()
    w.SetEncodeAppendedData(0)
    w.SetHeaderTypeToUInt64()
    (w.SetCompressorTypeToZLib if zlib else w.SetCompressorTypeToNone)()


kinds = (("raw", False), ("zlib", True))
if not all(os.path.exists(f"{work}/appended-{k}.vti") for k, _ in kinds):
    v = np.fromfile(raw, np.float32)
    im = vtk.vtkImageData()
    im.SetDimensions(n, n, n)
    a = ns.numpy_to_vtk(v, deep=0)
    a.SetName("f")
    im.GetPointData().SetScalars(a)
    for k, zlib in kinds:
        w = vtk.vtkXMLImageDataWriter()
        w.SetFileName(f"{work}/appended-{k}.vti")
        w.SetInputData(im)
        storage(w, zlib)
        assert w.Write() == 1
    print("VTK", vtk.vtkVersion.GetVTKVersion())
marker = f"{work}/pieces"
if not os.path.exists(marker) or open(marker).read().strip() != str(pieces):
    for f in glob.glob(f"{work}/parallel-*"):
        os.remove(f)
    for k, zlib in kinds:
        r = vtk.vtkXMLImageDataReader()  # hands the writer each piece's extent
        r.SetFileName(f"{work}/appended-raw.vti")
        w = vtk.vtkXMLPImageDataWriter()
        w.SetFileName(f"{work}/parallel-{k}.pvti")
        w.SetInputConnection(r.GetOutputPort())
        w.SetNumberOfPieces(pieces)
        w.SetStartPiece(0)
        w.SetEndPiece(pieces - 1)
        storage(w, zlib)
        assert w.Write() == 1
    open(marker, "w").write(f"{pieces}\n")
PY

# shellcheck source=scripts/bench/timing.sh
. "$here/scripts/bench/timing.sh"
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg); $(nproc) cores; $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2)"
printf '%-22s %10s %8s %7s %10s\n' input size_MiB seconds cpu_s peak_rss
for input in "$raw" "$work/appended-raw.vti" "$work/appended-zlib.vti" "$work/parallel-raw.pvti" \
  "$work/parallel-zlib.pvti"; do
  args=(--codec none --memory "$memory" --progress never)
  case $input in *.raw) args+=(--dims "$n,$n,$n" --dtype f32) ;; esac
  files=("$input")
  case $input in *.pvti) files+=("${input%.pvti}"_*.vti) ;; esac
  cat "${files[@]}" >/dev/null
  r=$(median3 "$work/out.volt" "$bin" ingest "$input" -o "$work/out.volt" "${args[@]}")
  read -r t cpu m <<<"$r"
  size=$(cat "${files[@]}" | wc -c)
  printf '%-22s %10d %8s %7s %6d MiB\n' "$(basename "$input")" $((size / 1048576)) "$t" "$cpu" $((m / 1024))
done
rm -f "$work/out.volt"
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
