//! `volt-brick` end to end: round trips on the shared data, analytic properties at every
//! level, extreme values, missing values, memory tiling, and bad input.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::Command;

use crate::util::*;

/// Ingests, verifies, extracts level 0 and compares it with `expected` bytes.
fn round_trip(input: &Path, extra: &[&str], brick_size: &str, expected: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("v.volt");
    let mut args = vec![
        "ingest",
        s(input),
        "-o",
        s(&out),
        "--brick",
        brick_size,
        "--progress",
        "never",
    ];
    args.extend_from_slice(extra);
    brick_ok(&args);
    brick_ok(&["verify", s(&out)]);
    let raw = dir.path().join("l0.raw");
    brick_ok(&["extract", s(&out), "--level", "0", "-o", s(&raw)]);
    let got = std::fs::read(&raw).unwrap();
    assert_eq!(
        got.len(),
        expected.len(),
        "{}: level-0 size",
        input.display()
    );
    if got != expected {
        let i = got.iter().zip(expected).position(|(a, b)| a != b).unwrap();
        panic!(
            "{}: level 0 differs from the input at byte {i}",
            input.display()
        );
    }
}

fn swap4(b: &[u8]) -> Vec<u8> {
    b.chunks_exact(4)
        .flat_map(|c| [c[3], c[2], c[1], c[0]])
        .collect()
}

