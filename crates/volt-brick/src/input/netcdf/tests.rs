//! Tests of the NetCDF reader: synthetic files written with libnetcdf (CF attributes, packing,
//! orientation, bad input) and the real files in /work/shared/data (values at known positions
//! as netCDF4-python reads them, missing counts from the data README).

use std::path::{Path, PathBuf};

use super::*;

/// The shared data folder. Fails loudly (never skips) when it is missing.
fn data(rel: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    let p = d.join(rel);
    assert!(p.is_file(), "shared test file missing: {}", p.display());
    p
}

fn opts(var: &str) -> NetcdfOptions {
    NetcdfOptions {
        var: Some(var.into()),
        ..NetcdfOptions::default()
    }
}

fn open_ok(p: &Path, o: &NetcdfOptions) -> Box<dyn VolumeSource> {
    match open(p, &Overrides::default(), o) {
        Ok(s) => s,
        Err(e) => panic!("{}: {e}", p.display()),
    }
}

fn open_err(p: &Path, o: &NetcdfOptions) -> String {
    match open(p, &Overrides::default(), o) {
        Ok(_) => panic!("{} should not open", p.display()),
        Err(e) => e.to_string(),
    }
}

/// Every voxel as f64 (x fastest), read in one box.
fn read_all(s: &mut dyn VolumeSource) -> Vec<f64> {
    let d = s.desc().dims;
    let dt = s.desc().dtype;
    let mut out = vec![0u8; s.desc().voxel_count() as usize * dt.size()];
    s.read_box(0..d[2], 0..d[1], 0..d[0], &mut out).unwrap();
    decode(&out, dt)
}

fn decode(b: &[u8], dt: DType) -> Vec<f64> {
    match dt {
        DType::F32 => b
            .chunks_exact(4)
            .map(|c| f32::from_ne_bytes(c.try_into().unwrap()) as f64)
            .collect(),
        DType::F64 => b
            .chunks_exact(8)
            .map(|c| f64::from_ne_bytes(c.try_into().unwrap()))
            .collect(),
        d => panic!("unexpected dtype {d}"),
    }
}

fn same(a: f64, b: f64) -> bool {
    (a.is_nan() && b.is_nan()) || a == b
}

/// Reads boxes of several shapes (one z layer at a time, as the pipeline does, and odd
/// sub-boxes) and checks them against the full read.
fn check_boxes(s: &mut dyn VolumeSource, full: &[f64]) {
    let d = s.desc().dims;
    let dt = s.desc().dtype;
    let boxes = [
        [0..d[0], 0..d[1], 0..1],
        [0..d[0], 0..d[1], d[2] - 1..d[2]],
        [d[0] / 3..d[0], 1.min(d[1] - 1)..d[1], d[2] / 2..d[2]],
        [0..1.max(d[0] / 2), d[1] / 2..d[1], 0..1.max(d[2] / 3)],
        [d[0] - 1..d[0], 0..1, 0..d[2]],
    ];
    for b in boxes {
        let n =
            ((b[0].end - b[0].start) * (b[1].end - b[1].start) * (b[2].end - b[2].start)) as usize;
        let mut out = vec![0u8; n * dt.size()];
        s.read_box(b[2].clone(), b[1].clone(), b[0].clone(), &mut out)
            .unwrap();
        let got = decode(&out, dt);
        let mut i = 0;
        for z in b[2].clone() {
            for y in b[1].clone() {
                for x in b[0].clone() {
                    let want = full[((z * d[1] + y) * d[0] + x) as usize];
                    assert!(
                        same(got[i], want),
                        "box {b:?} at {x},{y},{z}: {} vs {want}",
                        got[i]
                    );
                    i += 1;
                }
            }
        }
    }
}

fn axes(s: &dyn VolumeSource) -> Value {
    s.axes()
        .expect("NetCDF sources describe their axes")
        .clone()
}

// ----------------------------------------------------------------------------------------
// Real files.

