//! What the format parsers produce: the volume description plus where its bytes live. Shared
//! by all formats so that validation (sizes, data files, skips) happens in one place.

use std::collections::HashSet;
use std::fs::File;
use std::io::{BufRead, BufReader, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::raw::PreadSource;
use super::stream::{self, StreamSource};
use super::{DType, InputError, OpenOptions, VolumeDesc, VolumeSource};

/// How the voxel bytes are stored in each data file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Encoding {
    Raw,
    Gzip,
    Bzip2,
    /// zlib (or gzip, detected by magic): MetaImage `CompressedData`.
    Zlib,
    /// Whitespace-separated numbers.
    Text,
    /// A VTK XML array in base64 or in zlib blocks (`vti::decoder`).
    VtkXml(super::vti::VtkArray),
}

impl Encoding {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Encoding::Raw => "raw",
            Encoding::Gzip => "gzip",
            Encoding::Bzip2 => "bzip2",
            Encoding::Zlib => "zlib",
            Encoding::Text => "text",
            Encoding::VtkXml(a) => a.name(),
        }
    }
}

/// Bytes to skip before the voxels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Skip {
    Bytes(u64),
    /// The voxels are the last bytes (NRRD `byte skip: -1`, MetaImage `HeaderSize = -1`).
    /// For compressed data this applies to the decompressed stream, as in pynrrd.
    FromEnd,
}

/// One data file, before validation.
#[derive(Clone, Debug)]
pub(crate) struct PieceSpec {
    pub path: PathBuf,
    /// Where this piece's content starts in the file (after an attached header).
    pub base: u64,
    /// Lines to skip at `base` (applied to the file bytes, before decompression).
    pub line_skip: u64,
    /// Applied after line skipping: to file bytes for raw and text, to decoded bytes for
    /// compressed encodings (the NRRD convention).
    pub skip: Skip,
}

/// A parsed header: description plus data files. `pieces` split the volume's byte stream
/// (x fastest, then y, then z) into equal consecutive parts, in order.
#[derive(Clone, Debug)]
pub(crate) struct Layout {
    pub desc: VolumeDesc,
    pub encoding: Encoding,
    pub pieces: Vec<PieceSpec>,
    /// The header file (or the raw file itself): named in errors about data files.
    pub header: PathBuf,
    /// Uncompressed data files must end right after the voxels. Headerless raw files need this
    /// (the length is the only check that the flags are right); headers are authoritative and,
    /// as in teem and MetaIO, bytes after the voxels are ignored (pynrrd's own
    /// test_simple4d_raw.nrrd ends with a stray newline) unless flags replaced dims or type.
    pub exact_size: bool,
    /// More data may follow the volume's in the stream (the later steps of a time series that
    /// `--time` picked from, a VTK file's later arrays): a compressed or text stream need not
    /// end after the voxels.
    pub series: bool,
}

/// One validated data file: voxel bytes `len` at `offset` (raw: in the file; compressed:
/// the compressed stream starts at `offset` and `skip` decoded bytes precede the voxels).
#[derive(Clone, Debug)]
pub(crate) struct Piece {
    pub path: PathBuf,
    pub offset: u64,
    pub skip: u64,
    pub len: u64,
    /// A compressed or text stream must end after the voxels (not so in a time series).
    pub ends: bool,
}

/// Total voxel bytes of `dims` x `dtype`, with checked arithmetic.
pub(crate) fn data_bytes(path: &Path, dims: [u64; 3], dtype: DType) -> Result<u64, InputError> {
    let bad = |reason: &str| InputError::BadDims {
        path: path.to_path_buf(),
        dims: dims.to_vec(),
        reason: reason.to_string(),
    };
    if dims.contains(&0) {
        return Err(bad("every dimension must be at least 1"));
    }
    dims.iter()
        .try_fold(dtype.size() as u64, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| bad("voxel count times voxel size overflows 64 bits"))
}

/// Validates every data file and builds the matching source.
pub(crate) fn build(
    layout: Layout,
    opts: &OpenOptions,
) -> Result<Box<dyn VolumeSource>, InputError> {
    build_with_budget(layout, opts, stream::Budget::DEFAULT)
}

