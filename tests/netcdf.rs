//! NetCDF input end to end: the real files in ../shared/data ingested by the `volt-brick`
//! binary, extracted again, and compared voxel by voxel with what an independent reader
//! (Python's netCDF4 with numpy) makes of them; missing counts against the data README; the
//! axis metadata; `--mask`; and bad input.
//!
//! Needs `python3` with `netCDF4` and `numpy` (`pip install netCDF4 numpy`): the tests fail,
//! saying so, when they are missing.

use std::path::Path;
use std::process::Command;

use crate::util::*;

/// The independent reader: reads `var` of `file` with netCDF4-python (mask and scale on),
/// indexes it with `sel`, applies `expr` (numpy, on `a`) and writes it as little-endian f32,
/// masked values as NaN. Returns the values.
const READER: &str = r#"
import sys, warnings
warnings.simplefilter("ignore")
import numpy as np, netCDF4
path, var, sel, expr, out = sys.argv[1:6]
ds = netCDF4.Dataset(path)
v = ds[var]
a = v[eval(sel, {"np": np})]
a = np.ma.filled(np.ma.asarray(a).astype(np.float64), np.nan)
a = eval(expr, {"np": np, "a": a})
np.ascontiguousarray(a, dtype="<f4").tofile(out)
"#;

/// Fails with an explanation when python3, netCDF4 or numpy is missing.
fn require_python() {
    let o = Command::new("python3")
        .args(["-c", "import netCDF4, numpy"])
        .output();
    match o {
        Ok(o) if o.status.success() => {}
        Ok(o) => panic!(
            "the NetCDF tests compare with Python's netCDF4 and numpy, which are not importable \
             ({}): install them with `pip install netCDF4 numpy`",
            String::from_utf8_lossy(&o.stderr).trim()
        ),
        Err(e) => panic!(
            "the NetCDF tests need python3 with netCDF4 and numpy ({e}): install python3, then \
             `pip install netCDF4 numpy`"
        ),
    }
}

fn python_read(dir: &Path, file: &Path, var: &str, sel: &str, expr: &str) -> Vec<f32> {
    require_python();
    let out = dir.join(format!("{var}.py.f32"));
    let o = Command::new("python3")
        .args(["-c", READER, s(file), var, sel, expr, s(&out)])
        .output()
        .expect("run python3");
    assert!(
        o.status.success(),
        "netCDF4-python failed on {}: {}",
        file.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    read_f32(&out)
}

/// Ingests with `flags`, verifies, extracts level 0.
fn ingest_extract(
    dir: &Path,
    file: &Path,
    flags: &[&str],
    name: &str,
) -> (Vec<f32>, serde_json::Value) {
    let out = dir.join(format!("{name}.volt"));
    let mut args = vec!["ingest", s(file), "-o", s(&out), "--progress", "never"];
    args.extend_from_slice(flags);
    brick_ok(&args);
    brick_ok(&["verify", s(&out)]);
    let raw = dir.join(format!("{name}.l0"));
    brick_ok(&["extract", s(&out), "--level", "0", "-o", s(&raw)]);
    (read_f32(&raw), info(&out))
}

/// Same values, NaN in the same places.
fn assert_same(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: voxel count");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g.is_nan() && w.is_nan()) || g.to_bits() == w.to_bits(),
            "{what}: voxel {i}: volt-brick {g}, netCDF4-python {w}"
        );
    }
}

/// The metadata block of a .volt file.
fn meta(p: &Path) -> volt_format::Metadata {
    let m = volt_format::MappedFile::open(p).unwrap();
    volt_format::VoltIndex::parse(m.bytes()).unwrap().meta
}

struct Case {
    file: &'static str,
    var: &'static str,
    flags: &'static [&'static str],
    /// netCDF4-python index of the selected 3-D block.
    sel: &'static str,
    /// How the volume's order follows from the file's: the orientation we expect, written
    /// out by hand (flips of positive-down depth, pressure and north-first latitude; the
    /// longitude roll), not computed by our code.
    expr: &'static str,
    dims: [u64; 3],
    /// Missing voxels, from the data README (None: not listed there).
    missing: Option<u64>,
}

