//! TIFF stacks, the way microscopes, Fiji/ImageJ, tifffile and OME write them: every page of
//! a multi-page TIFF (classic or BigTIFF, either byte order) is one z layer; or a folder of
//! TIFF files, one slice (or a few pages) each, in natural order of their names (`slice_2`
//! before `slice_10`).
//!
//! Pages are single-sample greyscale (u8, u16, i16, u32, f32, f64), in strips or tiles,
//! uncompressed, LZW, Deflate, PackBits or zstd, with or without a predictor (horizontal
//! differencing, or the floating-point byte planes). Uncompressed pages are read in place
//! (positioned reads of the rows asked for; a stack whose pages lie one after another in one
//! file can be mapped as it is); compressed chunks are decoded row by row, so no page or strip
//! is ever held whole.
//!
//! Metadata:
//! * ImageJ (`ImageJ=` description): `images`, `slices`, `frames` (pick one with `--time`),
//!   `channels` (pick one with `--channel`), `spacing` (z) with `XResolution`/
//!   `YResolution` (pixels per unit, x and y). Stacks over 4 GiB, which ImageJ writes with
//!   only the first page's IFD and the data of all `images` one after another, are read so.
//! * OME-TIFF (OME-XML description, ome.rs): the first image's (or `--series`') `Pixels`
//!   element's `SizeZ`, `SizeC` (`--channel`), `SizeT` (`--time`), `DimensionOrder` and
//!   `PhysicalSizeX/Y/Z`; the planes in this file's IFDs from the first, or where its
//!   `TiffData` elements say: in this file and in the files they name (a multi-file OME-TIFF,
//!   opened by any of its files), with the XML in this file or in the file its `BinaryOnly`
//!   names (a companion `x.companion.ome`, which can be opened itself, or the set's master
//!   TIFF). This file is known by its own UUID whatever its name, and a `TiffData` without a
//!   UUID means the file that holds the XML. Only the planes read must be mapped, and the files
//!   of the others are not opened where their `TiffData` count them (one step of a long series
//!   opens one file). A plane mapped twice, a map past the sizes or a file's IFDs, another file
//!   named by its UUID alone, planes of another size or type than the XML's (`SizeX`, `SizeY`,
//!   `Type`), and OME-XML that is not well-formed are errors.
//! * Plain TIFF: no spacing (its resolution tags are print resolution, usually 72 dpi); pages
//!   flagged as reduced-resolution copies or masks (`NewSubfileType`) are skipped.
//!
//! Everything is checked before it is used: IFD chains that loop, tables and chunks outside
//! the file, pages of another shape or type than the first (named by number), and chunks that
//! decode to fewer bytes than their rows.

use std::collections::HashSet;
use std::fs::File;
use std::io::{self, BufRead, BufReader, Read};
use std::ops::Range;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rayon::prelude::*;

use super::raw::read_error;
use super::{
    check_box, layout, ome, to_native, DType, Endian, InputError, Overrides, VolumeDesc,
    VolumeSource,
};

/// Pages a volume may have (a z layer each), over all files of a series.
pub(crate) const MAX_PAGES: usize = 1 << 20;
/// Entries one IFD may have (real files have a few dozen).
const MAX_TAGS: u64 = 4096;
/// Strips or tiles one page may have; their table is read whole when the page is read.
const MAX_CHUNKS: u64 = 1 << 20;
/// Longest row of a chunk (one is buffered per decoding thread).
const MAX_CHUNK_ROW: u64 = 64 << 20;
/// Longest image description read (OME-XML of a large acquisition runs to a few MB).
const MAX_DESCRIPTION: u64 = 16 << 20;
/// Bytes read from a compressed chunk at a time.
const CHUNK_BUFFER: usize = 64 * 1024;
/// Chunks whose tables are kept between reads (16 bytes each), and the most that one read of a
/// box holds at once beyond one page's.
const TABLE_CACHE_ENTRIES: usize = 1 << 20;
/// Files one read of a box holds open at once (a folder's slices are a file each).
const OPEN_FILES: usize = 64;
/// Pages whose chunk tables are compared at open to find a stack laid out in one piece
/// (beyond that the stack is read page by page, which is as fast, only not mappable).
const CONTIGUITY_CHECK_PAGES: usize = 1 << 16;

/// File extensions read as TIFF.
pub(crate) fn has_extension(ext: &str) -> bool {
    matches!(ext, "tif" | "tiff" | "btf" | "tf8" | "tf2")
}

