//! Issue 6 end to end: `volt-render trade`, `volt-brick ingest --quantize`, and the input
//! values and sizes at the extremes, over the real binaries. Each test states what it expects.
//! (Renderer-level stability cases — slab opacity, extents, cameras, image sizes — are unit
//! tests in `crates/volt-render/src/accuracy.rs`.)

use std::path::Path;

use crate::util::*;

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).expect("read json")).expect("parse json")
}

fn npy_values(p: &Path) -> Vec<f32> {
    let b = std::fs::read(p).expect("read npy");
    let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
    b[10 + hlen..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// Expected: `trade` writes trade.json, trade.md and both plots; every setting renders
/// without a NaN pixel; the reference compared with itself-like settings is close (SSIM of
/// the defaults > 0.99); a coarser step is no more accurate than a finer one; a zstd copy of
/// the file gives bit-identical images; a cache too small for one brick is reported, not fatal.
#[test]
fn trade_writes_tables_plots_and_checks_lossless_variants() {
    let dir = tempfile::tempdir().unwrap();
    let f = small_spheres(dir.path(), "s.volt", &[]);
    let z = small_spheres(dir.path(), "s-zstd9.volt", &["--codec", "zstd:9"]);
    let out = dir.path().join("trade");
    let o = render_ok(&[
        "trade",
        s(&f),
        "--size",
        "48x40",
        "--orbit",
        "4",
        "--frames",
        "0..2",
        "--knob",
        "pixel-error=1,4,16",
        "--knob",
        "step=0.25,2",
        "--knob",
        "early-termination=off,0.9",
        "--knob",
        "cache=0.001,0.1",
        "--variant",
        s(&z),
        "--out",
        s(&out),
    ]);
    let md = String::from_utf8_lossy(&o.stdout);
    assert!(
        md.contains("| setting |") && md.contains("Spearman"),
        "{md}"
    );
    for name in [
        "trade.json",
        "trade.md",
        "error_vs_time.svg",
        "estimate_vs_measured.svg",
    ] {
        assert!(out.join(name).exists(), "{name} missing");
    }
    let svg = std::fs::read_to_string(out.join("error_vs_time.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("Pareto front"));
    let rep = json(&out.join("trade.json"));
    assert_eq!(rep["frames"], serde_json::json!([0, 1]));
    assert_eq!(rep["reference"]["nan_pixels"], 0);
    let rows = rep["rows"].as_array().unwrap();
    let row = |label: &str| {
        rows.iter()
            .find(|r| r["label"] == label)
            .unwrap_or_else(|| panic!("no row {label}"))
    };
    for r in rows {
        if r["label"] == "cache=0.001" {
            assert!(
                r["error"].as_str().unwrap().contains("holds no brick"),
                "{r}"
            );
            continue;
        }
        assert!(r["error"].is_null(), "{}: {}", r["label"], r["error"]);
        for fr in r["frames"].as_array().unwrap() {
            assert_eq!(fr["nan_pixels"], 0, "{}", r["label"]);
        }
    }
    assert!(row("default")["summary"]["ssim"].as_f64().unwrap() > 0.99);
    let rms = |l: &str| row(l)["summary"]["rms"].as_f64().unwrap();
    assert!(
        rms("step=0.25") <= rms("step=2"),
        "finer step less accurate"
    );
    // pixel-error 16 coarsens the cut: fewer bricks than the defaults
    let bricks = |l: &str| row(l)["summary"]["resident_max"].as_u64().unwrap();
    assert!(bricks("pixel-error=16") < bricks("default"));
    let zr = row("file=s-zstd9");
    assert_eq!(
        zr["identical_to_default"], true,
        "zstd is lossless: images must be identical"
    );
    assert_eq!(zr["file"]["codecs"], "zstd");
    let est = rep["estimate"].as_array().unwrap();
    assert_eq!(est[0]["rows"], "lod");
    assert!(est[0]["pairs"].as_u64().unwrap() >= 6);
}

/// Expected: `--quantize u16|u8` stores codes with scale and offset from the data range,
/// reports `max_error <= scale/2` (u8 coarser than u16) in `info`, passes `verify`, and the
/// rendered error (through `trade --variant`) grows from u16 to u8. `--quantize-range`
/// clamps and says how many voxels it clamped. A volume without missing voxels stays format
/// 1.0 with no missing code; one missing voxel makes it 1.1 with `quantization.missing_code`
/// (see `quantize_keeps_the_land_mask` for the rest).
#[test]
fn quantize_records_scale_offset_and_error() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("n.raw");
    brick_ok(&[
        "synth",
        "noise",
        "--dims",
        "40,30,20",
        "--raw",
        "-o",
        s(&raw),
        "--progress",
        "never",
    ]);
    let base = dir.path().join("n.volt");
    let ing = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            "ingest",
            s(&raw),
            "--dims",
            "40,30,20",
            "--dtype",
            "f32",
            "--brick",
            "16",
            "-o",
            s(out),
            "--progress",
            "never",
        ];
        a.extend_from_slice(extra);
        brick(&a)
    };
    assert!(ing(&base, &[]).status.success());
    let mut errs = Vec::new();
    for q in ["u16", "u8"] {
        let f = dir.path().join(format!("n-{q}.volt"));
        let o = ing(&f, &["--quantize", q]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        brick_ok(&["verify", s(&f)]);
        let i = info(&f);
        assert_eq!(i["stored_dtype"], q);
        assert_eq!(i["source_dtype"], "f32");
        let qz = &i["quantization"];
        let (scale, offset, max) = (
            qz["scale"].as_f64().unwrap(),
            qz["offset"].as_f64().unwrap(),
            qz["max_error"].as_f64().unwrap(),
        );
        let range = i["value_range"].as_array().unwrap();
        assert!((offset - range[0].as_f64().unwrap()).abs() < 1e-12);
        assert!(max > 0.0 && max <= 0.5 * scale * (1.0 + 1e-9), "{qz}");
        let opts = &i["provenance"]["options"]["quantize"];
        assert_eq!(opts["missing_code"], if q == "u8" { 255 } else { 65535 });
        // no missing voxel: no missing code in the format, still a 1.0 file
        assert!(qz.get("missing_code").is_none(), "{qz}");
        assert_eq!(i["format_version"], "1.0");
        assert!(opts["rms_error"].as_f64().unwrap() <= max);
        errs.push((max, f));
    }
    assert!(
        errs[1].0 > 100.0 * errs[0].0,
        "u8 should be ~257× coarser than u16"
    );
    // clamped range
    let c = dir.path().join("n-clamp.volt");
    let o = ing(&c, &["--quantize", "u8", "--quantize-range", "0.4,0.6"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let i = info(&c);
    assert!(
        i["provenance"]["options"]["quantize"]["clamped_voxels"]
            .as_u64()
            .unwrap()
            > 0
    );
    assert!(i["quantization"]["max_error"].as_f64().unwrap() > 0.05);
    // one missing voxel: quantised, marked with the missing code (format 1.1)
    let m = dir.path().join("m.volt");
    let mut vals = read_f32(&raw);
    vals[17] = f32::NAN;
    let rawn = dir.path().join("nan.raw");
    write_f32(&rawn, &vals);
    for range in [None, Some("0,1")] {
        let mut a = vec![
            "ingest",
            s(&rawn),
            "--dims",
            "40,30,20",
            "--dtype",
            "f32",
            "-o",
            s(&m),
            "--quantize",
            "u16",
            "--progress",
            "never",
            "--force",
        ];
        if let Some(r) = range {
            a.extend_from_slice(&["--quantize-range", r]);
        }
        brick_ok(&a);
        brick_ok(&["verify", s(&m)]);
        let i = info(&m);
        assert_eq!(i["quantization"]["missing_code"], 65535, "{range:?}");
        assert_eq!(i["format_version"], "1.1");
        assert_eq!(i["valid_voxels"], 40 * 30 * 20 - 1);
    }
    // the rendered error follows the stored precision
    let out = dir.path().join("t");
    render_ok(&[
        "trade",
        s(&base),
        "--size",
        "40x32",
        "--knob",
        "pixel-error=1",
        "--variant",
        s(&errs[0].1),
        "--variant",
        s(&errs[1].1),
        "--out",
        s(&out),
    ]);
    let rep = json(&out.join("trade.json"));
    let rows = rep["rows"].as_array().unwrap();
    let rms = |l: &str| {
        let r = rows.iter().find(|r| r["label"] == l).unwrap();
        assert_eq!(r["via_twin"], true);
        r["summary"]["rms"].as_f64().unwrap()
    };
    let (r16, r8) = (rms("file=n-u16"), rms("file=n-u8"));
    let r0 = rows[0]["summary"]["rms"].as_f64().unwrap();
    assert!(r16 < r8, "u16 rms {r16} vs u8 {r8}");
    assert!(r16 < r0 + 1e-3, "u16 adds visible error: {r16} vs {r0}");
}

/// Values ±3.4e38, denormals, ±Inf, NaN and a fill value in the input. Expected (documented
/// in docs/ACCURACY.md): NaN, ±Inf and the fill value are missing (not counted valid, never
/// in an average: no coarse voxel is the fill value or infinite); ±3.4e38 and denormals are
/// data and the value range spans ±3.4e38; renders over that range and over a narrow one
/// have no NaN pixel.
#[test]
fn extreme_input_values_are_missing_or_data() {
    let dir = tempfile::tempdir().unwrap();
    let n = 8 * 8 * 8;
    let mut v = vec![1.0f32; n];
    let specials = [
        (3, f32::MAX),
        (9, -f32::MAX),
        (20, f32::from_bits(1)),
        (21, -f32::from_bits(7)),
        (40, f32::INFINITY),
        (41, f32::NEG_INFINITY),
        (60, f32::NAN),
        (61, -999.0),
        (62, -999.0),
    ];
    for (i, x) in specials {
        v[i] = x;
    }
    let raw = dir.path().join("x.raw");
    write_f32(&raw, &v);
    let f = dir.path().join("x.volt");
    brick_ok(&[
        "ingest",
        s(&raw),
        "--dims",
        "8,8,8",
        "--dtype",
        "f32",
        "--missing",
        "-999",
        "--brick",
        "8",
        "-o",
        s(&f),
        "--progress",
        "never",
    ]);
    let i = info(&f);
    assert_eq!(
        i["valid_voxels"],
        (n - 5) as u64,
        "±Inf, NaN and two fills are missing"
    );
    assert_eq!(
        i["value_range"],
        serde_json::json!([-(f32::MAX as f64), f32::MAX as f64])
    );
    brick_ok(&["verify", s(&f)]);
    // coarse levels: no fill value, no infinity
    for level in 1..i["levels"].as_array().unwrap().len() {
        let o = dir.path().join(format!("l{level}.raw"));
        brick_ok(&["extract", s(&f), "--level", &level.to_string(), "-o", s(&o)]);
        for x in read_f32(&o) {
            assert!(x != -999.0 && !x.is_infinite(), "level {level}: {x}");
        }
    }
    for range in [None, Some("0,2")] {
        let png = dir.path().join("x.png");
        let npy = dir.path().join("x.npy");
        let stats = dir.path().join("x.json");
        let mut a = vec![
            s(&f),
            "-o",
            s(&png),
            "--float-output",
            s(&npy),
            "--stats",
            s(&stats),
            "--size",
            "32x32",
            "--backend",
            "cpu",
            "--force",
            "--progress",
            "never",
        ];
        if let Some(r) = range {
            a.extend_from_slice(&["--range", r]);
        }
        render_ok(&a);
        let st = first_stats(&stats);
        assert_eq!(st["render"]["nan_pixels"], 0, "range {range:?}");
        assert!(st["render"]["rays_hit"].as_u64().unwrap() > 0);
        assert!(
            npy_values(&npy).iter().all(|x| x.is_finite()),
            "range {range:?}"
        );
    }
}

/// More than 2³² voxels through the real pipeline: `synth constant` at 4097×1024×1025 u8
/// (4.3·10⁹ voxels, every brick constant, no payload) and a render of it. Expected: 25,748
/// constant bricks, the exact voxel count, a render with no NaN pixel. Takes about 160 s on
/// 2 cores, so it runs only with VOLT_BIG_TESTS=1 (the geometry of the same extent is checked
/// always, in accuracy.rs `geometry_past_32_bits`).
#[test]
fn more_than_2_32_voxels_end_to_end() {
    if std::env::var_os("VOLT_BIG_TESTS").is_none() {
        eprintln!("skipped: set VOLT_BIG_TESTS=1 to ingest 4.3e9 voxels (~160 s on 2 cores)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("big.volt");
    brick_ok(&[
        "synth",
        "constant",
        "--dims",
        "4097,1024,1025",
        "--dtype",
        "u8",
        "-o",
        s(&f),
        "--progress",
        "never",
    ]);
    let i = info(&f);
    assert_eq!(i["valid_voxels"], 4097u64 * 1024 * 1025);
    assert_eq!(i["constant_bricks"], 25748);
    let stats = dir.path().join("b.json");
    render_ok(&[
        s(&f),
        "-o",
        s(&dir.path().join("b.png")),
        "--size",
        "64x64",
        "--backend",
        "cpu",
        "--stats",
        s(&stats),
        "--range",
        "0,2",
        "--progress",
        "never",
    ]);
    let st = first_stats(&stats);
    assert_eq!(st["render"]["nan_pixels"], 0);
    assert!(st["render"]["rays_hit"].as_u64().unwrap() > 0);
}
