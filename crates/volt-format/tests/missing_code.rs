//! Format 1.1: `quantization.missing_code` (FORMAT.md §4, §7, §11). Integer files with a
//! missing code may have empty bricks; the code is checked against the stored type; the
//! header flag says the file has one, so that 1.0 readers refuse it.

use volt_format::table::{self, BrickKind, Codec};
use volt_format::{BrickStats, DType, FormatError, VoltIndex, VoltWriter};

use crate::util::{self, set_u32, Parts, Sample};

/// The u16 sample with every brick of index 2 mod 4 empty (it is constant otherwise) and the
/// missing code 65535 in the metadata.
fn coded_sample(dtype: DType) -> Sample {
    let mut s = util::sample(util::Spec {
        dtype,
        ..util::small_f32()
    });
    let code = dtype.limits().1;
    let full = s.geometry.brick_voxels() * dtype.size();
    for (i, b) in s.bricks.iter_mut().enumerate() {
        if i % 4 == 2 {
            b.kind = BrickKind::Empty;
            b.codec = Codec::None;
            b.payload.clear();
            b.stats = BrickStats {
                min: f64::NAN,
                max: f64::NAN,
                mean: f64::NAN,
                valid_fraction: 0.0,
                err_max: 0.0,
                err_rms: 0.0,
            };
            b.decoded = vec![0u8; full];
            volt_format::reader::fill(&mut b.decoded, dtype, code);
        }
    }
    s.meta.quantization.as_mut().unwrap().missing_code = Some(code as i64);
    s
}

fn write_coded(s: &Sample, path: &std::path::Path) -> Result<(), FormatError> {
    let code = s.meta.missing_code().unwrap();
    let w =
        VoltWriter::create(path, s.geometry.clone(), s.dtype, false)?.with_missing_code(code)?;
    for (i, b) in s.bricks.iter().enumerate() {
        w.write_brick(i as u32, b.kind, b.codec, b.stats, &b.payload)?;
    }
    w.finish(&s.meta).map(|_| ())
}

#[test]
fn integer_files_with_a_missing_code_have_empty_bricks() {
    for dt in [DType::U8, DType::U16] {
        let s = coded_sample(dt);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.volt");
        write_coded(&s, &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let idx = VoltIndex::parse(&bytes).unwrap();
        assert_eq!(idx.meta, s.meta);
        assert_eq!(idx.meta.missing_code(), Some(dt.limits().1 as i64));
        // 1.1, with the flag a 1.0 reader refuses
        assert_eq!((idx.header.major, idx.header.minor), (1, 1));
        assert_eq!(
            idx.header.flags,
            table::FLAG_COMPRESSED | table::FLAG_MISSING_CODE
        );
        let mut out = Vec::new();
        let mut empty = 0;
        for (i, want) in s.bricks.iter().enumerate() {
            assert_eq!(idx.bricks[i].kind, want.kind, "brick {i}");
            idx.decode_brick(&bytes, i as u32, &mut out).unwrap();
            assert!(out == want.decoded, "{dt} brick {i}");
            empty += (want.kind == BrickKind::Empty) as usize;
        }
        assert!(empty > 0);
        // The JSON key, exactly as FORMAT.md names it.
        let m = Parts::split(&bytes).meta_json();
        assert_eq!(
            m["quantization"]["missing_code"],
            serde_json::json!(dt.limits().1 as i64)
        );
    }
}

#[test]
fn the_writer_needs_the_code_for_empty_integer_bricks() {
    let s = coded_sample(DType::U16);
    let dir = tempfile::tempdir().unwrap();
    // declared, but the metadata has no code after all: refused at finish, no output
    let path = dir.path().join("a.volt");
    let w = VoltWriter::create(&path, s.geometry.clone(), s.dtype, false)
        .unwrap()
        .with_missing_code(65535)
        .unwrap();
    for (i, b) in s.bricks.iter().enumerate() {
        w.write_brick(i as u32, b.kind, b.codec, b.stats, &b.payload)
            .unwrap();
    }
    let mut meta = s.meta.clone();
    meta.quantization.as_mut().unwrap().missing_code = None;
    let e = w.finish(&meta).unwrap_err().to_string();
    assert!(
        e.contains("missing code None") && e.contains("empty"),
        "{e}"
    );
    assert!(!path.exists());
    // a code the stored type cannot hold, or a float stored type
    for (dt, code) in [(DType::U16, 65536), (DType::U8, 256), (DType::U8, -1)] {
        let e = VoltWriter::create(&path, s.geometry.clone(), dt, false)
            .unwrap()
            .with_missing_code(code)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("metadata.quantization.missing_code") && e.contains(&code.to_string()),
            "{e}"
        );
    }
    let e = VoltWriter::create(&path, s.geometry.clone(), DType::F32, false)
        .unwrap()
        .with_missing_code(0)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("missing_code") && e.contains("f32"), "{e}");
    // statistics must not be the code: it is not a value
    let w = VoltWriter::create(&path, s.geometry.clone(), s.dtype, false)
        .unwrap()
        .with_missing_code(7)
        .unwrap();
    let constant = BrickStats {
        min: 7.0,
        max: 7.0,
        mean: 7.0,
        valid_fraction: 1.0,
        err_max: 0.0,
        err_rms: 0.0,
    };
    let e = w
        .write_brick(3, BrickKind::Constant, Codec::None, constant, &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("not the missing code 7"), "{e}");
}

