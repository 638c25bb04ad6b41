//! Rendered images and how they are written.
//!
//! An [`Image`] holds `f32` RGBA, row-major from the top-left pixel, **premultiplied**: a
//! ray caster stores `C + T·background`, with `C` the accumulated (premultiplied) colour, `T`
//! the remaining transmittance and the background premultiplied (`rgb·a, a`). With an opaque
//! background (the default) alpha is 1 and premultiplied and straight colour are the same.
//!
//! Files are written under a temporary name beside the target and renamed into place, so a
//! frame either exists whole or not at all: a camera-path job that is killed and rerun
//! skips or rewrites frames, never reads half of one (DESIGN.md §6).

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;

use volt_format::{Output, OutputError};

/// A float RGBA image (see the module documentation).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width · height · 4` premultiplied RGBA values, row-major, top row first.
    pub rgba: Vec<f32>,
}

impl Image {
    /// A transparent black image.
    pub fn new(width: u32, height: u32) -> Image {
        Image::filled(width, height, [0.0; 4])
    }

    /// A transparent black image, or an error saying how much memory it needs when that
    /// cannot be allocated. The sizes a scene allows (65536² pixels, 64 GiB of `f32` RGBA)
    /// are more than many hosts have, and an infallible allocation would abort the process.
    pub fn try_new(width: u32, height: u32) -> Result<Image, ImageMemoryError> {
        let mut rgba = try_buffer(width, height, 4 * 4)?;
        rgba.resize(width as usize * height as usize * 4, 0.0f32);
        Ok(Image {
            width,
            height,
            rgba,
        })
    }

    /// An image of one colour.
    pub fn filled(width: u32, height: u32, rgba: [f32; 4]) -> Image {
        let n = width as usize * height as usize;
        let mut v = Vec::with_capacity(n * 4);
        for _ in 0..n {
            v.extend_from_slice(&rgba);
        }
        Image {
            width,
            height,
            rgba: v,
        }
    }

    /// Pixel `(x, y)`, `y` down.
    ///
    /// # Panics
    /// If `(x, y)` is outside the image.
    pub fn pixel(&self, x: u32, y: u32) -> [f32; 4] {
        assert!(
            x < self.width && y < self.height,
            "pixel ({x}, {y}) outside"
        );
        let i = (y as usize * self.width as usize + x as usize) * 4;
        [
            self.rgba[i],
            self.rgba[i + 1],
            self.rgba[i + 2],
            self.rgba[i + 3],
        ]
    }

    /// Largest absolute difference between corresponding values of two images of one size
    /// (infinite if the sizes differ; NaN compares as infinitely different).
    pub fn max_abs_diff(&self, other: &Image) -> f32 {
        if (self.width, self.height) != (other.width, other.height) {
            return f32::INFINITY;
        }
        self.rgba
            .iter()
            .zip(&other.rgba)
            .map(|(a, b)| {
                let d = (a - b).abs();
                if d.is_nan() {
                    f32::INFINITY
                } else {
                    d
                }
            })
            .fold(0.0, f32::max)
    }

    /// 8-bit straight RGBA: colour divided by alpha (where alpha > 0), each value clamped to
    /// `[0, 1]` and quantised as `round(v·255)`. Values are written as they are (no transfer
    /// curve): the LUT's colours are taken to be display colours already.
    pub fn to_rgba8(&self) -> Vec<u8> {
        // `round` is a libm call per channel on x86-64 (4 M a 1024² frame); for x in
        // [0, 255] the truncation plus a comparison of the exact fraction rounds the same
        // (half away from zero; checked for every f32 in [0, 1]), and NaN still gives 0.
        let q = |v: f32| {
            let x = v.clamp(0.0, 1.0) * 255.0;
            let t = x as u32;
            (t + (x - t as f32 >= 0.5) as u32) as u8
        };
        let mut out = Vec::with_capacity(self.rgba.len());
        for px in self.rgba.chunks_exact(4) {
            let a = px[3];
            let un = if a > 0.0 { 1.0 / a } else { 0.0 };
            out.extend_from_slice(&[q(px[0] * un), q(px[1] * un), q(px[2] * un), q(a)]);
        }
        out
    }

