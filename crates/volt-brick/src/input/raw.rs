//! Headerless raw volumes, and the positioned-read source that also serves uncompressed NRRD
//! and MetaImage data.

use std::collections::VecDeque;
use std::fs::File;
use std::io;
use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use super::layout::{Encoding, Layout, Piece, PieceSpec, Skip};
use super::{alloc, check_box, to_native, Endian, InputError, Overrides, VolumeDesc, VolumeSource};

/// Describes a raw file from the flags, or, when neither `--dims` nor `--dtype` is given, from
/// a file name in the Open SciVis style (`name_256x128x64_uint8.raw`).
pub(crate) fn parse(path: &Path, ov: &Overrides) -> Result<Layout, InputError> {
    let missing = |what: &str| {
        InputError::Invalid {
        path: path.to_path_buf(),
        message: format!(
            "not a NRRD, MetaImage, VTK or NetCDF file, so it is read as raw, which needs {what} (e.g. --dims 256,256,128 --dtype u16)"
        ),
    }
    };
    let mut notes = Vec::new();
    let (dims, dtype) = match (ov.dims, ov.dtype) {
        (Some(d), Some(t)) => (d, t),
        (None, Some(_)) => return Err(missing("--dims")),
        (Some(_), None) => return Err(missing("--dtype")),
        (None, None) => {
            let (d, t) = dims_from_name(path).ok_or_else(|| missing("--dims and --dtype"))?;
            notes.push(format!(
                "{}: read as {}x{}x{} {t}, as its name says (give --dims and --dtype if it \
                 is not)",
                path.display(),
                d[0],
                d[1],
                d[2]
            ));
            (d, t)
        }
    };
    let header = ov.header_bytes.unwrap_or(0);
    let vol = super::layout::data_bytes(path, dims, dtype)?;
    // The file's length where it can be read (if not, the size check in `layout::build`
    // reports why).
    let size = std::fs::metadata(path).ok().map(|m| m.len());
    if let (false, Some(size)) = (notes.is_empty(), size) {
        // Dims from a name are a guess: a file too short for them is said to be the name's
        // fault (a longer one gets the size check's message, and its hints).
        let want = vol.saturating_add(header);
        if size < want {
            return Err(InputError::Invalid {
                path: path.to_path_buf(),
                message: format!(
                    "its name says {}x{}x{} {dtype} ({want} bytes), but it has {size} bytes: \
                     give --dims and --dtype",
                    dims[0], dims[1], dims[2]
                ),
            });
        }
    }
    // How many whole volumes follow the header, when that is what the file is.
    let volumes = size
        .and_then(|s| s.checked_sub(header))
        .filter(|&d| d > 0 && d % vol == 0)
        .map(|d| d / vol);
    let (base, exact_size) = match (volumes, ov.record) {
        (_, None) => (header, true),
        // The file is a whole number of volumes, so the bytes after the chosen one are the
        // later volumes, not a sign of wrong flags.
        (Some(k), Some(t)) if t < k => (header + t * vol, false),
        (Some(k), Some(t)) => {
            return Err(InputError::Invalid {
                path: path.to_path_buf(),
                message: format!(
                    "--time {t}: the file holds {k} volume{} of {}x{}x{} {dtype} (--time 0..{})",
                    if k == 1 { "" } else { "s" },
                    dims[0],
                    dims[1],
                    dims[2],
                    k - 1
                ),
            })
        }
        (None, Some(_)) => {
            let size = size.unwrap_or(0);
            let message = if size <= header && header == 0 {
                "the file is empty: no volume for --time to pick".into()
            } else if size <= header {
                format!(
                    "the file ({size} bytes) ends within the {header}-byte header: no volume \
                     for --time to pick"
                )
            } else {
                format!(
                    "--time needs a file of whole volumes one after another: {} bytes{} are not \
                     a multiple of the {vol} bytes of {}x{}x{} {dtype}",
                    size - header,
                    if header > 0 {
                        format!(" after the {header}-byte header")
                    } else {
                        String::new()
                    },
                    dims[0],
                    dims[1],
                    dims[2],
                )
            };
            return Err(InputError::Invalid {
                path: path.to_path_buf(),
                message,
            });
        }
    };
    Ok(Layout {
        desc: VolumeDesc {
            dims,
            dtype,
            endian: ov.endian.unwrap_or(Endian::Little),
            spacing: ov.spacing,
            origin: None,
            format: "raw",
            source_name: path.display().to_string(),
            source_size: 0,
            notes,
        },
        encoding: Encoding::Raw,
        pieces: vec![PieceSpec {
            path: path.to_path_buf(),
            // The header bytes of a raw file are its "attached header", so error messages
            // call them that.
            base,
            line_skip: 0,
            skip: Skip::Bytes(0),
        }],
        header: path.to_path_buf(),
        exact_size,
        series: false,
    })
}