/// [`build`] with what a stream source may hold given (tests use a cache of 0 to exercise
/// the uncached path; the pieces of a `.pvti` share one source's budget).
pub(crate) fn build_with_budget(
    layout: Layout,
    opts: &OpenOptions,
    budget: stream::Budget,
) -> Result<Box<dyn VolumeSource>, InputError> {
    let Layout {
        mut desc,
        encoding,
        pieces,
        header,
        exact_size,
        series,
    } = layout;
    let trailing_ok = opts.allow_trailing_bytes || !exact_size;
    let total = data_bytes(&header, desc.dims, desc.dtype)?;
    let n = pieces.len() as u64;
    if n == 0 || total % n != 0 {
        return Err(InputError::Invalid {
            path: header,
            message: format!("{n} data files cannot evenly split {total} voxel bytes"),
        });
    }
    let piece_len = total / n;
    // One piece per file must hold whole voxels, otherwise byte swapping would straddle files.
    if piece_len % desc.dtype.size() as u64 != 0 {
        return Err(InputError::Invalid {
            path: header,
            message: format!(
                "{n} data files of {piece_len} bytes each do not hold whole {} voxels",
                desc.dtype
            ),
        });
    }

    let mut seen = HashSet::new();
    let mut source_size = 0u64;
    let mut out = Vec::with_capacity(pieces.len());
    for (i, spec) in pieces.iter().enumerate() {
        let file = File::open(&spec.path).map_err(|source| {
            if spec.path == header {
                InputError::Io {
                    path: spec.path.clone(),
                    action: "cannot open",
                    source,
                }
            } else {
                InputError::MissingDataFile {
                    header: header.clone(),
                    data: spec.path.clone(),
                    source,
                }
            }
        })?;
        let size = file
            .metadata()
            .map_err(|source| InputError::Io {
                path: spec.path.clone(),
                action: "cannot stat",
                source,
            })?
            .len();
        if seen.insert(spec.path.clone()) {
            source_size = source_size.saturating_add(size);
        }
        let start = if spec.line_skip > 0 {
            skip_lines(&spec.path, file, spec.base, spec.line_skip)?
        } else {
            spec.base
        };
        let which = if n > 1 {
            format!(", data file {} of {n}", i + 1)
        } else {
            String::new()
        };
        let piece = match encoding {
            Encoding::Raw => {
                let offset = match spec.skip {
                    Skip::Bytes(b) => start.checked_add(b),
                    Skip::FromEnd => size.checked_sub(piece_len).filter(|&o| o >= start),
                };
                // With FromEnd and a file too short, report the minimum length that would do.
                let expected = offset
                    .or(Some(start))
                    .and_then(|o| o.checked_add(piece_len));
                let ok = match (offset, expected) {
                    (Some(_), Some(e)) if trailing_ok => size >= e,
                    (Some(_), Some(e)) => size == e,
                    _ => false,
                };
                if !ok {
                    let mut parts = Vec::new();
                    if start > 0 {
                        parts.push(format!("{start} header"));
                    }
                    if let Skip::Bytes(b @ 1..) = spec.skip {
                        parts.push(format!("{b} byte skip"));
                    }
                    parts.push(format!("{piece_len} voxel bytes{which}"));
                    let detail = match spec.skip {
                        Skip::FromEnd => format!("at least {} (byte skip -1)", parts.join(" + ")),
                        Skip::Bytes(_) => parts.join(" + "),
                    };
                    let mut detail = if n == 1 {
                        format!("{detail}: {}", shape(&desc))
                    } else {
                        detail
                    };
                    if desc.format == "raw" && !desc.notes.is_empty() {
                        detail.push_str("; the dims and type are the file name's");
                    }
                    // A raw file of several whole volumes is a time series (or direct-access
                    // Fortran records), not a wrong --dims: name the flag that picks one.
                    let k = size.saturating_sub(start) / piece_len.max(1);
                    if desc.format == "raw"
                        && k > 1
                        && size.saturating_sub(start) % piece_len.max(1) == 0
                    {
                        detail.push_str(&format!(
                            "; the file is {k} such volumes one after another (time steps?): \
                             pick one with --time 0..{}",
                            k - 1
                        ));
                    }
                    return Err(InputError::SizeMismatch {
                        path: spec.path.clone(),
                        expected: expected.unwrap_or(u64::MAX),
                        found: size,
                        detail,
                    });
                }
                Piece {
                    path: spec.path.clone(),
                    offset: offset.unwrap_or(0),
                    skip: 0,
                    len: piece_len,
                    ends: !series,
                }
            }
            Encoding::Text => {
                let offset = match spec.skip {
                    Skip::Bytes(b) => start.checked_add(b).filter(|&o| o <= size),
                    Skip::FromEnd => return Err(InputError::Unsupported {
                        path: header,
                        message:
                            "byte skip -1 with text encoding (it is only defined for binary data)"
                                .into(),
                    }),
                };
                let offset = offset.ok_or_else(|| InputError::Invalid {
                    path: spec.path.clone(),
                    message: format!("byte skip goes past the end of the {size}-byte file"),
                })?;
                Piece {
                    path: spec.path.clone(),
                    offset,
                    skip: 0,
                    len: piece_len,
                    ends: !series,
                }
            }
            Encoding::Gzip | Encoding::Bzip2 | Encoding::Zlib | Encoding::VtkXml(_) => {
                let skip = match spec.skip {
                    Skip::Bytes(b) => b,
                    Skip::FromEnd => {
                        // The voxels are the last piece_len decoded bytes: the only way to know
                        // where they start is to decode once and count.
                        let decoded = stream::count_decoded(
                            &spec.path,
                            encoding,
                            start,
                            desc.dtype,
                            desc.endian,
                        )?;
                        decoded
                            .checked_sub(piece_len)
                            .ok_or(InputError::StreamShort {
                                path: spec.path.clone(),
                                encoding: encoding.name(),
                                expected: piece_len,
                                found: decoded,
                            })?
                    }
                };
                if start > size {
                    return Err(InputError::Invalid {
                        path: spec.path.clone(),
                        message: format!("data would start at byte {start}, past the end of the {size}-byte file"),
                    });
                }
                Piece {
                    path: spec.path.clone(),
                    offset: start,
                    skip,
                    len: piece_len,
                    ends: !series,
                }
            }
        };
        out.push(piece);
    }
    desc.source_size = source_size;
    Ok(match encoding {
        Encoding::Raw => Box::new(PreadSource::new(desc, out)),
        _ => Box::new(StreamSource::new(desc, encoding, out, budget)),
    })
}

