//! Tests against the real files in /work/shared/data (see its README.md) plus synthetic
//! files for the error paths.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use super::layout;
use super::*;

/// The shared data folder. Fails loudly (never skips) when it is missing.
fn data_dir() -> PathBuf {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    assert!(
        d.join("README.md").is_file(),
        "shared test data not found at {} (expected the checkout at /work/main and the data at /work/shared/data)",
        d.display()
    );
    d
}

fn data(rel: &str) -> PathBuf {
    let p = data_dir().join(rel);
    assert!(p.is_file(), "shared test file missing: {}", p.display());
    p
}

fn open_ok(path: &Path, ov: &Overrides) -> Box<dyn VolumeSource> {
    open(path, ov).unwrap_or_else(|e| panic!("open {}: {e}", path.display()))
}

fn open_err(path: &Path, ov: &Overrides) -> InputError {
    match open(path, ov) {
        Ok(s) => panic!("open {} should fail, got {:?}", path.display(), s.desc()),
        Err(e) => e,
    }
}

fn raw_ov(dims: [u64; 3], dtype: DType) -> Overrides {
    Overrides {
        dims: Some(dims),
        dtype: Some(dtype),
        ..Default::default()
    }
}

/// Reads the whole volume in full-row slabs of `step` layers (native order).
fn read_all_step(src: &mut dyn VolumeSource, step: u64) -> Vec<u8> {
    let d = src.desc().clone();
    let layer = (d.dims[0] * d.dims[1]) as usize * d.dtype.size();
    let mut out = vec![0u8; layer * d.dims[2] as usize];
    let mut z = 0;
    while z < d.dims[2] {
        let z1 = (z + step).min(d.dims[2]);
        let dst = &mut out[z as usize * layer..z1 as usize * layer];
        src.read_box(z..z1, 0..d.dims[1], 0..d.dims[0], dst)
            .unwrap_or_else(|e| panic!("read_box z {z}..{z1}: {e}"));
        z = z1;
    }
    out
}

fn read_all(src: &mut dyn VolumeSource) -> Vec<u8> {
    read_all_step(src, 5)
}

/// The box `z, y, x` cut out of a full native-order volume.
fn slice(full: &[u8], d: &VolumeDesc, z: Range<u64>, y: Range<u64>, x: Range<u64>) -> Vec<u8> {
    let s = d.dtype.size();
    let (dx, dy) = (d.dims[0] as usize, d.dims[1] as usize);
    let mut out = Vec::new();
    for zi in z {
        for yi in y.clone() {
            let at = ((zi as usize * dy + yi as usize) * dx + x.start as usize) * s;
            out.extend_from_slice(&full[at..at + (x.end - x.start) as usize * s]);
        }
    }
    out
}

fn read_box_vec(
    src: &mut dyn VolumeSource,
    z: Range<u64>,
    y: Range<u64>,
    x: Range<u64>,
) -> Vec<u8> {
    let d = src.desc().clone();
    let n = (z.end - z.start) * (y.end - y.start) * (x.end - x.start);
    let mut out = vec![0u8; n as usize * d.dtype.size()];
    src.read_box(z.clone(), y.clone(), x.clone(), &mut out)
        .unwrap_or_else(|e| panic!("read_box {z:?} {y:?} {x:?}: {e}"));
    out
}

/// Sub-boxes in an order that forces forward skips, z restarts and cache hits; each must
/// equal the same box cut from `full`.
fn check_sub_boxes(src: &mut dyn VolumeSource, full: &[u8]) {
    let d = src.desc().clone();
    let [dx, dy, dz] = d.dims;
    let boxes = [
        (dz / 2..dz, 0..dy, 0..dx),                       // full rows, second half
        (0..1, 0..dy, 0..dx),                             // restart at 0
        (1..dz.min(4), dy / 3..dy / 2 + 1, 0..dx),        // full x, y subset
        (2..dz.min(3), 1..dy.min(5), dx / 4..dx / 2 + 1), // x and y subset (cached layer)
        (dz - 1..dz, dy - 1..dy, dx - 1..dx),             // last voxel
        (0..dz, dy / 2..dy / 2 + 1, dx / 3..dx / 3 + 2),  // thin column through all z
        (dz / 3..dz / 3 + 1, 0..dy, 0..dx),               // back again, full layer
        (0..dz, 0..dy, 0..dx),                            // everything
        (dz / 2..dz / 2, 0..dy, 0..dx),                   // empty
    ];
    for (z, y, x) in boxes {
        let got = read_box_vec(src, z.clone(), y.clone(), x.clone());
        assert!(
            got == slice(full, &d, z.clone(), y.clone(), x.clone()),
            "{}: box {z:?} {y:?} {x:?} differs",
            d.source_name
        );
    }
}

fn le_i16(b: &[u8]) -> Vec<i16> {
    b.chunks_exact(2)
        .map(|c| i16::from_le_bytes([c[0], c[1]]))
        .collect()
}

fn ne_i16(b: &[u8]) -> Vec<i16> {
    b.chunks_exact(2)
        .map(|c| i16::from_ne_bytes([c[0], c[1]]))
        .collect()
}

fn ne_u16(b: &[u8]) -> Vec<u16> {
    b.chunks_exact(2)
        .map(|c| u16::from_ne_bytes([c[0], c[1]]))
        .collect()
}

fn ne_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn tmpdir() -> tempfile::TempDir {
    tempfile::tempdir().expect("temp dir")
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    fs::write(&p, bytes).expect("write temp file");
    p
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

/// A 5x4x3 int16 test volume, value = linear index * 7 - 100, little-endian.
fn small_i16_le() -> Vec<u8> {
    (0..60i16)
        .flat_map(|i| (i * 7 - 100).to_le_bytes())
        .collect()
}

// ---------------------------------------------------------------------------------------
// Real files

#[test]
fn scivis_nucleon_raw_u8() {
    let p = data("scivis/nucleon/nucleon_41x41x41_uint8.raw");
    let bytes = fs::read(&p).unwrap();
    let mut src = open_ok(&p, &raw_ov([41, 41, 41], DType::U8));
    let d = src.desc().clone();
    assert_eq!(
        (d.format, d.dims, d.dtype, d.source_size),
        ("raw", [41, 41, 41], DType::U8, 68_921)
    );
    assert_eq!(d.spacing, None);
    let all = read_all(&mut *src);
    assert!(all == bytes);
    assert_eq!(all.iter().max(), Some(&249));
    check_sub_boxes(&mut *src, &bytes);
}

#[test]
fn voreen_walnut_raw_u16_le() {
    let p = data("voreen_walnut/walnut.raw");
    let bytes = fs::read(&p).unwrap();
    let ov = Overrides {
        spacing: Some([0.015625; 3]),
        ..raw_ov([128, 96, 114], DType::U16)
    };
    let mut src = open_ok(&p, &ov);
    assert_eq!(src.desc().spacing, Some([0.015625; 3]));
    assert_eq!(src.desc().endian, Endian::Little);
    let all = read_all(&mut *src);
    let v = ne_u16(&all);
    let manual: Vec<u16> = bytes
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    assert!(v == manual);
    assert_eq!(v.iter().max(), Some(&22526));
    check_sub_boxes(&mut *src, &all);

    // The README's endianness check: read big-endian the maximum would be 65364.
    let ov = Overrides {
        endian: Some(Endian::Big),
        ..raw_ov([128, 96, 114], DType::U16)
    };
    let mut be = open_ok(&p, &ov);
    assert_eq!(ne_u16(&read_all(&mut *be)).iter().max(), Some(&65364));
}

#[test]
fn mitgcm_lev_t_raw_f32_big_endian() {
    let p = data("mitgcm_global_ocean/lev_t.bin");
    let bytes = fs::read(&p).unwrap();
    let ov = Overrides {
        endian: Some(Endian::Big),
        ..raw_ov([90, 40, 180], DType::F32)
    };
    let mut src = open_ok(&p, &ov);
    let all = read_all_step(&mut *src, 7);
    let v = ne_f32(&all);
    assert_eq!(v.len(), 648_000);
    let manual = |i: usize| f32::from_be_bytes(bytes[4 * i..4 * i + 4].try_into().unwrap());
    for i in [0, 1, 89, 90, 3599, 3600, 54_000, 323_456, 647_999] {
        assert_eq!(v[i].to_bits(), manual(i).to_bits(), "voxel {i}");
    }
    assert_eq!(v.iter().filter(|&&t| t == 0.0).count(), 295_176);
    let (lo, hi) = v
        .iter()
        .filter(|&&t| t != 0.0)
        .fold((f32::MAX, f32::MIN), |(a, b), &t| (a.min(t), b.max(t)));
    assert!(
        (lo - -5.59).abs() < 0.01 && (hi - 30.27).abs() < 0.01,
        "range {lo}..{hi}"
    );
    // One voxel: month 3, level 2 -> z = 3*15+2, at lat 20, lon 45.
    let z = 3 * 15 + 2;
    let one = read_box_vec(&mut *src, z..z + 1, 20..21, 45..46);
    assert_eq!(
        f32::from_ne_bytes(one[..4].try_into().unwrap()).to_bits(),
        manual((z as usize * 40 + 20) * 90 + 45).to_bits()
    );
    check_sub_boxes(&mut *src, &all);
}

const BALL_FILES: [&str; 7] = [
    "BallBinary30x30x30.nrrd",
    "BallBinary30x30x30.nhdr",
    "BallBinary30x30x30_gz.nrrd",
    "BallBinary30x30x30_bz2.nrrd",
    "BallBinary30x30x30_gz_lineskip.nrrd",
    "BallBinary30x30x30_byteskip_minus_one.nhdr",
    "BallBinary30x30x30_gz_byteskip_minus_one.nrrd",
];

#[test]
fn pynrrd_ball_all_variants_identical() {
    let reference = le_i16(&fs::read(data("pynrrd_ball/BallBinary30x30x30.raw")).unwrap());
    for name in BALL_FILES {
        let p = data(&format!("pynrrd_ball/{name}"));
        let mut src = open_ok(&p, &Overrides::default());
        let d = src.desc().clone();
        assert_eq!(
            (d.format, d.dims, d.dtype),
            ("nrrd", [30, 30, 30], DType::I16),
            "{name}"
        );
        assert_eq!(d.spacing, Some([1.0; 3]), "{name}");
        assert_eq!(d.origin, Some([0.0; 3]), "{name}");
        let all = read_all_step(&mut *src, 4);
        let v = ne_i16(&all);
        assert!(
            v == reference,
            "{name}: voxels differ from BallBinary30x30x30.raw"
        );
        let mut set: Vec<i16> = v.clone();
        set.sort_unstable();
        set.dedup();
        assert_eq!(set, [0, 257], "{name}");
        check_sub_boxes(&mut *src, &all);
    }
}

#[test]
fn voreen_nucleon_nrrd_equals_scivis() {
    let p = data("voreen_nucleon_nrrd/nucleon.nrrd");
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!(
        (d.dims, d.dtype, d.spacing),
        ([41, 41, 41], DType::U8, Some([1.0; 3]))
    );
    assert_eq!(d.source_size, 68_921);
    let scivis = fs::read(data("scivis/nucleon/nucleon_41x41x41_uint8.raw")).unwrap();
    assert!(read_all(&mut *src) == scivis);
}

#[test]
fn vtk_headsq_multi_file() {
    let p = data("vtk_headsq/quarter.nhdr");
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!(
        (d.dims, d.dtype, d.endian),
        ([64, 64, 93], DType::I16, Endian::Little)
    );
    assert_eq!(d.spacing, Some([3.2, 3.2, 1.5]));
    assert_eq!(d.source_size, 93 * 8192);
    let manual: Vec<u8> = (1..=93)
        .flat_map(|i| fs::read(data(&format!("vtk_headsq/quarter.{i}"))).unwrap())
        .collect();
    // 3-layer slabs straddle file boundaries in every call.
    let all = read_all_step(&mut *src, 3);
    let v = ne_i16(&all);
    assert!(v == le_i16(&manual));
    assert_eq!((v.iter().min(), v.iter().max()), (Some(&0), Some(&3926)));
    check_sub_boxes(&mut *src, &all);
}

#[test]
fn vtk_headmr_metaimage() {
    let p = data("vtk_headmr/HeadMRVolume.mhd");
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!(
        (d.format, d.dims, d.dtype),
        ("metaimage", [48, 62, 42], DType::U8)
    );
    assert_eq!(d.spacing, Some([4.0; 3]));
    let raw = fs::read(data("vtk_headmr/HeadMRVolume.raw")).unwrap();
    let all = read_all(&mut *src);
    assert!(all == raw);
    assert_eq!(all.iter().max(), Some(&255));
    check_sub_boxes(&mut *src, &all);
}

#[test]
fn vtk_frogtissue_zlib_metaimage() {
    let p = data("vtk_frogtissue/frogtissue.mhd");
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!((d.dims, d.dtype), ([500, 470, 136], DType::U8));
    assert_eq!(d.spacing, Some([1.0, 1.0, 1.5]));
    assert_eq!(d.origin, Some([0.0; 3]));
    assert_eq!(d.source_size, 262_087);
    // Reading the last layer checks that the stream ends exactly there.
    let all = read_all_step(&mut *src, 16);
    assert_eq!(all.len(), 31_960_000);
    let mut seen = [false; 256];
    all.iter().for_each(|&b| seen[b as usize] = true);
    let allowed: Vec<usize> = (0..=17)
        .chain([20, 21])
        .chain(23..=27)
        .chain([29])
        .collect();
    for (label, &s) in seen.iter().enumerate() {
        assert!(!s || allowed.contains(&label), "unexpected label {label}");
    }
    // Independent inflate of the whole file: same bytes, same total length.
    let z = fs::read(data("vtk_frogtissue/frogtissue.zraw")).unwrap();
    let mut inflated = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::ZlibDecoder::new(&z[..]), &mut inflated).unwrap();
    assert_eq!(inflated.len(), 31_960_000);
    assert!(inflated == all);
    check_sub_boxes(&mut *src, &all);
}