const CASES: &[Case] = &[
    Case {
        file: "nc_foam_ocean/foam.ocean.nc",
        var: "V",
        flags: &[],
        sel: "0",
        // lev is -5300 … -10 (deepest first, heights): already up-is-up.
        expr: "a",
        dims: [128, 128, 24],
        missing: Some(200_564),
    },
    Case {
        file: "nc_atlantic_profiles/atlantic_profiles.nc",
        var: "theta",
        flags: &["--var", "theta", "--codec", "zstd"],
        sel: "...",
        // depth positive down, top first: flipped; lon 0.5, 325.5 … 355.5: rolled by one.
        expr: "a[::-1][:, :, np.r_[1:8, 0]]",
        dims: [8, 6, 40],
        missing: Some(33),
    },
    Case {
        file: "nc_atlantic_profiles/atlantic_profiles.nc",
        var: "salinity",
        flags: &["--var", "salinity", "--brick", "16"],
        sel: "...",
        expr: "a[::-1][:, :, np.r_[1:8, 0]]",
        dims: [8, 6, 40],
        missing: None,
    },
    Case {
        file: "nc_woa_basin_mask/basin_mask.nc",
        var: "basin",
        flags: &["--brick", "32"],
        sel: "...",
        // Z has no positive attribute: file order, with a note.
        expr: "a",
        dims: [360, 180, 33],
        missing: Some(983_204),
    },
    Case {
        file: "nc_woa_basin_mask/basin_mask.nc",
        var: "basin",
        flags: &["--positive", "down", "--memory", "64M"],
        sel: "...",
        expr: "a[::-1]",
        dims: [360, 180, 33],
        missing: Some(983_204),
    },
    Case {
        file: "nc_eraint_uvz/eraint_uvz.nc",
        var: "z",
        flags: &["--var", "z", "--time", "0", "--brick", "16"],
        sel: "0",
        // level 200, 500, 850 hPa: flipped (850 at z 0); latitude north first: flipped.
        expr: "a[::-1, ::-1, :]",
        dims: [480, 241, 3],
        missing: Some(0),
    },
    Case {
        file: "nc_eraint_uvz/eraint_uvz.nc",
        var: "u",
        flags: &["--var", "u", "--time", "1", "--brick", "16"],
        sel: "1",
        expr: "a[::-1, ::-1, :]",
        dims: [480, 241, 3],
        missing: Some(0),
    },
    Case {
        file: "nc_eraint_uvz/eraint_uvz.nc",
        var: "v",
        flags: &["--var", "v", "--select", "month=1", "--brick", "16"],
        sel: "1",
        expr: "a[::-1, ::-1, :]",
        dims: [480, 241, 3],
        missing: Some(0),
    },
    Case {
        file: "nc_um_hybrid_height/hybrid_height.nc",
        var: "air_potential_temperature",
        flags: &["--brick", "32"],
        sel: "...",
        expr: "a",
        dims: [100, 100, 15],
        missing: Some(0),
    },
];

#[test]
fn netcdf_files_match_netcdf4_python_after_a_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    for (k, c) in CASES.iter().enumerate() {
        let file = data(c.file);
        let what = format!("{} {} {:?}", c.file, c.var, c.flags);
        let want = python_read(dir.path(), &file, c.var, c.sel, c.expr);
        let (got, inf) = ingest_extract(dir.path(), &file, c.flags, &format!("c{k}"));
        assert_eq!(inf["dims"], serde_json::json!(c.dims), "{what}");
        assert_eq!(inf["provenance"]["source_format"], "netcdf", "{what}");
        assert_same(&got, &want, &what);
        let total = c.dims.iter().product::<u64>();
        let missing = total - inf["valid_voxels"].as_u64().unwrap();
        let py_missing = want.iter().filter(|v| v.is_nan()).count() as u64;
        assert_eq!(missing, py_missing, "{what}: missing voxels");
        if let Some(m) = c.missing {
            assert_eq!(missing, m, "{what}: missing voxels (data README)");
        }
    }
}

