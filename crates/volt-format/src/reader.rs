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
        Limits { max_metadata_bytes: 16 << 20, max_nodes: crate::geometry::MAX_NODES }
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

fn range(what: &str, off: u64, len: u64, file_len: u64) -> Result<std::ops::Range<usize>> {
    let end = off.checked_add(len).ok_or_else(|| {
        FormatError::malformed(format!("{what} range"), "offset + length < 2^64", off)
    })?;
    if end > file_len {
        return Err(FormatError::malformed(
            format!("{what} range"),
            format!("within the file ({file_len} bytes)"),
            format!("{off}..{end}"),
        ));
    }
    Ok(off as usize..end as usize)
}

impl VoltIndex {
    /// Parses with default [`Limits`].
    pub fn parse(bytes: &[u8]) -> Result<VoltIndex> {
        VoltIndex::parse_with_limits(bytes, &Limits::default())
    }

    /// Parses and validates header, metadata, node table and brick table.
    pub fn parse_with_limits(bytes: &[u8], limits: &Limits) -> Result<VoltIndex> {
        let header = Header::parse(bytes)?;
        let file_len = bytes.len() as u64;
        if header.file_len != file_len {
            return Err(FormatError::malformed(
                "file length (truncated or appended to?)",
                header.file_len,
                file_len,
            ));
        }
        if header.meta_len > limits.max_metadata_bytes {
            return Err(FormatError::limit(
                "metadata bytes",
                limits.max_metadata_bytes,
                header.meta_len,
            ));
        }
        if header.node_count > limits.max_nodes {
            return Err(FormatError::limit("nodes", limits.max_nodes, header.node_count));
        }
        if header.brick_count != header.node_count {
            return Err(FormatError::malformed(
                "header.brick_count",
                header.node_count,
                header.brick_count,
            ));
        }
        let meta_r = range("metadata", header.meta_offset, header.meta_len, file_len)?;
        let nodes_len = header.node_count.checked_mul(table::NODE_LEN as u64).ok_or_else(|| {
            FormatError::limit("node table bytes", u64::MAX, header.node_count)
        })?;
        let nodes_r = range("node table", header.nodes_offset, nodes_len, file_len)?;
        let bricks_len = header.brick_count * table::BRICK_LEN as u64;
        let bricks_r = range("brick table", header.bricks_offset, bricks_len, file_len)?;
        let payload_r = range("payload section", header.payload_offset, header.payload_len, file_len)?;
        if header.payload_offset % table::PAGE != 0 || header.payload_offset < table::HEADER_LEN as u64 {
            return Err(FormatError::malformed(
                "header.payload_offset",
                format!("a multiple of {} past the header", table::PAGE),
                header.payload_offset,
            ));
        }
        let mut h = Xxh3::new();
        h.update(&bytes[meta_r.clone()]);
        h.update(&bytes[nodes_r.clone()]);
        h.update(&bytes[bricks_r.clone()]);
        let sum = h.digest();
        if sum != header.tables_checksum {
            return Err(FormatError::Checksum {
                what: "metadata and tables".into(),
                expected: header.tables_checksum,
                found: sum,
            });
        }
        let meta: Metadata = serde_json::from_slice(&bytes[meta_r]).map_err(|e| {
            FormatError::Metadata { line: e.line(), column: e.column(), message: e.to_string() }
        })?;
        check_meta(&meta)?;
        let geometry =
            Geometry::with_max_nodes(meta.dims, meta.brick_size, meta.ghost, header.node_count)
                .map_err(|e| match e {
                    FormatError::Limit { found, .. } => FormatError::malformed(
                        "header.node_count",
                        format!("{found} (the octree of the metadata's dims)"),
                        header.node_count,
                    ),
                    e => e,
                })?;
        if geometry.nodes.len() as u64 != header.node_count {
            return Err(FormatError::malformed(
                "header.node_count",
                geometry.nodes.len(),
                header.node_count,
            ));
        }
        let levels: Vec<[u32; 3]> = geometry.levels.iter().map(|l| l.scale_log2).collect();
        if levels != meta.levels {
            return Err(FormatError::malformed(
                "metadata.levels",
                format!("{levels:?}"),
                format!("{:?}", meta.levels),
            ));
        }
        let nb = &bytes[nodes_r];
        for (i, want) in geometry.nodes.iter().enumerate() {
            let got = table::node_from_bytes(&nb[i * table::NODE_LEN..(i + 1) * table::NODE_LEN])?;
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
        for i in 0..geometry.nodes.len() {
            let e = table::brick_from_bytes(&bb[i * table::BRICK_LEN..(i + 1) * table::BRICK_LEN])
                .map_err(|e| prefix(i, e))?;
            check_brick(&e, full, meta.stored_dtype, &payload_r).map_err(|e| prefix(i, e))?;
            bricks.push(e);
        }
        Ok(VoltIndex { header, meta, geometry, bricks })
    }

    /// Stored bytes of brick `i` (already checked to lie inside the payload section).
    pub fn payload<'a>(&self, bytes: &'a [u8], i: u32) -> &'a [u8] {
        let e = &self.bricks[i as usize];
        &bytes[e.offset as usize..(e.offset + e.stored_len as u64) as usize]
    }

    /// Checks brick `i`'s stored bytes against its checksum.
    pub fn verify_brick(&self, bytes: &[u8], i: u32) -> Result<()> {
        let e = &self.bricks[i as usize];
        if e.kind != BrickKind::Data {
            return Ok(());
        }
        let sum = xxh3_64(self.payload(bytes, i));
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
    /// decompressed, constant bricks filled with their value, empty bricks with NaN.
    pub fn decode_brick(&self, bytes: &[u8], i: u32, out: &mut Vec<u8>) -> Result<()> {
        let e = &self.bricks[i as usize];
        let n = self.brick_bytes();
        out.resize(n, 0);
        let dt = self.meta.stored_dtype;
        match (e.kind, e.codec) {
            (BrickKind::Data, Codec::None) => out.copy_from_slice(self.payload(bytes, i)),
            (BrickKind::Data, Codec::Zstd) => {
                let got = zstd::bulk::decompress_to_buffer(self.payload(bytes, i), &mut out[..])
                    .map_err(|err| FormatError::Codec { brick: i, message: format!("zstd: {err}") })?;
                if got != n {
                    return Err(FormatError::Codec {
                        brick: i,
                        message: format!("zstd frame holds {got} bytes, expected {n}"),
                    });
                }
            }
            (BrickKind::Empty, _) => fill(out, dt, f64::NAN),
            (BrickKind::Constant, _) => fill(out, dt, e.stats.min),
        }
        Ok(())
    }
}

