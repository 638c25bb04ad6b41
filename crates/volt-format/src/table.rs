//! Fixed-size binary records: the header, node table entries and brick table entries.
//! All integers little-endian; `docs/FORMAT.md` gives every offset.
//!
//! The parsers here take any byte slice and never panic: a slice of the wrong length is an
//! error, not an index out of bounds.

use crate::dtype::DType;
use crate::error::{FormatError, Result};
use crate::geometry::Node;

/// The eight magic bytes at offset 0.
pub const MAGIC: [u8; 8] = *b"VOLT\r\n\x1a\n";
/// Major version written; readers refuse a larger one.
pub const MAJOR: u16 = 1;
/// Newest minor version this build writes (`docs/FORMAT.md`, "Versioning"). Readers accept
/// any minor of their major: a newer minor adds metadata keys, which older readers ignore, and
/// what they cannot ignore takes a flag bit, which they refuse. The writer writes the oldest
/// minor that describes the file ([`minor_for`]): 1.0 unless it uses a 1.1 feature.
pub const MINOR: u16 = 1;
/// Size of the header record.
pub const HEADER_LEN: usize = 128;
/// Payload alignment of uncompressed bricks (and of the payload section).
pub const PAGE: u64 = 4096;
/// Payload alignment of compressed bricks.
pub const COMPRESSED_ALIGN: u64 = 64;
/// Size of a node table entry.
pub const NODE_LEN: usize = 20;
/// Size of a brick table entry.
pub const BRICK_LEN: usize = 72;
/// Header flag: at least one brick is zstd-compressed.
pub const FLAG_COMPRESSED: u32 = 1;
/// Header flag (format 1.1): the metadata has `quantization.missing_code`, so voxels holding
/// that code are missing (and integer-typed bricks may be empty). Set exactly when the key is
/// present; a 1.0 reader refuses the file instead of reading the code as a value.
pub const FLAG_MISSING_CODE: u32 = 2;
/// All flags this version defines.
pub const KNOWN_FLAGS: u32 = FLAG_COMPRESSED | FLAG_MISSING_CODE;

/// The minor version a file with header `flags` is written as: 1 if it uses the 1.1 feature
/// ([`FLAG_MISSING_CODE`]), else 0, so that 1.0 readers read every file they can.
pub const fn minor_for(flags: u32) -> u16 {
    if flags & FLAG_MISSING_CODE != 0 {
        1
    } else {
        0
    }
}
/// Byte offset of the header checksum (the checksum covers bytes `0..HEADER_CHECKSUM_AT`).
pub const HEADER_CHECKSUM_AT: usize = 120;
/// Alignment of the node table and of the brick table.
pub const TABLE_ALIGN: u64 = 8;

/// `ZSTD_compressBound(n)`: the largest frame zstd produces for `n` input bytes, and so the
/// largest `stored_len` a zstd brick of `n` decoded bytes may have.
pub const fn zstd_bound(n: u64) -> u64 {
    let small = if n < (128 << 10) {
        ((128 << 10) - n) >> 11
    } else {
        0
    };
    n + (n >> 8) + small
}

/// The fixed header.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Header {
    /// Major version.
    pub major: u16,
    /// Minor version.
    pub minor: u16,
    /// Flags (see `FLAG_*`).
    pub flags: u32,
    /// Offset of the JSON metadata block.
    pub meta_offset: u64,
    /// Length of the JSON metadata block.
    pub meta_len: u64,
    /// Offset of the node table.
    pub nodes_offset: u64,
    /// Number of nodes.
    pub node_count: u64,
    /// Offset of the brick table.
    pub bricks_offset: u64,
    /// Number of bricks (equals the node count).
    pub brick_count: u64,
    /// Offset of the payload section.
    pub payload_offset: u64,
    /// Length of the payload section.
    pub payload_len: u64,
    /// Length of the whole file.
    pub file_len: u64,
    /// xxh3-64 of metadata, node table and brick table bytes, in that order.
    pub tables_checksum: u64,
}

