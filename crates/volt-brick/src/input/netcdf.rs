//! NetCDF-3 and NetCDF-4 (HDF5) input, with the CF conventions applied while streaming.
//!
//! Files are read through libnetcdf (the `netcdf` crate), so every format libnetcdf reads works:
//! classic, 64-bit offset, CDF-5 and NetCDF-4/HDF5 with any of its compression filters. One
//! variable is chosen ([`NetcdfOptions::var`]; if absent, the only data variable of two or more
//! dimensions, of the root group first, then of the whole file). Nothing is read in full:
//! every [`VolumeSource::read_box`] reads the hyperslab it needs, so memory is bounded as for
//! raw input.
//!
//! What the source hands out is always floating point (`f32`, or `f64` for `double`, 32- and
//! 64-bit integer variables), already unpacked and with CF missing values already NaN:
//! * `_FillValue` (or, when there is none, libnetcdf's default fill for the type, except for
//!   byte types, as netCDF4-python does), every value of `missing_value`, and values outside
//!   `valid_range` / `valid_min` / `valid_max` (compared with the packed values) are missing;
//!   a declared fill or missing value that the variable's type cannot hold (a NaN `_FillValue` on
//!   an `int16`, 1000 on a byte) can never match, and is recorded as ignored;
//! * `scale_factor` and `add_offset` are applied in double precision (negative scale factors
//!   included); `_Unsigned = "true"` reads signed integers as unsigned.
//!
//! Dimensions are mapped to x, y, z by their coordinate variables (`axis`, `standard_name`,
//! `units`, `positive`) or names (`lon`, `lat`, `lev`, `depth`, …), then by position (the
//! fastest-varying unmapped dimensions); z may be forced with [`NetcdfOptions::level_axis`].
//! Other dimensions are selected by index: size-1 dimensions automatically, the time dimension
//! with [`NetcdfOptions::time`], any dimension with [`NetcdfOptions::select`].
//!
//! Orientation (unless [`NetcdfOptions::keep_order`]): z is made to point up (index 0 deepest,
//! or highest pressure), x and y to increase, and a longitude axis that is uniform once rolled
//! across the 360° seam (a file sorted as 0.5, 325.5, …, 355.5) is rolled, so longitudes can run
//! past 360. Spacing and origin come from the coordinate values (mean step for non-uniform axes);
//! everything, including the coordinate values and the choices made, is described in
//! [`VolumeSource::axes`], which ends up in the file's `Metadata::axes`.

use std::ops::Range;
use std::path::{Path, PathBuf};

use ::netcdf as nc;
use nc::types::{FloatType, IntType, NcVariableType};
use rayon::prelude::*;
use serde_json::{json, Map, Value};

use super::{check_box, DType, Endian, InputError, Overrides, VolumeDesc, VolumeSource};

use super::netcdf_detect::file_format;
pub use super::netcdf_detect::{is_netcdf, NetcdfOptions, Positive};

/// For a NetCDF-3 file (CDF-1, CDF-2, CDF-5): the file length its header implies, i.e. the end
/// of the last variable's data. libnetcdf reads past the end of a truncated classic file as fill
/// values without an error, so the length is checked here. `None` when the header cannot be
/// parsed (libnetcdf then reports the problem) or the record count is "streaming".
fn nc3_required_len(path: &Path) -> Option<u64> {
    use std::io::{BufReader, Read};
    struct R {
        r: BufReader<std::fs::File>,
        wide: bool,
        budget: u64,
    }
    impl R {
        fn u32(&mut self) -> Option<u32> {
            let mut b = [0u8; 4];
            self.r.read_exact(&mut b).ok()?;
            Some(u32::from_be_bytes(b))
        }
        fn u64(&mut self) -> Option<u64> {
            let mut b = [0u8; 8];
            self.r.read_exact(&mut b).ok()?;
            Some(u64::from_be_bytes(b))
        }
        /// A length: 8 bytes in CDF-5, else 4.
        fn len(&mut self) -> Option<u64> {
            if self.wide {
                self.u64()
            } else {
                self.u32().map(u64::from)
            }
        }
        /// A count of things stored in the header: never more than the file could hold.
        fn n(&mut self) -> Option<u64> {
            self.len().filter(|&v| v <= self.budget)
        }
        fn skip(&mut self, n: u64) -> Option<()> {
            let n = i64::try_from(n.checked_add(3)? & !3).ok()?;
            self.r.seek_relative(n).ok()
        }
        fn name(&mut self) -> Option<()> {
            let n = self.n()?;
            self.skip(n)
        }
    }
    fn type_size(t: u32) -> Option<u64> {
        Some(match t {
            1 | 2 | 7 => 1,
            3 | 8 => 2,
            4 | 5 | 9 => 4,
            6 | 10 | 11 => 8,
            _ => return None,
        })
    }
    let f = std::fs::File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    let mut r = R {
        r: BufReader::new(f),
        wide: false,
        budget: len,
    };
    let magic = r.u32()?;
    let version = magic & 0xff;
    if magic >> 8 != 0x434446 || !matches!(version, 1 | 2 | 5) {
        return None;
    }
    r.wide = version == 5;
    let numrecs = r.len()?;
    let streaming = numrecs == u64::MAX || (!r.wide && numrecs == u32::MAX as u64);
    // Dimensions.
    let mut dims = Vec::new();
    let tag = r.u32()?;
    let n = r.n()?;
    if tag == 0x0A {
        for _ in 0..n {
            r.name()?;
            dims.push(r.len()?);
        }
    } else if tag != 0 || n != 0 {
        return None;
    }
    let atts = |r: &mut R| -> Option<()> {
        let tag = r.u32()?;
        let n = r.n()?;
        if tag == 0x0C {
            for _ in 0..n {
                r.name()?;
                let t = type_size(r.u32()?)?;
                let k = r.n()?;
                r.skip(k.checked_mul(t)?)?;
            }
        } else if tag != 0 || n != 0 {
            return None;
        }
        Some(())
    };
    atts(&mut r)?;
    // Variables: (begin, record?, bytes of one record or of the whole variable).
    let mut vars = Vec::new();
    let tag = r.u32()?;
    let n = r.n()?;
    if tag == 0x0B {
        for _ in 0..n {
            r.name()?;
            let nd = r.n()?;
            let mut shape = Vec::new();
            for _ in 0..nd {
                shape.push(*dims.get(usize::try_from(r.n()?).ok()?)?);
            }
            atts(&mut r)?;
            let t = type_size(r.u32()?)?;
            let _vsize = r.n();
            let begin = if version == 1 {
                r.u32()? as u64
            } else {
                r.u64()?
            };
            let record = shape.first() == Some(&0);
            let mut bytes = t;
            for &d in shape.iter().skip(usize::from(record)) {
                bytes = bytes.checked_mul(d)?;
            }
            vars.push((begin, record, bytes));
        }
    } else if tag != 0 || n != 0 {
        return None;
    }
    let nrec_vars = vars.iter().filter(|v| v.1).count();
    let recsize: u64 = vars
        .iter()
        .filter(|v| v.1)
        .map(|v| if nrec_vars == 1 { v.2 } else { (v.2 + 3) & !3 })
        .sum();
    let mut need = 0u64;
    for (begin, record, bytes) in vars {
        let end = if !record {
            begin.checked_add(bytes)?
        } else if streaming || numrecs == 0 {
            continue;
        } else {
            begin
                .checked_add((numrecs - 1).checked_mul(recsize)?)?
                .checked_add(bytes)?
        };
        need = need.max(end);
    }
    Some(need)
}