fn shape(desc: &VolumeDesc) -> String {
    let [x, y, z] = desc.dims;
    format!("{x}x{y}x{z} {}", desc.dtype)
}

/// Returns the offset just past `lines` newlines counted from `start`.
fn skip_lines(path: &Path, mut file: File, start: u64, lines: u64) -> Result<u64, InputError> {
    let io_err = |source| InputError::Io {
        path: path.to_path_buf(),
        action: "cannot read",
        source,
    };
    file.seek(SeekFrom::Start(start)).map_err(io_err)?;
    let mut r = BufReader::with_capacity(64 * 1024, file);
    let (mut pos, mut left) = (start, lines);
    while left > 0 {
        let buf = r.fill_buf().map_err(io_err)?;
        if buf.is_empty() {
            return Err(InputError::Invalid {
                path: path.to_path_buf(),
                message: format!(
                    "line skip {lines} goes past the end of the file ({} lines found)",
                    lines - left
                ),
            });
        }
        let mut used = buf.len();
        for (i, &b) in buf.iter().enumerate() {
            if b == b'\n' {
                left -= 1;
                if left == 0 {
                    used = i + 1;
                    break;
                }
            }
        }
        r.consume(used);
        pos += used as u64;
    }
    Ok(pos)
}

/// How the data files are named in a header.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum DataFiles {
    /// Data follows the header in the same file.
    Attached,
    /// One detached file.
    Single(String),
    /// Several files, each holding a `subdim`-dimensional slab (default: dimension - 1).
    Many {
        names: Vec<String>,
        subdim: Option<usize>,
    },
}

