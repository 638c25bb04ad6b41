//! The validating reader. It works over any `&[u8]` (a mapping or a `Vec`), checks the magic
//! first, and validates every offset and length with checked arithmetic against the file
//! length before it touches the bytes they point to.

use xxhash_rust::xxh3::{xxh3_64, Xxh3};

use crate::dtype::DType;
use crate::error::{FormatError, Result};
use crate::geometry::Geometry;
use crate::meta::Metadata;
use crate::table::{self, BrickEntry, BrickKind, Codec, Header};

/// Caps on what a file may make the reader allocate.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Largest metadata block accepted.
    pub max_metadata_bytes: u64,
    /// Largest node count accepted.
    pub max_nodes: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_metadata_bytes: 16 << 20,
            max_nodes: crate::geometry::MAX_NODES,
        }
    }
}

/// Everything parsed from a file, owning no file bytes (so it can live beside a mapping).
#[derive(Clone, Debug)]
pub struct VoltIndex {
    /// Fixed header.
    pub header: Header,
    /// Metadata block.
    pub meta: Metadata,
    /// Geometry recomputed from the metadata and checked against the node table.
    pub geometry: Geometry,
    /// Brick table, indexed like the nodes.
    pub bricks: Vec<BrickEntry>,
}

/// `off + len` as a range of `bytes`, or an error naming `what`, if it overflows or runs past
/// the file. The only way the reader turns file values into slice bounds.
fn range(what: &str, off: u64, len: u64, file_len: u64) -> Result<std::ops::Range<usize>> {
    let end = off.checked_add(len).ok_or_else(|| {
        FormatError::malformed(
            format!("{what} range"),
            "offset + length < 2^64",
            format!("{off} + {len}"),
        )
    })?;
    if end > file_len {
        return Err(FormatError::malformed(
            format!("{what} range"),
            format!("within the file ({file_len} bytes)"),
            format!("{off}..{end}"),
        ));
    }
    // usize is 64 bits on every target Volt supports (see the crate docs), so these casts
    // cannot truncate once `end <= file_len = bytes.len()`.
    Ok(off as usize..end as usize)
}

/// `x` rounded up to a multiple of `a`, or `None` on overflow.
fn align_up(x: u64, a: u64) -> Option<u64> {
    x.checked_next_multiple_of(a)
}

/// Fails unless `field` (at `offset`) is where the layout puts it.
fn expect_offset(field: &str, want: Option<u64>, rule: &str, found: u64) -> Result<()> {
    match want {
        Some(w) if w == found => Ok(()),
        Some(w) => Err(FormatError::malformed(
            field,
            format!("{w} ({rule})"),
            found,
        )),
        None => Err(FormatError::malformed(
            field,
            rule,
            format!("{found} (overflow)"),
        )),
    }
}

/// Fails unless `bytes[r]` is all zero (padding the writer zero-fills).
fn zero_padding(what: &str, bytes: &[u8], r: std::ops::Range<usize>) -> Result<()> {
    let start = r.start;
    match bytes[r].iter().position(|&b| b != 0) {
        None => Ok(()),
        Some(k) => Err(FormatError::malformed(
            what,
            "all zero",
            format!("{:#04x} at byte {}", bytes[start + k], start + k),
        )),
    }
}

impl VoltIndex {
    /// Parses with default [`Limits`].
    pub fn parse(bytes: &[u8]) -> Result<VoltIndex> {
        VoltIndex::parse_with_limits(bytes, &Limits::default())
    }

