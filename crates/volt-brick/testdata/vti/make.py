"""Writes the .vti files of volt-brick's VTK XML tests with VTK's own writer
(vtkXMLImageDataWriter), one per storage mode, and two parallel images (.pvti, by
vtkXMLPImageDataWriter) of the same image in 4, 3 and 6 pieces, and in 4 with ghost layers. Run from this folder: python3 make.py
(needs `pip install vtk numpy`; the files were written by VTK 9.7.2).

The image: extent 2..8 × 0..4 × 5..8 (7×5×4 points), spacing 0.5 1 2.5, origin 10 20 30.
Point arrays: "count" UInt16 = 7·i mod 65536 (i the point index, x fastest), then "temp"
Float32 = x + 10·y + 100·z (the point's index along each axis) / 4, NaN at (3, 2, 1); the
tests compute both the same way."""
import numpy as np
import vtk
from vtk.util import numpy_support as ns

nx, ny, nz = 7, 5, 4
i = np.arange(nx * ny * nz)
x, y, z = i % nx, (i // nx) % ny, i // (nx * ny)
temp = ((x + 10 * y + 100 * z) / 4).astype(np.float32)
temp[3 + nx * (2 + ny * 1)] = np.nan
count = (7 * i % 65536).astype(np.uint16)


def image(scalars="temp"):
    im = vtk.vtkImageData()
    im.SetExtent(2, 2 + nx - 1, 0, ny - 1, 5, 5 + nz - 1)
    im.SetSpacing(0.5, 1.0, 2.5)
    im.SetOrigin(10, 20, 30)
    for name, a in (("count", count), ("temp", temp)):
        va = ns.numpy_to_vtk(a, deep=1)
        va.SetName(name)
        im.GetPointData().AddArray(va)
    if scalars:
        im.GetPointData().SetActiveScalars(scalars)
    return im


def write(name, mode, zlib=False, encode=False, header64=False, big=False, scalars="temp",
          block=64):
    w = vtk.vtkXMLImageDataWriter()
    w.SetFileName(name)
    w.SetInputData(image(scalars))
    {"appended": w.SetDataModeToAppended, "binary": w.SetDataModeToBinary,
     "ascii": w.SetDataModeToAscii}[mode]()
    w.SetEncodeAppendedData(1 if encode else 0)
    if zlib:
        w.SetCompressorTypeToZLib()
        w.SetBlockSize(block)  # several blocks; 64: the last one partial, 56: all whole
    else:
        w.SetCompressorTypeToNone()
    if header64:
        w.SetHeaderTypeToUInt64()
    else:
        w.SetHeaderTypeToUInt32()
    if big:
        w.SetByteOrderToBigEndian()
    assert w.Write() == 1


write("appended-raw.vti", "appended")
write("appended-raw-zlib.vti", "appended", zlib=True)
write("appended-raw-zlib-uint64.vti", "appended", zlib=True, header64=True)
write("appended-base64.vti", "appended", encode=True)
write("appended-base64-zlib.vti", "appended", zlib=True, encode=True)
write("binary.vti", "binary")
write("binary-zlib.vti", "binary", zlib=True)
write("ascii.vti", "ascii")
write("big-endian-uint64.vti", "appended", header64=True, big=True)
write("no-scalars.vti", "appended", zlib=True, scalars=None)
# whole blocks (the table's last size 0), big-endian UInt64 table, base64
write("base64-zlib-whole-blocks-be64.vti", "appended", zlib=True, encode=True, header64=True,
      big=True, block=56)



def write_parallel(name, pieces, zlib, mode="appended", ghosts=0):
    """A parallel image (.pvti) of `pieces` pieces, each in its own .vti (NAME_i.vti), by
    vtkXMLPImageDataWriter from a reader of appended-raw.vti (written above), which hands the
    writer each piece's extent of the image (a trivial producer of the image in memory would
    hand it the whole image for every piece)."""
    r = vtk.vtkXMLImageDataReader()
    r.SetFileName("appended-raw.vti")
    w = vtk.vtkXMLPImageDataWriter()
    w.SetFileName(name)
    w.SetInputConnection(r.GetOutputPort())
    w.SetNumberOfPieces(pieces)
    w.SetStartPiece(0)
    w.SetEndPiece(pieces - 1)
    w.SetGhostLevel(ghosts)
    {"appended": w.SetDataModeToAppended, "binary": w.SetDataModeToBinary}[mode]()
    w.SetEncodeAppendedData(0)
    if zlib:
        w.SetCompressorTypeToZLib()
    else:
        w.SetCompressorTypeToNone()
    assert w.Write() == 1


write_parallel("parallel-4.pvti", 4, zlib=True)
write_parallel("parallel-3.pvti", 3, zlib=False)
# split along z too, base64 inline
write_parallel("parallel-6.pvti", 6, zlib=False, mode="binary")
# a ghost layer around each piece (overlapping its neighbours by more than a face), and a
# vtkGhostType point array beside the others
write_parallel("parallel-ghost.pvti", 4, zlib=True, ghosts=1)