#[test]
fn vtk_ironprot_from_its_header() {
    let p = data("vtk_ironprot/ironProt.vtk");
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!(d.format, "vtk");
    assert_eq!((d.dims, d.dtype), ([68, 68, 68], DType::U8));
    // ASPECT_RATIO (the version-1 name of SPACING) and ORIGIN.
    assert_eq!(d.spacing, Some([1.0, 1.0, 1.0]));
    assert_eq!(d.origin, Some([0.0, 0.0, 0.0]));
    // The data follows `LOOKUP_TABLE default`, at byte 209; the trailing newline is ignored.
    let bytes = fs::read(&p).unwrap();
    assert!(read_all(&mut *src)[..] == bytes[209..209 + 314_432]);
}

/// A legacy VTK file of `body` after the header lines `head` (joined by newlines).
fn vtk_file(dir: &Path, name: &str, head: &[&str], body: &[u8]) -> PathBuf {
    let mut b = head.join("\n").into_bytes();
    b.push(b'\n');
    b.extend_from_slice(body);
    write(dir, name, &b)
}

#[test]
fn vtk_binary_ascii_and_header_variants() {
    let dir = tmpdir();
    let vals: Vec<f32> = (0..5 * 4 * 3).map(|i| i as f32 * 0.5 - 7.25).collect();
    let be: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
    let ne: Vec<u8> = vals.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let head = [
        "# vtk DataFile Version 3.0",
        "BINARY",
        "binary",
        "DATASET STRUCTURED_POINTS",
        "ORIGIN -1 2.5 3",
        "DIMENSIONS 5 4 3",
        "SPACING 0.5 2 4",
        "POINT_DATA 60",
        "SCALARS temperature float 1",
        "LOOKUP_TABLE default",
    ];
    // A title that reads BINARY, keywords in another order, lower case, and a second array
    // after the first (ignored).
    let mut body = be.clone();
    body.extend_from_slice(b"\nSCALARS other float\nLOOKUP_TABLE default\n");
    body.extend_from_slice(&be);
    let p = vtk_file(dir.path(), "f.vtk", &head, &body);
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!(
        (d.dims, d.dtype, d.endian),
        ([5, 4, 3], DType::F32, Endian::Big)
    );
    assert_eq!(d.spacing, Some([0.5, 2.0, 4.0]));
    assert_eq!(d.origin, Some([-1.0, 2.5, 3.0]));
    assert!(read_all(&mut *src) == ne);
    // No LOOKUP_TABLE line: the data starts after SCALARS.
    let p = vtk_file(dir.path(), "nolut.vtk", &head[..9], &be);
    assert!(read_all(&mut *open_ok(&p, &Overrides::default())) == ne);
    // A renamed file is recognised by its first line.
    let p = vtk_file(dir.path(), "renamed.dat", &head, &be);
    assert_eq!(open_ok(&p, &Overrides::default()).desc().format, "vtk");
    // ASCII short, values spread over lines as writers do.
    let shorts: Vec<i16> = (0..60).map(|i| (i * 37 % 101 - 50) as i16).collect();
    let text: String = shorts
        .chunks(9)
        .map(|c| {
            c.iter()
                .map(|v| v.to_string())
                .collect::<Vec<_>>()
                .join(" ")
                + "\n"
        })
        .collect();
    let mut h = head;
    h[2] = "ASCII";
    h[8] = "SCALARS s short";
    // A second array after the first, as VTK writes them.
    let text = format!("{text}SCALARS other short\nLOOKUP_TABLE default\n{text}");
    let p = vtk_file(dir.path(), "a.vtk", &h, text.as_bytes());
    let mut src = open_ok(&p, &Overrides::default());
    assert_eq!(src.desc().dtype, DType::I16);
    let want: Vec<u8> = shorts.iter().flat_map(|v| v.to_ne_bytes()).collect();
    assert!(read_all(&mut *src) == want);
}

#[test]
fn vtk_files_that_are_not_volumes_are_named() {
    let dir = tmpdir();
    let base = [
        "# vtk DataFile Version 3.0",
        "t",
        "BINARY",
        "DATASET STRUCTURED_POINTS",
        "DIMENSIONS 2 2 2",
        "POINT_DATA 8",
        "SCALARS s unsigned_char",
        "LOOKUP_TABLE default",
    ];
    let body = [7u8; 8];
    let cases: &[(usize, &str, &str)] = &[
        (3, "DATASET RECTILINEAR_GRID", "(line 4)"),
        (3, "DATASET RECTILINEAR_GRID", "only STRUCTURED_POINTS"),
        (
            5,
            "POINT_DATA 9",
            "POINT_DATA 9 is not the 8 points of DIMENSIONS 2 2 2",
        ),
        (5, "CELL_DATA 1", "CELL_DATA: only point data"),
        (6, "SCALARS s float 3", "3 components"),
        (6, "SCALARS s int", "int"),
        (6, "VECTORS v float", "VECTORS before any SCALARS"),
        (4, "DIMENSIONS 2 2", "DIMENSIONS needs three integers"),
        (4, "SPACING 1 -1 1", "must be positive"),
        (2, "BINARYX", "expected ASCII or BINARY"),
        (0, "# vtk Data", "expected `# vtk DataFile Version"),
    ];
    for (i, &(at, line, says)) in cases.iter().enumerate() {
        let mut h = base.to_vec();
        h[at] = line;
        let p = vtk_file(dir.path(), &format!("bad{i}.vtk"), &h, &body);
        let e = open_err(&p, &Overrides::default()).to_string();
        assert!(
            e.contains(says) && e.contains(&format!("bad{i}.vtk")),
            "{line}: {e}"
        );
    }
    let e = open_err(
        &vtk_file(
            dir.path(),
            "int.vtk",
            &{
                let mut h = base.to_vec();
                h[6] = "SCALARS s int";
                h
            },
            &body,
        ),
        &Overrides::default(),
    )
    .to_string();
    assert!(
        e.contains("unsigned_short (u16)"),
        "the supported types are listed: {e}"
    );
    // No DIMENSIONS; the data one byte short.
    let mut h = base.to_vec();
    h.remove(4);
    let e = open_err(
        &vtk_file(dir.path(), "nodims.vtk", &h, &body),
        &Overrides::default(),
    );
    assert!(e.to_string().contains("missing `DIMENSIONS`"), "{e}");
    let e = open_err(
        &vtk_file(dir.path(), "short.vtk", &base, &body[..7]),
        &Overrides::default(),
    );
    assert!(matches!(e, InputError::SizeMismatch { .. }), "{e}");
}