#[test]
fn foam_missing_value_1e35_and_deepest_first_negative_depth() {
    let p = data("nc_foam_ocean/foam.ocean.nc");
    // The only data variable: chosen without --var.
    let mut s = open_ok(&p, &NetcdfOptions::default());
    assert_eq!(s.desc().dims, [128, 128, 24]);
    assert_eq!(s.desc().dtype, DType::F32);
    assert_eq!(s.desc().format, "netcdf");
    let v = read_all(&mut *s);
    // README: land 200,564 of 393,216.
    assert_eq!(v.iter().filter(|x| x.is_nan()).count(), 200_564);
    let at = |x: usize, y: usize, z: usize| v[(z * 128 + y) * 128 + x];
    // lev is -5300 … -10 (deepest first, heights): already up-is-up, so file z = volume z.
    // Values as netCDF4-python reads them (V[0, lev, lat, lon]).
    assert_eq!(at(60, 64, 23), -0.024765307f32 as f64);
    assert_eq!(at(100, 30, 23), -7.745304e-06f32 as f64);
    assert_eq!(at(100, 40, 12), 0.0008698095f32 as f64);
    assert!(at(90, 60, 5).is_nan() && at(60, 40, 0).is_nan());
    let a = axes(&*s);
    assert_eq!(a["z"]["dim"], "lev");
    assert_eq!(a["z"]["flipped"], false);
    assert_eq!(a["z"]["positive"], "up");
    assert_eq!(a["z"]["stored"], "bottom-first");
    assert_eq!(a["z"]["uniform"], false);
    assert_eq!(a["z"]["values"][0], -5300.0);
    assert_eq!(a["z"]["values"][23], -10.0);
    assert_eq!(a["z"]["units"], "meters");
    assert_eq!(a["x"]["units"], "degrees_east");
    assert_eq!(a["x"]["uniform"], true);
    assert_eq!(a["y"]["long_name"], "latitude");
    assert_eq!(a["variable"]["units"], "m/s");
    assert_eq!(a["variable"]["long_name"], "Meridional current component");
    assert_eq!(a["selected"][0]["dim"], "time");
    assert_eq!(a["selected"][0]["index"], 0);
    // Spacing and origin (corner of voxel 0) from the coordinates: 2.8125° lon from 0,
    // 1.40625° lat from -90, mean level step 5290/23 m.
    let sp = s.desc().spacing.unwrap();
    let or = s.desc().origin.unwrap();
    assert!((sp[0] - 2.8125).abs() < 1e-9 && (sp[1] - 1.40625).abs() < 1e-9);
    assert!((sp[2] - 5290.0 / 23.0).abs() < 1e-9);
    assert!(or[0].abs() < 1e-9 && (or[1] + 90.0).abs() < 1e-9);
    check_boxes(&mut *s, &v);
}

#[test]
fn atlantic_fill_32767_positive_down_is_flipped_and_longitudes_rolled() {
    let p = data("nc_atlantic_profiles/atlantic_profiles.nc");
    let e = open_err(&p, &NetcdfOptions::default());
    assert!(e.contains("salinity, theta") && e.contains("--var"), "{e}");
    let mut s = open_ok(&p, &opts("theta"));
    assert_eq!(s.desc().dims, [8, 6, 40]);
    let v = read_all(&mut *s);
    // README: 33 of 1,920 below the sea floor.
    assert_eq!(v.iter().filter(|x| x.is_nan()).count(), 33);
    let a = axes(&*s);
    // depth: positive = "down", 5 … 4478 m (top first): flipped so that z 0 is the deepest.
    assert_eq!(a["z"]["positive"], "down");
    assert_eq!(a["z"]["positive_from"], "attribute");
    assert_eq!(a["z"]["stored"], "top-first");
    assert_eq!(a["z"]["flipped"], true);
    assert_eq!(a["z"]["values"][0], 4478.0);
    assert_eq!(a["z"]["values"][39], 5.0);
    // lon is 0.5, 325.5, …, 355.5: rolled to 325.5 … 355.5, 360.5 (beyond 360).
    assert_eq!(a["x"]["rolled"]["by"], 1);
    assert_eq!(a["x"]["first"], 325.5);
    assert_eq!(a["x"]["last"], 360.5);
    assert_eq!(a["x"]["uniform"], true);
    assert_eq!(s.desc().spacing.unwrap()[0], 5.0);
    assert_eq!(s.desc().origin.unwrap()[0], 323.0);
    // File (depth k, lat j, lon i) is volume (x = (i + 7) % 8, y = j, z = 39 - k).
    let at = |k: usize, j: usize, i: usize| v[((39 - k) * 6 + j) * 8 + (i + 7) % 8];
    assert_eq!(at(0, 0, 0), 297.1311f32 as f64);
    assert_eq!(at(0, 0, 1), 300.54764f32 as f64);
    assert_eq!(at(39, 5, 7), 274.70154f32 as f64);
    assert_eq!(at(10, 3, 4), 292.65863f32 as f64);
    assert_eq!(at(34, 2, 2), 275.84445f32 as f64);
    assert!(at(35, 1, 1).is_nan() && at(37, 0, 1).is_nan());
    assert_eq!(a["variable"]["units"], "K");
    assert_eq!(a["variable"]["cf"]["_FillValue"], 32767.0);
    check_boxes(&mut *s, &v);
    // --keep-order: the file's order.
    let mut k = open_ok(
        &p,
        &NetcdfOptions {
            keep_order: true,
            ..opts("theta")
        },
    );
    let kv = read_all(&mut *k);
    assert_eq!(kv[0], 297.1311f32 as f64);
    assert_eq!(axes(&*k)["z"]["flipped"], false);
    check_boxes(&mut *k, &kv);
}

