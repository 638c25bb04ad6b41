//! Deterministic hostile input: truncations, single-byte and single-bit flips everywhere, and
//! "sealed" corruptions whose checksums have been recomputed (a checksum is no defence
//! against a hostile file: anyone can compute xxh3). Every outcome must be `Ok` or `Err`:
//! any panic fails the test. When a parse succeeds, every brick is decoded and verified.

use volt_format::table::{self, BrickKind, Codec};
use volt_format::{FormatError, Limits, VoltIndex};

use crate::util::{self, exercise, off, set_u32, set_u64, Parts};

/// Where a byte of a file lies.
#[derive(Debug, PartialEq)]
enum Region {
    /// The header page, the tables and the padding between them: all checked.
    Checked,
    /// Inside the stored bytes of data brick `k`: caught by `verify_brick(k)`.
    Brick(usize),
    /// A gap in the payload section (alignment padding): not covered by any check.
    Gap,
}

fn region(idx: &VoltIndex, pos: u64) -> Region {
    let h = &idx.header;
    if pos < h.payload_offset || pos >= h.meta_offset {
        return Region::Checked;
    }
    for (k, e) in idx.bricks.iter().enumerate() {
        if e.kind == BrickKind::Data && (e.offset..e.offset + e.stored_len as u64).contains(&pos) {
            return Region::Brick(k);
        }
    }
    Region::Gap
}

#[test]
fn truncated_and_extended_files_are_refused() {
    let bytes = util::bytes_of(&util::sample(util::small_f32()));
    assert!(bytes.len() > 16 << 10, "sample has a real payload section");
    let lens = (0..=4096 + 640).chain((4096 + 640..bytes.len()).step_by(61));
    let mut n = 0;
    for len in lens {
        let r = exercise(&bytes[..len]);
        assert!(r.is_err(), "truncated to {len} bytes, parse succeeded");
        n += 1;
    }
    let mut longer = bytes.clone();
    for extra in 1..=64 {
        longer.push(0);
        assert!(exercise(&longer).is_err(), "{extra} bytes appended");
    }
    assert!(n > 4700);
    // and the untouched file is fine
    assert!(exercise(&bytes).unwrap().iter().all(|&ok| ok));
}

#[test]
fn flipped_bytes_and_bits_are_detected() {
    let bytes = util::bytes_of(&util::sample(util::small_f32()));
    let idx = VoltIndex::parse(&bytes).unwrap();
    let h = idx.header.clone();
    // every byte of the header page and of the tables, strided through the payload section
    let positions: Vec<u64> = (0..h.payload_offset)
        .chain((h.payload_offset..h.meta_offset).step_by(7))
        .chain(h.meta_offset..h.file_len)
        .collect();
    let (mut checked, mut in_bricks, mut in_gaps) = (0, 0, 0);
    let mut work = bytes.clone();
    for &pos in &positions {
        for mask in [1u8 << (pos % 8), 0xff] {
            let p = pos as usize;
            work[p] ^= mask;
            let r = exercise(&work);
            match region(&idx, pos) {
                Region::Checked => {
                    assert!(
                        r.is_err(),
                        "flip {mask:#04x} at {pos} (header/tables) undetected"
                    );
                    checked += 1;
                }
                Region::Brick(k) => {
                    let verified = r.unwrap_or_else(|e| panic!("payload flip at {pos}: {e}"));
                    for (j, &ok) in verified.iter().enumerate() {
                        assert_eq!(ok, j != k, "flip at {pos} in brick {k}: brick {j}");
                    }
                    in_bricks += 1;
                }
                Region::Gap => {
                    // Alignment padding is not checked (FORMAT.md says so).
                    assert!(r.unwrap().iter().all(|&ok| ok));
                    in_gaps += 1;
                }
            }
            work[p] ^= mask;
        }
    }
    assert_eq!(work, bytes);
    assert!(checked >= 2 * (4096 + 2000), "{checked}");
    assert!(in_bricks > 1000, "{in_bricks}");
    assert!(in_gaps > 100, "{in_gaps}");
}