#[test]
fn raw_scivis_volumes_round_trip() {
    let sets: &[(&str, &str)] = &[
        ("scivis/nucleon/nucleon_41x41x41_uint8.raw", "41,41,41"),
        (
            "scivis/marschner_lobb/marschner_lobb_41x41x41_uint8.raw",
            "41,41,41",
        ),
        ("scivis/fuel/fuel_64x64x64_uint8.raw", "64,64,64"),
        ("scivis/neghip/neghip_64x64x64_uint8.raw", "64,64,64"),
        ("scivis/silicium/silicium_98x34x34_uint8.raw", "98,34,34"),
        (
            "scivis/hydrogen_atom/hydrogen_atom_128x128x128_uint8.raw",
            "128,128,128",
        ),
        (
            "scivis/shockwave/shockwave_64x64x512_uint8.raw",
            "64,64,512",
        ),
        ("scivis/frog/frog_256x256x44_uint8.raw", "256,256,44"),
        (
            "scivis/blunt_fin/blunt_fin_256x128x64_uint8.raw",
            "256,128,64",
        ),
        ("scivis/bucky/Bucky.raw", "32,32,32"),
    ];
    for (i, (f, dims)) in sets.iter().enumerate() {
        let p = data(f);
        let bytes = std::fs::read(&p).unwrap();
        let b = if i % 2 == 0 { "32" } else { "16" };
        round_trip(&p, &["--dims", dims, "--dtype", "u8"], b, &bytes);
    }
    // The Open SciVis names carry dims and type: no flags needed, and the ingest says so.
    let dir = tempfile::tempdir().unwrap();
    let blunt = data("scivis/blunt_fin/blunt_fin_256x128x64_uint8.raw");
    round_trip(&blunt, &[], "32", &std::fs::read(&blunt).unwrap());
    let out = dir.path().join("b.volt");
    let o = brick_ok(&["ingest", s(&blunt), "-o", s(&out), "--progress", "never"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("read as 256x128x64 u8, as its name says"),
        "{err}"
    );
    assert_eq!(info(&out)["dims"], serde_json::json!([256, 128, 64]));
    // A name that disagrees with the size is named as the dims' source: a file too short
    // for it, and one twice as long (then also read as two volumes, --time); the flags,
    // given together, replace the name.
    let fuel = data("scivis/fuel/fuel_64x64x64_uint8.raw");
    let short = dir.path().join("fuel_64x64x128_uint8.raw");
    std::fs::copy(&fuel, &short).unwrap();
    let x = dir.path().join("x.volt");
    let e = brick_err(&["ingest", s(&short), "-o", s(&x)]);
    assert!(
        e.contains("its name says 64x64x128 u8 (524288 bytes), but it has 262144 bytes"),
        "{e}"
    );
    let long = dir.path().join("fuel_64x64x32_uint8.raw");
    std::fs::copy(&fuel, &long).unwrap();
    let e = brick_err(&["ingest", s(&long), "-o", s(&x)]);
    assert!(
        e.contains("expected 131072 bytes")
            && e.contains("the dims and type are the file name's")
            && e.contains("--time 0..1"),
        "{e}"
    );
    brick_ok(&[
        "ingest",
        s(&long),
        "-o",
        s(&x),
        "--time",
        "1",
        "--progress",
        "never",
    ]);
    assert_eq!(info(&x)["dims"], serde_json::json!([64, 64, 32]));
    let e = brick_err(&[
        "ingest",
        s(&long),
        "-o",
        s(&x),
        "--force",
        "--dims",
        "64,64,64",
    ]);
    assert!(e.contains("needs --dtype"), "{e}");
    std::fs::remove_file(&x).unwrap();
    brick_ok(&[
        "ingest",
        s(&long),
        "-o",
        s(&x),
        "--dims",
        "64,64,64",
        "--dtype",
        "u8",
    ]);
    assert_eq!(info(&x)["dims"], serde_json::json!([64, 64, 64]));
    let e = brick_err(&[
        "ingest",
        s(&data("scivis/bucky/Bucky.raw")),
        "-o",
        s(&out),
        "--force",
    ]);
    assert!(e.contains("needs --dims and --dtype"), "{e}");
}

#[test]
fn raw_u16_walnut_and_big_endian_ocean_round_trip() {
    let p = data("voreen_walnut/walnut.raw");
    round_trip(
        &p,
        &["--dims", "128,96,114", "--dtype", "u16"],
        "32",
        &std::fs::read(&p).unwrap(),
    );
    // MITgcm: 12 months × 15 levels stacked along z, big-endian f32, land stored as 0.0
    let p = data("mitgcm_global_ocean/lev_t.bin");
    let le = swap4(&std::fs::read(&p).unwrap());
    round_trip(
        &p,
        &["--dims", "90,40,180", "--dtype", "f32", "--endian", "big"],
        "32",
        &le,
    );
    let p = data("mitgcm_global_ocean/bathymetry.bin");
    let le = swap4(&std::fs::read(&p).unwrap());
    round_trip(
        &p,
        &["--dims", "90,40,1", "--dtype", "f32", "--endian", "big"],
        "16",
        &le,
    );
}

#[test]
fn nrrd_variants_round_trip() {
    let ball = std::fs::read(data("pynrrd_ball/BallBinary30x30x30.raw")).unwrap();
    for f in [
        "BallBinary30x30x30.nrrd",
        "BallBinary30x30x30.nhdr",
        "BallBinary30x30x30_gz.nrrd",
        "BallBinary30x30x30_bz2.nrrd",
        "BallBinary30x30x30_gz_lineskip.nrrd",
        "BallBinary30x30x30_byteskip_minus_one.nhdr",
        "BallBinary30x30x30_gz_byteskip_minus_one.nrrd",
    ] {
        round_trip(&data(&format!("pynrrd_ball/{f}")), &[], "16", &ball);
    }
    let nucleon = std::fs::read(data("voreen_nucleon_nrrd/nucleon.raw")).unwrap();
    round_trip(
        &data("voreen_nucleon_nrrd/nucleon.nrrd"),
        &[],
        "16",
        &nucleon,
    );
    let mut headsq = Vec::new();
    for i in 1..=93 {
        headsq.extend(std::fs::read(data(&format!("vtk_headsq/quarter.{i}"))).unwrap());
    }
    round_trip(&data("vtk_headsq/quarter.nhdr"), &[], "32", &headsq);
}

#[test]
fn metaimage_round_trip() {
    let raw = std::fs::read(data("vtk_headmr/HeadMRVolume.raw")).unwrap();
    round_trip(&data("vtk_headmr/HeadMRVolume.mhd"), &[], "16", &raw);
    let z = std::fs::read(data("vtk_frogtissue/frogtissue.zraw")).unwrap();
    let mut frog = Vec::new();
    flate2::read::ZlibDecoder::new(&z[..])
        .read_to_end(&mut frog)
        .unwrap();
    assert_eq!(frog.len(), 500 * 470 * 136);
    round_trip(
        &data("vtk_frogtissue/frogtissue.mhd"),
        &["--codec", "zstd"],
        "64",
        &frog,
    );
}

/// `--time` picks a step of a 4-D NRRD (raw and gzip) or MetaImage whose last axis is a time
/// series; without it the error names the flag; bad steps and unsupported layouts are named.
#[test]
fn four_d_headers_time_series() {
    use std::io::Write;
    let dir = tempfile::tempdir().unwrap();
    let (nx, ny, nz, nt) = (7usize, 5, 4, 3);
    let vol = nx * ny * nz;
    let vals: Vec<f32> = (0..vol * nt).map(|i| (i as f32).sin() * 100.0).collect();
    let le: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
    let be: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
    let head = |enc: &str, endian: &str| {
        format!(
            "NRRD0004\ntype: float\ndimension: 4\nsizes: {nx} {ny} {nz} {nt}\n\
             kinds: domain domain domain time\nspacings: 1 2 3 NaN\nendian: {endian}\n\
             encoding: {enc}\n\n"
        )
        .into_bytes()
    };
    let raw = dir.path().join("series.nrrd");
    std::fs::write(&raw, [head("raw", "big"), be.clone()].concat()).unwrap();
    let gz = dir.path().join("series_gz.nrrd");
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    enc.write_all(&le).unwrap();
    std::fs::write(
        &gz,
        [head("gzip", "little"), enc.finish().unwrap()].concat(),
    )
    .unwrap();
    let mha = dir.path().join("series.mha");
    let mhead = format!(
        "NDims = 4\nDimSize = {nx} {ny} {nz} {nt}\nElementSpacing = 1 2 3 1\n\
         ElementType = MET_FLOAT\nElementDataFile = LOCAL\n"
    );
    std::fs::write(&mha, [mhead.into_bytes(), le.clone()].concat()).unwrap();
    for f in [&raw, &gz, &mha] {
        for step in 0..nt {
            let want: Vec<u8> = vals[step * vol..(step + 1) * vol]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            round_trip(f, &["--time", &step.to_string()], "16", &want);
        }
        let out = dir.path().join("x.volt");
        let e = brick_err(&["ingest", s(f), "-o", s(&out)]);
        assert!(
            e.contains("4-D data is not a scalar 3-D volume") && e.contains("--time 0..2"),
            "{}: {e}",
            f.display()
        );
        let e = brick_err(&["ingest", s(f), "-o", s(&out), "--time", "3"]);
        assert!(e.contains("--time 3: the last axis holds 3 steps"), "{e}");
        assert!(!out.exists());
    }
    let out = dir.path().join("s.volt");
    brick_ok(&[
        "ingest",
        s(&raw),
        "-o",
        s(&out),
        "--time",
        "1",
        "--progress",
        "never",
    ]);
    let i = info(&out);
    assert_eq!(i["dims"], serde_json::json!([nx, ny, nz]));
    assert_eq!(i["spacing"], serde_json::json!([1.0, 2.0, 3.0]));
    assert_eq!(i["provenance"]["options"]["time"], 1);
    // Text data (its skip is in file bytes), and a component axis among the volume's, are
    // refused; the last step of a gzip stream still has the stream's end checked.
    let text = dir.path().join("text.nrrd");
    let numbers: Vec<String> = vals.iter().map(|v| v.to_string()).collect();
    std::fs::write(
        &text,
        [head("text", "little"), numbers.join(" ").into_bytes()].concat(),
    )
    .unwrap();
    let e = brick_err(&["ingest", s(&text), "-o", s(&out), "--force", "--time", "1"]);
    assert!(e.contains("--time with text (ASCII) data"), "{e}");
    let comp = dir.path().join("components.nrrd");
    std::fs::write(
        &comp,
        [
            format!(
                "NRRD0004\ntype: float\ndimension: 4\nsizes: 3 {nx} {ny} {nz}\n\
                 kinds: vector domain domain domain\nendian: little\nencoding: raw\n\n"
            )
            .into_bytes(),
            le[..3 * vol * 4].to_vec(),
        ]
        .concat(),
    )
    .unwrap();
    let e = brick_err(&["ingest", s(&comp), "-o", s(&out), "--force", "--time", "0"]);
    assert!(e.contains("axis 0 (3 long) is not a space axis"), "{e}");
    let e = brick_err(&["ingest", s(&comp), "-o", s(&out), "--force"]);
    assert!(
        !e.contains("--time 0.."),
        "no --time hint for a component axis: {e}"
    );
    let mut long_gz = std::fs::read(&gz).unwrap();
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    enc.write_all(&[le.clone(), vec![0; 8]].concat()).unwrap();
    long_gz.truncate(head("gzip", "little").len());
    long_gz.extend(enc.finish().unwrap());
    let lg = dir.path().join("long_gz.nrrd");
    std::fs::write(&lg, long_gz).unwrap();
    brick_ok(&[
        "ingest",
        s(&lg),
        "-o",
        s(&out),
        "--force",
        "--time",
        "0",
        "--progress",
        "never",
    ]);
    let e = brick_err(&["ingest", s(&lg), "-o", s(&out), "--force", "--time", "2"]);
    assert!(e.contains("holds more than the expected"), "{e}");
    // The steps in files of their own (a LIST): refused rather than guessed at.
    for k in 0..nt {
        std::fs::write(
            dir.path().join(format!("step{k}.raw")),
            &le[k * vol * 4..(k + 1) * vol * 4],
        )
        .unwrap();
    }
    let list = dir.path().join("list.nhdr");
    std::fs::write(
        &list,
        format!(
            "NRRD0004\ntype: float\ndimension: 4\nsizes: {nx} {ny} {nz} {nt}\n\
             endian: little\nencoding: raw\ndata file: LIST\nstep0.raw\nstep1.raw\nstep2.raw\n"
        ),
    )
    .unwrap();
    let e = brick_err(&["ingest", s(&list), "-o", s(&out), "--force", "--time", "0"]);
    assert!(e.contains("--time with the data in several files"), "{e}");
}

/// VTK XML image data written by VTK (crates/volt-brick/testdata/vti/make.py): the "temp"
/// array, x + 10·y + 100·z over 4 with a NaN at (3, 2, 1), read in place (appended raw) and
/// decoded (base64 zlib blocks, ASCII).
#[test]
fn vti_written_by_vtk_round_trips() {
    let expected: Vec<u8> = (0..7 * 5 * 4usize)
        .flat_map(|i| {
            let (x, y, z) = (i % 7, (i / 7) % 5, i / 35);
            let v = if (x, y, z) == (3, 2, 1) {
                f32::NAN
            } else {
                (x + 10 * y + 100 * z) as f32 / 4.0
            };
            v.to_le_bytes()
        })
        .collect();
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("crates/volt-brick/testdata/vti");
    // The .pvti sets: the same image in 4 zlib, 3 uncompressed and 6 base64 pieces (ParaView's
    // parallel output), ingested as one volume.
    for name in [
        "appended-raw.vti",
        "appended-base64-zlib.vti",
        "ascii.vti",
        "parallel-4.pvti",
        "parallel-3.pvti",
        "parallel-6.pvti",
        "parallel-ghost.pvti",
    ] {
        round_trip(&fixtures.join(name), &[], "16", &expected);
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("v.volt");
    let input = fixtures.join("appended-raw-zlib.vti");
    brick_ok(&["ingest", s(&input), "-o", s(&out), "--progress", "never"]);
    let info = String::from_utf8_lossy(&brick_ok(&["info", s(&out)]).stdout).into_owned();
    assert!(
        info.contains("spacing     [0.5, 1.0, 2.5]  origin [11.0, 20.0, 42.5]"),
        "{info}"
    );
}

/// TIFF stacks written by tifffile (crates/volt-brick/testdata/tiff/make.py): "count"
/// (7·i mod 65536, u16) over 40×30×24 in several bricks and levels, LZW with a predictor and
/// uncompressed; a folder of slices; OME-TIFF time steps and channels, in one file and in
/// several.
#[test]
fn tiff_stacks_and_folders_round_trip() {
    let count = |n: usize, add: u16| -> Vec<u8> {
        (0..n)
            .flat_map(|i| ((7 * i % 65536) as u16 + add).to_le_bytes())
            .collect()
    };
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("crates/volt-brick/testdata/tiff");
    for name in ["stack-lzw.tif", "stack-plain.tif"] {
        round_trip(&fixtures.join(name), &[], "16", &count(40 * 30 * 24, 0));
    }
    round_trip(&fixtures.join("series"), &[], "8", &count(7 * 5 * 11, 0));
    round_trip(
        &fixtures.join("ome-u16.ome.tif"),
        &["--time", "1"],
        "8",
        &count(7 * 5 * 4, 1000),
    );
    round_trip(
        &fixtures.join("ome-channels.ome.tif"),
        &["--channel", "1"],
        "8",
        &count(7 * 5 * 4, 0),
    );
    // multi-file OME-TIFF: a file per time step, and a file per channel with a companion file
    round_trip(
        &fixtures.join("ome-multi/t0.ome.tif"),
        &["--time", "1"],
        "8",
        &count(7 * 5 * 4, 1000),
    );
    round_trip(
        &fixtures.join("ome-companion/set.companion.ome"),
        &["--channel", "1"],
        "8",
        &count(7 * 5 * 4, 1000),
    );
    // the second image of a file of two
    round_trip(
        &fixtures.join("ome-series.ome.tif"),
        &["--series", "1"],
        "8",
        &count(7 * 5 * 4, 1000),
    );
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("v.volt");
    let e = brick_err(&[
        "ingest",
        s(&fixtures.join("stack-plain.tif")),
        "-o",
        s(&out),
        "--series",
        "1",
    ]);
    assert!(e.contains("--series: not an OME-TIFF file"), "{e}");
    let e = brick_err(&[
        "ingest",
        s(&data("pynrrd_ball/BallBinary30x30x30.nrrd")),
        "-o",
        s(&out),
        "--series",
        "1",
    ]);
    assert!(e.contains("--series applies to OME-TIFF"), "{e}");
    assert!(!out.exists());
    let e = brick_err(&[
        "ingest",
        s(&fixtures.join("ome-u16.ome.tif")),
        "-o",
        s(&out),
    ]);
    assert!(e.contains("2 time steps") && e.contains("--time"), "{e}");
    assert!(!out.exists());
    brick_ok(&[
        "ingest",
        s(&fixtures.join("imagej-f32.tif")),
        "-o",
        s(&out),
        "--progress",
        "never",
    ]);
    let info = String::from_utf8_lossy(&brick_ok(&["info", s(&out)]).stdout).into_owned();
    assert!(info.contains("spacing     [0.5, 1.0, 2.5]"), "{info}");
}

#[test]
fn legacy_vtk_from_its_header_and_with_flags() {
    let p = data("vtk_ironprot/ironProt.vtk");
    let bytes = std::fs::read(&p).unwrap();
    let body = &bytes[209..209 + 68 * 68 * 68];
    // STRUCTURED_POINTS read from the header alone.
    round_trip(&p, &[], "32", body);
    // With --dims, --dtype and --header-bytes all given the file is read as raw, and then the
    // length is checked exactly.
    round_trip(
        &p,
        &[
            "--dims",
            "68,68,68",
            "--dtype",
            "u8",
            "--header-bytes",
            "209",
            "--allow-trailing-bytes",
        ],
        "32",
        body,
    );
    // without the flag the trailing newline is a size mismatch, reported with both numbers
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.volt");
    let e = brick_err(&[
        "ingest",
        s(&p),
        "-o",
        s(&out),
        "--dims",
        "68,68,68",
        "--dtype",
        "u8",
        "--header-bytes",
        "209",
    ]);
    assert!(e.contains("314642") && e.contains("314641"), "{e}");
    assert!(!out.exists());
}

fn synth(dir: &Path, kind: &str, dims: &str, extra: &[&str]) -> PathBuf {
    let out = dir.join(format!("{kind}.volt"));
    let mut a = vec![
        "synth",
        kind,
        "--dims",
        dims,
        "-o",
        s(&out),
        "--progress",
        "never",
        "--force",
    ];
    a.extend_from_slice(extra);
    brick_ok(&a);
    out
}

fn extract_level(f: &Path, l: usize) -> Vec<f32> {
    let raw = f.with_extension(format!("l{l}.raw"));
    brick_ok(&["extract", s(f), "--level", &l.to_string(), "-o", s(&raw)]);
    read_f32(&raw)
}

#[test]
fn linear_ramp_is_exact_at_every_level() {
    let dir = tempfile::tempdir().unwrap();
    let f = synth(dir.path(), "ramp", "128,64,32", &["--brick", "16"]);
    brick_ok(&["verify", s(&f)]);
    let inf = info(&f);
    for lv in inf["levels"].as_array().unwrap() {
        let l = lv["level"].as_u64().unwrap() as usize;
        let d: Vec<u64> = lv["dims"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        let sc: Vec<u32> = lv["scale_log2"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        let v = extract_level(&f, l);
        for z in 0..d[2] {
            for y in 0..d[1] {
                for x in 0..d[0] {
                    let c = |i: u64, a: usize| (i as f64 + 0.5) * (1u64 << sc[a]) as f64;
                    let want = c(x, 0) + c(y, 1) + c(z, 2);
                    let got = v[((z * d[1] + y) * d[0] + x) as usize] as f64;
                    assert_eq!(got, want, "level {l} voxel {x},{y},{z}");
                }
            }
        }
        // data error of coarse bricks is the ramp's deviation from its block mean: non-zero
    }
}

#[test]
fn constant_under_random_nan_mask_stays_constant() {
    let dir = tempfile::tempdir().unwrap();
    let (nx, ny, nz) = (70usize, 45usize, 33usize);
    let mut rng = Rng(12345);
    let v: Vec<f32> = (0..nx * ny * nz)
        .map(|_| if rng.next_f64() < 0.6 { f32::NAN } else { 7.25 })
        .collect();
    let raw = dir.path().join("c.raw");
    write_f32(&raw, &v);
    let out = dir.path().join("c.volt");
    brick_ok(&[
        "ingest",
        s(&raw),
        "-o",
        s(&out),
        "--dims",
        "70,45,33",
        "--dtype",
        "f32",
        "--brick",
        "16",
        "--progress",
        "never",
    ]);
    brick_ok(&["verify", s(&out)]);
    let inf = info(&out);
    let valid = v.iter().filter(|x| !x.is_nan()).count() as u64;
    assert_eq!(inf["valid_voxels"].as_u64().unwrap(), valid);
    assert_eq!(inf["value_range"], serde_json::json!([7.25, 7.25]));
    for l in 0..inf["levels"].as_array().unwrap().len() {
        let lv = extract_level(&out, l);
        assert!(
            lv.iter().all(|x| x.is_nan() || *x == 7.25),
            "level {l} leaked a value"
        );
        if l > 0 {
            assert!(lv.contains(&7.25), "level {l} lost every value");
        }
    }
}

#[test]
fn extreme_values_average_without_overflow() {
    let dir = tempfile::tempdir().unwrap();
    let n = 40usize;
    let den = f32::from_bits(1);
    let v: Vec<f32> = (0..n * n * n)
        .map(|i| match i % 5 {
            0 => f32::MAX,
            1 => -f32::MAX,
            2 => den,
            3 => f32::INFINITY,
            _ => f32::MAX,
        })
        .collect();
    let raw = dir.path().join("e.raw");
    write_f32(&raw, &v);
    let out = dir.path().join("e.volt");
    brick_ok(&[
        "ingest",
        s(&raw),
        "-o",
        s(&out),
        "--dims",
        "40,40,40",
        "--dtype",
        "f32",
        "--brick",
        "16",
        "--progress",
        "never",
    ]);
    brick_ok(&["verify", s(&out)]);
    for l in 1..info(&out)["levels"].as_array().unwrap().len() {
        for x in extract_level(&out, l) {
            assert!(
                x.is_finite(),
                "level {l}: {x} (±Inf is missing; averages must not overflow)"
            );
        }
    }
    // level 0 keeps the extremes and denormals bit for bit; Inf became missing (NaN)
    let l0 = extract_level(&out, 0);
    for (a, b) in l0.iter().zip(&v) {
        if b.is_infinite() {
            assert!(a.is_nan());
        } else {
            assert_eq!(a.to_bits(), b.to_bits());
        }
    }
}

#[test]
fn fill_values_become_missing() {
    let dir = tempfile::tempdir().unwrap();
    // i16 with -999 fill: stored as f32 with NaN
    let v: Vec<i16> = (0..32 * 32 * 8)
        .map(|i| if i % 7 == 0 { -999 } else { (i % 300) as i16 })
        .collect();
    let raw = dir.path().join("f.raw");
    std::fs::write(
        &raw,
        v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>(),
    )
    .unwrap();
    let out = dir.path().join("f.volt");
    brick_ok(&[
        "ingest",
        s(&raw),
        "-o",
        s(&out),
        "--dims",
        "32,32,8",
        "--dtype",
        "i16",
        "--missing=-999",
        "--brick",
        "16",
        "--progress",
        "never",
    ]);
    brick_ok(&["verify", s(&out)]);
    let inf = info(&out);
    assert_eq!(inf["stored_dtype"], "f32");
    assert!(
        inf["value_range"][0].as_f64().unwrap() >= 0.0,
        "the fill value leaked"
    );
    for l in 0..inf["levels"].as_array().unwrap().len() {
        assert!(extract_level(&out, l)
            .iter()
            .all(|x| x.is_nan() || (*x >= 0.0 && *x < 300.0)));
    }
    // f32 NetCDF default fill
    let v: Vec<f32> = (0..20 * 20 * 20)
        .map(|i| if i % 3 == 0 { 9.96921e36 } else { 1.0 })
        .collect();
    write_f32(&raw, &v);
    let out2 = dir.path().join("g.volt");
    brick_ok(&[
        "ingest",
        s(&raw),
        "-o",
        s(&out2),
        "--dims",
        "20,20,20",
        "--dtype",
        "f32",
        "--missing",
        "9.96921e36",
        "--brick",
        "16",
        "--progress",
        "never",
    ]);
    assert_eq!(info(&out2)["value_range"], serde_json::json!([1.0, 1.0]));
}

/// Byte surgery on an uncompressed f32 file: stored voxel `v` of brick `node` set to `x`, with
/// the brick's checksum and the tables' recomputed, so that only an invariant is broken.
fn with_voxel(bytes: &[u8], node: usize, v: usize, x: f32) -> Vec<u8> {
    let idx = volt_format::VoltIndex::parse(bytes).unwrap();
    let e = &idx.bricks[node];
    assert_eq!(e.codec, volt_format::Codec::None);
    let (off, len) = (e.offset as usize, e.stored_len as usize);
    let mut b = bytes.to_vec();
    b[off + 4 * v..off + 4 * v + 4].copy_from_slice(&x.to_le_bytes());
    let sum = xxhash_rust::xxh3::xxh3_64(&b[off..off + len]);
    let bricks_off = u64::from_le_bytes(b[56..64].try_into().unwrap()) as usize;
    let at = bricks_off + 72 * node + 16;
    b[at..at + 8].copy_from_slice(&sum.to_le_bytes());
    rechecksum_tables(&mut b);
    b
}

/// `verify` catches a wrong ghost voxel and a wrong coarse mean that every checksum agrees with
/// (what only its structural checks can see), naming the brick and the invariant.
#[test]
fn verify_names_a_broken_ghost_and_a_broken_mean() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.volt");
    brick_ok(&[
        "synth",
        "ramp",
        "--dims",
        "40,36,28",
        "-o",
        s(&out),
        "--brick",
        "16",
        "--progress",
        "never",
    ]);
    brick_ok(&["verify", s(&out)]);
    let bytes = std::fs::read(&out).unwrap();
    let idx = volt_format::VoltIndex::parse(&bytes).unwrap();
    let g = &idx.geometry;
    let node = (0..g.nodes.len())
        .find(|&i| g.nodes[i].level == 0 && g.nodes[i].coord == [0, 0, 0])
        .unwrap();
    let b = g.brick as usize;
    let at = |x: usize, y: usize, z: usize| (z * b + y) * b + x;
    let bad = dir.path().join("bad.volt");
    // a ghost voxel past the core along x (stored x = G + C = 14): the neighbour's core voxel
    let e = &idx.bricks[node];
    let ghost = (e.stats.min + e.stats.max) as f32 / 2.0 + 0.25;
    std::fs::write(&bad, with_voxel(&bytes, node, at(14, 5, 5), ghost)).unwrap();
    let msg = brick_err(&["verify", s(&bad)]);
    assert!(
        msg.contains(&format!("brick {node} (level 0")) && msg.contains("replicates"),
        "{msg}"
    );
    // a core voxel no ghost copies (3 from every core face), set to the brick's own minimum so
    // that its statistics still hold: only the parent's mean is now wrong
    std::fs::write(
        &bad,
        with_voxel(&bytes, node, at(7, 7, 7), e.stats.min as f32),
    )
    .unwrap();
    let msg = brick_err(&["verify", s(&bad)]);
    assert!(
        msg.contains("level 1") && msg.contains("mask-aware mean"),
        "{msg}"
    );
}

/// `verify` in a batch log (stderr not a terminal) prints plain progress lines ending at
/// 100 %, nothing with `--progress never`, and gives the same report on one thread.
#[test]
fn verify_reports_progress_and_takes_threads() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.volt");
    brick_ok(&[
        "synth",
        "spheres",
        "--dims",
        "50,40,30",
        "--brick",
        "16",
        "-o",
        s(&out),
        "--progress",
        "never",
    ]);
    let auto = brick_ok(&["verify", s(&out)]);
    let log = String::from_utf8_lossy(&auto.stderr);
    assert!(
        log.lines()
            .any(|l| l.starts_with("volt-brick: 100.0%") && l.contains("checked")),
        "{log}"
    );
    let quiet = brick_ok(&["verify", s(&out), "--threads", "1", "--progress", "never"]);
    assert!(
        quiet.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&quiet.stderr)
    );
    assert_eq!(quiet.stdout, auto.stdout, "one thread, the same report");
    assert!(String::from_utf8_lossy(&quiet.stdout).contains(": ok ("));
}

#[test]
fn a_refused_memory_budget_names_the_smallest_that_fits() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.volt");
    let synth = |mem: &str| -> Vec<String> {
        [
            "synth",
            "ocean",
            "--dims",
            "300,200,40",
            "-o",
            s(&out),
            "--brick",
            "16",
        ]
        .into_iter()
        .chain(["--memory", mem, "--progress", "never"])
        .map(String::from)
        .collect()
    };
    fn args(v: &[String]) -> Vec<&str> {
        v.iter().map(String::as_str).collect()
    }
    let e = brick_err(&args(&synth("1M")));
    assert!(e.contains("memory budget 1.00 MiB is too small"), "{e}");
    assert!(!out.exists(), "nothing at the output path after a refusal");
    let need: u64 = e
        .split("--memory ")
        .nth(1)
        .and_then(|t| t.split('M').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no `--memory NM` in: {e}"));
    // the suggestion is the edge: it runs, one MiB less is refused with the same suggestion
    let e2 = brick_err(&args(&synth(&format!("{}M", need - 1))));
    assert!(e2.contains(&format!("--memory {need}M")), "{e2}");
    brick_ok(&args(&synth(&format!("{need}M"))));
    assert!(out.exists());
}

#[test]
fn memory_tiling_gives_identical_levels_and_statistics() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.volt");
    let b = dir.path().join("b.volt");
    for (out, mem) in [(&a, "1G"), (&b, "6M")] {
        brick_ok(&[
            "synth",
            "ocean",
            "--dims",
            "300,200,40",
            "-o",
            s(out),
            "--brick",
            "16",
            "--memory",
            mem,
            "--progress",
            "never",
        ]);
    }
    let (ia, ib) = (info(&a), info(&b));
    assert_eq!(ia["levels"], ib["levels"]);
    assert_eq!(ia["value_range"], ib["value_range"]);
    for l in 0..ia["levels"].as_array().unwrap().len() {
        let (x, y) = (extract_level(&a, l), extract_level(&b, l));
        assert!(
            x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "level {l} differs"
        );
    }
    // brick statistics (errors included) are identical too
    let fa = std::fs::read(&a).unwrap();
    let fb = std::fs::read(&b).unwrap();
    let (xa, xb) = (
        volt_format::VoltIndex::parse(&fa).unwrap(),
        volt_format::VoltIndex::parse(&fb).unwrap(),
    );
    for (p, q) in xa.bricks.iter().zip(&xb.bricks) {
        assert_eq!(p.kind, q.kind);
        let (s1, s2) = (p.stats, q.stats);
        for (u, v) in [
            (s1.min, s2.min),
            (s1.max, s2.max),
            (s1.mean, s2.mean),
            (s1.err_max, s2.err_max),
            (s1.err_rms, s2.err_rms),
        ] {
            assert!(
                u.to_bits() == v.to_bits() || (u - v).abs() <= 1e-9 * u.abs().max(1.0),
                "{u} vs {v}"
            );
        }
    }
}