/// Most data files a header may list: a guard against headers that would make us build
/// billions of names, far more than any real volume has.
const MAX_DATA_FILES: u64 = 1 << 20;

/// Parses `fmt min max step [subdim]` (NRRD and MetaImage use the same form). Returns `None`
/// when `value` is not of that form (then it is a plain file name).
pub(crate) fn parse_pattern(value: &str) -> Option<Result<DataFiles, String>> {
    let mut it = value.split_whitespace();
    let fmt = it.next()?;
    let nums: Vec<&str> = it.collect();
    if !fmt.contains('%') || !(3..=4).contains(&nums.len()) {
        return None;
    }
    let ints: Option<Vec<i64>> = nums.iter().map(|s| s.parse().ok()).collect();
    let ints = ints?;
    let (min, max, step) = (ints[0], ints[1], ints[2]);
    Some((|| {
        if step == 0 {
            return Err("file number step must not be 0".to_string());
        }
        let span = max.checked_sub(min).ok_or("file number range overflows")?;
        if span != 0 && (span < 0) != (step < 0) {
            return Err(format!(
                "file number max {max} is not reached from min {min} by step {step}"
            ));
        }
        // checked: i64::MIN / -1 overflows.
        let count = span
            .checked_div(step)
            .ok_or("file number range overflows")? as u64
            + 1;
        if count > MAX_DATA_FILES {
            return Err(format!(
                "{count} data files is more than the {MAX_DATA_FILES} supported"
            ));
        }
        let names = (0..count as i64)
            .map(|k| format_number(fmt, min + k * step))
            .collect::<Result<Vec<_>, _>>()?;
        let subdim = match ints.get(3) {
            Some(&s) if s >= 1 => Some(s as usize),
            Some(s) => return Err(format!("data file dimension {s} must be at least 1")),
            None => None,
        };
        Ok(DataFiles::Many { names, subdim })
    })())
}

/// Expands the one integer conversion (`%d`, `%i`, `%u`, with optional `0`/`-`/`+`/space
/// flags and width) in a printf-style file name template.
fn format_number(fmt: &str, n: i64) -> Result<String, String> {
    let mut out = String::new();
    let mut chars = fmt.chars().peekable();
    let mut done = false;
    while let Some(c) = chars.next() {
        if c != '%' {
            out.push(c);
            continue;
        }
        if chars.peek() == Some(&'%') {
            chars.next();
            out.push('%');
            continue;
        }
        let (mut zero, mut left, mut plus, mut space) = (false, false, false, false);
        while let Some(&f) = chars.peek() {
            match f {
                '0' => zero = true,
                '-' => left = true,
                '+' => plus = true,
                ' ' => space = true,
                _ => break,
            }
            chars.next();
        }
        let mut width = 0usize;
        while let Some(d) = chars.peek().and_then(|c| c.to_digit(10)) {
            width = width.saturating_mul(10).saturating_add(d as usize).min(64);
            chars.next();
        }
        match chars.next() {
            Some('d' | 'i' | 'u') if !done => done = true,
            Some('d' | 'i' | 'u') => {
                return Err(format!(
                    "file name template {fmt:?} has more than one number"
                ))
            }
            other => {
                return Err(format!(
                    "file name template {fmt:?}: unsupported conversion %{}",
                    other.unwrap_or(' ')
                ))
            }
        }
        let sign = if n < 0 {
            "-"
        } else if plus {
            "+"
        } else if space {
            " "
        } else {
            ""
        };
        let digits = n.unsigned_abs().to_string();
        let len = sign.len() + digits.len();
        let pad = width.saturating_sub(len);
        if left {
            out.push_str(sign);
            out.push_str(&digits);
            out.extend(std::iter::repeat_n(' ', pad));
        } else if zero {
            out.push_str(sign);
            out.extend(std::iter::repeat_n('0', pad));
            out.push_str(&digits);
        } else {
            out.extend(std::iter::repeat_n(' ', pad));
            out.push_str(sign);
            out.push_str(&digits);
        }
    }
    if !done {
        return Err(format!("file name template {fmt:?} has no %d"));
    }
    Ok(out)
}