/// The tables re-sealed after each corruption, so the parser itself (not the checksum) has to
/// cope: every byte of the node and brick tables set to a few hostile values.
#[test]
fn sealed_table_corruptions() {
    let bytes = util::bytes_of(&util::sample(util::small_f32()));
    let parts = Parts::split(&bytes);
    let mut counts = [[0usize; 2]; 2];
    for (table, count) in counts.iter_mut().enumerate() {
        let len = if table == 0 {
            parts.nodes.len()
        } else {
            parts.bricks.len()
        };
        for p in 0..len {
            for v in [0x00u8, 0x01, 0x7f, 0x80, 0xff] {
                let mut q = parts.clone();
                let t = if table == 0 {
                    &mut q.nodes
                } else {
                    &mut q.bricks
                };
                if t[p] == v {
                    continue;
                }
                t[p] = v;
                count[exercise(&q.assemble()).is_ok() as usize] += 1;
            }
        }
    }
    // The node table is derived from the metadata: any change is refused. Brick entries can
    // change legitimately (a checksum or a statistic within range) or not.
    let [[node_err, node_ok], [brick_err, brick_ok]] = counts;
    assert_eq!(node_ok, 0);
    assert!(node_err > 2000, "{node_err}");
    assert!(brick_err > 3000 && brick_ok > 100, "{brick_err} {brick_ok}");
}

/// Header fields set to hostile values, header checksum recomputed.
#[test]
fn sealed_header_corruptions() {
    let bytes = util::bytes_of(&util::sample(util::small_f32()));
    let fields = [
        off::META_OFFSET,
        off::META_LEN,
        off::NODES_OFFSET,
        off::NODE_COUNT,
        off::BRICKS_OFFSET,
        off::BRICK_COUNT,
        off::PAYLOAD_OFFSET,
        off::PAYLOAD_LEN,
        off::FILE_LEN,
    ];
    let len = bytes.len() as u64;
    let values = [
        0,
        1,
        7,
        8,
        4095,
        4096,
        4097,
        len - 1,
        len,
        len + 1,
        1 << 32,
        1 << 60,
    ]
    .into_iter()
    .chain([
        u64::MAX / 92,
        u64::MAX / 20,
        u64::MAX / 72,
        u64::MAX - 4095,
        u64::MAX,
    ]);
    let values: Vec<u64> = values.collect();
    for &f in &fields {
        for &v in &values {
            let mut b = bytes.clone();
            set_u64(&mut b, f, v);
            util::reseal_header(&mut b);
            let original = util::get_u64(&bytes, f);
            let r = exercise(&b);
            assert_eq!(r.is_ok(), v == original, "field at {f} = {v}");
        }
    }
    // Caller-relaxed limits do not open an overflow either.
    let limits = Limits {
        max_metadata_bytes: u64::MAX,
        max_nodes: u64::MAX,
    };
    for &v in &values {
        for f in [off::NODE_COUNT, off::BRICK_COUNT, off::META_LEN] {
            let mut b = bytes.clone();
            set_u64(&mut b, f, v);
            if f == off::NODE_COUNT {
                set_u64(&mut b, off::BRICK_COUNT, v);
            }
            util::reseal_header(&mut b);
            let _ = VoltIndex::parse_with_limits(&b, &limits);
        }
    }
}