#[test]
fn woa_compressed_int8_missing_value_and_positive_flag() {
    let p = data("nc_woa_basin_mask/basin_mask.nc");
    let mut s = open_ok(&p, &NetcdfOptions::default());
    assert_eq!(s.desc().dims, [360, 180, 33]);
    let v = read_all(&mut *s);
    // README: missing_value -100 on 983,204 of 2,138,400.
    assert_eq!(v.iter().filter(|x| x.is_nan()).count(), 983_204);
    let a = axes(&*s);
    assert!(a["z"]["positive_from"]
        .as_str()
        .unwrap()
        .starts_with("assumed"));
    assert_eq!(a["z"]["flipped"], false);
    let at = |k: usize, j: usize, i: usize| v[(k * 180 + j) * 360 + i];
    assert_eq!(at(0, 90, 180), 2.0);
    assert_eq!(at(0, 100, 200), 2.0);
    assert_eq!(at(10, 120, 330), 1.0);
    assert!(at(32, 0, 0).is_nan());
    // --positive down: Z is a depth; flipped.
    let mut d = open_ok(
        &p,
        &NetcdfOptions {
            positive: Some(Positive::Down),
            ..NetcdfOptions::default()
        },
    );
    let dv = read_all(&mut *d);
    assert_eq!(axes(&*d)["z"]["flipped"], true);
    assert_eq!(axes(&*d)["z"]["positive_from"], "--positive");
    for k in [0usize, 13, 32] {
        let (a0, b0) = (k * 64800, (32 - k) * 64800);
        assert!((0..64800).all(|i| same(v[a0 + i], dv[b0 + i])));
    }
    check_boxes(&mut *d, &dv);
}