/// The variable's stored type (one that this reader handles).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Raw {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

/// Numeric types the reader accepts, as CDL names.
const SUPPORTED: &str = "byte, ubyte, short, ushort, int, uint, int64, uint64, float, double";

impl Raw {
    fn of(t: &NcVariableType) -> Option<Raw> {
        Some(match t {
            NcVariableType::Int(IntType::I8) => Raw::I8,
            NcVariableType::Int(IntType::U8) => Raw::U8,
            NcVariableType::Int(IntType::I16) => Raw::I16,
            NcVariableType::Int(IntType::U16) => Raw::U16,
            NcVariableType::Int(IntType::I32) => Raw::I32,
            NcVariableType::Int(IntType::U32) => Raw::U32,
            NcVariableType::Int(IntType::I64) => Raw::I64,
            NcVariableType::Int(IntType::U64) => Raw::U64,
            NcVariableType::Float(FloatType::F32) => Raw::F32,
            NcVariableType::Float(FloatType::F64) => Raw::F64,
            _ => return None,
        })
    }

    fn is_float(self) -> bool {
        matches!(self, Raw::F32 | Raw::F64)
    }

    fn is_byte(self) -> bool {
        matches!(self, Raw::I8 | Raw::U8)
    }

    /// The unsigned type of the same width (`_Unsigned = "true"`).
    fn unsigned(self) -> Raw {
        match self {
            Raw::I8 => Raw::U8,
            Raw::I16 => Raw::U16,
            Raw::I32 => Raw::U32,
            Raw::I64 => Raw::U64,
            r => r,
        }
    }

    fn bits(self) -> i32 {
        match self {
            Raw::I8 | Raw::U8 => 8,
            Raw::I16 | Raw::U16 => 16,
            Raw::I32 | Raw::U32 | Raw::F32 => 32,
            Raw::I64 | Raw::U64 | Raw::F64 => 64,
        }
    }

    /// Integer range.
    fn limits(self) -> (f64, f64) {
        match self {
            Raw::I8 => (i8::MIN as f64, i8::MAX as f64),
            Raw::U8 => (0.0, u8::MAX as f64),
            Raw::I16 => (i16::MIN as f64, i16::MAX as f64),
            Raw::U16 => (0.0, u16::MAX as f64),
            Raw::I32 => (i32::MIN as f64, i32::MAX as f64),
            Raw::U32 => (0.0, u32::MAX as f64),
            Raw::I64 => (i64::MIN as f64, i64::MAX as f64),
            Raw::U64 => (0.0, u64::MAX as f64),
            Raw::F32 => (-(f32::MAX as f64), f32::MAX as f64),
            Raw::F64 => (f64::MIN, f64::MAX),
        }
    }

    /// libnetcdf's default fill value (`NC_FILL_*`).
    fn default_fill(self) -> f64 {
        match self {
            Raw::I8 => -127.0,
            Raw::U8 => 255.0,
            Raw::I16 => -32767.0,
            Raw::U16 => 65535.0,
            Raw::I32 => -2147483647.0,
            Raw::U32 => 4294967295.0,
            Raw::I64 => -9223372036854775806.0,
            Raw::U64 => 18446744073709551614.0,
            Raw::F32 => 9.969_21e36_f32 as f64,
            Raw::F64 => 9.969_209_968_386_869e36,
        }
    }

    /// The type that this reader hands out for it.
    fn out_dtype(self) -> DType {
        match self {
            Raw::F64 | Raw::I32 | Raw::U32 | Raw::I64 | Raw::U64 => DType::F64,
            _ => DType::F32,
        }
    }
}

/// CDL name of a NetCDF type.
fn type_name(t: &NcVariableType) -> &'static str {
    match t {
        NcVariableType::Int(IntType::I8) => "byte",
        NcVariableType::Int(IntType::U8) => "ubyte",
        NcVariableType::Int(IntType::I16) => "short",
        NcVariableType::Int(IntType::U16) => "ushort",
        NcVariableType::Int(IntType::I32) => "int",
        NcVariableType::Int(IntType::U32) => "uint",
        NcVariableType::Int(IntType::I64) => "int64",
        NcVariableType::Int(IntType::U64) => "uint64",
        NcVariableType::Float(FloatType::F32) => "float",
        NcVariableType::Float(FloatType::F64) => "double",
        NcVariableType::Char => "char",
        NcVariableType::String => "string",
        NcVariableType::Compound(_) => "compound",
        NcVariableType::Opaque(_) => "opaque",
        NcVariableType::Enum(_) => "enum",
        NcVariableType::Vlen(_) => "vlen",
    }
}

/// A JSON number, or a string for the values JSON cannot hold.
fn num(v: f64) -> Value {
    if v.is_nan() {
        Value::from("NaN")
    } else if v.is_infinite() {
        Value::from(if v > 0.0 { "Infinity" } else { "-Infinity" })
    } else {
        Value::from(v)
    }
}

/// A string attribute (text, or a list of strings joined).
fn attr_str(var: &nc::Variable, name: &str) -> Option<String> {
    match var.attribute_value(name)?.ok()? {
        nc::AttributeValue::Str(s) => Some(s.trim_end_matches('\0').trim().to_string()),
        nc::AttributeValue::Strs(v) => Some(v.join(" ")),
        _ => None,
    }
}

/// A numeric attribute as f64 values. `Err` when it exists but is text.
fn attr_nums(var: &nc::Variable, name: &str) -> Result<Option<Vec<f64>>, String> {
    use nc::AttributeValue as A;
    let Some(v) = var.attribute_value(name) else {
        return Ok(None);
    };
    let v = v.map_err(|e| format!("attribute {name} cannot be read: {e}"))?;
    fn all<T: Copy>(v: &[T], f: impl Fn(T) -> f64) -> Vec<f64> {
        v.iter().map(|&x| f(x)).collect()
    }
    Ok(Some(match v {
        A::Uchar(x) => vec![x as f64],
        A::Uchars(x) => all(&x, |x| x as f64),
        A::Schar(x) => vec![x as f64],
        A::Schars(x) => all(&x, |x| x as f64),
        A::Ushort(x) => vec![x as f64],
        A::Ushorts(x) => all(&x, |x| x as f64),
        A::Short(x) => vec![x as f64],
        A::Shorts(x) => all(&x, |x| x as f64),
        A::Uint(x) => vec![x as f64],
        A::Uints(x) => all(&x, |x| x as f64),
        A::Int(x) => vec![x as f64],
        A::Ints(x) => all(&x, |x| x as f64),
        A::Ulonglong(x) => vec![x as f64],
        A::Ulonglongs(x) => all(&x, |x| x as f64),
        A::Longlong(x) => vec![x as f64],
        A::Longlongs(x) => all(&x, |x| x as f64),
        A::Float(x) => vec![x as f64],
        A::Floats(x) => all(&x, |x| x as f64),
        A::Double(x) => vec![x],
        A::Doubles(x) => x,
        A::Str(s) => return Err(format!("attribute {name} is text ({s:?}), not a number")),
        A::Strs(_) => return Err(format!("attribute {name} is text, not a number")),
    }))
}