/// Dims and type from a file name holding `_NXxNYxNZ_TYPE` (the Open SciVis data sets:
/// `blunt_fin_256x128x64_uint8.raw`); `TYPE` one of uint8, uint16, int16, uint32, float32,
/// float64 or volt's own names.
fn dims_from_name(path: &Path) -> Option<([u64; 3], super::DType)> {
    use super::DType;
    let stem = path.file_stem()?.to_str()?;
    let words: Vec<&str> = stem.split('_').collect();
    words.windows(2).find_map(|w| {
        let d: Vec<u64> = w[0]
            .split('x')
            .map(|n| n.parse::<u64>().ok().filter(|&n| n > 0))
            .collect::<Option<_>>()?;
        let t = match w[1].to_ascii_lowercase().as_str() {
            "uint8" | "u8" => DType::U8,
            "uint16" | "u16" => DType::U16,
            "int16" | "i16" => DType::I16,
            "uint32" | "u32" => DType::U32,
            "float32" | "f32" => DType::F32,
            "float64" | "f64" => DType::F64,
            _ => return None,
        };
        match d[..] {
            [x, y, z] => Some(([x, y, z], t)),
            _ => None,
        }
    })
}

/// Most data files kept open at once: LIST headers can name thousands of slices, more than
/// the usual descriptor limit.
const MAX_OPEN_FILES: usize = 64;

/// Reads uncompressed voxels with `pread`; random access, no decoder state.
pub(crate) struct PreadSource {
    desc: VolumeDesc,
    pieces: Vec<Piece>,
    /// Logical (voxel-stream) start of each piece.
    starts: Vec<u64>,
    files: Vec<Option<File>>,
    open_order: VecDeque<usize>,
    scratch: Vec<u8>,
}

impl PreadSource {
    pub(crate) fn new(desc: VolumeDesc, pieces: Vec<Piece>) -> PreadSource {
        let starts = pieces
            .iter()
            .scan(0u64, |acc, p| {
                let s = *acc;
                *acc += p.len;
                Some(s)
            })
            .collect();
        let files = pieces.iter().map(|_| None).collect();
        PreadSource {
            desc,
            pieces,
            starts,
            files,
            open_order: VecDeque::new(),
            scratch: Vec::new(),
        }
    }

    fn file(&mut self, idx: usize) -> Result<&File, InputError> {
        if self.files[idx].is_none() {
            if self.open_order.len() >= MAX_OPEN_FILES {
                if let Some(old) = self.open_order.pop_front() {
                    self.files[old] = None;
                }
            }
            let path = &self.pieces[idx].path;
            let f = File::open(path).map_err(|source| InputError::Io {
                path: path.clone(),
                action: "cannot open",
                source,
            })?;
            self.files[idx] = Some(f);
            self.open_order.push_back(idx);
        }
        // Just filled above when it was empty.
        self.files[idx]
            .as_ref()
            .ok_or_else(|| unreachable_err(&self.pieces[idx].path))
    }