#[test]
fn era_interim_packed_int16_negative_scale_nan_fill_pressure_levels() {
    let p = data("nc_eraint_uvz/eraint_uvz.nc");
    let e = open_err(&p, &opts("z"));
    assert!(e.contains("month") && e.contains("--time"), "{e}");
    let e = open_err(
        &p,
        &NetcdfOptions {
            time: Some(2),
            ..opts("z")
        },
    );
    assert!(e.contains("out of range") && e.contains("0..1"), "{e}");
    for (t, var, want) in [
        (
            0u64,
            "z",
            [(0, 0, 0, 106837.516f32), (1, 240, 479, 50368.74)],
        ),
        (1, "z", [(2, 120, 240, 14928.049), (0, 10, 100, 114872.69)]),
        (0, "u", [(0, 0, 0, 1.2817602), (1, 240, 479, -1.2031136)]),
        (
            1,
            "u",
            [(2, 120, 240, -0.37429807), (0, 10, 100, 1.3902769)],
        ),
    ] {
        let mut s = open_ok(
            &p,
            &NetcdfOptions {
                time: Some(t),
                ..opts(var)
            },
        );
        assert_eq!(s.desc().dims, [480, 241, 3]);
        assert_eq!(s.desc().dtype, DType::F32);
        let v = read_all(&mut *s);
        // README: nothing is missing; the NaN _FillValue cannot occur in int16.
        assert_eq!(v.iter().filter(|x| x.is_nan()).count(), 0);
        // File (level k, latitude j (north first), longitude i): latitude flipped to
        // south-north, level flipped so that z 0 is 850 hPa (the lowest).
        for (k, j, i, w) in want {
            let got = v[((2 - k) * 241 + (240 - j)) * 480 + i];
            assert_eq!(got, w as f64, "{var} t={t} level {k} lat {j} lon {i}");
        }
        let a = axes(&*s);
        assert_eq!(a["y"]["flipped"], true);
        assert_eq!(a["y"]["first"], -90.0);
        assert_eq!(a["z"]["flipped"], true);
        assert_eq!(a["z"]["positive"], "down");
        assert_eq!(a["z"]["values"][0], 850.0);
        assert_eq!(a["z"]["units"], "millibars");
        assert_eq!(a["selected"][0]["dim"], "month");
        assert_eq!(a["selected"][0]["index"], t);
        let cf = &a["variable"]["cf"];
        assert_eq!(cf["_FillValue"], "NaN");
        assert_eq!(cf["ignored"][0]["attribute"], "_FillValue");
        assert!(cf["scale_factor"].as_f64().unwrap() < 0.0);
        if t == 1 && var == "u" {
            check_boxes(&mut *s, &v);
        }
    }
}

#[test]
fn um_hybrid_height_axes_from_axis_attributes() {
    let p = data("nc_um_hybrid_height/hybrid_height.nc");
    // surface_altitude is an auxiliary coordinate: the data variable is chosen alone.
    let mut s = open_ok(&p, &NetcdfOptions::default());
    assert_eq!(s.desc().dims, [100, 100, 15]);
    let v = read_all(&mut *s);
    assert_eq!(v.iter().filter(|x| x.is_nan()).count(), 0);
    assert_eq!(v[0], 288.0717f32 as f64);
    assert_eq!(v[(14 * 100 + 99) * 100 + 99], 288.32962f32 as f64);
    assert_eq!(v[(7 * 100 + 50) * 100 + 25], 287.9168f32 as f64);
    let a = axes(&*s);
    assert_eq!(a["x"]["identified_by"], "axis = \"X\"");
    assert_eq!(a["z"]["dim"], "model_level_number");
    assert_eq!(a["z"]["flipped"], false);
    // grid_longitude steps differ by float rounding only: uniform.
    assert_eq!(a["x"]["uniform"], true);
}

#[test]
fn real_file_errors() {
    let p = data("nc_foam_ocean/foam.ocean.nc");
    let e = open_err(&p, &opts("W"));
    assert!(
        e.contains("no variable \"W\"") && e.contains("V(time, lev, lat, lon) float"),
        "{e}"
    );
    let e = open_err(&p, &opts("lev"));
    assert!(e.contains("1 dimension") && e.contains("lev=24"), "{e}");
    let e = open_err(
        &p,
        &NetcdfOptions {
            level_axis: Some("depth".into()),
            ..opts("V")
        },
    );
    assert!(
        e.contains("--level-axis depth") && e.contains("lev=24"),
        "{e}"
    );
    let e = open_err(
        &p,
        &NetcdfOptions {
            select: vec![("lat".into(), 200)],
            ..opts("V")
        },
    );
    assert!(e.contains("out of range"), "{e}");
    let ov = Overrides {
        dims: Some([1, 2, 3]),
        ..Overrides::default()
    };
    let e = open(&p, &ov, &opts("V")).err().unwrap().to_string();
    assert!(e.contains("--dims") && e.contains("NetCDF"), "{e}");
    // --select on a spatial dimension gives a 2-D slice.
    let mut s = open_ok(
        &p,
        &NetcdfOptions {
            select: vec![("lev".into(), 23)],
            ..opts("V")
        },
    );
    assert_eq!(s.desc().dims, [128, 128, 1]);
    let v = read_all(&mut *s);
    assert_eq!(v[64 * 128 + 60], -0.024765307f32 as f64);
}

