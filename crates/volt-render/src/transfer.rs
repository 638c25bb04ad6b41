//! Transfer functions: scalar value → straight (not premultiplied) RGBA in `f32`.
//!
//! A [`TransferFunction`] is defined over a value range `[lo, hi]` in data units by two
//! piecewise-linear curves: colour control points ([`ColorPoint`]) and opacity control points
//! ([`OpacityPoint`]). Values outside the range are clamped to its ends, so the function, its
//! lookup table ([`TransferFunction::lut`]) and the culling bound
//! ([`TransferFunction::max_opacity_in`]) all agree. Between control points colours are
//! interpolated linearly in RGB whatever colour space a ParaView preset names.
//!
//! ## Opacity convention
//!
//! An opacity `α₀` is the opacity of a ray segment of length `unit_length` measured in
//! *level-0 voxel index space*: the ray segment mapped back through the spacing and the vertical
//! exaggeration, so a segment crossing one level-0 voxel along an axis has length 1 whatever the
//! world units. With the default `unit_length = 1`, `α₀` is the opacity of one level-0 voxel. A
//! renderer stepping by `Δ` (same units) uses [`corrected_opacity`]`(α₀, Δ / unit_length)`, i.e.
//! `α = −expm1((Δ/unit_length)·log1p(−α₀))`, which stays accurate for tiny `α₀` in `f32`.
//!
//! ## Lookup table
//!
//! [`TransferFunction::lut`]`(n)` samples the function at `n` values evenly spaced *including
//! both ends*: entry `i` holds the function at `lo + i·(hi − lo)/(n − 1)`. A value maps to the
//! continuous table coordinate [`lut_coord`] (`0` at `lo`, `n − 1` at `hi`) and is read with
//! linear interpolation between entries `⌊c⌋` and `⌊c⌋ + 1` ([`lut_sample`]). Both backends use
//! [`LutMapping`] so they compute the coordinate with the same `f32` operations. A CUDA texture
//! with unnormalised coordinates is read at `c + 0.5` (texel centres sit at `i + 0.5`); with
//! normalised coordinates at `(c + 0.5)/n`. Hardware filtering uses a 9-bit interpolation weight,
//! so GPU values differ from [`lut_sample`] by up to ~1/512 of the step between entries.

use std::borrow::Cow;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{self, Deserializer, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Serialize};

/// Colormap used when a scene names none.
pub const DEFAULT_COLORMAP: &str = "viridis";

/// Opacity at the top of the default ramp (0 at the range minimum, this at the maximum), per
/// level-0 voxel. The ramp starts at 0 so that low values, often background, vanish; it is only
/// a starting point: 0.05 per voxel still saturates after ~100 voxels of top-of-range values,
/// so real scenes give their own opacity. See [`default_opacity`].
pub const DEFAULT_MAX_OPACITY: f32 = 0.05;

/// Names accepted by [`builtin`] (case-insensitive), in the order they are listed to users.
pub const BUILTIN_NAMES: &[&str] = &[
    "viridis",
    "plasma",
    "inferno",
    "cividis",
    "grayscale",
    "thermal",
];

/// A colour control point: `x` in the units of its owner (data units in a
/// [`TransferFunction`], the map's own units in a [`Colormap`]), linear RGB in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ColorPoint {
    /// Position of the point.
    pub x: f64,
    /// Red, green, blue in `[0, 1]`.
    pub rgb: [f32; 3],
}

/// An opacity control point: `x` (as for [`ColorPoint`]), `alpha` in `[0, 1]` per
/// `unit_length` (see the module documentation). Serialises as the pair `[x, alpha]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "[f64; 2]", into = "[f64; 2]")]
pub struct OpacityPoint {
    /// Position of the point.
    pub x: f64,
    /// Opacity of a segment of length `unit_length`, in `[0, 1]`.
    pub alpha: f32,
}

impl From<[f64; 2]> for OpacityPoint {
    fn from([x, alpha]: [f64; 2]) -> Self {
        OpacityPoint {
            x,
            alpha: alpha as f32,
        }
    }
}

impl From<OpacityPoint> for [f64; 2] {
    fn from(p: OpacityPoint) -> Self {
        [p.x, f64::from(p.alpha)]
    }
}

/// A colour map before it is placed on a data range: a built-in map (`x` in `[0, 1]`) or a
/// ParaView preset (`x` in whatever range the preset was saved with).
#[derive(Debug, Clone, PartialEq)]
pub struct Colormap {
    /// `Name` of the preset, or the built-in name.
    pub name: String,
    /// ParaView `ColorSpace` as written (`"RGB"`, `"Lab"`, `"Diverging"`, …). Informational
    /// only: Volt always interpolates linearly in RGB.
    pub color_space: Option<String>,
    /// Colour control points, sorted by `x` (at least one).
    pub colors: Vec<ColorPoint>,
    /// Opacity control points of the preset (`Points`), if it has any.
    pub opacity: Option<Vec<OpacityPoint>>,
    /// `NanColor` (+ `NanOpacity`, default 1) of the preset, if it has one.
    pub nan_color: Option<[f32; 4]>,
}

/// Errors of this module.
#[derive(Debug, thiserror::Error)]
pub enum TransferError {
    /// A preset file could not be read.
    // The OS error is in the message and not also a `source`: a chain printed whole
    // (anyhow's `{:#}`) would say it twice.
    #[error("{}: cannot read preset file: {error}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        error: std::io::Error,
    },
    /// A preset file is not valid JSON or not a ParaView colour-map preset.
    #[error("{}:{line}:{column}: {message}", origin(.path))]
    Preset {
        /// The file (`None` when parsing a string).
        path: Option<PathBuf>,
        /// 1-based line, as reported by serde_json.
        line: usize,
        /// 1-based column, as reported by serde_json.
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// A preset was asked for by name and the file has none of that name.
    #[error("{}: no preset named {name:?}; the file has: {}", origin(.path), .available.join(", "))]
    PresetNotFound {
        /// The file (`None` when parsing a string).
        path: Option<PathBuf>,
        /// The name asked for.
        name: String,
        /// Names of the presets in the file.
        available: Vec<String>,
    },
    /// [`builtin_colormap`] was given a name it does not know.
    #[error("unknown colormap {name:?}; known colormaps: {}", BUILTIN_NAMES.join(", "))]
    UnknownColormap {
        /// The name asked for.
        name: String,
    },
    /// An opacity string (`V:A,V:A,…`) could not be parsed.
    #[error("invalid opacity {text:?}: {message}")]
    Opacity {
        /// The whole string.
        text: String,
        /// 1-based index of the offending `V:A` item, if one is to blame.
        item: Option<usize>,
        /// What is wrong.
        message: String,
    },
    /// Control points or range that cannot make a transfer function.
    #[error("invalid transfer function: {0}")]
    Invalid(String),
}

impl TransferError {
    /// Line of the error in the preset file, if it has one.
    pub fn line(&self) -> Option<usize> {
        match self {
            TransferError::Preset { line, .. } => Some(*line),
            _ => None,
        }
    }

    /// Column of the error in the preset file, if it has one.
    pub fn column(&self) -> Option<usize> {
        match self {
            TransferError::Preset { column, .. } => Some(*column),
            _ => None,
        }
    }
}

fn origin(path: &Option<PathBuf>) -> Cow<'_, str> {
    match path {
        Some(p) => p.to_string_lossy(),
        None => Cow::Borrowed("<preset>"),
    }
}

/// A scalar → RGBA mapping over a value range (see the module documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct TransferFunction {
    name: String,
    range: (f64, f64),
    colors: Vec<ColorPoint>,
    opacity: Vec<OpacityPoint>,
    nan_color: [f32; 4],
    unit_length: f64,
}

trait Knot {
    fn x(&self) -> f64;
}

impl Knot for ColorPoint {
    fn x(&self) -> f64 {
        self.x
    }
}

impl Knot for OpacityPoint {
    fn x(&self) -> f64 {
        self.x
    }
}

/// `(i0, i1, t)` such that the piecewise-linear value at `v` is `lerp(p[i0], p[i1], t)`.
/// Right-continuous where two points share an `x` (a step takes the later value there).
fn bracket<K: Knot>(points: &[K], v: f64) -> (usize, usize, f64) {
    let i = points.partition_point(|p| p.x() <= v);
    if i == 0 {
        (0, 0, 0.0)
    } else if i == points.len() {
        (i - 1, i - 1, 0.0)
    } else {
        let (a, b) = (points[i - 1].x(), points[i].x());
        // b > v >= a, so b > a: no division by zero.
        (i - 1, i, (v - a) / (b - a))
    }
}