/// Every truncation of a VTK file, and every header byte replaced by a few others, opens
/// or fails with an error, and what opens reads or fails with an error: no panic.
#[test]
fn vtk_header_damage_is_an_error_not_a_panic() {
    let dir = tmpdir();
    let head = [
        "# vtk DataFile Version 3.0",
        "t",
        "BINARY",
        "DATASET STRUCTURED_POINTS",
        "DIMENSIONS 3 2 2",
        "SPACING 1 1 2",
        "ORIGIN 0 0 0",
        "POINT_DATA 12",
        "SCALARS s unsigned_short",
        "LOOKUP_TABLE default",
    ];
    let body: Vec<u8> = (0..24u8).collect();
    let good = fs::read(vtk_file(dir.path(), "good.vtk", &head, &body)).unwrap();
    let header_len = good.len() - body.len();
    let p = dir.path().join("damaged.vtk");
    let try_open = |bytes: &[u8]| {
        fs::write(&p, bytes).unwrap();
        if let Ok(mut src) = open_with(&p, &Overrides::default(), &OpenOptions::default()) {
            let d = src.desc().clone();
            let n = d.dims.iter().product::<u64>() as usize * d.dtype.size();
            if n <= 1 << 20 {
                let mut out = vec![0u8; n];
                let _ = src.read_box(0..d.dims[2], 0..d.dims[1], 0..d.dims[0], &mut out);
            }
        }
    };
    for cut in 0..good.len() {
        try_open(&good[..cut]);
    }
    for i in 0..header_len {
        for b in [b'\n', b' ', b'9', b'X', b'-', 0xff] {
            let mut bad = good.clone();
            bad[i] = b;
            try_open(&bad);
        }
    }
}

#[test]
fn vtk_ironprot_trailing_byte() {
    let p = data("vtk_ironprot/ironProt.vtk");
    let ov = Overrides {
        header_bytes: Some(209),
        ..raw_ov([68, 68, 68], DType::U8)
    };
    // 209 + 68^3 = 314641 but the file has one more byte (a trailing newline): with --dims and
    // --dtype replacing the header's, the length is checked exactly, as for raw input.
    let e = open_err(&p, &ov);
    assert!(
        matches!(
            e,
            InputError::SizeMismatch {
                expected: 314_641,
                found: 314_642,
                ..
            }
        ),
        "{e}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("314641") && msg.contains("314642") && msg.contains("ironProt.vtk"),
        "{msg}"
    );
    // With allow_trailing_bytes the extra byte is ignored.
    let mut src = open_with(
        &p,
        &ov,
        &OpenOptions {
            allow_trailing_bytes: true,
        },
    )
    .unwrap();
    let bytes = fs::read(&p).unwrap();
    let all = read_all(&mut *src);
    assert!(all[..] == bytes[209..209 + 314_432]);
    let zeros = all.iter().filter(|&&b| b == 0).count() as f64 / all.len() as f64;
    assert!((0.6..0.7).contains(&zeros), "zero fraction {zeros}");
}

#[test]
fn pynrrd_simple4d_squeezed() {
    let p = data("pynrrd_ball/test_simple4d_raw.nrrd");
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!((d.dims, d.dtype), ([1, 1, 1], DType::F64));
    // The 4th axis has direction `none` and is the one dropped.
    assert_eq!(d.spacing, Some([1.5, 1.5, 1.0]));
    let bytes = fs::read(&p).unwrap();
    // The file ends with a stray newline after the 8 data bytes: ignored for headers.
    let at = bytes.len() - 9;
    let want = f64::from_le_bytes(bytes[at..at + 8].try_into().unwrap());
    let got = read_box_vec(&mut *src, 0..1, 0..1, 0..1);
    assert_eq!(
        f64::from_ne_bytes(got[..8].try_into().unwrap()).to_bits(),
        want.to_bits()
    );
    // With a --dtype flag the length must match exactly, and then the newline is an error.
    let e = open_err(
        &p,
        &Overrides {
            dtype: Some(DType::F64),
            ..Default::default()
        },
    );
    assert!(
        matches!(e, InputError::SizeMismatch { found: 339, .. }),
        "{e}"
    );
}

#[test]
fn pynrrd_custom_fields_ascii() {
    let p = data("pynrrd_ball/test_customFields.nrrd");
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!((d.dims, d.dtype), ([27, 1, 1], DType::U8));
    assert_eq!(
        d.spacing,
        Some(["1.0458000000000001".parse().unwrap(), 1.0, 1.0])
    );
    let all = read_all(&mut *src);
    assert_eq!(all, (1..=27).collect::<Vec<u8>>());
    assert_eq!(read_box_vec(&mut *src, 0..1, 0..1, 10..13), [11, 12, 13]);
}

// ---------------------------------------------------------------------------------------
// Behaviour on synthetic files

#[test]
fn uncached_stream_path_matches() {
    // Cache budget 0: sub-boxes are decoded row by row, straight into `out`.
    let p = data("pynrrd_ball/BallBinary30x30x30_gz.nrrd");
    let reference = fs::read(data("pynrrd_ball/BallBinary30x30x30.raw")).unwrap();
    let reference: Vec<u8> = le_i16(&reference)
        .iter()
        .flat_map(|v| v.to_ne_bytes())
        .collect();
    let lay = nrrd::parse(&p, &Overrides::default()).unwrap();
    let budget = stream::Budget {
        cache_bytes: 0,
        ..stream::Budget::DEFAULT
    };
    let mut src = layout::build_with_budget(lay, &OpenOptions::default(), budget).unwrap();
    check_sub_boxes(&mut *src, &reference);
}

#[test]
fn gzip_byte_skip_applies_after_decompression() {
    let dir = tmpdir();
    let vol = small_i16_le();
    let mut junk = b"0123456789abcdefghij".to_vec(); // 20 decoded bytes before the voxels
    junk.extend_from_slice(&vol);
    let z = gzip(&junk);
    let head = |skip: &str| {
        format!("NRRD0004\ntype: int16\ndimension: 3\nsizes: 5 4 3\nendian: little\nencoding: gzip\nbyte skip: {skip}\n\n")
    };
    let want: Vec<u8> = le_i16(&vol).iter().flat_map(|v| v.to_ne_bytes()).collect();
    for skip in ["20", "-1"] {
        let mut f = head(skip).into_bytes();
        f.extend_from_slice(&z);
        let p = write(dir.path(), &format!("skip{skip}.nrrd"), &f);
        let mut src = open_ok(&p, &Overrides::default());
        let all = read_all_step(&mut *src, 2);
        assert!(all == want, "byte skip {skip}");
        check_sub_boxes(&mut *src, &want);
    }
    // Without the skip the stream is 20 bytes too long: caught at the end of the data.
    let mut f = head("0").into_bytes();
    f.extend_from_slice(&z);
    let p = write(dir.path(), "noskip.nrrd", &f);
    let mut src = open_ok(&p, &Overrides::default());
    let mut out = vec![0u8; 120];
    let e = src.read_box(0..3, 0..4, 0..5, &mut out).unwrap_err();
    assert!(
        matches!(e, InputError::StreamLong { expected: 120, .. }),
        "{e}"
    );
}

#[test]
fn nrrd_big_endian_bzip2_and_list_files() {
    let dir = tmpdir();
    let vol = small_i16_le();
    let want: Vec<u8> = le_i16(&vol).iter().flat_map(|v| v.to_ne_bytes()).collect();
    let be: Vec<u8> = le_i16(&vol).iter().flat_map(|v| v.to_be_bytes()).collect();
    let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::default());
    e.write_all(&be).unwrap();
    let mut f = b"NRRD0005\ntype: signed short int\ndimension: 3\nsizes: 5 4 3\nendian: big\nencoding: bz2\nspacings: 0.5 -2 3\n\n".to_vec();
    f.extend_from_slice(&e.finish().unwrap());
    let p = write(dir.path(), "be.nrrd", &f);
    let mut src = open_ok(&p, &Overrides::default());
    assert_eq!(src.desc().spacing, Some([0.5, 2.0, 3.0]));
    assert!(read_all(&mut *src) == want);

    // LIST of 3 per-layer files (implicit subdim 2), and LIST 3 with slabs of z.
    for (i, layer) in be.chunks(40).enumerate() {
        write(dir.path(), &format!("part{i}.bin"), layer);
    }
    let h = "NRRD0004\ntype: short\ndimension: 3\nsizes: 5 4 3\nendian: big\nencoding: raw\ndata file: LIST\npart0.bin\npart1.bin\npart2.bin\n";
    let p = write(dir.path(), "list.nhdr", h.as_bytes());
    let mut src = open_ok(&p, &Overrides::default());
    assert!(read_all_step(&mut *src, 2) == want);
    check_sub_boxes(&mut *src, &want);
    write(dir.path(), "slab0.bin", &be[..40]);
    write(dir.path(), "slab1.bin", &be[40..80]);
    let h = "NRRD0004\ntype: short\ndimension: 3\nsizes: 5 4 2\nendian: big\nencoding: raw\ndata file: LIST 3\nslab0.bin\nslab1.bin\n";
    let p = write(dir.path(), "list3.nhdr", h.as_bytes());
    let mut src = open_ok(&p, &Overrides::default());
    assert!(read_all(&mut *src) == want[..80]);
    // Numbered files with a zero-padded template and a negative step.
    write(dir.path(), "s002.bin", &be[..40]);
    write(dir.path(), "s001.bin", &be[40..80]);
    write(dir.path(), "s000.bin", &be[80..]);
    let h = "NRRD0004\ntype: short\ndimension: 3\nsizes: 5 4 3\nendian: big\nencoding: raw\ndata file: s%03d.bin 2 0 -1\n";
    let p = write(dir.path(), "num.nhdr", h.as_bytes());
    let mut src = open_ok(&p, &Overrides::default());
    assert!(read_all(&mut *src) == want);
}

