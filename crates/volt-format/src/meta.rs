//! The JSON metadata block: what the volume is and where it came from.

use serde::{Deserialize, Serialize};

use crate::dtype::DType;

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

/// The metadata block. Unknown fields are kept out of the way of older readers: a newer minor
/// version may add fields, which this version ignores.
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