/// Checks that `count` files of `subdim`-dimensional slabs tile an array of `sizes` (N-D,
/// fastest first), as teem does. Returns a message on mismatch.
pub(crate) fn check_file_count(
    sizes: &[u64],
    count: usize,
    subdim: Option<usize>,
) -> Result<(), String> {
    let dim = sizes.len();
    let subdim = subdim.unwrap_or(dim.saturating_sub(1));
    if subdim == 0 || subdim > dim {
        return Err(format!("data file dimension {subdim} outside 1..={dim}"));
    }
    let count = count as u64;
    if subdim < dim {
        let expected = sizes[subdim..]
            .iter()
            .try_fold(1u64, |a, &s| a.checked_mul(s));
        if expected != Some(count) {
            return Err(format!(
                "expected {} data files of {subdim}-D slabs for sizes {sizes:?}, found {count}",
                expected.map_or("too many".to_string(), |e| e.to_string())
            ));
        }
    } else {
        let last = sizes[dim - 1];
        if count > last || last % count.max(1) != 0 {
            return Err(format!(
                "{count} data files do not evenly split the {last} slices of the slowest axis"
            ));
        }
    }
    Ok(())
}

/// The paths of a header's list of data files (`DataFiles::Many`), after checking that they
/// tile the array: its header `sizes` (N-D), or with `--dims` the flag's three `dims`, which
/// the files are then cut along (a slab dimension above 3 becomes 3). Returns a message on
/// mismatch.
pub(crate) fn many_files(
    header: &Path,
    names: &[String],
    subdim: Option<usize>,
    sizes: &[u64],
    dims_flag: Option<[u64; 3]>,
) -> Result<Vec<PathBuf>, String> {
    match dims_flag {
        Some(d) => check_file_count(&d, names.len(), subdim.map(|s| s.min(3)))?,
        None => check_file_count(sizes, names.len(), subdim)?,
    }
    Ok(names.iter().map(|n| resolve(header, n)).collect())
}

/// Resolves a data file name against the header's folder (absolute names stay).
pub(crate) fn resolve(header: &Path, name: &str) -> PathBuf {
    let p = Path::new(name);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        header.parent().unwrap_or(Path::new("")).join(p)
    }
}

/// Result of reducing N-D sizes to three axes.
pub(crate) struct Axes3 {
    pub dims: [u64; 3],
    /// Index of the original axis behind x, y, z (`None`: padded axis of size 1).
    pub from: [Option<usize>; 3],
}

/// Pads 1-D/2-D sizes with trailing size-1 axes, or drops size-1 axes of >3-D sizes
/// (non-spatial ones first, then the leading ones). Dropping a size-1 axis leaves the byte
/// layout unchanged, so only the description changes.
pub(crate) fn to_3d(path: &Path, sizes: &[u64], nonspatial: &[bool]) -> Result<Axes3, InputError> {
    to_3d_hint(path, sizes, nonspatial, true)
}

/// [`to_3d`]; `hint`: whether its error suggests `--time` (not when it was given).
fn to_3d_hint(
    path: &Path,
    sizes: &[u64],
    nonspatial: &[bool],
    hint: bool,
) -> Result<Axes3, InputError> {
    let bad = |reason: String| InputError::BadDims {
        path: path.to_path_buf(),
        dims: sizes.to_vec(),
        reason,
    };
    if sizes.is_empty() {
        return Err(bad("no axes".into()));
    }
    if sizes.contains(&0) {
        return Err(bad("every dimension must be at least 1".into()));
    }
    let mut keep: Vec<usize> = (0..sizes.len()).collect();
    while keep.len() > 3 {
        let pos = keep
            .iter()
            .position(|&a| sizes[a] == 1 && nonspatial.get(a).copied().unwrap_or(false))
            .or_else(|| keep.iter().position(|&a| sizes[a] == 1));
        match pos {
            Some(p) => {
                keep.remove(p);
            }
            None => {
                let last = sizes[sizes.len() - 1];
                let components = (0..sizes.len() - 1)
                    .any(|a| sizes[a] > 1 && nonspatial.get(a).copied().unwrap_or(false));
                let hint = if hint && last > 1 && !components {
                    format!(
                        "; if its last axis ({last} long) is time, pick a step with --time 0..{}",
                        last - 1
                    )
                } else {
                    String::new()
                };
                return Err(bad(format!(
                    "{}-D data is not a scalar 3-D volume (only size-1 axes can be dropped){hint}",
                    sizes.len()
                )));
            }
        }
    }
    let mut dims = [1u64; 3];
    let mut from = [None; 3];
    for (i, &a) in keep.iter().enumerate() {
        dims[i] = sizes[a];
        from[i] = Some(a);
    }
    Ok(Axes3 { dims, from })
}

