//! Shared helpers: deterministic sample volumes written through `VoltWriter`, and surgery on
//! file bytes (split into sections, reassemble with the writer's layout, reseal checksums) so
//! that tests can craft files whose checksums are right but whose contents are hostile.

use std::path::Path;

use volt_format::reader::fill;
use volt_format::table::{self, Header};
use volt_format::{
    BrickKind, BrickStats, Codec, DType, Geometry, Metadata, MissingPolicy, Provenance,
    Quantization, VoltWriter,
};

/// What to build.
#[derive(Clone, Copy, Debug)]
pub struct Spec {
    pub dims: [u64; 3],
    pub brick: u32,
    pub ghost: u32,
    pub dtype: DType,
}

/// One brick as handed to the writer, and what decoding it must give back.
pub struct Brick {
    pub kind: BrickKind,
    pub codec: Codec,
    pub stats: BrickStats,
    pub payload: Vec<u8>,
    pub decoded: Vec<u8>,
}

/// A sample volume: geometry, metadata and every brick.
pub struct Sample {
    pub geometry: Geometry,
    pub dtype: DType,
    pub meta: Metadata,
    pub bricks: Vec<Brick>,
}

/// Source value at voxel `g` of level `level` (NaN marks missing voxels of float volumes).
fn value(dt: DType, level: u64, g: [u64; 3]) -> f64 {
    let v = ((g[0] + 3 * g[1] + 7 * g[2] + 11 * level) % 251) as f64;
    if dt.is_float() {
        if (g[0] + g[1] + g[2]) % 13 == 0 {
            f64::NAN
        } else {
            v * 0.25
        }
    } else {
        v
    }
}

fn push(out: &mut Vec<u8>, dt: DType, v: f64) {
    match dt {
        DType::U8 => out.push(v as u8),
        DType::U16 => out.extend_from_slice(&(v as u16).to_le_bytes()),
        DType::I16 => out.extend_from_slice(&(v as i16).to_le_bytes()),
        DType::U32 => out.extend_from_slice(&(v as u32).to_le_bytes()),
        DType::F32 => out.extend_from_slice(&(v as f32).to_le_bytes()),
        DType::F64 => out.extend_from_slice(&v.to_le_bytes()),
    }
}

/// The stored voxels of node `i` as FORMAT.md describes them: `B³`, x fastest, the core at
/// `coord · core`, a ghost border of `G` on every side, coordinates outside the level clamped
/// to its edge (so ghosts at the volume boundary and core voxels past the level's extent
/// repeat the edge voxel). Also returns the statistics of that content.
fn brick_content(g: &Geometry, dt: DType, i: u32) -> (Vec<u8>, BrickStats) {
    let n = g.nodes[i as usize];
    let lv = &g.levels[n.level as usize];
    let (b, ghost, core) = (g.brick as i64, g.ghost as i64, g.core() as i64);
    let mut out = Vec::with_capacity(g.brick_voxels() * dt.size());
    let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut sum, mut valid_core, mut core_count) = (0.0, 0u64, 0u64);
    for z in 0..b {
        for y in 0..b {
            for x in 0..b {
                let local = [x, y, z];
                let gc: [u64; 3] = std::array::from_fn(|a| {
                    let c = n.coord[a] as i64 * core + local[a] - ghost;
                    c.clamp(0, lv.dims[a] as i64 - 1) as u64
                });
                let v = value(dt, n.level as u64, gc);
                push(&mut out, dt, v);
                let in_core = local.iter().all(|&c| c >= ghost && c < b - ghost);
                if in_core {
                    core_count += 1;
                }
                if !v.is_nan() {
                    min = min.min(v);
                    max = max.max(v);
                    if in_core {
                        sum += v;
                        valid_core += 1;
                    }
                }
            }
        }
    }
    let mean = if valid_core == 0 {
        f64::NAN
    } else {
        sum / valid_core as f64
    };
    let level = n.level as f64;
    let stats = BrickStats {
        min,
        max,
        mean,
        valid_fraction: valid_core as f32 / core_count as f32,
        err_max: 0.5 * level,
        err_rms: 0.25 * level,
    };
    (out, stats)
}

