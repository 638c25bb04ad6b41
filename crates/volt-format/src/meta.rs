//! The JSON metadata block: what the volume is and where it came from.

use serde::{Deserialize, Serialize};

use crate::dtype::DType;
use crate::error::{FormatError, Result};
use crate::geometry::Geometry;

/// How missing voxels were recognised in the source.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MissingPolicy {
    /// NaN was treated as missing (always true for float sources).
    pub nan: bool,
    /// Source values treated as missing (e.g. 1e20, -999, 9.96921e36). Finite only.
    #[serde(default)]
    pub fill_values: Vec<f64>,
}

/// Linear quantisation of float data into an integer stored type:
/// `value = stored · scale + offset`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quantization {
    /// Multiplier.
    pub scale: f64,
    /// Offset.
    pub offset: f64,
    /// Largest absolute error introduced, in source units.
    pub max_error: f64,
    /// The stored code that marks a missing voxel (format 1.1, `docs/FORMAT.md` §4, §7):
    /// present only when the volume has missing voxels. An integer of the stored type's range,
    /// never the code of a valid voxel. Files with it set header flag
    /// [`crate::table::FLAG_MISSING_CODE`], so that 1.0 readers refuse them rather than read
    /// the code as a value.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub missing_code: Option<i64>,
}

/// Where the volume came from and how it was bricked.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Source file name as given to the tool.
    pub source_name: String,
    /// Source format (`raw`, `nrrd`, `metaimage`, `synth`, …).
    pub source_format: String,
    /// Bytes of the source data on disk (0 for synthetic volumes).
    pub source_size: u64,
    /// Tool and version that wrote the file, e.g. `volt-brick 0.1.0`.
    pub tool: String,
    /// Options the tool ran with.
    #[serde(default)]
    pub options: serde_json::Value,
}

/// The metadata block, stored as one JSON object. A newer minor version may add keys, which this
/// version ignores (they are not kept: re-writing a file drops them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metadata {
    /// Volume extent in voxels (x, y, z); x varies fastest.
    pub dims: [u64; 3],
    /// Voxel type of the source.
    pub source_dtype: DType,
    /// Voxel type of the payloads.
    pub stored_dtype: DType,
    /// Physical size of a voxel along x, y, z.
    pub spacing: [f64; 3],
    /// Physical position of the corner of voxel (0, 0, 0).
    pub origin: [f64; 3],
    /// Stored brick edge `B` (ghosts included).
    pub brick_size: u32,
    /// Ghost border width `G`.
    pub ghost: u32,
    /// Per level (finest first), log2 of the voxel scale along x, y, z.
    pub levels: Vec<[u32; 3]>,
    /// Smallest and largest valid value (absent when no voxel is valid).
    pub value_range: Option<[f64; 2]>,
    /// Number of valid (not missing) level-0 voxels.
    pub valid_voxels: u64,
    /// Missing-value policy.
    pub missing: MissingPolicy,
    /// Quantisation, when float data were stored as integers.
    #[serde(default)]
    pub quantization: Option<Quantization>,
    /// Provenance.
    pub provenance: Provenance,
    /// Axis descriptions (names, units, coordinates) from self-describing sources.
    #[serde(default)]
    pub axes: Option<serde_json::Value>,
}

fn finite(field: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(FormatError::malformed(field, "a finite number", v))
    }
}

/// Fails unless `code` can be the missing code of stored type `dt`: `dt` is an integer type
/// and `code` lies in its range (`docs/FORMAT.md` §4, `quantization.missing_code`).
pub fn check_missing_code(dt: DType, code: i64) -> Result<()> {
    let field = "metadata.quantization.missing_code";
    if dt.is_float() {
        return Err(FormatError::malformed(
            field,
            format!("absent for stored dtype {dt} (NaN marks missing float voxels)"),
            code,
        ));
    }
    let (lo, hi) = dt.limits();
    if !(lo..=hi).contains(&(code as f64)) {
        return Err(FormatError::malformed(
            field,
            format!("a code of stored dtype {dt} ({lo}..={hi}; volt writes {hi})"),
            code,
        ));
    }
    Ok(())
}

impl Metadata {
    /// The stored code of missing voxels (`quantization.missing_code`), if the file has one.
    pub fn missing_code(&self) -> Option<i64> {
        self.quantization.as_ref().and_then(|q| q.missing_code)
    }

    /// Checks the values a reader relies on: spacing finite and positive, origin, value range,
    /// fill values and quantisation finite, a missing code only for an integer stored type and
    /// within its range, `valid_voxels` at most the voxel count. (JSON cannot hold NaN or
    /// infinity, but a `Metadata` built in memory can, and serde_json would write them as
    /// `null`, which no reader accepts.) The writer applies it before writing.
    pub fn validate(&self) -> Result<()> {
        for (axis, (&spacing, &origin)) in ["x", "y", "z"]
            .iter()
            .zip(self.spacing.iter().zip(&self.origin))
        {
            if !(spacing.is_finite() && spacing > 0.0) {
                return Err(FormatError::malformed(
                    format!("metadata.spacing.{axis}"),
                    "finite and > 0",
                    spacing,
                ));
            }
            finite(&format!("metadata.origin.{axis}"), origin)?;
        }
        if let Some([lo, hi]) = self.value_range {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(FormatError::malformed(
                    "metadata.value_range",
                    "finite lo <= hi",
                    format!("[{lo}, {hi}]"),
                ));
            }
        }
        for (k, &v) in self.missing.fill_values.iter().enumerate() {
            finite(&format!("metadata.missing.fill_values[{k}]"), v)?;
        }
        if let Some(q) = &self.quantization {
            if !(q.scale.is_finite() && q.scale != 0.0) {
                return Err(FormatError::malformed(
                    "metadata.quantization.scale",
                    "finite and non-zero",
                    q.scale,
                ));
            }
            finite("metadata.quantization.offset", q.offset)?;
            if !(q.max_error.is_finite() && q.max_error >= 0.0) {
                return Err(FormatError::malformed(
                    "metadata.quantization.max_error",
                    "finite and >= 0",
                    q.max_error,
                ));
            }
            if let Some(code) = q.missing_code {
                check_missing_code(self.stored_dtype, code)?;
            }
        }
        let total = self
            .dims
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d))
            .unwrap_or(u64::MAX);
        if self.valid_voxels > total {
            return Err(FormatError::malformed(
                "metadata.valid_voxels",
                format!("<= {total} (the voxel count)"),
                self.valid_voxels,
            ));
        }
        Ok(())
    }

    /// Checks that `dims`, `brick_size`, `ghost` and `levels` describe geometry `g`.
    pub fn check_geometry(&self, g: &Geometry) -> Result<()> {
        if self.dims != g.dims {
            return Err(FormatError::malformed(
                "metadata.dims",
                format!("{:?}", g.dims),
                format!("{:?}", self.dims),
            ));
        }
        if self.brick_size != g.brick {
            return Err(FormatError::malformed(
                "metadata.brick_size",
                g.brick,
                self.brick_size,
            ));
        }
        if self.ghost != g.ghost {
            return Err(FormatError::malformed(
                "metadata.ghost",
                g.ghost,
                self.ghost,
            ));
        }
        let levels: Vec<[u32; 3]> = g.levels.iter().map(|l| l.scale_log2).collect();
        if levels != self.levels {
            return Err(FormatError::malformed(
                "metadata.levels",
                format!("{levels:?}"),
                format!("{:?}", self.levels),
            ));
        }
        Ok(())
    }
}
