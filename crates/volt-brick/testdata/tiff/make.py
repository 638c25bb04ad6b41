"""Writes the TIFF files of volt-brick's TIFF tests with real writers: tifffile (with
imagecodecs for LZW, PackBits and zstd) and Pillow (libtiff). Run from this folder:
python3 make.py (needs `pip install tifffile imagecodecs pillow numpy`; the files were written
by tifffile 2026.3.3, imagecodecs 2026.3.6, Pillow 13.0.0).

The volume: 7×5×4 voxels (x fastest). Arrays: "count" uint16 = 7·i mod 65536 (i the voxel
index, x fastest), "temp" float32 = (x + 10·y + 100·z) / 4 with NaN at (3, 2, 1), "byte" uint8
= count mod 251, and from them count·65537 as uint32, temp as float64, count − 20000 as int16;
the tests compute them the same way. A series folder holds 11 slices of
"count" over z = 0..10 (7×5×11), one file each, named so that a plain string sort gets them
wrong (slice_2 after slice_10). The stack files hold "count" over 40×30×24 (several bricks
and levels for the end-to-end tests). Multi-file OME-TIFFs (ome-multi/: a file per time step;
ome-companion/: a file per channel and the XML in set.companion.ome) and one whose TiffData put
the planes in reverse IFD order hold "count" (+ 1000 in the second step or channel)."""
import os
import struct

import numpy as np
import tifffile
from PIL import Image

nx, ny, nz = 7, 5, 4


def arrays(nz):
    i = np.arange(nx * ny * nz)
    x, y, z = i % nx, (i // nx) % ny, i // (nx * ny)
    temp = ((x + 10 * y + 100 * z) / 4).astype(np.float32)
    if nz > 1:
        temp[3 + nx * (2 + ny * 1)] = np.nan
    count = (7 * i % 65536).astype(np.uint16)
    shape = (nz, ny, nx)
    return count.reshape(shape), temp.reshape(shape), (count % 251).astype(np.uint8).reshape(shape)


count, temp, byte = arrays(nz)
mb = dict(photometric="minisblack")

tifffile.imwrite("plain-u16.tif", count, **mb)
tifffile.imwrite("lzw-u16-be.tif", count, byteorder=">", compression="lzw", predictor=2,
                 rowsperstrip=2, **mb)
tifffile.imwrite("deflate-f32.tif", temp, compression="zlib", predictor=3, rowsperstrip=2, **mb)
tifffile.imwrite("packbits-u8.tif", byte, compression="packbits", **mb)
tifffile.imwrite("tiled-zstd-f32-big.tif", temp, bigtiff=True, byteorder=">", tile=(16, 16),
                 compression="zstd", **mb)
tifffile.imwrite("tiled-u16.tif", count, tile=(16, 16), **mb)
tifffile.imwrite("tiled-lzw-pred-u16.tif", count, tile=(16, 16), compression="lzw", predictor=2,
                 **mb)
# the wider predictor cases: 32-bit differencing, 64-bit float byte planes, both byte orders
tifffile.imwrite("lzw-u32-pred.tif", count.astype(np.uint32) * 65537, compression="lzw",
                 predictor=2, rowsperstrip=3, **mb)
tifffile.imwrite("deflate-f64-be.tif", temp.astype(np.float64), byteorder=">",
                 compression="zlib", predictor=3, **mb)
tifffile.imwrite("packbits-i16-be.tif", (count.astype(np.int32) - 20000).astype(np.int16),
                 byteorder=">", compression="packbits", **mb)
tifffile.imwrite("imagej-f32.tif", temp, imagej=True, resolution=(1 / 0.5, 1 / 1.0),
                 metadata={"spacing": 2.5, "unit": "um", "axes": "ZYX"})

# ImageJ's own layout for stacks over 4 GiB: one IFD, the pages' data one after another, the
# count in the description's images=N. Made from tifffile's ImageJ file by ending the IFD chain
# after the first page (its data is contiguous and uncompressed).
tifffile.imwrite("imagej-big.tif", count, imagej=True, metadata={"axes": "ZYX"})
with tifffile.TiffFile("imagej-big.tif") as t:
    ifd = t.pages[0].offset
    assert t.pages[0].is_contiguous
with open("imagej-big.tif", "r+b") as f:
    f.seek(ifd)
    (ntags,) = struct.unpack("<H", f.read(2))
    f.seek(ifd + 2 + 12 * ntags)
    f.write(b"\0\0\0\0")

# Two time steps: ImageJ hyperstack (frames=2) and OME-TIFF (TZYX), the second step = count + 1000
steps = np.stack([count, count + 1000])
tifffile.imwrite("imagej-frames-u16.tif", steps, imagej=True, metadata={"axes": "TZYX"})
tifffile.imwrite("ome-u16.ome.tif", steps, ome=True, photometric="minisblack",
                 metadata={"axes": "TZYX", "PhysicalSizeX": 0.5, "PhysicalSizeY": 1.0,
                           "PhysicalSizeZ": 2.5})
# OME with channels: refused
tifffile.imwrite("ome-channels.ome.tif", np.stack([count, count]), ome=True,
                 photometric="minisblack", metadata={"axes": "CZYX"})

# Pillow (libtiff's LZW), one page a layer
pages = [Image.fromarray(p) for p in count]
pages[0].save("pillow-lzw-u16.tif", save_all=True, append_images=pages[1:], compression="tiff_lzw")

# Refused: RGB, signed bytes, JPEG, pages of different shapes
tifffile.imwrite("rgb.tif", np.zeros((2, 3, 4, 3), np.uint8), photometric="rgb")
tifffile.imwrite("int8.tif", byte.astype(np.int8), **mb)
tifffile.imwrite("jpeg.tif", byte, compression="jpeg", **mb)
tifffile.imwrite("shapes.tif", count[0], **mb)
tifffile.imwrite("shapes.tif", count[0, :3], append=True, **mb)

os.makedirs("series", exist_ok=True)
c11, _, _ = arrays(11)
for k in range(11):
    tifffile.imwrite(f"series/slice_{k}.tif", c11[k], **mb)
with open("series/README.txt", "w") as f:
    f.write("not a slice: the series reader skips files that are not .tif/.tiff\n")

# A stack of several bricks and levels for the end-to-end tests: "count" over 40×30×24,
# LZW with the horizontal predictor in strips of 7 rows, and uncompressed (read in place).
i = np.arange(40 * 30 * 24)
stack = (7 * i % 65536).astype(np.uint16).reshape(24, 30, 40)
tifffile.imwrite("stack-lzw.tif", stack, compression="lzw", predictor=2, rowsperstrip=7, **mb)
tifffile.imwrite("stack-plain.tif", stack, **mb)

# Multi-file OME-TIFF, as Bio-Formats and Micro-Manager write it: the planes of one image
# spread over files, the OME-XML's TiffData elements saying which file and IFD holds which
# plane (by the UUID element's FileName).
ns = 'xmlns="http://www.openmicroscopy.org/Schemas/OME/2016-06"'


def ome_xml(uuid, order, sizes, tiff_data, extra=""):
    z, c, t = sizes
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n<OME {ns} UUID="urn:uuid:{uuid}">'
            f'<Image ID="Image:0"><Pixels ID="Pixels:0" DimensionOrder="{order}" Type="uint16" '
            f'SizeX="{nx}" SizeY="{ny}" SizeZ="{z}" SizeC="{c}" SizeT="{t}"{extra}>'
            f'<Channel ID="Channel:0:0" SamplesPerPixel="1"/>{tiff_data}</Pixels></Image></OME>')