/// Builds a sample with every kind of brick: by node index mod 4, raw data, zstd data,
/// empty (float types; constant otherwise) and constant.
pub fn sample(spec: Spec) -> Sample {
    let g = Geometry::new(spec.dims, spec.brick, spec.ghost).expect("geometry");
    let dt = spec.dtype;
    let full = g.brick_voxels() * dt.size();
    let mut bricks = Vec::new();
    for i in 0..g.nodes.len() as u32 {
        let (content, stats) = brick_content(&g, dt, i);
        let kind = match i % 4 {
            // A brick with no valid voxel stores nothing.
            _ if stats.min.is_infinite() => BrickKind::Empty,
            0 | 1 => BrickKind::Data,
            2 if dt.is_float() => BrickKind::Empty,
            _ => BrickKind::Constant,
        };
        let brick = match kind {
            BrickKind::Data if i % 4 == 0 => Brick {
                kind,
                codec: Codec::None,
                stats,
                payload: content.clone(),
                decoded: content,
            },
            BrickKind::Data => Brick {
                kind,
                codec: Codec::Zstd,
                stats,
                payload: zstd::bulk::compress(&content, 3).expect("zstd"),
                decoded: content,
            },
            BrickKind::Empty => {
                let mut decoded = vec![0u8; full];
                fill(&mut decoded, dt, f64::NAN);
                Brick {
                    kind,
                    codec: Codec::None,
                    stats: BrickStats {
                        min: f64::NAN,
                        max: f64::NAN,
                        mean: f64::NAN,
                        valid_fraction: 0.0,
                        err_max: 0.0,
                        err_rms: 0.0,
                    },
                    payload: Vec::new(),
                    decoded,
                }
            }
            BrickKind::Constant => {
                let c = (i % 7) as f64 + 1.0;
                let mut decoded = vec![0u8; full];
                fill(&mut decoded, dt, c);
                Brick {
                    kind,
                    codec: Codec::None,
                    stats: BrickStats {
                        min: c,
                        max: c,
                        mean: c,
                        valid_fraction: 1.0,
                        err_max: 0.125,
                        err_rms: 0.0625,
                    },
                    payload: Vec::new(),
                    decoded,
                }
            }
        };
        bricks.push(brick);
    }
    let meta = Metadata {
        dims: spec.dims,
        source_dtype: if dt.is_float() {
            DType::F64
        } else {
            DType::F32
        },
        stored_dtype: dt,
        spacing: [1.5, 0.1, 9.96921e36],
        origin: [0.0, -10.25, 1e-300],
        brick_size: spec.brick,
        ghost: spec.ghost,
        levels: g.levels.iter().map(|l| l.scale_log2).collect(),
        value_range: Some([0.25, 62.5]),
        valid_voxels: g.voxel_count() - 1,
        missing: MissingPolicy {
            nan: dt.is_float(),
            fill_values: vec![1e20, 9.96921e36, -999.0],
        },
        quantization: (!dt.is_float()).then_some(Quantization {
            scale: 0.1,
            offset: -273.15,
            max_error: 0.05,
            missing_code: None,
        }),
        provenance: Provenance {
            source_name: "sample.raw".into(),
            source_format: "synth".into(),
            source_size: 0,
            tool: "volt-format tests".into(),
            options: serde_json::json!({ "brick": spec.brick, "nested": [1, [2, [3]]] }),
        },
        axes: Some(serde_json::json!({ "z": { "name": "depth", "units": "m" } })),
    };
    Sample {
        geometry: g,
        dtype: dt,
        meta,
        bricks,
    }
}

/// Writes `s` to `path` through `VoltWriter`, bricks in a scrambled order (as parallel
/// workers would deliver them).
pub fn write(s: &Sample, path: &Path) -> volt_format::FinishReport {
    let w = VoltWriter::create(path, s.geometry.clone(), s.dtype, false).expect("create");
    let n = s.bricks.len() as u32;
    // 7 is coprime with every count below that is not a multiple of 7; fall back to reverse.
    let order: Vec<u32> = if n % 7 != 0 {
        (0..n).map(|k| (k * 7) % n).collect()
    } else {
        (0..n).rev().collect()
    };
    for i in order {
        let b = &s.bricks[i as usize];
        w.write_brick(i, b.kind, b.codec, b.stats, &b.payload)
            .expect("write_brick");
    }
    w.finish(&s.meta).expect("finish")
}

/// The bytes of `s` written to a temporary file.
pub fn bytes_of(s: &Sample) -> Vec<u8> {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("sample.volt");
    write(s, &path);
    std::fs::read(&path).expect("read back")
}

/// The small float volume the hostile-input tests mutate (29 nodes, about 40 KiB).
pub fn small_f32() -> Spec {
    Spec {
        dims: [13, 9, 6],
        brick: 8,
        ghost: 2,
        dtype: DType::F32,
    }
}

// ---- byte surgery -----------------------------------------------------------------------

/// Header field offsets (FORMAT.md, "Header").
pub mod off {
    pub const MAJOR: usize = 8;
    pub const MINOR: usize = 10;
    pub const FLAGS: usize = 12;
    pub const HEADER_LEN: usize = 16;
    pub const META_OFFSET: usize = 24;
    pub const META_LEN: usize = 32;
    pub const NODES_OFFSET: usize = 40;
    pub const NODE_COUNT: usize = 48;
    pub const BRICKS_OFFSET: usize = 56;
    pub const BRICK_COUNT: usize = 64;
    pub const PAYLOAD_OFFSET: usize = 72;
    pub const PAYLOAD_LEN: usize = 80;
    pub const FILE_LEN: usize = 88;
    pub const TABLES_CHECKSUM: usize = 96;
    pub const CHECKSUM: usize = 120;
}