#[test]
fn coarse_brick_errors_measure_the_finest_data() {
    let dir = tempfile::tempdir().unwrap();
    let f = synth(dir.path(), "ramp", "64,64,64", &["--brick", "16"]);
    let bytes = std::fs::read(&f).unwrap();
    let idx = volt_format::VoltIndex::parse(&bytes).unwrap();
    for (i, n) in idx.geometry.nodes.iter().enumerate() {
        let e = idx.bricks[i].stats;
        if n.level == 0 {
            assert_eq!((e.err_max, e.err_rms), (0.0, 0.0));
        } else {
            // a level-ℓ voxel of scale 2^ℓ per axis averages a ramp x+y+z: the farthest fine
            // voxel is 3·(2^ℓ − 1)/2 away; the RMS over a block is sqrt(3·(4^ℓ − 1)/12)
            let k = (1u64 << n.level) as f64;
            let want_max = 3.0 * (k - 1.0) / 2.0;
            let want_rms = (3.0 * (k * k - 1.0) / 12.0).sqrt();
            assert!(
                (e.err_max - want_max).abs() < 1e-9,
                "node {i}: max {} vs {want_max}",
                e.err_max
            );
            assert!(
                (e.err_rms - want_rms).abs() < 1e-9,
                "node {i}: rms {} vs {want_rms}",
                e.err_rms
            );
        }
    }
}