fn lerp32(a: f32, b: f32, t: f64) -> f32 {
    (f64::from(a) + (f64::from(b) - f64::from(a)) * t) as f32
}

fn in_unit(c: f32) -> bool {
    (0.0..=1.0).contains(&c)
}

fn check_sorted<K: Knot>(points: &[K], what: &str) -> Result<(), TransferError> {
    if points.is_empty() {
        return Err(TransferError::Invalid(format!("no {what} control points")));
    }
    for (i, p) in points.iter().enumerate() {
        if !p.x().is_finite() {
            return Err(TransferError::Invalid(format!(
                "{what} point {i} has a non-finite position"
            )));
        }
        if i > 0 && p.x() < points[i - 1].x() {
            return Err(TransferError::Invalid(format!(
                "{what} points must be sorted by value: point {i} ({}) comes after {}",
                p.x(),
                points[i - 1].x()
            )));
        }
    }
    Ok(())
}

/// Check a value range: finite, `lo < hi`.
fn check_range(range: (f64, f64)) -> Result<(), TransferError> {
    if !(range.0.is_finite() && range.1.is_finite() && range.0 < range.1) {
        return Err(TransferError::Invalid(format!(
            "range [{}, {}] must be finite with lo < hi",
            range.0, range.1
        )));
    }
    Ok(())
}

impl TransferFunction {
    /// A transfer function from control points in data units. Points must be sorted by value
    /// (equal values make a step), colours and opacities in `[0, 1]`, the range finite with
    /// `lo < hi`. NaN colour: transparent black; `unit_length`: 1.
    pub fn new(
        range: (f64, f64),
        colors: Vec<ColorPoint>,
        opacity: Vec<OpacityPoint>,
    ) -> Result<Self, TransferError> {
        check_range(range)?;
        check_sorted(&colors, "colour")?;
        check_sorted(&opacity, "opacity")?;
        if let Some((i, _)) = colors
            .iter()
            .enumerate()
            .find(|(_, p)| !p.rgb.iter().all(|&c| in_unit(c)))
        {
            return Err(TransferError::Invalid(format!(
                "colour point {i} has a component outside [0, 1]"
            )));
        }
        if let Some((i, _)) = opacity.iter().enumerate().find(|(_, p)| !in_unit(p.alpha)) {
            return Err(TransferError::Invalid(format!(
                "opacity point {i} has alpha outside [0, 1]"
            )));
        }
        Ok(TransferFunction {
            name: String::new(),
            range,
            colors,
            opacity,
            nan_color: [0.0; 4],
            unit_length: 1.0,
        })
    }

    /// Place a colour map on `range`: its colour points (and its own opacity points, if it has
    /// any and `opacity` is `None`) are mapped affinely from their own span onto `range`, which
    /// is what ParaView does when it applies a preset to data. `opacity`, if given, is in data
    /// units and used as is. Without either, [`default_opacity`]. The NaN colour is the map's
    /// (`NanColor`), else transparent black.
    pub fn from_colormap(
        cmap: &Colormap,
        range: (f64, f64),
        opacity: Option<Vec<OpacityPoint>>,
    ) -> Result<Self, TransferError> {
        check_range(range)?;
        check_sorted(&cmap.colors, "colour")?;
        let colors = rescale(&cmap.colors, range, |p, x| ColorPoint { x, ..*p });
        let opacity = match (opacity, &cmap.opacity) {
            (Some(o), _) => o,
            (None, Some(o)) if !o.is_empty() => {
                check_sorted(o, "opacity")?;
                rescale(o, range, |p, x| OpacityPoint { x, ..*p })
            }
            (None, _) => default_opacity(range),
        };
        let mut tf = TransferFunction::new(range, colors, opacity)?;
        tf.name = cmap.name.clone();
        if let Some(c) = cmap.nan_color {
            tf = tf.with_nan_color(c);
        }
        Ok(tf)
    }

    /// The same function with another name (reported by renderers).
    pub fn with_name(mut self, name: impl Into<String>) -> Self {
        self.name = name.into();
        self
    }

    /// The same function with the colour [`sample`](Self::sample) returns for NaN (components
    /// clamped to `[0, 1]`, NaN components become 0).
    pub fn with_nan_color(mut self, color: [f32; 4]) -> Self {
        self.nan_color = color.map(|c| if c.is_nan() { 0.0 } else { c.clamp(0.0, 1.0) });
        self
    }

    /// The same function with another reference length for its opacities (level-0 voxel
    /// index units; see the module documentation). Must be finite and positive.
    pub fn with_unit_length(mut self, unit_length: f64) -> Result<Self, TransferError> {
        if !(unit_length.is_finite() && unit_length > 0.0) {
            return Err(TransferError::Invalid(format!(
                "unit_length must be finite and positive, got {unit_length}"
            )));
        }
        self.unit_length = unit_length;
        Ok(self)
    }

    /// Name of the colour map it came from (may be empty).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The value range `(lo, hi)`, data units.
    pub fn range(&self) -> (f64, f64) {
        self.range
    }

    /// Colour control points, data units.
    pub fn color_points(&self) -> &[ColorPoint] {
        &self.colors
    }

    /// Opacity control points, data units.
    pub fn opacity_points(&self) -> &[OpacityPoint] {
        &self.opacity
    }

    /// What [`sample`](Self::sample) returns for NaN.
    pub fn nan_color(&self) -> [f32; 4] {
        self.nan_color
    }

    /// Length, in level-0 voxel index units, of the segment that the opacities refer to.
    pub fn unit_length(&self) -> f64 {
        self.unit_length
    }

    fn clamp(&self, v: f64) -> f64 {
        v.clamp(self.range.0, self.range.1)
    }

    /// Colour at `v` (clamped to the range); NaN gives the RGB of the NaN colour.
    pub fn color(&self, v: f64) -> [f32; 3] {
        if v.is_nan() {
            let [r, g, b, _] = self.nan_color;
            return [r, g, b];
        }
        let (i0, i1, t) = bracket(&self.colors, self.clamp(v));
        let (a, b) = (self.colors[i0].rgb, self.colors[i1].rgb);
        [
            lerp32(a[0], b[0], t),
            lerp32(a[1], b[1], t),
            lerp32(a[2], b[2], t),
        ]
    }

    /// Opacity at `v` (clamped to the range); NaN gives the alpha of the NaN colour.
    pub fn opacity(&self, v: f64) -> f32 {
        if v.is_nan() {
            return self.nan_color[3];
        }
        let (i0, i1, t) = bracket(&self.opacity, self.clamp(v));
        lerp32(self.opacity[i0].alpha, self.opacity[i1].alpha, t)
    }

    /// Straight RGBA at `v`, evaluated exactly from the control points; NaN → the NaN colour.
    pub fn sample(&self, v: f32) -> [f32; 4] {
        if v.is_nan() {
            return self.nan_color;
        }
        let v = f64::from(v);
        let [r, g, b] = self.color(v);
        [r, g, b, self.opacity(v)]
    }

    /// Values at which [`lut`](Self::lut) samples: `n` points from `lo` to `hi` inclusive
    /// (`n = 1`: the middle of the range).
    pub fn lut_values(&self, n: usize) -> Vec<f64> {
        let (lo, hi) = self.range;
        match n {
            0 => Vec::new(),
            1 => vec![0.5 * (lo + hi)],
            _ => {
                let last = (n - 1) as f64;
                // The last entry is set to `hi` exactly so the table ends where the range does.
                (0..n)
                    .map(|i| {
                        if i == n - 1 {
                            hi
                        } else {
                            lo + (hi - lo) * (i as f64 / last)
                        }
                    })
                    .collect()
            }
        }
    }

    /// Lookup table of `n` straight-RGBA entries, entry `i` at `lo + i·(hi − lo)/(n − 1)` (see
    /// the module documentation for how to read it).
    pub fn lut(&self, n: usize) -> Vec<[f32; 4]> {
        self.lut_values(n)
            .into_iter()
            .map(|v| {
                let [r, g, b] = self.color(v);
                [r, g, b, self.opacity(v)]
            })
            .collect()
    }