/// Hostile metadata and flags: each refused with an error naming the field, never a panic.
#[test]
fn bad_missing_codes_are_refused() {
    let s = coded_sample(DType::U16);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.volt");
    write_coded(&s, &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let parts = Parts::split(&bytes);
    let with_code = |v: serde_json::Value| {
        let mut q = parts.clone();
        let mut m = q.meta_json();
        m["quantization"]["missing_code"] = v;
        q.set_meta_json(&m);
        q.assemble()
    };
    for (v, want) in [
        (
            serde_json::json!(65536),
            "malformed metadata.quantization.missing_code: expected a code of stored dtype u16 (0..=65535; volt writes 65535), found 65536",
        ),
        (
            serde_json::json!(-3),
            "metadata.quantization.missing_code: expected a code of stored dtype u16",
        ),
        (serde_json::json!(1.5), "metadata JSON at line"),
        (serde_json::json!("65535"), "metadata JSON at line"),
    ] {
        let b = with_code(v.clone());
        let e = util::exercise(&b).expect_err(&v.to_string()).to_string();
        assert!(e.contains(want), "{v}: {e}");
    }
    // another code in range is read (the flag still says there is one)
    let b = with_code(serde_json::json!(1000));
    let idx = VoltIndex::parse(&b).unwrap();
    assert_eq!(idx.meta.missing_code(), Some(1000));
    // the flag without the key, and the key without the flag
    let mut q = parts.clone();
    let mut m = q.meta_json();
    m["quantization"]
        .as_object_mut()
        .unwrap()
        .remove("missing_code");
    q.set_meta_json(&m);
    let e = util::exercise(&q.assemble()).unwrap_err().to_string();
    assert!(e.contains("cannot hold missing voxels"), "{e}");
    let mut b = bytes.clone();
    set_u32(&mut b, util::off::FLAGS, table::FLAG_COMPRESSED);
    util::reseal_header(&mut b);
    let e = util::exercise(&b).unwrap_err().to_string();
    assert!(
        e.contains("header.flags bit 1 (missing code): expected 1"),
        "{e}"
    );
    // a float file may not have a missing code
    let f = util::sample(util::small_f32());
    let mut q = Parts::split(&util::bytes_of(&f));
    let mut m = q.meta_json();
    m["quantization"] =
        serde_json::json!({ "scale": 1.0, "offset": 0.0, "max_error": 0.0, "missing_code": 0 });
    q.set_meta_json(&m);
    let mut b = q.assemble();
    set_u32(
        &mut b,
        util::off::FLAGS,
        table::FLAG_COMPRESSED | table::FLAG_MISSING_CODE,
    );
    util::reseal_header(&mut b);
    let e = util::exercise(&b).unwrap_err().to_string();
    assert!(
        e.contains("metadata.quantization.missing_code") && e.contains("f32"),
        "{e}"
    );
    // a constant brick holding the code
    let cst = s
        .bricks
        .iter()
        .position(|b| b.kind == BrickKind::Constant)
        .unwrap();
    let mut q = parts.clone();
    let e = q.brick_mut(cst);
    e[24..32].copy_from_slice(&65535f64.to_bits().to_le_bytes());
    e[32..40].copy_from_slice(&65535f64.to_bits().to_le_bytes());
    let e = util::exercise(&q.assemble()).unwrap_err().to_string();
    assert!(e.contains("not the missing code 65535"), "{e}");
}

/// Files without a missing code are written exactly as before (1.0, no new flag), so 1.0
/// readers keep reading them; and the old seeds still read.
#[test]
fn files_without_a_code_stay_1_0() {
    let s = util::sample(util::Spec {
        dtype: DType::U16,
        ..util::small_f32()
    });
    let idx = VoltIndex::parse(&util::bytes_of(&s)).unwrap();
    assert_eq!(
        (idx.header.minor, idx.header.flags),
        (0, table::FLAG_COMPRESSED)
    );
    assert_eq!(idx.meta.missing_code(), None);
    let json = String::from_utf8(Parts::split(&util::bytes_of(&s)).meta).unwrap();
    assert!(!json.contains("missing_code"), "{json}");
}
