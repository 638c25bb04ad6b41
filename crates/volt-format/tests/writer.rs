//! `VoltWriter`: atomic rename into place, cleanup, refusal of existing outputs and misuse.

use std::path::Path;

use volt_format::{
    BrickKind, BrickStats, Codec, DType, FormatError, VoltIndex, VoltWriter, WriteIo,
};

use crate::util;

/// Names in `dir`, sorted.
fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn constant(c: f64) -> BrickStats {
    BrickStats {
        min: c,
        max: c,
        mean: c,
        valid_fraction: 1.0,
        err_max: 0.0,
        err_rms: 0.0,
    }
}

#[test]
fn finish_renames_into_place() {
    let s = util::sample(util::small_f32());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.volt");
    let w = VoltWriter::create(&path, s.geometry.clone(), s.dtype, false).unwrap();
    let tmp = w.temp_path().to_path_buf();
    assert!(tmp.exists(), "temporary file exists while writing");
    assert!(!path.exists(), "output does not exist before finish");
    assert_eq!(
        tmp.parent(),
        path.parent(),
        "temporary file beside the output"
    );
    for (i, b) in s.bricks.iter().enumerate() {
        w.write_brick(i as u32, b.kind, b.codec, b.stats, &b.payload)
            .unwrap();
    }
    w.finish(&s.meta).unwrap();
    assert!(path.exists());
    assert!(!tmp.exists(), "temporary file renamed away");
    assert_eq!(listing(dir.path()), vec!["v.volt".to_string()]);
    VoltIndex::parse(&std::fs::read(&path).unwrap()).unwrap();
}

#[test]
fn drop_without_finish_leaves_nothing() {
    let s = util::sample(util::small_f32());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.volt");
    {
        let w = VoltWriter::create(&path, s.geometry.clone(), s.dtype, false).unwrap();
        let b = &s.bricks[0];
        w.write_brick(0, b.kind, b.codec, b.stats, &b.payload)
            .unwrap();
    }
    assert!(listing(dir.path()).is_empty(), "{:?}", listing(dir.path()));
}

#[test]
fn existing_output_refused_unless_overwrite() {
    let s = util::sample(util::small_f32());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.volt");
    std::fs::write(&path, b"precious").unwrap();
    let e = VoltWriter::create(&path, s.geometry.clone(), s.dtype, false)
        .err()
        .unwrap();
    assert!(
        matches!(e, FormatError::Output(volt_format::OutputError::Exists(_))),
        "{e}"
    );
    assert!(e.to_string().contains("v.volt"), "{e}");
    assert_eq!(std::fs::read(&path).unwrap(), b"precious");
    assert_eq!(listing(dir.path()), vec!["v.volt".to_string()]);

    // The output appearing while writing is refused at finish too, leaving it alone.
    let other = dir.path().join("w.volt");
    let w = VoltWriter::create(&other, s.geometry.clone(), s.dtype, false).unwrap();
    for (i, b) in s.bricks.iter().enumerate() {
        w.write_brick(i as u32, b.kind, b.codec, b.stats, &b.payload)
            .unwrap();
    }
    std::fs::write(&other, b"arrived").unwrap();
    assert!(w.finish(&s.meta).is_err());
    assert_eq!(std::fs::read(&other).unwrap(), b"arrived");
    assert_eq!(
        listing(dir.path()),
        vec!["v.volt".to_string(), "w.volt".to_string()]
    );

    // With overwrite, the file is replaced.
    let w = VoltWriter::create(&path, s.geometry.clone(), s.dtype, true).unwrap();
    for (i, b) in s.bricks.iter().enumerate() {
        w.write_brick(i as u32, b.kind, b.codec, b.stats, &b.payload)
            .unwrap();
    }
    w.finish(&s.meta).unwrap();
    VoltIndex::parse(&std::fs::read(&path).unwrap()).unwrap();
}