/// Whether `b` starts like a TIFF (classic `II*\0`/`MM\0*` or BigTIFF `II+\0`/`MM\0+`).
pub(crate) fn has_magic(b: &[u8]) -> bool {
    matches!(b.get(..4), Some(b"II*\0" | b"MM\0*" | b"II+\0" | b"MM\0+"))
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Compression {
    None,
    Lzw,
    Deflate,
    PackBits,
    Zstd,
}

impl Compression {
    fn name(self) -> &'static str {
        match self {
            Compression::None => "uncompressed",
            Compression::Lzw => "LZW",
            Compression::Deflate => "Deflate",
            Compression::PackBits => "PackBits",
            Compression::Zstd => "zstd",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Predictor {
    None,
    /// Each sample stored as the difference to its left neighbour (integers, wrapping).
    Horizontal,
    /// A row's values split into byte planes (most significant first), each differenced.
    Float,
}

/// One IFD entry as stored: the value field holds the value itself when it fits.
#[derive(Clone, Copy, Debug)]
struct Entry {
    tag: u16,
    kind: u16,
    count: u64,
    value: [u8; 8],
}

/// One TIFF file of the volume.
#[derive(Clone, Debug)]
struct TiffFile {
    path: PathBuf,
    size: u64,
    little: bool,
    big: bool,
}

/// Where a page's chunks lie.
#[derive(Clone, Copy, Debug)]
enum Table {
    /// As the IFD lists them (byte counts may be absent for uncompressed strips).
    Tags {
        offsets: Entry,
        counts: Option<Entry>,
    },
    /// One chunk of the whole page at this offset: a page of an ImageJ stack beyond 4 GiB,
    /// which lists only the first page.
    Contiguous(u64),
}

/// One z layer.
#[derive(Clone, Debug)]
struct Page {
    file: usize,
    /// Its place in its file (from 0) and its IFD's offset: named in errors.
    number: u64,
    ifd: u64,
    width: u64,
    height: u64,
    dtype: DType,
    compression: Compression,
    predictor: Predictor,
    /// Chunk width and height: strips are the page's width, `RowsPerStrip` high.
    chunk: [u64; 2],
    tiled: bool,
    table: Table,
}

impl Page {
    fn chunks_across(&self) -> u64 {
        self.width.div_ceil(self.chunk[0])
    }
    fn chunk_count(&self) -> u64 {
        self.chunks_across() * self.height.div_ceil(self.chunk[1])
    }
    /// Byte order of the samples once decoded: the floating-point predictor's byte planes are
    /// most significant first whatever the file's order.
    fn endian(&self, f: &TiffFile) -> Endian {
        if self.predictor == Predictor::Float || !f.little {
            Endian::Big
        } else {
            Endian::Little
        }
    }
}

/// What a description says about the pages.
#[derive(Clone, Debug, Default)]
struct Meta {
    /// `"ImageJ"` or `"OME-TIFF"`, if either.
    kind: Option<&'static str>,
    /// Planes the description counts, and how page numbers step along z, channel and time.
    images: Option<u64>,
    sizes: [u64; 3],
    strides: [u64; 3],
    spacing: Option<[f64; 3]>,
    notes: Vec<String>,
    /// OME-XML's plane map and companion file, for OME-TIFF.
    ome: Option<ome::Ome>,
}

/// Reads one file's header and IFD chain.
struct Scan<'a> {
    f: &'a File,
    info: &'a TiffFile,
}

impl Scan<'_> {
    fn bad(&self, message: String) -> InputError {
        InputError::Invalid {
            path: self.info.path.clone(),
            message,
        }
    }

    fn read(&self, off: u64, buf: &mut [u8]) -> Result<(), InputError> {
        let end = off.checked_add(buf.len() as u64);
        if end.is_none_or(|e| e > self.info.size) {
            return Err(self.bad(format!(
                "{} bytes at offset {off} lie past the end of the file ({} bytes): truncated?",
                buf.len(),
                self.info.size
            )));
        }
        self.f
            .read_exact_at(buf, off)
            .map_err(|e| read_error(&self.info.path, off, buf.len(), e))
    }

    fn u16(&self, b: &[u8]) -> u16 {
        let a = [b[0], b[1]];
        if self.info.little {
            u16::from_le_bytes(a)
        } else {
            u16::from_be_bytes(a)
        }
    }
    fn u32(&self, b: &[u8]) -> u32 {
        let a = [b[0], b[1], b[2], b[3]];
        if self.info.little {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        }
    }
    fn u64(&self, b: &[u8]) -> u64 {
        let a: [u8; 8] = b[..8].try_into().unwrap_or([0; 8]);
        if self.info.little {
            u64::from_le_bytes(a)
        } else {
            u64::from_be_bytes(a)
        }
    }
    fn offset_size(&self) -> usize {
        if self.info.big {
            8
        } else {
            4
        }
    }
    fn offset(&self, b: &[u8]) -> u64 {
        if self.info.big {
            self.u64(b)
        } else {
            u64::from(self.u32(b))
        }
    }

    /// Reads the header into `info` (byte order, BigTIFF); returns the first IFD's offset.
    fn header(f: &File, info: &mut TiffFile) -> Result<u64, InputError> {
        let mut b = [0u8; 16];
        let n = info.size.min(16) as usize;
        f.read_exact_at(&mut b[..n], 0)
            .map_err(|e| read_error(&info.path, 0, n, e))?;
        let bad = |path: &Path, message: String| InputError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        info.little = match &b[..2] {
            b"II" => true,
            b"MM" => false,
            _ => {
                return Err(bad(
                    &info.path,
                    "not a TIFF file (it does not start with II or MM)".into(),
                ))
            }
        };
        let s = Scan { f, info: &*info };
        let (version, v4, v6) = (s.u16(&b[2..4]), s.u16(&b[4..6]), s.u16(&b[6..8]));
        let (first32, first64) = (u64::from(s.u32(&b[4..8])), s.u64(&b[8..16]));
        match (version, n) {
            (42, 8..) => Ok(first32),
            (43, 16) if v4 == 8 && v6 == 0 => {
                info.big = true;
                Ok(first64)
            }
            (43, 16) => Err(bad(
                &info.path,
                format!("a BigTIFF header with offset size {v4} and {v6} (8 and 0 expected)"),
            )),
            (42 | 43, _) => Err(bad(
                &info.path,
                format!("TIFF header cut short ({} bytes)", info.size),
            )),
            (m, _) => Err(bad(
                &info.path,
                format!("not a TIFF file (version {m}; 42 is TIFF, 43 BigTIFF)"),
            )),
        }
    }

    /// The entries of the IFD at `at` and the offset of the next (0: none).
    fn ifd(&self, at: u64) -> Result<(Vec<Entry>, u64), InputError> {
        let (count_len, entry_len) = if self.info.big { (8, 20) } else { (2, 12) };
        let mut c = [0u8; 8];
        self.read(at, &mut c[..count_len])?;
        let n = if self.info.big {
            self.u64(&c)
        } else {
            u64::from(self.u16(&c))
        };
        if n > MAX_TAGS {
            return Err(self.bad(format!(
                "the IFD at byte {at} has {n} entries (more than {MAX_TAGS}: not an IFD)"
            )));
        }
        let len = n as usize * entry_len + self.offset_size();
        let mut b = vec![0u8; len];
        self.read(at + count_len as u64, &mut b)?;
        let mut entries = Vec::with_capacity(n as usize);
        for e in b[..n as usize * entry_len].chunks_exact(entry_len) {
            let (count, value) = if self.info.big {
                (self.u64(&e[4..12]), &e[12..20])
            } else {
                (u64::from(self.u32(&e[4..8])), &e[8..12])
            };
            let mut v = [0u8; 8];
            v[..value.len()].copy_from_slice(value);
            entries.push(Entry {
                tag: self.u16(&e[0..2]),
                kind: self.u16(&e[2..4]),
                count,
                value: v,
            });
        }
        Ok((entries, self.offset(&b[n as usize * entry_len..])))
    }

    /// The bytes of an entry's values (in the value field when they fit, else at its offset),
    /// at most `cap` of them.
    fn bytes(&self, e: &Entry, cap: u64) -> Result<Vec<u8>, InputError> {
        let size = type_size(e.kind)
            .ok_or_else(|| self.bad(format!("tag {} has unknown field type {}", e.tag, e.kind)))?;
        let len = e
            .count
            .checked_mul(size)
            .filter(|&l| l <= cap)
            .ok_or_else(|| {
                self.bad(format!(
                    "tag {} has {} values: more than this reader reads",
                    e.tag, e.count
                ))
            })?;
        if len <= self.offset_size() as u64 {
            return Ok(e.value[..len as usize].to_vec());
        }
        let mut b = vec![0u8; len as usize];
        self.read(self.offset(&e.value), &mut b)?;
        Ok(b)
    }

    /// An entry's values as unsigned integers (BYTE, SHORT, LONG, LONG8 and the IFD types).
    fn ints(&self, e: &Entry, cap: u64) -> Result<Vec<u64>, InputError> {
        let size = match e.kind {
            1 | 7 => 1,
            3 => 2,
            4 | 13 => 4,
            16 | 18 => 8,
            k => {
                return Err(self.bad(format!(
                    "tag {} has field type {k}, not an unsigned integer",
                    e.tag
                )))
            }
        };
        let b = self.bytes(e, cap.saturating_mul(size))?;
        Ok(b.chunks_exact(size as usize)
            .map(|c| match size {
                1 => u64::from(c[0]),
                2 => u64::from(self.u16(c)),
                4 => u64::from(self.u32(c)),
                _ => self.u64(c),
            })
            .collect())
    }

    /// A single integer (every value of a per-sample tag must agree).
    fn int(&self, e: &Entry) -> Result<u64, InputError> {
        let v = self.ints(e, 64)?;
        match v.split_first() {
            Some((&a, rest)) if rest.iter().all(|&b| b == a) => Ok(a),
            Some(_) => Err(self.bad(format!("tag {} differs between samples: {v:?}", e.tag))),
            None => Err(self.bad(format!("tag {} has no value", e.tag))),
        }
    }

    /// A RATIONAL (or FLOAT/DOUBLE) as f64.
    fn real(&self, e: &Entry) -> Result<f64, InputError> {
        let b = self.bytes(e, 64)?;
        Ok(match (e.kind, b.len()) {
            (5, 8..) => {
                let (n, d) = (self.u32(&b[0..4]), self.u32(&b[4..8]));
                f64::from(n) / f64::from(d)
            }
            (11, 4..) => f64::from(f32::from_bits(self.u32(&b))),
            (12, 8..) => f64::from_bits(self.u64(&b)),
            _ => f64::NAN,
        })
    }

    fn text(&self, e: &Entry) -> Result<String, InputError> {
        let b = self.bytes(e, MAX_DESCRIPTION)?;
        let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
        Ok(String::from_utf8_lossy(&b[..end]).into_owned())
    }
}

fn type_size(kind: u16) -> Option<u64> {
    Some(match kind {
        1 | 2 | 6 | 7 => 1,
        3 | 8 => 2,
        4 | 9 | 11 | 13 => 4,
        5 | 10 | 12 | 16 | 17 | 18 => 8,
        _ => return None,
    })
}

const NEW_SUBFILE_TYPE: u16 = 254;
const WIDTH: u16 = 256;
const HEIGHT: u16 = 257;
const BITS: u16 = 258;
const COMPRESSION: u16 = 259;
const PHOTOMETRIC: u16 = 262;
const DESCRIPTION: u16 = 270;
const STRIP_OFFSETS: u16 = 273;
const SAMPLES: u16 = 277;
const ROWS_PER_STRIP: u16 = 278;
const STRIP_COUNTS: u16 = 279;
const X_RESOLUTION: u16 = 282;
const Y_RESOLUTION: u16 = 283;
const PREDICTOR: u16 = 317;
const TILE_WIDTH: u16 = 322;
const TILE_HEIGHT: u16 = 323;
const TILE_OFFSETS: u16 = 324;
const TILE_COUNTS: u16 = 325;
const SAMPLE_FORMAT: u16 = 339;

/// What one IFD describes, or why it is skipped.
enum Described {
    Page(Page),
    /// A reduced-resolution copy or a mask.
    Skipped,
}

/// A file's pages and the first page's description and resolution.
struct Scanned {
    pages: Vec<Page>,
    notes: Vec<String>,
    skipped: u64,
    description: Option<String>,
    resolution: [Option<f64>; 2],
}

/// Scans a file's IFD chain into pages (`index`: the file's number in its volume; `budget`:
/// pages it may have), with its first page's description and resolution where `metadata` asks
/// for them (not for the files an OME-XML names, whose own XML is not used).
fn scan_file(
    info: &mut TiffFile,
    index: usize,
    budget: usize,
    metadata: bool,
) -> Result<Scanned, InputError> {
    let f = open_path(&info.path)?;
    let first = Scan::header(&f, info)?;
    let s = Scan {
        f: &f,
        info: &*info,
    };
    let mut out = Scanned {
        pages: Vec::new(),
        notes: Vec::new(),
        skipped: 0,
        description: None,
        resolution: [None; 2],
    };
    let mut seen = HashSet::new();
    let (mut at, mut number, mut entry_bytes) = (first, 0u64, 0u64);
    while at != 0 {
        if !seen.insert(at) {
            return Err(s.bad(format!(
                "the IFD chain loops back to byte {at} after {number} pages"
            )));
        }
        // (every IFD counts, skipped ones too: each costs a read and a place in `seen`)
        if out.pages.len() >= budget || number >= MAX_PAGES as u64 {
            return Err(s.bad(format!(
                "more than {MAX_PAGES} pages (in all, with the files before it): more than \
                 this reader takes as z layers"
            )));
        }
        let (entries, next) = s.ifd(at)?;
        // IFDs that overlap could make a small file cost a chain of 2^20 IFDs of 4096
        // entries each: entries read beyond the file's size (plus slack) are refused
        entry_bytes += entries.len() as u64 * if info.big { 20 } else { 12 };
        if entry_bytes > info.size + (1 << 20) {
            return Err(s.bad(format!(
                "its IFDs hold more entries than the file has bytes for ({number} IFDs): \
                 they overlap"
            )));
        }
        let get = |tag| entries.iter().find(|e| e.tag == tag);
        if number == 0 && metadata {
            match get(DESCRIPTION) {
                // (type sizes of ASCII and UNDEFINED are 1: the count is the length)
                Some(e) if e.count > MAX_DESCRIPTION => out.notes.push(format!(
                    "its image description ({} bytes) is longer than the {} MiB read: \
                     ImageJ/OME metadata not used",
                    e.count,
                    MAX_DESCRIPTION >> 20
                )),
                // Metadata, not data: a description or resolution that cannot be read costs
                // the spacing and time steps, with a note, not the volume.
                Some(e) => match s.text(e) {
                    Ok(d) => out.description = Some(d),
                    Err(err) => out.notes.push(format!(
                        "its image description cannot be read ({err}): ImageJ/OME metadata not used"
                    )),
                },
                None => {}
            }
            for (k, tag) in [X_RESOLUTION, Y_RESOLUTION].into_iter().enumerate() {
                if let Some(e) = get(tag) {
                    match s.real(e) {
                        Ok(r) => out.resolution[k] = Some(r).filter(|r| r.is_finite() && *r > 0.0),
                        Err(err) => out.notes.push(format!(
                            "its {} cannot be read ({err}): not used",
                            ["XResolution", "YResolution"][k]
                        )),
                    }
                }
            }
        }
        let page = describe(&s, &entries, index, number, at).map_err(|e| match e {
            InputError::Invalid { path, message } => InputError::Invalid {
                path,
                message: format!("page {number} (IFD at byte {at}): {message}"),
            },
            InputError::Unsupported { path, message } => InputError::Unsupported {
                path,
                message: format!("page {number}: {message}"),
            },
            e => e,
        })?;
        match page {
            Described::Page(p) => out.pages.push(p),
            Described::Skipped => out.skipped += 1,
        }
        at = next;
        number += 1;
    }
    if out.pages.is_empty() {
        return Err(s.bad(if number == 0 {
            "the TIFF file has no pages".into()
        } else {
            format!("none of its {number} pages is a full-resolution image")
        }));
    }
    Ok(out)
}

fn describe(
    s: &Scan<'_>,
    entries: &[Entry],
    file: usize,
    number: u64,
    ifd: u64,
) -> Result<Described, InputError> {
    let get = |tag| entries.iter().find(|e| e.tag == tag);
    let int_or = |tag, default| get(tag).map_or(Ok(default), |e| s.int(e));
    let need = |tag, name: &str| get(tag).ok_or_else(|| s.bad(format!("no {name} tag")));
    // bit 0: a reduced-resolution copy (a thumbnail or a pyramid level); bit 2: a mask
    if int_or(NEW_SUBFILE_TYPE, 0)? & 0b101 != 0 {
        return Ok(Described::Skipped);
    }
    let unsupported = |m: String| InputError::Unsupported {
        path: s.info.path.clone(),
        message: m,
    };
    let width = s.int(need(WIDTH, "ImageWidth")?)?;
    let height = s.int(need(HEIGHT, "ImageLength")?)?;
    if width == 0 || height == 0 || width > u64::from(u32::MAX) || height > u64::from(u32::MAX) {
        return Err(s.bad(format!("page size {width}×{height}")));
    }
    // (8 bytes a sample at most: every product of a page's sizes below fits u64)
    if width
        .checked_mul(height)
        .and_then(|v| v.checked_mul(8))
        .is_none()
    {
        return Err(s.bad(format!(
            "a page of {width}×{height} samples does not fit 64 bits"
        )));
    }
    let samples = int_or(SAMPLES, 1)?;
    match int_or(PHOTOMETRIC, 1)? {
        0 | 1 => {}
        3 => {
            return Err(unsupported(
                "a palette (indexed colour) image: volt reads one measured value per voxel".into(),
            ))
        }
        4 => return Ok(Described::Skipped),
        2 if samples >= 3 => {}
        p => {
            return Err(unsupported(format!(
            "photometric interpretation {p} (colour): volt reads greyscale (one value per voxel)"
        )))
        }
    }
    if samples != 1 {
        return Err(unsupported(format!(
            "{samples} samples per pixel (RGB or channels interleaved): volt reads one value per \
             voxel; split the channels first (Fiji: Image › Color › Split Channels)"
        )));
    }
    let bits = int_or(BITS, 1)?;
    // 4 ("undefined") is read as unsigned, as libtiff does
    let format = match int_or(SAMPLE_FORMAT, 1)? {
        4 => 1,
        f => f,
    };
    let dtype = match (bits, format) {
        (8, 1) => DType::U8,
        (16, 1) => DType::U16,
        (16, 2) => DType::I16,
        (32, 1) => DType::U32,
        (32, 3) => DType::F32,
        (64, 3) => DType::F64,
        _ => {
            let kind = match format {
                1 => "uint",
                2 => "int",
                3 => "float",
                _ => "sample format ",
            };
            return Err(InputError::UnsupportedType {
                path: s.info.path.clone(),
                name: if matches!(format, 1..=3) {
                    format!("{kind}{bits} (page {number})")
                } else {
                    format!("{bits}-bit samples of sample format {format} (page {number})")
                },
                line: None,
                supported: "uint8, uint16, int16, uint32, float32, float64",
            });
        }
    };
    let compression = match int_or(COMPRESSION, 1)? {
        1 => Compression::None,
        5 => Compression::Lzw,
        8 | 32946 => Compression::Deflate,
        32773 => Compression::PackBits,
        50000 => Compression::Zstd,
        c => {
            let name = match c {
                2 => " (CCITT RLE)",
                3 => " (CCITT Group 3)",
                4 => " (CCITT Group 4)",
                6 => " (old-style JPEG)",
                7 => " (JPEG)",
                33003 | 33005 | 34712 => " (JPEG 2000)",
                34887 => " (LERC)",
                34925 => " (LZMA)",
                50001 => " (WebP)",
                50002 => " (JPEG XL)",
                _ => "",
            };
            return Err(unsupported(format!(
                "compression {c}{name}; volt reads uncompressed, LZW, Deflate, PackBits and zstd \
                 TIFF (tifffile or ImageMagick can convert)"
            )));
        }
    };
    // libtiff applies the predictor inside the LZW, Deflate and zstd codecs only: it means
    // nothing to uncompressed or PackBits data
    let coded = matches!(
        compression,
        Compression::Lzw | Compression::Deflate | Compression::Zstd
    );
    let predictor = match int_or(PREDICTOR, 1)? {
        _ if !coded => Predictor::None,
        1 => Predictor::None,
        // (on floats: differences of their bit patterns, as libtiff does)
        2 => Predictor::Horizontal,
        3 if format == 3 => Predictor::Float,
        p => return Err(s.bad(format!("predictor {p} does not apply to {dtype} samples"))),
    };
    let tiled = get(TILE_WIDTH).is_some() || get(TILE_OFFSETS).is_some();
    let (chunk, offsets, counts) = if tiled {
        let tw = s.int(need(TILE_WIDTH, "TileWidth")?)?;
        let th = s.int(need(TILE_HEIGHT, "TileLength")?)?;
        if tw == 0 || th == 0 || tw > 1 << 20 || th > 1 << 20 {
            return Err(s.bad(format!("tile size {tw}×{th}")));
        }
        (
            [tw, th],
            need(TILE_OFFSETS, "TileOffsets")?,
            get(TILE_COUNTS),
        )
    } else {
        let rows = int_or(ROWS_PER_STRIP, u64::from(u32::MAX))?;
        if rows == 0 {
            return Err(s.bad("RowsPerStrip is 0".into()));
        }
        (
            [width, rows.min(height)],
            need(STRIP_OFFSETS, "StripOffsets")?,
            get(STRIP_COUNTS),
        )
    };
    let page = Page {
        file,
        number,
        ifd,
        width,
        height,
        dtype,
        compression,
        predictor,
        chunk,
        tiled,
        table: Table::Tags {
            offsets: *offsets,
            counts: counts.copied(),
        },
    };
    let n = page.chunk_count();
    let what = if tiled { "tiles" } else { "strips" };
    let row = chunk[0].saturating_mul(dtype.size() as u64);
    if row > MAX_CHUNK_ROW && compression != Compression::None {
        return Err(s.bad(format!(
            "a chunk row of {row} bytes: more than the {} MiB this reader buffers",
            MAX_CHUNK_ROW >> 20
        )));
    }
    if n > MAX_CHUNKS {
        return Err(s.bad(format!(
            "{n} {what}: more than the {MAX_CHUNKS} this reader takes"
        )));
    }
    for e in std::iter::once(offsets).chain(counts) {
        if e.count != n {
            return Err(s.bad(format!(
                "tag {} lists {} {what}; a {width}×{height} page in {}×{} chunks has {n}",
                e.tag, e.count, chunk[0], chunk[1]
            )));
        }
    }
    if counts.is_none() && compression != Compression::None {
        return Err(s.bad(format!(
            "no byte counts for its {} {what}",
            compression.name()
        )));
    }
    Ok(Described::Page(page))
}

/// Where the uncompressed chunks of `page` (strips the page's width) end if they lie one after
/// another from `start`, each holding its rows: the page is then one block of the file.
fn block_end(page: &Page, (offsets, counts): &ChunkTable, start: u64) -> Option<u64> {
    let row = page.width * page.dtype.size() as u64;
    let mut at = Some(start);
    for (k, (&o, &c)) in offsets.iter().zip(counts).enumerate() {
        let rows = page.chunk[1].min(page.height - k as u64 * page.chunk[1]);
        if at != Some(o) || c < rows * row {
            return None;
        }
        at = o.checked_add(rows * row);
    }
    at
}

/// The chunk table of `page`: offsets and byte counts.
fn load_table(s: &Scan<'_>, page: &Page) -> Result<ChunkTable, InputError> {
    let row = page.chunk[0] * page.dtype.size() as u64;
    let full = row * page.chunk[1];
    match page.table {
        Table::Contiguous(at) => Ok((vec![at], vec![full])),
        Table::Tags { offsets, counts } => {
            let o = s.ints(&offsets, MAX_CHUNKS)?;
            let c = match counts {
                Some(c) => s.ints(&c, MAX_CHUNKS)?,
                // uncompressed chunks without byte counts: each holds its rows (tiles are
                // padded to their full size)
                None if page.tiled => vec![full; o.len()],
                None => (0..o.len() as u64)
                    .map(|k| row * page.chunk[1].min(page.height.saturating_sub(k * page.chunk[1])))
                    .collect(),
            };
            Ok((o, c))
        }
    }
}

/// Natural order of names: runs of digits compare by value (`slice_2` before `slice_10`).
fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    fn runs(s: &str) -> Vec<(bool, &str)> {
        let mut out = Vec::new();
        let mut start = 0;
        let bytes = s.as_bytes();
        for i in 1..=bytes.len() {
            if i == bytes.len() || bytes[i].is_ascii_digit() != bytes[start].is_ascii_digit() {
                out.push((bytes[start].is_ascii_digit(), &s[start..i]));
                start = i;
            }
        }
        out
    }
    let (ra, rb) = (runs(a), runs(b));
    for ((da, sa), (db, sb)) in ra.iter().zip(rb.iter()) {
        let o = if *da && *db {
            let (ta, tb) = (sa.trim_start_matches('0'), sb.trim_start_matches('0'));
            ta.len()
                .cmp(&tb.len())
                .then(ta.cmp(tb))
                .then(sa.len().cmp(&sb.len()))
        } else {
            sa.cmp(sb)
        };
        if o.is_ne() {
            return o;
        }
    }
    ra.len().cmp(&rb.len()).then(a.cmp(b))
}

