//! Input readers: open a raw, NRRD, MetaImage, VTK (legacy or XML image data) or NetCDF volume and stream voxels
//! out of it.
//!
//! [`open`] reads the header (if any), applies command-line [`Overrides`], validates what can
//! be validated without decoding (dimensions, sizes of uncompressed data files, presence of
//! detached data files) and returns a [`VolumeSource`]. Nothing is read in full: uncompressed
//! data is read with positioned reads (`pread`), compressed and text data is decoded forward
//! with a bounded amount of buffering, so inputs far larger than RAM work.
//!
//! Formats, chosen by extension, then by content:
//! * `.nrrd` / `.nhdr`, or any file starting with `NRRD000`: attached or detached header;
//!   one data file, numbered files (`data file: slice.%03d 1 93 1 [subdim]`) or `LIST`;
//!   encodings raw, gzip, bzip2 and text (ascii); `line skip`, `byte skip` (including -1);
//! * `.mhd` / `.mha` MetaImage: `ElementDataFile` a file, `LOCAL`, `LIST` or a numbered
//!   pattern; `CompressedData` (zlib, or gzip by magic); `HeaderSize` (including -1);
//! * `.vtk`, or any file starting with `# vtk DataFile`: legacy VTK `STRUCTURED_POINTS`, the
//!   point data's first `SCALARS` array, `BINARY` (big-endian) or `ASCII`; with `--dims`,
//!   `--dtype` and `--header-bytes` all given, read as raw instead, as before this reader
//!   existed (little-endian unless `--endian big`, the byte order of VTK's binary data; ASCII
//!   data is then read as bytes);
//! * `.vti`, or any file starting with `<VTKFile` (after an XML declaration): VTK XML image
//!   data, the point data's `Scalars` array (else its first), appended raw (read in place),
//!   base64 or ASCII, uncompressed or zlib-compressed (`vti.rs`); `.pvti` (`<VTKFile
//!   type="PImageData">`): the pieces of a parallel image, each a `.vti`, read as one volume
//!   (`pvti.rs`);
//! * `.tif` / `.tiff` (and `.btf`, `.tf8`), or a file starting like a TIFF or BigTIFF, and
//!   folders of such files: TIFF stacks, every page (or every file of a folder, in natural
//!   order of the names) a z layer, with ImageJ and OME-TIFF metadata (`tiff.rs`);
//! * `.nc` / `.nc4` / `.cdf`, or a file with a NetCDF-3 or HDF5 signature: NetCDF, see
//!   [`netcdf`] (options in [`NetcdfOptions`], through [`open_netcdf`]);
//! * anything else is headerless raw, described entirely by [`Overrides`] (`--dims` and
//!   `--dtype` required, little-endian and no header unless the flags say otherwise).
//!
//! Conventions worth knowing:
//! * Length checks. Headerless raw files must be exactly header + voxels long: the length
//!   is the only check that the flags are right (so `ironProt.vtk` read as raw, with
//!   `--header-bytes 209`, is refused for its one stray newline at the end unless
//!   [`OpenOptions::allow_trailing_bytes`]). Header formats, like teem and MetaIO, ignore
//!   bytes after the voxels, unless `--dims` or `--dtype` replaced the header's, which makes
//!   the check exact again. Compressed and text
//!   streams must hold exactly skip + voxels decoded bytes; this is checked when the last
//!   voxel is read, since it cannot be known without decoding.
//! * NRRD `key:=value` lines are key/value pairs and never fields, as the spec says, even
//!   when the key spells a field name (pynrrd's `_gz_byteskip_minus_one` file writes
//!   `byte skip:= -1`; its stream is exactly the voxels either way). For gzip/bzip2 a real
//!   `byte skip` applies to the decoded stream, and -1 means "the last N decoded bytes"
//!   (pynrrd's reading), found by decoding once at open.
//! * Fewer than three axes are padded with size-1 axes; more than three are reduced by
//!   dropping size-1 axes (non-spatial ones first, then leading ones); otherwise an error,
//!   unless `--time` ([`Overrides::record`]) picks a step along the last of four or more.
//! * MetaImage `CompressedDataSize` is ignored: the zlib stream marks its own end, and
//!   writers get it wrong.

mod layout;
mod mask;
mod metaimage;
#[cfg(feature = "netcdf")]
pub mod netcdf;
/// NetCDF input in a build without libnetcdf: recognised, and refused with a clear message.
#[cfg(not(feature = "netcdf"))]
#[path = "netcdf_off.rs"]
pub mod netcdf;
mod netcdf_detect;
mod nrrd;
mod ome;
mod pvti;
mod raw;
mod stream;
#[cfg(test)]
mod tests;
mod tiff;
mod vti;
mod vtk;