fn u16_at(b: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([b[o], b[o + 1]])
}
fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes(b[o..o + 4].try_into().expect("4 bytes"))
}
fn u64_at(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"))
}
fn f64_at(b: &[u8], o: usize) -> f64 {
    f64::from_bits(u64_at(b, o))
}
fn f32_at(b: &[u8], o: usize) -> f32 {
    f32::from_bits(u32_at(b, o))
}

impl Header {
    /// Serialises to the 128-byte record, with its own checksum at offset 120.
    pub fn to_bytes(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[0..8].copy_from_slice(&MAGIC);
        b[8..10].copy_from_slice(&self.major.to_le_bytes());
        b[10..12].copy_from_slice(&self.minor.to_le_bytes());
        b[12..16].copy_from_slice(&self.flags.to_le_bytes());
        b[16..20].copy_from_slice(&(HEADER_LEN as u32).to_le_bytes());
        // 20..24 reserved, zero
        let fields = [
            self.meta_offset,
            self.meta_len,
            self.nodes_offset,
            self.node_count,
            self.bricks_offset,
            self.brick_count,
            self.payload_offset,
            self.payload_len,
            self.file_len,
            self.tables_checksum,
        ];
        for (k, v) in fields.iter().enumerate() {
            b[24 + 8 * k..32 + 8 * k].copy_from_slice(&v.to_le_bytes());
        }
        // 104..120 reserved, zero
        let sum = xxhash_rust::xxh3::xxh3_64(&b[..HEADER_CHECKSUM_AT]);
        b[HEADER_CHECKSUM_AT..HEADER_LEN].copy_from_slice(&sum.to_le_bytes());
        b
    }

    /// Parses and checks magic, version, header size, reserved bytes and the header checksum,
    /// in that order (the version comes before the checksum: a newer major may lay its header
    /// out differently). `b` may be the whole file; only its first 128 bytes are read.
    pub fn parse(b: &[u8]) -> Result<Header> {
        if b.len() < 8 || b[..8] != MAGIC {
            return Err(FormatError::BadMagic {
                found: b[..b.len().min(8)].to_vec(),
                expected: MAGIC.to_vec(),
            });
        }
        if b.len() < HEADER_LEN {
            return Err(FormatError::malformed(
                "file length",
                format!(">= {HEADER_LEN} bytes (a header)"),
                b.len(),
            ));
        }
        let major = u16_at(b, 8);
        let minor = u16_at(b, 10);
        if major > MAJOR {
            return Err(FormatError::NewerVersion {
                found_major: major,
                found_minor: minor,
                supported_major: MAJOR,
            });
        }
        if major == 0 {
            return Err(FormatError::malformed(
                "header.major",
                format!("1..={MAJOR}"),
                major,
            ));
        }
        let stored = u64_at(b, HEADER_CHECKSUM_AT);
        let sum = xxhash_rust::xxh3::xxh3_64(&b[..HEADER_CHECKSUM_AT]);
        if stored != sum {
            return Err(FormatError::Checksum {
                what: "header".into(),
                expected: stored,
                found: sum,
            });
        }
        let flags = u32_at(b, 12);
        if flags & !KNOWN_FLAGS != 0 {
            // A feature an older reader cannot ignore takes a flag bit, so that it is refused
            // here rather than misread.
            return Err(FormatError::malformed(
                "header.flags",
                format!("only bits {KNOWN_FLAGS:#x} (known to format {MAJOR}.{MINOR})"),
                format!(
                    "{flags:#x} in a file of format {major}.{minor} (a feature of a newer volt?)"
                ),
            ));
        }
        let hl = u32_at(b, 16);
        if hl as usize != HEADER_LEN {
            return Err(FormatError::malformed("header.header_len", HEADER_LEN, hl));
        }
        nonzero_check("header bytes 20..24 (reserved)", &b[20..24], 20)?;
        nonzero_check("header bytes 104..120 (reserved)", &b[104..120], 104)?;
        let f = |k: usize| u64_at(b, 24 + 8 * k);
        Ok(Header {
            major,
            minor,
            flags,
            meta_offset: f(0),
            meta_len: f(1),
            nodes_offset: f(2),
            node_count: f(3),
            bricks_offset: f(4),
            brick_count: f(5),
            payload_offset: f(6),
            payload_len: f(7),
            file_len: f(8),
            tables_checksum: f(9),
        })
    }
}

