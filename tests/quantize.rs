//! `--quantize u16|u8` of volumes with missing voxels (format 1.1, `quantization.missing_code`),
//! end to end: the land mask of a synthetic and of the real MITgcm ocean survives at every
//! level, valid voxels are within half a step, all-land bricks store nothing, `verify` checks
//! the files, the CPU renderer draws them like the float file, and a file whose missing code
//! is out of range is refused with an error naming the field.

use std::path::{Path, PathBuf};

use volt_format::{BrickKind, VoltIndex};

use crate::util::*;

/// Level `l` of a parsed file as stored values (codes, for a quantised file), x fastest, from
/// each brick's core; NaN for missing voxels (NaN, or the file's `quantization.missing_code`).
fn level_values(bytes: &[u8], idx: &VoltIndex, l: usize) -> Vec<f64> {
    let g = &idx.geometry;
    let lv = &g.levels[l];
    let d = lv.dims;
    let (b, c, gh) = (g.brick as u64, g.core() as u64, g.ghost as u64);
    let dt = idx.meta.stored_dtype;
    let code = idx
        .meta
        .quantization
        .as_ref()
        .and_then(|q| q.missing_code)
        .map(|c| c as f64);
    let mut out = vec![f64::NAN; (d[0] * d[1] * d[2]) as usize];
    let mut buf = Vec::new();
    for bz in 0..lv.bricks[2] {
        for by in 0..lv.bricks[1] {
            for bx in 0..lv.bricks[0] {
                let node = g.node_index(l, [bx, by, bz]).unwrap();
                idx.decode_brick(bytes, node, &mut buf).unwrap();
                for z in bz * c..((bz + 1) * c).min(d[2]) {
                    for y in by * c..((by + 1) * c).min(d[1]) {
                        for x in bx * c..((bx + 1) * c).min(d[0]) {
                            let k =
                                ((z - bz * c + gh) * b + (y - by * c + gh)) * b + (x - bx * c + gh);
                            let v = dt.read_f64(&buf, k as usize);
                            let missing = v.is_nan() || Some(v) == code;
                            out[((z * d[1] + y) * d[0] + x) as usize] =
                                if missing { f64::NAN } else { v };
                        }
                    }
                }
            }
        }
    }
    out
}

/// What [`check_against_float`] found.
struct Checked {
    scale: f64,
    max_error: f64,
    missing0: usize,
    empty: usize,
}