/// The `key=value` lines of an ImageJ description.
fn imagej_value<'a>(d: &'a str, key: &str) -> Option<&'a str> {
    d.lines()
        .filter_map(|l| l.split_once('='))
        .find(|(k, _)| k.trim() == key)
        .map(|(_, v)| v.trim())
}

/// A finite positive number, if `v` is one (spacings).
pub(super) fn positive(v: Option<&str>) -> Option<f64> {
    v.and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|v| v.is_finite() && *v > 0.0)
}

fn count(v: Option<&str>) -> Result<Option<u64>, String> {
    v.map(|s| {
        s.trim()
            .parse::<u64>()
            .ok()
            .filter(|&n| n >= 1)
            .ok_or_else(|| format!("{s:?} is not a positive count"))
    })
    .transpose()
}

/// What the first page's description says (z, channel, time planes and spacing).
fn meta(
    description: Option<&str>,
    resolution: [Option<f64>; 2],
    series: Option<u64>,
) -> Result<Meta, String> {
    let mut m = Meta::default();
    let Some(d) = description else {
        return Ok(m);
    };
    if d.starts_with("ImageJ=") {
        m.kind = Some("ImageJ");
        let key = |k| count(imagej_value(d, k)).map_err(|e| format!("ImageJ {k}={e}"));
        let (c, t) = (key("channels")?.unwrap_or(1), key("frames")?.unwrap_or(1));
        let images = key("images")?;
        let z = match key("slices")? {
            Some(z) => z,
            None => images.map_or(1, |n| (n / c.saturating_mul(t)).max(1)),
        };
        m.images = images;
        // ImageJ's hyperstack order: channel fastest, then z, then time
        m.sizes = [z, c, t];
        m.strides = [c, 1, c.saturating_mul(z)];
        // Uncalibrated stacks carry a resolution of 1 (pixels per pixel) and no spacing.
        let sz = positive(imagej_value(d, "spacing"));
        let res = resolution.map(|r| r.filter(|&r| r != 1.0));
        if res.iter().any(Option::is_some) || sz.is_some() {
            let sx = resolution[0].map_or(1.0, |r| 1.0 / r);
            let sy = resolution[1].map_or(sx, |r| 1.0 / r);
            m.spacing = Some([sx, sy, sz.unwrap_or(1.0)]);
            if sz.is_none() {
                m.notes.push(
                    "the ImageJ description gives no z spacing (spacing=): taken as 1; pass \
                     --spacing"
                        .into(),
                );
            }
        }
    } else if ome::is_ome(d) {
        return ome::parse(d, series).map(ome_meta);
    }
    Ok(m)
}