/// Fails, naming the first non-zero byte, unless `bytes` (at file-relative `at`) are all zero.
fn nonzero_check(field: &str, bytes: &[u8], at: usize) -> Result<()> {
    match bytes.iter().position(|&x| x != 0) {
        None => Ok(()),
        Some(k) => Err(FormatError::malformed(
            field,
            "all zero",
            format!("{:#04x} at byte {}", bytes[k], at + k),
        )),
    }
}

fn check_len(what: &str, b: &[u8], want: usize) -> Result<()> {
    if b.len() != want {
        return Err(FormatError::malformed(
            format!("{what} length"),
            want,
            b.len(),
        ));
    }
    Ok(())
}

/// Serialises a node table entry.
pub fn node_to_bytes(n: &Node) -> [u8; NODE_LEN] {
    let mut b = [0u8; NODE_LEN];
    for a in 0..3 {
        b[4 * a..4 * a + 4].copy_from_slice(&n.coord[a].to_le_bytes());
    }
    b[12..16].copy_from_slice(&n.first_child.to_le_bytes());
    b[16] = n.level;
    b[17] = n.child_mask;
    b
}

/// Parses a node table entry of exactly [`NODE_LEN`] bytes (reserved bytes must be zero).
pub fn node_from_bytes(b: &[u8]) -> Result<Node> {
    check_len("node entry", b, NODE_LEN)?;
    nonzero_check("node bytes 18..20 (reserved)", &b[18..20], 18)?;
    Ok(Node {
        coord: [u32_at(b, 0), u32_at(b, 4), u32_at(b, 8)],
        first_child: u32_at(b, 12),
        level: b[16],
        child_mask: b[17],
    })
}

/// Payload codec of a brick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Codec {
    /// Stored as is: `B³` little-endian voxels, page aligned, mappable.
    None = 0,
    /// One zstd frame.
    Zstd = 1,
}

/// What a brick stores.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BrickKind {
    /// A payload of `B³` voxels.
    Data = 0,
    /// No voxel of the stored brick (ghosts included) is valid: nothing stored.
    Empty = 1,
    /// Every stored voxel is valid and equal to `min` (= `max`): nothing stored.
    Constant = 2,
}

/// Statistics of one brick. `min`/`max` cover the whole stored brick, ghosts included (so
/// that transfer-function culling is conservative for every sample inside the brick);
/// `mean`, `valid_fraction` and the errors cover the core.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct BrickStats {
    /// Smallest valid value (NaN when none).
    pub min: f64,
    /// Largest valid value (NaN when none).
    pub max: f64,
    /// Mean of valid core voxels (NaN when none).
    pub mean: f64,
    /// Fraction of core voxels that are valid.
    pub valid_fraction: f32,
    /// Largest |fine − coarse| over the level-0 voxels the core stands for (0 at level 0).
    pub err_max: f64,
    /// RMS of fine − coarse over the valid level-0 voxels the core stands for.
    pub err_rms: f64,
}

/// One brick table entry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BrickEntry {
    /// Absolute file offset of the payload (0 when nothing is stored).
    pub offset: u64,
    /// Stored bytes.
    pub stored_len: u32,
    /// Codec of the stored bytes.
    pub codec: Codec,
    /// Payload kind.
    pub kind: BrickKind,
    /// xxh3-64 of the stored bytes (0 when nothing is stored).
    pub checksum: u64,
    /// Statistics.
    pub stats: BrickStats,
}