    /// Maximum opacity over the value interval `[lo, hi]` (order does not matter; clamped to
    /// the range like every lookup). Exact for piecewise-linear opacity: the maximum is at an
    /// end of the interval or at a control point inside it. A NaN bound gives the maximum over
    /// the whole range, so an unknown interval is never culled.
    ///
    /// The renderers read the lookup table, whose entries on either side of an interval end
    /// may lie outside `[lo, hi]`; [`max_opacity_in_lut`] is the bound that is exact for that.
    pub fn max_opacity_in(&self, lo: f64, hi: f64) -> f32 {
        if lo.is_nan() || hi.is_nan() {
            return self.max_opacity();
        }
        let (lo, hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
        let (lo, hi) = (self.clamp(lo), self.clamp(hi));
        let mut m = self.opacity(lo).max(self.opacity(hi));
        // Points at exactly `lo` are already in `opacity(lo)` (right-continuous); a point at
        // `hi` may be the left-hand value of a step there, which the interval reaches.
        for p in &self.opacity {
            if p.x > lo && p.x <= hi {
                m = m.max(p.alpha);
            }
        }
        m
    }

    /// Maximum opacity over the whole range.
    pub fn max_opacity(&self) -> f32 {
        self.max_opacity_in(self.range.0, self.range.1)
    }

    /// Whether every value in `[lo, hi]` is fully transparent (a brick with that min/max can
    /// be culled).
    pub fn is_transparent_in(&self, lo: f64, hi: f64) -> bool {
        self.max_opacity_in(lo, hi) <= 0.0
    }
}

/// Map points affinely from their own span onto `range`; a degenerate span (one point, or all
/// at one value) becomes a constant with the last point's value.
fn rescale<P: Knot + Copy>(
    points: &[P],
    range: (f64, f64),
    with_x: impl Fn(&P, f64) -> P,
) -> Vec<P> {
    let (first, last) = (points[0].x(), points[points.len() - 1].x());
    // Positions were checked finite by the caller.
    if last <= first {
        let p = points[points.len() - 1];
        return vec![with_x(&p, range.0), with_x(&p, range.1)];
    }
    let n = points.len();
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            // Ends land exactly on the range so nothing is clamped away by rounding.
            let x = if i == 0 {
                range.0
            } else if i == n - 1 {
                range.1
            } else {
                let t = (p.x() - first) / (last - first);
                (range.0 + t * (range.1 - range.0)).clamp(range.0, range.1)
            };
            with_x(p, x)
        })
        .collect()
}

/// Default opacity: a linear ramp from 0 at `range.0` to [`DEFAULT_MAX_OPACITY`] at `range.1`.
pub fn default_opacity(range: (f64, f64)) -> Vec<OpacityPoint> {
    vec![
        OpacityPoint {
            x: range.0,
            alpha: 0.0,
        },
        OpacityPoint {
            x: range.1,
            alpha: DEFAULT_MAX_OPACITY,
        },
    ]
}

/// How a value becomes a lookup-table coordinate, in the exact `f32` operations both backends
/// perform: `c = clamp((v − lo)·scale, 0, n − 1)` with `lo = range.0 as f32` and
/// `scale = ((n − 1)/(range.1 − range.0)) as f32` (computed in `f64`, then rounded).
/// Subtracting before scaling keeps precision for offset data (e.g. 271–305 K).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LutMapping {
    /// `range.0` rounded to `f32`.
    pub lo: f32,
    /// `(n − 1)/(range.1 − range.0)` rounded to `f32`.
    pub scale: f32,
    /// `n − 1` (the largest coordinate).
    pub max_coord: f32,
}

impl LutMapping {
    /// The mapping for a table of `n` entries over `range` (`n < 2` maps everything to 0).
    pub fn new(range: (f64, f64), n: usize) -> Self {
        if n < 2 || range.0.is_nan() || range.1.is_nan() || range.1 <= range.0 {
            return LutMapping {
                lo: range.0 as f32,
                scale: 0.0,
                max_coord: 0.0,
            };
        }
        LutMapping {
            lo: range.0 as f32,
            scale: ((n - 1) as f64 / (range.1 - range.0)) as f32,
            max_coord: (n - 1) as f32,
        }
    }

    /// Continuous table coordinate of `v`; NaN stays NaN (the caller uses the NaN colour).
    pub fn coord(&self, v: f32) -> f32 {
        if v.is_nan() {
            return f32::NAN;
        }
        ((v - self.lo) * self.scale).clamp(0.0, self.max_coord)
    }
}

/// Continuous coordinate of `v` in a table of `n` entries over `range` (see [`LutMapping`]):
/// 0 at `range.0`, `n − 1` at `range.1`, clamped; NaN stays NaN.
pub fn lut_coord(v: f32, range: (f64, f64), n: usize) -> f32 {
    LutMapping::new(range, n).coord(v)
}

/// Read a lookup table at continuous coordinate `c` with linear interpolation between entries
/// `⌊c⌋` and `⌊c⌋ + 1` (clamped to the table). An empty table or NaN coordinate gives
/// transparent black.
pub fn lut_sample(lut: &[[f32; 4]], c: f32) -> [f32; 4] {
    if lut.is_empty() || c.is_nan() {
        return [0.0; 4];
    }
    let last = lut.len() - 1;
    let c = c.clamp(0.0, last as f32);
    let i0 = (c.floor() as usize).min(last);
    let i1 = (i0 + 1).min(last);
    let f = c - i0 as f32;
    let (a, b) = (lut[i0], lut[i1]);
    [0, 1, 2, 3].map(|k| a[k] + (b[k] - a[k]) * f)
}

/// Maximum opacity that [`lut_sample`] can return for values in `[lo, hi]` (order does not
/// matter): the maximum over entries `⌊c(lo)⌋ ..= ⌈c(hi)⌉`, since a linearly interpolated value
/// lies between its two entries. Conservative with respect to
/// [`TransferFunction::max_opacity_in`] and exact for the table. NaN bounds: the whole table.
pub fn max_opacity_in_lut(lut: &[[f32; 4]], range: (f64, f64), lo: f64, hi: f64) -> f32 {
    if lut.is_empty() {
        return 0.0;
    }
    let all = || lut.iter().fold(0.0f32, |m, e| m.max(e[3]));
    if lo.is_nan() || hi.is_nan() {
        return all();
    }
    let (lo, hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
    let m = LutMapping::new(range, lut.len());
    let (c0, c1) = (m.coord(lo as f32), m.coord(hi as f32));
    let last = lut.len() - 1;
    let i0 = (c0.floor() as usize).min(last);
    let i1 = (c1.ceil() as usize).min(last);
    lut[i0..=i1].iter().fold(0.0f32, |m, e| m.max(e[3]))
}

/// Opacity of a step of `ratio` reference lengths when a reference length has opacity
/// `alpha0`: `−expm1(ratio·log1p(−alpha0))` (accurate for tiny `alpha0`, unlike
/// `1 − (1 − alpha0)^ratio`). `alpha0` is clamped to `[0, 1]`; a non-positive ratio gives 0.
pub fn corrected_opacity(alpha0: f64, ratio: f64) -> f64 {
    if ratio.is_nan() || alpha0.is_nan() || ratio <= 0.0 || alpha0 <= 0.0 {
        return 0.0;
    }
    if alpha0 >= 1.0 {
        return 1.0;
    }
    -(ratio * (-alpha0).ln_1p()).exp_m1()
}

/// Optical depth of a step of `ratio` reference lengths, `−ratio·log1p(−alpha0)`: what a
/// renderer accumulates (with compensated summation) instead of multiplying transmittances.
/// `alpha0 ≥ 1` gives infinity.
pub fn optical_depth(alpha0: f64, ratio: f64) -> f64 {
    if ratio.is_nan() || alpha0.is_nan() || ratio <= 0.0 || alpha0 <= 0.0 {
        return 0.0;
    }
    if alpha0 >= 1.0 {
        return f64::INFINITY;
    }
    -ratio * (-alpha0).ln_1p()
}

/// Parse `V:A,V:A,…` (value in data units, opacity in `[0, 1]`), as given to `--opacity`.
/// Values must not decrease (an equal value makes a step); whitespace around items is allowed.
pub fn parse_opacity_points(text: &str) -> Result<Vec<OpacityPoint>, TransferError> {
    let err = |item: Option<usize>, message: String| TransferError::Opacity {
        text: text.to_string(),
        item,
        message,
    };
    if text.trim().is_empty() {
        return Err(err(None, "no points given; expected VALUE:ALPHA,…".into()));
    }
    let mut points: Vec<OpacityPoint> = Vec::new();
    for (i, raw) in text.split(',').enumerate() {
        let n = i + 1;
        let item = raw.trim();
        if item.is_empty() {
            return Err(err(Some(n), format!("item {n} is empty")));
        }
        let Some((v, a)) = item.split_once(':') else {
            return Err(err(
                Some(n),
                format!("item {n} ({item:?}) is not VALUE:ALPHA"),
            ));
        };
        let x: f64 = v.trim().parse().map_err(|_| {
            err(
                Some(n),
                format!("item {n}: value {:?} is not a number", v.trim()),
            )
        })?;
        let alpha: f64 = a.trim().parse().map_err(|_| {
            err(
                Some(n),
                format!("item {n}: opacity {:?} is not a number", a.trim()),
            )
        })?;
        if !x.is_finite() {
            return Err(err(Some(n), format!("item {n}: value {x} is not finite")));
        }
        if !(0.0..=1.0).contains(&alpha) {
            return Err(err(
                Some(n),
                format!("item {n}: opacity {alpha} is outside [0, 1]"),
            ));
        }
        if let Some(prev) = points.last() {
            if x < prev.x {
                return Err(err(
                    Some(n),
                    format!(
                        "item {n}: value {x} is below the previous value {}; values must not decrease",
                        prev.x
                    ),
                ));
            }
        }
        points.push(OpacityPoint {
            x,
            alpha: alpha as f32,
        });
    }
    Ok(points)
}

/// A built-in colour map by name (case-insensitive; see [`BUILTIN_NAMES`]), points in `[0, 1]`.
pub fn builtin(name: &str) -> Option<Colormap> {
    let lower = name.to_ascii_lowercase();
    let table: &[[f32; 3]] = match lower.as_str() {
        "viridis" => &VIRIDIS,
        "plasma" => &PLASMA,
        "inferno" => &INFERNO,
        "cividis" => &CIVIDIS,
        "thermal" => &THERMAL,
        "grayscale" => &[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]],
        _ => return None,
    };
    let last = (table.len() - 1) as f64;
    Some(Colormap {
        name: lower,
        color_space: None,
        colors: table
            .iter()
            .enumerate()
            .map(|(i, &rgb)| ColorPoint {
                x: i as f64 / last,
                rgb,
            })
            .collect(),
        opacity: None,
        nan_color: None,
    })
}

