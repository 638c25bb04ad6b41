#!/usr/bin/env python3
"""VTK side of scripts/bench/cpu_vs_vtk.sh: VTK's CPU ray caster on a raw volume.

Two sub-commands:

  render   Renders a raw u8 volume with vtkFixedPointVolumeRayCastMapper, offscreen, with an
           explicit camera, a piecewise-linear opacity and a colour map, no shading; renders
           --warmup untimed frames, then times --frames frames (wall time of
           vtkRenderWindow.Render(), which casts every ray again each call, plus the mapper's own
           GetTimeToDraw()); writes the last image as PNG and a JSON line of timings.
  compare  Mean absolute difference (over RGB, 0..255) and related figures of two PNGs.

The camera is given in **Volt's** index/world convention (voxel i spans [i, i+1), centre
i + 0.5, unit spacing, origin 0), the same numbers as the Volt scene file. VTK's vtkImageData
with spacing 1 and origin 0 puts voxel centre i at i, so the script shifts camera position and
focal point by -0.5 on each axis (use --no-shift to pass the camera to VTK unchanged). After the
shift both renderers see the same voxel at the same place on screen (VTK's volume ends at the
outer voxel centres, Volt's at the outer voxel faces: half a voxel of difference at the border).

Opacity points are per unit length = 1 voxel (VTK's ScalarOpacityUnitDistance, default 1, kept
explicitly); both renderers correct them for the 0.5 voxel step the same way
(alpha = 1 - (1 - alpha0)^(step / unit)).

Needs the `vtk` wheel (pip install vtk). The fixed-point ray caster is pure CPU; VTK only needs an
OpenGL context to draw the finished image, got offscreen (EGL/OSMesa in the wheel; set
VTK_DEFAULT_OPENGL_WINDOW=vtkOSOpenGLRenderWindow to force OSMesa).
"""
import argparse
import json
import os
import statistics
import sys
import time

try:
    import numpy as np
except ImportError:  # pragma: no cover
    sys.exit("vtk_compare.py: numpy is missing: pip install numpy vtk")
try:
    import vtk
    from vtk.util import numpy_support
except ImportError:
    sys.exit(
        "vtk_compare.py: the `vtk` Python package is missing.\n"
        "  Install it with:  python3 -m pip install vtk\n"
        "  (offscreen rendering uses the wheel's EGL/OSMesa support; if that fails, try\n"
        "   VTK_DEFAULT_OPENGL_WINDOW=vtkOSOpenGLRenderWindow or pip install vtk-osmesa)"
    )

# matplotlib viridis (CC0), entries 0, 5, 10, ..., 255 of its 256: the same 52 points as Volt's
# built-in "viridis" (crates/volt-render/src/transfer.rs), point i at i/51 of the range.
VIRIDIS = [
    (0.267004, 0.004874, 0.329415), (0.273809, 0.031497, 0.358853), (0.278791, 0.062145, 0.386592),
    (0.281924, 0.089666, 0.412415), (0.283197, 0.115680, 0.436115), (0.282623, 0.140926, 0.457517),
    (0.280255, 0.165693, 0.476498), (0.276194, 0.190074, 0.493001), (0.270595, 0.214069, 0.507052),
    (0.263663, 0.237631, 0.518762), (0.255645, 0.260703, 0.528312), (0.246811, 0.283237, 0.535941),
    (0.237441, 0.305202, 0.541921), (0.227802, 0.326594, 0.546532), (0.218130, 0.347432, 0.550038),
    (0.208623, 0.367752, 0.552675), (0.199430, 0.387607, 0.554642), (0.190631, 0.407061, 0.556089),
    (0.182256, 0.426184, 0.557120), (0.174274, 0.445044, 0.557792), (0.166617, 0.463708, 0.558119),
    (0.159194, 0.482237, 0.558073), (0.151918, 0.500685, 0.557587), (0.144759, 0.519093, 0.556572),
    (0.137770, 0.537492, 0.554906), (0.131172, 0.555899, 0.552459), (0.125394, 0.574318, 0.549086),
    (0.121148, 0.592739, 0.544641), (0.119423, 0.611141, 0.538982), (0.121380, 0.629492, 0.531973),
    (0.128087, 0.647749, 0.523491), (0.140210, 0.665859, 0.513427), (0.157851, 0.683765, 0.501686),
    (0.180653, 0.701402, 0.488189), (0.208030, 0.718701, 0.472873), (0.239374, 0.735588, 0.455688),
    (0.274149, 0.751988, 0.436601), (0.311925, 0.767822, 0.415586), (0.352360, 0.783011, 0.392636),
    (0.395174, 0.797475, 0.367757), (0.440137, 0.811138, 0.340967), (0.487026, 0.823929, 0.312321),
    (0.535621, 0.835785, 0.281908), (0.585678, 0.846661, 0.249897), (0.636902, 0.856542, 0.216620),
    (0.688944, 0.865448, 0.182725), (0.741388, 0.873449, 0.149561), (0.793760, 0.880678, 0.120005),
    (0.845561, 0.887322, 0.099702), (0.896320, 0.893616, 0.096335), (0.945636, 0.899815, 0.112838),
    (0.993248, 0.906157, 0.143936),
]
COLORMAPS = {"viridis": VIRIDIS, "grayscale": [(0.0, 0.0, 0.0), (1.0, 1.0, 1.0)]}