use std::io;
use std::ops::Range;
use std::path::{Path, PathBuf};

pub use self::mask::{apply_mask, masked_dtype, MaskedSource};
pub use self::netcdf::{is_netcdf, open as open_netcdf, NetcdfOptions, Positive};
pub use volt_format::DType;

/// Byte order of multi-byte voxels in a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Endian {
    /// Least significant byte first.
    Little,
    /// Most significant byte first.
    Big,
}

impl Endian {
    /// The byte order of the machine we run on.
    pub const NATIVE: Endian = if cfg!(target_endian = "big") {
        Endian::Big
    } else {
        Endian::Little
    };

    /// `"little"` or `"big"`.
    pub const fn name(self) -> &'static str {
        match self {
            Endian::Little => "little",
            Endian::Big => "big",
        }
    }
}

/// What the file (plus command-line overrides) says about the volume.
#[derive(Clone, Debug)]
pub struct VolumeDesc {
    /// Voxel counts along x, y, z (x fastest in the file).
    pub dims: [u64; 3],
    /// Voxel type.
    pub dtype: DType,
    /// Byte order of the stored voxels (for text data: the order the decoder emits, irrelevant
    /// to callers because [`VolumeSource::read_box`] always returns native order).
    pub endian: Endian,
    /// Distance between voxel centres along x, y, z, if the file (or a flag) says.
    pub spacing: Option<[f64; 3]>,
    /// World position of voxel (0, 0, 0), if the file says.
    pub origin: Option<[f64; 3]>,
    /// `"raw"`, `"nrrd"` or `"metaimage"`.
    pub format: &'static str,
    /// The path as given to [`open`].
    pub source_name: String,
    /// Bytes of the data file(s) on disk (for attached headers, the whole file).
    pub source_size: u64,
    /// What the reader took from the header only in part, for the user: e.g. rotated axes of
    /// which only the lengths became the spacing. The tools print them as warnings.
    pub notes: Vec<String>,
}

impl VolumeDesc {
    /// Number of voxels. [`open`] has checked that this (times the voxel size) fits in `u64`.
    pub fn voxel_count(&self) -> u64 {
        self.dims[0]
            .saturating_mul(self.dims[1])
            .saturating_mul(self.dims[2])
    }
}

/// Command-line flags; each overrides the header field of the same meaning.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    /// `--dims X,Y,Z`: required for raw input.
    pub dims: Option<[u64; 3]>,
    /// `--dtype`: required for raw input.
    pub dtype: Option<DType>,
    /// `--endian`: raw input defaults to little.
    pub endian: Option<Endian>,
    /// `--header-bytes`: bytes before the voxels in each data file. For raw input the default
    /// is 0; for NRRD it replaces `byte skip`, for MetaImage `HeaderSize`.
    pub header_bytes: Option<u64>,
    /// `--spacing X,Y,Z`.
    pub spacing: Option<[f64; 3]>,
    /// `--time N`: of a raw file holding several volumes one after another (time steps, or
    /// direct-access Fortran records without record markers; each x fastest), the N-th, from
    /// 0; of a 4-D NRRD or MetaImage header, the index along its last (slowest) axis. NetCDF
    /// takes `--time` through `NetcdfOptions`.
    pub record: Option<u64>,
    /// `--channel N`: of a multi-channel ImageJ or OME-TIFF stack (channels in pages of their
    /// own), the N-th, from 0. Other formats refuse it.
    pub channel: Option<u64>,
    /// `--series N`: of an OME-TIFF whose OME-XML holds several images (positions, wells,
    /// tiles), the N-th, from 0. Other formats refuse it.
    pub series: Option<u64>,
}

/// Refuses the flags that describe the data (`--dims`, `--dtype`, `--endian`,
/// `--header-bytes`) for a format whose files describe their data themselves (`why` says so).
pub(crate) fn refuse_data_flags(path: &Path, ov: &Overrides, why: &str) -> Result<(), InputError> {
    let given: Vec<&str> = [
        (ov.dims.is_some(), "--dims"),
        (ov.dtype.is_some(), "--dtype"),
        (ov.endian.is_some(), "--endian"),
        (ov.header_bytes.is_some(), "--header-bytes"),
    ]
    .into_iter()
    .filter_map(|(on, flag)| on.then_some(flag))
    .collect();
    if given.is_empty() {
        return Ok(());
    }
    Err(InputError::Invalid {
        path: path.to_path_buf(),
        message: format!("{} do not apply to {why}", given.join(", ")),
    })
}