/// Checks the quantised file `q` against the float ingest `f` of the same source: format 1.1
/// with the top code as missing code; at every level the missing voxels are exactly the float
/// file's; at level 0 every valid code dequantises within scale/2 of the float value; above
/// level 0 a voxel is missing exactly when all its children are, and is otherwise their mean
/// code rounded to nearest (ties to even); every brick that is empty in the float file is
/// empty (no payload) in the quantised one, and no other brick is.
fn check_against_float(f: &Path, q: &Path, dtype: &str) -> Checked {
    let (fb, qb) = (std::fs::read(f).unwrap(), std::fs::read(q).unwrap());
    let (fi, qi) = (
        VoltIndex::parse(&fb).unwrap(),
        VoltIndex::parse(&qb).unwrap(),
    );
    let top = if dtype == "u8" { 255 } else { 65535 };
    let qz = qi.meta.quantization.clone().expect("quantised");
    assert_eq!(qz.missing_code, Some(top), "{dtype}");
    assert_eq!((qi.header.major, qi.header.minor), (1, 1), "{dtype}");
    assert_eq!(qi.meta.valid_voxels, fi.meta.valid_voxels, "{dtype}");
    let g = &qi.geometry;
    let (mut max_error, mut missing0) = (0.0f64, 0);
    let mut prev: Vec<f64> = Vec::new();
    for l in 0..g.levels.len() {
        let (fv, qv) = (level_values(&fb, &fi, l), level_values(&qb, &qi, l));
        let wrong_mask = fv
            .iter()
            .zip(&qv)
            .filter(|(a, b)| a.is_nan() != b.is_nan())
            .count();
        assert_eq!(wrong_mask, 0, "{dtype} level {l}: missing voxels differ");
        if l == 0 {
            missing0 = qv.iter().filter(|v| v.is_nan()).count();
            for (&a, &c) in fv.iter().zip(&qv) {
                if c.is_nan() {
                    continue;
                }
                assert!(
                    c < top as f64,
                    "{dtype}: valid voxel holds the missing code"
                );
                let e = (c * qz.scale + qz.offset - a).abs();
                max_error = max_error.max(e);
                assert!(
                    e <= 0.5 * qz.scale * (1.0 + 1e-9) + 1e-6 * a.abs(),
                    "{dtype}: code {c} is {} for {a}",
                    c * qz.scale + qz.offset
                );
            }
        } else {
            let (lv, cl) = (&g.levels[l], &g.levels[l - 1]);
            let halve: [bool; 3] = std::array::from_fn(|a| cl.scale_log2[a] < lv.scale_log2[a]);
            let (d, cd) = (lv.dims, cl.dims);
            let kids = |a: usize, p: u64| -> Vec<u64> {
                if halve[a] {
                    [2 * p, 2 * p + 1]
                        .into_iter()
                        .filter(|&k| k < cd[a])
                        .collect()
                } else {
                    vec![p]
                }
            };
            for z in 0..d[2] {
                for y in 0..d[1] {
                    for x in 0..d[0] {
                        let (mut sum, mut n, mut all) = (0.0, 0u32, 0u32);
                        for &kz in &kids(2, z) {
                            for &ky in &kids(1, y) {
                                for &kx in &kids(0, x) {
                                    let v = prev[((kz * cd[1] + ky) * cd[0] + kx) as usize];
                                    all += 1;
                                    if !v.is_nan() {
                                        sum += v;
                                        n += 1;
                                    }
                                }
                            }
                        }
                        let got = qv[((z * d[1] + y) * d[0] + x) as usize];
                        if n == 0 {
                            assert!(
                                got.is_nan(),
                                "{dtype} level {l} {:?}: {all} missing children, got {got}",
                                [x, y, z]
                            );
                        } else {
                            let want = (sum / n as f64).round_ties_even();
                            assert_eq!(
                                got,
                                want,
                                "{dtype} level {l} {:?}: {n}/{all} valid children",
                                [x, y, z]
                            );
                        }
                    }
                }
            }
        }
        prev = qv;
    }
    let mut empty = 0;
    for (i, (a, b)) in fi.bricks.iter().zip(&qi.bricks).enumerate() {
        assert_eq!(
            a.kind == BrickKind::Empty,
            b.kind == BrickKind::Empty,
            "{dtype} brick {i}"
        );
        if b.kind == BrickKind::Empty {
            assert_eq!((b.stored_len, b.offset), (0, 0), "{dtype} brick {i}");
            empty += 1;
        }
        // statistics leave missing voxels out: the same valid fraction as the float file
        assert_eq!(
            a.stats.valid_fraction, b.stats.valid_fraction,
            "{dtype} brick {i}"
        );
    }
    assert!(max_error <= qz.max_error * (1.0 + 1e-12) + 1e-12, "{dtype}");
    Checked {
        scale: qz.scale,
        max_error,
        missing0,
        empty,
    }
}

/// PSNR (dB) between two RGBA8 images of the same size; infinite when identical.
fn psnr(a: &Path, b: &Path) -> f64 {
    let ((wa, ha, pa), (wb, hb, pb)) = (png_rgba(a), png_rgba(b));
    assert_eq!((wa, ha), (wb, hb));
    let mse = pa
        .iter()
        .zip(&pb)
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        / pa.len() as f64;
    10.0 * (255.0f64 * 255.0 / mse).log10()
}

/// Renders `v` on the CPU backend into `png`; asserts no NaN pixel.
fn render_cpu(v: &Path, png: &Path, extra: &[&str]) {
    let stats = png.with_extension("jsonl");
    let mut a = vec![
        s(v),
        "-o",
        s(png),
        "--size",
        "128x96",
        "--backend",
        "cpu",
        "--progress",
        "never",
        "--stats",
        s(&stats),
        "--force",
    ];
    a.extend_from_slice(extra);
    render_ok(&a);
    let st = first_stats(&stats);
    assert_eq!(st["render"]["nan_pixels"], 0, "{}", v.display());
}