    /// Writes an 8-bit RGBA PNG (see [`Image::to_rgba8`]), atomically.
    pub fn write_png(&self, path: &Path) -> io::Result<()> {
        let data = self.to_rgba8();
        write_atomic(path, |w| {
            let mut enc = png::Encoder::new(w, self.width, self.height);
            enc.set_color(png::ColorType::Rgba);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(io::Error::other)?;
            writer.write_image_data(&data).map_err(io::Error::other)?;
            writer.finish().map_err(io::Error::other)
        })
    }

    /// Writes the float values as a NumPy `.npy` file (`<f4`, shape `(height, width, 4)`,
    /// premultiplied as stored), atomically. `numpy.load` reads it.
    pub fn write_npy(&self, path: &Path) -> io::Result<()> {
        write_atomic(path, |w| {
            w.write_all(&npy_header(self.height, self.width))?;
            let mut buf = Vec::with_capacity(self.rgba.len() * 4);
            for v in &self.rgba {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            w.write_all(&buf)
        })
    }

    /// Reads an `.npy` file as written by [`Image::write_npy`] (`<f4`, C order, shape
    /// `(height, width, 4)`); anything else is an error.
    pub fn read_npy(path: &Path) -> io::Result<Image> {
        let bytes = std::fs::read(path)?;
        let bad = |m: &str| {
            io::Error::new(
                io::ErrorKind::InvalidData,
                format!("{}: {m}", path.display()),
            )
        };
        if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" || bytes[6] != 1 {
            return Err(bad("not a version-1 .npy file"));
        }
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        let header = bytes
            .get(10..10 + hlen)
            .and_then(|h| std::str::from_utf8(h).ok())
            .ok_or_else(|| bad("truncated header"))?;
        if !header.contains("'descr': '<f4'") || !header.contains("'fortran_order': False") {
            return Err(bad("not a C-order float32 array"));
        }
        let shape = header
            .split("'shape': (")
            .nth(1)
            .and_then(|s| s.split(')').next())
            .ok_or_else(|| bad("no shape"))?;
        let dims: Vec<usize> = shape
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.parse().map_err(|_| bad("bad shape")))
            .collect::<io::Result<_>>()?;
        let [h, w, 4] = dims[..] else {
            return Err(bad("shape is not (height, width, 4)"));
        };
        let data = &bytes[10 + hlen..];
        if data.len() != h * w * 16 {
            return Err(bad("data length does not match the shape"));
        }
        let rgba = data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let dim = |v: usize| u32::try_from(v).map_err(|_| bad("image too large"));
        Ok(Image {
            width: dim(w)?,
            height: dim(h)?,
            rgba,
        })
    }
}

/// An image buffer that could not be allocated.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "a {width}x{height} image needs {} of memory ({bytes_per_pixel} bytes a pixel), which \
     cannot be allocated: use a smaller size",
    gib(*.bytes)
)]
pub struct ImageMemoryError {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes a pixel of the buffer that failed.
    pub bytes_per_pixel: u64,
    /// Bytes asked for.
    pub bytes: u64,
}

fn gib(bytes: u64) -> String {
    if bytes >= 1 << 30 {
        format!("{:.1} GiB", bytes as f64 / (1u64 << 30) as f64)
    } else {
        format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
    }
}