/// [`builtin`], with an error listing the known names.
pub fn builtin_colormap(name: &str) -> Result<Colormap, TransferError> {
    builtin(name).ok_or_else(|| TransferError::UnknownColormap {
        name: name.to_string(),
    })
}

/// Replace every comma that is followed (after whitespace) by `]` or `}` outside strings with a
/// space. ParaView writes such trailing commas; replacing rather than removing keeps serde_json's
/// line and column numbers true to the file.
fn strip_trailing_commas(text: &str) -> Cow<'_, str> {
    let bytes = text.as_bytes();
    let mut out: Option<Vec<u8>> = None;
    let (mut in_string, mut escaped) = (false, false);
    for (i, &b) in bytes.iter().enumerate() {
        if in_string {
            if escaped {
                escaped = false;
            } else if b == b'\\' {
                escaped = true;
            } else if b == b'"' {
                in_string = false;
            }
            continue;
        }
        match b {
            b'"' => in_string = true,
            b',' => {
                let next = bytes[i + 1..]
                    .iter()
                    .find(|c| !matches!(c, b' ' | b'\t' | b'\r' | b'\n'));
                if matches!(next, Some(b']') | Some(b'}')) {
                    out.get_or_insert_with(|| bytes.to_vec())[i] = b' ';
                }
            }
            _ => {}
        }
    }
    match out {
        // Only ASCII commas were replaced by ASCII spaces, so the bytes are still UTF-8.
        Some(v) => Cow::Owned(String::from_utf8(v).expect("ASCII-for-ASCII replacement")),
        None => Cow::Borrowed(text),
    }
}

/// One preset object, validated while it is read so that errors carry serde_json's position.
struct RawPreset(Colormap);

impl<'de> Deserialize<'de> for RawPreset {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_map(PresetVisitor)
    }
}

struct PresetVisitor;

impl<'de> Visitor<'de> for PresetVisitor {
    type Value = RawPreset;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a ParaView colour-map preset object")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<RawPreset, A::Error> {
        let mut name = None;
        let mut color_space = None;
        let mut nan_rgb: Option<[f32; 3]> = None;
        let mut nan_opacity: Option<f64> = None;
        let mut colors = None;
        let mut opacity = None;
        let mut keys: Vec<String> = Vec::new();
        while let Some(key) = map.next_key::<String>()? {
            match key.as_str() {
                "Name" => name = Some(map.next_value::<String>()?),
                "ColorSpace" => color_space = Some(map.next_value::<String>()?),
                "NanColor" => {
                    let v: Vec<f64> = map.next_value()?;
                    if v.len() != 3 && v.len() != 4 {
                        return Err(de::Error::custom(format!(
                            "NanColor has {} numbers; expected r, g, b",
                            v.len()
                        )));
                    }
                    nan_rgb = Some([0, 1, 2].map(|k| unit32(v[k])));
                }
                "NanOpacity" => nan_opacity = Some(map.next_value::<f64>()?),
                "RGBPoints" => {
                    let v: Vec<f64> = map.next_value()?;
                    colors = Some(paraview_rgb_points(&v).map_err(de::Error::custom)?);
                }
                "Points" => {
                    let v: Vec<f64> = map.next_value()?;
                    opacity = Some(paraview_opacity_points(&v).map_err(de::Error::custom)?);
                }
                _ => {
                    map.next_value::<IgnoredAny>()?;
                }
            }
            keys.push(key);
        }
        let Some(colors) = colors else {
            let found = if keys.is_empty() {
                "it is empty".to_string()
            } else {
                format!("keys found: {}", keys.join(", "))
            };
            let hint = if keys.iter().any(|k| k == "IndexedColors") {
                "; categorical (IndexedColors) presets are not supported"
            } else {
                ""
            };
            return Err(de::Error::custom(format!(
                "valid JSON but not a ParaView colour-map preset: the object has no `RGBPoints` ({found}){hint}"
            )));
        };
        let nan_color = nan_rgb.map(|[r, g, b]| [r, g, b, unit32(nan_opacity.unwrap_or(1.0))]);
        Ok(RawPreset(Colormap {
            name: name.unwrap_or_else(|| "unnamed".to_string()),
            color_space,
            colors,
            opacity,
            nan_color,
        }))
    }
}

/// The top level of a preset file: an array of presets, or one preset object.
struct PresetFile(Vec<Colormap>);

impl<'de> Deserialize<'de> for PresetFile {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(PresetFileVisitor)
    }
}

struct PresetFileVisitor;

impl<'de> Visitor<'de> for PresetFileVisitor {
    type Value = PresetFile;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a ParaView preset file: a JSON array of preset objects, or one preset object")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<PresetFile, A::Error> {
        let mut out = Vec::new();
        while let Some(RawPreset(c)) = seq.next_element()? {
            out.push(c);
        }
        if out.is_empty() {
            return Err(de::Error::custom(
                "the preset file is an empty array: no presets",
            ));
        }
        Ok(PresetFile(out))
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<PresetFile, A::Error> {
        let RawPreset(c) = PresetVisitor.visit_map(map)?;
        Ok(PresetFile(vec![c]))
    }
}

fn unit32(v: f64) -> f32 {
    if v.is_nan() {
        0.0
    } else {
        v.clamp(0.0, 1.0) as f32
    }
}

fn check_paraview_positions(xs: impl Iterator<Item = f64>, what: &str) -> Result<(), String> {
    let mut prev = f64::NEG_INFINITY;
    for (i, x) in xs.enumerate() {
        if !x.is_finite() {
            return Err(format!("{what} point {i} has a non-finite position"));
        }
        if x < prev {
            return Err(format!(
                "{what} point {i} ({x}) comes after {prev}: positions must not decrease"
            ));
        }
        prev = x;
    }
    Ok(())
}

/// `RGBPoints`: flat `x, r, g, b, …`. Colours are clamped to `[0, 1]` because ParaView files
/// carry rounding such as `1.0000000000000002`.
fn paraview_rgb_points(v: &[f64]) -> Result<Vec<ColorPoint>, String> {
    if v.is_empty() || v.len() % 4 != 0 {
        return Err(format!(
            "RGBPoints has {} numbers; expected a non-empty list of x, r, g, b quadruples",
            v.len()
        ));
    }
    check_paraview_positions(v.chunks_exact(4).map(|c| c[0]), "RGBPoints")?;
    Ok(v.chunks_exact(4)
        .map(|c| ColorPoint {
            x: c[0],
            rgb: [unit32(c[1]), unit32(c[2]), unit32(c[3])],
        })
        .collect())
}