def tiff_data(first, ifd, count, name=None, uuid=None):
    fz, fc, ft = first
    inner = f'<UUID FileName="{name}">urn:uuid:{uuid}</UUID>' if name else ""
    return (f'<TiffData FirstZ="{fz}" FirstC="{fc}" FirstT="{ft}" IFD="{ifd}" '
            f'PlaneCount="{count}">{inner}</TiffData>')


# one file per time step (XYZCT, 4 z × 2 t), each holding the whole XML; step 1 = count + 1000
os.makedirs("ome-multi", exist_ok=True)
ids = ["00000000-0000-4000-8000-0000000000a0", "00000000-0000-4000-8000-0000000000a1"]
td = "".join(tiff_data((0, 0, k), 0, 4, f"t{k}.ome.tif", ids[k]) for k in range(2))
for k in range(2):
    tifffile.imwrite(f"ome-multi/t{k}.ome.tif", count + 1000 * k, metadata=None,
                     description=ome_xml(ids[k], "XYZCT", (4, 1, 2), td,
                                         ' PhysicalSizeX="0.5" PhysicalSizeZ="2"'), **mb)

# one file per channel (XYZCT, 4 z × 2 c) with the XML in a companion file, each TIFF saying
# where it is (BinaryOnly); channel 1 = count + 1000
os.makedirs("ome-companion", exist_ok=True)
ids = ["00000000-0000-4000-8000-0000000000c0", "00000000-0000-4000-8000-0000000000c1"]
td = "".join(tiff_data((0, k, 0), 0, 4, f"c{k}.ome.tif", ids[k]) for k in range(2))
with open("ome-companion/set.companion.ome", "w") as f:
    f.write(ome_xml("00000000-0000-4000-8000-0000000000cc", "XYZCT", (4, 2, 1), td))
for k in range(2):
    binary_only = (f'<?xml version="1.0" encoding="UTF-8"?><OME {ns} '
                   f'UUID="urn:uuid:{ids[k]}"><BinaryOnly MetadataFile="set.companion.ome" '
                   f'UUID="urn:uuid:00000000-0000-4000-8000-0000000000cc"/></OME>')
    tifffile.imwrite(f"ome-companion/c{k}.ome.tif", count + 1000 * k, metadata=None,
                     description=binary_only, **mb)

# one file whose pages are not in plane order: z k in IFD 3 − k, a TiffData per plane
td = "".join(tiff_data((k, 0, 0), 3 - k, 1) for k in range(4))
tifffile.imwrite("ome-ifd-order.ome.tif", count[::-1], metadata=None,
                 description=ome_xml("00000000-0000-4000-8000-0000000000d0", "XYZCT",
                                     (4, 1, 1), td), **mb)

# Two images (positions) in one OME-TIFF, as tifffile writes a file of several series: image 1
# = count + 1000, its planes after image 0's (its TiffData say so)
with tifffile.TiffWriter("ome-series.ome.tif", ome=True) as tw:
    for k in range(2):
        tw.write(count + 1000 * k, photometric="minisblack", metadata={"axes": "ZYX"})

# A thumbnail first (a reduced-resolution page, NewSubfileType 1, carrying the description),
# then the 4 planes; one TiffData without IFD or PlaneCount: the planes are the full-resolution
# pages, the thumbnail is not one
xml = ome_xml("00000000-0000-4000-8000-0000000000e0", "XYZCT", (4, 1, 1), "<TiffData/>")
with tifffile.TiffWriter("ome-thumbnail.ome.tif") as tw:
    tw.write(count[0, :2, :3], subfiletype=1, metadata=None, description=xml, **mb)
    tw.write(count, metadata=None, **mb)