    /// Parses and validates header, layout, metadata, node table and brick table
    /// (`docs/FORMAT.md`, "What the reader checks"). Never panics, and allocates at most in
    /// proportion to `bytes.len()` (and never more than the limits allow) whatever the bytes.
    /// Payloads are not read: [`VoltIndex::verify_brick`] and [`VoltIndex::decode_brick`]
    /// check them one at a time.
    pub fn parse_with_limits(bytes: &[u8], limits: &Limits) -> Result<VoltIndex> {
        let header = Header::parse(bytes)?;
        let h = &header;
        let file_len = bytes.len() as u64;
        if h.file_len != file_len {
            return Err(FormatError::malformed(
                "header.file_len (file truncated or appended to?)",
                h.file_len,
                file_len,
            ));
        }
        if h.meta_len > limits.max_metadata_bytes {
            return Err(FormatError::limit(
                "metadata bytes",
                limits.max_metadata_bytes,
                h.meta_len,
            ));
        }
        if h.node_count > limits.max_nodes {
            return Err(FormatError::limit("nodes", limits.max_nodes, h.node_count));
        }
        if h.brick_count != h.node_count {
            return Err(FormatError::malformed(
                "header.brick_count",
                format!("{} (= header.node_count)", h.node_count),
                h.brick_count,
            ));
        }
        // Layout: header page, payload section, metadata, node table, brick table, end of file,
        // each where the previous one ends (tables rounded up to 8 bytes), so that every byte
        // outside the payload section is either checksummed or checked to be zero padding.
        if h.payload_offset < table::PAGE || h.payload_offset % table::PAGE != 0 {
            return Err(FormatError::malformed(
                "header.payload_offset",
                format!("a non-zero multiple of {}", table::PAGE),
                h.payload_offset,
            ));
        }
        if h.payload_len % table::PAGE != 0 {
            return Err(FormatError::malformed(
                "header.payload_len",
                format!("a multiple of {}", table::PAGE),
                h.payload_len,
            ));
        }
        let payload_r = range("payload section", h.payload_offset, h.payload_len, file_len)?;
        zero_padding(
            "header page padding",
            bytes,
            table::HEADER_LEN..h.payload_offset as usize,
        )?;
        expect_offset(
            "header.meta_offset",
            Some(payload_r.end as u64),
            "payload_offset + payload_len",
            h.meta_offset,
        )?;
        let meta_r = range("metadata", h.meta_offset, h.meta_len, file_len)?;
        expect_offset(
            "header.nodes_offset",
            align_up(meta_r.end as u64, table::TABLE_ALIGN),
            "end of metadata rounded up to 8",
            h.nodes_offset,
        )?;
        let nodes_len = h
            .node_count
            .checked_mul(table::NODE_LEN as u64)
            .ok_or_else(|| FormatError::limit("node table bytes", u64::MAX, h.node_count))?;
        let nodes_r = range("node table", h.nodes_offset, nodes_len, file_len)?;
        zero_padding("padding after metadata", bytes, meta_r.end..nodes_r.start)?;
        expect_offset(
            "header.bricks_offset",
            align_up(nodes_r.end as u64, table::TABLE_ALIGN),
            "end of node table rounded up to 8",
            h.bricks_offset,
        )?;
        let bricks_len = h
            .brick_count
            .checked_mul(table::BRICK_LEN as u64)
            .ok_or_else(|| FormatError::limit("brick table bytes", u64::MAX, h.brick_count))?;
        let bricks_r = range("brick table", h.bricks_offset, bricks_len, file_len)?;
        zero_padding(
            "padding after node table",
            bytes,
            nodes_r.end..bricks_r.start,
        )?;
        if bricks_r.end as u64 != file_len {
            return Err(FormatError::malformed(
                "file length",
                format!("{} (end of the brick table)", bricks_r.end),
                file_len,
            ));
        }

        let mut sum = Xxh3::new();
        sum.update(&bytes[meta_r.clone()]);
        sum.update(&bytes[nodes_r.clone()]);
        sum.update(&bytes[bricks_r.clone()]);
        let sum = sum.digest();
        if sum != h.tables_checksum {
            return Err(FormatError::Checksum {
                what: "metadata and tables".into(),
                expected: h.tables_checksum,
                found: sum,
            });
        }

        // serde_json limits nesting to 128 levels, so hostile JSON cannot exhaust the stack;
        // everything it allocates is bounded by the metadata length, itself limited above.
        let meta: Metadata =
            serde_json::from_slice(&bytes[meta_r]).map_err(|e| FormatError::Metadata {
                line: e.line(),
                column: e.column(),
                message: e.to_string(),
            })?;
        meta.validate()?;
        // The node table's length (checked against the file above) bounds the tree we build.
        let geometry =
            Geometry::with_max_nodes(meta.dims, meta.brick_size, meta.ghost, h.node_count)
                .map_err(|e| match e {
                    FormatError::Limit { what, found, .. } if what == "nodes" => {
                        FormatError::malformed(
                            "header.node_count",
                            format!("{found} (the octree of the metadata's dims)"),
                            h.node_count,
                        )
                    }
                    e => e,
                })?;
        if geometry.nodes.len() as u64 != h.node_count {
            return Err(FormatError::malformed(
                "header.node_count",
                format!(
                    "{} (the octree of the metadata's dims)",
                    geometry.nodes.len()
                ),
                h.node_count,
            ));
        }
        meta.check_geometry(&geometry)?;
        let nb = &bytes[nodes_r];
        for (i, (want, raw)) in geometry
            .nodes
            .iter()
            .zip(nb.chunks_exact(table::NODE_LEN))
            .enumerate()
        {
            let got = table::node_from_bytes(raw).map_err(|e| prefix("node", i, e))?;
            if got != *want {
                return Err(FormatError::malformed(
                    format!("node {i}"),
                    format!("{want:?}"),
                    format!("{got:?}"),
                ));
            }
        }
        let bb = &bytes[bricks_r];
        let full = geometry.brick_voxels() as u64 * meta.stored_dtype.size() as u64;
        let mut bricks = Vec::with_capacity(geometry.nodes.len());
        let mut any_zstd = false;
        for (i, raw) in bb.chunks_exact(table::BRICK_LEN).enumerate() {
            let e = table::brick_from_bytes(raw).map_err(|e| prefix("brick", i, e))?;
            e.validate(full, meta.stored_dtype, meta.missing_code())
                .map_err(|e| prefix("brick", i, e))?;
            if e.kind == BrickKind::Data {
                check_payload_offset(&e, &payload_r).map_err(|e| prefix("brick", i, e))?;
            }
            any_zstd |= e.kind == BrickKind::Data && e.codec == Codec::Zstd;
            bricks.push(e);
        }
        if any_zstd != (h.flags & table::FLAG_COMPRESSED != 0) {
            return Err(FormatError::malformed(
                "header.flags bit 0 (compressed)",
                format!("{} (whether any brick is zstd)", any_zstd as u8),
                (h.flags & table::FLAG_COMPRESSED != 0) as u8,
            ));
        }
        let coded = meta.missing_code().is_some();
        if coded != (h.flags & table::FLAG_MISSING_CODE != 0) {
            return Err(FormatError::malformed(
                "header.flags bit 1 (missing code)",
                format!(
                    "{} (whether the metadata has quantization.missing_code)",
                    coded as u8
                ),
                (h.flags & table::FLAG_MISSING_CODE != 0) as u8,
            ));
        }
        Ok(VoltIndex {
            header,
            meta,
            geometry,
            bricks,
        })
    }