def triple(s):
    v = [float(x) for x in s.split(",")]
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z, got {s!r}")
    return v


def size(s):
    w, h = s.lower().split("x")
    return int(w), int(h)


def opacity_points(s):
    pts = []
    for p in s.split(","):
        v, a = p.split(":")
        pts.append((float(v), float(a)))
    return pts


def render(a):
    nx, ny, nz = a.dims
    data = np.fromfile(a.raw, dtype=np.uint8)
    if data.size != nx * ny * nz:
        sys.exit(f"vtk_compare.py: {a.raw} has {data.size} bytes, expected {nx}x{ny}x{nz}")

    vtk.vtkMultiThreader.SetGlobalMaximumNumberOfThreads(a.threads)
    vtk.vtkMultiThreader.SetGlobalDefaultNumberOfThreads(a.threads)

    img = vtk.vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(1.0, 1.0, 1.0)
    img.SetOrigin(0.0, 0.0, 0.0)
    arr = numpy_support.numpy_to_vtk(data, deep=True, array_type=vtk.VTK_UNSIGNED_CHAR)
    arr.SetName("scalars")
    img.GetPointData().SetScalars(arr)  # x fastest, as in the raw file
    del data

    lo, hi = a.range
    ctf = vtk.vtkColorTransferFunction()
    ctf.SetColorSpaceToRGB()
    cm = COLORMAPS[a.colormap]
    for i, (r, g, b) in enumerate(cm):
        ctf.AddRGBPoint(lo + (hi - lo) * i / (len(cm) - 1), r, g, b)
    otf = vtk.vtkPiecewiseFunction()
    for v, al in a.opacity:
        otf.AddPoint(v, al)

    prop = vtk.vtkVolumeProperty()
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetScalarOpacityUnitDistance(1.0)
    prop.SetInterpolationTypeToLinear()
    if a.shade:
        # Volt's default Blinn-Phong coefficients (backend::Shading) with VTK's default light,
        # a headlight, as Volt's. VTK shades from per-voxel gradients computed once per volume
        # (encoded normals), Volt from central differences at each sample: the pictures differ
        # in detail, the work per sample is what is compared.
        prop.ShadeOn()
        prop.SetAmbient(0.3)
        prop.SetDiffuse(0.7)
        prop.SetSpecular(0.2)
        prop.SetSpecularPower(32.0)
    else:
        prop.ShadeOff()
    prop.SetIndependentComponents(True)

    mapper = vtk.vtkFixedPointVolumeRayCastMapper()
    mapper.SetInputData(img)
    mapper.SetNumberOfThreads(a.threads)
    mapper.AutoAdjustSampleDistancesOff()
    mapper.LockSampleDistanceToInputSpacingOff()
    mapper.SetSampleDistance(a.step)
    mapper.SetInteractiveSampleDistance(a.step)
    mapper.SetImageSampleDistance(1.0)
    mapper.SetMinimumImageSampleDistance(1.0)
    mapper.SetMaximumImageSampleDistance(1.0)
    mapper.IntermixIntersectingGeometryOff()

    volume = vtk.vtkVolume()
    volume.SetMapper(mapper)
    volume.SetProperty(prop)

    ren = vtk.vtkRenderer()
    ren.SetBackground(0.0, 0.0, 0.0)
    ren.AddVolume(volume)
    win = vtk.vtkRenderWindow()
    win.SetOffScreenRendering(1)
    win.SetMultiSamples(0)
    win.AddRenderer(ren)
    win.SetSize(*a.size)

    shift = 0.0 if a.no_shift else -0.5
    cam = ren.GetActiveCamera()
    cam.SetPosition(*[c + shift for c in a.position])
    cam.SetFocalPoint(*[c + shift for c in a.look_at])
    cam.SetViewUp(*a.up)
    cam.SetViewAngle(a.fov_y_deg)
    ren.ResetCameraClippingRange()

    # the first Render() builds the mapper's tables (min-max volume for space leaping, ...)
    t0 = time.perf_counter()
    win.Render()
    first_ms = (time.perf_counter() - t0) * 1e3
    for _ in range(a.warmup):
        win.Render()
    wall, draw = [], []
    cpu0 = time.process_time()
    for _ in range(a.frames):
        cam.Modified()  # nothing changes, but make sure nothing is cached: every frame recast
        t0 = time.perf_counter()
        win.Render()
        wall.append((time.perf_counter() - t0) * 1e3)
        draw.append(mapper.GetTimeToDraw() * 1e3)
    cpu_ms = (time.process_time() - cpu0) * 1e3 / a.frames  # CPU time of all threads per frame

    if a.png:
        w2i = vtk.vtkWindowToImageFilter()
        w2i.SetInput(win)
        w2i.SetInputBufferTypeToRGB()
        w2i.ReadFrontBufferOff()
        w2i.Update()
        png = vtk.vtkPNGWriter()
        png.SetFileName(a.png)
        png.SetInputConnection(w2i.GetOutputPort())
        png.Write()

    out = {
        "renderer": "vtkFixedPointVolumeRayCastMapper",
        "vtk": vtk.vtkVersion.GetVTKVersion(),
        "window": win.GetClassName(),
        "threads": mapper.GetNumberOfThreads(),
        "size": list(a.size),
        "sample_distance": mapper.GetSampleDistance(),
        "image_sample_distance": mapper.GetImageSampleDistance(),
        "first_ms": first_ms,
        "frame_ms": wall,
        "draw_ms": draw,
        "median_ms": statistics.median(wall),
        "median_draw_ms": statistics.median(draw),
        "cpu_ms_per_frame": cpu_ms,
    }
    line = json.dumps(out)
    if a.json:
        with open(a.json, "w") as f:
            f.write(line + "\n")
    print(line)