/// The CF interpretation of one variable's values.
#[derive(Clone, Debug)]
struct Cf {
    /// Raw values (in the raw domain, `_Unsigned` applied) that are missing.
    fills: Vec<f64>,
    /// Valid raw range (inclusive).
    valid: (f64, f64),
    /// Apply `scale`/`offset`.
    unpack: bool,
    scale: f64,
    offset: f64,
    /// `_Unsigned = "true"` on a signed integer type.
    unsigned: bool,
}

impl Cf {
    #[inline]
    fn apply(&self, v: f64) -> f64 {
        if v.is_nan() || v < self.valid.0 || v > self.valid.1 || self.fills.contains(&v) {
            f64::NAN
        } else if self.unpack {
            v * self.scale + self.offset
        } else {
            v
        }
    }
}

/// The value `v` of a fill-like attribute as it would appear in the data (`raw`, after the
/// `_Unsigned` view), or why it cannot appear.
fn representable(raw: Raw, unsigned: bool, v: f64) -> Result<f64, String> {
    let ty = if unsigned { raw.unsigned() } else { raw };
    match ty {
        Raw::F64 => Ok(v),
        Raw::F32 => {
            if v.is_nan() {
                return Ok(f64::NAN);
            }
            let f = v as f32;
            if f.is_infinite() && v.is_finite() {
                Err(format!("{v} is outside the range of float"))
            } else {
                Ok(f as f64)
            }
        }
        _ => {
            if !v.is_finite() || v.fract() != 0.0 {
                return Err(format!("{v} cannot occur in an integer variable"));
            }
            // A signed attribute value on an _Unsigned variable names the same bit pattern.
            let v = if unsigned && v < 0.0 {
                v + 2f64.powi(raw.bits())
            } else {
                v
            };
            let (lo, hi) = ty.limits();
            if v < lo || v > hi {
                Err(format!("{v} is outside the range of the variable's type"))
            } else {
                Ok(v)
            }
        }
    }
}

/// Reads the CF attributes of the data variable.
fn read_cf(var: &nc::Variable, raw: Raw, path: &Path) -> Result<(Cf, Value), InputError> {
    let bad = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message: format!("variable {}: {message}", var.name()),
    };
    let unsigned = !raw.is_float()
        && attr_str(var, "_Unsigned").is_some_and(|s| s.eq_ignore_ascii_case("true"));
    let mut info = Map::new();
    let mut ignored = Vec::new();
    let mut fills = Vec::new();
    let mut nan_missing = raw.is_float();
    let mut add = |attr: &str, v: f64, fills: &mut Vec<f64>, nan: &mut bool| match representable(
        raw, unsigned, v,
    ) {
        Ok(f) if f.is_nan() => *nan = true,
        Ok(f) => {
            if !fills.contains(&f) {
                fills.push(f)
            }
        }
        Err(why) => ignored.push(json!({"attribute": attr, "value": num(v), "reason": why})),
    };
    let fill_attr = attr_nums(var, "_FillValue").map_err(bad)?;
    match &fill_attr {
        Some(v) if !v.is_empty() => {
            info.insert("_FillValue".into(), num(v[0]));
            add("_FillValue", v[0], &mut fills, &mut nan_missing);
        }
        _ if !raw.is_byte() => {
            // No _FillValue: unwritten values hold libnetcdf's default fill.
            let d = raw.default_fill();
            info.insert("default_fill".into(), num(d));
            add("default fill", d, &mut fills, &mut nan_missing);
        }
        _ => {}
    }
    if let Some(mv) = attr_nums(var, "missing_value").map_err(bad)? {
        info.insert(
            "missing_value".into(),
            Value::Array(mv.iter().map(|&v| num(v)).collect()),
        );
        for v in mv {
            add("missing_value", v, &mut fills, &mut nan_missing);
        }
    }
    let mut valid = (f64::NEG_INFINITY, f64::INFINITY);
    let one = |name: &str| -> Result<Option<f64>, InputError> {
        Ok(match attr_nums(var, name).map_err(bad)? {
            Some(v) if v.len() == 1 => Some(v[0]),
            Some(v) => return Err(bad(format!("{name} has {} values, expected 1", v.len()))),
            None => None,
        })
    };
    match attr_nums(var, "valid_range").map_err(bad)? {
        Some(r) if r.len() == 2 => {
            valid = (r[0], r[1]);
            info.insert("valid_range".into(), json!([num(r[0]), num(r[1])]));
        }
        Some(r) => {
            return Err(bad(format!(
                "valid_range has {} values, expected 2",
                r.len()
            )))
        }
        None => {
            if let Some(v) = one("valid_min")? {
                valid.0 = v;
                info.insert("valid_min".into(), num(v));
            }
            if let Some(v) = one("valid_max")? {
                valid.1 = v;
                info.insert("valid_max".into(), num(v));
            }
        }
    }
    if valid.0.is_nan() || valid.1.is_nan() {
        return Err(bad("valid range contains NaN".into()));
    }
    let scale = one("scale_factor")?;
    let offset = one("add_offset")?;
    for (n, v) in [("scale_factor", scale), ("add_offset", offset)] {
        if let Some(v) = v {
            if !v.is_finite() {
                return Err(bad(format!("{n} = {v} is not a finite number")));
            }
            info.insert(n.into(), num(v));
        }
    }
    let (scale, offset) = (scale.unwrap_or(1.0), offset.unwrap_or(0.0));
    let unpack = scale != 1.0 || offset != 0.0;
    if unsigned {
        info.insert("_Unsigned".into(), Value::from(true));
    }
    info.insert(
        "missing_values".into(),
        Value::Array(fills.iter().map(|&v| num(v)).collect()),
    );
    info.insert("nan_is_missing".into(), Value::from(nan_missing));
    if !ignored.is_empty() {
        info.insert("ignored".into(), Value::Array(ignored));
    }
    Ok((
        Cf {
            fills,
            valid,
            unpack,
            scale,
            offset,
            unsigned,
        },
        Value::Object(info),
    ))
}

/// A spatial axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    X,
    Y,
    Z,
    T,
}

impl Role {
    fn letter(self) -> &'static str {
        match self {
            Role::X => "x",
            Role::Y => "y",
            Role::Z => "z",
            Role::T => "time",
        }
    }
}

/// A dimension of the data variable and its coordinate variable.
#[derive(Clone, Debug)]
struct DimInfo {
    name: String,
    len: usize,
    /// Coordinate values (NaN where missing); `None` without a numeric coordinate variable.
    values: Option<Vec<f64>>,
    /// Coordinate values were stored as float (f32), for the uniformity tolerance.
    single: bool,
    units: Option<String>,
    long_name: Option<String>,
    standard_name: Option<String>,
    axis: Option<String>,
    positive: Option<String>,
    role: Option<(Role, String)>,
}

fn lower(s: &Option<String>) -> String {
    s.as_deref().unwrap_or("").to_ascii_lowercase()
}

fn is_lon_units(u: &str) -> bool {
    matches!(
        u,
        "degrees_east" | "degree_east" | "degree_e" | "degrees_e" | "degreee" | "degreese"
    )
}

fn is_lat_units(u: &str) -> bool {
    matches!(
        u,
        "degrees_north" | "degree_north" | "degree_n" | "degrees_n" | "degreen" | "degreesn"
    )
}