    /// Brick table entry `i`, or a misuse error if there is no brick `i`.
    pub fn entry(&self, i: u32) -> Result<&BrickEntry> {
        self.bricks.get(i as usize).ok_or_else(|| {
            FormatError::Misuse(format!(
                "brick {i} does not exist ({} bricks)",
                self.bricks.len()
            ))
        })
    }

    /// Stored bytes of brick `i` (empty for bricks that store nothing), or an error if there is
    /// no brick `i` or `bytes` is too short to be the file this index was parsed from.
    pub fn try_payload<'a>(&self, bytes: &'a [u8], i: u32) -> Result<&'a [u8]> {
        let e = self.entry(i)?;
        let end = e.offset.saturating_add(e.stored_len as u64);
        usize::try_from(end)
            .ok()
            .and_then(|end| bytes.get(e.offset as usize..end))
            .ok_or_else(|| {
                FormatError::Misuse(format!(
                    "brick {i}: payload {}..{end} lies outside the {} bytes given \
                     (not the file this index was parsed from?)",
                    e.offset,
                    bytes.len()
                ))
            })
    }

    /// Stored bytes of brick `i` (already checked to lie inside the payload section).
    ///
    /// # Panics
    /// If there is no brick `i` or `bytes` is not the file this index was parsed from;
    /// [`VoltIndex::try_payload`] returns an error instead.
    pub fn payload<'a>(&self, bytes: &'a [u8], i: u32) -> &'a [u8] {
        match self.try_payload(bytes, i) {
            Ok(p) => p,
            Err(e) => panic!("{e}"),
        }
    }

    /// Checks brick `i`'s stored bytes against its checksum (bricks that store nothing pass).
    /// Never panics: a missing brick or a short `bytes` is an error.
    pub fn verify_brick(&self, bytes: &[u8], i: u32) -> Result<()> {
        let e = self.entry(i)?;
        if e.kind != BrickKind::Data {
            return Ok(());
        }
        let sum = xxh3_64(self.try_payload(bytes, i)?);
        if sum != e.checksum {
            return Err(FormatError::Checksum {
                what: format!("brick {i}"),
                expected: e.checksum,
                found: sum,
            });
        }
        Ok(())
    }

    /// Bytes of one decoded brick (`B³ · stored dtype size`).
    pub fn brick_bytes(&self) -> usize {
        self.geometry.brick_voxels() * self.meta.stored_dtype.size()
    }

    /// Decodes brick `i` into `out` (resized to [`VoltIndex::brick_bytes`]): payloads are
    /// decompressed, constant bricks filled with their value, empty bricks with NaN (with the
    /// missing code, in a file of an integer type that has one: `quantization.missing_code`).
    /// Never panics, and allocates nothing beyond `out` and zstd's decoding context, whatever
    /// the payload holds: a zstd frame that declares or produces a different size is an error.
    /// It does not verify the checksum (see [`VoltIndex::verify_brick`]).
    pub fn decode_brick(&self, bytes: &[u8], i: u32, out: &mut Vec<u8>) -> Result<()> {
        let e = *self.entry(i)?;
        let n = self.brick_bytes();
        let dt = self.meta.stored_dtype;
        let codec_err = |message: String| FormatError::Codec { brick: i, message };
        match (e.kind, e.codec) {
            (BrickKind::Data, Codec::None) => {
                let p = self.try_payload(bytes, i)?;
                if p.len() != n {
                    return Err(codec_err(format!(
                        "raw payload of {} bytes, expected {n}",
                        p.len()
                    )));
                }
                out.clear();
                out.extend_from_slice(p);
            }
            (BrickKind::Data, Codec::Zstd) => {
                let p = self.try_payload(bytes, i)?;
                table::check_zstd_frame(p, n as u64).map_err(codec_err)?;
                out.resize(n, 0);
                // Decoding straight into the `n`-byte buffer: zstd fails (dstSize_tooSmall)
                // rather than write or allocate past it, whatever the frame claims.
                let got = zstd::bulk::decompress_to_buffer(p, &mut out[..])
                    .map_err(|err| codec_err(format!("zstd: {err}")))?;
                if got != n {
                    return Err(codec_err(format!(
                        "zstd frame holds {got} bytes, expected {n}"
                    )));
                }
            }
            (BrickKind::Empty, _) => {
                out.resize(n, 0);
                // The reader admits empty bricks of an integer type only with a missing code.
                let missing = match self.meta.missing_code() {
                    Some(code) if !dt.is_float() => code as f64,
                    _ => f64::NAN,
                };
                fill(out, dt, missing)
            }
            (BrickKind::Constant, _) => {
                out.resize(n, 0);
                fill(out, dt, e.stats.min)
            }
        }
        Ok(())
    }
}