/// Options that are not header fields.
#[derive(Clone, Copy, Debug, Default)]
pub struct OpenOptions {
    /// Accept uncompressed data files that are longer than header + voxels, ignoring the extra
    /// bytes at the end. Off by default because a size mismatch usually means wrong dims or
    /// type, and reading such a file silently would produce garbage.
    pub allow_trailing_bytes: bool,
}

/// Why a volume could not be opened or read. Every message names the file and the problem.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// The file could not be opened, inspected or read.
    #[error("{}: {action}: {source}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What we were doing, e.g. "cannot open".
        action: &'static str,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// A header names a data file that cannot be opened.
    #[error("{}: data file {} cannot be opened: {source}", .header.display(), .data.display())]
    MissingDataFile {
        /// The header that names the data file.
        header: PathBuf,
        /// The data file, resolved against the header's folder.
        data: PathBuf,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// A header line is malformed or contradicts another line.
    #[error("{}: line {line}: {message}", .path.display())]
    Header {
        /// The header file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        message: String,
    },
    /// Something required is missing, or a value cannot be used.
    #[error("{}: {message}", .path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The voxel type is unknown or has no [`DType`].
    #[error("{}: unsupported type {name:?}{} (supported: {supported})", .path.display(), line_suffix(.line))]
    UnsupportedType {
        /// The file.
        path: PathBuf,
        /// The type as written.
        name: String,
        /// Header line, if the type came from a header.
        line: Option<usize>,
        /// The type names that would work.
        supported: &'static str,
    },
    /// A valid feature of the format that this reader does not implement.
    #[error("{}: unsupported: {message}", .path.display())]
    Unsupported {
        /// The file.
        path: PathBuf,
        /// What is not supported.
        message: String,
    },
    /// Dimensions are zero, overflow, or cannot be made 3-D.
    #[error("{}: bad dimensions {dims:?}: {reason}", .path.display())]
    BadDims {
        /// The file.
        path: PathBuf,
        /// The dimensions as given (all axes).
        dims: Vec<u64>,
        /// What is wrong with them.
        reason: String,
    },
    /// An uncompressed data file's length does not match header + voxels.
    #[error("{}: size mismatch: expected {expected} bytes ({detail}), found {found} bytes", .path.display())]
    SizeMismatch {
        /// The data file.
        path: PathBuf,
        /// Bytes the description implies.
        expected: u64,
        /// Bytes on disk.
        found: u64,
        /// How `expected` was computed.
        detail: String,
    },
    /// A positioned read hit end of file: the file shrank after it was validated.
    #[error("{}: unexpected end of file reading {len} bytes at offset {offset} (was the file truncated while streaming?)", .path.display())]
    Truncated {
        /// The data file.
        path: PathBuf,
        /// File offset of the failed read.
        offset: u64,
        /// Bytes requested.
        len: usize,
    },
    /// A compressed or text stream is corrupt.
    #[error("{}: {encoding} data is corrupt at decoded byte {offset}: {source}", .path.display())]
    Decode {
        /// The data file.
        path: PathBuf,
        /// `"gzip"`, `"bzip2"`, `"zlib"` or `"text"`.
        encoding: &'static str,
        /// Decoded bytes produced before the failure.
        offset: u64,
        /// The decoder's error.
        #[source]
        source: io::Error,
    },
    /// A compressed or text stream ended before the volume was complete.
    #[error("{}: {encoding} data ends after {found} decoded bytes, expected {expected}", .path.display())]
    StreamShort {
        /// The data file.
        path: PathBuf,
        /// Encoding name.
        encoding: &'static str,
        /// Decoded bytes needed (including any byte skip).
        expected: u64,
        /// Decoded bytes available.
        found: u64,
    },
    /// A compressed or text stream holds more data than the description implies.
    #[error("{}: {encoding} data holds more than the expected {expected} decoded bytes (wrong dims or type?)", .path.display())]
    StreamLong {
        /// The data file.
        path: PathBuf,
        /// Encoding name.
        encoding: &'static str,
        /// Decoded bytes expected (including any byte skip).
        expected: u64,
    },
    /// [`VolumeSource::read_box`] was called with a box outside the volume or a wrong buffer.
    #[error("{}: bad read_box request: {message}", .path.display())]
    BadBox {
        /// The volume.
        path: PathBuf,
        /// What is wrong with the request.
        message: String,
    },
}

fn line_suffix(line: &Option<usize>) -> String {
    match line {
        Some(l) => format!(" on line {l}"),
        None => String::new(),
    }
}

/// A volume that can be read box by box.
pub trait VolumeSource: Send {
    /// What the file says about the volume.
    fn desc(&self) -> &VolumeDesc;