fn is_pressure_units(u: &str) -> bool {
    matches!(
        u,
        "pa" | "hpa"
            | "kpa"
            | "mbar"
            | "millibar"
            | "millibars"
            | "mb"
            | "bar"
            | "bars"
            | "dbar"
            | "decibar"
            | "decibars"
            | "atm"
            | "pascal"
            | "pascals"
            | "hectopascal"
            | "hectopascals"
    )
}

/// How a dimension was recognised as x, y, z or time (first rule that applies).
fn classify(d: &DimInfo) -> Option<(Role, String)> {
    let axis = lower(&d.axis);
    match axis.as_str() {
        "x" => return Some((Role::X, "axis = \"X\"".into())),
        "y" => return Some((Role::Y, "axis = \"Y\"".into())),
        "z" => return Some((Role::Z, "axis = \"Z\"".into())),
        "t" => return Some((Role::T, "axis = \"T\"".into())),
        _ => {}
    }
    let sn = lower(&d.standard_name);
    let by_sn = match sn.as_str() {
        "longitude" | "grid_longitude" | "projection_x_coordinate" => Some(Role::X),
        "latitude" | "grid_latitude" | "projection_y_coordinate" => Some(Role::Y),
        "time" => Some(Role::T),
        "depth"
        | "height"
        | "altitude"
        | "air_pressure"
        | "model_level_number"
        | "height_above_geopotential_datum"
        | "height_above_reference_ellipsoid" => Some(Role::Z),
        s if s.starts_with("atmosphere_") && s.ends_with("_coordinate") => Some(Role::Z),
        s if s.starts_with("ocean_") && s.ends_with("_coordinate") => Some(Role::Z),
        _ => None,
    };
    if let Some(r) = by_sn {
        return Some((r, format!("standard_name = {sn:?}")));
    }
    let u = lower(&d.units);
    if is_lon_units(&u) {
        return Some((Role::X, format!("units = {u:?}")));
    }
    if is_lat_units(&u) {
        return Some((Role::Y, format!("units = {u:?}")));
    }
    if u.contains(" since ") {
        return Some((Role::T, "units \"… since …\"".into()));
    }
    if d.values.is_some() && is_pressure_units(&u) {
        return Some((Role::Z, format!("pressure units {u:?}")));
    }
    if d.positive.is_some() {
        return Some((Role::Z, "has a positive attribute".into()));
    }
    let n = d.name.to_ascii_lowercase();
    let by_name = match n.as_str() {
        "lon" | "long" | "longitude" | "x" | "xt" | "xu" | "xh" | "xq" | "xt_ocean"
        | "xu_ocean" | "nlon" | "rlon" | "nav_lon" | "xc" | "ni" | "west_east" | "xi_rho"
        | "xi_u" | "xi_v" | "xi_psi" | "i" => Some(Role::X),
        "lat" | "latitude" | "y" | "yt" | "yu" | "yh" | "yq" | "yt_ocean" | "yu_ocean" | "nlat"
        | "rlat" | "nav_lat" | "yc" | "nj" | "south_north" | "eta_rho" | "eta_u" | "eta_v"
        | "eta_psi" | "j" => Some(Role::Y),
        "lev" | "level" | "levels" | "plev" | "ilev" | "mlev" | "depth" | "deptht" | "depthu"
        | "depthv" | "depthw" | "z" | "zt" | "zw" | "zu" | "st_ocean" | "sw_ocean" | "s_rho"
        | "s_w" | "height" | "alt" | "altitude" | "pressure" | "pres" | "isobaric"
        | "bottom_top" | "bottom_top_stag" | "nz" | "k" | "olevel" | "nav_lev" | "zlev"
        | "sigma" => Some(Role::Z),
        "time" | "t" | "times" | "month" | "months" | "year" | "years" | "day" | "days"
        | "ocean_time" | "record" | "rec" | "date" | "time_counter" | "valid_time" => Some(Role::T),
        s if s.starts_with("lon") => Some(Role::X),
        s if s.starts_with("lat") => Some(Role::Y),
        s if s.starts_with("lev") || s.starts_with("depth") || s.starts_with("plev") => {
            Some(Role::Z)
        }
        s if s.starts_with("time") => Some(Role::T),
        _ => None,
    };
    by_name.map(|r| (r, format!("name {:?}", d.name)))
}

/// Reads a coordinate variable (1-D, named like its dimension, numeric) as f64 values with its
/// own fill values as NaN and its packing applied.
fn coord_values(var: &nc::Variable, path: &Path) -> Result<Option<(Vec<f64>, bool)>, InputError> {
    let Some(raw) = Raw::of(&var.vartype()) else {
        return Ok(None);
    };
    let mut vals: Vec<f64> = var
        .get_values::<f64, _>(..)
        .map_err(|e| InputError::Invalid {
            path: path.to_path_buf(),
            message: format!("cannot read coordinate variable {}: {e}", var.name()),
        })?;
    // Coordinates are only described, never refused: unusable CF attributes are ignored.
    if let Ok((cf, _)) = read_cf(var, raw, path) {
        for v in &mut vals {
            *v = cf.apply(*v);
        }
    }
    Ok(Some((vals, raw == Raw::F32 || raw.bits() < 32)))
}

/// Every variable of the file with its path (`name` in the root group, `group/sub/name` in
/// NetCDF-4 and HDF5 groups, the form `--var` takes), root first, groups depth first.
fn all_variables(file: &nc::File) -> Vec<(String, nc::Variable<'_>)> {
    fn walk(g: &nc::Group<'_>, prefix: &str, out: &mut Vec<String>) {
        let p = format!("{prefix}{}/", g.name());
        out.extend(g.variables().map(|v| format!("{p}{}", v.name())));
        for s in g.groups() {
            walk(&s, &p, out);
        }
    }
    let mut paths: Vec<String> = file.variables().map(|v| v.name()).collect();
    // A NetCDF-3 file has no groups (the call fails there).
    if let Ok(groups) = file.groups() {
        for g in groups {
            walk(&g, "", &mut paths);
        }
    }
    // Variables borrow their group: look each up by path from the file.
    paths
        .into_iter()
        .filter_map(|p| file.variable(&p).map(|v| (p, v)))
        .collect()
}

/// Lists the variables of a file for error messages: `path(dim, …) type`.
fn list_variables(file: &nc::File) -> String {
    let mut out = Vec::new();
    for (name, v) in all_variables(file) {
        let dims: Vec<String> = v.dimensions().iter().map(|d| d.name()).collect();
        out.push(format!(
            "{}({}) {}",
            name,
            dims.join(", "),
            type_name(&v.vartype())
        ));
    }
    if out.is_empty() {
        "none".into()
    } else {
        out.join("; ")
    }
}

/// The data variables (paths, groups included): numeric, two or more dimensions, not a
/// coordinate, bounds or auxiliary coordinate variable of another.
fn data_variables(file: &nc::File) -> Vec<String> {
    let mut referenced = Vec::new();
    let all = all_variables(file);
    for (_, v) in &all {
        for a in [
            "bounds",
            "coordinates",
            "cell_measures",
            "ancillary_variables",
            "grid_mapping",
        ] {
            if let Some(s) = attr_str(v, a) {
                referenced.extend(
                    s.split_whitespace()
                        .filter(|w| !w.ends_with(':'))
                        .map(str::to_string),
                );
            }
        }
    }
    all.into_iter()
        .filter(|(_, v)| v.dimensions().len() >= 2 && Raw::of(&v.vartype()).is_some())
        .filter(|(_, v)| !referenced.contains(&v.name()))
        .map(|(n, _)| n)
        .collect()
}