#[test]
fn truncated_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (rel, len) in [
        ("nc_foam_ocean/foam.ocean.nc", 1_000_000),
        ("nc_foam_ocean/foam.ocean.nc", 1_575_991),
        ("nc_foam_ocean/foam.ocean.nc", 500),
        ("nc_woa_basin_mask/basin_mask.nc", 60_000),
        ("nc_eraint_uvz/eraint_uvz.nc", 4_000_000),
    ] {
        let b = std::fs::read(data(rel)).unwrap();
        let p = dir.path().join(format!("t{len}.nc"));
        std::fs::write(&p, &b[..len]).unwrap();
        let o = NetcdfOptions {
            time: rel.contains("era").then_some(0),
            var: rel.contains("era").then(|| "v".into()),
            ..NetcdfOptions::default()
        };
        let r = open(&p, &Overrides::default(), &o);
        let e = match r {
            Ok(mut s) => {
                // Whatever opens must fail when read.
                let d = s.desc().dims;
                let mut out = vec![0u8; s.desc().voxel_count() as usize * 4];
                s.read_box(0..d[2], 0..d[1], 0..d[0], &mut out)
                    .err()
                    .unwrap_or_else(|| panic!("{rel} cut at {len} read without error"))
                    .to_string()
            }
            Err(e) => e.to_string(),
        };
        assert!(
            e.contains("truncated") || e.contains("corrupt"),
            "{rel} at {len}: {e}"
        );
    }
    let p = dir.path().join("junk.nc");
    std::fs::write(&p, b"this is not netcdf").unwrap();
    let e = open_err(&p, &NetcdfOptions::default());
    assert!(e.contains("cannot be opened as NetCDF"), "{e}");
    let e = open_err(&dir.path().join("absent.nc"), &NetcdfOptions::default());
    assert!(e.contains("cannot open"), "{e}");
}

#[test]
fn nc3_header_length_matches_the_real_files() {
    for (rel, len) in [
        ("nc_foam_ocean/foam.ocean.nc", 1_575_992),
        ("nc_eraint_uvz/eraint_uvz.nc", 4_168_980),
    ] {
        assert_eq!(nc3_required_len(&data(rel)), Some(len), "{rel}");
    }
    assert_eq!(
        nc3_required_len(&data("nc_woa_basin_mask/basin_mask.nc")),
        None
    );
}

// ----------------------------------------------------------------------------------------
// Synthetic files.

/// Writes a file: `define` adds dimensions, variables and attributes, then (out of define mode,
/// which classic files need) `data` writes the values. NetCDF-4 if `nc4`, else classic.
fn write(
    path: &Path,
    nc4: bool,
    define: impl FnOnce(&mut nc::FileMut),
    data: impl FnOnce(&mut nc::FileMut),
) {
    let o = if nc4 {
        nc::Options::NETCDF4
    } else {
        nc::Options::empty()
    };
    let mut file = nc::create_with(path, o).unwrap();
    define(&mut file);
    file.enddef().unwrap();
    data(&mut file);
    file.close().unwrap();
}

/// Defines a dimension and its f64 coordinate variable.
fn coord(file: &mut nc::FileMut, name: &str, n: usize, attrs: &[(&str, &str)]) {
    file.add_dimension(name, n).unwrap();
    let mut v = file.add_variable::<f64>(name, &[name]).unwrap();
    for (k, a) in attrs {
        v.put_attribute(k, *a).unwrap();
    }
}

/// Writes all values of a variable.
fn put<T: nc::NcTypeDescriptor>(file: &mut nc::FileMut, name: &str, vals: &[T]) {
    file.variable_mut(name)
        .unwrap()
        .put_values(vals, ..)
        .unwrap();
}