#[test]
fn all_missing_and_constant_bricks_store_no_payload() {
    let dir = tempfile::tempdir().unwrap();
    let f = synth(dir.path(), "constant", "50,40,30", &["--brick", "16"]);
    let inf = info(&f);
    assert_eq!(inf["payload_bytes"], 0);
    assert_eq!(
        inf["constant_bricks"].as_u64().unwrap(),
        inf["nodes"].as_u64().unwrap()
    );
    let raw = dir.path().join("nan.raw");
    write_f32(&raw, &vec![f32::NAN; 30 * 30 * 30]);
    let out = dir.path().join("nan.volt");
    brick_ok(&[
        "ingest",
        s(&raw),
        "-o",
        s(&out),
        "--dims",
        "30,30,30",
        "--dtype",
        "f32",
        "--brick",
        "16",
        "--progress",
        "never",
    ]);
    brick_ok(&["verify", s(&out)]);
    let inf = info(&out);
    assert_eq!(inf["payload_bytes"], 0);
    assert_eq!(inf["value_range"], serde_json::Value::Null);
    assert_eq!(inf["missing_fraction"], 1.0);
    // a single valid voxel
    let mut v = vec![f32::NAN; 30 * 30 * 30];
    v[30 * 30 * 17 + 30 * 3 + 29] = -4.5;
    write_f32(&raw, &v);
    brick_ok(&[
        "ingest",
        s(&raw),
        "-o",
        s(&out),
        "--dims",
        "30,30,30",
        "--dtype",
        "f32",
        "--brick",
        "16",
        "--progress",
        "never",
        "--force",
    ]);
    brick_ok(&["verify", s(&out)]);
    let inf = info(&out);
    assert_eq!(inf["valid_voxels"], 1);
    for l in 0..inf["levels"].as_array().unwrap().len() {
        let lv = extract_level(&out, l);
        assert_eq!(lv.iter().filter(|x| **x == -4.5).count(), 1, "level {l}");
    }
}