/// Hostile metadata with valid checksums: absurd dims, brick sizes, ghosts, deep nesting,
/// wrong types. Each must be refused (or, where harmless, accepted) without panic, and
/// without building a tree the node table could not hold.
#[test]
fn sealed_metadata_corruptions() {
    let bytes = util::bytes_of(&util::sample(util::small_f32()));
    let parts = Parts::split(&bytes);
    let base = parts.meta_json();
    use serde_json::json;
    let big = 1u64 << 25; // 2^23 bricks of core 4 per axis: 2^69 bricks at level 0
    let edits: Vec<(&str, serde_json::Value)> = vec![
        ("dims", json!([big, big, big])),
        ("dims", json!([u64::MAX, 1, 1])),
        ("dims", json!([0, 1, 1])),
        ("dims", json!([1u64 << 32, 1u64 << 32, 1u64 << 32])),
        ("dims", json!([4294967296u64, 1, 1])),
        ("dims", json!([-1, 1, 1])),
        ("dims", json!([1.5, 1, 1])),
        ("dims", json!([13, 9])),
        ("dims", json!([17, 9, 6])),
        ("dims", json!("13x9x6")),
        ("brick_size", json!(u32::MAX)),
        ("brick_size", json!(0)),
        ("brick_size", json!(7)),
        ("brick_size", json!(256)),
        ("brick_size", json!(16)),
        ("ghost", json!(u32::MAX)),
        ("ghost", json!(1u64 << 31)),
        ("ghost", json!(0)),
        ("ghost", json!(3)),
        ("ghost", json!(1)),
        ("levels", json!([])),
        ("levels", json!([[0, 0, 0]])),
        ("levels", json!([[0, 0, 0], [1, 1, 1], [9, 9, 9]])),
        ("stored_dtype", json!("u16")),
        ("stored_dtype", json!("f16")),
        ("stored_dtype", json!("u8")),
        ("spacing", json!([0, 1, 1])),
        ("spacing", json!([-1, 1, 1])),
        ("value_range", json!([5, 1])),
        ("value_range", json!(null)),
        ("valid_voxels", json!(u64::MAX)),
        (
            "quantization",
            json!({"scale": 0, "offset": 0, "max_error": 0}),
        ),
        (
            "missing",
            json!({"nan": true, "fill_values": [1e308, -1e308]}),
        ),
        ("provenance", json!(null)),
        (
            "axes",
            serde_json::from_str(&("[".repeat(32) + "1" + &"]".repeat(32))).unwrap(),
        ),
    ];
    let mut accepted = Vec::new();
    for (key, value) in &edits {
        let mut m = base.clone();
        m[*key] = value.clone();
        let mut q = parts.clone();
        q.set_meta_json(&m);
        if exercise(&q.assemble()).is_ok() {
            accepted.push(*key);
        }
    }
    // Only the harmless ones: no value range, huge (finite) fill values, nested axes.
    assert_eq!(accepted, vec!["value_range", "missing", "axes"]);

    // Numbers JSON can write but f64 cannot hold.
    let text = String::from_utf8(parts.meta.clone()).unwrap();
    let text = text.replacen("\"spacing\": [\n    1.5", "\"spacing\": [\n    1e400", 1);
    assert!(text.contains("1e400"));
    let mut q = parts.clone();
    q.meta = text.into_bytes();
    let e = exercise(&q.assemble()).unwrap_err();
    assert!(e.to_string().contains("out of range"), "{e}");

    // Deep nesting beyond serde_json's recursion limit (128) is an error, not a stack overflow.
    let deep = "[".repeat(100_000) + &"]".repeat(100_000);
    let text = String::from_utf8(parts.meta.clone()).unwrap();
    let text = text.replacen("\"axes\": {", &format!("\"axes\": {{ \"deep\": {deep},"), 1);
    let mut q = parts.clone();
    q.meta = text.into_bytes();
    let e = exercise(&q.assemble()).unwrap_err();
    assert!(e.to_string().contains("recursion limit"), "{e}");

    // Not JSON at all, not UTF-8, an empty block.
    for junk in [&b"\xff\xfe"[..], b"", b"null", b"[]", b"{}"] {
        let mut q = parts.clone();
        q.meta = junk.to_vec();
        assert!(matches!(
            exercise(&q.assemble()),
            Err(FormatError::Metadata { .. })
        ));
    }
}

/// Places `payload` as brick `k`'s stored bytes (with codec `codec`) in a fresh page at the end
/// of the payload section, updating offset, length and checksum, and resealing everything.
fn with_payload(bytes: &[u8], k: usize, codec: Codec, payload: &[u8]) -> Vec<u8> {
    let mut q = Parts::split(bytes);
    let at = q.head_and_payload.len() as u64;
    let room = payload
        .len()
        .next_multiple_of(table::PAGE as usize)
        .max(table::PAGE as usize);
    q.head_and_payload.resize(at as usize + room, 0);
    q.head_and_payload[at as usize..at as usize + payload.len()].copy_from_slice(payload);
    let plen = util::get_u64(&q.head_and_payload, off::PAYLOAD_LEN) + room as u64;
    set_u64(&mut q.head_and_payload, off::PAYLOAD_LEN, plen);
    let e = q.brick_mut(k);
    set_u64(e, 0, at);
    set_u32(e, 8, payload.len() as u32);
    e[12] = codec as u8;
    set_u64(e, 16, xxhash_rust::xxh3::xxh3_64(payload));
    q.assemble()
}