/// The synthetic ocean (NaN land and sea floor): float, u16 and u8 files; the land mask at
/// every level, half-step accuracy, empty all-land bricks; `verify`, `info` and `extract`.
#[test]
fn quantize_keeps_the_land_mask() {
    let dir = tempfile::tempdir().unwrap();
    let synth = |name: &str, extra: &[&str]| -> PathBuf {
        let f = dir.path().join(name);
        let mut a = vec![
            "synth",
            "ocean",
            "--dims",
            "120,80,24",
            "--brick",
            "16",
            "-o",
            s(&f),
            "--progress",
            "never",
        ];
        a.extend_from_slice(extra);
        brick_ok(&a);
        f
    };
    let f = synth("f.volt", &[]);
    for q in ["u16", "u8"] {
        let qf = synth(&format!("{q}.volt"), &["--quantize", q]);
        brick_ok(&["verify", s(&qf)]);
        let c = check_against_float(&f, &qf, q);
        assert!(
            c.missing0 > 0 && c.empty > 0,
            "the synthetic ocean has land"
        );
        assert!(c.max_error > 0.0 && c.max_error <= 0.5 * c.scale * (1.0 + 1e-9));
        let i = info(&qf);
        assert_eq!(i["format_version"], "1.1");
        assert_eq!(
            i["quantization"]["missing_code"],
            if q == "u8" { 255 } else { 65535 }
        );
        let text = String::from_utf8(brick_ok(&["info", s(&qf)]).stdout).unwrap();
        let want = format!(
            "missing code {} (marks missing voxels)",
            i["quantization"]["missing_code"]
        );
        assert!(text.contains(&want), "{text}");
        // extract: the codes as stored, missing voxels as the missing code
        let raw = dir.path().join(format!("{q}.raw"));
        brick_ok(&["extract", s(&qf), "-o", s(&raw)]);
        let bytes = std::fs::read(&raw).unwrap();
        let codes: Vec<u64> = if q == "u8" {
            bytes.iter().map(|&b| b as u64).collect()
        } else {
            bytes
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]) as u64)
                .collect()
        };
        let top = if q == "u8" { 255 } else { 65535 };
        assert_eq!(codes.len(), 120 * 80 * 24);
        assert_eq!(codes.iter().filter(|&&c| c == top).count(), c.missing0);
    }
    // the same volume with a given range (no first pass) comes out the same for u8
    let r = synth("r.volt", &["--quantize", "u8", "--quantize-range", "-5,40"]);
    brick_ok(&["verify", s(&r)]);
    check_against_float(&f, &r, "u8");
}

/// The real MITgcm/Levitus temperature (90×40×180 f32 big-endian, land stored as 0, read
/// from the shared data): `--missing 0 --quantize u16|u8` keeps the land mask at every level,
/// passes `verify`, and renders on the CPU backend (128×96) with no NaN pixel and close to the
/// float file's render. Thresholds, for 8-bit RGBA (48.1 dB is an RMS error of one level):
/// u16's step (5.5e-4 °C over the 35.9 °C range) is far below what the image resolves, so its
/// render must match to a small fraction of a level (≥ 70 dB; measured 95.1 dB); u8's step
/// (0.14 °C) may move colours and opacity by about a level at most (≥ 48 dB; measured
/// 68.1 dB). Reading the missing code as a value (30.3 °C, opaque and red) instead of missing
/// gives 14.9 dB (measured by breaking the store's decoder), far below both.
#[test]
fn quantize_the_real_ocean_with_its_land_mask() {
    let dir = tempfile::tempdir().unwrap();
    let src = data("mitgcm_global_ocean/lev_t.bin");
    let ing = |name: &str, extra: &[&str]| -> PathBuf {
        let f = dir.path().join(name);
        let mut a = vec![
            "ingest",
            s(&src),
            "--dims",
            "90,40,180",
            "--dtype",
            "f32",
            "--endian",
            "big",
            "--missing",
            "0",
            "--brick",
            "16",
            "-o",
            s(&f),
            "--progress",
            "never",
        ];
        a.extend_from_slice(extra);
        brick_ok(&a);
        f
    };
    let f = ing("f.volt", &[]);
    let look = ["--colormap", "thermal", "--opacity", "-2:0,0:0.05,30:0.3"];
    let fpng = dir.path().join("f.png");
    render_cpu(&f, &fpng, &look);
    let mut seen = Vec::new();
    for (q, min_psnr) in [("u16", 70.0), ("u8", 48.0)] {
        let qf = ing(&format!("{q}.volt"), &["--quantize", q]);
        brick_ok(&["verify", s(&qf)]);
        let c = check_against_float(&f, &qf, q);
        // 295,176 of the 648,000 values are 0 (land or below the sea floor)
        assert_eq!(c.missing0, 295_176);
        let qpng = dir.path().join(format!("{q}.png"));
        render_cpu(&qf, &qpng, &look);
        let p = psnr(&fpng, &qpng);
        assert!(
            p >= min_psnr,
            "{q}: PSNR {p:.2} dB against the float render"
        );
        seen.push(p);
    }
    assert!(
        seen[0] >= seen[1],
        "u16 {:.2} dB vs u8 {:.2} dB",
        seen[0],
        seen[1]
    );
}