/// An empty vector with room for a `width`×`height` buffer of `bytes_per_pixel` bytes a
/// pixel (of `T`), reserved fallibly.
fn try_buffer<T>(
    width: u32,
    height: u32,
    bytes_per_pixel: u64,
) -> Result<Vec<T>, ImageMemoryError> {
    let pixels = u64::from(width) * u64::from(height);
    let bytes = pixels.saturating_mul(bytes_per_pixel);
    let err = || ImageMemoryError {
        width,
        height,
        bytes_per_pixel,
        bytes,
    };
    let n = usize::try_from(bytes / std::mem::size_of::<T>() as u64).map_err(|_| err())?;
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| err())?;
    Ok(v)
}

/// Checks up front that a frame of `width`×`height` can be rendered and written in this
/// process's memory: the `f32` RGBA image (16 bytes a pixel) and the 8-bit copy a PNG is
/// encoded from (4 bytes a pixel), plus, with `float_output`, the `.npy` bytes (16 more).
/// The memory is reserved and given back at once, so that a size that cannot fit fails
/// with a message before any work rather than aborting mid-frame.
pub fn check_frame_memory(
    width: u32,
    height: u32,
    float_output: bool,
) -> Result<(), ImageMemoryError> {
    let per_pixel = 16 + 4 + if float_output { 16 } else { 0 };
    try_buffer::<u8>(width, height, per_pixel).map(drop)
}

/// Bytes of the `.npy` file [`Image::write_npy`] writes for a `width`×`height` image.
pub fn npy_len(width: u32, height: u32) -> u64 {
    npy_header(height, width).len() as u64 + u64::from(width) * u64::from(height) * 16
}

/// The `.npy` version-1 header of a `(h, w, 4)` little-endian `f32` array, padded with spaces
/// so that the data starts at a multiple of 64 bytes.
fn npy_header(h: u32, w: u32) -> Vec<u8> {
    let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({h}, {w}, 4), }}");
    let unpadded = 10 + dict.len() + 1;
    let pad = unpadded.next_multiple_of(64) - unpadded;
    let mut out = Vec::with_capacity(unpadded + pad);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&((dict.len() + pad + 1) as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.extend(std::iter::repeat_n(b' ', pad));
    out.push(b'\n');
    out
}