/// What OME-XML says, as a description's [`Meta`]; plain (no kind) without a `Pixels` element
/// unless the metadata is in a companion file (`BinaryOnly`).
fn ome_meta(o: ome::Ome) -> Meta {
    if !o.has_pixels && o.binary_only.is_none() {
        return Meta {
            notes: o.notes,
            ..Meta::default()
        };
    }
    Meta {
        kind: Some("OME-TIFF"),
        images: Some(o.planes()),
        sizes: o.sizes,
        strides: o.strides,
        spacing: o.spacing,
        notes: o.notes.clone(),
        ome: Some(o),
    }
}

/// Opens a TIFF file (every page a z layer) or, for a folder, its `.tif`/`.tiff` files in
/// natural order of their names.
pub(crate) fn open(path: &Path, ov: &Overrides) -> Result<Box<dyn VolumeSource>, InputError> {
    let refuse = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    let folder = path.is_dir();
    if !folder && is_companion(path) {
        super::refuse_data_flags(path, ov, "OME companion file: its XML describes the data")?;
        return open_companion(path, ov);
    }
    if folder && (ov.record.is_some() || ov.channel.is_some() || ov.series.is_some()) {
        return Err(refuse(
            "--time, --channel and --series do not apply to a folder of slices".into(),
        ));
    }
    let mut names = Vec::new();
    let mut ignored = 0usize;
    if folder {
        let list = std::fs::read_dir(path).map_err(|source| InputError::Io {
            path: path.to_path_buf(),
            action: "cannot list",
            source,
        })?;
        for e in list {
            let e = e.map_err(|source| InputError::Io {
                path: path.to_path_buf(),
                action: "cannot list",
                source,
            })?;
            let p = e.path();
            let tiff = p
                .extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| has_extension(&x.to_ascii_lowercase()));
            // hidden files (macOS `._slice.tif` resource forks) are not slices
            let hidden = e.file_name().to_string_lossy().starts_with('.');
            if tiff && !hidden && p.is_file() {
                names.push(p);
            } else {
                ignored += 1;
            }
        }
        if names.is_empty() {
            return Err(refuse(
                "is a directory, not a volume file (a directory is read as a TIFF series, one \
                 file per slice, only if it holds .tif/.tiff files)"
                    .into(),
            ));
        }
        if names.len() > MAX_PAGES {
            return Err(refuse(format!(
                "{} TIFF files: more than {MAX_PAGES} slices",
                names.len()
            )));
        }
        names.sort_by(|a, b| {
            natural_cmp(
                &a.file_name().unwrap_or_default().to_string_lossy(),
                &b.file_name().unwrap_or_default().to_string_lossy(),
            )
        });
    } else {
        names.push(path.to_path_buf());
    }
    super::refuse_data_flags(path, ov, "TIFF input: its tags describe the data")?;
    let mut files = Vec::with_capacity(names.len());
    // the files an OME-XML names besides the one given, after it
    let mut named = Vec::new();
    let mut pages = Vec::new();
    let mut notes = Vec::new();
    let mut first_meta = None;
    let mut skipped = 0;
    for (i, name) in names.into_iter().enumerate() {
        let size = std::fs::metadata(&name)
            .map_err(|source| InputError::Io {
                path: name.clone(),
                action: "cannot open",
                source,
            })?
            .len();
        let mut info = TiffFile {
            path: name,
            size,
            little: true,
            big: false,
        };
        let mut scanned = scan_file(&mut info, i, MAX_PAGES.saturating_sub(pages.len()), true)?;
        skipped += scanned.skipped;
        let m = meta(
            scanned.description.as_deref(),
            scanned.resolution,
            ov.series,
        )
        .map_err(|message| InputError::Invalid {
            path: info.path.clone(),
            message,
        })?;
        let expanded = expand_imagej(
            &info,
            &mut scanned.pages,
            &m,
            MAX_PAGES.saturating_sub(pages.len()),
        )?;
        let series_of = |what: &str| InputError::Unsupported {
            path: info.path.clone(),
            message: format!(
                "{what} in a file of a folder series: a series is read as one slice after \
                 another; ingest such a file on its own"
            ),
        };
        let (m, selected) = if folder {
            if let Some(mf) = m.ome.as_ref().and_then(|o| o.binary_only.as_ref()) {
                return Err(InputError::Unsupported {
                    path: info.path.clone(),
                    message: format!(
                        "a file of a multi-file OME-TIFF, whose metadata is in {mf:?}: ingest \
                         that file, or one of the set's files, on its own"
                    ),
                });
            }
            if m.sizes[1] > 1 || m.sizes[2] > 1 {
                return Err(series_of("channels or time steps"));
            }
            (m, scanned.pages)
        } else {
            let ifds = scanned.pages.len() as u64 + scanned.skipped;
            if ov.series.is_some() && m.kind != Some("OME-TIFF") {
                return Err(InputError::Invalid {
                    path: info.path.clone(),
                    message: "--series: not an OME-TIFF file (--series picks one of the images \
                              an OME-XML describes)"
                        .into(),
                });
            }
            let (m, planes) = planes_of_file(&info, scanned.pages, ifds, m, ov, &mut named)?;
            let selected = select(path, planes, &m, ov.record, ov.channel)?;
            (m, selected)
        };
        if i == 0 {
            if expanded {
                notes.push(format!(
                    "read as ImageJ writes stacks beyond 4 GiB: one IFD, {} images one after another",
                    selected.len()
                ));
            }
            notes.append(&mut scanned.notes);
            notes.append(&mut m.notes.clone());
            first_meta = Some(m);
        }
        pages.extend(selected);
        files.push(info);
    }
    files.append(&mut named);
    if skipped > 0 {
        notes.push(format!(
            "{skipped} reduced-resolution or mask page{} skipped",
            if skipped == 1 { "" } else { "s" }
        ));
    }
    if ignored > 0 {
        notes.push(format!(
            "{ignored} entr{} of the folder not .tif/.tiff, skipped",
            if ignored == 1 { "y" } else { "ies" }
        ));
    }
    assemble(
        path,
        ov,
        files,
        pages,
        notes,
        first_meta.unwrap_or_default(),
    )
}

/// The volume of `pages` (z layers, in order) of `files`, as `meta` describes it.
fn assemble(
    path: &Path,
    ov: &Overrides,
    files: Vec<TiffFile>,
    pages: Vec<Page>,
    notes: Vec<String>,
    meta: Meta,
) -> Result<Box<dyn VolumeSource>, InputError> {
    let refuse = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    // At least one page: every file has one, and a selection has one per z (at least 1).
    let p0 = pages[0].clone();
    for p in &pages {
        if (p.width, p.height, p.dtype) != (p0.width, p0.height, p0.dtype) {
            let name = |p: &Page| {
                if files.len() > 1 {
                    format!("{} page {}", files[p.file].path.display(), p.number)
                } else {
                    format!("page {}", p.number)
                }
            };
            return Err(refuse(format!(
                "{} is {}×{} {}, but {} is {}×{} {}: every page of a stack must be alike",
                name(p),
                p.width,
                p.height,
                p.dtype,
                name(&p0),
                p0.width,
                p0.height,
                p0.dtype
            )));
        }
    }
    let dims = [p0.width, p0.height, pages.len() as u64];
    // The pages are the image the OME-XML describes (not another series', or thumbnails).
    if let Some(o) = &meta.ome {
        let ome_type = match p0.dtype {
            DType::U8 => "uint8",
            DType::U16 => "uint16",
            DType::I16 => "int16",
            DType::U32 => "uint32",
            DType::F32 => "float",
            DType::F64 => "double",
        };
        let xy_differ = o.size_xy.is_some_and(|xy| xy != [p0.width, p0.height]);
        let type_differs = o.pixel_type.as_deref().is_some_and(|t| t != ome_type);
        if xy_differ || type_differs {
            let [x, y] = o.size_xy.unwrap_or([p0.width, p0.height]);
            return Err(refuse(format!(
                "its OME-XML describes {x}×{y} {} planes, but they are {}×{} {ome_type} pages",
                o.pixel_type.as_deref().unwrap_or(ome_type),
                p0.width,
                p0.height
            )));
        }
    }
    layout::data_bytes(path, dims, p0.dtype)?;
    let desc = VolumeDesc {
        dims,
        dtype: p0.dtype,
        endian: p0.endian(&files[p0.file]),
        spacing: ov.spacing.or(meta.spacing),
        origin: None,
        format: match meta.kind {
            Some("ImageJ") => "tiff (ImageJ)",
            Some(_) => "tiff (OME)",
            None => "tiff",
        },
        source_name: path.display().to_string(),
        source_size: files.iter().map(|f| f.size).sum(),
        notes,
    };
    let random = pages.iter().all(|p| p.compression == Compression::None);
    let mut src = TiffSource {
        desc,
        files,
        pages,
        tables: TableCache::default(),
        random,
        in_place: None,
        row: Vec::new(),
        scratch: Vec::new(),
    };
    src.in_place = src.contiguous()?;
    Ok(Box::new(src))
}