/// The time step that `--time` chose of a header's series of volumes.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Step {
    /// Voxels of the stream before the step's.
    pub before: u64,
    /// Whether later steps follow it in the stream.
    pub later: bool,
}

/// [`to_3d`] of a header's axes with `--time`: `record` (when given) is an index along the
/// last (slowest) of four or more axes, a time series of volumes, whose other axes make the
/// volume. Returns the axes and the step.
pub(crate) fn series_to_3d(
    path: &Path,
    sizes: &[u64],
    nonspatial: &[bool],
    record: Option<u64>,
) -> Result<(Axes3, Option<Step>), InputError> {
    let Some(t) = record else {
        return Ok((to_3d(path, sizes, nonspatial)?, None));
    };
    let n = sizes.len();
    let steps = sizes[n.saturating_sub(1)..].first().copied().unwrap_or(0);
    if n < 4 || t >= steps {
        return Err(InputError::BadDims {
            path: path.to_path_buf(),
            dims: sizes.to_vec(),
            reason: if n < 4 {
                format!(
                    "--time needs a fourth axis after the volume's three (the last, slowest \
                     one), and this is {n}-D"
                )
            } else {
                format!(
                    "--time {t}: the last axis holds {steps} steps (--time 0..{})",
                    steps.saturating_sub(1)
                )
            },
        });
    }
    // A component axis (a NRRD `list` or `vector` kind, say) among the volume's axes would be
    // read as space: the last axis is the series only when the others are the volume's.
    let odd = (0..n - 1).find(|&a| sizes[a] > 1 && nonspatial.get(a).copied().unwrap_or(false));
    if let Some(a) = odd {
        return Err(InputError::BadDims {
            path: path.to_path_buf(),
            dims: sizes.to_vec(),
            reason: format!(
                "--time takes the last axis as time, but axis {a} ({} long) is not a space \
                 axis either: only scalar volumes can be ingested",
                sizes[a]
            ),
        });
    }
    let axes = to_3d_hint(
        path,
        &sizes[..n - 1],
        &nonspatial[..nonspatial.len().min(n - 1)],
        false,
    )?;
    let before = sizes[..n - 1]
        .iter()
        .try_fold(t, |a, &s| a.checked_mul(s))
        .ok_or_else(|| InputError::BadDims {
            path: path.to_path_buf(),
            dims: sizes.to_vec(),
            reason: "voxel count overflows 64 bits".into(),
        })?;
    let later = t + 1 < steps;
    Ok((axes, Some(Step { before, later })))
}

/// Moves a header's single data file past the voxels of the time steps ahead of the one
/// `--time` chose (for compressed data, in the decoded stream, as NRRD's `byte skip`).
pub(crate) fn skip_steps(
    path: &Path,
    encoding: Encoding,
    pieces: &mut [PieceSpec],
    step: Step,
    dtype: DType,
) -> Result<(), InputError> {
    let unsupported = |message: &str| InputError::Unsupported {
        path: path.to_path_buf(),
        message: message.into(),
    };
    if encoding == Encoding::Text {
        // Text's skip counts file bytes, and a step's values have no fixed length there.
        return Err(unsupported("--time with text (ASCII) data"));
    }
    let [piece] = pieces else {
        return Err(unsupported("--time with the data in several files"));
    };
    let bytes = step
        .before
        .checked_mul(dtype.size() as u64)
        .ok_or_else(|| unsupported("--time: the step's offset overflows 64 bits"))?;
    piece.skip = match piece.skip {
        Skip::Bytes(b) => Skip::Bytes(
            b.checked_add(bytes)
                .ok_or_else(|| unsupported("--time: the step's offset overflows 64 bits"))?,
        ),
        Skip::FromEnd => {
            return Err(unsupported(
                "--time with a byte skip of -1 (the data's start is counted from its end)",
            ))
        }
    };
    Ok(())
}