/// Serialises a brick table entry.
pub fn brick_to_bytes(e: &BrickEntry) -> [u8; BRICK_LEN] {
    let mut b = [0u8; BRICK_LEN];
    b[0..8].copy_from_slice(&e.offset.to_le_bytes());
    b[8..12].copy_from_slice(&e.stored_len.to_le_bytes());
    b[12] = e.codec as u8;
    b[13] = e.kind as u8;
    b[16..24].copy_from_slice(&e.checksum.to_le_bytes());
    let s = &e.stats;
    for (k, v) in [s.min, s.max, s.mean, s.err_max, s.err_rms]
        .iter()
        .enumerate()
    {
        b[24 + 8 * k..32 + 8 * k].copy_from_slice(&v.to_bits().to_le_bytes());
    }
    b[64..68].copy_from_slice(&s.valid_fraction.to_bits().to_le_bytes());
    b
}

/// Parses a brick table entry of exactly [`BRICK_LEN`] bytes; checks codes and reserved bytes.
/// Statistics and lengths are checked by [`BrickEntry::validate`], offsets by the reader
/// (they depend on the file).
pub fn brick_from_bytes(b: &[u8]) -> Result<BrickEntry> {
    check_len("brick entry", b, BRICK_LEN)?;
    let codec = match b[12] {
        0 => Codec::None,
        1 => Codec::Zstd,
        c => {
            return Err(FormatError::malformed(
                "brick codec",
                "0 (none) or 1 (zstd)",
                c,
            ))
        }
    };
    let kind = match b[13] {
        0 => BrickKind::Data,
        1 => BrickKind::Empty,
        2 => BrickKind::Constant,
        k => {
            return Err(FormatError::malformed(
                "brick kind",
                "0 (data), 1 (empty) or 2 (constant)",
                k,
            ))
        }
    };
    nonzero_check("brick bytes 14..16 (reserved)", &b[14..16], 14)?;
    nonzero_check("brick bytes 68..72 (reserved)", &b[68..72], 68)?;
    let valid_fraction = f32_at(b, 64);
    Ok(BrickEntry {
        offset: u64_at(b, 0),
        stored_len: u32_at(b, 8),
        codec,
        kind,
        checksum: u64_at(b, 16),
        stats: BrickStats {
            min: f64_at(b, 24),
            max: f64_at(b, 32),
            mean: f64_at(b, 40),
            err_max: f64_at(b, 48),
            err_rms: f64_at(b, 56),
            valid_fraction,
        },
    })
}

/// Whether `v` converts to `dt` and back without change (what a constant brick's value must
/// satisfy, so that decoding it yields exactly `min`).
pub fn representable(dt: DType, v: f64) -> bool {
    match dt {
        DType::F64 => v.is_finite(),
        DType::F32 => v.is_finite() && (v as f32) as f64 == v,
        _ => {
            let (lo, hi) = dt.limits();
            v.is_finite() && v.fract() == 0.0 && lo <= v && v <= hi
        }
    }
}