/// Whether `path` is an OME companion file (`x.companion.ome`): OME-XML alone, naming the
/// TIFF files that hold the planes.
fn is_companion(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("ome"))
}

/// Reads an OME companion file's XML.
fn read_companion(path: &Path) -> Result<String, InputError> {
    let io = |source| InputError::Io {
        path: path.to_path_buf(),
        action: "cannot read",
        source,
    };
    let f = open_path(path)?;
    let size = f.metadata().map_err(io)?.len();
    if size > MAX_DESCRIPTION {
        return Err(InputError::Invalid {
            path: path.to_path_buf(),
            message: format!(
                "an OME companion file of {size} bytes: more than the {} MiB read",
                MAX_DESCRIPTION >> 20
            ),
        });
    }
    let mut bytes = Vec::with_capacity(size as usize);
    f.take(MAX_DESCRIPTION)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    String::from_utf8(bytes).map_err(|e| InputError::Invalid {
        path: path.to_path_buf(),
        message: format!(
            "is not UTF-8 text (byte {}): not OME-XML",
            e.utf8_error().valid_up_to()
        ),
    })
}

/// Whether the file holding OME-XML is a TIFF (a set's master file) rather than a companion.
fn xml_is_tiff(path: &Path) -> bool {
    let mut head = [0u8; 4];
    File::open(path).is_ok_and(|mut f| f.read_exact(&mut head).is_ok()) && has_magic(&head)
}

/// A companion file's OME-XML, which must say where its planes are.
fn companion_meta(path: &Path, series: Option<u64>) -> Result<Meta, InputError> {
    let bad = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    // (a set's metadata may also be the whole XML in one of its TIFF files, the "master")
    let text = if xml_is_tiff(path) {
        let mut info = TiffFile {
            path: path.to_path_buf(),
            size: std::fs::metadata(path).map_or(0, |m| m.len()),
            little: true,
            big: false,
        };
        let scanned = scan_file(&mut info, 0, MAX_PAGES, true)?;
        match scanned.description {
            Some(d) => d,
            // (too long or unreadable: the scan's notes say which)
            None => {
                return Err(bad(format!(
                    "a TIFF file whose first page gives no OME-XML{}",
                    scanned
                        .notes
                        .iter()
                        .map(|n| format!(" ({n})"))
                        .collect::<String>()
                )))
            }
        }
    } else {
        read_companion(path)?
    };
    let o = ome::parse(&text, series).map_err(bad)?;
    if !o.has_pixels {
        return Err(bad(
            "its OME-XML has no Pixels element: no image to read".into()
        ));
    }
    if o.tiff_data.is_empty() {
        return Err(bad(
            "its OME-XML has no TiffData elements: it does not say which files hold the planes"
                .into(),
        ));
    }
    Ok(ome_meta(o))
}

/// Opens a multi-file OME-TIFF by its companion file (`x.companion.ome`).
fn open_companion(path: &Path, ov: &Overrides) -> Result<Box<dyn VolumeSource>, InputError> {
    let m = companion_meta(path, ov.series)?;
    let mut files = Vec::new();
    let o = m.ome.as_ref().expect("companion_meta gives OME metadata");
    let planes = ome_planes(
        path,
        None,
        o,
        &Wanted::new(o, ov.record, ov.channel),
        &mut files,
    )?;
    let pages = select(path, planes, &m, ov.record, ov.channel)?;
    let notes = m.notes.clone();
    assemble(path, ov, files, pages, notes, m)
}

/// The pages of a single TIFF file (`info`, file 0 of its volume, with `ifds` IFDs) as planes
/// (plane number → page): in IFD order, or where its OME-XML's TiffData say, in this file and
/// in the files they name (scanned here and added to `named`, files 1, 2, …); and the
/// metadata, which is a companion file's where the file's OME-XML says so (`BinaryOnly`).
fn planes_of_file(
    info: &TiffFile,
    pages: Vec<Page>,
    ifds: u64,
    mut m: Meta,
    ov: &Overrides,
    named: &mut Vec<TiffFile>,
) -> Result<(Meta, Planes), InputError> {
    let (series, record, channel) = (ov.series, ov.record, ov.channel);
    let Some(own) = m.ome.as_ref() else {
        return Ok((m, Planes::in_order(pages)));
    };
    let own_uuid = own.uuid.clone();
    let mut xml = info.path.clone();
    if let Some(name) = own.binary_only.clone() {
        let rel = ome::relative_name(&name).map_err(|e| InputError::Invalid {
            path: info.path.clone(),
            message: format!("its OME-XML's BinaryOnly MetadataFile: {e}"),
        })?;
        xml = info.path.parent().unwrap_or(Path::new("")).join(rel);
        let mut c = companion_meta(&xml, series)?;
        c.notes.push(format!("OME metadata from {}", xml.display()));
        m = c;
    }
    let o = m.ome.as_ref().expect("OME metadata");
    if o.tiff_data.is_empty() {
        return Ok((m, Planes::in_order(pages)));
    }
    let this = This {
        info,
        uuid: own_uuid,
        pages,
        ifds,
    };
    let planes = ome_planes(&xml, Some(this), o, &Wanted::new(o, record, channel), named)?;
    Ok((m, planes))
}

/// A file's or a plane map's planes by number (see [`select`]): those the map gives, of the
/// `count` the sizes make; without a map, every page in IFD order.
struct Planes {
    count: u64,
    by_number: std::collections::HashMap<u64, Page>,
}

impl Planes {
    fn in_order(pages: Vec<Page>) -> Planes {
        Planes {
            count: pages.len() as u64,
            by_number: (0..).zip(pages).collect(),
        }
    }
}

/// The TIFF file whose description holds the OME-XML (or names its companion file).
struct This<'a> {
    info: &'a TiffFile,
    uuid: Option<String>,
    pages: Vec<Page>,
    ifds: u64,
}

/// A file the plane map reads: its pages by IFD number (`None`: a skipped page).
struct Mapped {
    /// As named, for messages.
    path: PathBuf,
    by_ifd: Vec<Option<Page>>,
    /// The full-resolution pages' IFDs, in order (a `TiffData` without `IFD` or `PlaneCount`).
    full: Vec<u64>,
}

impl Mapped {
    /// `pages`: the file's full-resolution pages, of its `ifds` IFDs.
    fn new(path: PathBuf, pages: Vec<Page>, ifds: u64) -> Mapped {
        let full = pages.iter().map(|p| p.number).collect();
        let mut by_ifd = vec![None; ifds as usize];
        for p in pages {
            let n = p.number as usize;
            by_ifd[n] = Some(p);
        }
        Mapped { path, by_ifd, full }
    }
}