#[test]
fn bad_input_is_refused_with_a_clear_message_and_nothing_left() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("in.raw");
    std::fs::write(&raw, vec![0u8; 1000]).unwrap();
    let out = dir.path().join("o.volt");
    let o = s(&out);
    let r = s(&raw);
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (
            vec!["--dims", "10,10,11", "--dtype", "u8"],
            vec!["1100", "1000"],
        ),
        (vec!["--dims", "0,10,10", "--dtype", "u8"], vec!["dim"]),
        (
            vec![
                "--dims",
                "4294967296,4294967296,4294967296",
                "--dtype",
                "u8",
            ],
            vec!["overflow"],
        ),
        (vec!["--dims", "10,10,10", "--dtype", "f16"], vec!["f16"]),
        (vec!["--dims", "10,10", "--dtype", "u8"], vec!["X,Y,Z"]),
        (
            vec!["--dims", "10,10,10", "--dtype", "u8", "--codec", "lz4"],
            vec!["lz4"],
        ),
        (
            vec!["--dims", "10,10,10", "--dtype", "u8", "--brick", "7"],
            vec!["brick"],
        ),
    ];
    for (extra, needles) in cases {
        let mut a = vec!["ingest", r, "-o", o];
        a.extend(extra.iter());
        let e = brick_err(&a);
        for n in needles {
            assert!(
                e.to_lowercase().contains(&n.to_lowercase()),
                "{extra:?}: {e}"
            );
        }
        assert!(!out.exists());
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "nothing left behind"
        );
    }
    // malformed NRRD header names the line
    let nh = dir.path().join("bad.nhdr");
    std::fs::write(
        &nh,
        "NRRD0004\ntype: float\ndimension: 3\nsizes: 10 10\nencoding: raw\ndata file: in.raw\n",
    )
    .unwrap();
    let e = brick_err(&["ingest", s(&nh), "-o", o]);
    assert!(e.contains("sizes"), "{e}");
    // unwritable output
    let e = brick_err(&[
        "ingest",
        r,
        "-o",
        "/nonexistent-dir/o.volt",
        "--dims",
        "10,10,10",
        "--dtype",
        "u8",
    ]);
    assert!(e.contains("/nonexistent-dir"), "{e}");
    // existing output refused without --force, kept intact
    std::fs::write(&out, b"keep").unwrap();
    let e = brick_err(&["ingest", r, "-o", o, "--dims", "10,10,10", "--dtype", "u8"]);
    assert!(e.contains("--force"), "{e}");
    assert_eq!(std::fs::read(&out).unwrap(), b"keep");
    brick_ok(&[
        "ingest",
        r,
        "-o",
        o,
        "--dims",
        "10,10,10",
        "--dtype",
        "u8",
        "--force",
        "--progress",
        "never",
    ]);
    brick_ok(&["verify", o]);
    // a corrupt .volt is named with its problem
    let mut b = std::fs::read(&out).unwrap();
    let n = b.len();
    b.truncate(n - 10);
    std::fs::write(&out, &b).unwrap();
    let e = brick_err(&["verify", o]);
    assert!(e.contains("o.volt") && e.contains("truncated"), "{e}");
}