#[test]
fn metaimage_local_msb_and_header_size() {
    let dir = tmpdir();
    let vol = small_i16_le();
    let want: Vec<u8> = le_i16(&vol).iter().flat_map(|v| v.to_ne_bytes()).collect();
    let be: Vec<u8> = le_i16(&vol).iter().flat_map(|v| v.to_be_bytes()).collect();
    let mut f = b"ObjectType = Image\nNDims = 3\nDimSize = 5 4 3\nElementType = MET_SHORT\nBinaryDataByteOrderMSB = True\nElementSpacing = 1 2 3\nOffset = -1 -2 -3\nElementDataFile = LOCAL\n".to_vec();
    f.extend_from_slice(&be);
    let p = write(dir.path(), "v.mha", &f);
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!(
        (d.dims, d.endian, d.spacing, d.origin),
        (
            [5, 4, 3],
            Endian::Big,
            Some([1.0, 2.0, 3.0]),
            Some([-1.0, -2.0, -3.0])
        )
    );
    assert!(read_all(&mut *src) == want);

    // HeaderSize = -1: the voxels are the last bytes of the data file.
    let mut data_file = vec![0xAAu8; 33];
    data_file.extend_from_slice(&vol);
    write(dir.path(), "v.raw", &data_file);
    let h = "NDims = 3\nDimSize = 5 4 3\nElementType = MET_SHORT\nHeaderSize = -1\nElementDataFile = v.raw\n";
    let p = write(dir.path(), "v.mhd", h.as_bytes());
    assert!(read_all(&mut *open_ok(&p, &Overrides::default())) == want);
    let h = "NDims = 3\nDimSize = 5 4 3\nElementType = MET_SHORT\nHeaderSize = 33\nElementDataFile = v.raw\n";
    let p = write(dir.path(), "v33.mhd", h.as_bytes());
    assert!(read_all(&mut *open_ok(&p, &Overrides::default())) == want);
    // --header-bytes replaces HeaderSize.
    let h = "NDims = 3\nDimSize = 5 4 3\nElementType = MET_SHORT\nHeaderSize = 7\nElementDataFile = v.raw\n";
    let p = write(dir.path(), "v7.mhd", h.as_bytes());
    let ov = Overrides {
        header_bytes: Some(33),
        ..Default::default()
    };
    assert!(read_all(&mut *open_ok(&p, &ov)) == want);
}

#[test]
fn data_file_lists_in_both_formats() {
    // Per-layer files listed in the header (one reader each), and lists that do not tile the
    // array, refused with the header line and both counts.
    let dir = tmpdir();
    let vol = small_i16_le();
    let want: Vec<u8> = le_i16(&vol).iter().flat_map(|v| v.to_ne_bytes()).collect();
    let be: Vec<u8> = le_i16(&vol).iter().flat_map(|v| v.to_be_bytes()).collect();
    for (i, layer) in be.chunks(40).enumerate() {
        write(dir.path(), &format!("layer{i}.bin"), layer);
    }
    let mha = |n: usize, list: &str| {
        let names: String = (0..n).map(|i| format!("layer{i}.bin\n")).collect();
        format!("NDims = 3\nDimSize = 5 4 3\nElementType = MET_SHORT\nBinaryDataByteOrderMSB = True\nElementDataFile = {list}\n{names}")
    };
    let p = write(dir.path(), "list.mhd", mha(3, "LIST").as_bytes());
    assert!(read_all(&mut *open_ok(&p, &Overrides::default())) == want);
    let p = write(dir.path(), "list2d.mhd", mha(3, "LIST 2D").as_bytes());
    assert!(read_all(&mut *open_ok(&p, &Overrides::default())) == want);
    let p = write(dir.path(), "short.mhd", mha(2, "LIST").as_bytes());
    let m = open_err(&p, &Overrides::default()).to_string();
    assert!(
        m.contains("expected 3 data files") && m.contains("found 2"),
        "{m}"
    );
    assert!(m.contains("short.mhd"), "{m}");
    let h = "NRRD0004\ntype: short\ndimension: 3\nsizes: 5 4 3\nendian: big\nencoding: raw\ndata file: LIST\nlayer0.bin\nlayer1.bin\n";
    let p = write(dir.path(), "short.nhdr", h.as_bytes());
    let m = open_err(&p, &Overrides::default()).to_string();
    assert!(
        m.contains("expected 3 data files") && m.contains("found 2"),
        "{m}"
    );
    assert!(m.contains("short.nhdr") && m.contains("line 7"), "{m}");
}

#[test]
fn header_spacings_unknown_zero_and_infinite() {
    // NaN (the headers' "unknown") is 1 on that axis alone; zero or an infinity is refused
    // with the header line, unless --spacing replaces the header's spacing.
    let dir = tmpdir();
    write(dir.path(), "v.raw", &[0u8; 2 * 3 * 4]);
    let nrrd = |sp: &str| {
        format!("NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 3 4\nspacings: {sp}\nencoding: raw\ndata file: v.raw\n")
    };
    let mhd = |sp: &str| {
        format!("NDims = 3\nDimSize = 2 3 4\nElementType = MET_UCHAR\nElementSpacing = {sp}\nElementDataFile = v.raw\n")
    };
    for (name, header) in [("a.nhdr", nrrd("2 nan -4")), ("a.mhd", mhd("2 nan -4"))] {
        let p = write(dir.path(), name, header.as_bytes());
        assert_eq!(
            open_ok(&p, &Overrides::default()).desc().spacing,
            Some([2.0, 1.0, 4.0])
        );
    }
    for (name, header, line) in [
        ("z.nhdr", nrrd("2 0 4"), "line 5"),
        ("i.nhdr", nrrd("2 inf 4"), "line 5"),
        ("z.mhd", mhd("2 0 4"), "line 4"),
    ] {
        let p = write(dir.path(), name, header.as_bytes());
        let m = open_err(&p, &Overrides::default()).to_string();
        assert!(
            m.contains(name) && m.contains(line) && m.contains("--spacing"),
            "{m}"
        );
        let ov = Overrides {
            spacing: Some([1.0, 2.0, 3.0]),
            ..Default::default()
        };
        assert_eq!(open_ok(&p, &ov).desc().spacing, Some([1.0, 2.0, 3.0]));
    }
}

#[test]
fn nrrd_detected_by_content() {
    let dir = tmpdir();
    let bytes = fs::read(data("pynrrd_ball/BallBinary30x30x30_gz.nrrd")).unwrap();
    let p = write(dir.path(), "ball.dat", &bytes);
    let src = open_ok(&p, &Overrides::default());
    assert_eq!(src.desc().format, "nrrd");
}

#[test]
fn flags_override_header() {
    let p = data("pynrrd_ball/BallBinary30x30x30.nrrd");
    // Same bytes read as 60x30x15 u16 with a new spacing: fine, sizes agree.
    let ov = Overrides {
        dims: Some([60, 30, 15]),
        dtype: Some(DType::U16),
        spacing: Some([2.0; 3]),
        ..Default::default()
    };
    let src = open_ok(&p, &ov);
    assert_eq!(
        (src.desc().dims, src.desc().dtype, src.desc().spacing),
        ([60, 30, 15], DType::U16, Some([2.0; 3]))
    );
    // Dims that do not match the file's length: error with both numbers.
    let ov = Overrides {
        dims: Some([30, 30, 29]),
        ..Default::default()
    };
    let e = open_err(&p, &ov);
    let msg = e.to_string();
    assert!(
        matches!(e, InputError::SizeMismatch { .. })
            && msg.contains("52496")
            && msg.contains("54296"),
        "{msg}"
    );
}

// ---------------------------------------------------------------------------------------
// Bad input

#[test]
fn raw_size_mismatch_names_both_sizes() {
    let p = data("scivis/nucleon/nucleon_41x41x41_uint8.raw");
    let e = open_err(&p, &raw_ov([40, 41, 41], DType::U8));
    let msg = e.to_string();
    assert!(
        msg.contains("67240")
            && msg.contains("68921")
            && msg.contains("nucleon_41x41x41_uint8.raw"),
        "{msg}"
    );
    let e = open_err(
        &p,
        &Overrides {
            header_bytes: Some(1),
            ..raw_ov([41, 41, 41], DType::U8)
        },
    );
    assert!(e.to_string().contains("68922"), "{e}");
}

#[test]
fn raw_needs_dims_and_dtype() {
    // A name without dims and type: both flags are needed.
    let p = data("scivis/bucky/Bucky.raw");
    let e = open_err(&p, &Overrides::default());
    assert!(
        matches!(e, InputError::Invalid { .. }) && e.to_string().contains("--dims"),
        "{e}"
    );
    let e = open_err(
        &p,
        &Overrides {
            dims: Some([32, 32, 32]),
            ..Default::default()
        },
    );
    assert!(e.to_string().contains("--dtype"), "{e}");
    // --time with a header as long as the file.
    let e = open_err(
        &p,
        &Overrides {
            header_bytes: Some(32768),
            record: Some(0),
            ..raw_ov([32, 32, 32], DType::U8)
        },
    );
    assert!(
        e.to_string().contains("ends within the 32768-byte header"),
        "{e}"
    );
    // An Open SciVis name gives both, and the warning says so; the flags replace the name
    // only together (one alone would mix the name's guess with the flag's).
    let p = data("scivis/nucleon/nucleon_41x41x41_uint8.raw");
    let src = open_ok(&p, &Overrides::default());
    assert_eq!(
        (src.desc().dims, src.desc().dtype),
        ([41, 41, 41], DType::U8)
    );
    assert!(src.desc().notes[0].contains("as its name says"));
    let ov = Overrides {
        dims: Some([41, 41, 41]),
        ..Default::default()
    };
    assert!(open_err(&p, &ov).to_string().contains("needs --dtype"));
    assert!(open_ok(&p, &raw_ov([41, 41, 41], DType::U8))
        .desc()
        .notes
        .is_empty());
    let dir = tmpdir();
    for (name, want) in [
        ("a_3x4x5_float32.raw", Some(([3, 4, 5], DType::F32))),
        (
            "ct_scan_512x512x300_INT16.bin",
            Some(([512, 512, 300], DType::I16)),
        ),
        ("x_2x2x2_u16_v2.raw", Some(([2, 2, 2], DType::U16))),
        ("a_3x4_float32.raw", None),
        ("a_3x0x5_float32.raw", None),
        ("a_3x4x5_int8.raw", None),
        ("3x4x5_float64", Some(([3, 4, 5], DType::F64))),
    ] {
        let bytes = want.map_or(8, |(d, t): ([u64; 3], DType)| {
            d.iter().product::<u64>() as usize * t.size()
        });
        let p = write(dir.path(), name, &vec![0; bytes]);
        match want {
            Some((d, t)) => {
                let src = open_ok(&p, &Overrides::default());
                assert_eq!((src.desc().dims, src.desc().dtype), (d, t), "{name}");
            }
            None => {
                let e = open_err(&p, &Overrides::default()).to_string();
                assert!(e.contains("needs --dims and --dtype"), "{name}: {e}");
            }
        }
    }
}