/// The plane map of OME-XML (held in `xml`): plane number → page, from `this` file (file 0)
/// and from the files the TiffData name, which are scanned and appended to `files` (numbered
/// after `this`). TiffData of planes the read does not take (`wanted`) are passed over where
/// their count is known; the others are checked against the sizes and the files' IFDs: a plane
/// given twice is an error; one given by none is absent (an error if it is read).
fn ome_planes(
    xml: &Path,
    this: Option<This<'_>>,
    o: &ome::Ome,
    wanted: &Wanted,
    files: &mut Vec<TiffFile>,
) -> Result<Planes, InputError> {
    let bad = |message: String| InputError::Invalid {
        path: xml.to_path_buf(),
        message,
    };
    let n = o.planes();
    if n > MAX_PAGES as u64 {
        return Err(bad(format!(
            "its OME-XML counts {n} planes: more than the {MAX_PAGES} this reader takes"
        )));
    }
    // (a map, not a vector of `n`: the sizes come from the XML, the pages from the files)
    let mut slots = Planes {
        count: n,
        by_number: std::collections::HashMap::new(),
    };
    let dir = xml.parent().unwrap_or(Path::new(""));
    let base = usize::from(this.is_some());
    let canonical = |p: &Path| {
        std::fs::canonicalize(p).map_err(|source| InputError::Io {
            path: p.to_path_buf(),
            action: "cannot open (a file its OME-XML names)",
            source,
        })
    };
    let mut mapped = Vec::new();
    let mut by_name = std::collections::HashMap::new();
    let mut by_path = std::collections::HashMap::new();
    let mut own_uuid = None;
    let mut scanned_pages = 0usize;
    let xml_is_this = this.as_ref().is_some_and(|t| t.info.path == xml);
    // (only another file holding the XML can be a master TIFF: not opened again otherwise)
    let xml_tiff_name = (!xml_is_this && xml_is_tiff(xml))
        .then(|| xml.file_name().map(|n| n.to_string_lossy().into_owned()))
        .flatten();
    if let Some(t) = this {
        own_uuid = t.uuid;
        scanned_pages = t.pages.len();
        by_path.insert(canonical(&t.info.path)?, 0);
        mapped.push(Mapped::new(t.info.path.clone(), t.pages, t.ifds));
    }
    for td in &o.tiff_data {
        let at = |m: String| bad(format!("its OME-XML's TiffData at line {}: {m}", td.line));
        let mut start = 0u64;
        for a in 0..3 {
            if td.first[a] >= o.sizes[a] {
                return Err(at(format!(
                    "First{} = {} but the image has {} {}",
                    ["Z", "C", "T"][a],
                    td.first[a],
                    o.sizes[a],
                    ["z planes", "channels", "time steps"][a]
                )));
            }
            start += td.first[a] * o.strides[a];
        }
        // Planes this read does not take: their files are not opened (a time series of many
        // files, one step read), where the count is known without the file's IFDs.
        let known = td.count.or(td.ifd.map(|_| 1));
        if known.is_some_and(|c| !wanted.any_in(start, start.saturating_add(c))) {
            continue;
        }
        // No UUID: the file that holds the XML, this one or a master TIFF of the set.
        let file = match (&td.file, &td.uuid) {
            (None, None) if !xml_is_this => xml_tiff_name.as_ref(),
            _ => td.file.as_ref(),
        };
        let k = match (file, &td.uuid) {
            // (Bio-Formats writes a TiffData per plane, each naming its file: looked up once)
            (Some(name), _) if by_name.contains_key(name.as_str()) => by_name[name.as_str()],
            (Some(name), u) => {
                let p = dir.join(ome::relative_name(name).map_err(at)?);
                let k = match canonical(&p) {
                    // not there, but the UUID is this file's: a renamed or linked copy (where
                    // the name is there, it wins: some tools give every file of a set one UUID)
                    Err(_) if base == 1 && u.is_some() && *u == own_uuid => 0,
                    Err(e) => return Err(e),
                    Ok(c) if by_path.contains_key(&c) => by_path[&c],
                    Ok(c) => {
                        let size = std::fs::metadata(&p)
                            .map_err(|source| InputError::Io {
                                path: p.clone(),
                                action: "cannot open (a file its OME-XML names)",
                                source,
                            })?
                            .len();
                        let mut info = TiffFile {
                            path: p.clone(),
                            size,
                            little: true,
                            big: false,
                        };
                        let index = base + files.len();
                        let shown = p;
                        let budget = MAX_PAGES.saturating_sub(scanned_pages);
                        let s = scan_file(&mut info, index, budget, false)?;
                        scanned_pages += s.pages.len();
                        let ifds = s.pages.len() as u64 + s.skipped;
                        files.push(info);
                        by_path.insert(c, mapped.len());
                        mapped.push(Mapped::new(shown, s.pages, ifds));
                        mapped.len() - 1
                    }
                };
                by_name.insert(name.as_str(), k);
                k
            }
            // no name: this file by its UUID, or without a UUID the file that holds the XML
            (None, Some(u)) if base == 1 && own_uuid.as_deref() == Some(u.as_str()) => 0,
            (None, None) if xml_is_this => 0,
            (None, Some(u)) => {
                return Err(at(format!(
                    "names its file by UUID {u} alone: volt finds the files of a dataset by \
                     the UUID's FileName"
                )))
            }
            (None, None) => {
                return Err(at(
                    "names no file, and the companion file that holds it has no planes".into(),
                ))
            }
        };
        let f = &mapped[k];
        let name = || f.path.display().to_string();
        let ifds = f.by_ifd.len() as u64;
        // Neither IFD nor PlaneCount: every plane of the file, in order (its full-resolution
        // pages; thumbnails and masks are not planes). Otherwise exactly the IFDs named.
        let all = td.ifd.is_none() && td.count.is_none();
        let (ifd, count) = match all {
            true => (0, f.full.len() as u64),
            false => (td.ifd.unwrap_or(0), td.count.unwrap_or(1)),
        };
        // (counted before anything is listed: a count is at most the file's IFDs)
        if count > n - start {
            return Err(at(format!(
                "{count} planes from plane {start} on, past the image's {n} planes"
            )));
        }
        if !all && ifd.checked_add(count).is_none_or(|e| e > ifds) {
            return Err(at(format!(
                "IFDs {ifd}..{} of {}, which has {ifds}",
                ifd.saturating_add(count),
                name()
            )));
        }
        let numbers: Vec<u64> = match all {
            true => f.full.clone(),
            false => (ifd..ifd + count).collect(),
        };
        let listed = numbers
            .into_iter()
            .map(|i| {
                f.by_ifd[i as usize].clone().ok_or_else(|| {
                    at(format!(
                        "IFD {i} of {} is a reduced-resolution or mask page, not a plane",
                        name()
                    ))
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        for (p, page) in (start..).zip(listed) {
            if slots.by_number.insert(p, page).is_some() {
                return Err(at(format!(
                    "plane {p} ({}) is given by an earlier TiffData too",
                    plane_name(o, p)
                )));
            }
        }
    }
    Ok(slots)
}

/// The planes a read takes: every z of one channel and time step (`sel`), or all planes when
/// the selection is not valid for the sizes (the selection then fails, by name, in [`select`]).
struct Wanted {
    sel: Option<(u64, u64)>,
    sizes: [u64; 3],
    strides: [u64; 3],
}

impl Wanted {
    fn new(o: &ome::Ome, record: Option<u64>, channel: Option<u64>) -> Wanted {
        // what `select` will pick, if it can (its messages are not needed here)
        let pick = |asked, n| pick(asked, n, "", "", "", String::new).ok();
        Wanted {
            sel: pick(channel, o.sizes[1]).zip(pick(record, o.sizes[2])),
            sizes: o.sizes,
            strides: o.strides,
        }
    }

    /// Whether planes `a..b` hold one the read takes: some z with `a ≤ z·s_z + off < b`.
    fn any_in(&self, a: u64, b: u64) -> bool {
        let Some((c, t)) = self.sel else {
            return a < b;
        };
        let off = c * self.strides[1] + t * self.strides[2];
        let sz = self.strides[0];
        let z = a.saturating_sub(off).div_ceil(sz);
        z < self.sizes[0] && z * sz + off < b
    }
}

/// Plane `p`'s z, channel and time step, for messages.
fn plane_name(o: &ome::Ome, p: u64) -> String {
    let [sz, sc, st] = o.strides;
    let [nz, nc, nt] = o.sizes;
    format!(
        "z {}, channel {}, time step {}",
        p / sz % nz,
        p / sc % nc,
        p / st % nt
    )
}

/// Expands an ImageJ stack beyond 4 GiB (one IFD for `images` pages whose data follow each
/// other) into its pages; returns whether it did.
fn expand_imagej(
    info: &TiffFile,
    pages: &mut Vec<Page>,
    m: &Meta,
    budget: usize,
) -> Result<bool, InputError> {
    let n = match m.images {
        Some(n) if m.kind == Some("ImageJ") && n > pages.len() as u64 && pages.len() == 1 => n,
        _ => return Ok(false),
    };
    let p = pages[0].clone();
    let f = open_path(&info.path)?;
    let s = Scan { f: &f, info };
    if n > budget as u64 {
        return Err(s.bad(format!(
            "the ImageJ description counts {n} images: more than the {MAX_PAGES} pages this \
             reader takes as z layers"
        )));
    }
    let not_one_block = || {
        s.bad(format!(
            "the ImageJ description counts {n} images but the file has one IFD whose data are \
             not one uncompressed block (as ImageJ writes stacks beyond 4 GiB)"
        ))
    };
    if p.tiled || p.compression != Compression::None || p.predictor != Predictor::None {
        return Err(not_one_block());
    }
    // (a page's bytes fit u64: checked when it was described)
    let bytes = p.width * p.height * p.dtype.size() as u64;
    let table = load_table(&s, &p)?;
    let start = table.0[0];
    if block_end(&p, &table, start).is_none() {
        return Err(not_one_block());
    }
    let need = n.checked_mul(bytes).and_then(|b| b.checked_add(start));
    if need.is_none_or(|e| e > info.size) {
        return Err(InputError::SizeMismatch {
            path: info.path.clone(),
            expected: need.unwrap_or(u64::MAX),
            found: info.size,
            detail: format!(
                "{n} images of {}×{} {} one after another from byte {start}, as the ImageJ \
                 description says",
                p.width, p.height, p.dtype
            ),
        });
    }
    *pages = (0..n)
        .map(|k| Page {
            number: k,
            chunk: [p.width, p.height],
            tiled: false,
            table: Table::Contiguous(start + k * bytes),
            ..p.clone()
        })
        .collect();
    Ok(true)
}

/// The index `asked` for with `flag` among `n` (a `unit` of a `kind` file), or 0 of a single
/// one; `many` says what to do when there are several and none was asked for.
fn pick(
    asked: Option<u64>,
    n: u64,
    flag: &str,
    unit: &str,
    kind: &str,
    many: impl FnOnce() -> String,
) -> Result<u64, String> {
    match (asked, n) {
        (Some(k), _) if k < n => Ok(k),
        (Some(k), _) => Err(format!(
            "{flag} {k}: the {kind} file has {n} {unit}{} (0..{})",
            if n == 1 { "" } else { "s" },
            n - 1
        )),
        (None, 1) => Ok(0),
        (None, _) => Err(many()),
    }
}

/// The pages of one time step and channel: all of them for a plain stack; `--time` and
/// `--channel` pick one where the description counts several.
fn select(
    path: &Path,
    mut pages: Planes,
    m: &Meta,
    record: Option<u64>,
    channel: Option<u64>,
) -> Result<Vec<Page>, InputError> {
    let bad = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    let Some(kind) = m.kind else {
        return match (record, channel) {
            (Some(_), _) => Err(bad(format!(
                "--time: a plain TIFF has no time axis (its {} pages are z slices)",
                pages.count
            ))),
            (_, Some(_)) => Err(bad(format!(
                "--channel: a plain TIFF has no channel axis (its {} pages are z slices)",
                pages.count
            ))),
            (None, None) => Ok((0..pages.count)
                .filter_map(|k| pages.by_number.remove(&k))
                .collect()),
        };
    };
    let [z, c, t] = m.sizes;
    let planes = z.saturating_mul(c).saturating_mul(t);
    if planes != pages.count {
        return Err(bad(format!(
            "the {kind} description counts {planes} planes ({z} z × {c} channels × {t} time \
             steps) but the file has {} pages{}",
            pages.count,
            if kind == "OME-TIFF" && planes > pages.count {
                " (and no TiffData elements that say which other files hold the rest)"
            } else {
                ""
            }
        )));
    }
    let ch = pick(channel, c, "--channel", "channel", kind, || {
        format!(
            "{c} channels: pick one with --channel N (0..{}); volt reads one value per voxel",
            c - 1
        )
    })
    .map_err(bad)?;
    let step = pick(record, t, "--time", "time step", kind, || {
        format!(
            "{t} time steps of {z} slices: pick one with --time N (0..{})",
            t - 1
        )
    })
    .map_err(bad)?;
    let [sz, sc, st] = m.strides;
    (0..z)
        .map(|k| {
            pages
                .by_number
                .remove(&(k * sz + ch * sc + step * st))
                .ok_or_else(|| {
                    bad(format!(
                        "no TiffData of its OME-XML says where plane z {k}, channel {ch}, time \
                         step {step} is"
                    ))
                })
        })
        .collect()
}

/// A page's chunk offsets and byte counts.
type ChunkTable = (Vec<u64>, Vec<u64>);

/// The chunk tables of recently read pages, so that reads of boxes across the same pages read
/// them once: at most [`TABLE_CACHE_ENTRIES`] chunks, each table charged
/// [`TABLE_OVERHEAD`] more for its allocations (and always the last page's), first in first out.
#[derive(Default)]
struct TableCache {
    tables: std::collections::HashMap<usize, Arc<ChunkTable>>,
    order: std::collections::VecDeque<usize>,
    entries: usize,
}

/// What a cached table costs beyond its chunks, in chunk entries (16 bytes): the `Arc`, two
/// `Vec`s, their allocations and the map's slot.
const TABLE_OVERHEAD: usize = 8;

impl TableCache {
    fn get(&self, p: usize) -> Option<Arc<ChunkTable>> {
        self.tables.get(&p).cloned()
    }
    fn insert(&mut self, p: usize, t: ChunkTable) -> Arc<ChunkTable> {
        let t = Arc::new(t);
        let cost = |t: &ChunkTable| t.0.len() + TABLE_OVERHEAD;
        self.entries += cost(&t);
        if let Some(old) = self.tables.insert(p, t.clone()) {
            self.entries -= cost(&old);
        } else {
            self.order.push_back(p);
        }
        while self.entries > TABLE_CACHE_ENTRIES && self.order.len() > 1 {
            if let Some(old) = self.order.pop_front().and_then(|k| self.tables.remove(&k)) {
                self.entries -= cost(&old);
            }
        }
        t
    }
}

/// A TIFF stack (or a folder of them) as one volume.
struct TiffSource {
    desc: VolumeDesc,
    files: Vec<TiffFile>,
    pages: Vec<Page>,
    /// The chunk tables of the pages last read.
    tables: TableCache,
    random: bool,
    /// Where the whole voxel stream lies as it is, when it does: file and offset.
    in_place: Option<(usize, u64)>,
    /// A decoded chunk row, and the floating-point predictor's or a span read's buffer.
    row: Vec<u8>,
    scratch: Vec<u8>,
}

impl TiffSource {
    /// The chunk table of page `p` (offsets and byte counts), read from `f`, its file.
    fn table(&mut self, p: usize, f: &File) -> Result<Arc<ChunkTable>, InputError> {
        if let Some(t) = self.tables.get(p) {
            return Ok(t);
        }
        let page = &self.pages[p];
        let info = &self.files[page.file];
        let t = load_table(&Scan { f, info }, page).map_err(|e| match e {
            InputError::Invalid { path, message } => InputError::Invalid {
                path,
                message: format!(
                    "page {} (IFD at byte {}), its chunk table: {message}",
                    page.number, page.ifd
                ),
            },
            e => e,
        })?;
        Ok(self.tables.insert(p, t))
    }

    /// The whole stack in one uncompressed, native-order block of one file, if it is: the
    /// file and the first voxel's offset (then the pipeline may map it).
    fn contiguous(&mut self) -> Result<Option<(usize, u64)>, InputError> {
        let single = self.files.len() == 1
            && self.pages.len() <= CONTIGUITY_CHECK_PAGES
            && (self.desc.dtype.size() == 1 || self.desc.endian == Endian::NATIVE)
            && self.pages.iter().all(|p| {
                p.compression == Compression::None
                    && p.predictor == Predictor::None
                    && p.chunk[0] == p.width
            });
        if !single {
            return Ok(None);
        }
        // (page sizes were checked to fit u64 at open; offsets come from the file: checked)
        let bytes = self.desc.dims[0] * self.desc.dims[1] * self.desc.dtype.size() as u64;
        let f = open_path(&self.files[0].path)?;
        let mut start = None;
        for p in 0..self.pages.len() {
            let t = self.table(p, &f)?;
            let base = *start.get_or_insert(t.0[0]);
            let at = (p as u64)
                .checked_mul(bytes)
                .and_then(|o| o.checked_add(base));
            if at
                .and_then(|at| block_end(&self.pages[p], &t, at))
                .is_none()
            {
                return Ok(None);
            }
        }
        let total = bytes.checked_mul(self.pages.len() as u64);
        let end = start.zip(total).and_then(|(s, t)| s.checked_add(t));
        Ok(match (start, end) {
            (Some(s), Some(e)) if e <= self.files[0].size => Some((0, s)),
            _ => None,
        })
    }
}

/// The rows `band` of page `page` (those of one chunk row, `band.start / chunk height`) and
/// columns `x` into `dst` (x fastest), in native order: one task of
/// [`TiffSource::read_box`], which may run many at once.
#[allow(clippy::too_many_arguments)]
fn read_band(
    f: &File,
    info: &TiffFile,
    page: &Page,
    (offsets, counts): &(Vec<u64>, Vec<u64>),
    band: Range<u64>,
    x: &Range<u64>,
    dst: &mut [u8],
    (row, scratch): &mut (Vec<u8>, Vec<u8>),
) -> Result<(), InputError> {
    let bps = page.dtype.size() as u64;
    let nx = x.end - x.start;
    let [cw, ch] = page.chunk;
    let across = page.chunks_across();
    let crow = (cw * bps) as usize;
    // (a whole chunk row is buffered only where a decoder needs it)
    if page.compression != Compression::None {
        row.resize(crow, 0);
    }
    let cy = band.start / ch;
    for cx in x.start / cw..x.end.div_ceil(cw) {
        let k = (cy * across + cx) as usize;
        let (off, len) = (offsets[k], counts[k]);
        let (ox, oy) = (cx * cw, cy * ch);
        // rows this chunk stores: strips end at the page; tiles are padded
        let stored = if page.tiled {
            ch
        } else {
            ch.min(page.height - oy)
        };
        let (r0, r1) = (band.start, band.end);
        let (c0, c1) = (x.start.max(ox), x.end.min(ox + cw).min(page.width));
        let chunk_err = |m: String| InputError::Invalid {
            path: info.path.clone(),
            message: format!(
                "page {} (IFD at byte {}), {} {k}: {m}",
                page.number,
                page.ifd,
                if page.tiled { "tile" } else { "strip" }
            ),
        };
        if off.checked_add(len).is_none_or(|e| e > info.size) {
            return Err(chunk_err(format!(
                "its {len} bytes at offset {off} lie past the end of the file ({} \
                 bytes): truncated?",
                info.size
            )));
        }
        let at = |r: u64, c: u64| (((r - band.start) * nx + (c - x.start)) * bps) as usize;
        let seg = ((c1 - c0) * bps) as usize;
        if len == 0 {
            // a sparse chunk (GDAL writes them: offset and byte count 0): zeros, as libtiff
            // reads it
            for r in r0..r1 {
                dst[at(r, c0)..at(r, c0) + seg].fill(0);
            }
            continue;
        }
        if page.compression == Compression::None {
            let need = (r1 - oy) * cw * bps;
            if len < need {
                return Err(chunk_err(format!(
                    "holds {len} bytes; its rows {oy}..{r1} need {need}"
                )));
            }
            // (no predictor here: `describe` keeps it for the codecs that apply it)
            if c0 == ox && c1 - c0 == cw && nx == cw {
                // whole rows of the chunk are whole rows of the box: one read
                let d = &mut dst[at(r0, c0)..at(r1, c0)];
                let pos = off + (r0 - oy) * cw * bps;
                f.read_exact_at(d, pos)
                    .map_err(|e| read_error(&info.path, pos, d.len(), e))?;
                continue;
            }
            let span = (r1 - r0 - 1) * cw * bps + seg as u64;
            if r1 - r0 > 1 && span <= 4 * (r1 - r0) * seg as u64 + 64 * 1024 {
                // Rows close together: one read of the span that covers them costs
                // less than a read each (the span stays within a few times the box).
                scratch.resize(span as usize, 0);
                let pos = off + (r0 - oy) * cw * bps + (c0 - ox) * bps;
                f.read_exact_at(scratch, pos)
                    .map_err(|e| read_error(&info.path, pos, scratch.len(), e))?;
                for r in r0..r1 {
                    let from = ((r - r0) * cw * bps) as usize;
                    dst[at(r, c0)..at(r, c0) + seg].copy_from_slice(&scratch[from..from + seg]);
                }
                continue;
            }
            for r in r0..r1 {
                let d = &mut dst[at(r, c0)..at(r, c0) + seg];
                let pos = off + (r - oy) * cw * bps + (c0 - ox) * bps;
                f.read_exact_at(d, pos)
                    .map_err(|e| read_error(&info.path, pos, seg, e))?;
            }
            continue;
        }
        let mut dec = decoder(f, off, len, page.compression).map_err(|e| {
            chunk_err(format!(
                "cannot start {} decoding: {e}",
                page.compression.name()
            ))
        })?;
        for r in oy..r1 {
            if let Err(e) = dec.read_exact(row) {
                return Err(chunk_err(if e.kind() == io::ErrorKind::UnexpectedEof {
                    format!(
                        "{} data ends in row {} of the {stored} it stores",
                        page.compression.name(),
                        r - oy
                    )
                } else {
                    format!("{} data is corrupt: {e}", page.compression.name())
                }));
            }
            if r < r0 {
                continue;
            }
            unpredict(row, scratch, page.predictor, bps as usize, info.little);
            let from = ((c0 - ox) * bps) as usize;
            dst[at(r, c0)..at(r, c0) + seg].copy_from_slice(&row[from..from + seg]);
        }
        // Decoded to its last row: read on to the stream's end, where a Deflate checksum
        // is checked. Bytes past the rows, or a stream that ends before its checksum, are
        // let be, as libtiff lets them be; a wrong checksum is not.
        if r1 == oy + stored && page.compression == Compression::Deflate {
            if let Err(e) = dec.read(&mut [0u8; 1]) {
                if e.kind() != io::ErrorKind::UnexpectedEof {
                    return Err(chunk_err(format!("Deflate data is corrupt: {e}")));
                }
            }
        }
    }
    to_native(dst, page.dtype, page.endian(info));
    Ok(())
}

/// Opens a file of the stack.
fn open_path(path: &Path) -> Result<File, InputError> {
    File::open(path).map_err(|source| InputError::Io {
        path: path.to_path_buf(),
        action: "cannot open",
        source,
    })
}

/// A read's group opens every file its pages are in: one it did not is a bug, not the input's.
fn not_open(path: &Path) -> InputError {
    InputError::Invalid {
        path: path.to_path_buf(),
        message: "internal error: file not open".into(),
    }
}

/// A chunk's stored bytes, by positioned reads (so that many chunks of one file can be read
/// at once).
struct At<'a> {
    f: &'a File,
    pos: u64,
    end: u64,
}

impl Read for At<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = (self.end - self.pos).min(buf.len() as u64) as usize;
        if n == 0 {
            return Ok(0);
        }
        // (a file that shrank since it was checked reads short: the decoder then reports the
        // data cut short)
        let got = self.f.read_at(&mut buf[..n], self.pos)?;
        self.pos += got as u64;
        Ok(got)
    }
}

/// A reader of a chunk's decoded bytes.
fn decoder(f: &File, off: u64, len: u64, c: Compression) -> io::Result<Box<dyn Read + '_>> {
    let raw = BufReader::with_capacity(
        (len as usize).clamp(1, CHUNK_BUFFER),
        At {
            f,
            pos: off,
            end: off + len,
        },
    );
    Ok(match c {
        Compression::None => Box::new(raw),
        Compression::Lzw => Box::new(Lzw::new(raw)?),
        Compression::Deflate => Box::new(flate2::bufread::ZlibDecoder::new(raw)),
        Compression::PackBits => Box::new(PackBits {
            inner: raw,
            run: 0,
            repeat: None,
        }),
        Compression::Zstd => Box::new(zstd::stream::read::Decoder::with_buffer(raw)?),
    })
}