/// Writes `v` into every voxel of `out`, converted to `dt` (NaN only for float types).
pub fn fill(out: &mut [u8], dt: DType, v: f64) {
    let bytes: Vec<u8> = match dt {
        DType::U8 => vec![v as u8],
        DType::U16 => (v as u16).to_le_bytes().to_vec(),
        DType::I16 => (v as i16).to_le_bytes().to_vec(),
        DType::U32 => (v as u32).to_le_bytes().to_vec(),
        DType::F32 => (v as f32).to_le_bytes().to_vec(),
        DType::F64 => v.to_le_bytes().to_vec(),
    };
    for c in out.chunks_exact_mut(bytes.len()) {
        c.copy_from_slice(&bytes);
    }
}

fn prefix(i: usize, e: FormatError) -> FormatError {
    match e {
        FormatError::Malformed { field, expected, found } => {
            FormatError::Malformed { field: format!("brick {i}: {field}"), expected, found }
        }
        e => e,
    }
}

fn check_meta(m: &Metadata) -> Result<()> {
    for a in 0..3 {
        if !(m.spacing[a].is_finite() && m.spacing[a] > 0.0) {
            return Err(FormatError::malformed("metadata.spacing", "finite and > 0", m.spacing[a]));
        }
        if !m.origin[a].is_finite() {
            return Err(FormatError::malformed("metadata.origin", "finite", m.origin[a]));
        }
    }
    if let Some([lo, hi]) = m.value_range {
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            return Err(FormatError::malformed(
                "metadata.value_range",
                "finite lo <= hi",
                format!("[{lo}, {hi}]"),
            ));
        }
    }
    let total: u64 = m.dims.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d)).unwrap_or(u64::MAX);
    if m.valid_voxels > total {
        return Err(FormatError::malformed(
            "metadata.valid_voxels",
            format!("<= {total}"),
            m.valid_voxels,
        ));
    }
    Ok(())
}

fn check_brick(e: &BrickEntry, full: u64, dt: DType, payload: &std::ops::Range<usize>) -> Result<()> {
    let s = &e.stats;
    if !(0.0..=1.0).contains(&s.valid_fraction) {
        return Err(FormatError::malformed("valid_fraction", "0..=1", s.valid_fraction));
    }
    match e.kind {
        BrickKind::Data => {
            let end = e.offset.checked_add(e.stored_len as u64).unwrap_or(u64::MAX);
            if e.stored_len == 0 || e.offset < payload.start as u64 || end > payload.end as u64 {
                return Err(FormatError::malformed(
                    "payload range",
                    format!("non-empty, inside {}..{}", payload.start, payload.end),
                    format!("{}..{}", e.offset, end),
                ));
            }
            match e.codec {
                Codec::None => {
                    if e.stored_len as u64 != full {
                        return Err(FormatError::malformed("stored_len", full, e.stored_len));
                    }
                    if e.offset % table::PAGE != 0 {
                        return Err(FormatError::malformed(
                            "payload offset",
                            format!("a multiple of {}", table::PAGE),
                            e.offset,
                        ));
                    }
                }
                Codec::Zstd => {
                    let bound = full + full / 128 + (1 << 16);
                    if e.stored_len as u64 > bound {
                        return Err(FormatError::malformed(
                            "stored_len",
                            format!("<= {bound} (zstd bound)"),
                            e.stored_len,
                        ));
                    }
                }
            }
        }
        BrickKind::Empty | BrickKind::Constant => {
            if e.offset != 0 || e.stored_len != 0 || e.checksum != 0 {
                return Err(FormatError::malformed(
                    "payload of a brick that stores none",
                    "offset, length and checksum 0",
                    format!("{}, {}, {:#x}", e.offset, e.stored_len, e.checksum),
                ));
            }
            if e.kind == BrickKind::Empty && !dt.is_float() {
                return Err(FormatError::malformed(
                    "brick kind",
                    format!("data or constant ({dt} cannot hold missing voxels)"),
                    "empty",
                ));
            }
            if e.kind == BrickKind::Constant && !(s.min.is_finite() && s.min == s.max) {
                return Err(FormatError::malformed(
                    "constant brick min/max",
                    "finite and equal",
                    format!("{}/{}", s.min, s.max),
                ));
            }
        }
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
        Ok(VoltFile { bytes, index: VoltIndex::parse(bytes)? })
    }
}