/// `Points`: flat `x, alpha, midpoint, sharpness, …` (vtkPiecewiseFunction nodes; midpoint and
/// sharpness shape the curve to the next node). Sharpness < 0.01 is vtk's linear case and is
/// exact here: a midpoint other than 0.5 becomes an extra point at half-way opacity. Sharpness
/// ≥ 0.99 is vtk's step at the midpoint, also exact (two points at one value). Sharpness in
/// between is a Hermite curve in vtk, approximated here by the linear case; it stays between the
/// two node opacities, so culling bounds hold either way.
fn paraview_opacity_points(v: &[f64]) -> Result<Vec<OpacityPoint>, String> {
    if v.is_empty() || v.len() % 4 != 0 {
        return Err(format!(
            "Points has {} numbers; expected a non-empty list of x, alpha, midpoint, sharpness quadruples",
            v.len()
        ));
    }
    check_paraview_positions(v.chunks_exact(4).map(|c| c[0]), "Points")?;
    let nodes: Vec<&[f64]> = v.chunks_exact(4).collect();
    let mut out = Vec::with_capacity(nodes.len() * 2);
    for (j, node) in nodes.iter().enumerate() {
        let (x, a, mid, sharp) = (node[0], unit32(node[1]), node[2], node[3]);
        out.push(OpacityPoint { x, alpha: a });
        let Some(next) = nodes.get(j + 1) else {
            break;
        };
        let (x1, a1) = (next[0], unit32(next[1]));
        if x1 <= x {
            continue;
        }
        // vtk clamps the midpoint the same way.
        let m = if mid.is_nan() {
            0.5
        } else {
            mid.clamp(1e-5, 1.0 - 1e-5)
        };
        let xm = x + m * (x1 - x);
        if sharp >= 0.99 {
            out.push(OpacityPoint { x: xm, alpha: a });
            out.push(OpacityPoint { x: xm, alpha: a1 });
        } else if (m - 0.5).abs() > 1e-9 {
            out.push(OpacityPoint {
                x: xm,
                alpha: 0.5 * (a + a1),
            });
        }
    }
    Ok(out)
}

fn bare_message(e: &serde_json::Error) -> String {
    let s = e.to_string();
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    s.strip_suffix(&suffix).map(str::to_string).unwrap_or(s)
}

/// Parse the text of a ParaView preset file: a JSON array of preset objects (ParaView's own
/// format, as written by "Export presets") or a single preset object. Trailing commas are
/// accepted. Each preset needs `RGBPoints`; `Points`, `NanColor`, `NanOpacity`, `ColorSpace`
/// and `Name` are used when present, every other key is ignored. Positions stay in the
/// preset's own units.
pub fn parse_paraview_presets(text: &str) -> Result<Vec<Colormap>, TransferError> {
    parse_presets_impl(text, None)
}

fn parse_presets_impl(text: &str, path: Option<&Path>) -> Result<Vec<Colormap>, TransferError> {
    let cleaned = strip_trailing_commas(text);
    serde_json::from_str::<PresetFile>(&cleaned)
        .map(|f| f.0)
        .map_err(|e| {
            let mut message = bare_message(&e);
            if text.trim_start().starts_with('<') {
                message.push_str(" (this looks like XML; only ParaView's JSON presets are read)");
            }
            TransferError::Preset {
                path: path.map(Path::to_path_buf),
                line: e.line(),
                column: e.column(),
                message,
            }
        })
}

/// Pick a preset by name (exact, then case-insensitive) or the first one.
pub fn select_preset(
    presets: Vec<Colormap>,
    name: Option<&str>,
) -> Result<Colormap, TransferError> {
    select_impl(presets, name, None)
}

fn select_impl(
    mut presets: Vec<Colormap>,
    name: Option<&str>,
    path: Option<&Path>,
) -> Result<Colormap, TransferError> {
    let index = match name {
        None => Some(0),
        Some(n) => presets
            .iter()
            .position(|p| p.name == n)
            .or_else(|| presets.iter().position(|p| p.name.eq_ignore_ascii_case(n))),
    };
    match index {
        Some(i) if i < presets.len() => Ok(presets.swap_remove(i)),
        _ => Err(TransferError::PresetNotFound {
            path: path.map(Path::to_path_buf),
            name: name.unwrap_or_default().to_string(),
            available: presets.into_iter().map(|p| p.name).collect(),
        }),
    }
}