/// Undoes a predictor on one decoded row (samples of `bps` bytes in the file's byte order, or
/// byte planes for the floating-point predictor, which come out most significant byte first).
fn unpredict(row: &mut [u8], planes: &mut Vec<u8>, p: Predictor, bps: usize, little: bool) {
    match p {
        Predictor::None => {}
        Predictor::Horizontal => {
            macro_rules! acc {
                ($t:ty) => {{
                    const S: usize = std::mem::size_of::<$t>();
                    let get = |c: &[u8]| {
                        let a: [u8; S] = c.try_into().unwrap_or([0; S]);
                        if little {
                            <$t>::from_le_bytes(a)
                        } else {
                            <$t>::from_be_bytes(a)
                        }
                    };
                    let mut prev: $t = 0;
                    for c in row.chunks_exact_mut(S) {
                        prev = prev.wrapping_add(get(c));
                        c.copy_from_slice(&if little {
                            prev.to_le_bytes()
                        } else {
                            prev.to_be_bytes()
                        });
                    }
                }};
            }
            match bps {
                1 => acc!(u8),
                2 => acc!(u16),
                4 => acc!(u32),
                _ => acc!(u64),
            }
        }
        Predictor::Float => {
            // The running sum into the other buffer: summed in place, each byte's load waited
            // on the store just before it in the same word (measured 4× slower).
            planes.resize(row.len(), 0);
            let mut acc = 0u8;
            for (o, &b) in planes.iter_mut().zip(row.iter()) {
                acc = acc.wrapping_add(b);
                *o = acc;
            }
            match bps {
                4 => interleave::<4>(planes, row),
                _ => interleave::<8>(planes, row),
            }
        }
    }
}