#[test]
fn zero_and_overflowing_dims() {
    let p = data("scivis/nucleon/nucleon_41x41x41_uint8.raw");
    let e = open_err(&p, &raw_ov([41, 0, 41], DType::U8));
    assert!(
        matches!(e, InputError::BadDims { .. }) && e.to_string().contains("at least 1"),
        "{e}"
    );
    let e = open_err(&p, &raw_ov([u64::MAX / 2, 3, 1], DType::U16));
    assert!(
        matches!(e, InputError::BadDims { .. }) && e.to_string().contains("overflows"),
        "{e}"
    );
    let dir = tmpdir();
    let h = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 0 4\nencoding: raw\n\n";
    let e = open_err(
        &write(dir.path(), "zero.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(matches!(e, InputError::BadDims { .. }), "{e}");
    let h =
        "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4294967296 4294967296 2\nencoding: raw\n\n";
    let e = open_err(
        &write(dir.path(), "huge.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(
        matches!(e, InputError::BadDims { .. }) && e.to_string().contains("overflows"),
        "{e}"
    );
}

#[test]
fn unsupported_and_unknown_types() {
    let dir = tmpdir();
    for (ty, line_has) in [
        ("int32", "int32"),
        ("signed char", "signed char"),
        ("quux", "quux"),
        ("int64_t", "int64_t"),
    ] {
        let h = format!("NRRD0004\ndimension: 3\ntype: {ty}\nsizes: 1 1 1\nendian: little\nencoding: raw\n\n\0\0\0\0\0\0\0\0");
        let p = write(dir.path(), "t.nrrd", h.as_bytes());
        let e = open_err(&p, &Overrides::default());
        let msg = e.to_string();
        assert!(
            matches!(e, InputError::UnsupportedType { line: Some(3), .. }),
            "{msg}"
        );
        assert!(
            msg.contains(line_has) && msg.contains("supported: ") && msg.contains("t.nrrd"),
            "{msg}"
        );
    }
    let h = "NDims = 3\nDimSize = 1 1 1\nElementType = MET_CHAR\nElementDataFile = LOCAL\n\0";
    let e = open_err(
        &write(dir.path(), "t.mha", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(
        matches!(e, InputError::UnsupportedType { .. }) && e.to_string().contains("MET_UCHAR"),
        "{e}"
    );
}

#[test]
fn malformed_header_line() {
    let dir = tmpdir();
    let h = "NRRD0004\ntype: uchar\nthis line has no colon\ndimension: 3\n\n";
    let e = open_err(
        &write(dir.path(), "m.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(
        matches!(e, InputError::Header { line: 3, .. }) && e.to_string().contains("m.nrrd"),
        "{e}"
    );
    let h = "NRRD0004\ntype: uchar\ndimension: three\nsizes: 1 1 1\nencoding: raw\n\n\0";
    let e = open_err(
        &write(dir.path(), "m2.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(matches!(e, InputError::Header { line: 3, .. }), "{e}");
    let h = "NRRD0004\ntype: float\ndimension: 3\nsizes: 1 1 1\nencoding: raw\nspace directions: (1,0,0) (0,1 (0,0,1)\nendian: little\n\n\0\0\0\0";
    let e = open_err(
        &write(dir.path(), "m3.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(matches!(e, InputError::Header { line: 6, .. }), "{e}");
    let e = open_err(
        &write(dir.path(), "m4.nrrd", b"NRRD0009\n"),
        &Overrides::default(),
    );
    assert!(matches!(e, InputError::Header { line: 1, .. }), "{e}");
    let h = "NDims = 3\nDimSize 1 1 1\nElementDataFile = LOCAL\n";
    let e = open_err(
        &write(dir.path(), "m.mhd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(matches!(e, InputError::Header { line: 2, .. }), "{e}");
}

#[test]
fn contradictory_header() {
    let dir = tmpdir();
    let h = "NRRD0004\ntype: short\ndimension: 3\nsizes: 30 30\nendian: little\nencoding: raw\n\n";
    let e = open_err(
        &write(dir.path(), "c.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    let msg = e.to_string();
    assert!(
        matches!(e, InputError::Header { line: 4, .. })
            && msg.contains("sizes has 2 entries")
            && msg.contains("is 3"),
        "{msg}"
    );
    let h = "NRRD0004\ntype: short\ndimension: 3\nsizes: 2 2 2\nspacings: 1 1 1\nspace directions: (1,0,0) (0,1,0) (0,0,1)\nendian: little\nencoding: raw\n\n";
    let e = open_err(
        &write(dir.path(), "c2.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(
        matches!(e, InputError::Header { line: 6, .. }) && e.to_string().contains("only one"),
        "{e}"
    );
    let h = "NRRD0004\ntype: short\ndimension: 3\ntype: float\n\n";
    let e = open_err(
        &write(dir.path(), "c3.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(
        matches!(e, InputError::Header { line: 4, .. }) && e.to_string().contains("twice"),
        "{e}"
    );
    let h = "NDims = 3\nDimSize = 2 2 2\nElementType = MET_UCHAR\nElementByteOrderMSB = True\nBinaryDataByteOrderMSB = False\nElementDataFile = LOCAL\n";
    let e = open_err(
        &write(dir.path(), "c.mha", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(matches!(e, InputError::Header { line: 5, .. }), "{e}");
    // Multi-byte data without byte order.
    let h = "NRRD0004\ntype: short\ndimension: 3\nsizes: 1 1 1\nencoding: raw\n\n\0\0";
    let e = open_err(
        &write(dir.path(), "c4.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(e.to_string().contains("endian"), "{e}");
    // A 4-D volume whose extra axis is not size 1.
    let h = "NRRD0004\ntype: uchar\ndimension: 4\nsizes: 3 2 2 2\nencoding: raw\n\n";
    let e = open_err(
        &write(dir.path(), "c5.nrrd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(
        matches!(e, InputError::BadDims { .. }) && e.to_string().contains("size-1"),
        "{e}"
    );
    // Wrong number of numbered files.
    let h =
        "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 3\nencoding: raw\ndata file: f%d 1 4 1\n";
    let e = open_err(
        &write(dir.path(), "c6.nhdr", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(
        matches!(e, InputError::Header { line: 6, .. }) && e.to_string().contains("found 4"),
        "{e}"
    );
}

#[test]
fn missing_detached_data_file() {
    let dir = tmpdir();
    let h =
        "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: raw\ndata file: nope.raw\n";
    let p = write(dir.path(), "d.nhdr", h.as_bytes());
    let e = open_err(&p, &Overrides::default());
    let msg = e.to_string();
    assert!(
        matches!(e, InputError::MissingDataFile { .. })
            && msg.contains("nope.raw")
            && msg.contains("d.nhdr"),
        "{msg}"
    );
    let h = "NDims = 3\nDimSize = 2 2 2\nElementType = MET_UCHAR\nElementDataFile = gone.raw\n";
    let e = open_err(
        &write(dir.path(), "d.mhd", h.as_bytes()),
        &Overrides::default(),
    );
    assert!(
        matches!(e, InputError::MissingDataFile { .. }) && e.to_string().contains("gone.raw"),
        "{e}"
    );
}

#[test]
fn truncated_gzip_while_streaming() {
    let dir = tmpdir();
    let bytes = fs::read(data("pynrrd_ball/BallBinary30x30x30_gz.nrrd")).unwrap();
    let p = write(dir.path(), "cut.nrrd", &bytes[..bytes.len() - 600]);
    let mut src = open_ok(&p, &Overrides::default());
    let mut out = vec![0u8; 30 * 30 * 2 * 30];
    let e = src.read_box(0..30, 0..30, 0..30, &mut out).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(
            e,
            InputError::Decode { .. } | InputError::StreamShort { .. }
        ),
        "{msg}"
    );
    assert!(msg.contains("cut.nrrd") && msg.contains("gzip"), "{msg}");
    // After the error the decoder restarts: the intact first layer still reads right, and the
    // damaged part fails again instead of returning shifted data.
    let reference = fs::read(data("pynrrd_ball/BallBinary30x30x30.raw")).unwrap();
    let first: Vec<u8> = le_i16(&reference[..1800])
        .iter()
        .flat_map(|v| v.to_ne_bytes())
        .collect();
    assert!(read_box_vec(&mut *src, 0..1, 0..30, 0..30) == first);
    assert!(src.read_box(0..30, 0..30, 0..30, &mut out).is_err());
    // Losing only the 8-byte trailer (CRC and length) is still an error.
    let p = write(dir.path(), "cut8.nrrd", &bytes[..bytes.len() - 8]);
    let mut src = open_ok(&p, &Overrides::default());
    assert!(src.read_box(0..30, 0..30, 0..30, &mut out).is_err());
}

#[test]
fn raw_truncated_while_streaming() {
    let dir = tmpdir();
    let p = write(dir.path(), "shrink.raw", &[7u8; 4 * 4 * 4]);
    let mut src = open_ok(&p, &raw_ov([4, 4, 4], DType::U8));
    fs::OpenOptions::new()
        .write(true)
        .open(&p)
        .unwrap()
        .set_len(40)
        .unwrap();
    let mut out = vec![0u8; 32];
    let e = src.read_box(2..4, 0..4, 0..4, &mut out).unwrap_err();
    let msg = e.to_string();
    assert!(
        matches!(e, InputError::Truncated { offset: 32, .. })
            && msg.contains("shrink.raw")
            && msg.contains("32"),
        "{msg}"
    );
}

#[test]
fn bad_read_box_requests() {
    let p = data("scivis/nucleon/nucleon_41x41x41_uint8.raw");
    let mut src = open_ok(&p, &raw_ov([41, 41, 41], DType::U8));
    let mut out = vec![0u8; 10];
    assert!(matches!(
        src.read_box(0..1, 0..1, 0..10, &mut out[..9]),
        Err(InputError::BadBox { .. })
    ));
    assert!(matches!(
        src.read_box(40..42, 0..1, 0..5, &mut out),
        Err(InputError::BadBox { .. })
    ));
    #[allow(clippy::reversed_empty_ranges)]
    let r = src.read_box(3..2, 0..1, 0..1, &mut out);
    assert!(matches!(r, Err(InputError::BadBox { .. })));
}

#[test]
fn header_size_is_capped() {
    let dir = tmpdir();
    let mut h = b"NRRD0004\n".to_vec();
    while h.len() <= layout::HEADER_CAP + 10 {
        h.extend_from_slice(b"# filler comment line\n");
    }
    let e = open_err(&write(dir.path(), "big.nrrd", &h), &Overrides::default());
    assert!(e.to_string().contains("longer than"), "{e}");
}

#[test]
fn file_name_templates() {
    let many = |s: &str| match layout::parse_pattern(s) {
        Some(Ok(layout::DataFiles::Many { names, subdim })) => (names, subdim),
        other => panic!("{s}: {other:?}"),
    };
    assert_eq!(
        many("quarter.%d 1 3 1").0,
        ["quarter.1", "quarter.2", "quarter.3"]
    );
    assert_eq!(
        many("s%03d.raw 9 11 2 2"),
        (
            vec!["s009.raw".to_string(), "s011.raw".to_string()],
            Some(2)
        )
    );
    assert_eq!(many("a%-3d| 5 5 1").0, ["a5  |"]);
    assert!(layout::parse_pattern("plain name.raw").is_none());
    assert!(matches!(layout::parse_pattern("x%d 1 5 -1"), Some(Err(_))));
    assert!(matches!(layout::parse_pattern("x%d 1 5 0"), Some(Err(_))));
    assert!(matches!(layout::parse_pattern("x%d%d 1 5 1"), Some(Err(_))));
}

#[test]
fn only_uncompressed_sources_are_random_access() {
    // The planner cuts a random-access source into more columns than its budget forces; a
    // forward-decoding one would decode its stream again for each.
    let dir = tmpdir();
    let vol = small_i16_le();
    let raw = write(dir.path(), "v.raw", &vol);
    assert!(open_ok(&raw, &raw_ov([5, 4, 3], DType::I16)).random_access());
    let head = "NRRD0004\ntype: int16\ndimension: 3\nsizes: 5 4 3\nendian: little\n";
    let mut plain = format!("{head}encoding: raw\n\n").into_bytes();
    plain.extend_from_slice(&vol);
    let p = write(dir.path(), "plain.nrrd", &plain);
    assert!(open_ok(&p, &Overrides::default()).random_access());
    let mut gz = format!("{head}encoding: gzip\n\n").into_bytes();
    gz.extend_from_slice(&gzip(&vol));
    let p = write(dir.path(), "gz.nrrd", &gz);
    assert!(!open_ok(&p, &Overrides::default()).random_access());
    let text = format!("{head}encoding: ascii\n\n{}", "1 ".repeat(60));
    let p = write(dir.path(), "text.nrrd", text.as_bytes());
    assert!(!open_ok(&p, &Overrides::default()).random_access());
}

/// Direction cosines that volt does not apply (it keeps the file's voxel order and takes only
/// the axes' lengths) are noted for the user, naming the header line; axis-aligned ones, a
/// non-spatial `none` axis and identity matrices are not.
#[test]
fn rotated_or_flipped_axes_are_noted() {
    let dir = tmpdir();
    let nrrd = |name: &str, dirs: &str, dims: &str, sizes: &str| {
        let h = format!(
            "NRRD0004\ntype: uchar\ndimension: {dims}\nsizes: {sizes}\nencoding: raw\nspace directions: {dirs}\n\n"
        );
        let n: usize = sizes
            .split(' ')
            .map(|s| s.parse::<usize>().unwrap())
            .product();
        let mut b = h.into_bytes();
        b.extend(std::iter::repeat_n(7u8, n));
        open_ok(&write(dir.path(), name, &b), &Overrides::default())
            .desc()
            .notes
            .clone()
    };
    assert!(nrrd("a.nrrd", "(1.5,0,0) (0,2,0) (0,0,1)", "3", "2 2 2").is_empty());
    assert!(nrrd("n.nrrd", "none (1,0,0) (0,1,0) (0,0,1)", "4", "1 2 2 2").is_empty());
    // rounded cosines of an axis-aligned grid
    assert!(nrrd("r.nrrd", "(1,1e-12,0) (0,1,0) (0,0,1)", "3", "2 2 2").is_empty());
    for (name, dirs) in [
        ("rot.nrrd", "(0.7071,0.7071,0) (-0.7071,0.7071,0) (0,0,1)"),
        ("flip.nrrd", "(-1,0,0) (0,1,0) (0,0,1)"),
        ("perm.nrrd", "(0,1,0) (1,0,0) (0,0,1)"),
    ] {
        let notes = nrrd(name, dirs, "3", "2 2 2");
        assert!(
            notes.len() == 1
                && notes[0].contains(name)
                && notes[0].contains("line 6")
                && notes[0].contains("not rotated"),
            "{name}: {notes:?}"
        );
    }
    let mhd = |name: &str, matrix: &str| {
        let h = format!(
            "NDims = 3\nDimSize = 2 2 2\nElementType = MET_UCHAR\n{matrix}ElementDataFile = LOCAL\n"
        );
        let mut b = h.into_bytes();
        b.extend([7u8; 8]);
        open_ok(&write(dir.path(), name, &b), &Overrides::default())
            .desc()
            .notes
            .clone()
    };
    assert!(mhd("i.mhd", "TransformMatrix = 1 0 0 0 1 0 0 0 1\n").is_empty());
    assert!(mhd("none.mhd", "").is_empty());
    for (name, m) in [
        ("t.mhd", "TransformMatrix = 1 0 0 0 -1 0 0 0 1\n"),
        ("o.mhd", "Orientation = 0 1 0 1 0 0 0 0 1\n"),
        ("short.mhd", "Rotation = 1 0 0 1\n"),
    ] {
        let notes = mhd(name, m);
        assert!(
            notes.len() == 1 && notes[0].contains(name) && notes[0].contains("line 4"),
            "{name}: {notes:?}"
        );
    }
}

/// The VTK XML image data files written by VTK itself (testdata/vti/make.py).
fn vti_fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("testdata/vti")
        .join(name)
}

/// make.py's arrays, native order: "temp" (f32, NaN at (3, 2, 1)) and "count" (u16).
fn vti_values() -> (Vec<f32>, Vec<u16>) {
    let (nx, ny, nz) = (7usize, 5usize, 4usize);
    let temp = (0..nx * ny * nz)
        .map(|i| {
            let (x, y, z) = (i % nx, (i / nx) % ny, i / (nx * ny));
            if (x, y, z) == (3, 2, 1) {
                f32::NAN
            } else {
                (x + 10 * y + 100 * z) as f32 / 4.0
            }
        })
        .collect();
    let count = (0..nx * ny * nz).map(|i| (7 * i % 65536) as u16).collect();
    (temp, count)
}

#[test]
fn vti_every_storage_mode_vtk_writes() {
    let (temp, count) = vti_values();
    let temp_bytes: Vec<u8> = temp.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let count_bytes: Vec<u8> = count.iter().flat_map(|v| v.to_ne_bytes()).collect();
    for (name, dtype, want, in_place) in [
        ("appended-raw.vti", DType::F32, &temp_bytes, true),
        ("appended-raw-zlib.vti", DType::F32, &temp_bytes, false),
        (
            "appended-raw-zlib-uint64.vti",
            DType::F32,
            &temp_bytes,
            false,
        ),
        ("appended-base64.vti", DType::F32, &temp_bytes, false),
        ("appended-base64-zlib.vti", DType::F32, &temp_bytes, false),
        ("binary.vti", DType::F32, &temp_bytes, false),
        ("binary-zlib.vti", DType::F32, &temp_bytes, false),
        ("ascii.vti", DType::F32, &temp_bytes, false),
        ("big-endian-uint64.vti", DType::F32, &temp_bytes, true),
        // whole blocks (the table's last size 0), big-endian UInt64 table, base64
        (
            "base64-zlib-whole-blocks-be64.vti",
            DType::F32,
            &temp_bytes,
            false,
        ),
        // no Scalars attribute: the first point array
        ("no-scalars.vti", DType::U16, &count_bytes, false),
    ] {
        let p = vti_fixture(name);
        let mut src = open_ok(&p, &Overrides::default());
        let d = src.desc().clone();
        assert_eq!(
            (d.dims, d.dtype, d.format),
            ([7, 5, 4], dtype, "vti"),
            "{name}"
        );
        assert_eq!(d.spacing, Some([0.5, 1.0, 2.5]), "{name}");
        // Origin plus the extent's first index times the spacing.
        assert_eq!(d.origin, Some([11.0, 20.0, 42.5]), "{name}");
        assert!(d.notes.is_empty(), "{name}: {:?}", d.notes);
        let got = read_all(&mut *src);
        assert!(&got == want, "{name}: voxels differ");
        // Uncompressed appended arrays are read in place (by offset), the others decoded.
        let l = vti::parse(&p, &Overrides::default()).unwrap();
        assert_eq!(
            l.encoding == layout::Encoding::Raw,
            in_place,
            "{name}: {:?}",
            l.encoding
        );
        // Any box, in any order, decodes the same (the stream sources re-open and skip).
        let b = read_box_vec(&mut *src, 1..3, 2..5, 3..7);
        assert_eq!(b, slice(&got, &d, 1..3, 2..5, 3..7), "{name}");
    }
    // An XML declaration, a comment and a DOCTYPE before the root, and another extension:
    // recognised by content, the offsets (relative to the appended data) unchanged.
    let dir = tmpdir();
    let mut b = b"\xef\xbb\xbf<?xml version=\"1.0\"?>\n<!-- by hand -->\n<!DOCTYPE x>\n".to_vec();
    b.extend(fs::read(vti_fixture("appended-raw-zlib.vti")).unwrap());
    let p = write(dir.path(), "renamed.xml", &b);
    let mut src = open_ok(&p, &Overrides::default());
    assert_eq!(src.desc().format, "vti");
    assert!(read_all(&mut *src) == temp_bytes);
    // A piece of a larger image (as in a .pvti set): the piece's extent is the volume, placed
    // by its corner, and a note says so.
    let p = vti_variant(dir.path(), "appended-raw-zlib.vti", "piece.vti", |b| {
        replace(
            b,
            r#"WholeExtent="2 8 0 4 5 8""#,
            r#"WholeExtent="0 8 0 9 5 20""#,
        )
    });
    let mut src = open_ok(&p, &Overrides::default());
    let d = src.desc().clone();
    assert_eq!((d.dims, d.origin), ([7, 5, 4], Some([11.0, 20.0, 42.5])));
    assert!(
        d.notes.len() == 1 && d.notes[0].contains("(a .pvti piece)"),
        "{:?}",
        d.notes
    );
    assert!(read_all(&mut *src) == temp_bytes);
    // A --spacing override places the points by it: the corner at index (2, 0, 5) moves too.
    let ov = Overrides {
        spacing: Some([2.0, 3.0, 4.0]),
        ..Overrides::default()
    };
    let d = open_ok(&vti_fixture("appended-raw.vti"), &ov)
        .desc()
        .clone();
    assert_eq!(
        (d.spacing, d.origin),
        (Some([2.0, 3.0, 4.0]), Some([14.0, 20.0, 50.0]))
    );
    // Information keys before an inline array's data (VTK writes an array's known range so),
    // ASCII and base64 alike; anything else there is named.
    let key = "\n<InformationKey name=\"L2_NORM_RANGE\" location=\"vtkDataArray\" length=\"2\">\n\
               <Value index=\"0\">\n0\n</Value>\n<Value index=\"1\">\n86.5\n</Value>\n\
               </InformationKey>\n<InformationKey name=\"X\" location=\"y\"/>";
    for from in ["ascii.vti", "binary.vti", "binary-zlib.vti"] {
        let open_tag = format!(
            "<DataArray type=\"Float32\" Name=\"temp\" format=\"{}\" RangeMin=\"0\" RangeMax=\"86.5\">",
            if from == "ascii.vti" { "ascii" } else { "binary" }
        );
        let p = vti_variant(dir.path(), from, "keys.vti", |b| {
            replace(b, &open_tag, &format!("{open_tag}{key}"))
        });
        let mut src = open_ok(&p, &Overrides::default());
        assert!(read_all(&mut *src) == temp_bytes, "{from}");
        let p = vti_variant(dir.path(), from, "child.vti", |b| {
            replace(b, &open_tag, &format!("{open_tag}<Value/>"))
        });
        let e = vti::parse(&p, &Overrides::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("<Value> where the data of DataArray \"temp\"") && e.contains("child.vti"),
            "{from}: {e}"
        );
    }
    // No Origin attribute: VTK's default, 0, shifted by the extent's corner.
    let p = vti_variant(dir.path(), "appended-raw.vti", "no-origin.vti", |b| {
        replace(b, r#" Origin="10 20 30""#, "")
    });
    let d = open_ok(&p, &Overrides::default()).desc().clone();
    assert_eq!(d.origin, Some([1.0, 0.0, 12.5]));
}

/// The fixtures' parallel images (written by vtkXMLPImageDataWriter, testdata/vti/make.py): the
/// same image as the .vti fixtures in 4 zlib pieces, 3 uncompressed ones and 6 base64 ones
/// (split along z too), neighbours sharing their common face's points, and 4 pieces with a
/// ghost layer each (GhostLevel 1, a vtkGhostType array beside); each also with one
/// piece open at a time (every read reopening one).
#[test]
fn pvti_pieces_read_as_one_volume() {
    let (temp, _) = vti_values();
    let temp_bytes: Vec<u8> = temp.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let opened = [
        ("parallel-4.pvti", false),
        ("parallel-3.pvti", true),
        ("parallel-6.pvti", false),
        ("parallel-ghost.pvti", false),
    ]
    .into_iter()
    .flat_map(|(name, random)| {
        let p = vti_fixture(name);
        let capped = match vti::parse_any(&p, &Overrides::default()).unwrap() {
            vti::Parsed::Parallel(spec) => pvti::open_capped(
                &p,
                spec,
                &Overrides::default(),
                &OpenOptions::default(),
                Some(1),
            )
            .unwrap(),
            vti::Parsed::Image(..) => panic!("{name}: not parallel"),
        };
        [
            (name, random, open_ok(&p, &Overrides::default())),
            (name, random, capped),
        ]
    });
    for (name, random, mut src) in opened {
        let d = src.desc().clone();
        assert_eq!(
            (d.dims, d.dtype, d.format, d.spacing, d.origin),
            (
                [7, 5, 4],
                DType::F32,
                "pvti",
                Some([0.5, 1.0, 2.5]),
                Some([11.0, 20.0, 42.5])
            ),
            "{name}"
        );
        assert!(d.notes.is_empty(), "{name}: {:?}", d.notes);
        assert_eq!(src.random_access(), random, "{name}");
        let got = read_all(&mut *src);
        assert!(got == temp_bytes, "{name}: voxels differ");
        // Boxes across the pieces' shared faces, within one piece (whole layers of the box, or
        // whole rows), and single points.
        for (z, y, x) in [
            (1..3, 1..4, 2..6),
            (0..4, 0..2, 0..3),
            (2..3, 4..5, 6..7),
            (0..4, 0..5, 3..4),
            (0..4, 0..5, 0..3),
        ] {
            let b = read_box_vec(&mut *src, z.clone(), y.clone(), x.clone());
            assert_eq!(b, slice(&got, &d, z, y, x), "{name}");
        }
    }
    // The .pvti's array, whatever a piece's own Scalars says.
    let dir = tmpdir();
    let d = dir.path();
    copy_pieces(d, "parallel-4", 4);
    let p = vti_variant(d, "parallel-4.pvti", "count.pvti", |b| {
        replace(b, r#"Scalars="temp""#, r#"Scalars="count""#)
    });
    let mut src = open_ok(&p, &Overrides::default());
    assert_eq!(src.desc().dtype, DType::U16);
    let (_, count) = vti_values();
    let want: Vec<u8> = count.iter().flat_map(|v| v.to_ne_bytes()).collect();
    assert!(read_all(&mut *src) == want);
}

/// Copies the piece files NAME_0.vti … of a fixture set into `dir`, beside edited .pvti files.
fn copy_pieces(dir: &Path, name: &str, n: usize) {
    for i in 0..n {
        let f = format!("{name}_{i}.vti");
        fs::copy(vti_fixture(&f), dir.join(&f)).unwrap();
    }
}

#[test]
fn pvti_pieces_that_do_not_make_the_image_are_named() {
    let dir = tmpdir();
    let d = dir.path();
    copy_pieces(d, "parallel-4", 4);
    let err = |name: &str, edit: &dyn Fn(&mut Vec<u8>)| {
        let p = vti_variant(d, "parallel-4.pvti", name, edit);
        let e = match open(&p, &Overrides::default()) {
            Ok(_) => panic!("{name} opened"),
            Err(e) => e.to_string(),
        };
        assert!(e.contains(name), "{name}: {e}");
        e
    };
    // A piece file that is not there: its line and path.
    let e = err("gone.pvti", &|b| {
        replace(b, "parallel-4_2.vti", "parallel-4_9.vti")
    });
    assert!(
        e.contains("piece on line 9") && e.contains("parallel-4_9.vti"),
        "{e}"
    );
    // A piece left out: the first point no piece holds.
    let e = err("hole.pvti", &|b| {
        replace(
            b,
            r#"<Piece Extent="5 8 2 4 5 8" Source="parallel-4_3.vti"/>"#,
            "",
        )
    });
    assert!(e.contains("no piece holds point [6, 3, 5]"), "{e}");
    // A piece whose file holds another size than its Extent says.
    let e = err("size.pvti", &|b| {
        replace(b, r#"Extent="5 8 0 2 5 8""#, r#"Extent="5 8 0 1 5 8""#)
    });
    assert!(
        e.contains("holds the extent [5, 8, 0, 2, 5, 8] where the .pvti says [5, 8, 0, 1, 5, 8]"),
        "{e}"
    );
    // A piece outside the image.
    let e = err("out.pvti", &|b| {
        replace(b, r#"Extent="5 8 0 2 5 8""#, r#"Extent="5 9 0 2 5 8""#)
    });
    assert!(
        e.contains("line 9") && e.contains("reaches outside the WholeExtent"),
        "{e}"
    );
    // The .pvti's type against the pieces'.
    let e = err("type.pvti", &|b| {
        replace(
            b,
            r#"<PDataArray type="Float32" Name="temp"/>"#,
            r#"<PDataArray type="Float64" Name="temp"/>"#,
        )
    });
    assert!(
        e.contains("holds f32 voxels where the .pvti's \"temp\" is f64"),
        "{e}"
    );
    // No pieces; an array the pieces lack.
    let e = err("none.pvti", &|b| {
        let kept: String = std::str::from_utf8(b)
            .unwrap()
            .lines()
            .filter(|l| !l.trim_start().starts_with("<Piece "))
            .map(|l| format!("{l}\n"))
            .collect();
        *b = kept.into_bytes();
    });
    assert!(e.contains("no <Piece"), "{e}");
    let e = err("array.pvti", &|b| {
        replace(b, r#"Scalars="temp""#, r#"Scalars="salt""#)
    });
    assert!(e.contains("Scalars=\"salt\", but its arrays are"), "{e}");
    // Piece files that are not .vti files: a folder, something else.
    let e = err("folder.pvti", &|b| replace(b, "parallel-4_2.vti", "."));
    assert!(e.contains("is not a regular file"), "{e}");
    write(d, "junk.vti", b"0123456789 no markup here");
    let e = err("junk.pvti", &|b| replace(b, "parallel-4_2.vti", "junk.vti"));
    assert!(e.contains("does not start like a VTK XML file"), "{e}");
    // Refused from the extents alone, before any piece file is opened (none of these exist):
    // one piece listed over and over, and more boundaries than the coverage check takes.
    let list = |name: &str, whole: &str, pieces: &[String]| {
        let mut t = format!(
            "<VTKFile type=\"PImageData\" version=\"0.1\">\n<PImageData WholeExtent=\"{whole}\">\n\
             <PPointData><PDataArray type=\"UInt8\" Name=\"v\"/></PPointData>\n"
        );
        for p in pieces {
            t += &format!("<Piece Extent=\"{p}\" Source=\"absent.vti\"/>\n");
        }
        t += "</PImageData>\n</VTKFile>\n";
        let p = write(d, name, t.as_bytes());
        match open(&p, &Overrides::default()) {
            Ok(_) => panic!("{name} opened"),
            Err(e) => e.to_string(),
        }
    };
    let e = list(
        "again.pvti",
        "0 9 0 9 0 9",
        &vec!["0 9 0 9 0 9".to_string(); 17],
    );
    assert!(e.contains("more than 16 times over"), "{e}");
    let steps: Vec<String> = (0..450)
        .map(|k| {
            let (a, b) = (2 * k, 2 * k + 1);
            format!("{a} {b} {a} {b} {a} {b}")
        })
        .collect();
    let e = list("cuts.pvti", "0 999 0 999 0 999", &steps);
    assert!(e.contains("too many to check that they cover"), "{e}");
    // A list longer than a .pvti may name, refused while it is read.
    let many = vec!["0 0 0 0 0 0".to_string(); pvti::MAX_PIECES + 1];
    let e = list("many.pvti", "0 0 0 0 0 0", &many);
    assert!(e.contains("more than 262144 pieces"), "{e}");
    // Flags that describe raw data.
    let ov = Overrides {
        dims: Some([7, 5, 4]),
        ..Overrides::default()
    };
    let e = match open(&vti_fixture("parallel-3.pvti"), &ov) {
        Ok(_) => panic!("--dims accepted"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("--dims do not apply to a .pvti"), "{e}");
}

fn vti_variant(dir: &Path, from: &str, name: &str, edit: impl Fn(&mut Vec<u8>)) -> PathBuf {
    let mut b = fs::read(vti_fixture(from)).unwrap();
    edit(&mut b);
    write(dir, name, &b)
}

fn replace(b: &mut Vec<u8>, from: &str, to: &str) {
    let s = b
        .windows(from.len())
        .position(|w| w == from.as_bytes())
        .unwrap_or_else(|| panic!("{from:?} not in the file"));
    b.splice(s..s + from.len(), to.bytes());
}

#[test]
fn vti_files_that_are_not_volumes_are_named() {
    let dir = tmpdir();
    let d = dir.path();
    let cases: Vec<(PathBuf, &str)> = vec![
        (
            vti_variant(d, "appended-raw.vti", "p.pvti", |b| {
                replace(b, r#"type="ImageData""#, r#"type="PImageData""#)
            }),
            // read as a parallel image, whose pieces name their files
            "<Piece> without a Source file",
        ),
        (
            vti_variant(d, "appended-raw.vti", "grid.vti", |b| {
                replace(b, r#"type="ImageData""#, r#"type="RectilinearGrid""#)
            }),
            "only ImageData",
        ),
        (
            vti_variant(d, "appended-raw-zlib.vti", "lz4.vti", |b| {
                replace(b, "vtkZLibDataCompressor", "vtkLZ4DataCompressor")
            }),
            "vtkLZ4DataCompressor",
        ),
        (
            vti_variant(d, "appended-raw.vti", "vec.vti", |b| {
                replace(b, r#"Name="temp""#, r#"Name="temp" NumberOfComponents="3""#)
            }),
            "3 components",
        ),
        (
            vti_variant(d, "appended-raw.vti", "int32.vti", |b| {
                replace(b, r#"type="Float32""#, r#"type="Int32""#)
            }),
            "Int32",
        ),
        (
            vti_variant(d, "appended-raw.vti", "scalars.vti", |b| {
                replace(b, r#"Scalars="temp""#, r#"Scalars="salt""#)
            }),
            r#"Scalars="salt", but its arrays are "count", "temp""#,
        ),
        (
            vti_variant(d, "appended-raw.vti", "cells.vti", |b| {
                replace(b, "<PointData", "<CellData ");
                replace(b, "</PointData>", "</CellData>  ");
            }),
            "only cell data",
        ),
        (
            vti_variant(d, "appended-raw.vti", "short.vti", |b| {
                replace(
                    b,
                    r#"WholeExtent="2 8 0 4 5 8""#,
                    r#"WholeExtent="2 8 0 4 5 9""#,
                );
                replace(
                    b,
                    r#"<Piece Extent="2 8 0 4 5 8""#,
                    r#"<Piece Extent="2 8 0 4 5 9""#,
                );
            }),
            "holds 560 bytes by its header, the extent (line 3) and type need 700",
        ),
        (
            vti_variant(d, "appended-raw.vti", "offset.vti", |b| {
                replace(b, r#"offset="284""#, r#"offset="99999""#)
            }),
            "offset 99999 is past the end",
        ),
        (
            vti_variant(d, "appended-raw.vti", "spacing.vti", |b| {
                replace(b, r#"Spacing="0.5 1 2.5""#, r#"Spacing="0.5 -1 2.5""#)
            }),
            "a spacing must be positive",
        ),
        (
            vti_variant(d, "appended-raw.vti", "noappended.vti", |b| {
                replace(b, "<AppendedData", "<SomethingElse")
            }),
            "no <AppendedData>",
        ),
        (
            write(d, "notxml.vti", b"NRRD0004 pretending\n"),
            "no <VTKFile> element",
        ),
    ];
    for (p, want) in cases {
        let e = open_err(&p, &Overrides::default()).to_string();
        assert!(e.contains(want), "{}: {e}", p.display());
        assert!(
            e.contains(&*p.file_name().unwrap().to_string_lossy()),
            "{e}"
        );
    }
    // Flags that do not apply.
    let p = vti_fixture("appended-raw.vti");
    for (ov, want) in [
        (
            Overrides {
                record: Some(0),
                ..Default::default()
            },
            "one time step",
        ),
        (
            Overrides {
                header_bytes: Some(10),
                ..Default::default()
            },
            "says where its data is",
        ),
    ] {
        let e = open_err(&p, &ov).to_string();
        assert!(e.contains(want), "{e}");
    }
}

#[test]
fn vti_damage_is_an_error_not_a_panic() {
    let dir = tmpdir();
    let (temp, _) = vti_values();
    let want: Vec<u8> = temp.iter().flat_map(|v| v.to_ne_bytes()).collect();
    for name in [
        "appended-raw.vti",
        "appended-raw-zlib.vti",
        "appended-base64-zlib.vti",
        "binary-zlib.vti",
        "ascii.vti",
    ] {
        let full = fs::read(vti_fixture(name)).unwrap();
        // Every 7th truncation: an error at open or at read, never a panic or wrong voxels.
        for cut in (0..full.len()).step_by(7) {
            let p = write(dir.path(), "cut.vti", &full[..cut]);
            if let Ok(mut src) = open(&p, &Overrides::default()) {
                let d = src.desc().clone();
                let layer = (d.dims[0] * d.dims[1]) as usize * d.dtype.size();
                let mut buf = vec![0u8; layer * d.dims[2] as usize];
                let r = src.read_box(0..d.dims[2], 0..d.dims[1], 0..d.dims[0], &mut buf);
                // A cut after the volume's array (in the later tags) leaves it whole.
                assert!(
                    r.is_err() || buf == want,
                    "{name} cut at {cut}: wrong voxels"
                );
            }
        }
        // Every 3rd byte flipped in turn: whatever happens, no panic.
        for i in (0..full.len()).step_by(3) {
            let mut b = full.clone();
            b[i] ^= 0x5a;
            let p = write(dir.path(), "flip.vti", &b);
            if let Ok(mut src) = open(&p, &Overrides::default()) {
                let d = src.desc().clone();
                if d.voxel_count() <= 1 << 20 {
                    let n = d.voxel_count() as usize * d.dtype.size();
                    let mut buf = vec![0u8; n];
                    let _ = src.read_box(0..d.dims[2], 0..d.dims[1], 0..d.dims[0], &mut buf);
                }
            }
        }
    }
    // A truncated zlib stream says so.
    let full = fs::read(vti_fixture("appended-raw-zlib.vti")).unwrap();
    let p = write(dir.path(), "half.vti", &full[..full.len() - 400]);
    let mut src = open_ok(&p, &Overrides::default());
    let mut buf = vec![0u8; want.len()];
    let e = src
        .read_box(0..4, 0..5, 0..7, &mut buf)
        .unwrap_err()
        .to_string();
    assert!(e.contains("(truncated?)"), "{e}");
}