/// Zstd frames that lie about (or omit) their size cannot make `decode_brick` allocate or
/// write more than one brick.
#[test]
fn lying_zstd_frames() {
    let s = util::sample(util::small_f32());
    let bytes = util::bytes_of(&s);
    let idx = VoltIndex::parse(&bytes).unwrap();
    let k = idx
        .bricks
        .iter()
        .position(|e| e.codec == Codec::Zstd)
        .unwrap();
    let n = idx.brick_bytes();
    let mut out = Vec::new();
    let decode = |b: &[u8], out: &mut Vec<u8>| {
        let idx = VoltIndex::parse(b).unwrap();
        idx.verify_brick(b, k as u32).unwrap();
        let r = idx.decode_brick(b, k as u32, out);
        assert!(
            out.capacity() <= 2 * n.max(4096),
            "decode grew its buffer to {}",
            out.capacity()
        );
        r
    };

    // A hand-made frame declaring 2^40 bytes (single segment: a streaming decoder would want a
    // 1 TiB window) with one empty raw block.
    let mut frame = vec![0x28, 0xb5, 0x2f, 0xfd, 0xe0];
    frame.extend_from_slice(&(1u64 << 40).to_le_bytes());
    frame.extend_from_slice(&[0x01, 0x00, 0x00]);
    let e = decode(&with_payload(&bytes, k, Codec::Zstd, &frame), &mut out).unwrap_err();
    assert!(e.to_string().contains("declares 1099511627776"), "{e}");

    // A real frame of 1 MiB of zeros: declares more than a brick.
    let frame = zstd::bulk::compress(&vec![0u8; 1 << 20], 3).unwrap();
    let e = decode(&with_payload(&bytes, k, Codec::Zstd, &frame), &mut out).unwrap_err();
    assert!(e.to_string().contains("declares 1048576"), "{e}");

    // A frame without a declared size that produces more than a brick.
    let mut c = zstd::bulk::Compressor::new(3).unwrap();
    c.set_parameter(zstd::zstd_safe::CParameter::ContentSizeFlag(false))
        .unwrap();
    let frame = c.compress(&vec![0u8; 1 << 20]).unwrap();
    assert_eq!(
        zstd::zstd_safe::get_frame_content_size(&frame).unwrap(),
        None
    );
    let e = decode(&with_payload(&bytes, k, Codec::Zstd, &frame), &mut out).unwrap_err();
    assert!(matches!(e, FormatError::Codec { .. }), "{e}");

    // ... and one that produces less.
    let frame = c.compress(&vec![0u8; n / 2]).unwrap();
    let e = decode(&with_payload(&bytes, k, Codec::Zstd, &frame), &mut out).unwrap_err();
    assert!(e.to_string().contains("expected"), "{e}");

    // Two frames back to back, skippable frames, garbage.
    let one = zstd::bulk::compress(&s.bricks[k].decoded, 3).unwrap();
    let two = [one.clone(), one.clone()].concat();
    let e = decode(&with_payload(&bytes, k, Codec::Zstd, &two), &mut out).unwrap_err();
    assert!(e.to_string().contains("exactly one zstd frame"), "{e}");
    let skippable = [0x50, 0x2a, 0x4d, 0x18, 4, 0, 0, 0, 1, 2, 3, 4];
    assert!(decode(&with_payload(&bytes, k, Codec::Zstd, &skippable), &mut out).is_err());
    assert!(decode(
        &with_payload(&bytes, k, Codec::Zstd, &[0xde; 100]),
        &mut out
    )
    .is_err());

    // The honest frame still decodes.
    decode(&with_payload(&bytes, k, Codec::Zstd, &one), &mut out).unwrap();
    assert!(out == s.bricks[k].decoded);
}

/// `decode_brick`, `verify_brick` and `try_payload` against bytes that are not the parsed
/// file (a caller bug) return errors rather than panic.
#[test]
fn wrong_bytes_for_the_index() {
    let bytes = util::bytes_of(&util::sample(util::small_f32()));
    let idx = VoltIndex::parse(&bytes).unwrap();
    let mut out = Vec::new();
    for other in [&bytes[..0], &bytes[..5000], &vec![0u8; bytes.len()][..]] {
        for i in 0..idx.bricks.len() as u32 + 2 {
            let _ = idx.decode_brick(other, i, &mut out);
            let _ = idx.verify_brick(other, i);
            let _ = idx.try_payload(other, i);
        }
    }
    let e = idx.decode_brick(&bytes, 1000, &mut out).unwrap_err();
    assert!(matches!(e, FormatError::Misuse(_)), "{e}");
    assert!(e.to_string().contains("brick 1000 does not exist"), "{e}");
}

/// The table parsers take any slice length.
#[test]
fn entry_parsers_take_any_slice() {
    for len in 0..100 {
        let b = vec![0u8; len];
        assert_eq!(table::node_from_bytes(&b).is_ok(), len == table::NODE_LEN);
        let _ = table::brick_from_bytes(&b);
        let _ = table::Header::parse(&b);
    }
}