pub fn get_u64(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}
pub fn set_u64(b: &mut [u8], o: usize, v: u64) {
    b[o..o + 8].copy_from_slice(&v.to_le_bytes());
}
pub fn set_u16(b: &mut [u8], o: usize, v: u16) {
    b[o..o + 2].copy_from_slice(&v.to_le_bytes());
}
pub fn set_u32(b: &mut [u8], o: usize, v: u32) {
    b[o..o + 4].copy_from_slice(&v.to_le_bytes());
}

/// Recomputes the header checksum over bytes 0..120.
pub fn reseal_header(b: &mut [u8]) {
    let sum = xxhash_rust::xxh3::xxh3_64(&b[..off::CHECKSUM]);
    set_u64(b, off::CHECKSUM, sum);
}

/// A valid file cut into its sections.
#[derive(Clone)]
pub struct Parts {
    /// Header page and payload section: bytes `0..meta_offset`.
    pub head_and_payload: Vec<u8>,
    /// Metadata JSON bytes.
    pub meta: Vec<u8>,
    /// Node table bytes.
    pub nodes: Vec<u8>,
    /// Brick table bytes.
    pub bricks: Vec<u8>,
}

impl Parts {
    pub fn split(b: &[u8]) -> Parts {
        let h = Header::parse(b).expect("valid header");
        let r = |o: u64, l: u64| b[o as usize..(o + l) as usize].to_vec();
        Parts {
            head_and_payload: b[..h.meta_offset as usize].to_vec(),
            meta: r(h.meta_offset, h.meta_len),
            nodes: r(h.nodes_offset, h.node_count * table::NODE_LEN as u64),
            bricks: r(h.bricks_offset, h.brick_count * table::BRICK_LEN as u64),
        }
    }

    /// Lays the sections out as the writer does (tables 8-aligned, zero padding), and sets
    /// offsets, lengths, counts, file length and both checksums in the header.
    pub fn assemble(&self) -> Vec<u8> {
        let mut out = self.head_and_payload.clone();
        let meta_offset = out.len() as u64;
        out.extend_from_slice(&self.meta);
        out.resize(out.len().next_multiple_of(8), 0);
        let nodes_offset = out.len() as u64;
        out.extend_from_slice(&self.nodes);
        out.resize(out.len().next_multiple_of(8), 0);
        let bricks_offset = out.len() as u64;
        out.extend_from_slice(&self.bricks);
        let file_len = out.len() as u64;
        let mut sum = xxhash_rust::xxh3::Xxh3::new();
        sum.update(&self.meta);
        sum.update(&self.nodes);
        sum.update(&self.bricks);
        set_u64(&mut out, off::META_OFFSET, meta_offset);
        set_u64(&mut out, off::META_LEN, self.meta.len() as u64);
        set_u64(&mut out, off::NODES_OFFSET, nodes_offset);
        set_u64(
            &mut out,
            off::NODE_COUNT,
            (self.nodes.len() / table::NODE_LEN) as u64,
        );
        set_u64(&mut out, off::BRICKS_OFFSET, bricks_offset);
        set_u64(
            &mut out,
            off::BRICK_COUNT,
            (self.bricks.len() / table::BRICK_LEN) as u64,
        );
        set_u64(&mut out, off::FILE_LEN, file_len);
        set_u64(&mut out, off::TABLES_CHECKSUM, sum.digest());
        reseal_header(&mut out);
        out
    }

    /// The metadata as a JSON value, for editing.
    pub fn meta_json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.meta).expect("metadata JSON")
    }

    /// Replaces the metadata with `v`.
    pub fn set_meta_json(&mut self, v: &serde_json::Value) {
        self.meta = serde_json::to_vec_pretty(v).unwrap();
    }

    /// Brick table entry `i`, mutable.
    pub fn brick_mut(&mut self, i: usize) -> &mut [u8] {
        &mut self.bricks[i * table::BRICK_LEN..(i + 1) * table::BRICK_LEN]
    }
}

/// Parses `bytes` and, when that succeeds, decodes and verifies every brick: the property
/// the hostile tests and the fuzz target check is simply that this returns (any panic fails
/// the test). Returns the parse result and, when Ok, the per-brick verify results.
pub fn exercise(bytes: &[u8]) -> Result<Vec<bool>, volt_format::FormatError> {
    let idx = volt_format::VoltIndex::parse(bytes)?;
    let mut out = Vec::new();
    let mut verified = Vec::with_capacity(idx.bricks.len());
    for i in 0..idx.bricks.len() as u32 {
        let _ = idx.decode_brick(bytes, i, &mut out);
        verified.push(idx.verify_brick(bytes, i).is_ok());
    }
    // Out-of-range indices are errors, not panics.
    let n = idx.bricks.len() as u32;
    assert!(idx.decode_brick(bytes, n, &mut out).is_err());
    assert!(idx.verify_brick(bytes, n).is_err());
    assert!(idx.try_payload(bytes, u32::MAX).is_err());
    Ok(verified)
}