/// Read a ParaView preset file and take the preset called `name`, or the first one.
pub fn load_paraview_preset(path: &Path, name: Option<&str>) -> Result<Colormap, TransferError> {
    let text = std::fs::read_to_string(path).map_err(|error| TransferError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    let presets = parse_presets_impl(&text, Some(path))?;
    select_impl(presets, name, Some(path))
}

// Colour tables (data only).

// matplotlib `viridis` (van der Walt & Smith, CC0): entries 0, 5, 10, …, 255 of the 256 in
// `_cm_listed.py`, so point i sits at i/51.
const VIRIDIS: [[f32; 3]; 52] = [
    [0.267004, 0.004874, 0.329415],
    [0.273809, 0.031497, 0.358853],
    [0.278791, 0.062145, 0.386592],
    [0.281924, 0.089666, 0.412415],
    [0.283197, 0.115680, 0.436115],
    [0.282623, 0.140926, 0.457517],
    [0.280255, 0.165693, 0.476498],
    [0.276194, 0.190074, 0.493001],
    [0.270595, 0.214069, 0.507052],
    [0.263663, 0.237631, 0.518762],
    [0.255645, 0.260703, 0.528312],
    [0.246811, 0.283237, 0.535941],
    [0.237441, 0.305202, 0.541921],
    [0.227802, 0.326594, 0.546532],
    [0.218130, 0.347432, 0.550038],
    [0.208623, 0.367752, 0.552675],
    [0.199430, 0.387607, 0.554642],
    [0.190631, 0.407061, 0.556089],
    [0.182256, 0.426184, 0.557120],
    [0.174274, 0.445044, 0.557792],
    [0.166617, 0.463708, 0.558119],
    [0.159194, 0.482237, 0.558073],
    [0.151918, 0.500685, 0.557587],
    [0.144759, 0.519093, 0.556572],
    [0.137770, 0.537492, 0.554906],
    [0.131172, 0.555899, 0.552459],
    [0.125394, 0.574318, 0.549086],
    [0.121148, 0.592739, 0.544641],
    [0.119423, 0.611141, 0.538982],
    [0.121380, 0.629492, 0.531973],
    [0.128087, 0.647749, 0.523491],
    [0.140210, 0.665859, 0.513427],
    [0.157851, 0.683765, 0.501686],
    [0.180653, 0.701402, 0.488189],
    [0.208030, 0.718701, 0.472873],
    [0.239374, 0.735588, 0.455688],
    [0.274149, 0.751988, 0.436601],
    [0.311925, 0.767822, 0.415586],
    [0.352360, 0.783011, 0.392636],
    [0.395174, 0.797475, 0.367757],
    [0.440137, 0.811138, 0.340967],
    [0.487026, 0.823929, 0.312321],
    [0.535621, 0.835785, 0.281908],
    [0.585678, 0.846661, 0.249897],
    [0.636902, 0.856542, 0.216620],
    [0.688944, 0.865448, 0.182725],
    [0.741388, 0.873449, 0.149561],
    [0.793760, 0.880678, 0.120005],
    [0.845561, 0.887322, 0.099702],
    [0.896320, 0.893616, 0.096335],
    [0.945636, 0.899815, 0.112838],
    [0.993248, 0.906157, 0.143936],
];

// matplotlib `plasma` (van der Walt & Smith, CC0), same subsampling.
const PLASMA: [[f32; 3]; 52] = [
    [0.050383, 0.029803, 0.527975],
    [0.105980, 0.024309, 0.551368],
    [0.148607, 0.021154, 0.570562],
    [0.186213, 0.018803, 0.587228],
    [0.221197, 0.016497, 0.602083],
    [0.254627, 0.013882, 0.615419],
    [0.287076, 0.010855, 0.627295],
    [0.318856, 0.007576, 0.637640],
    [0.350150, 0.004382, 0.646298],
    [0.381047, 0.001814, 0.653068],
    [0.411580, 0.000577, 0.657730],
    [0.441732, 0.001540, 0.660069],
    [0.471457, 0.005678, 0.659897],
    [0.500678, 0.014055, 0.657088],
    [0.529306, 0.027747, 0.651586],
    [0.557243, 0.047331, 0.643443],
    [0.584391, 0.068579, 0.632812],
    [0.610667, 0.090204, 0.619951],
    [0.636008, 0.112092, 0.605205],
    [0.660374, 0.134144, 0.588971],
    [0.683758, 0.156278, 0.571660],
    [0.706178, 0.178437, 0.553657],
    [0.727670, 0.200586, 0.535293],
    [0.748289, 0.222711, 0.516834],
    [0.768090, 0.244817, 0.498465],
    [0.787133, 0.266922, 0.480307],
    [0.805467, 0.289057, 0.462415],
    [0.823132, 0.311261, 0.444806],
    [0.840155, 0.333580, 0.427455],
    [0.856547, 0.356066, 0.410322],
    [0.872303, 0.378774, 0.393355],
    [0.887402, 0.401762, 0.376494],
    [0.901807, 0.425087, 0.359688],
    [0.915471, 0.448807, 0.342890],
    [0.928329, 0.472975, 0.326067],
    [0.940313, 0.497642, 0.309197],
    [0.951344, 0.522850, 0.292275],
    [0.961336, 0.548636, 0.275305],
    [0.970205, 0.575028, 0.258325],
    [0.977856, 0.602051, 0.241387],
    [0.984199, 0.629718, 0.224595],
    [0.989128, 0.658043, 0.208100],
    [0.992541, 0.687030, 0.192170],
    [0.994324, 0.716681, 0.177208],
    [0.994355, 0.746995, 0.163821],
    [0.992505, 0.777967, 0.152855],
    [0.988648, 0.809579, 0.145357],
    [0.982653, 0.841812, 0.142303],
    [0.974443, 0.874622, 0.144061],
    [0.964021, 0.907950, 0.149370],
    [0.951726, 0.941671, 0.152925],
    [0.940015, 0.975158, 0.131326],
];

// matplotlib `inferno` (van der Walt & Smith, CC0), same subsampling.
const INFERNO: [[f32; 3]; 52] = [
    [0.001462, 0.000466, 0.013866],
    [0.007676, 0.006136, 0.046836],
    [0.019373, 0.015133, 0.088767],
    [0.037668, 0.025921, 0.132232],
    [0.061340, 0.036590, 0.177642],
    [0.087411, 0.044556, 0.224813],
    [0.116656, 0.047574, 0.272321],
    [0.149073, 0.045468, 0.317085],
    [0.183429, 0.040329, 0.354971],
    [0.217949, 0.036615, 0.383522],
    [0.251620, 0.037705, 0.403378],
    [0.284321, 0.043933, 0.416608],
    [0.316282, 0.053490, 0.425116],
    [0.347771, 0.064616, 0.430217],
    [0.379001, 0.076253, 0.432719],
    [0.410113, 0.087896, 0.433098],
    [0.441207, 0.099338, 0.431594],
    [0.472328, 0.110547, 0.428334],
    [0.503493, 0.121575, 0.423356],
    [0.534683, 0.132534, 0.416667],
    [0.565854, 0.143567, 0.408258],
    [0.596940, 0.154848, 0.398125],
    [0.627847, 0.166575, 0.386276],
    [0.658463, 0.178962, 0.372748],
    [0.688653, 0.192239, 0.357603],
    [0.718264, 0.206636, 0.340931],
    [0.747127, 0.222378, 0.322856],
    [0.775059, 0.239667, 0.303526],
    [0.801871, 0.258674, 0.283099],
    [0.827372, 0.279517, 0.261750],
    [0.851384, 0.302260, 0.239636],
    [0.873741, 0.326906, 0.216886],
    [0.894305, 0.353399, 0.193584],
    [0.912966, 0.381636, 0.169755],
    [0.929644, 0.411479, 0.145367],
    [0.944285, 0.442772, 0.120354],
    [0.956852, 0.475356, 0.094695],
    [0.967322, 0.509078, 0.068659],
    [0.975677, 0.543798, 0.043618],
    [0.981895, 0.579392, 0.026250],
    [0.985952, 0.615750, 0.025592],
    [0.987819, 0.652773, 0.045581],
    [0.987464, 0.690366, 0.079990],
    [0.984865, 0.728427, 0.120785],
    [0.980032, 0.766837, 0.166353],
    [0.973088, 0.805409, 0.216877],
    [0.964394, 0.843848, 0.273391],
    [0.954997, 0.881569, 0.337475],
    [0.947594, 0.917399, 0.410665],
    [0.947937, 0.949318, 0.491426],
    [0.961812, 0.975924, 0.571925],
    [0.988362, 0.998364, 0.644924],
];

// matplotlib `cividis` (Nuñez, Anderton & Renslow 2018), same subsampling.
const CIVIDIS: [[f32; 3]; 52] = [
    [0.000000, 0.135112, 0.304751],
    [0.000000, 0.149791, 0.337065],
    [0.000000, 0.163058, 0.371608],
    [0.000000, 0.176082, 0.407577],
    [0.000000, 0.188769, 0.439563],
    [0.032110, 0.201199, 0.440785],
    [0.087465, 0.214879, 0.437342],
    [0.124291, 0.228697, 0.433547],
    [0.154261, 0.242475, 0.430120],
    [0.180503, 0.256180, 0.427299],
    [0.204385, 0.269823, 0.425126],
    [0.226598, 0.283419, 0.423678],
    [0.247605, 0.296986, 0.422917],
    [0.267693, 0.310542, 0.422821],
    [0.287065, 0.324103, 0.423373],
    [0.305886, 0.337681, 0.424512],
    [0.324250, 0.351289, 0.426250],
    [0.342246, 0.364939, 0.428559],
    [0.359916, 0.378641, 0.431501],
    [0.377371, 0.392404, 0.434890],
    [0.394568, 0.406236, 0.438986],
    [0.411607, 0.420145, 0.443577],
    [0.428462, 0.434140, 0.448864],
    [0.445148, 0.448226, 0.454885],
    [0.461616, 0.462405, 0.461969],
    [0.478186, 0.476699, 0.468845],
    [0.495913, 0.491076, 0.471751],
    [0.514226, 0.505546, 0.472640],
    [0.532829, 0.520135, 0.472401],
    [0.551612, 0.534849, 0.471439],
    [0.570607, 0.549695, 0.469593],
    [0.589753, 0.564682, 0.467090],
    [0.609105, 0.579816, 0.463638],
    [0.628576, 0.595104, 0.459641],
    [0.648222, 0.610553, 0.454801],
    [0.668008, 0.626171, 0.449270],
    [0.687957, 0.641966, 0.442886],
    [0.708067, 0.657942, 0.435647],
    [0.728334, 0.674107, 0.427554],
    [0.748772, 0.690470, 0.418448],
    [0.769353, 0.707035, 0.408516],
    [0.790116, 0.723810, 0.397423],
    [0.811054, 0.740801, 0.385198],
    [0.832192, 0.758014, 0.371529],
    [0.853515, 0.775454, 0.356500],
    [0.875057, 0.793125, 0.339685],
    [0.896818, 0.811030, 0.320982],
    [0.918828, 0.829168, 0.299960],
    [0.941147, 0.847530, 0.275815],
    [0.963872, 0.866089, 0.247445],
    [0.987293, 0.884718, 0.213336],
    [0.995737, 0.909344, 0.217772],
];

// cmocean `thermal` (Thyng et al. 2016, MIT licence): entries 0, 5, …, 255 of the 256 in
// `cmocean/rgb/thermal-rgb.txt`, rounded to 6 decimals.
const THERMAL: [[f32; 3]; 52] = [
    [0.015556, 0.138244, 0.201811],
    [0.018941, 0.151961, 0.238627],
    [0.023325, 0.164765, 0.278141],
    [0.030288, 0.176417, 0.320562],
    [0.042305, 0.186585, 0.366080],
    [0.060276, 0.194825, 0.414686],
    [0.084521, 0.200528, 0.466051],
    [0.115860, 0.203027, 0.518725],
    [0.154719, 0.202085, 0.568642],
    [0.199000, 0.199980, 0.606565],
    [0.242179, 0.202159, 0.624098],
    [0.280083, 0.210328, 0.625501],
    [0.313492, 0.221998, 0.619145],
    [0.343992, 0.235022, 0.609928],
    [0.372671, 0.248327, 0.600106],
    [0.400210, 0.261451, 0.590666],
    [0.427063, 0.274205, 0.581994],
    [0.453560, 0.286513, 0.574176],
    [0.479963, 0.298345, 0.567118],
    [0.506485, 0.309685, 0.560622],
    [0.533299, 0.320531, 0.554412],
    [0.560538, 0.330889, 0.548155],
    [0.588284, 0.340783, 0.541488],
    [0.616571, 0.350261, 0.534033],
    [0.645370, 0.359398, 0.525431],
    [0.674598, 0.368299, 0.515365],
    [0.704122, 0.377105, 0.503580],
    [0.733762, 0.385983, 0.489892],
    [0.763296, 0.395140, 0.474198],
    [0.792463, 0.404820, 0.456473],
    [0.820953, 0.415308, 0.436775],
    [0.848403, 0.426941, 0.415263],
    [0.874383, 0.440100, 0.392229],
    [0.898409, 0.455189, 0.368138],
    [0.919974, 0.472579, 0.343676],
    [0.938630, 0.492520, 0.319749],
    [0.954086, 0.515059, 0.297394],
    [0.966280, 0.540003, 0.277614],
    [0.975372, 0.566979, 0.261232],
    [0.981645, 0.595558, 0.248767],
    [0.985434, 0.625323, 0.240521],
    [0.987039, 0.655947, 0.236546],
    [0.986669, 0.687206, 0.236690],
    [0.984552, 0.718902, 0.240703],
    [0.980781, 0.750939, 0.248153],
    [0.975436, 0.783249, 0.258553],
    [0.968606, 0.815765, 0.271390],
    [0.960210, 0.848512, 0.286133],
    [0.950246, 0.881473, 0.302308],
    [0.938533, 0.914705, 0.319489],
    [0.924890, 0.948247, 0.337320],
    [0.909042, 0.982157, 0.355508],
];

#[cfg(test)]
mod tests {
    use super::*;

    /// The shape ParaView 5.x writes with "Export presets…", trailing commas included.
    const PARAVIEW_EXPORT: &str = r#"[
	{
		"ColorSpace" : "Diverging",
		"Creator" : "Pure Matplotlib",
		"Name" : "Cool to Warm",
		"NanColor" :
		[
			1,
			1,
			0,
		],
		"Points" :
		[
			-1,
			0,
			0.5,
			0,
			1,
			1,
			0.5,
			0,
		],
		"RGBPoints" :
		[
			-1,
			0.23137254902000001,
			0.298039215686,
			0.75294117647100001,
			0,
			0.86499999999999999,
			0.86499999999999999,
			0.86499999999999999,
			1,
			0.70588235294099999,
			0.015686274509800001,
			0.149019607843,
		],
	},
	{
		"ColorSpace" : "RGB",
		"Name" : "Grayscale, \"inverted\", ]",
		"NanColor" : [ 1, 0, 0 ],
		"RGBPoints" : [ 0, 1, 1, 1, 1, 0, 0, 0 ],
	},
]
"#;

    fn ramp_tf() -> TransferFunction {
        // 0 at 0, up to 0.8 at 10, down to 0.2 at 20, step up to 0.6 at 30.
        let opacity = parse_opacity_points("0:0, 10:0.8, 20:0.2, 30:0.2, 30:0.6, 40:0.6").unwrap();
        let colors = vec![
            ColorPoint {
                x: 0.0,
                rgb: [0.0, 0.0, 0.0],
            },
            ColorPoint {
                x: 40.0,
                rgb: [1.0, 0.5, 0.0],
            },
        ];
        TransferFunction::new((0.0, 40.0), colors, opacity).unwrap()
    }

    #[test]
    fn paraview_preset_with_trailing_commas_parses() {
        let presets = parse_paraview_presets(PARAVIEW_EXPORT).unwrap();
        assert_eq!(presets.len(), 2);
        let cw = &presets[0];
        assert_eq!(cw.name, "Cool to Warm");
        assert_eq!(cw.color_space.as_deref(), Some("Diverging"));
        assert_eq!(cw.colors.len(), 3);
        assert_eq!(cw.colors[0].x, -1.0);
        assert!((cw.colors[2].rgb[0] - 0.705_882).abs() < 1e-6);
        assert_eq!(cw.nan_color, Some([1.0, 1.0, 0.0, 1.0]));
        assert_eq!(cw.opacity.as_ref().unwrap().len(), 2);
        // The string with a quote, a comma and a bracket inside survived the comma stripping.
        assert_eq!(presets[1].name, "Grayscale, \"inverted\", ]");

        let chosen = select_preset(presets.clone(), Some("grayscale, \"INVERTED\", ]")).unwrap();
        assert_eq!(chosen.colors[0].rgb, [1.0, 1.0, 1.0]);
        let missing = select_preset(presets, Some("Jet")).unwrap_err();
        let msg = missing.to_string();
        assert!(msg.contains("Jet") && msg.contains("Cool to Warm"), "{msg}");

        // Placed on a data range, the preset's [-1, 1] span maps onto it, opacity included.
        let tf = TransferFunction::from_colormap(&chosen_cool_warm(), (10.0, 30.0), None).unwrap();
        assert_eq!(tf.color_points()[1].x, 20.0);
        assert_eq!(tf.opacity(20.0), 0.5);
        assert_eq!(tf.sample(f32::NAN), [1.0, 1.0, 0.0, 1.0]);
    }

    fn chosen_cool_warm() -> Colormap {
        select_preset(parse_paraview_presets(PARAVIEW_EXPORT).unwrap(), None).unwrap()
    }

    #[test]
    fn single_preset_object_and_file_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("one.json");
        std::fs::write(
            &path,
            r#"{"Name": "Blue", "RGBPoints": [0, 0, 0, 1, 1, 0, 0, 1,], "Points": [0, 0, 0.25, 0, 1, 1, 0.5, 1]}"#,
        )
        .unwrap();
        let c = load_paraview_preset(&path, None).unwrap();
        assert_eq!(c.name, "Blue");
        // Midpoint 0.25 with sharpness 0: half-way opacity at a quarter of the way.
        let o = c.opacity.unwrap();
        assert_eq!(o.len(), 3);
        assert_eq!((o[1].x, o[1].alpha), (0.25, 0.5));

        let err = load_paraview_preset(&dir.path().join("absent.json"), None).unwrap_err();
        assert!(matches!(err, TransferError::Io { .. }), "{err}");
    }

    #[test]
    fn sharpness_one_is_a_step() {
        let c = &parse_paraview_presets(
            r#"[{"RGBPoints": [0, 0, 0, 0, 1, 1, 1, 1], "Points": [0, 0.1, 0.5, 1, 1, 0.9, 0.5, 0]}]"#,
        )
        .unwrap()[0];
        let tf = TransferFunction::from_colormap(c, (0.0, 1.0), None).unwrap();
        assert_eq!(tf.opacity(0.49), 0.1);
        assert_eq!(tf.opacity(0.5), 0.9);
    }

    #[test]
    fn non_preset_json_is_rejected_with_position() {
        let err = parse_paraview_presets("[\n  {\"foo\": 1, \"bar\": [1, 2]}\n]").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("not a ParaView colour-map preset"), "{msg}");
        assert!(msg.contains("foo, bar"), "{msg}");
        assert_eq!(err.line(), Some(2), "{msg}");
        assert!(err.column().unwrap() > 0);

        let err = parse_paraview_presets("42").unwrap_err();
        assert!(err.to_string().contains("ParaView preset file"), "{err}");
        let err = parse_paraview_presets("[]").unwrap_err();
        assert!(err.to_string().contains("no presets"), "{err}");
        let err = parse_paraview_presets("[{\"RGBPoints\": [0, 1, 1]}]").unwrap_err();
        assert!(err.to_string().contains("quadruples"), "{err}");
        let err = parse_paraview_presets("[{\"IndexedColors\": [1, 0, 0], \"Name\": \"cats\"}]")
            .unwrap_err();
        assert!(err.to_string().contains("categorical"), "{err}");
    }

    #[test]
    fn malformed_preset_reports_true_line_and_column() {
        // The trailing comma on line 2 is blanked, not removed, so the position of the real
        // error on line 3 is that of the file.
        let text = "[\n {\"RGBPoints\": [0, 0, 0, 0,],\n  \"Name\" \"x\"}]";
        let err = parse_paraview_presets(text).unwrap_err();
        assert_eq!((err.line(), err.column()), (Some(3), Some(10)), "{err}");
        assert!(err.to_string().starts_with("<preset>:3:10:"), "{err}");
    }

    #[test]
    fn unknown_colormap_lists_names() {
        let err = builtin_colormap("jet").unwrap_err();
        let msg = err.to_string();
        for name in BUILTIN_NAMES {
            assert!(msg.contains(name), "{msg}");
        }
        assert!(builtin("Viridis").is_some());
    }

    #[test]
    fn builtin_maps_match_reference_values() {
        for name in BUILTIN_NAMES {
            let c = builtin(name).unwrap();
            assert!(c.colors.len() >= 2, "{name}");
            assert_eq!(c.colors[0].x, 0.0);
            assert_eq!(c.colors.last().unwrap().x, 1.0);
        }
        let tf =
            |n| TransferFunction::from_colormap(&builtin(n).unwrap(), (0.0, 1.0), None).unwrap();
        // Ends and the middle entry (128/255 is not a subsample point: interpolated) of
        // matplotlib's tables.
        let close =
            |a: [f32; 3], b: [f32; 3], tol: f32| a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol);
        assert!(close(
            tf("viridis").color(0.0),
            [0.267004, 0.004874, 0.329415],
            1e-6
        ));
        assert!(close(
            tf("viridis").color(1.0),
            [0.993248, 0.906157, 0.143936],
            1e-6
        ));
        assert!(close(
            tf("viridis").color(128.0 / 255.0),
            [0.127568, 0.566949, 0.550556],
            3e-3
        ));
        assert!(close(
            tf("plasma").color(1.0),
            [0.940015, 0.975158, 0.131326],
            1e-6
        ));
        assert!(close(
            tf("inferno").color(1.0),
            [0.988362, 0.998364, 0.644924],
            1e-6
        ));
        assert!(close(
            tf("cividis").color(1.0),
            [0.995737, 0.909344, 0.217772],
            1e-6
        ));
        // thermal: dark blue, through purple and red, to yellow.
        let t = tf("thermal");
        let [r0, _, b0] = t.color(0.0);
        assert!(b0 > r0);
        let [r1, g1, b1] = t.color(1.0);
        assert!(r1 > 0.85 && g1 > 0.9 && b1 < 0.4);
        assert_eq!(tf("grayscale").color(0.25), [0.25; 3]);
    }

    #[test]
    fn max_opacity_in_is_exact_on_a_piecewise_ramp() {
        let tf = ramp_tf();
        assert_eq!(tf.max_opacity_in(0.0, 5.0), 0.4);
        assert_eq!(tf.max_opacity_in(5.0, 0.0), 0.4);
        assert_eq!(tf.max_opacity_in(2.0, 15.0), 0.8); // control point inside
        assert!((tf.max_opacity_in(12.5, 17.5) - 0.65).abs() < 1e-6); // descending side
        assert_eq!(tf.max_opacity_in(21.0, 29.0), 0.2); // flat
        assert_eq!(tf.max_opacity_in(25.0, 30.0), 0.6); // step reached at the end
        assert_eq!(tf.max_opacity_in(-1e9, -1.0), 0.0); // clamped: below the range
        assert!(tf.is_transparent_in(-5.0, 0.0));
        assert!(!tf.is_transparent_in(-5.0, 1e-3));
        assert_eq!(tf.max_opacity_in(f64::NAN, 1.0), 0.8);
        assert_eq!(tf.max_opacity(), 0.8);

        // Dense check against sampling.
        for (lo, hi) in [(3.0, 27.0), (11.0, 19.0), (19.5, 33.0), (0.0, 40.0)] {
            let sampled = (0..=10_000)
                .map(|i| tf.opacity(lo + (hi - lo) * i as f64 / 10_000.0))
                .fold(0.0f32, f32::max);
            assert!(
                (tf.max_opacity_in(lo, hi) - sampled).abs() < 1e-3,
                "{lo}..{hi}"
            );
        }
    }

    #[test]
    fn lut_matches_function_at_entries_and_bounds_it() {
        let tf = ramp_tf();
        let n = 41; // entries at whole values 0..=40: every control point is on the grid
        let lut = tf.lut(n);
        assert_eq!(lut.len(), n);
        for (i, e) in lut.iter().enumerate() {
            assert_eq!(*e, tf.sample(i as f32));
        }
        assert_eq!(lut_coord(0.0, tf.range(), n), 0.0);
        assert_eq!(lut_coord(40.0, tf.range(), n), 40.0);
        assert_eq!(lut_coord(-3.0, tf.range(), n), 0.0);
        assert_eq!(lut_coord(1e30, tf.range(), n), 40.0);
        assert!(lut_coord(f32::NAN, tf.range(), n).is_nan());
        // Exact between grid points too where the function is linear across the cell; the
        // cell [29, 30] holds the step, which the table can only ramp.
        for v in [0.25f32, 7.5, 12.3, 28.5, 35.0] {
            let a = lut_sample(&lut, lut_coord(v, tf.range(), n));
            let b = tf.sample(v);
            assert!((a[3] - b[3]).abs() < 1e-5, "{v}: {a:?} {b:?}");
        }
        // The table bound covers the table's values and the exact bound.
        let coarse = tf.lut(5); // entries 0, 10, 20, 30, 40
        let m = max_opacity_in_lut(&coarse, tf.range(), 21.0, 22.0);
        assert_eq!(m, 0.6); // entry at 30 holds the post-step 0.6
        assert!(m >= tf.max_opacity_in(21.0, 22.0));
    }

    #[test]
    fn lut_coord_keeps_precision_for_offset_ranges() {
        let range = (271.0, 305.0);
        let c = lut_coord(288.0, range, 1025);
        assert!((c - 512.0).abs() < 1e-3, "{c}");
    }

    #[test]
    fn opacity_string_parse_errors() {
        let ok = parse_opacity_points(" -2:0, 10:0.02 ,30:1").unwrap();
        assert_eq!(ok.len(), 3);
        assert_eq!((ok[0].x, ok[1].alpha), (-2.0, 0.02));
        for (text, needle, item) in [
            ("", "no points", None),
            ("1:0.5,", "item 2 is empty", Some(2)),
            ("1:0.5,2", "not VALUE:ALPHA", Some(2)),
            ("x:0.5", "value \"x\" is not a number", Some(1)),
            ("1:half", "opacity \"half\" is not a number", Some(1)),
            ("1:1.5", "outside [0, 1]", Some(1)),
            ("1:-0.1", "outside [0, 1]", Some(1)),
            ("5:0.1,4:0.2", "must not decrease", Some(2)),
            ("inf:0.1", "not finite", Some(1)),
        ] {
            let err = parse_opacity_points(text).unwrap_err();
            let msg = err.to_string();
            assert!(msg.contains(needle), "{text:?}: {msg}");
            match err {
                TransferError::Opacity { item: i, .. } => assert_eq!(i, item, "{text:?}"),
                other => panic!("{other}"),
            }
        }
    }

    #[test]
    fn default_opacity_is_a_low_ramp() {
        let tf = TransferFunction::from_colormap(&builtin("viridis").unwrap(), (-2.0, 30.0), None)
            .unwrap();
        assert_eq!(tf.opacity(-2.0), 0.0);
        assert_eq!(tf.opacity(30.0), DEFAULT_MAX_OPACITY);
        assert!((tf.opacity(14.0) - DEFAULT_MAX_OPACITY / 2.0).abs() < 1e-7);
        assert_eq!(tf.unit_length(), 1.0);
        assert_eq!(tf.nan_color(), [0.0; 4]);
    }

    #[test]
    fn invalid_construction_is_rejected() {
        let c = builtin("grayscale").unwrap();
        assert!(TransferFunction::from_colormap(&c, (1.0, 1.0), None).is_err());
        assert!(TransferFunction::from_colormap(&c, (0.0, f64::NAN), None).is_err());
        let bad = vec![OpacityPoint { x: 0.0, alpha: 2.0 }];
        assert!(TransferFunction::from_colormap(&c, (0.0, 1.0), Some(bad)).is_err());
        let tf = TransferFunction::from_colormap(&c, (0.0, 1.0), None).unwrap();
        assert!(tf.clone().with_unit_length(0.0).is_err());
        assert_eq!(tf.with_unit_length(2.0).unwrap().unit_length(), 2.0);
    }

    #[test]
    fn opacity_correction_is_accurate_for_tiny_alpha() {
        let a0 = 1e-7;
        let a = corrected_opacity(a0, 0.5);
        let exact = 1.0 - (1.0 - a0).powf(0.5);
        assert!(((a - exact) / exact).abs() < 1e-9);
        // Two half steps compose to one full step.
        let two = 1.0 - (1.0 - a) * (1.0 - a);
        assert!(((two - a0) / a0).abs() < 1e-9);
        assert_eq!(corrected_opacity(1.0, 0.1), 1.0);
        assert_eq!(corrected_opacity(0.5, 0.0), 0.0);
        assert!((optical_depth(0.5, 2.0) - 2.0 * std::f64::consts::LN_2).abs() < 1e-15);
    }
}