/// Writes `v` into every voxel of `out`, converted to `dt` with Rust's `as` (saturating;
/// NaN becomes 0 for integer types). A trailing partial voxel of `out` is left alone.
pub fn fill(out: &mut [u8], dt: DType, v: f64) {
    let mut voxel = [0u8; 8];
    let bytes: &[u8] = match dt {
        DType::U8 => &[v as u8],
        DType::U16 => {
            voxel[..2].copy_from_slice(&(v as u16).to_le_bytes());
            &voxel[..2]
        }
        DType::I16 => {
            voxel[..2].copy_from_slice(&(v as i16).to_le_bytes());
            &voxel[..2]
        }
        DType::U32 => {
            voxel[..4].copy_from_slice(&(v as u32).to_le_bytes());
            &voxel[..4]
        }
        DType::F32 => {
            voxel[..4].copy_from_slice(&(v as f32).to_le_bytes());
            &voxel[..4]
        }
        DType::F64 => {
            voxel.copy_from_slice(&v.to_le_bytes());
            &voxel[..]
        }
    };
    for c in out.chunks_exact_mut(bytes.len()) {
        c.copy_from_slice(bytes);
    }
}

/// Names the record in a [`FormatError::Malformed`] from a table entry parser.
fn prefix(what: &str, i: usize, e: FormatError) -> FormatError {
    match e {
        FormatError::Malformed {
            field,
            expected,
            found,
        } => FormatError::Malformed {
            field: format!("{what} {i}: {field}"),
            expected,
            found,
        },
        e => e,
    }
}

/// A data brick's payload must be aligned for its codec and lie inside the payload section.
fn check_payload_offset(e: &BrickEntry, payload: &std::ops::Range<usize>) -> Result<()> {
    let end = e.offset.saturating_add(e.stored_len as u64);
    if e.offset < payload.start as u64 || end > payload.end as u64 {
        return Err(FormatError::malformed(
            "payload range",
            format!(
                "inside the payload section {}..{}",
                payload.start, payload.end
            ),
            format!("{}..{end}", e.offset),
        ));
    }
    let align = match e.codec {
        Codec::None => table::PAGE,
        Codec::Zstd => table::COMPRESSED_ALIGN,
    };
    if e.offset % align != 0 {
        return Err(FormatError::malformed(
            "payload offset",
            format!("a multiple of {align}"),
            e.offset,
        ));
    }
    Ok(())
}

/// A parsed file over borrowed bytes.
pub struct VoltFile<'a> {
    /// The whole file.
    pub bytes: &'a [u8],
    /// What was parsed from it.
    pub index: VoltIndex,
}

impl<'a> VoltFile<'a> {
    /// Parses `bytes` with default limits.
    pub fn parse(bytes: &'a [u8]) -> Result<VoltFile<'a>> {
        Ok(VoltFile {
            bytes,
            index: VoltIndex::parse(bytes)?,
        })
    }
}
