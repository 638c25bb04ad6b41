//! `volt-render` end to end on the CPU backend: outputs, resume, shards, bad input, goldens.

use std::path::Path;
use std::process::Command;

use crate::util::*;

#[test]
fn single_frame_and_sequences() {
    let dir = tempfile::tempdir().unwrap();
    let v = small_spheres(dir.path(), "s.volt", &[]);
    let one = dir.path().join("view.png");
    render_ok(&[
        s(&v),
        "-o",
        s(&one),
        "--size",
        "64x48",
        "--backend",
        "cpu",
        "--progress",
        "never",
    ]);
    let (w, h, px) = png_rgba(&one);
    assert_eq!((w, h), (64, 48));
    assert!(
        px.chunks(4).any(|p| p[0] > 0 || p[1] > 0 || p[2] > 0),
        "the default view shows something"
    );
    // several frames need a pattern, and the message says so
    let e = render_err(&[
        s(&v),
        "-o",
        s(&one),
        "--orbit",
        "3",
        "--backend",
        "cpu",
        "--force",
    ]);
    assert!(e.contains("%04d"), "{e}");
    let pat = dir.path().join("seq/f_%03d.png");
    let stats = dir.path().join("stats.jsonl");
    render_ok(&[
        s(&v),
        "-o",
        s(&pat),
        "--orbit",
        "3:20",
        "--size",
        "40x30",
        "--backend",
        "cpu",
        "--stats",
        s(&stats),
        "--progress",
        "never",
    ]);
    for i in 0..3 {
        assert!(dir.path().join(format!("seq/f_{i:03}.png")).exists());
    }
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&stats)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 3);
    for l in &lines {
        assert_eq!(l["render"]["nan_pixels"], 0);
        assert_eq!(l["complete"], true);
        assert!(l["resident"].as_u64().unwrap() <= l["blocks"].as_u64().unwrap());
    }
    assert!(dir.path().join("seq/f.provenance-0of1.json").exists());
    // existing frames are not overwritten by accident
    let e = render_err(&[
        s(&v),
        "-o",
        s(&pat),
        "--orbit",
        "3:20",
        "--size",
        "40x30",
        "--backend",
        "cpu",
    ]);
    assert!(e.contains("--resume"), "{e}");
}