/// Byte planes (`B` of them, most significant first) back into `B`-byte big-endian values.
fn interleave<const B: usize>(planes: &[u8], out: &mut [u8]) {
    let n = planes.len() / B;
    if n == 0 {
        return;
    }
    for (b, plane) in planes.chunks_exact(n).enumerate() {
        for (v, &byte) in out.chunks_exact_mut(B).zip(plane) {
            v[b] = byte;
        }
    }
}

/// TIFF's LZW (most significant bit first, code width growing one code early), or the
/// pre-6.0 variant (least significant bit first) that libtiff still reads.
struct Lzw<R: BufRead> {
    inner: R,
    dec: weezl::decode::Decoder,
    done: bool,
}

impl<R: BufRead> Lzw<R> {
    fn new(mut inner: R) -> io::Result<Self> {
        let head = inner.fill_buf()?;
        // libtiff's test: the old coder's first code (a clear code, 256) leaves these bits
        let old = head.len() >= 2 && head[0] == 0 && head[1] & 1 == 1;
        let dec = if old {
            weezl::decode::Decoder::new(weezl::BitOrder::Lsb, 8)
        } else {
            weezl::decode::Decoder::with_tiff_size_switch(weezl::BitOrder::Msb, 8)
        };
        Ok(Lzw {
            inner,
            dec,
            done: false,
        })
    }
}

impl<R: BufRead> Read for Lzw<R> {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        if out.is_empty() || self.done {
            return Ok(0);
        }
        loop {
            let inp = self.inner.fill_buf()?;
            let empty = inp.is_empty();
            let r = self.dec.decode_bytes(inp, out);
            self.inner.consume(r.consumed_in);
            match r.status {
                Ok(weezl::LzwStatus::Done) => {
                    self.done = true;
                    return Ok(r.consumed_out);
                }
                Ok(_) if r.consumed_out > 0 => return Ok(r.consumed_out),
                // Out of input without an end code (many writers leave it out), or no progress
                // possible: the end; a reader that needs more reports the data short.
                Ok(_) if r.consumed_in == 0 || empty => return Ok(0),
                Ok(_) => {}
                Err(e) => return Err(io::Error::new(io::ErrorKind::InvalidData, e.to_string())),
            }
        }
    }
}

/// PackBits: a header byte n, then n + 1 literal bytes (n ≥ 0) or one byte repeated 1 − n
/// times (n < 0; −128 is a no-op).
struct PackBits<R: BufRead> {
    inner: R,
    /// Bytes left in the current run, and the byte of a repeat run.
    run: usize,
    repeat: Option<u8>,
}

impl<R: BufRead> PackBits<R> {
    fn byte(&mut self) -> io::Result<Option<u8>> {
        let b = self.inner.fill_buf()?.first().copied();
        if b.is_some() {
            self.inner.consume(1);
        }
        Ok(b)
    }
}

impl<R: BufRead> Read for PackBits<R> {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        while self.run == 0 {
            let Some(n) = self.byte()? else {
                return Ok(0);
            };
            let n = n as i8;
            if n >= 0 {
                self.run = n as usize + 1;
                self.repeat = None;
            } else if n != -128 {
                let Some(v) = self.byte()? else {
                    return Err(io::Error::new(
                        io::ErrorKind::UnexpectedEof,
                        "PackBits run without its byte",
                    ));
                };
                self.run = 1 + n.unsigned_abs() as usize;
                self.repeat = Some(v);
            }
        }
        let k = self.run.min(out.len());
        let got = match self.repeat {
            Some(v) => {
                out[..k].fill(v);
                k
            }
            None => {
                let got = self.inner.read(&mut out[..k])?;
                if got == 0 {
                    return Err(io::Error::new(
                        io::ErrorKind::UnexpectedEof,
                        "PackBits literal cut short",
                    ));
                }
                got
            }
        };
        self.run -= got;
        Ok(got)
    }
}

impl VolumeSource for TiffSource {
    fn desc(&self) -> &VolumeDesc {
        &self.desc
    }

    fn random_access(&self) -> bool {
        self.random
    }

    fn in_place(&self, off: u64, len: u64) -> Option<(&Path, u64)> {
        let (f, base) = self.in_place?;
        // (the product fits u64: checked at open)
        let total = self.desc.voxel_count() * self.desc.dtype.size() as u64;
        (off.checked_add(len)? <= total).then(|| (self.files[f].path.as_path(), base + off))
    }

    fn read_box(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [u8],
    ) -> Result<(), InputError> {
        let (_, _, nx) = check_box(&self.desc, &z, &y, &x, out.len())?;
        let bps = self.desc.dtype.size();
        if out.is_empty() {
            return Ok(());
        }
        // In groups of pages that together use at most OPEN_FILES files and about
        // TABLE_CACHE_ENTRIES chunks: each group's chunk tables loaded and its files opened
        // once, then one task per page and chunk row, each with its own rows of `out`.
        let mut rest = &mut out[..];
        let mut first = z.start as usize;
        while first < z.end as usize {
            let (mut end, mut files, mut chunks) = (first, Vec::new(), 0u64);
            while end < z.end as usize {
                let p = &self.pages[end];
                let new_file = !files.contains(&p.file);
                let over = (new_file && files.len() == OPEN_FILES)
                    || chunks + p.chunk_count() + TABLE_OVERHEAD as u64
                        > TABLE_CACHE_ENTRIES as u64;
                if over && end > first {
                    break;
                }
                if new_file {
                    files.push(p.file);
                }
                chunks += p.chunk_count() + TABLE_OVERHEAD as u64;
                end += 1;
            }
            let handles = files
                .iter()
                .map(|&fi| Ok((fi, open_path(&self.files[fi].path)?)))
                .collect::<Result<Vec<_>, InputError>>()?;
            let handle = |fi: usize| handles.iter().find(|(i, _)| *i == fi).map(|(_, f)| f);
            let mut tables = Vec::with_capacity(end - first);
            for p in first..end {
                match handle(self.pages[p].file) {
                    Some(f) => tables.push(self.table(p, f)?),
                    None => return Err(not_open(&self.files[self.pages[p].file].path)),
                }
            }
            let mut tasks = Vec::new();
            for (k, p) in (first..end).enumerate() {
                let ch = self.pages[p].chunk[1];
                for cy in y.start / ch..y.end.div_ceil(ch) {
                    let band = y.start.max(cy * ch)..y.end.min(cy * ch + ch);
                    let n = (band.end - band.start) as usize * nx * bps;
                    let (d, tail) = std::mem::take(&mut rest).split_at_mut(n);
                    rest = tail;
                    tasks.push((k, p, band, d));
                }
            }
            let (pages, infos) = (&self.pages, &self.files);
            let run = |(k, p, band, d): (usize, usize, Range<u64>, &mut [u8]),
                       bufs: &mut (Vec<u8>, Vec<u8>)| {
                let page = &pages[p];
                let f = handle(page.file).ok_or_else(|| not_open(&infos[page.file].path))?;
                read_band(f, &infos[page.file], page, &tables[k], band, &x, d, bufs)
            };
            // Compressed chunks decode in parallel: decoding, not reading, is their cost.
            if !self.random && tasks.len() > 1 {
                let results: Vec<Result<(), InputError>> = tasks
                    .into_par_iter()
                    .map_init(|| (Vec::new(), Vec::new()), |bufs, t| run(t, bufs))
                    .collect();
                results.into_iter().collect::<Result<(), InputError>>()?;
            } else {
                let mut bufs = (
                    std::mem::take(&mut self.row),
                    std::mem::take(&mut self.scratch),
                );
                let r = tasks.into_iter().try_for_each(|t| run(t, &mut bufs));
                (self.row, self.scratch) = bufs;
                r?;
            }
            first = end;
        }
        debug_assert!(
            rest.is_empty(),
            "{} bytes of the box not assigned",
            rest.len()
        );
        Ok(())
    }
}

#[cfg(test)]
#[path = "tiff_tests.rs"]
mod tests;