#[test]
fn disk_full_leaves_nothing_behind() {
    // A small tmpfs is a real full disk. Mounting needs root, which CI has.
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("small");
    std::fs::create_dir(&mnt).unwrap();
    let st = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=512k", "tmpfs", s(&mnt)])
        .status()
        .expect("run mount");
    assert!(
        st.success(),
        "mounting a tmpfs failed: this test needs root (CI runs as root)"
    );
    let out = mnt.join("o.volt");
    let e = brick_err(&[
        "synth",
        "noise",
        "--dims",
        "100,100,100",
        "-o",
        s(&out),
        "--brick",
        "32",
        "--progress",
        "never",
    ]);
    let left: Vec<_> = std::fs::read_dir(&mnt).unwrap().collect();
    let _ = std::process::Command::new("umount").arg(s(&mnt)).status();
    assert!(e.to_lowercase().contains("no space"), "{e}");
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// `VOLT_INGEST_MAP=1` (level-0 layers used in place in the mapped input) writes the same
/// file, byte for byte, as reading the input into buffers: an f32 volume with NaN land (whose
/// NaNs are already the missing marker) and one with other NaN payloads and infinities (copied
/// and marked), and u16 data. `--direct-io off` (the page cache) writes the same bytes as the
/// default direct I/O.
#[test]
fn mapped_input_and_direct_io_give_the_same_file() {
    // On the build's disk, which takes direct I/O, not in a temporary folder that may be a tmpfs.
    let dir = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap();
    let ocean = dir.path().join("ocean.raw");
    brick_ok(&[
        "synth",
        "ocean",
        "--dims",
        "130,70,24",
        "--raw",
        "-o",
        s(&ocean),
        "--progress",
        "never",
    ]);
    let mut odd = read_f32(&ocean);
    for (i, v) in odd.iter_mut().enumerate().step_by(97) {
        *v = [
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::from_bits(0x7fc0_0123),
        ][i % 3];
    }
    let odd_path = dir.path().join("odd.raw");
    write_f32(&odd_path, &odd);
    let u16_path = dir.path().join("u16.raw");
    let u16s: Vec<u8> = (0..90u32 * 50 * 20)
        .flat_map(|i| (i.wrapping_mul(2654435761) >> 16).to_le_bytes()[..2].to_vec())
        .collect();
    std::fs::write(&u16_path, &u16s).unwrap();
    for (input, dims, dtype) in [
        (&ocean, "130,70,24", "f32"),
        (&odd_path, "130,70,24", "f32"),
        (&u16_path, "90,50,20", "u16"),
    ] {
        let mut outs = Vec::new();
        // Mapped or read, written directly (the default) or through the page cache.
        for (map, direct_io) in [("0", "auto"), ("1", "auto"), ("0", "off")] {
            let out = dir.path().join(format!("o{map}{direct_io}.volt"));
            let o = std::process::Command::new(bin("volt-brick"))
                .args([
                    "ingest",
                    s(input),
                    "-o",
                    s(&out),
                    "--dims",
                    dims,
                    "--dtype",
                    dtype,
                ])
                .args([
                    "--brick",
                    "16",
                    "--threads",
                    "1",
                    "--progress",
                    "never",
                    "--force",
                    "--direct-io",
                    direct_io,
                ])
                .env("VOLT_INGEST_MAP", map)
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            outs.push(std::fs::read(&out).unwrap());
        }
        assert!(
            outs[0] == outs[1],
            "{}: mapped input wrote another file",
            input.display()
        );
        assert!(
            outs[0] == outs[2],
            "{}: direct I/O wrote another file than the page cache",
            input.display()
        );
    }
}

#[test]
fn outputs_that_exist_are_inputs_links_or_not_files_are_handled() {
    // The output is written under a temporary name and renamed: what stands at the path must
    // be a regular file (the rename would swap a device or FIFO for a plain file), replaced
    // only with --force, never the input; a symlink is written through.
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let v = synth(d, "ramp", "8,8,8", &["--brick", "8"]);
    let want = std::fs::read(&v).unwrap();
    let raw = d.join("l0.raw");
    brick_ok(&["extract", s(&v), "-o", s(&raw)]);
    let l0 = std::fs::read(&raw).unwrap();
    assert_eq!(l0.len(), 8 * 8 * 8 * 4);
    let e = brick_err(&["extract", s(&v), "-o", s(&raw)]);
    assert!(e.contains("exists") && e.contains("--force"), "{e}");
    brick_ok(&["extract", s(&v), "-o", s(&raw), "--force"]);
    assert_eq!(std::fs::read(&raw).unwrap(), l0);

    // The input as output, by its name or another one.
    let e = brick_err(&["extract", s(&v), "-o", s(&v), "--force"]);
    assert!(e.contains("is the input"), "{e}");
    let hard = d.join("hard.volt");
    std::fs::hard_link(&v, &hard).unwrap();
    let e = brick_err(&["extract", s(&v), "-o", s(&hard), "--force"]);
    assert!(e.contains("is the input"), "{e}");
    let ingest_into = |out: &Path| {
        brick_err(&[
            "ingest",
            s(&raw),
            "--dims",
            "8,8,8",
            "--dtype",
            "f32",
            "-o",
            s(out),
            "--force",
        ])
    };
    let e = ingest_into(&raw);
    assert!(e.contains("is the input"), "{e}");
    assert_eq!(std::fs::read(&v).unwrap(), want);
    assert_eq!(std::fs::read(&raw).unwrap(), l0);

    // A symlink stays a symlink; its target gets the output.
    let target = d.join("target.raw");
    std::fs::write(&target, b"old").unwrap();
    let link = d.join("link.raw");
    std::os::unix::fs::symlink("target.raw", &link).unwrap();
    brick_ok(&["extract", s(&v), "-o", s(&link), "--force"]);
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    assert_eq!(std::fs::read(&target).unwrap(), l0);

    // A FIFO (as /dev/null would be) and a directory are refused before any work, --force or
    // not, and stay what they were.
    let fifo = d.join("fifo");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    for force in [&[][..], &["--force"][..]] {
        let mut args = vec!["extract", s(&v), "-o", s(&fifo)];
        args.extend_from_slice(force);
        let e = brick_err(&args);
        assert!(e.contains("not a regular file"), "{e}");
    }
    use std::os::unix::fs::FileTypeExt;
    assert!(std::fs::symlink_metadata(&fifo)
        .unwrap()
        .file_type()
        .is_fifo());
    let sub = d.join("sub");
    std::fs::create_dir(&sub).unwrap();
    let e = ingest_into(&sub);
    assert!(e.contains("is a directory"), "{e}");
    let e = brick_err(&["synth", "ramp", "--dims", "8,8,8", "-o", s(&sub)]);
    assert!(e.contains("is a directory"), "{e}");
    assert!(sub.is_dir());
    let e = brick_err(&[
        "synth",
        "ramp",
        "--dims",
        "8,8,8",
        "-o",
        s(&d.join("no/such/x.volt")),
    ]);
    assert!(e.contains("does not exist"), "{e}");
    // Nothing temporary left anywhere.
    let left: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn extract_checks_brick_checksums() {
    // A flipped byte in an uncompressed brick's payload: extract refuses it, naming the
    // brick, and writes nothing, instead of returning wrong voxels.
    let dir = tempfile::tempdir().unwrap();
    let v = synth(
        dir.path(),
        "noise",
        "24,24,24",
        &["--brick", "16", "--dtype", "u16"],
    );
    let mut b = std::fs::read(&v).unwrap();
    // The first payload starts at the first page (docs/FORMAT.md); its middle is voxel data.
    let at = 4096 + 16 * 16 * 8 * 2 + 1;
    b[at] ^= 0x40;
    let bad = dir.path().join("bad.volt");
    std::fs::write(&bad, &b).unwrap();
    let out = dir.path().join("l0.raw");
    let e = brick_err(&["extract", s(&bad), "-o", s(&out)]);
    assert!(e.contains("checksum"), "{e}");
    assert!(!out.exists());
    brick_ok(&["extract", s(&v), "-o", s(&out)]);
}

#[test]
fn fill_values_an_integer_input_cannot_hold_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("v.raw");
    std::fs::write(&raw, [0u8, 1, 2, 3, 4, 5, 6, 7]).unwrap();
    let out = dir.path().join("v.volt");
    let o = brick_ok(&[
        "ingest",
        s(&raw),
        "--dims",
        "2,2,2",
        "--dtype",
        "u8",
        "--missing",
        "300,0.5,7",
        "-o",
        s(&out),
        "--progress",
        "never",
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("--missing 300") && e.contains("--missing 0.5"),
        "{e}"
    );
    assert!(!e.contains("--missing 7:"), "7 is a u8 value: {e}");
    // 7 does mark a voxel.
    assert!(info(&out)["missing_fraction"].as_f64().unwrap() > 0.0);
}

#[test]
fn a_missing_input_is_named_with_its_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("v.volt");
    for input in ["gone.raw", "gone.nrrd", "gone.tif"] {
        let p = dir.path().join(input);
        let mut args = vec!["ingest", s(&p), "-o", s(&out)];
        if input.ends_with(".raw") {
            args.extend(["--dims", "2,2,2", "--dtype", "u8"]);
        }
        let e = brick_err(&args);
        assert!(e.contains(input), "{e}");
        assert_eq!(e.matches("No such file or directory").count(), 1, "{e}");
    }
}

#[test]
fn directories_and_pipes_as_inputs_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("sub");
    std::fs::create_dir(&sub).unwrap();
    let out = dir.path().join("v.volt");
    let e = brick_err(&[
        "ingest",
        s(&sub),
        "--dims",
        "2,2,2",
        "--dtype",
        "u8",
        "-o",
        s(&out),
    ]);
    assert!(e.contains("sub") && e.contains("is a directory"), "{e}");
    let fifo = dir.path().join("fifo");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let e = brick_err(&[
        "ingest",
        s(&fifo),
        "--dims",
        "2,2,2",
        "--dtype",
        "u8",
        "-o",
        s(&out),
    ]);
    assert!(e.contains("not a regular file"), "{e}");
    for cmd in ["info", "verify"] {
        let e = brick_err(&[cmd, s(&sub)]);
        assert!(e.contains("is a directory"), "{cmd}: {e}");
        // Opening a FIFO would block until a writer came: refused before that.
        let e = brick_err(&[cmd, s(&fifo)]);
        assert!(e.contains("not a regular file"), "{cmd}: {e}");
    }
    let e = render_err(&[
        s(&sub),
        "-o",
        s(&dir.path().join("a.png")),
        "--backend",
        "cpu",
    ]);
    assert!(e.contains("is a directory"), "{e}");
    assert!(!out.exists());
}