impl BrickEntry {
    /// Checks everything about the entry that does not depend on where it lies in a file:
    /// lengths, codec, and statistics that are consistent with the kind (`docs/FORMAT.md`,
    /// "Brick statistics"). `brick_bytes` is `B³ · stored dtype size`. The reader and the
    /// writer both apply it, so the writer cannot produce an entry the reader refuses.
    /// The offset is not checked, except that a brick storing nothing must have offset 0.
    /// `missing_code` is the file's `quantization.missing_code`: with it, bricks of an
    /// integer type may be empty, and no statistic may be that code (it is not a value).
    pub fn validate(&self, brick_bytes: u64, dt: DType, missing_code: Option<i64>) -> Result<()> {
        let s = &self.stats;
        let vf = s.valid_fraction;
        if !(0.0..=1.0).contains(&vf) {
            return Err(FormatError::malformed("valid_fraction", "0..=1", vf));
        }
        for (name, v) in [("err_max", s.err_max), ("err_rms", s.err_rms)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(FormatError::malformed(name, "finite and >= 0", v));
            }
        }
        match self.kind {
            BrickKind::Data => {
                if !(s.min.is_finite() && s.max.is_finite() && s.min <= s.max) {
                    return Err(FormatError::malformed(
                        "min/max",
                        "finite with min <= max (a data brick holds a valid voxel)",
                        format!("{}/{}", s.min, s.max),
                    ));
                }
                if let Some(code) = missing_code {
                    let c = code as f64;
                    if s.min == c || s.max == c {
                        return Err(FormatError::malformed(
                            "min/max",
                            format!("valid codes, not the missing code {code}"),
                            format!("{}/{}", s.min, s.max),
                        ));
                    }
                }
                if s.mean.is_infinite() || s.mean.is_nan() != (vf == 0.0) {
                    return Err(FormatError::malformed(
                        "mean",
                        "finite when valid_fraction > 0, NaN when it is 0",
                        format!("{} with valid_fraction {vf}", s.mean),
                    ));
                }
                let len = self.stored_len as u64;
                match self.codec {
                    Codec::None if len != brick_bytes => {
                        return Err(FormatError::malformed(
                            "stored_len",
                            format!("{brick_bytes} (B³ voxels, codec none)"),
                            len,
                        ));
                    }
                    Codec::Zstd if len == 0 || len > zstd_bound(brick_bytes) => {
                        return Err(FormatError::malformed(
                            "stored_len",
                            format!(
                                "1..={} (zstd bound of {brick_bytes})",
                                zstd_bound(brick_bytes)
                            ),
                            len,
                        ));
                    }
                    _ => {}
                }
            }
            BrickKind::Empty | BrickKind::Constant => {
                if self.offset != 0
                    || self.stored_len != 0
                    || self.checksum != 0
                    || self.codec != Codec::None
                {
                    return Err(FormatError::malformed(
                        "offset/stored_len/checksum/codec of a brick that stores nothing",
                        "0/0/0/0",
                        format!(
                            "{}/{}/{:#x}/{}",
                            self.offset, self.stored_len, self.checksum, self.codec as u8
                        ),
                    ));
                }
                if self.kind == BrickKind::Empty {
                    if !dt.is_float() && missing_code.is_none() {
                        return Err(FormatError::malformed(
                            "brick kind",
                            format!(
                                "data or constant ({dt} cannot hold missing voxels without \
                                 quantization.missing_code)"
                            ),
                            "empty",
                        ));
                    }
                    if !(s.min.is_nan() && s.max.is_nan() && s.mean.is_nan() && vf == 0.0) {
                        return Err(FormatError::malformed(
                            "min/max/mean/valid_fraction of an empty brick",
                            "NaN/NaN/NaN/0",
                            format!("{}/{}/{}/{vf}", s.min, s.max, s.mean),
                        ));
                    }
                } else {
                    if !(representable(dt, s.min) && s.min == s.max)
                        || missing_code.is_some_and(|c| c as f64 == s.min)
                    {
                        return Err(FormatError::malformed(
                            "min/max of a constant brick",
                            match missing_code {
                                None => format!("equal, finite and exactly representable as {dt}"),
                                Some(c) => format!(
                                    "equal, finite and exactly representable as {dt}, not the \
                                     missing code {c}"
                                ),
                            },
                            format!("{}/{}", s.min, s.max),
                        ));
                    }
                    if !s.mean.is_finite() || vf != 1.0 {
                        return Err(FormatError::malformed(
                            "mean/valid_fraction of a constant brick",
                            "finite/1",
                            format!("{}/{vf}", s.mean),
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}

/// Checks that `frame` is exactly one zstd frame and, if its header declares a content size,
/// that the size is `want`. Cheap: reads only frame and block headers.
pub(crate) fn check_zstd_frame(frame: &[u8], want: u64) -> std::result::Result<(), String> {
    let n = zstd::zstd_safe::find_frame_compressed_size(frame).map_err(|code| {
        format!(
            "not a zstd frame ({})",
            zstd::zstd_safe::get_error_name(code)
        )
    })?;
    if n != frame.len() {
        return Err(format!(
            "expected exactly one zstd frame of {} bytes, found a frame of {n} bytes",
            frame.len()
        ));
    }
    match zstd::zstd_safe::get_frame_content_size(frame) {
        Ok(Some(size)) if size != want => Err(format!(
            "zstd frame declares {size} decoded bytes, expected {want}"
        )),
        Ok(_) => Ok(()),
        Err(_) => Err("zstd frame header is corrupt".into()),
    }
}