    /// Reads z-layers `z.start..z.end`, rows `y`, columns `x` into `out` as NATIVE-endian
    /// values of `desc().dtype`, x fastest, then y, then z (`out.len() == nz*ny*nx*dtype.size()`).
    ///
    /// Any order of calls works. Uncompressed sources are random access. Compressed and text
    /// sources decode forward, so calls should go with z increasing; asking for an earlier z
    /// than the decoder has passed restarts it (the few most recently decoded layers are
    /// cached, so re-reading a recent layer with another x/y box is cheap). For those sources
    /// prefer full-row boxes (whole x and y): they decode straight into `out`.
    fn read_box(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [u8],
    ) -> Result<(), InputError>;

    /// Whether [`VolumeSource::read_box`] costs the same in any order (positioned reads of
    /// uncompressed data, computed voxels): then the planner may cut the volume into more
    /// columns than the budget forces, each of which reads its own z range again. False (the
    /// default) for sources that decode forward, where each column decodes the stream anew.
    fn random_access(&self) -> bool {
        false
    }

    /// Where the voxel-stream bytes `off..off + len` (x fastest, then y, then z) lie as they
    /// are, in native byte order, in one uncompressed data file: that file and the bytes'
    /// offset in it, so that a reader may map them instead of copying them. `None` (the
    /// default) for compressed, text or foreign-endian data and for bytes spanning files.
    fn in_place(&self, off: u64, len: u64) -> Option<(&Path, u64)> {
        let _ = (off, len);
        None
    }

    /// Axis descriptions (names, units, coordinate values, orientation choices) for
    /// `Metadata::axes`, from self-describing sources (NetCDF); `None` for the others.
    fn axes(&self) -> Option<&serde_json::Value> {
        None
    }
}

/// Opens a volume file; see the [module documentation](self) for the formats.
pub fn open(path: &Path, ov: &Overrides) -> Result<Box<dyn VolumeSource>, InputError> {
    open_with(path, ov, &OpenOptions::default())
}

/// [`open`] with extra options.
pub fn open_with(
    path: &Path,
    ov: &Overrides,
    opts: &OpenOptions,
) -> Result<Box<dyn VolumeSource>, InputError> {
    // Sizes are checked against the dims and inputs read in slabs from offsets, so only a
    // regular file will do; a directory or pipe would otherwise give a puzzling size mismatch.
    if let Ok(m) = std::fs::metadata(path) {
        // a folder of TIFF slices (tiff.rs says why any other folder is refused)
        if m.is_dir() {
            return tiff::open(path, ov);
        }
        if !m.is_file() {
            return Err(InputError::Invalid {
                path: path.to_path_buf(),
                message: "is not a regular file (a pipe, device or socket): the input is read \
                          by offset, so write it to a file first"
                    .into(),
            });
        }
    }
    let format = match detect(path) {
        // All three flags describe the data fully: read it as raw, past whatever header the
        // VTK reader would refuse (RECTILINEAR_GRID, FIELD data, CELL_DATA first).
        Format::Vtk if ov.dims.is_some() && ov.dtype.is_some() && ov.header_bytes.is_some() => {
            Format::Raw
        }
        f => f,
    };
    if ov.series.is_some() && format != Format::Tiff {
        return Err(InputError::Invalid {
            path: path.to_path_buf(),
            message: "--series applies to OME-TIFF files of several images only".into(),
        });
    }
    if ov.channel.is_some() && format != Format::Tiff {
        return Err(InputError::Invalid {
            path: path.to_path_buf(),
            message: "--channel applies to multi-channel TIFF stacks (ImageJ, OME-TIFF) only"
                .into(),
        });
    }
    let layout = match format {
        Format::Nrrd => nrrd::parse(path, ov)?,
        Format::MetaImage => metaimage::parse(path, ov)?,
        Format::Vtk => vtk::parse(path, ov)?,
        Format::Vti => match vti::parse_any(path, ov)? {
            vti::Parsed::Image(l, _) => l,
            vti::Parsed::Parallel(spec) => return pvti::open(path, spec, ov, opts),
        },
        Format::Raw => raw::parse(path, ov)?,
        Format::Tiff => return tiff::open(path, ov),
        Format::Netcdf => return netcdf::open(path, ov, &NetcdfOptions::default()),
    };
    layout::build(layout, opts)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Format {
    Raw,
    Nrrd,
    MetaImage,
    Vtk,
    Vti,
    Tiff,
    Netcdf,
}

/// Whether spatial axis k's direction (`vectors[k]`) points along +k alone: a grid that volt
/// shows as it is, with its voxels in file order (NRRD `space directions`, whose lengths are the
/// spacing; MetaImage direction cosines). Components below 1e-9 of the vector's length count as 0
/// (the round-off of computed cosines; a real tilt is far larger).
pub(crate) fn along_axes<V: AsRef<[f64]>>(vectors: &[V]) -> bool {
    vectors.iter().enumerate().all(|(k, v)| {
        let v = v.as_ref();
        let len = v.iter().map(|c| c * c).sum::<f64>().sqrt();
        v.iter().enumerate().all(|(j, &c)| {
            if j == k {
                c > 0.0
            } else {
                c.abs() <= 1e-9 * len
            }
        })
    })
}

fn detect(path: &Path) -> Format {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("nrrd" | "nhdr") => return Format::Nrrd,
        Some("mhd" | "mha") => return Format::MetaImage,
        Some("vtk") => return Format::Vtk,
        Some("vti" | "pvti") => return Format::Vti,
        Some(e) if tiff::has_extension(e) => return Format::Tiff,
        // an OME companion file (`x.companion.ome`): the metadata of a multi-file OME-TIFF
        Some("ome") => return Format::Tiff,
        _ => {}
    }
    if netcdf::is_netcdf(path) {
        return Format::Netcdf;
    }
    // NRRD files are often renamed; the magic is unambiguous. Failing to read the magic is not
    // an error here: the raw reader will report the file problem itself.
    let mut magic = Vec::with_capacity(512);
    if let Ok(f) = std::fs::File::open(path) {
        use std::io::Read;
        if f.take(512).read_to_end(&mut magic).is_ok() {
            if magic.starts_with(b"NRRD000") {
                return Format::Nrrd;
            }
            if vtk::has_magic(&magic) {
                return Format::Vtk;
            }
            if vti::has_magic(&magic) {
                return Format::Vti;
            }
            // (not for `.raw`: four voxels may spell a TIFF's first bytes)
            if tiff::has_magic(&magic) && ext.as_deref() != Some("raw") {
                return Format::Tiff;
            }
        }
    }
    Format::Raw
}