#[test]
fn finish_with_missing_brick_fails_and_leaves_nothing() {
    let s = util::sample(util::small_f32());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.volt");
    let w = VoltWriter::create(&path, s.geometry.clone(), s.dtype, false).unwrap();
    for (i, b) in s.bricks.iter().enumerate().skip(1) {
        w.write_brick(i as u32, b.kind, b.codec, b.stats, &b.payload)
            .unwrap();
    }
    let e = w.finish(&s.meta).unwrap_err();
    assert!(e.to_string().contains("brick 0"), "{e}");
    assert!(listing(dir.path()).is_empty(), "{:?}", listing(dir.path()));
}

#[test]
fn finish_refuses_metadata_that_does_not_fit() {
    let s = util::sample(util::small_f32());
    type Edit = Box<dyn Fn(&mut volt_format::Metadata)>;
    let cases: Vec<(Edit, &str)> = vec![
        (Box::new(|m| m.dims[0] += 1), "metadata.dims"),
        (Box::new(|m| m.ghost = 1), "metadata.ghost"),
        (
            Box::new(|m| m.levels.pop().map(|_| ()).unwrap()),
            "metadata.levels",
        ),
        (
            Box::new(|m| m.stored_dtype = DType::F64),
            "metadata.stored_dtype",
        ),
        (Box::new(|m| m.spacing[1] = f64::NAN), "metadata.spacing.y"),
        (
            Box::new(|m| m.missing.fill_values.push(f64::INFINITY)),
            "fill_values[3]",
        ),
        (
            Box::new(|m| m.value_range = Some([2.0, 1.0])),
            "metadata.value_range",
        ),
        (
            Box::new(|m| m.valid_voxels = u64::MAX),
            "metadata.valid_voxels",
        ),
    ];
    for (edit, field) in cases {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.volt");
        let w = VoltWriter::create(&path, s.geometry.clone(), s.dtype, false).unwrap();
        for (i, b) in s.bricks.iter().enumerate() {
            w.write_brick(i as u32, b.kind, b.codec, b.stats, &b.payload)
                .unwrap();
        }
        let mut meta = s.meta.clone();
        edit(&mut meta);
        let e = w.finish(&meta).unwrap_err();
        assert!(matches!(e, FormatError::Misuse(_)), "{e}");
        assert!(e.to_string().contains(field), "{field}: {e}");
        assert!(listing(dir.path()).is_empty());
    }
}