#[test]
fn netcdf_spacing_origin_and_axis_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let foam = dir.path().join("foam.volt");
    let o = brick_ok(&[
        "ingest",
        s(&data("nc_foam_ocean/foam.ocean.nc")),
        "-o",
        s(&foam),
        "--progress",
        "never",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("note:"), "{err}");
    let i = info(&foam);
    // Uniform lon/lat: spacing in degrees, origin at the corner of the first cell; lev: mean
    // step of the non-uniform levels.
    assert_eq!(i["spacing"], serde_json::json!([2.8125, 1.40625, 230.0]));
    assert_eq!(i["origin"], serde_json::json!([0.0, -90.0, -5415.0]));
    assert_eq!(
        i["provenance"]["options"]["netcdf"]["var"],
        serde_json::Value::Null
    );
    // The text summary says which variable and which time step the volume is.
    let text = String::from_utf8(brick_ok(&["info", s(&foam)]).stdout).unwrap();
    assert!(
        text.contains("variable    V (Meridional current component, m/s)")
            && text.contains("selected    time = 0 of 1 (359670.0 days since 0000-01-01"),
        "{text}"
    );
    let m = meta(&foam);
    let a = m.axes.expect(
        "metadata.axes is empty: ingest must record the source's axes (VolumeSource::axes) in \
         Metadata::axes",
    );
    assert_eq!(a["source"], "netcdf");
    assert_eq!(a["file_format"], "NetCDF-3 classic");
    assert_eq!(a["variable"]["name"], "V");
    assert_eq!(a["variable"]["units"], "m/s");
    assert_eq!(a["variable"]["long_name"], "Meridional current component");
    assert_eq!(
        a["variable"]["cf"]["missing_value"],
        serde_json::json!([1e35f32 as f64])
    );
    assert_eq!(a["x"]["dim"], "lon");
    assert_eq!(a["x"]["units"], "degrees_east");
    assert_eq!(a["x"]["uniform"], true);
    assert_eq!(a["y"]["long_name"], "latitude");
    assert_eq!(a["z"]["dim"], "lev");
    assert_eq!(a["z"]["long_name"], "ocean depth");
    assert_eq!(a["z"]["uniform"], false);
    assert_eq!(a["z"]["flipped"], false);
    assert_eq!(a["z"]["stored"], "bottom-first");
    assert_eq!(a["z"]["values"].as_array().unwrap().len(), 24);
    assert_eq!(a["z"]["values"][10], -1307.5);
    assert_eq!(a["selected"][0]["dim"], "time");
    assert!(a["renderer"].as_str().unwrap().contains("index space"));

    // Atlantic: depth flipped, longitudes rolled past 360.
    let atl = dir.path().join("atl.volt");
    brick_ok(&[
        "ingest",
        s(&data("nc_atlantic_profiles/atlantic_profiles.nc")),
        "--var",
        "theta",
        "-o",
        s(&atl),
        "--progress",
        "never",
    ]);
    let m = meta(&atl);
    assert_eq!(m.origin[0], 323.0);
    assert_eq!(m.spacing[0], 5.0);
    let a = m.axes.expect("metadata.axes");
    assert_eq!(a["file_format"], "NetCDF-4 (HDF5)");
    assert_eq!(a["z"]["flipped"], true);
    assert_eq!(a["z"]["positive"], "down");
    assert_eq!(a["z"]["values"][0], 4478.0);
    assert_eq!(a["x"]["last"], 360.5);
    assert_eq!(a["variable"]["units"], "K");

    // WOA: no positive attribute, a note says what was assumed.
    let woa = dir.path().join("woa.volt");
    let o = brick_ok(&[
        "ingest",
        s(&data("nc_woa_basin_mask/basin_mask.nc")),
        "-o",
        s(&woa),
        "--progress",
        "never",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("note:") && err.contains("--positive down"),
        "{err}"
    );
    let a = meta(&woa).axes.expect("metadata.axes");
    assert_eq!(
        a["variable"]["cf"]["missing_value"],
        serde_json::json!([-100.0])
    );
    assert!(a["z"]["positive_from"]
        .as_str()
        .unwrap()
        .starts_with("assumed"));
}

#[test]
fn mitgcm_land_mask_file() {
    require_python();
    let dir = tempfile::tempdir().unwrap();
    let lev = data("mitgcm_global_ocean/lev_t.bin");
    let bathy = data("mitgcm_global_ocean/bathymetry.bin");
    // numpy as the independent reader: land (bathymetry == 0) is NaN in every layer.
    let want = dir.path().join("want.f32");
    let py = format!(
        "import numpy as np\n\
         t = np.fromfile({lev:?}, '>f4').reshape(12 * 15, 40, 90)\n\
         b = np.fromfile({bathy:?}, '>f4').reshape(40, 90)\n\
         t = np.where(b[None] == 0, np.nan, t)\n\
         t.astype('<f4').tofile({want:?})\n",
        lev = s(&lev),
        bathy = s(&bathy),
        want = s(&want),
    );
    let o = Command::new("python3").args(["-c", &py]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want = read_f32(&want);
    let common = [
        "--dtype",
        "f32",
        "--endian",
        "big",
        "--mask",
        s(&bathy),
        "--mask-dims",
        "90,40",
        "--mask-dtype",
        "f32",
        "--mask-endian",
        "big",
        "--brick",
        "32",
    ];
    // First month (the file holds 12).
    let mut f = vec!["--dims", "90,40,15", "--allow-trailing-bytes"];
    f.extend_from_slice(&common);
    let (got, inf) = ingest_extract(dir.path(), &lev, &f, "month1");
    assert_same(&got, &want[..90 * 40 * 15], "lev_t month 1 with mask");
    // README: 1,285 of 3,600 cells are land.
    assert_eq!(
        inf["valid_voxels"].as_u64().unwrap(),
        90 * 40 * 15 - 1285 * 15
    );
    assert_eq!(inf["provenance"]["options"]["mask"]["dims"], "90,40");
    // Month 4 by --time: the file is 12 whole volumes one after another.
    let mut f = vec!["--dims", "90,40,15", "--time", "3"];
    f.extend_from_slice(&common);
    let (got, inf) = ingest_extract(dir.path(), &lev, &f, "month4");
    let vol = 90 * 40 * 15;
    assert_same(&got, &want[3 * vol..4 * vol], "lev_t month 4 by --time 3");
    assert_eq!(inf["provenance"]["options"]["time"], 3);
    // Without --time the size error says what the file is and which flag picks a month; past
    // the last month, or with a header that leaves no whole months, the error says so.
    let x = dir.path().join("x.volt");
    let one = |extra: &[&str]| {
        let mut a = vec![
            "ingest",
            s(&lev),
            "-o",
            s(&x),
            "--dims",
            "90,40,15",
            "--dtype",
            "f32",
            "--progress",
            "never",
        ];
        a.extend_from_slice(extra);
        brick_err(&a)
    };
    let e = one(&[]);
    assert!(
        e.contains("expected 216000 bytes")
            && e.contains("found 2592000 bytes")
            && e.contains("12 such volumes")
            && e.contains("--time 0..11"),
        "{e}"
    );
    let e = one(&["--time", "12"]);
    assert!(
        e.contains("--time 12: the file holds 12 volumes of 90x40x15 f32"),
        "{e}"
    );
    let e = one(&["--time", "0", "--header-bytes", "4"]);
    assert!(
        e.contains("2591996 bytes after the 4-byte header are not a multiple of the 216000"),
        "{e}"
    );
    assert!(!x.exists());
    // All 12 months stacked along z, the same 2-D mask on every layer.
    let mut f = vec!["--dims", "90,40,180"];
    f.extend_from_slice(&common);
    let (got, inf) = ingest_extract(dir.path(), &lev, &f, "all");
    assert_same(&got, &want, "lev_t 12 months with mask");
    assert_eq!(inf["valid_voxels"].as_u64().unwrap(), (3600 - 1285) * 180);
    // A 3-D mask of the wrong depth, and a raw mask without its description.
    let e = brick_err(&[
        "ingest",
        s(&lev),
        "-o",
        s(&dir.path().join("x.volt")),
        "--dims",
        "90,40,180",
        "--dtype",
        "f32",
        "--mask",
        s(&bathy),
        "--mask-dims",
        "90,20,2",
        "--mask-dtype",
        "f32",
        "--progress",
        "never",
    ]);
    assert!(
        e.contains("mask is 90×20×2") && e.contains("90×40×180"),
        "{e}"
    );
    let e = brick_err(&[
        "ingest",
        s(&lev),
        "-o",
        s(&dir.path().join("x.volt")),
        "--dims",
        "90,40,180",
        "--dtype",
        "f32",
        "--mask",
        s(&bathy),
    ]);
    assert!(
        e.contains("--mask-dims") && e.contains("--mask-dtype"),
        "{e}"
    );
    assert!(!dir.path().join("x.volt").exists());
}

/// Writes a small NetCDF-4 file with a char and a string variable, with netCDF4-python.
fn text_variables_file(dir: &Path) -> std::path::PathBuf {
    require_python();
    let p = dir.join("text.nc");
    let py = format!(
        "import netCDF4, numpy as np\n\
         ds = netCDF4.Dataset({p:?}, 'w')\n\
         ds.createDimension('y', 2); ds.createDimension('x', 3)\n\
         c = ds.createVariable('label', 'S1', ('y', 'x')); c[:] = np.array([[b'a'] * 3] * 2)\n\
         s = ds.createVariable('name', str, ('y', 'x')); s[0, 0] = 'hello'\n\
         ds.close()\n",
        p = s(&p)
    );
    let o = Command::new("python3").args(["-c", &py]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    p
}

#[test]
fn netcdf_bad_input_is_refused_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.volt");
    let ingest = |file: &Path, extra: &[&str]| {
        let mut a = vec!["ingest", s(file), "-o", s(&out), "--progress", "never"];
        a.extend_from_slice(extra);
        let e = brick_err(&a);
        assert!(!out.exists(), "output left behind after: {e}");
        e
    };
    let foam = data("nc_foam_ocean/foam.ocean.nc");
    // A missing variable: the message lists those that exist.
    let e = ingest(&foam, &["--var", "U"]);
    assert!(
        e.contains("no variable \"U\"")
            && e.contains("V(time, lev, lat, lon) float")
            && e.contains("lev(lev) float"),
        "{e}"
    );
    // Wrong rank: a 1-D coordinate variable.
    let e = ingest(&foam, &["--var", "lon"]);
    assert!(
        e.contains("1 dimension") && e.contains("2 or 3 spatial"),
        "{e}"
    );
    // Several data variables and no --var.
    let e = ingest(&data("nc_eraint_uvz/eraint_uvz.nc"), &[]);
    assert!(e.contains("z, u, v") && e.contains("--var"), "{e}");
    // A time dimension that needs an index, and one out of range.
    let era = data("nc_eraint_uvz/eraint_uvz.nc");
    let e = ingest(&era, &["--var", "u"]);
    assert!(e.contains("month") && e.contains("--time"), "{e}");
    let e = ingest(&era, &["--var", "u", "--time", "7"]);
    assert!(e.contains("--time 7") && e.contains("out of range"), "{e}");
    let e = ingest(&era, &["--var", "u", "--select", "month"]);
    assert!(e.contains("DIM=INDEX"), "{e}");
    // Raw flags on NetCDF, NetCDF flags on raw.
    let e = ingest(&foam, &["--dims", "1,2,3"]);
    assert!(e.contains("--dims") && e.contains("NetCDF"), "{e}");
    let e = ingest(
        &data("scivis/bucky/Bucky.raw"),
        &["--dims", "32,32,32", "--dtype", "u8", "--var", "x"],
    );
    assert!(e.contains("--var applies only to NetCDF"), "{e}");
    // --time picks a step of a 4-D NRRD or MetaImage (tests/brick.rs), not of a 3-D one, nor
    // of a VTK file.
    for f in [
        "pynrrd_ball/BallBinary30x30x30.nrrd",
        "vtk_headmr/HeadMRVolume.mhd",
    ] {
        let e = ingest(&data(f), &["--time", "0"]);
        assert!(
            e.contains("--time needs a fourth axis") && e.contains("3-D"),
            "{f}: {e}"
        );
    }
    let e = ingest(&data("vtk_ironprot/ironProt.vtk"), &["--time", "0"]);
    assert!(e.contains("not to VTK"), "{e}");
    // Unsupported types.
    let text = text_variables_file(dir.path());
    for (var, ty) in [("label", "char"), ("name", "string")] {
        let e = ingest(&text, &["--var", var]);
        assert!(e.contains("unsupported type") && e.contains(ty), "{e}");
    }
    // Corrupt files: truncated copies (classic, and NetCDF-4/HDF5), garbage.
    for (rel, cut) in [
        ("nc_foam_ocean/foam.ocean.nc", 800_000usize),
        ("nc_foam_ocean/foam.ocean.nc", 300),
        ("nc_woa_basin_mask/basin_mask.nc", 50_000),
        ("nc_atlantic_profiles/atlantic_profiles.nc", 20_000),
    ] {
        let b = std::fs::read(data(rel)).unwrap();
        let p = dir.path().join(format!("cut{cut}.nc"));
        std::fs::write(&p, &b[..cut]).unwrap();
        let var: &[&str] = if rel.contains("atlantic") {
            &["--var", "theta"]
        } else {
            &[]
        };
        let e = ingest(&p, var);
        assert!(
            e.contains("cut") && (e.contains("truncated") || e.contains("corrupt")),
            "{rel} cut at {cut}: {e}"
        );
    }
    let junk = dir.path().join("junk.nc");
    std::fs::write(&junk, vec![7u8; 4096]).unwrap();
    let e = ingest(&junk, &[]);
    assert!(e.contains("cannot be opened as NetCDF"), "{e}");
}

/// Plain HDF5 files (h5py, no NetCDF conventions: dimensions without names or coordinates)
/// are read through libnetcdf, with variables in groups named by path.
#[test]
fn plain_hdf5_files_and_groups() {
    require_python();
    let dir = tempfile::tempdir().unwrap();
    let h5 = dir.path().join("plain.h5");
    let root = dir.path().join("root.f32");
    let deep = dir.path().join("deep.f32");
    let py = format!(
        "import h5py, numpy as np\n\
         a = (np.arange(4 * 5 * 6, dtype='<f4') * 0.25 - 3).reshape(4, 5, 6)\n\
         a[1, 2, 3] = np.nan\n\
         b = (np.arange(3 * 7 * 9) % 251).astype('<u2').reshape(3, 7, 9)\n\
         with h5py.File({h5:?}, 'w') as f:\n\
         \x20   f.create_dataset('density', data=a)\n\
         \x20   f.create_dataset('run1/fields/count', data=b)\n\
         \x20   f.create_dataset('label', data=np.arange(3))\n\
         a.tofile({root:?})\n\
         b.astype('<f4').tofile({deep:?})\n",
        h5 = s(&h5),
        root = s(&root),
        deep = s(&deep),
    );
    let o = Command::new("python3").args(["-c", &py]).output().unwrap();
    assert!(
        o.status.success(),
        "h5py (pip install h5py; scripts/setup.sh --tests installs it): {}",
        String::from_utf8_lossy(&o.stderr)
    );
    // The root group's one data variable is the default, whatever the groups hold.
    let out = dir.path().join("x.volt");
    brick_ok(&["ingest", s(&h5), "-o", s(&out), "--progress", "never"]);
    assert_eq!(info(&out)["dims"], serde_json::json!([6, 5, 4]));
    std::fs::remove_file(&out).unwrap();
    let e = brick_err(&["ingest", s(&h5), "-o", s(&out), "--var", "nope"]);
    assert!(
        e.contains("density(phony_dim_") && e.contains("run1/fields/count(phony_dim_"),
        "{e}"
    );
    assert!(!out.exists());
    let (got, inf) = ingest_extract(dir.path(), &h5, &["--var", "density"], "root");
    assert_same(&got, &read_f32(&root), "root dataset");
    assert_eq!(inf["dims"], serde_json::json!([6, 5, 4]));
    let (got, inf) = ingest_extract(
        dir.path(),
        &h5,
        &["--var", "run1/fields/count", "--brick", "16"],
        "deep",
    );
    assert_same(&got, &read_f32(&deep), "dataset in a group");
    assert_eq!(inf["dims"], serde_json::json!([9, 7, 3]));
    let text =
        String::from_utf8(brick_ok(&["info", s(&dir.path().join("deep.volt"))]).stdout).unwrap();
    assert!(text.contains("variable    run1/fields/count"), "{text}");
    // Only grouped data variables: with two, both are listed by path. A group's own dimension
    // `x` (10 long) is not described by the root's `x` coordinate (5 long).
    let nc = dir.path().join("groups.nc");
    let py = format!(
        "import netCDF4, numpy as np\n\
         f = netCDF4.Dataset({nc:?}, 'w')\n\
         f.createDimension('x', 5)\n\
         f.createVariable('x', 'f8', ('x',))[:] = np.arange(5) * 100.0\n\
         for name in ('a', 'b'):\n\
         \x20   g = f.createGroup(name)\n\
         \x20   g.createDimension('x', 10); g.createDimension('y', 3)\n\
         \x20   g.createVariable('v', 'f4', ('y', 'x'))[:] = np.arange(30).reshape(3, 10)\n\
         f.close()\n",
        nc = s(&nc),
    );
    let o = Command::new("python3").args(["-c", &py]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e = brick_err(&["ingest", s(&nc), "-o", s(&out)]);
    assert!(e.contains("several data variables (a/v, b/v)"), "{e}");
    let (got, inf) = ingest_extract(dir.path(), &nc, &["--var", "a/v"], "av");
    assert_eq!(got, (0..30).map(|v| v as f32).collect::<Vec<_>>());
    assert_eq!(inf["dims"], serde_json::json!([10, 3, 1]));
    assert_eq!(
        inf["spacing"][0], 1.0,
        "the root's x (step 100) is another axis"
    );
}