#[test]
fn packed_int16_with_negative_scale_fill_missing_and_valid_range() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("packed.nc");
    // (depth 2 positive down, lat 3 decreasing, lon 4)
    let raw: Vec<i16> = vec![
        0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, // depth 0
        -32767, 100, 200, 300, 999, -5, 32000, 7, 8, 9, -1000, 11, // depth 1
    ];
    write(
        &p,
        false,
        |f| {
            coord(f, "depth", 2, &[("positive", "down"), ("units", "m")]);
            coord(f, "lat", 3, &[("units", "degrees_north")]);
            coord(f, "lon", 4, &[("units", "degrees_east")]);
            let mut v = f
                .add_variable::<i16>("p", &["depth", "lat", "lon"])
                .unwrap();
            v.put_attribute("scale_factor", -0.5f64).unwrap();
            v.put_attribute("add_offset", 100.0f64).unwrap();
            v.put_attribute("_FillValue", -32767i16).unwrap();
            v.put_attribute("missing_value", vec![999i16, 7]).unwrap();
            v.put_attribute("valid_range", vec![-100i16, 31000])
                .unwrap();
            v.put_attribute("units", "K").unwrap();
        },
        |f| {
            put(f, "depth", &[10.0f64, 20.0]);
            put(f, "lat", &[10.0f64, 0.0, -10.0]);
            put(f, "lon", &[0.0f64, 90.0, 180.0, 270.0]);
            put(f, "p", &raw);
        },
    );
    let mut s = open_ok(&p, &opts("p"));
    assert_eq!(s.desc().dims, [4, 3, 2]);
    assert_eq!(s.desc().dtype, DType::F32);
    let v = read_all(&mut *s);
    let want = |r: i16| -> f64 {
        if r == -32767 || r == 999 || r == 7 || !(-100..=31000).contains(&r) {
            f64::NAN
        } else {
            (r as f64 * -0.5 + 100.0) as f32 as f64
        }
    };
    // Volume (x, y, z) = file (lon, 2 - lat, 1 - depth).
    for z in 0..2 {
        for y in 0..3 {
            for x in 0..4 {
                let r = raw[((1 - z) * 3 + (2 - y)) * 4 + x];
                let got = v[(z * 3 + y) * 4 + x];
                assert!(same(got, want(r)), "{x},{y},{z}: raw {r} -> {got}");
            }
        }
    }
    let a = axes(&*s);
    assert_eq!(a["z"]["flipped"], true);
    assert_eq!(a["y"]["flipped"], true);
    assert_eq!(a["x"]["flipped"], false);
    // Up is positive in world z: depth 20 (index 0) is at -20.
    assert_eq!(s.desc().origin.unwrap()[2], -25.0);
    assert_eq!(s.desc().spacing.unwrap(), [90.0, 10.0, 10.0]);
    assert_eq!(
        a["variable"]["cf"]["missing_values"],
        json!([-32767.0, 999.0, 7.0])
    );
    check_boxes(&mut *s, &v);
}

#[test]
fn fills_the_type_cannot_hold_are_ignored_and_unsigned_bytes_read() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bytes.nc");
    let raw: Vec<i8> = vec![-1, 0, 1, 2, -128, 127, -56, 3];
    write(
        &p,
        true,
        |f| {
            f.add_dimension("y", 2).unwrap();
            f.add_dimension("x", 4).unwrap();
            let mut v = f.add_variable::<i8>("u", &["y", "x"]).unwrap();
            v.put_attribute("_Unsigned", "true").unwrap();
            v.put_attribute("missing_value", vec![1000i32, -56, 2])
                .unwrap();
            let mut w = f.add_variable::<i16>("w", &["y", "x"]).unwrap();
            w.put_attribute("missing_value", vec![f64::NAN, 1.5, 3.0])
                .unwrap();
        },
        |f| {
            put(f, "u", &raw);
            put(f, "w", &[1i16, 2, 3, 4, 5, 6, -32767, 8]);
        },
    );
    let mut s = open_ok(&p, &opts("u"));
    assert_eq!(s.desc().dims, [4, 2, 1]);
    let v = read_all(&mut *s);
    // -1 is 255, -128 is 128, -56 is 200 (missing), 2 missing; 1000 cannot occur in a byte.
    let want = [255.0, 0.0, 1.0, f64::NAN, 128.0, 127.0, f64::NAN, 3.0];
    for (g, w) in v.iter().zip(want) {
        assert!(same(*g, w), "{v:?}");
    }
    let a = axes(&*s);
    assert_eq!(a["variable"]["cf"]["ignored"][0]["value"], 1000.0);
    assert_eq!(a["z"]["dim"], Value::Null);
    // int16 without _FillValue: the default fill -32767 is missing; NaN and 1.5 are ignored.
    let mut s = open_ok(&p, &opts("w"));
    let v = read_all(&mut *s);
    let want = [1.0, 2.0, f64::NAN, 4.0, 5.0, 6.0, f64::NAN, 8.0];
    for (g, w) in v.iter().zip(want) {
        assert!(same(*g, w), "{v:?}");
    }
    let ign = &axes(&*s)["variable"]["cf"]["ignored"];
    assert_eq!(ign.as_array().unwrap().len(), 2, "{ign}");
}

