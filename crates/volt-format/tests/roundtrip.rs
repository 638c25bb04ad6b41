//! Write through `VoltWriter`, read back with `VoltIndex::parse`, compare everything.

use volt_format::table::{self, BrickKind, Codec};
use volt_format::{DType, MappedFile, VoltFile, VoltIndex};

use crate::util::{self, Spec};

fn round_trip(spec: Spec) {
    let s = util::sample(spec);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.volt");
    let report = util::write(&s, &path);

    let map = MappedFile::open(&path).unwrap();
    let bytes = map.bytes();
    assert_eq!(report.file_len, bytes.len() as u64);
    let idx = VoltIndex::parse(bytes).unwrap();

    assert_eq!(idx.meta, s.meta, "metadata round trip");
    assert_eq!(idx.geometry, s.geometry);
    assert_eq!(idx.bricks.len(), s.bricks.len());
    assert_eq!(idx.header.major, table::MAJOR);
    // No 1.1 feature (missing code) in these files: written as 1.0, readable by 1.0 readers.
    assert_eq!(idx.header.minor, 0);
    assert_eq!(idx.header.flags, table::FLAG_COMPRESSED);
    assert_eq!(idx.header.payload_offset, table::PAGE);
    assert_eq!(
        idx.brick_bytes(),
        s.geometry.brick_voxels() * spec.dtype.size()
    );

    let mut payload_bytes = 0;
    let mut out = Vec::new();
    let mut kinds = [0usize; 4];
    for (i, (want, got)) in s.bricks.iter().zip(&idx.bricks).enumerate() {
        let i32 = i as u32;
        assert_eq!(got.kind, want.kind, "brick {i}");
        assert_eq!(got.codec, want.codec, "brick {i}");
        assert_eq!(got.stored_len as usize, want.payload.len(), "brick {i}");
        // NaN-aware comparison of the statistics
        let (a, b) = (got.stats, want.stats);
        for (x, y) in [
            (a.min, b.min),
            (a.max, b.max),
            (a.mean, b.mean),
            (a.err_max, b.err_max),
        ]
        .into_iter()
        .chain([
            (a.err_rms, b.err_rms),
            (a.valid_fraction as f64, b.valid_fraction as f64),
        ]) {
            assert!(
                x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()),
                "brick {i}"
            );
        }
        assert_eq!(
            idx.try_payload(bytes, i32).unwrap(),
            &want.payload[..],
            "brick {i}"
        );
        assert_eq!(idx.payload(bytes, i32), &want.payload[..]);
        idx.verify_brick(bytes, i32).unwrap();
        idx.decode_brick(bytes, i32, &mut out).unwrap();
        assert!(out == want.decoded, "decoded brick {i} differs");
        match (got.kind, got.codec) {
            (BrickKind::Data, Codec::None) => {
                assert_eq!(got.offset % table::PAGE, 0);
                kinds[0] += 1;
            }
            (BrickKind::Data, Codec::Zstd) => {
                assert_eq!(got.offset % table::COMPRESSED_ALIGN, 0);
                kinds[1] += 1;
            }
            (BrickKind::Empty, _) => kinds[2] += 1,
            (BrickKind::Constant, _) => kinds[3] += 1,
        }
        if got.kind == BrickKind::Data {
            payload_bytes += got.stored_len as u64;
            assert!(got.offset >= idx.header.payload_offset);
            assert!(
                got.offset + got.stored_len as u64
                    <= idx.header.payload_offset + idx.header.payload_len
            );
        } else {
            assert_eq!((got.offset, got.stored_len, got.checksum), (0, 0, 0));
        }
    }
    assert_eq!(report.payload_bytes, payload_bytes);
    assert!(kinds[0] > 0 && kinds[1] > 0 && kinds[3] > 0, "{kinds:?}");
    assert_eq!(kinds[2] > 0, spec.dtype.is_float(), "{kinds:?}");

    // Decoding reuses and resizes the caller's buffer either way.
    let mut big = vec![7u8; 3 * idx.brick_bytes()];
    idx.decode_brick(bytes, 0, &mut big).unwrap();
    assert_eq!(big.len(), idx.brick_bytes());

    // Layout: header page zero padded, tables 8-aligned and back to back, file ends there.
    let h = &idx.header;
    assert!(bytes[table::HEADER_LEN..table::PAGE as usize]
        .iter()
        .all(|&b| b == 0));
    assert_eq!(h.meta_offset, h.payload_offset + h.payload_len);
    assert_eq!(
        h.nodes_offset,
        (h.meta_offset + h.meta_len).next_multiple_of(8)
    );
    assert_eq!(
        h.bricks_offset,
        (h.nodes_offset + 20 * h.node_count).next_multiple_of(8)
    );
    assert_eq!(h.file_len, h.bricks_offset + 72 * h.brick_count);

    // VoltFile is the same parse over borrowed bytes.
    let f = VoltFile::parse(bytes).unwrap();
    assert_eq!(f.index.meta, idx.meta);
}

