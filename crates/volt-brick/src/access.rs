//! Random access to the voxels of a `.volt` level, through decoded bricks (used by `verify`
//! and `extract`).

use std::collections::HashMap;

use volt_format::{DType, FormatError, VoltIndex};

use crate::voxel::Voxel;

/// Rounds `v` to the stored type exactly as the pipeline does (see [`Voxel::from_f64`]).
pub fn round_to(dt: DType, v: f64) -> f64 {
    match dt {
        DType::U8 => u8::from_f64(v) as f64,
        DType::U16 => u16::from_f64(v) as f64,
        DType::I16 => i16::from_f64(v) as f64,
        DType::U32 => u32::from_f64(v) as f64,
        DType::F32 => v as f32 as f64,
        DType::F64 => v,
    }
}

/// Decoded bricks as f64 values (NaN = missing: NaN in float files, the missing code in
/// integer files that have one), cached by node.
pub struct BrickCache<'a> {
    bytes: &'a [u8],
    idx: &'a VoltIndex,
    map: HashMap<u32, Vec<f64>>,
    scratch: Vec<u8>,
    cap: usize,
}

impl<'a> BrickCache<'a> {
    /// A cache holding at most `cap` bricks (cleared when full).
    pub fn new(bytes: &'a [u8], idx: &'a VoltIndex, cap: usize) -> Self {
        BrickCache {
            bytes,
            idx,
            map: HashMap::new(),
            scratch: Vec::new(),
            cap,
        }
    }

    /// The decoded voxels of brick `node`.
    pub fn get(&mut self, node: u32) -> Result<&[f64], FormatError> {
        if !self.map.contains_key(&node) {
            if self.map.len() >= self.cap {
                self.map.clear();
            }
            self.idx.decode_brick(self.bytes, node, &mut self.scratch)?;
            let dt = self.idx.meta.stored_dtype;
            let n = self.idx.geometry.brick_voxels();
            // The file's missing code (quantised files with missing voxels) is missing.
            let code = self.idx.meta.missing_code().map(|c| c as f64);
            let v: Vec<f64> = (0..n)
                .map(|i| {
                    let v = dt.read_f64(&self.scratch, i);
                    if Some(v) == code {
                        f64::NAN
                    } else {
                        v
                    }
                })
                .collect();
            self.map.insert(node, v);
        }
        Ok(&self.map[&node])
    }

    /// Voxel `p` (level coordinates, inside the level) of level `l`, read from its owning brick.
    pub fn voxel(&mut self, l: usize, p: [u64; 3]) -> Result<f64, FormatError> {
        let g = &self.idx.geometry;
        let c = g.core() as u64;
        let b = g.brick as usize;
        let gh = g.ghost as u64;
        let owner = p.map(|v| v / c);
        let node = g
            .node_index(l, owner)
            .ok_or_else(|| FormatError::Misuse(format!("voxel {p:?} is outside level {l}")))?;
        let loc = [0, 1, 2].map(|a| (p[a] - owner[a] * c + gh) as usize);
        Ok(self.get(node)?[(loc[2] * b + loc[1]) * b + loc[0]])
    }
}