#[test]
fn transposed_dims_time_selection_and_double_output() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.nc");
    // var(time 3, lon 3, lat 2, lev 2): lon is the slowest spatial dimension; lev is heights.
    let n = 3 * 3 * 2 * 2;
    let vals: Vec<f64> = (0..n).map(|i| i as f64 * 1.25).collect();
    write(
        &p,
        false,
        |f| {
            coord(f, "time", 3, &[("units", "days since 2000-01-01")]);
            coord(f, "lon", 3, &[("units", "degrees_east")]);
            coord(f, "lat", 2, &[("units", "degrees_north")]);
            coord(f, "lev", 2, &[("positive", "up")]);
            f.add_variable::<f64>("d", &["time", "lon", "lat", "lev"])
                .unwrap();
        },
        |f| {
            put(f, "time", &[0.0f64, 1.0, 2.0]);
            put(f, "lon", &[350.0f64, 360.0, 370.0]);
            put(f, "lat", &[-5.0f64, 5.0]);
            put(f, "lev", &[100.0f64, 300.0]);
            put(f, "d", &vals);
        },
    );
    let e = open_err(&p, &opts("d"));
    assert!(e.contains("--time INDEX (0..2)"), "{e}");
    let mut s = open_ok(
        &p,
        &NetcdfOptions {
            time: Some(2),
            ..opts("d")
        },
    );
    assert_eq!(s.desc().dims, [3, 2, 2]);
    assert_eq!(s.desc().dtype, DType::F64);
    let v = read_all(&mut *s);
    for z in 0..2 {
        for y in 0..2 {
            for x in 0..3 {
                let f = ((2 * 3 + x) * 2 + y) * 2 + z;
                assert_eq!(v[(z * 2 + y) * 3 + x], vals[f]);
            }
        }
    }
    // Longitudes past 360 are fine.
    assert_eq!(s.desc().origin.unwrap()[0], 345.0);
    assert_eq!(axes(&*s)["x"]["last"], 370.0);
    assert_eq!(axes(&*s)["selected"][0]["value"], 2.0);
    check_boxes(&mut *s, &v);
    // --select and --time on the same dimension: --time wins; a bad name is refused.
    let e = open_err(
        &p,
        &NetcdfOptions {
            select: vec![("month".into(), 0)],
            ..opts("d")
        },
    );
    assert!(e.contains("no dimension \"month\""), "{e}");
}

#[test]
fn ambiguous_levels_need_level_axis_and_unknown_dims_need_select() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("amb.nc");
    write(
        &p,
        true,
        |f| {
            for (d, n) in [("ens", 2), ("depth", 3), ("lev", 2), ("lat", 2), ("lon", 2)] {
                f.add_dimension(d, n).unwrap();
            }
            f.add_variable::<f32>("a", &["ens", "depth", "lev", "lat", "lon"])
                .unwrap();
            f.add_variable::<f32>("c", &["ens", "lat", "lon"]).unwrap();
        },
        |f| {
            put(f, "a", &[1.0f32; 48]);
            put(f, "c", &[1.0f32; 8]);
        },
    );
    let e = open_err(&p, &opts("a"));
    assert!(
        e.contains("depth and lev") && e.contains("--level-axis"),
        "{e}"
    );
    let e = open_err(
        &p,
        &NetcdfOptions {
            level_axis: Some("lev".into()),
            ..opts("a")
        },
    );
    assert!(
        e.contains("dimension ens has 2") && e.contains("--select ens=INDEX"),
        "{e}"
    );
    let mut s = open_ok(
        &p,
        &NetcdfOptions {
            level_axis: Some("lev".into()),
            select: vec![("ens".into(), 1), ("depth".into(), 2)],
            ..opts("a")
        },
    );
    assert_eq!(s.desc().dims, [2, 2, 2]);
    assert!(read_all(&mut *s).iter().all(|&v| v == 1.0));
    // Without names, the fastest dimensions are x and y, the next one z.
    let mut s = open_ok(&p, &opts("c"));
    assert_eq!(s.desc().dims, [2, 2, 2]);
    assert_eq!(axes(&*s)["z"]["identified_by"], "position");
    assert!(read_all(&mut *s).iter().all(|&v| v == 1.0));
}