#[test]
fn write_brick_refuses_what_the_reader_would() {
    let s = util::sample(util::small_f32());
    let dir = tempfile::tempdir().unwrap();
    let w = VoltWriter::create(
        &dir.path().join("v.volt"),
        s.geometry.clone(),
        s.dtype,
        false,
    )
    .unwrap();
    let full = s.geometry.brick_voxels() * 4;
    let raw = vec![0u8; full];
    let data = |min: f64, max: f64| BrickStats {
        min,
        max,
        mean: 0.0,
        valid_fraction: 1.0,
        err_max: 0.0,
        err_rms: 0.0,
    };
    let nan = f64::NAN;
    type Case = (u32, BrickKind, Codec, BrickStats, Vec<u8>, &'static str);
    let cases: Vec<Case> = vec![
        (
            999,
            BrickKind::Data,
            Codec::None,
            data(0.0, 0.0),
            raw.clone(),
            "not a node",
        ),
        (
            0,
            BrickKind::Data,
            Codec::None,
            data(0.0, 0.0),
            vec![],
            "no payload",
        ),
        (
            0,
            BrickKind::Data,
            Codec::None,
            data(0.0, 0.0),
            vec![0; 10],
            "raw payload",
        ),
        (
            0,
            BrickKind::Constant,
            Codec::None,
            constant(1.0),
            vec![1],
            "with a payload",
        ),
        (
            0,
            BrickKind::Data,
            Codec::None,
            data(nan, 0.0),
            raw.clone(),
            "min/max",
        ),
        (
            0,
            BrickKind::Data,
            Codec::None,
            data(1.0, 0.0),
            raw.clone(),
            "min/max",
        ),
        (
            0,
            BrickKind::Constant,
            Codec::None,
            constant(nan),
            vec![],
            "constant",
        ),
        (
            0,
            BrickKind::Constant,
            Codec::None,
            constant(0.1),
            vec![],
            "representable as f32",
        ),
        (
            0,
            BrickKind::Empty,
            Codec::None,
            constant(1.0),
            vec![],
            "empty brick",
        ),
        (
            0,
            BrickKind::Data,
            Codec::Zstd,
            data(0.0, 0.0),
            vec![1, 2, 3],
            "zstd",
        ),
        (
            0,
            BrickKind::Data,
            Codec::Zstd,
            data(0.0, 0.0),
            zstd::bulk::compress(&raw[..full / 2], 1).unwrap(),
            "declares",
        ),
        (
            0,
            BrickKind::Data,
            Codec::Zstd,
            data(0.0, 0.0),
            [
                zstd::bulk::compress(&raw, 1).unwrap(),
                zstd::bulk::compress(&raw, 1).unwrap(),
            ]
            .concat(),
            "exactly one zstd frame",
        ),
        (
            0,
            BrickKind::Data,
            Codec::None,
            BrickStats {
                err_max: -1.0,
                ..data(0.0, 0.0)
            },
            raw.clone(),
            "err_max",
        ),
        (
            0,
            BrickKind::Data,
            Codec::None,
            BrickStats {
                valid_fraction: 1.5,
                ..data(0.0, 0.0)
            },
            raw.clone(),
            "valid_fraction",
        ),
        (
            0,
            BrickKind::Data,
            Codec::None,
            BrickStats {
                mean: nan,
                ..data(0.0, 0.0)
            },
            raw.clone(),
            "mean",
        ),
    ];
    for (node, kind, codec, stats, payload, needle) in cases {
        let e = w
            .write_brick(node, kind, codec, stats, &payload)
            .unwrap_err();
        assert!(matches!(e, FormatError::Misuse(_)), "{e}");
        assert!(e.to_string().contains(needle), "{needle}: {e}");
    }
    // Nothing above was recorded: the node can still be written, once.
    w.write_brick(0, BrickKind::Data, Codec::None, data(0.0, 0.0), &raw)
        .unwrap();
    let e = w
        .write_brick(0, BrickKind::Data, Codec::None, data(0.0, 0.0), &raw)
        .unwrap_err();
    assert!(e.to_string().contains("written twice"), "{e}");

    // Integer stored types cannot hold missing voxels, so no empty bricks.
    let s16 = util::sample(util::Spec {
        dtype: DType::U16,
        ..util::small_f32()
    });
    let w = VoltWriter::create(
        &dir.path().join("u.volt"),
        s16.geometry.clone(),
        DType::U16,
        false,
    )
    .unwrap();
    let empty = BrickStats {
        min: nan,
        max: nan,
        mean: nan,
        valid_fraction: 0.0,
        err_max: 0.0,
        err_rms: 0.0,
    };
    let e = w
        .write_brick(1, BrickKind::Empty, Codec::None, empty, &[])
        .unwrap_err();
    assert!(e.to_string().contains("cannot hold missing voxels"), "{e}");
    let e = w
        .write_brick(1, BrickKind::Constant, Codec::None, constant(1.5), &[])
        .unwrap_err();
    assert!(e.to_string().contains("representable as u16"), "{e}");
    let e = w
        .write_brick(1, BrickKind::Constant, Codec::None, constant(65536.0), &[])
        .unwrap_err();
    assert!(e.to_string().contains("representable as u16"), "{e}");
    w.write_brick(1, BrickKind::Constant, Codec::None, constant(65535.0), &[])
        .unwrap();
}

/// Whether `dir`'s file system takes a direct write of one page: where it does, the writer
/// must use it for whole-page payloads.
fn takes_direct_io(dir: &Path) -> bool {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::fs::{FileExt, OpenOptionsExt};
        let path = dir.join("probe");
        let Ok(f) = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .custom_flags(libc::O_DIRECT)
            .open(&path)
        else {
            return false;
        };
        let buf = vec![0u8; 8192];
        let at = buf.as_ptr().align_offset(4096);
        let ok = f.write_all_at(&buf[at..at + 4096], 0).is_ok();
        drop(f);
        std::fs::remove_file(&path).unwrap();
        ok
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = dir;
        false
    }
}