/// The three spatial axes' spacings from a header's per-axis values (`axes.from` picks them):
/// a sign is dropped (a flipped axis), NaN, the headers' "unknown", is 1 for that axis alone,
/// and zero or an infinity is an error, which `--spacing` avoids by replacing the header's.
pub(crate) fn spacing_3d(axes: &Axes3, per_axis: &[f64]) -> Result<[f64; 3], String> {
    let mut s = [1.0; 3];
    for (i, f) in axes.from.iter().enumerate() {
        let Some(a) = f else { continue };
        let Some(&v) = per_axis.get(*a) else { continue };
        if v.is_nan() {
            continue;
        }
        if v == 0.0 || v.is_infinite() {
            return Err(format!(
                "spacing {v} of axis {a} is not a positive finite number (--spacing X,Y,Z sets the spacing instead)"
            ));
        }
        s[i] = v.abs();
    }
    Ok(s)
}

/// Most header bytes we read: real headers are a few KiB; this bounds memory on garbage.
pub(crate) const HEADER_CAP: usize = 1 << 20;

/// `herr(line, message)`: the error of header line `line` of `path`.
pub(crate) fn header_error(path: &Path) -> impl Fn(usize, String) -> InputError + '_ {
    move |line, message| InputError::Header {
        path: path.to_path_buf(),
        line,
        message,
    }
}

/// Reads the first `HEADER_CAP + 1` bytes of a header file (the extra byte tells a header
/// that fills the cap from one that ends exactly there).
pub(crate) fn read_head(path: &Path) -> Result<Vec<u8>, InputError> {
    use std::io::Read;
    let f = File::open(path).map_err(|source| InputError::Io {
        path: path.to_path_buf(),
        action: "cannot open",
        source,
    })?;
    let mut head = Vec::new();
    f.take(HEADER_CAP as u64 + 1)
        .read_to_end(&mut head)
        .map_err(|source| InputError::Io {
            path: path.to_path_buf(),
            action: "cannot read",
            source,
        })?;
    Ok(head)
}

/// One header line.
pub(crate) struct Line<'a> {
    /// 1-based.
    pub no: usize,
    /// Without the line terminator and trailing whitespace.
    pub text: std::borrow::Cow<'a, str>,
    /// File offset just past this line's `\n`.
    pub end: u64,
}

/// Splits header bytes into lines. Stops at the cap: a line cut by it is not returned, so
/// callers that run out of lines with `head.len() > HEADER_CAP` know the header is too long.
pub(crate) fn lines(head: &[u8]) -> impl Iterator<Item = Line<'_>> {
    let limit = head.len().min(HEADER_CAP);
    let truncated = head.len() > HEADER_CAP;
    let mut pos = 0usize;
    let mut no = 0usize;
    std::iter::from_fn(move || {
        if pos >= limit {
            return None;
        }
        let rest = &head[pos..limit];
        let (raw, next) = match rest.iter().position(|&b| b == b'\n') {
            Some(i) => (&rest[..i], pos + i + 1),
            None if truncated => return None,
            None => (rest, limit),
        };
        pos = next;
        no += 1;
        let text = match String::from_utf8_lossy(raw) {
            std::borrow::Cow::Borrowed(s) => std::borrow::Cow::Borrowed(s.trim_end()),
            std::borrow::Cow::Owned(s) => std::borrow::Cow::Owned(s.trim_end().to_string()),
        };
        Some(Line {
            no,
            text,
            end: next as u64,
        })
    })
}