/// Checks a `read_box` request; returns `(nz, ny, nx)` as usize.
fn check_box(
    desc: &VolumeDesc,
    z: &Range<u64>,
    y: &Range<u64>,
    x: &Range<u64>,
    out_len: usize,
) -> Result<(usize, usize, usize), InputError> {
    let bad = |message: String| InputError::BadBox {
        path: PathBuf::from(&desc.source_name),
        message,
    };
    let d = desc.dims;
    for (name, r, n) in [("z", z, d[2]), ("y", y, d[1]), ("x", x, d[0])] {
        if r.start > r.end || r.end > n {
            return Err(bad(format!(
                "{name} range {}..{} outside 0..{n}",
                r.start, r.end
            )));
        }
    }
    // The ranges are inside dims, whose byte product fits u64 (checked at open), so these
    // products cannot overflow u64; they can still exceed usize on 32-bit targets.
    let len = (z.end - z.start) * (y.end - y.start) * (x.end - x.start) * desc.dtype.size() as u64;
    let to_usize = |v: u64| {
        usize::try_from(v).map_err(|_| bad(format!("box of {len} bytes does not fit in memory")))
    };
    if len != out_len as u64 {
        return Err(bad(format!(
            "out has {out_len} bytes, box {}..{} x {}..{} x {}..{} of {} needs {len}",
            x.start, x.end, y.start, y.end, z.start, z.end, desc.dtype
        )));
    }
    Ok((
        to_usize(z.end - z.start)?,
        to_usize(y.end - y.start)?,
        to_usize(x.end - x.start)?,
    ))
}

/// Converts voxels stored in `endian` to native order in place.
fn to_native(buf: &mut [u8], dtype: DType, endian: Endian) {
    if endian == Endian::NATIVE {
        return;
    }
    match dtype.size() {
        2 => buf.chunks_exact_mut(2).for_each(|c| c.swap(0, 1)),
        4 => buf.chunks_exact_mut(4).for_each(|c| c.reverse()),
        8 => buf.chunks_exact_mut(8).for_each(|c| c.reverse()),
        _ => {}
    }
}

/// Allocates a zeroed buffer, reporting failure instead of aborting: sizes come from headers.
fn alloc(path: &Path, len: usize, what: &str) -> Result<Vec<u8>, InputError> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| InputError::Invalid {
        path: path.to_path_buf(),
        message: format!("cannot allocate {len} bytes for {what}"),
    })?;
    v.resize(len, 0);
    Ok(v)
}
