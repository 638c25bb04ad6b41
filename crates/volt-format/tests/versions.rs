//! Versioning rules and the wording of errors: every message names the field, what was
//! expected and what was found.

use volt_format::table::{self, MAGIC};
use volt_format::{FormatError, VoltIndex};

use crate::util::{self, off, set_u16, set_u32, set_u64, Parts};

fn sample_bytes() -> Vec<u8> {
    util::bytes_of(&util::sample(util::small_f32()))
}

#[test]
fn newer_major_refused() {
    let bytes = sample_bytes();
    for major in [table::MAJOR + 1, 7, u16::MAX] {
        let mut b = bytes.clone();
        set_u16(&mut b, off::MAJOR, major);
        // Refused before the checksum is looked at: a newer major may lay its header out
        // differently, so the message must say "newer", not "checksum".
        let e = VoltIndex::parse(&b).unwrap_err();
        assert!(matches!(e, FormatError::NewerVersion { .. }), "{e}");
        let msg = e.to_string();
        assert!(msg.contains("newer"), "{msg}");
        assert!(msg.contains(&format!("{major}.0")), "{msg}");
        assert!(msg.contains(&format!("({}.x)", table::MAJOR)), "{msg}");
        util::reseal_header(&mut b);
        assert!(VoltIndex::parse(&b)
            .unwrap_err()
            .to_string()
            .contains("newer"));
    }
    let mut b = bytes.clone();
    set_u16(&mut b, off::MAJOR, 0);
    util::reseal_header(&mut b);
    let e = VoltIndex::parse(&b).unwrap_err().to_string();
    assert!(e.contains("header.major") && e.contains("expected 1..=1") && e.contains("found 0"));
}

/// The forward-compatibility rule (FORMAT.md, "Versioning"): any minor of our major is read.
/// A newer minor may add metadata keys, which are ignored; anything an older reader cannot
/// ignore takes a flag bit, which an older reader refuses.
#[test]
fn newer_minor_read_and_unknown_keys_ignored() {
    let bytes = sample_bytes();
    let idx0 = VoltIndex::parse(&bytes).unwrap();
    for minor in [table::MINOR, table::MINOR + 1, 41, u16::MAX] {
        let mut q = Parts::split(&bytes);
        set_u16(&mut q.head_and_payload, off::MINOR, minor);
        let mut m = q.meta_json();
        m["added_in_a_later_minor"] = serde_json::json!({ "colour_map": [1, 2, 3] });
        m["provenance"]["also_new"] = serde_json::json!(true);
        q.set_meta_json(&m);
        let b = q.assemble();
        let idx = VoltIndex::parse(&b).unwrap_or_else(|e| panic!("minor {minor}: {e}"));
        assert_eq!(idx.header.minor, minor);
        assert_eq!(idx.meta, idx0.meta);
        assert!(util::exercise(&b).unwrap().iter().all(|&ok| ok));
    }
    // An unknown flag is refused, and the message says which version wrote it.
    let mut b = bytes.clone();
    set_u16(&mut b, off::MINOR, 3);
    set_u32(&mut b, off::FLAGS, table::FLAG_COMPRESSED | 0x10);
    util::reseal_header(&mut b);
    let e = VoltIndex::parse(&b).unwrap_err().to_string();
    assert!(
        e.contains("header.flags") && e.contains("0x11") && e.contains("1.3"),
        "{e}"
    );
    assert!(e.contains("newer"), "{e}");
}

#[test]
fn bad_magic_shows_the_bytes() {
    let e = VoltIndex::parse(b"\x89PNG\r\n\x1a\n and then some").unwrap_err();
    assert!(matches!(e, FormatError::BadMagic { .. }));
    let msg = e.to_string();
    assert!(msg.contains("[89, 50, 4e, 47, 0d, 0a, 1a, 0a]"), "{msg}");
    assert!(msg.contains("[56, 4f, 4c, 54, 0d, 0a, 1a, 0a]"), "{msg}");
    let msg = VoltIndex::parse(b"VO").unwrap_err().to_string();
    assert!(msg.contains("[56, 4f]"), "{msg}");
    let msg = VoltIndex::parse(b"").unwrap_err().to_string();
    assert!(msg.contains("magic is []"), "{msg}");
    // The magic alone, or the magic and part of a header.
    let msg = VoltIndex::parse(&MAGIC).unwrap_err().to_string();
    assert!(msg.contains("file length") && msg.contains(">= 128") && msg.contains("found 8"));
}