/// How a dimension of the data variable is used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Use {
    /// Spatial axis 0 (x), 1 (y) or 2 (z).
    Axis(usize),
    /// Fixed at an index.
    Fixed(usize),
}

/// One output axis: which file dimension, and the order of its file indices.
#[derive(Clone, Debug)]
struct AxisPlan {
    /// Output index → file index along the dimension (one entry for an axis without one).
    perm: Vec<usize>,
    spacing: f64,
    origin: f64,
    json: Value,
}

/// Steps of `v` are equal within the precision of the stored coordinates.
fn uniform(v: &[f64], single: bool) -> bool {
    let n = v.len();
    if n < 3 {
        return true;
    }
    let step = (v[n - 1] - v[0]) / (n - 1) as f64;
    let big = v.iter().fold(0f64, |m, x| m.max(x.abs()));
    let eps = if single {
        f32::EPSILON as f64
    } else {
        f64::EPSILON
    };
    let tol = 1e-4 * step.abs() + 4.0 * eps * big;
    v.windows(2).all(|w| ((w[1] - w[0]) - step).abs() <= tol)
}

/// For a longitude axis sorted within [a, a + 360) whose largest gap is not at the seam: the
/// roll that moves the gap to the seam, if that makes the axis uniform. Returns the output
/// start index `k` (output `i` is file `(i + k) % n`, with 360 added after the seam).
fn lon_roll(v: &[f64], single: bool) -> Option<usize> {
    let n = v.len();
    if n < 3 || v.iter().any(|x| !x.is_finite()) || v.windows(2).any(|w| w[1] <= w[0]) {
        return None;
    }
    if v[n - 1] - v[0] >= 360.0 {
        return None;
    }
    let (k, gap) = v
        .windows(2)
        .enumerate()
        .map(|(i, w)| (i, w[1] - w[0]))
        .fold((0, f64::MIN), |a, b| if b.1 > a.1 { b } else { a });
    let seam = v[0] + 360.0 - v[n - 1];
    if gap <= seam * (1.0 + 1e-6) {
        return None;
    }
    let rolled: Vec<f64> = (0..n)
        .map(|i| {
            let j = (i + k + 1) % n;
            if j <= k {
                v[j] + 360.0
            } else {
                v[j]
            }
        })
        .collect();
    uniform(&rolled, single).then_some(k + 1)
}

/// Plans one spatial axis from its dimension.
fn plan_axis(role: Role, d: &DimInfo, opts: &NetcdfOptions) -> AxisPlan {
    let n = d.len;
    let file_vals: Vec<f64> = d
        .values
        .clone()
        .unwrap_or_else(|| (0..n).map(|i| i as f64).collect());
    let mut perm: Vec<usize> = (0..n).collect();
    let mut vals = file_vals.clone();
    let mut j = Map::new();
    j.insert("dim".into(), Value::from(d.name.clone()));
    j.insert("size".into(), Value::from(n));
    j.insert(
        "coordinate".into(),
        if d.values.is_some() {
            Value::from(d.name.clone())
        } else {
            Value::Null
        },
    );
    for (k, v) in [
        ("units", &d.units),
        ("long_name", &d.long_name),
        ("standard_name", &d.standard_name),
        ("axis", &d.axis),
    ] {
        if let Some(v) = v {
            j.insert(k.into(), Value::from(v.clone()));
        }
    }
    if let Some((_, why)) = &d.role {
        j.insert("identified_by".into(), Value::from(why.clone()));
    } else {
        j.insert("identified_by".into(), Value::from("position"));
    }
    let increasing = n < 2 || file_vals[n - 1] >= file_vals[0];
    let mut flipped = false;
    let mut world_sign = 1.0;
    match role {
        Role::X | Role::Y => {
            let lon_like = role == Role::X
                && (is_lon_units(&lower(&d.units))
                    || lower(&d.standard_name).contains("longitude")
                    || lower(&d.units).starts_with("degree"));
            if let Some(k) = (lon_like && !opts.keep_order)
                .then(|| lon_roll(&file_vals, d.single))
                .flatten()
            {
                perm = (0..n).map(|i| (i + k) % n).collect();
                vals = perm
                    .iter()
                    .map(|&f| {
                        if f < k {
                            file_vals[f] + 360.0
                        } else {
                            file_vals[f]
                        }
                    })
                    .collect();
                j.insert("rolled".into(), json!({
                    "by": k,
                    "reason": "the largest gap between longitudes was not at the 360° seam: \
                               file indices 0..k moved to the end, 360 added to their longitudes",
                }));
            } else if !increasing && !opts.keep_order {
                flipped = true;
            }
        }
        Role::Z => {
            let u = lower(&d.units);
            let names = format!(
                "{} {} {}",
                d.name.to_ascii_lowercase(),
                lower(&d.long_name),
                lower(&d.standard_name)
            );
            let attr = lower(&d.positive);
            let (pos, from) = if let Some(p) = opts.positive {
                (p, "--positive".to_string())
            } else if attr == "up" || attr == "down" {
                (
                    if attr == "up" {
                        Positive::Up
                    } else {
                        Positive::Down
                    },
                    "attribute".into(),
                )
            } else if is_pressure_units(&u) {
                (Positive::Down, format!("pressure units {u:?}"))
            } else if d.values.is_some()
                && file_vals.iter().all(|v| *v <= 0.0)
                && file_vals.iter().any(|v| *v < 0.0)
            {
                (
                    Positive::Up,
                    "values are all <= 0 (heights below the surface)".into(),
                )
            } else if names.contains("depth") {
                (Positive::Down, "the name says depth".into())
            } else {
                (
                    Positive::Up,
                    "assumed: no positive attribute (use --positive down for a depth)".into(),
                )
            };
            let up_increasing = (pos == Positive::Up) == increasing;
            j.insert("positive".into(), Value::from(pos.name()));
            j.insert("positive_from".into(), Value::from(from));
            j.insert(
                "stored".into(),
                Value::from(if n < 2 {
                    "single level"
                } else if up_increasing {
                    "bottom-first"
                } else {
                    "top-first"
                }),
            );
            if pos == Positive::Down {
                world_sign = -1.0;
                j.insert("world".into(), Value::from("-value (up is positive)"));
            }
            flipped = !up_increasing && !opts.keep_order;
        }
        Role::T => unreachable!("time is never spatial"),
    }
    if flipped {
        perm.reverse();
        vals.reverse();
    }
    j.insert("flipped".into(), Value::from(flipped));
    let all_finite = vals.iter().all(|v| v.is_finite());
    let uni = all_finite && uniform(&vals, d.single);
    let step = if n >= 2 && all_finite {
        (vals[n - 1] - vals[0]) / (n - 1) as f64
    } else {
        f64::NAN
    };
    let world_step = step * world_sign;
    let (spacing, origin);
    if d.values.is_none() {
        spacing = 1.0;
        origin = 0.0;
    } else if world_step.is_finite() && world_step > 0.0 {
        spacing = world_step;
        origin = vals[0] * world_sign - spacing / 2.0;
    } else if n == 1 && vals[0].is_finite() {
        spacing = 1.0;
        origin = vals[0] * world_sign - 0.5;
    } else {
        // Decreasing in world terms (only with --keep-order), or not monotonic: index space.
        spacing = if step.is_finite() && step != 0.0 {
            step.abs()
        } else {
            1.0
        };
        origin = 0.0;
        j.insert(
            "index_space".into(),
            Value::from(
                "the coordinate does not increase along the axis: spacing is |mean step|, origin 0",
            ),
        );
    }
    j.insert("uniform".into(), Value::from(uni));
    if n >= 1 {
        j.insert("first".into(), num(vals[0]));
        j.insert("last".into(), num(vals[n - 1]));
    }
    if n >= 2 {
        j.insert("step".into(), num(step));
    }
    if d.values.is_some() && (!uni || role == Role::Z) {
        j.insert(
            "values".into(),
            Value::Array(vals.iter().map(|&v| num(v)).collect()),
        );
    }
    j.insert("spacing".into(), num(spacing));
    j.insert("origin".into(), num(origin));
    AxisPlan {
        perm,
        spacing,
        origin,
        json: Value::Object(j),
    }
}