#[test]
fn unsupported_types_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("str.nc");
    write(
        &p,
        true,
        |f| {
            f.add_dimension("y", 2).unwrap();
            f.add_dimension("x", 3).unwrap();
            f.add_string_variable("names", &["y", "x"]).unwrap();
            f.add_variable_with_type("chars", &["y", "x"], &NcVariableType::Char)
                .unwrap();
        },
        |_| {},
    );
    for (var, ty) in [("names", "string"), ("chars", "char")] {
        let e = open_err(&p, &opts(var));
        assert!(
            e.contains("unsupported type") && e.contains(ty) && e.contains(var),
            "{e}"
        );
    }
    let e = open_err(&p, &NetcdfOptions::default());
    assert!(
        e.contains("no variable with two or more numeric dimensions"),
        "{e}"
    );
}

#[test]
fn nc3_default_fill_and_compressed_nc4_agree() {
    let dir = tempfile::tempdir().unwrap();
    let (nx, ny, nz) = (37usize, 23usize, 5usize);
    let vals: Vec<f32> = (0..nx * ny * nz)
        .map(|i| {
            if i % 11 == 0 {
                9.969_21e36
            } else {
                (i as f32).sin()
            }
        })
        .collect();
    let mut out = Vec::new();
    for nc4 in [false, true] {
        let p = dir.path().join(format!("f{nc4}.nc"));
        write(
            &p,
            nc4,
            |f| {
                f.add_dimension("z", nz).unwrap();
                f.add_dimension("y", ny).unwrap();
                f.add_dimension("x", nx).unwrap();
                let mut v = f.add_variable::<f32>("v", &["z", "y", "x"]).unwrap();
                if nc4 {
                    v.set_chunking(&[2, 8, 16]).unwrap();
                    v.set_compression(6, true).unwrap();
                }
            },
            |f| put(f, "v", &vals),
        );
        let mut s = open_ok(&p, &opts("v"));
        let v = read_all(&mut *s);
        assert_eq!(
            v.iter().filter(|x| x.is_nan()).count(),
            vals.len().div_ceil(11)
        );
        check_boxes(&mut *s, &v);
        out.push(v);
    }
    assert!(out[0].iter().zip(&out[1]).all(|(a, b)| same(*a, *b)));
}

#[test]
fn detection_by_extension_and_magic() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("noext");
    write(
        &p,
        false,
        |f| {
            f.add_dimension("y", 2).unwrap();
            f.add_dimension("x", 2).unwrap();
            f.add_variable::<f32>("v", &["y", "x"]).unwrap();
        },
        |f| put(f, "v", &[1.0f32, 2.0, 3.0, 4.0]),
    );
    assert!(is_netcdf(&p));
    assert!(is_netcdf(Path::new("/nonexistent/x.nc")));
    assert!(!is_netcdf(&data("scivis/bucky/Bucky.raw")));
    // Through the generic open (no NetCDF options: the only data variable).
    let mut s = crate::input::open(&p, &Overrides::default()).unwrap();
    assert_eq!(read_all(&mut *s), vec![1.0, 2.0, 3.0, 4.0]);
}

#[test]
fn empty_record_dimension_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("empty.nc");
    write(
        &p,
        false,
        |f| {
            f.add_unlimited_dimension("time").unwrap();
            f.add_dimension("lat", 2).unwrap();
            f.add_dimension("lon", 3).unwrap();
            f.add_variable::<f32>("v", &["time", "lat", "lon"]).unwrap();
        },
        |_| {},
    );
    let e = open_err(&p, &opts("v"));
    assert!(e.contains("time is empty"), "{e}");
    let e = open_err(
        &p,
        &NetcdfOptions {
            time: Some(0),
            ..opts("v")
        },
    );
    assert!(e.contains("out of range"), "{e}");
}