/// Byte surgery: the metadata's missing code replaced by `new` (same length), both checksums
/// recomputed as the writer would, so that only the value is wrong.
fn with_missing_code_text(bytes: &[u8], old: &str, new: &str) -> Vec<u8> {
    assert_eq!(old.len(), new.len());
    let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().unwrap());
    let (meta_off, meta_len) = (u64_at(24) as usize, u64_at(32) as usize);
    let meta = std::str::from_utf8(&bytes[meta_off..meta_off + meta_len]).unwrap();
    let key = format!("\"missing_code\": {old}");
    assert!(meta.contains(&key), "{meta}");
    let meta = meta.replace(&key, &format!("\"missing_code\": {new}"));
    let mut b = bytes.to_vec();
    b[meta_off..meta_off + meta_len].copy_from_slice(meta.as_bytes());
    rechecksum_tables(&mut b);
    b
}

/// A missing code outside the stored type's range is refused by every tool with an error that
/// names the field (no panic); a code inside the range is read.
#[test]
fn out_of_range_missing_code_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let q = dir.path().join("q.volt");
    brick_ok(&[
        "synth",
        "ocean",
        "--dims",
        "48,32,12",
        "--brick",
        "16",
        "--quantize",
        "u16",
        "-o",
        s(&q),
        "--progress",
        "never",
    ]);
    let bytes = std::fs::read(&q).unwrap();
    let bad = dir.path().join("bad.volt");
    std::fs::write(&bad, with_missing_code_text(&bytes, "65535", "65536")).unwrap();
    let png = dir.path().join("bad.png");
    let errs = [
        brick_err(&["info", s(&bad)]),
        brick_err(&["verify", s(&bad)]),
        render_err(&[
            s(&bad),
            "-o",
            s(&png),
            "--backend",
            "cpu",
            "--size",
            "16x16",
        ]),
    ];
    for e in &errs {
        assert!(
            e.contains("metadata.quantization.missing_code")
                && e.contains("65536")
                && e.contains("u16"),
            "{e}"
        );
        assert!(!e.contains("panicked"), "{e}");
    }
    // resealed without a change, the surgery itself is harmless
    let same = dir.path().join("same.volt");
    std::fs::write(&same, with_missing_code_text(&bytes, "65535", "65535")).unwrap();
    brick_ok(&["verify", s(&same)]);
}

#[test]
fn a_quantize_range_that_clamps_voxels_says_how_many() {
    // A ramp 1.5 ..= 46.5 (voxel centres, x + y + z) quantised into [10, 20]: what lies
    // outside is clamped, and the ingest says how much, where before only `info` showed it.
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("r.volt");
    let run = |range: &str| {
        brick_ok(&[
            "synth",
            "ramp",
            "--dims",
            "16,16,16",
            "--dtype",
            "f32",
            "--quantize",
            "u8",
            "--quantize-range",
            range,
            "-o",
            s(&f),
            "--progress",
            "never",
            "--force",
        ])
    };
    let e = String::from_utf8_lossy(&run("10,20").stderr).into_owned();
    assert!(
        e.contains("clamped") && e.contains("--quantize-range"),
        "{e}"
    );
    let e = String::from_utf8_lossy(&run("0,50").stderr).into_owned();
    assert!(!e.contains("clamped"), "nothing lies outside [0, 50]: {e}");
}