/// A NetCDF variable as a volume.
struct NetcdfSource {
    desc: VolumeDesc,
    file: nc::File,
    path: PathBuf,
    var: String,
    raw: Raw,
    cf: Cf,
    /// Per dimension of the variable, in file order.
    uses: Vec<Use>,
    /// Per output axis (x, y, z): the variable dimension, if any.
    axis_dim: [Option<usize>; 3],
    plans: [AxisPlan; 3],
    scratch: Vec<u64>,
    axes: Value,
}

/// Opens variable `opts.var` of a NetCDF file; see the [module documentation](self).
pub fn open(
    path: &Path,
    ov: &Overrides,
    opts: &NetcdfOptions,
) -> Result<Box<dyn VolumeSource>, InputError> {
    let invalid = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    let mut given = Vec::new();
    for (flag, set) in [
        ("--dims", ov.dims.is_some()),
        ("--dtype", ov.dtype.is_some()),
        ("--endian", ov.endian.is_some()),
        ("--header-bytes", ov.header_bytes.is_some()),
    ] {
        if set {
            given.push(flag);
        }
    }
    if !given.is_empty() {
        return Err(invalid(format!(
            "{} cannot be used with NetCDF input: the file describes itself",
            given.join(", ")
        )));
    }
    let meta = std::fs::metadata(path).map_err(|source| InputError::Io {
        path: path.to_path_buf(),
        action: "cannot open",
        source,
    })?;
    let format = file_format(path);
    if format.is_some_and(|f| f.starts_with("NetCDF-3")) {
        if let Some(need) = nc3_required_len(path) {
            if need > meta.len() {
                return Err(InputError::SizeMismatch {
                    path: path.to_path_buf(),
                    expected: need,
                    found: meta.len(),
                    detail: "the NetCDF-3 header puts the end of the last variable's data there: \
                             the file is truncated"
                        .into(),
                });
            }
        }
    }
    let file = nc::open(path).map_err(|e| {
        invalid(format!(
            "cannot be opened as NetCDF ({}): {e}",
            format.map_or("no NetCDF or HDF5 signature".into(), |f| format!(
                "{f} signature; the file may be truncated or corrupt"
            ))
        ))
    })?;
    let plan =
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| analyse(&file, path, opts)))
            .map_err(|_| {
                invalid("libnetcdf failed while reading the header (corrupt file?)".into())
            })??;
    let Analysis {
        var,
        raw,
        cf,
        uses,
        axis_dim,
        plans,
        mut axes,
    } = plan;
    if let Value::Object(m) = &mut axes {
        m.insert("source".into(), Value::from("netcdf"));
        m.insert(
            "file_format".into(),
            format.map_or(Value::Null, Value::from),
        );
    }
    let dims = [0, 1, 2].map(|a| plans[a].perm.len() as u64);
    let desc = VolumeDesc {
        dims,
        dtype: raw.out_dtype(),
        endian: Endian::NATIVE,
        spacing: Some(ov.spacing.unwrap_or([0, 1, 2].map(|a| plans[a].spacing))),
        origin: Some([0, 1, 2].map(|a| plans[a].origin)),
        format: "netcdf",
        source_name: path.display().to_string(),
        source_size: meta.len(),
        notes: Vec::new(),
    };
    let total = desc.voxel_count();
    let bytes = total.checked_mul(desc.dtype.size() as u64);
    if bytes.is_none() || total == 0 {
        return Err(InputError::BadDims {
            path: path.to_path_buf(),
            dims: dims.to_vec(),
            reason: "empty or too large".into(),
        });
    }
    let mut src = NetcdfSource {
        desc,
        file,
        path: path.to_path_buf(),
        var,
        raw,
        cf,
        uses,
        axis_dim,
        plans,
        scratch: Vec::new(),
        axes,
    };
    // Read the first and the last voxel now, so that a truncated or corrupt data section is
    // reported before any output is written.
    let sz = src.desc.dtype.size();
    let mut one = vec![0u8; sz];
    let d = src.desc.dims;
    src.read_box(0..1, 0..1, 0..1, &mut one)?;
    src.read_box(d[2] - 1..d[2], d[1] - 1..d[1], d[0] - 1..d[0], &mut one)?;
    Ok(Box::new(src))
}

struct Analysis {
    var: String,
    raw: Raw,
    cf: Cf,
    uses: Vec<Use>,
    axis_dim: [Option<usize>; 3],
    plans: [AxisPlan; 3],
    axes: Value,
}