/// One corruption per check, checksums resealed; each message must name the field and say
/// "expected" and "found".
#[test]
fn errors_name_field_expected_found() {
    let bytes = sample_bytes();
    let idx = VoltIndex::parse(&bytes).unwrap();
    let h = idx.header.clone();
    let parts = Parts::split(&bytes);
    let zstd = idx
        .bricks
        .iter()
        .position(|e| e.codec == table::Codec::Zstd)
        .unwrap();
    let raw = idx
        .bricks
        .iter()
        .position(|e| e.codec == table::Codec::None)
        .unwrap();
    let constant = idx
        .bricks
        .iter()
        .position(|e| e.kind == table::BrickKind::Constant)
        .unwrap();

    type Edit = Box<dyn Fn(&mut Vec<u8>)>;
    let header = |f: Edit| -> Edit {
        Box::new(move |b: &mut Vec<u8>| {
            f(b);
            util::reseal_header(b);
        })
    };
    let sealed = |f: Box<dyn Fn(&mut Parts)>| -> Edit {
        let parts = parts.clone();
        Box::new(move |b: &mut Vec<u8>| {
            let mut q = parts.clone();
            f(&mut q);
            *b = q.assemble();
        })
    };
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "header_len",
            header(Box::new(|b| set_u32(b, off::HEADER_LEN, 129))),
            "malformed header.header_len: expected 128, found 129",
        ),
        (
            "reserved 20",
            header(Box::new(|b| b[21] = 5)),
            "malformed header bytes 20..24 (reserved): expected all zero, found 0x05 at byte 21",
        ),
        (
            "reserved 104",
            header(Box::new(|b| b[119] = 0xaa)),
            "header bytes 104..120 (reserved): expected all zero, found 0xaa at byte 119",
        ),
        (
            "header padding",
            Box::new(|b: &mut Vec<u8>| b[4000] = 1),
            "header page padding: expected all zero, found 0x01 at byte 4000",
        ),
        (
            "header checksum",
            Box::new(|b: &mut Vec<u8>| b[off::CHECKSUM] ^= 1),
            "checksum mismatch in header: stored",
        ),
        (
            "tables checksum",
            Box::new(|b: &mut Vec<u8>| {
                let at = util::get_u64(b, off::META_OFFSET) as usize + 3;
                b[at] ^= 1
            }),
            "checksum mismatch in metadata and tables: stored",
        ),
        (
            "file_len",
            header(Box::new(|b| set_u64(b, off::FILE_LEN, 12345))),
            "malformed header.file_len (file truncated or appended to?): expected 12345, found",
        ),
        (
            "meta_offset",
            header(Box::new(move |b| set_u64(b, off::META_OFFSET, h.meta_offset + 8))),
            "malformed header.meta_offset: expected",
        ),
        (
            "nodes_offset",
            header(Box::new(move |b| set_u64(b, off::NODES_OFFSET, h.nodes_offset + 8))),
            "malformed header.nodes_offset: expected",
        ),
        (
            "payload_offset",
            header(Box::new(|b| set_u64(b, off::PAYLOAD_OFFSET, 100))),
            "malformed header.payload_offset: expected a non-zero multiple of 4096, found 100",
        ),
        (
            "brick_count",
            header(Box::new(|b| set_u64(b, off::BRICK_COUNT, 3))),
            "malformed header.brick_count: expected 29 (= header.node_count), found 3",
        ),
        (
            "node_count",
            sealed(Box::new(|q| {
                q.nodes.truncate(q.nodes.len() - table::NODE_LEN);
                q.bricks.truncate(q.bricks.len() - table::BRICK_LEN);
            })),
            "malformed header.node_count: expected 29 (the octree of the metadata's dims), found 28",
        ),
        (
            "node reserved",
            sealed(Box::new(|q| q.nodes[20 + 19] = 9)),
            "malformed node 1: node bytes 18..20 (reserved): expected all zero, found 0x09",
        ),
        (
            "node content",
            sealed(Box::new(|q| q.nodes[20 + 16] = 0)),
            "malformed node 1: expected Node {",
        ),
        (
            "brick codec",
            sealed(Box::new(|q| q.brick_mut(3)[12] = 9)),
            "malformed brick 3: brick codec: expected 0 (none) or 1 (zstd), found 9",
        ),
        (
            "brick kind",
            sealed(Box::new(|q| q.brick_mut(3)[13] = 3)),
            "malformed brick 3: brick kind: expected 0 (data), 1 (empty) or 2 (constant), found 3",
        ),
        (
            "brick reserved",
            sealed(Box::new(|q| q.brick_mut(2)[70] = 1)),
            "malformed brick 2: brick bytes 68..72 (reserved): expected all zero, found 0x01 at byte 70",
        ),
        (
            "stored_len raw",
            sealed(Box::new(move |q| set_u32(&mut q.brick_mut(raw)[8..12], 0, 100))),
            "stored_len: expected 2048 (B³ voxels, codec none), found 100",
        ),
        (
            "stored_len zstd",
            sealed(Box::new(move |q| set_u32(&mut q.brick_mut(zstd)[8..12], 0, 1 << 30))),
            "stored_len: expected 1..=",
        ),
        (
            "payload offset",
            sealed(Box::new(move |q| {
                let e = q.brick_mut(zstd);
                let o = util::get_u64(e, 0);
                set_u64(e, 0, o + 1)
            })),
            "payload offset: expected a multiple of 64, found",
        ),
        (
            "payload range",
            sealed(Box::new(move |q| set_u64(q.brick_mut(raw), 0, 1 << 40))),
            "payload range: expected inside the payload section 4096..",
        ),
        (
            "err_max",
            sealed(Box::new(move |q| {
                set_u64(q.brick_mut(raw), 48, f64::NAN.to_bits());
            })),
            "err_max: expected finite and >= 0, found NaN",
        ),
        (
            "valid_fraction",
            sealed(Box::new(move |q| {
                set_u32(q.brick_mut(raw), 64, f32::INFINITY.to_bits());
            })),
            "valid_fraction: expected 0..=1, found inf",
        ),
        (
            "constant",
            sealed(Box::new(move |q| set_u64(q.brick_mut(constant), 32, 7.5f64.to_bits()))),
            "min/max of a constant brick: expected equal, finite and exactly representable as f32",
        ),
        (
            "flags",
            sealed(Box::new(|q| {
                set_u32(&mut q.head_and_payload, off::FLAGS, 0);
            })),
            "malformed header.flags bit 0 (compressed): expected 1 (whether any brick is zstd), found 0",
        ),
        (
            "metadata key",
            sealed(Box::new(|q| {
                let mut m = q.meta_json();
                m.as_object_mut().unwrap().remove("ghost");
                q.set_meta_json(&m);
            })),
            "metadata JSON at line",
        ),
        (
            "metadata spacing",
            sealed(Box::new(|q| {
                let mut m = q.meta_json();
                m["spacing"][2] = serde_json::json!(-1.0);
                q.set_meta_json(&m);
            })),
            "malformed metadata.spacing.z: expected finite and > 0, found -1",
        ),
        (
            "metadata levels",
            sealed(Box::new(|q| {
                let mut m = q.meta_json();
                m["levels"][1] = serde_json::json!([1, 1, 0]);
                q.set_meta_json(&m);
            })),
            "malformed metadata.levels: expected [[0, 0, 0], [1, 1, 1], [2, 2, 1]], found",
        ),
        (
            "metadata dims",
            sealed(Box::new(|q| {
                let mut m = q.meta_json();
                m["dims"] = serde_json::json!([1u64 << 40, 1, 1]);
                q.set_meta_json(&m);
            })),
            "malformed dims.x: expected 1..=4294967296, found 1099511627776",
        ),
        (
            "metadata too big",
            header(Box::new(|b| set_u64(b, off::META_LEN, 1 << 40))),
            "limit exceeded: metadata bytes is 1099511627776, limit is 16777216",
        ),
    ];
    for (name, edit, want) in cases {
        let mut b = bytes.clone();
        edit(&mut b);
        let e = VoltIndex::parse(&b).expect_err(name);
        let msg = e.to_string();
        assert!(msg.contains(want), "{name}:\n  got  {msg}\n  want {want}");
        if let FormatError::Malformed {
            field,
            expected,
            found,
        } = &e
        {
            assert!(
                !field.is_empty() && !expected.is_empty() && !found.is_empty(),
                "{name}"
            );
            assert!(
                msg.contains("expected") && msg.contains("found"),
                "{name}: {msg}"
            );
        }
    }
}

/// The `in_file` wrapper names the path and keeps the message.
#[test]
fn errors_in_files_name_the_path() {
    let e = VoltIndex::parse(b"nope")
        .unwrap_err()
        .in_file("/data/ocean.volt");
    let msg = e.to_string();
    assert!(
        msg.starts_with("/data/ocean.volt: not a .volt file"),
        "{msg}"
    );
}