#[test]
fn round_trip_f32_brick16() {
    round_trip(Spec {
        dims: [70, 50, 30],
        brick: 16,
        ghost: 2,
        dtype: DType::F32,
    });
}

#[test]
fn round_trip_u16_brick32() {
    round_trip(Spec {
        dims: [70, 50, 30],
        brick: 32,
        ghost: 2,
        dtype: DType::U16,
    });
}

#[test]
fn round_trip_f64_ghost1_and_small() {
    round_trip(Spec {
        dims: [13, 9, 6],
        brick: 8,
        ghost: 1,
        dtype: DType::F64,
    });
    round_trip(util::small_f32());
}

#[test]
fn round_trip_every_dtype() {
    for dtype in DType::ALL {
        round_trip(Spec {
            dims: [20, 9, 3],
            brick: 8,
            ghost: 2,
            dtype,
        });
    }
}

/// A file with no payload at all (every brick empty or constant) has an empty payload
/// section: the metadata starts right after the header page.
#[test]
fn no_payloads() {
    let mut s = util::sample(Spec {
        dims: [1, 1, 1],
        brick: 8,
        ghost: 2,
        dtype: DType::U8,
    });
    assert_eq!(s.bricks.len(), 1);
    let full = s.geometry.brick_voxels();
    s.bricks[0] = util::Brick {
        kind: BrickKind::Constant,
        codec: Codec::Zstd, // ignored for bricks that store nothing
        stats: volt_format::BrickStats {
            min: 255.0,
            max: 255.0,
            mean: 255.0,
            valid_fraction: 1.0,
            err_max: 0.0,
            err_rms: 0.0,
        },
        payload: vec![],
        decoded: vec![255u8; full],
    };
    let bytes = util::bytes_of(&s);
    let idx = VoltIndex::parse(&bytes).unwrap();
    assert_eq!(idx.header.payload_len, 0);
    assert_eq!(idx.header.meta_offset, table::PAGE);
    assert_eq!(idx.header.flags, 0);
    assert_eq!(idx.bricks[0].codec, Codec::None);
    let mut out = Vec::new();
    idx.decode_brick(&bytes, 0, &mut out).unwrap();
    assert_eq!(out, vec![255u8; full]);
}

/// Metadata floats survive JSON exactly (serde_json's `float_roundtrip`).
#[test]
fn metadata_floats_exact() {
    let mut s = util::sample(util::small_f32());
    let awkward = [
        0.1,
        1.0 / 3.0,
        9.96921e36,
        1e20,
        2.2250738585072014e-308,
        1.7976931348623157e308,
    ];
    s.meta.missing.fill_values = awkward.to_vec();
    s.meta.spacing = [0.1, 1.0 / 3.0, 123456.789e-3];
    let bytes = util::bytes_of(&s);
    let idx = VoltIndex::parse(&bytes).unwrap();
    assert_eq!(idx.meta.missing.fill_values, awkward.to_vec());
    assert_eq!(idx.meta.spacing, s.meta.spacing);
}