/// Writes `path` through `write` into a temporary file beside it, flushed and synced, then
/// renamed over `path`; on failure the temporary file is removed and `path` is untouched.
/// A symlink at `path` is written through; a directory, device or FIFO there is refused
/// ([`Output::prepare`]): the rename would replace it. Errors name the path.
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<File>) -> io::Result<()>,
) -> io::Result<()> {
    // Hidden (`.<name>.tmp-<pid>`): frames sit in folders that scripts list while a render
    // runs (docs/CLUSTER.md, scripts/slurm/finish.sbatch).
    let out = Output::prepare(path, true, &[])
        .map_err(|e| {
            let kind = match &e {
                OutputError::Io { error, .. } => error.kind(),
                _ => io::ErrorKind::InvalidInput,
            };
            io::Error::new(kind, e.to_string())
        })?
        .hidden_temp();
    let tmp = out.temp();
    let result = (|| {
        let mut w = BufWriter::new(File::create(tmp)?);
        write(&mut w)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        out.commit()
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(tmp);
        return Err(io::Error::new(e.kind(), format!("{}: {e}", path.display())));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Image {
        let mut im = Image::new(5, 3);
        for (i, v) in im.rgba.iter_mut().enumerate() {
            *v = (i % 7) as f32 / 7.0;
        }
        im
    }

    /// The quantisation rounds as `(v·255).round()` does: every f32 near each half-way point
    /// and a sweep over [0, 1], plus values outside it and NaN.
    #[test]
    fn rgba8_rounds_like_round() {
        let mut vals = vec![
            -1.0,
            2.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            0.0,
            1.0,
        ];
        for k in 0..=255u32 {
            let mid = (k as f32 + 0.5) / 255.0;
            let b = mid.to_bits();
            vals.extend((b.saturating_sub(64)..b + 64).map(f32::from_bits));
        }
        vals.extend((0..=1_000_000).map(|i| i as f32 / 1e6));
        for v in vals {
            let img = Image {
                width: 1,
                height: 1,
                rgba: vec![v, v, v, 1.0],
            };
            let want = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
            assert_eq!(img.to_rgba8()[0], want, "{v:e}");
        }
    }

    #[test]
    fn npy_round_trip_and_header() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        let im = sample();
        im.write_npy(&p).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        assert_eq!(bytes[10 + hlen - 1], b'\n');
        assert_eq!(Image::read_npy(&p).unwrap(), im);
        // no temporary file left behind
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn png_round_trip_straight_alpha() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.png");
        let mut im = Image::filled(4, 2, [0.25, 0.5, 0.0, 1.0]);
        // premultiplied half-transparent pixel: straight colour (0.5, 1, 0)
        im.rgba[4..8].copy_from_slice(&[0.25, 0.5, 0.0, 0.5]);
        im.write_png(&p).unwrap();
        let dec = png::Decoder::new(File::open(&p).unwrap());
        let mut reader = dec.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (4, 2));
        assert_eq!(&buf[0..4], &[64, 128, 0, 255]);
        assert_eq!(&buf[4..8], &[128, 255, 0, 128]);
    }

    #[test]
    fn failed_write_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npy");
        let r = write_atomic(&p, |_| Err(io::Error::other("boom")));
        let e = r.unwrap_err();
        assert!(e.to_string().contains("x.npy"), "{e}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        // a missing directory is an error naming the path
        let e = Image::new(1, 1)
            .write_png(&dir.path().join("no/such/dir.png"))
            .unwrap_err();
        assert!(e.to_string().contains("dir.png"), "{e}");
    }

    #[cfg(unix)]
    #[test]
    fn frames_write_through_links_and_refuse_fifos() {
        let dir = tempfile::tempdir().unwrap();
        let real = dir.path().join("real.png");
        let link = dir.path().join("link.png");
        std::os::unix::fs::symlink("real.png", &link).unwrap();
        sample().write_png(&link).unwrap();
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
        assert!(std::fs::read(&real).unwrap().starts_with(b"\x89PNG"));
        let fifo = dir.path().join("fifo.png");
        assert!(std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success());
        let e = sample().write_png(&fifo).unwrap_err();
        assert!(e.to_string().contains("not a regular file"), "{e}");
        use std::os::unix::fs::FileTypeExt;
        assert!(std::fs::symlink_metadata(&fifo)
            .unwrap()
            .file_type()
            .is_fifo());
    }

    #[test]
    fn images_too_large_for_memory_are_errors_not_aborts() {
        // u32::MAX² pixels cannot be addressed, let alone allocated
        let e = Image::try_new(u32::MAX, u32::MAX).unwrap_err();
        assert_eq!(e.bytes_per_pixel, 16);
        let msg = e.to_string();
        assert!(
            msg.contains("4294967295x4294967295") && msg.contains("GiB"),
            "{msg}"
        );
        let e = check_frame_memory(u32::MAX, u32::MAX, true).unwrap_err();
        assert_eq!(e.bytes_per_pixel, 36);
        // a small one is fine, and zeroed
        let im = Image::try_new(3, 2).unwrap();
        assert_eq!(im, Image::new(3, 2));
        check_frame_memory(64, 64, true).unwrap();
        assert_eq!(gib(64 << 30), "64.0 GiB");
    }

    #[test]
    fn max_abs_diff() {
        let a = sample();
        let mut b = a.clone();
        assert_eq!(a.max_abs_diff(&b), 0.0);
        b.rgba[3] += 0.5;
        assert_eq!(a.max_abs_diff(&b), 0.5);
        b.rgba[0] = f32::NAN;
        assert_eq!(a.max_abs_diff(&b), f32::INFINITY);
        assert_eq!(a.max_abs_diff(&Image::new(1, 1)), f32::INFINITY);
    }
}