    /// Reads voxel-stream bytes `off..off + buf.len()` (file byte order), crossing data files
    /// as needed: one `pread` per file touched.
    fn read_at(&mut self, mut off: u64, mut buf: &mut [u8]) -> Result<(), InputError> {
        while !buf.is_empty() {
            let idx = self.starts.partition_point(|&s| s <= off) - 1;
            let within = off - self.starts[idx];
            let n = (self.pieces[idx].len - within).min(buf.len() as u64) as usize;
            let (now, rest) = buf.split_at_mut(n);
            let pos = self.pieces[idx].offset + within;
            let file = self.file(idx)?;
            file.read_exact_at(now, pos)
                .map_err(|e| read_error(&self.pieces[idx].path, pos, n, e))?;
            off += n as u64;
            buf = rest;
        }
        Ok(())
    }
}

fn unreachable_err(path: &Path) -> InputError {
    InputError::Invalid {
        path: path.to_path_buf(),
        message: "internal error: data file not open".into(),
    }
}

/// A failed positioned read: the file ended (truncated while streaming) or another I/O error.
pub(crate) fn read_error(path: &Path, offset: u64, len: usize, e: io::Error) -> InputError {
    if e.kind() == io::ErrorKind::UnexpectedEof {
        InputError::Truncated {
            path: path.to_path_buf(),
            offset,
            len,
        }
    } else {
        InputError::Io {
            path: PathBuf::from(path),
            action: "cannot read",
            source: e,
        }
    }
}

impl VolumeSource for PreadSource {
    fn desc(&self) -> &VolumeDesc {
        &self.desc
    }

    fn random_access(&self) -> bool {
        true
    }

    fn in_place(&self, off: u64, len: u64) -> Option<(&Path, u64)> {
        if self.desc.dtype.size() > 1 && self.desc.endian != Endian::NATIVE {
            return None;
        }
        let idx = self.starts.partition_point(|&s| s <= off).checked_sub(1)?;
        let within = off - self.starts[idx];
        let piece = &self.pieces[idx];
        (within.checked_add(len)? <= piece.len)
            .then(|| (piece.path.as_path(), piece.offset + within))
    }

    fn read_box(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [u8],
    ) -> Result<(), InputError> {
        let (_, ny, nx) = check_box(&self.desc, &z, &y, &x, out.len())?;
        if out.is_empty() {
            return Ok(());
        }
        let s = self.desc.dtype.size() as u64;
        let [dx, dy, _] = self.desc.dims;
        let row = dx * s;
        let layer = row * dy;
        let out_row = nx * s as usize;
        let out_layer = ny * out_row;
        if x.start == 0 && x.end == dx {
            if y.start == 0 && y.end == dy {
                // Whole layers are contiguous: one read for the entire z range.
                self.read_at(z.start * layer, out)?;
            } else {
                for (k, zi) in z.clone().enumerate() {
                    self.read_at(
                        zi * layer + y.start * row,
                        &mut out[k * out_layer..(k + 1) * out_layer],
                    )?;
                }
            }
        } else {
            // Per-row reads cost a syscall each; when the rows are close together one read of
            // the covering span is cheaper, as long as the span is not much bigger than what
            // we keep, so the scratch stays bounded by the box.
            let span = (ny as u64 - 1) * row + out_row as u64;
            let use_span = span <= 4 * out_layer as u64 + 64 * 1024;
            if use_span && self.scratch.len() < span as usize {
                self.scratch = alloc(&self.pieces[0].path, span as usize, "a read buffer")?;
            }
            let mut scratch = std::mem::take(&mut self.scratch);
            let result = (|| {
                for (k, zi) in z.clone().enumerate() {
                    let first = zi * layer + y.start * row + x.start * s;
                    let dst = &mut out[k * out_layer..(k + 1) * out_layer];
                    if use_span {
                        let span_buf = &mut scratch[..span as usize];
                        self.read_at(first, span_buf)?;
                        for (r, d) in dst.chunks_exact_mut(out_row).enumerate() {
                            let at = r * row as usize;
                            d.copy_from_slice(&span_buf[at..at + out_row]);
                        }
                    } else {
                        for (r, d) in dst.chunks_exact_mut(out_row).enumerate() {
                            self.read_at(first + r as u64 * row, d)?;
                        }
                    }
                }
                Ok(())
            })();
            self.scratch = scratch;
            result?;
        }
        to_native(out, self.desc.dtype, self.desc.endian);
        Ok(())
    }
}