def read_png_rgb(path):
    r = vtk.vtkPNGReader()
    if not r.CanReadFile(path):
        sys.exit(f"vtk_compare.py: cannot read PNG {path}")
    r.SetFileName(path)
    r.Update()
    im = r.GetOutput()
    w, h, _ = im.GetDimensions()
    px = numpy_support.vtk_to_numpy(im.GetPointData().GetScalars())
    px = px.reshape(h, w, -1)
    if px.shape[2] >= 3:
        px = px[:, :, :3]
    else:  # grey (+alpha)
        px = np.repeat(px[:, :, :1], 3, axis=2)
    if px.dtype != np.uint8:  # 16-bit PNG
        px = (px.astype(np.float64) / 257.0).round()
    return px.astype(np.float64)


def compare(a):
    x, y = read_png_rgb(a.a), read_png_rgb(a.b)
    if x.shape != y.shape:
        sys.exit(f"vtk_compare.py: sizes differ: {x.shape} vs {y.shape}")
    d = np.abs(x - y)
    mse = float((d ** 2).mean())
    lum_a, lum_b = x.mean(axis=2), y.mean(axis=2)
    fg_a, fg_b = lum_a > 8, lum_b > 8  # not background
    union = np.logical_or(fg_a, fg_b).sum()
    out = {
        "mean_abs_diff_rgb": float(d.mean()),
        "mean_abs_diff_rgb_foreground": float(d[np.logical_or(fg_a, fg_b)].mean()) if union else 0.0,
        "max_abs_diff": float(d.max()),
        "psnr_db": float(10 * np.log10(255.0 ** 2 / mse)) if mse > 0 else float("inf"),
        "pixels_over_16": float((d.max(axis=2) > 16).mean()),
        "foreground_iou": float(np.logical_and(fg_a, fg_b).sum() / union) if union else 1.0,
        "mean_a": float(x.mean()),
        "mean_b": float(y.mean()),
    }
    print(json.dumps(out))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render and time with vtkFixedPointVolumeRayCastMapper")
    r.add_argument("raw", help="raw u8 volume, x fastest")
    r.add_argument("--dims", type=triple, required=True, help="NX,NY,NZ")
    r.add_argument("--size", type=size, default=(1024, 1024), help="WxH (default 1024x1024)")
    r.add_argument("--position", type=triple, required=True, help="camera eye, Volt convention")
    r.add_argument("--look-at", type=triple, required=True, help="focal point, Volt convention")
    r.add_argument("--up", type=triple, default=[0.0, 0.0, 1.0])
    r.add_argument("--fov-y-deg", type=float, default=30.0)
    r.add_argument("--no-shift", action="store_true", help="do not shift the camera by -0.5 voxel")
    r.add_argument("--step", type=float, default=0.5, help="sample distance, voxels (default 0.5)")
    r.add_argument("--opacity", type=opacity_points, default=opacity_points("0:0,40:0,128:0.05,255:0.2"),
                   help="V:A,... per voxel (default 0:0,40:0,128:0.05,255:0.2)")
    r.add_argument("--colormap", choices=sorted(COLORMAPS), default="viridis")
    r.add_argument("--range", type=lambda s: [float(v) for v in s.split(",")], default=[0.0, 255.0],
                   help="LO,HI of the colour map (default 0,255)")
    r.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    r.add_argument("--shade", action="store_true", help="gradient shading on (Volt's coefficients)")
    r.add_argument("--warmup", type=int, default=2)
    r.add_argument("--frames", type=int, default=7)
    r.add_argument("--png", help="write the last frame here")
    r.add_argument("--json", help="write the timings JSON line here too")
    c = sub.add_parser("compare", help="mean abs difference of two PNG images")
    c.add_argument("a")
    c.add_argument("b")
    a = p.parse_args()
    if a.cmd == "render":
        x = [int(v) for v in a.dims]
        a.dims = x
        render(a)
    else:
        compare(a)


if __name__ == "__main__":
    main()