/// Direct I/O changes how payloads reach the disk, not what is written: files written with
/// [`WriteIo::Auto`] from page-aligned and from unaligned payload memory (the bounce buffer),
/// in scrambled order, are byte for byte the buffered writer's, for bricks of whole pages
/// (raw f32 and u8 bricks of 16³ are 4 and 1 pages) and of less (8³ f32, buffered either way).
#[test]
fn direct_and_buffered_writes_give_the_same_file() {
    // On the build's own disk rather than in a temporary folder that may be a tmpfs.
    let dir = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap();
    let direct_here = takes_direct_io(dir.path());
    let specs = [
        util::Spec {
            dims: [40, 30, 20],
            brick: 16,
            ghost: 2,
            dtype: DType::F32,
        },
        util::Spec {
            dims: [30, 17, 25],
            brick: 16,
            ghost: 2,
            dtype: DType::U8,
        },
        util::small_f32(),
    ];
    for (n, spec) in specs.into_iter().enumerate() {
        let whole_pages = spec.brick == 16;
        let s = util::sample(spec);
        let write = |name: &str, io: WriteIo, shift: usize| {
            let path = dir.path().join(format!("{n}-{name}.volt"));
            let w = VoltWriter::create(&path, s.geometry.clone(), s.dtype, false)
                .unwrap()
                .with_io(io);
            let count = s.bricks.len() as u32;
            for k in 0..count {
                let i = (k * 7 + 3) % count;
                let i = if count % 7 == 0 { count - 1 - k } else { i };
                let b = &s.bricks[i as usize];
                let mut mem = vec![0u8; b.payload.len() + 8192];
                let at = mem.as_ptr().align_offset(4096) + shift;
                mem[at..at + b.payload.len()].copy_from_slice(&b.payload);
                w.write_brick(i, b.kind, b.codec, b.stats, &mem[at..at + b.payload.len()])
                    .unwrap();
            }
            let direct = w.direct_bytes();
            w.finish(&s.meta).unwrap();
            (std::fs::read(&path).unwrap(), direct)
        };
        // Every raw payload of whole pages goes direct where the file system takes it.
        let raw: u64 = s
            .bricks
            .iter()
            .filter(|b| b.kind == BrickKind::Data && b.codec == Codec::None)
            .map(|b| b.payload.len() as u64)
            .sum();
        assert!(raw > 0, "spec {n} has raw bricks");
        // (on a kernel of larger pages only the payloads that happen to lie on them)
        let granule = volt_format::direct_io_granule();
        let expected = match granule {
            Some(4096) if direct_here && whole_pages => Some(raw),
            Some(_) if direct_here && whole_pages => None,
            _ => Some(0),
        };
        let (reference, direct) = write("buffered", WriteIo::Buffered, 0);
        assert_eq!(direct, 0, "buffered means buffered");
        VoltIndex::parse(&reference).unwrap();
        for shift in [0, 1, 64] {
            let (bytes, direct) = write(&format!("auto{shift}"), WriteIo::Auto, shift);
            assert!(
                bytes == reference,
                "spec {n}, memory offset {shift}: files differ"
            );
            match expected {
                Some(e) => assert_eq!(direct, e, "spec {n}, memory offset {shift}: direct bytes"),
                None => assert!(direct <= raw, "spec {n}: more direct bytes than raw ones"),
            }
        }
    }
    if !direct_here {
        eprintln!(
            "{}: no direct I/O here; only the buffered path was compared",
            dir.path().display()
        );
    }
}