#[test]
fn resume_skips_complete_frames_and_shards_split_the_work() {
    let dir = tempfile::tempdir().unwrap();
    // big enough for a cut of several levels: a frame must not depend on the frames the
    // process rendered before it
    let v = dir.path().join("o.volt");
    brick_ok(&[
        "synth",
        "ocean",
        "--dims",
        "400,300,40",
        "-o",
        s(&v),
        "--brick",
        "32",
        "--progress",
        "never",
    ]);
    let pat = dir.path().join("r/f_%02d.png");
    let args = |extra: &[&str]| {
        let mut a = vec![
            s(&v).to_string(),
            "-o".into(),
            s(&pat).to_string(),
            "--orbit".into(),
            "6".into(),
            "--size".into(),
            "96x72".into(),
            "--backend".into(),
            "cpu".into(),
            "--progress".into(),
            "never".into(),
        ];
        a.extend(extra.iter().map(|x| x.to_string()));
        a
    };
    let run = |extra: &[&str], env: &[(&str, &str)]| {
        let mut c = Command::new(bin("volt-render"));
        c.args(args(extra));
        for (k, val) in env {
            c.env(k, val);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    // shard 1 of 3 from Slurm's variables renders frames 1 and 4 only
    run(
        &[],
        &[
            ("SLURM_ARRAY_TASK_ID", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ],
    );
    let present: Vec<bool> = (0..6)
        .map(|i| dir.path().join(format!("r/f_{i:02}.png")).exists())
        .collect();
    assert_eq!(present, [false, true, false, false, true, false]);
    let before = std::fs::metadata(dir.path().join("r/f_01.png"))
        .unwrap()
        .modified()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(20));
    run(&["--resume"], &[]);
    assert!((0..6).all(|i| dir.path().join(format!("r/f_{i:02}.png")).exists()));
    let after = std::fs::metadata(dir.path().join("r/f_01.png"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(before, after, "a complete frame was rendered again");
    // the same frames rendered in one process are byte-identical to the sharded ones
    let single = dir.path().join("one/f_%02d.png");
    render_ok(&[
        s(&v),
        "-o",
        s(&single),
        "--orbit",
        "6",
        "--size",
        "96x72",
        "--backend",
        "cpu",
        "--shard",
        "0/1",
        "--progress",
        "never",
    ]);
    for i in 0..6 {
        let a = std::fs::read(dir.path().join(format!("r/f_{i:02}.png"))).unwrap();
        let b = std::fs::read(dir.path().join(format!("one/f_{i:02}.png"))).unwrap();
        assert_eq!(a, b, "frame {i}");
    }
}

#[test]
fn bad_input_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let v = small_spheres(dir.path(), "s.volt", &[]);
    let out = dir.path().join("o.png");
    let o = s(&out);
    // unknown colormap lists the known ones
    let e = render_err(&[
        s(&v),
        "-o",
        o,
        "--colormap",
        "rainbowish",
        "--backend",
        "cpu",
    ]);
    assert!(
        e.contains("rainbowish") && e.contains("viridis") && e.contains("thermal"),
        "{e}"
    );
    // a transfer-function file that is not a ParaView preset
    let tf = dir.path().join("tf.json");
    std::fs::write(&tf, r#"{"hello": [1, 2, 3]}"#).unwrap();
    let e = render_err(&[s(&v), "-o", o, "--tf", s(&tf), "--backend", "cpu"]);
    assert!(e.contains("tf.json") && e.contains("RGBPoints"), "{e}");
    // malformed scene: line and column
    let sc = dir.path().join("scene.json");
    std::fs::write(
        &sc,
        "{\n  \"image\": { \"width\": 10,\n    \"height\": }\n}\n",
    )
    .unwrap();
    let e = render_err(&[s(&v), "-o", o, "--scene", s(&sc), "--backend", "cpu"]);
    assert!(e.contains("scene.json") && e.contains(":3:"), "{e}");
    // contradictory scene
    std::fs::write(
        &sc,
        r#"{"camera": {"orbit": {"frames": 4}, "keyframes": [{"position": [0,0,0]}]}}"#,
    )
    .unwrap();
    let e = render_err(&[s(&v), "-o", o, "--scene", s(&sc), "--backend", "cpu"]);
    assert!(e.contains("orbit") && e.contains("keyframes"), "{e}");
    // corrupt, truncated and newer-version files
    let bytes = std::fs::read(&v).unwrap();
    let bad = dir.path().join("bad.volt");
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
    let e = render_err(&[s(&bad), "-o", o, "--backend", "cpu"]);
    assert!(e.contains("bad.volt") && e.contains("truncated"), "{e}");
    let mut newer = bytes.clone();
    newer[8] = 9;
    std::fs::write(&bad, &newer).unwrap();
    let e = render_err(&[s(&bad), "-o", o, "--backend", "cpu"]);
    assert!(e.contains("newer"), "{e}");
    std::fs::write(&bad, b"not a volt file at all").unwrap();
    let e = render_err(&[s(&bad), "-o", o, "--backend", "cpu"]);
    assert!(e.contains("not a .volt file"), "{e}");
    // an output folder that cannot be written
    let e = render_err(&[s(&v), "-o", "/proc/volt-no/x.png", "--backend", "cpu"]);
    assert!(e.contains("/proc/volt-no"), "{e}");
    // a cache smaller than one brick (a 128³ f32 brick is 8 MiB)
    let big = dir.path().join("big.volt");
    brick_ok(&[
        "synth",
        "noise",
        "--dims",
        "40,40,40",
        "-o",
        s(&big),
        "--brick",
        "128",
        "--progress",
        "never",
    ]);
    let e = render_err(&[s(&big), "-o", o, "--cache", "4", "--backend", "cpu"]);
    assert!(e.contains("--cache") && e.contains("holds no brick"), "{e}");
    assert!(!out.exists(), "no partial frame");
    // --backend cuda without a GPU fails clearly (CI has none)
    if std::env::var_os("VOLT_EXPECT_GPU").is_none() {
        let e = render_err(&[s(&v), "-o", o, "--backend", "cuda"]);
        assert!(e.to_lowercase().contains("cuda"), "{e}");
        // auto falls back to the CPU with one warning
        let r = render_ok(&[
            s(&v),
            "-o",
            o,
            "--backend",
            "auto",
            "--size",
            "16x16",
            "--force",
        ]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(err.matches("warning").count(), 1, "{err}");
        // so does `trade --backend cuda` (the GPU columns), before rendering anything
        let t = dir.path().join("trade");
        let e = render_err(&["trade", s(&v), "--out", s(&t), "--backend", "cuda"]);
        assert!(e.to_lowercase().contains("cuda"), "{e}");
        assert!(!t.join("trade.json").exists(), "no report without a GPU");
    }
}

#[test]
fn camera_that_sees_nothing_renders_the_background_and_warns() {
    let dir = tempfile::tempdir().unwrap();
    let v = small_spheres(dir.path(), "s.volt", &[]);
    let sc = dir.path().join("away.json");
    std::fs::write(
        &sc,
        r#"{"image": {"width": 24, "height": 16, "background": [0.2, 0.4, 0.6, 1]},
            "camera": {"position": [32, 24, 500], "look_at": [32, 24, 900], "up": [0, 1, 0]}}"#,
    )
    .unwrap();
    let out = dir.path().join("away.png");
    let r = render_ok(&[s(&v), "-o", s(&out), "--scene", s(&sc), "--backend", "cpu"]);
    assert!(String::from_utf8_lossy(&r.stderr).contains("sees no part"));
    let (_, _, px) = png_rgba(&out);
    for p in px.chunks(4) {
        assert_eq!(p, [51, 102, 153, 255]);
    }
}

/// Golden images of shared-data volumes on the CPU backend; `UPDATE_GOLDEN=1` rewrites them.
#[test]
fn golden_images_of_shared_volumes() {
    let dir = tempfile::tempdir().unwrap();
    let gold = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden");
    let update = std::env::var_os("UPDATE_GOLDEN").is_some();
    let cases: &[(&str, &[&str], &[&str])] = &[
        (
            "nucleon",
            &["scivis/nucleon/nucleon_41x41x41_uint8.raw"],
            &["--dims", "41,41,41", "--dtype", "u8"],
        ),
        (
            "bucky",
            &["scivis/bucky/Bucky.raw"],
            &["--dims", "32,32,32", "--dtype", "u8"],
        ),
        ("headmr", &["vtk_headmr/HeadMRVolume.mhd"], &[]),
        (
            "mitgcm",
            &["mitgcm_global_ocean/lev_t.bin"],
            &[
                "--dims",
                "90,40,15",
                "--dtype",
                "f32",
                "--endian",
                "big",
                "--missing",
                "0",
                "--header-bytes",
                "0",
                "--allow-trailing-bytes",
            ],
        ),
    ];
    let mut failures = Vec::new();
    for (name, input, extra) in cases {
        let v = dir.path().join(format!("{name}.volt"));
        let mut a = vec![
            "ingest",
            input[0],
            "-o",
            s(&v),
            "--brick",
            "16",
            "--progress",
            "never",
        ];
        let inp = data(input[0]);
        a[1] = s(&inp);
        a.extend_from_slice(extra);
        brick_ok(&a);
        let out = dir.path().join(format!("{name}.png"));
        let mut r = vec![
            s(&v),
            "-o",
            s(&out),
            "--size",
            "96x96",
            "--backend",
            "cpu",
            "--progress",
            "never",
        ];
        if *name == "mitgcm" {
            r.extend_from_slice(&["--colormap", "thermal", "--opacity", "-2:0,0:0.05,30:0.3"]);
        }
        render_ok(&r);
        let g = gold.join(format!("{name}.png"));
        if update {
            std::fs::create_dir_all(&gold).unwrap();
            std::fs::copy(&out, &g).unwrap();
            continue;
        }
        assert!(
            g.exists(),
            "golden {} missing: run with UPDATE_GOLDEN=1",
            g.display()
        );
        let (a, b) = (png_rgba(&out).2, png_rgba(&g).2);
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| x.abs_diff(*y))
            .max()
            .unwrap_or(255);
        if a.len() != b.len() || worst > 2 {
            let actual = gold.join(format!("{name}-actual.png"));
            std::fs::copy(&out, &actual).unwrap();
            failures.push(format!(
                "{name}: max channel difference {worst} > 2 (wrote {})",
                actual.display()
            ));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// A size within the limits that the host cannot hold fails with a message saying how much
/// memory it needs (exit 1, no abort). The address space is capped (`ulimit -v`, 8 GiB) so
/// that the 64 GiB image cannot fit on any host.
#[test]
fn an_image_too_large_for_memory_is_an_error_not_an_abort() {
    let dir = tempfile::tempdir().unwrap();
    let v = small_spheres(dir.path(), "s.volt", &[]);
    let out = dir.path().join("big.png");
    let o = Command::new("sh")
        .arg("-c")
        .arg("ulimit -v 8388608 && exec \"$0\" \"$@\"")
        .arg(bin("volt-render"))
        .args([
            s(&v),
            "-o",
            s(&out),
            "--backend",
            "cpu",
            "--size",
            "65536x65536",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("65536x65536") && e.contains("80.0 GiB") && !e.contains("panicked"),
        "{e}"
    );
    assert!(!out.exists());
}

/// A step too fine to finish is refused, named as the flag or the scene field it came from;
/// so are other quality flags (`--cache 0` is not "<scene>: quality.cache_mib").
#[test]
fn tiny_steps_and_bad_quality_flags_are_named_as_given() {
    let dir = tempfile::tempdir().unwrap();
    let v = small_spheres(dir.path(), "s.volt", &[]);
    let out = dir.path().join("o.png");
    let o = s(&out);
    let e = render_err(&[s(&v), "-o", o, "--backend", "cpu", "--step", "1e-9"]);
    assert!(
        e.contains("--step 0.000000001") && e.contains("at least 1/1024") && !e.contains("<scene>"),
        "{e}"
    );
    let sc = dir.path().join("fine.json");
    std::fs::write(&sc, "{\"quality\": {\n  \"step\": 1e-9}}").unwrap();
    let e = render_err(&[s(&v), "-o", o, "--backend", "cpu", "--scene", s(&sc)]);
    assert!(
        e.contains("fine.json:2:3: quality.step") && e.contains("1/1024"),
        "{e}"
    );
    let e = render_err(&[s(&v), "-o", o, "--backend", "cpu", "--cache", "0"]);
    assert!(
        e.contains("--cache 0: must be at least 1") && !e.contains("quality."),
        "{e}"
    );
    let e = render_err(&[s(&v), "-o", o, "--backend", "cpu", "--pixel-error=-1"]);
    assert!(e.contains("--pixel-error -1: must be positive"), "{e}");
    let e = render_err(&[
        "trade",
        s(&v),
        "--out",
        s(&dir.path().join("t")),
        "--knob",
        "step=1e-9",
    ]);
    assert!(e.contains("step") && e.contains("1/1024"), "{e}");
    assert!(!out.exists());
}

/// An output whose name says another format is refused: PNG (and .npy) is what is written.
#[test]
fn outputs_must_be_named_for_what_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let v = small_spheres(dir.path(), "s.volt", &[]);
    for name in ["a.jpg", "a", "f_%02d.tif"] {
        let out = dir.path().join(name);
        let e = render_err(&[s(&v), "-o", s(&out), "--backend", "cpu", "--size", "8x8"]);
        assert!(
            e.contains(name.trim_end_matches("%02d.tif")) && e.contains("PNG"),
            "{e}"
        );
        assert!(!out.exists(), "{name}");
    }
    let npy = dir.path().join("f.pfm");
    let e = render_err(&[
        s(&v),
        "-o",
        s(&dir.path().join("a.png")),
        "--float-output",
        s(&npy),
        "--backend",
        "cpu",
        "--size",
        "8x8",
    ]);
    assert!(e.contains("f.pfm") && e.contains(".npy"), "{e}");
    // any case is fine
    render_ok(&[
        s(&v),
        "-o",
        s(&dir.path().join("A.PNG")),
        "--float-output",
        s(&dir.path().join("A.Npy")),
        "--backend",
        "cpu",
        "--size",
        "8x8",
        "--progress",
        "never",
    ]);
}

/// `selftest --require-gpu` without a GPU fails with an error on stderr; without the flag
/// the skip says that nothing was tested.
#[test]
fn selftest_without_a_gpu() {
    if std::env::var_os("VOLT_EXPECT_GPU").is_some() {
        return; // a GPU host runs the self-test for real (tests/… of the CUDA backend)
    }
    let dir = tempfile::tempdir().unwrap();
    let st = dir.path().join("st");
    let o = render(&["selftest", "--require-gpu", "--dir", s(&st)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("selftest: error: no GPU usable") && err.contains("--require-gpu"),
        "{err}"
    );
    let o = render(&["selftest", "--dir", s(&st)]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(0), "{out}");
    assert!(
        out.contains("skipped") && out.contains("nothing was tested"),
        "{out}"
    );
}

/// `--resume` keeps only whole frames of this run's size (and float output), and refuses to
/// mix in frames of other settings when the earlier run's provenance says so.
#[test]
fn resume_trusts_only_whole_frames_of_the_same_run() {
    let dir = tempfile::tempdir().unwrap();
    let v = small_spheres(dir.path(), "s.volt", &[]);
    let pat = dir.path().join("r/f_%02d.png");
    let npy = dir.path().join("r/f_%02d.npy");
    let f = |i: usize, ext: &str| dir.path().join(format!("r/f_{i:02}.{ext}"));
    let run = |size: &str, orbit: &str, extra: &[&str]| {
        let mut a = vec![s(&v), "-o", s(&pat), "--orbit", orbit, "--size", size];
        a.extend_from_slice(&["--backend", "cpu", "--progress", "never"]);
        a.extend_from_slice(extra);
        render(&a)
    };
    let o = run("24x16", "3", &["--float-output", s(&npy)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let good = std::fs::read(f(0, "png")).unwrap();
    // a truncated PNG, garbage, and a missing float image are rendered again
    std::fs::write(f(0, "png"), &good[..100]).unwrap();
    std::fs::write(f(1, "png"), b"not a png").unwrap();
    std::fs::remove_file(f(2, "npy")).unwrap();
    let o = run("24x16", "3", &["--float-output", s(&npy), "--resume"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && e.contains("3 of 3 frames written"),
        "{e}"
    );
    assert_eq!(std::fs::read(f(0, "png")).unwrap(), good);
    assert_eq!(png_rgba(&f(1, "png")).0, 24);
    assert!(f(2, "npy").exists());
    // another size: refused, naming the setting, and nothing is replaced
    let o = run("32x16", "3", &["--float-output", s(&npy), "--resume"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("--resume") && e.contains("size: [24,16] then, [32,16] now"),
        "{e}"
    );
    assert_eq!(std::fs::read(f(0, "png")).unwrap(), good);
    // another camera path: refused too
    let o = run("24x16", "3:60", &["--float-output", s(&npy), "--resume"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("scene_content") && e.contains("elevation_deg"),
        "{e}"
    );
    // without the sidecar, a frame of another size is still not taken as done
    std::fs::remove_file(dir.path().join("r/f.provenance-0of1.json")).unwrap();
    let o = run("32x16", "3", &["--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(png_rgba(&f(0, "png")).0, 32);
}

/// Error chains say each cause once: a missing scene or preset file, a bad preset.
#[test]
fn errors_say_each_cause_once() {
    let dir = tempfile::tempdir().unwrap();
    let v = small_spheres(dir.path(), "s.volt", &[]);
    let o = dir.path().join("o.png");
    let os = "No such file or directory";
    let once = |e: &str, needle: &str| {
        assert_eq!(e.matches(needle).count(), 1, "{needle:?} once in: {e}");
    };
    let absent = dir.path().join("absent.json");
    let e = render_err(&[
        s(&v),
        "-o",
        s(&o),
        "--backend",
        "cpu",
        "--scene",
        s(&absent),
    ]);
    once(&e, os);
    once(&e, "absent.json");
    let e = render_err(&[s(&v), "-o", s(&o), "--backend", "cpu", "--tf", s(&absent)]);
    once(&e, os);
    once(&e, "cannot read preset file");
    once(&e, "absent.json");
    let sc = dir.path().join("p.json");
    std::fs::write(&sc, r#"{"transfer_function":{"preset":"nope.json"}}"#).unwrap();
    let e = render_err(&[s(&v), "-o", s(&o), "--backend", "cpu", "--scene", s(&sc)]);
    once(&e, os);
    once(&e, "cannot read preset file");
    once(&e, "nope.json");
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, r#"[{"Name": "x"}]"#).unwrap();
    std::fs::write(&sc, r#"{"transfer_function":{"preset":"bad.json"}}"#).unwrap();
    let e = render_err(&[s(&v), "-o", s(&o), "--backend", "cpu", "--scene", s(&sc)]);
    once(&e, "RGBPoints");
}

/// A volume whose voxels are far longer along one axis (NetCDF degrees against metres) warns
/// and names the flags that fix it; the flags change the picture and their bad values are named.
#[test]
fn anisotropic_voxels_warn_and_the_geometry_flags_fix_them() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("s.raw");
    brick_ok(&[
        "synth",
        "spheres",
        "--dims",
        "32,24,20",
        "--raw",
        "-o",
        s(&raw),
        "--progress",
        "never",
    ]);
    let v = dir.path().join("needle.volt");
    brick_ok(&[
        "ingest",
        s(&raw),
        "--dims",
        "32,24,20",
        "--dtype",
        "f32",
        "--spacing",
        "1,1,40",
        "--brick",
        "16",
        "-o",
        s(&v),
        "--progress",
        "never",
    ]);
    let png = |name: &str| dir.path().join(name);
    let base = ["--backend", "cpu", "--size", "48x32"];
    let run = |out: &Path, extra: &[&str]| {
        let mut a = vec![s(&v), "-o", s(out)];
        a.extend_from_slice(&base);
        a.extend_from_slice(extra);
        String::from_utf8_lossy(&render_ok(&a).stderr).into_owned()
    };
    let e = run(&png("plain.png"), &[]);
    assert!(
        e.contains("warning") && e.contains("40× longer along z than along x"),
        "{e}"
    );
    assert!(
        e.contains("--spacing 1,1,1") && e.contains("--exaggeration"),
        "{e}"
    );
    // Cubes: no warning, and another picture.
    let e = run(&png("cubes.png"), &["--spacing", "1,1,1"]);
    assert!(!e.contains("longer along"), "{e}");
    // Geometry chosen on the command line is the user's: no warning.
    let e = run(&png("flat.png"), &["--exaggeration", "0.05"]);
    assert!(!e.contains("longer along"), "{e}");
    let (_, _, plain) = png_rgba(&png("plain.png"));
    let (_, _, cubes) = png_rgba(&png("cubes.png"));
    let (_, _, flat) = png_rgba(&png("flat.png"));
    assert_ne!(plain, cubes);
    assert_ne!(cubes, flat);
    // Bad values are named as given; nothing is written.
    let bad = png("bad.png");
    for (flag, val, says) in [
        (
            "--spacing",
            "1,1",
            "--spacing must be three positive numbers X,Y,Z, got \"1,1\"",
        ),
        ("--spacing", "1,0,1", "got \"1,0,1\""),
        (
            "--spacing",
            "1,x,1",
            "--spacing must be X,Y,Z, got \"1,x,1\"",
        ),
        (
            "--exaggeration",
            "-2",
            "--exaggeration must be a positive number, got -2",
        ),
        ("--exaggeration", "inf", "got inf"),
    ] {
        let mut a = vec![s(&v), "-o", s(&bad), flag, val];
        a.extend_from_slice(&base);
        let e = render_err(&a);
        assert!(e.contains(says), "{flag} {val}: {e}");
    }
    assert!(!bad.exists());
}