fn analyse(file: &nc::File, path: &Path, opts: &NetcdfOptions) -> Result<Analysis, InputError> {
    let invalid = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    let name = match &opts.var {
        Some(v) => v.clone(),
        None => {
            // A single data variable of the root group is the file's, whatever its groups
            // hold (files that ingested without --var before groups were read still do).
            let cands = data_variables(file);
            let root: Vec<&String> = cands.iter().filter(|n| !n.contains('/')).collect();
            match (root.as_slice(), cands.as_slice()) {
                ([one], _) => (*one).clone(),
                (_, [one]) => one.clone(),
                (_, cands) => match cands {
                    [] => {
                        return Err(invalid(format!(
                            "no variable with two or more numeric dimensions; variables: {}",
                            list_variables(file)
                        )))
                    }
                    many => {
                        return Err(invalid(format!(
                            "several data variables ({}): choose one with --var",
                            many.join(", ")
                        )))
                    }
                },
            }
        }
    };
    let var = file.variable(&name).ok_or_else(|| {
        invalid(format!(
            "no variable {name:?}; variables: {}",
            list_variables(file)
        ))
    })?;
    let vt = var.vartype();
    let raw = Raw::of(&vt).ok_or_else(|| InputError::UnsupportedType {
        path: path.to_path_buf(),
        name: format!("{} (variable {name})", type_name(&vt)),
        line: None,
        supported: SUPPORTED,
    })?;
    let dims: Vec<(String, usize)> = var
        .dimensions()
        .iter()
        .map(|d| (d.name(), d.len()))
        .collect();
    let dim_list = || {
        dims.iter()
            .map(|(n, l)| format!("{n}={l}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if dims.len() < 2 {
        return Err(InputError::BadDims {
            path: path.to_path_buf(),
            dims: dims.iter().map(|d| d.1 as u64).collect(),
            reason: format!(
                "variable {name} has {} dimension{} ({}): a volume needs 2 or 3 spatial \
                 dimensions (x, y and optionally z)",
                dims.len(),
                if dims.len() == 1 { "" } else { "s" },
                dim_list()
            ),
        });
    }
    let (cf, cf_json) = read_cf(&var, raw, path)?;
    // Dimensions and their coordinate variables.
    let mut infos = Vec::new();
    for (dn, len) in &dims {
        let mut d = DimInfo {
            name: dn.clone(),
            len: *len,
            values: None,
            single: false,
            units: None,
            long_name: None,
            standard_name: None,
            axis: None,
            positive: None,
            role: None,
        };
        // The coordinate variable of a dimension: in the data variable's group first, where
        // a grouped file defines its dimensions, then in the root group.
        let group = name.rfind('/').map(|i| &name[..=i]);
        let coord = group
            .and_then(|g| file.variable(&format!("{g}{dn}")))
            .or_else(|| file.variable(dn));
        if let Some(c) = coord {
            let cd = c.dimensions();
            // The length too: a group's own dimension may share its name with a root one
            // (whose coordinates then describe another axis).
            if cd.len() == 1 && cd[0].name() == *dn && cd[0].len() == *len {
                if let Some((v, single)) = coord_values(&c, path)? {
                    d.values = Some(v);
                    d.single = single;
                }
                d.units = attr_str(&c, "units");
                d.long_name = attr_str(&c, "long_name");
                d.standard_name = attr_str(&c, "standard_name");
                d.axis = attr_str(&c, "axis");
                d.positive = attr_str(&c, "positive");
            }
        }
        d.role = classify(&d);
        infos.push(d);
    }
    // --level-axis
    if let Some(l) = &opts.level_axis {
        let i = infos.iter().position(|d| d.name == *l).ok_or_else(|| {
            invalid(format!(
                "--level-axis {l}: variable {name} has no such dimension (dimensions: {})",
                dim_list()
            ))
        })?;
        for d in infos.iter_mut() {
            if d.role.as_ref().is_some_and(|r| r.0 == Role::Z) {
                d.role = None;
            }
        }
        infos[i].role = Some((Role::Z, "--level-axis".into()));
    }
    // Selections.
    let mut fixed: Vec<Option<usize>> = vec![None; infos.len()];
    for (dn, idx) in &opts.select {
        let i = infos.iter().position(|d| d.name == *dn).ok_or_else(|| {
            invalid(format!(
                "--select {dn}={idx}: variable {name} has no dimension {dn:?} (dimensions: {})",
                dim_list()
            ))
        })?;
        if *idx >= infos[i].len as u64 {
            return Err(invalid(format!(
                "--select {dn}={idx}: out of range (dimension {dn} has {} entries: 0..{})",
                infos[i].len,
                infos[i].len.saturating_sub(1)
            )));
        }
        fixed[i] = Some(*idx as usize);
    }
    if let Some(t) = opts.time {
        let times: Vec<usize> = (0..infos.len())
            .filter(|&i| infos[i].role.as_ref().is_some_and(|r| r.0 == Role::T))
            .collect();
        let i = match times.as_slice() {
            [i] => *i,
            [] => {
                return Err(invalid(format!(
                    "--time {t}: variable {name} has no time dimension (dimensions: {}); \
                     use --select DIM=INDEX",
                    dim_list()
                )))
            }
            _ => {
                return Err(invalid(format!(
                    "--time {t}: variable {name} has several time dimensions ({}); use --select DIM=INDEX",
                    times.iter().map(|&i| infos[i].name.as_str()).collect::<Vec<_>>().join(", ")
                )))
            }
        };
        if t >= infos[i].len as u64 {
            return Err(invalid(format!(
                "--time {t}: out of range (dimension {} has {} steps: 0..{})",
                infos[i].name,
                infos[i].len,
                infos[i].len.saturating_sub(1)
            )));
        }
        fixed[i] = Some(t as usize);
    }
    // Spatial axes: by role, then by position among the dimensions with none.
    let mut axis_dim: [Option<usize>; 3] = [None; 3];
    for (a, role) in [Role::X, Role::Y, Role::Z].into_iter().enumerate() {
        let claim: Vec<usize> = (0..infos.len())
            .filter(|&i| fixed[i].is_none() && infos[i].role.as_ref().is_some_and(|r| r.0 == role))
            .collect();
        match claim.as_slice() {
            [] => {}
            [i] => axis_dim[a] = Some(*i),
            many => {
                let names: Vec<&str> = many.iter().map(|&i| infos[i].name.as_str()).collect();
                return Err(invalid(format!(
                    "variable {name}: dimensions {} all look like the {} axis; {}",
                    names.join(" and "),
                    role.letter(),
                    if role == Role::Z {
                        "choose one with --level-axis (and fix the others with --select DIM=INDEX)"
                    } else {
                        "fix all but one with --select DIM=INDEX"
                    }
                )));
            }
        }
    }
    for a in 0..3 {
        if axis_dim[a].is_some() {
            continue;
        }
        // The fastest-varying free dimension without a role.
        let pick = (0..infos.len()).rev().find(|&i| {
            fixed[i].is_none() && infos[i].role.is_none() && !axis_dim.contains(&Some(i))
        });
        if let Some(i) = pick {
            axis_dim[a] = Some(i);
        }
    }
    if axis_dim[0].is_none() || axis_dim[1].is_none() {
        return Err(InputError::BadDims {
            path: path.to_path_buf(),
            dims: dims.iter().map(|d| d.1 as u64).collect(),
            reason: format!(
                "variable {name} ({}) does not have two spatial dimensions left (x and y) after \
                 the selections",
                dim_list()
            ),
        });
    }
    // Everything else must be fixed.
    let mut uses = Vec::new();
    let mut selected = Vec::new();
    for (i, d) in infos.iter().enumerate() {
        if let Some(a) = axis_dim.iter().position(|&ad| ad == Some(i)) {
            uses.push(Use::Axis(a));
            continue;
        }
        let idx = match fixed[i] {
            Some(k) => k,
            None if d.len == 1 => 0,
            None if d.len == 0 => {
                return Err(invalid(format!(
                    "variable {name}: dimension {} is empty (no records)",
                    d.name
                )))
            }
            None => {
                let is_time = d.role.as_ref().is_some_and(|r| r.0 == Role::T);
                let hint = if is_time {
                    format!("choose one with --time INDEX (0..{})", d.len - 1)
                } else {
                    format!(
                        "choose one with --select {}=INDEX (0..{})",
                        d.name,
                        d.len - 1
                    )
                };
                return Err(invalid(format!(
                    "variable {name}: dimension {} has {} entries and is not x, y or z: {hint}",
                    d.name, d.len
                )));
            }
        };
        uses.push(Use::Fixed(idx));
        let mut s = Map::new();
        s.insert("dim".into(), Value::from(d.name.clone()));
        s.insert("index".into(), Value::from(idx));
        s.insert("size".into(), Value::from(d.len));
        if let Some(v) = &d.values {
            s.insert("value".into(), num(v[idx]));
        }
        if let Some(u) = &d.units {
            s.insert("units".into(), Value::from(u.clone()));
        }
        if let Some(l) = &d.long_name {
            s.insert("long_name".into(), Value::from(l.clone()));
        }
        selected.push(Value::Object(s));
    }
    let plans = [Role::X, Role::Y, Role::Z].map(|role| {
        let a = match role {
            Role::X => 0,
            Role::Y => 1,
            _ => 2,
        };
        match axis_dim[a] {
            Some(i) => plan_axis(role, &infos[i], opts),
            None => AxisPlan {
                perm: vec![0],
                spacing: 1.0,
                origin: 0.0,
                json: json!({"dim": null, "size": 1}),
            },
        }
    });
    let mut vj = Map::new();
    vj.insert("name".into(), Value::from(name.clone()));
    vj.insert("type".into(), Value::from(type_name(&vt)));
    vj.insert(
        "dims".into(),
        Value::Array(dims.iter().map(|d| Value::from(d.0.clone())).collect()),
    );
    for a in ["units", "long_name", "standard_name"] {
        if let Some(s) = attr_str(&var, a) {
            vj.insert(a.into(), Value::from(s));
        }
    }
    vj.insert("cf".into(), cf_json);
    vj.insert("output_dtype".into(), Value::from(raw.out_dtype().name()));
    let mut axes = Map::new();
    axes.insert("variable".into(), Value::Object(vj));
    for (a, k) in ["x", "y", "z"].iter().enumerate() {
        axes.insert((*k).into(), plans[a].json.clone());
    }
    axes.insert("selected".into(), Value::Array(selected));
    if let Some(c) = file
        .attribute("Conventions")
        .and_then(|a| a.value().ok())
        .and_then(|v| String::try_from(v).ok())
    {
        axes.insert("conventions".into(), Value::from(c));
    }
    axes.insert(
        "renderer".into(),
        Value::from(
            "voxels are drawn in index space at the recorded spacing (mean step for non-uniform \
             axes): the coordinate values are for reference",
        ),
    );
    Ok(Analysis {
        var: name,
        raw,
        cf,
        uses,
        axis_dim,
        plans,
        axes: Value::Object(axes),
    })
}

/// A raw sample type read from the file.
trait Sample: nc::NcTypeDescriptor + bytemuck::Pod + Send + Sync {
    fn to_f64(self, unsigned: bool) -> f64;
}

macro_rules! sample {
    ($t:ty, $u:ty) => {
        impl Sample for $t {
            #[inline]
            fn to_f64(self, unsigned: bool) -> f64 {
                if unsigned {
                    self as $u as f64
                } else {
                    self as f64
                }
            }
        }
    };
}
sample!(i8, u8);
sample!(u8, u8);
sample!(i16, u16);
sample!(u16, u16);
sample!(i32, u32);
sample!(u32, u32);
sample!(i64, u64);
sample!(u64, u64);
sample!(f32, f32);
sample!(f64, f64);

impl NetcdfSource {
    fn read_typed<T: Sample>(
        &mut self,
        extents: Vec<nc::Extent>,
        total: usize,
        offs: &[Vec<usize>; 3],
        out: &mut [u8],
    ) -> Result<(), InputError> {
        let size = std::mem::size_of::<T>();
        let words = (total * size).div_ceil(8);
        self.scratch.clear();
        self.scratch
            .try_reserve_exact(words)
            .map_err(|_| InputError::Invalid {
                path: self.path.clone(),
                message: format!("cannot allocate {} bytes for a hyperslab", words * 8),
            })?;
        self.scratch.resize(words, 0);
        let buf: &mut [T] = &mut bytemuck::cast_slice_mut::<u64, T>(&mut self.scratch)[..total];
        let var = self
            .file
            .variable(&self.var)
            .ok_or_else(|| InputError::Invalid {
                path: self.path.clone(),
                message: format!("variable {} disappeared", self.var),
            })?;
        var.get_values_into(buf, extents.as_slice())
            .map_err(|e| InputError::Invalid {
                path: self.path.clone(),
                message: format!(
                    "reading variable {} failed (truncated or corrupt file?): {e}",
                    self.var
                ),
            })?;
        let buf: &[T] = buf;
        let cf = &self.cf;
        let osz = self.desc.dtype.size();
        let f64_out = osz == 8;
        let [ox, oy, oz] = offs;
        let ny = oy.len();
        out.par_chunks_mut(ox.len() * osz)
            .with_min_len(8)
            .enumerate()
            .for_each(|(r, o)| {
                let base = oz[r / ny] + oy[r % ny];
                for (c, &dx) in o.chunks_exact_mut(osz).zip(ox.iter()) {
                    let v = cf.apply(buf[base + dx].to_f64(cf.unsigned));
                    if f64_out {
                        c.copy_from_slice(&v.to_ne_bytes());
                    } else {
                        c.copy_from_slice(&(v as f32).to_ne_bytes());
                    }
                }
            });
        Ok(())
    }
}

impl VolumeSource for NetcdfSource {
    fn desc(&self) -> &VolumeDesc {
        &self.desc
    }

    fn axes(&self) -> Option<&Value> {
        Some(&self.axes)
    }

    fn read_box(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [u8],
    ) -> Result<(), InputError> {
        let (nz, ny, nx) = check_box(&self.desc, &z, &y, &x, out.len())?;
        if nz == 0 || ny == 0 || nx == 0 {
            return Ok(());
        }
        let ranges = [x, y, z];
        // The file range along each axis that covers the box, and where each output index is in
        // it.
        let mut lo = [0usize; 3];
        let mut cnt = [1usize; 3];
        for a in 0..3 {
            let r = &ranges[a];
            let p = &self.plans[a].perm[r.start as usize..r.end as usize];
            let (mn, mx) = p
                .iter()
                .fold((usize::MAX, 0), |(a, b), &v| (a.min(v), b.max(v)));
            lo[a] = mn;
            cnt[a] = mx - mn + 1;
        }
        let nd = self.uses.len();
        let mut counts = vec![1usize; nd];
        let mut extents = Vec::with_capacity(nd);
        for (d, u) in self.uses.iter().enumerate() {
            let (start, count) = match *u {
                Use::Fixed(i) => (i, 1),
                Use::Axis(a) => (lo[a], cnt[a]),
            };
            counts[d] = count;
            extents.push(nc::Extent::SliceCount {
                start,
                count,
                stride: 1,
            });
        }
        let mut strides = vec![1usize; nd];
        for d in (0..nd.saturating_sub(1)).rev() {
            strides[d] = strides[d + 1] * counts[d + 1];
        }
        let total: usize = counts.iter().product();
        let offs: [Vec<usize>; 3] = [0, 1, 2].map(|a| {
            let r = &ranges[a];
            let p = &self.plans[a].perm[r.start as usize..r.end as usize];
            match self.axis_dim[a] {
                Some(d) => p.iter().map(|&f| (f - lo[a]) * strides[d]).collect(),
                None => vec![0; p.len()],
            }
        });
        match self.raw {
            Raw::I8 => self.read_typed::<i8>(extents, total, &offs, out),
            Raw::U8 => self.read_typed::<u8>(extents, total, &offs, out),
            Raw::I16 => self.read_typed::<i16>(extents, total, &offs, out),
            Raw::U16 => self.read_typed::<u16>(extents, total, &offs, out),
            Raw::I32 => self.read_typed::<i32>(extents, total, &offs, out),
            Raw::U32 => self.read_typed::<u32>(extents, total, &offs, out),
            Raw::I64 => self.read_typed::<i64>(extents, total, &offs, out),
            Raw::U64 => self.read_typed::<u64>(extents, total, &offs, out),
            Raw::F32 => self.read_typed::<f32>(extents, total, &offs, out),
            Raw::F64 => self.read_typed::<f64>(extents, total, &offs, out),
        }
    }
}

#[cfg(test)]
mod tests;
