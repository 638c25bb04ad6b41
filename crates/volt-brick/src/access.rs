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
/// integer files that have one), cached by node, least recently used evicted first.
pub struct BrickCache<'a> {
    bytes: &'a [u8],
    idx: &'a VoltIndex,
    /// Decoded voxels and the tick of their last use.
    map: HashMap<u32, (Vec<f64>, u64)>,
    scratch: Vec<u8>,
    cap: usize,
    tick: u64,
    /// Bricks decoded so far (misses).
    pub decoded: u64,
}

impl<'a> BrickCache<'a> {
    /// A cache holding at most `cap` (≥ 1) bricks.
    pub fn new(bytes: &'a [u8], idx: &'a VoltIndex, cap: usize) -> Self {
        BrickCache {
            bytes,
            idx,
            map: HashMap::new(),
            scratch: Vec::new(),
            cap: cap.max(1),
            tick: 0,
            decoded: 0,
        }
    }

    /// The decoded voxels of brick `node`.
    pub fn get(&mut self, node: u32) -> Result<&[f64], FormatError> {
        self.tick += 1;
        let tick = self.tick;
        if let Some(e) = self.map.get_mut(&node) {
            e.1 = tick;
        } else {
            // The evicted brick's buffer is reused: a fresh one is zeroed by the kernel first
            // (a brick is megabytes of f64), most of what a decode costs.
            let mut v = Vec::new();
            if self.map.len() >= self.cap {
                let old = self.map.iter().min_by_key(|(_, e)| e.1).map(|(&k, _)| k);
                if let Some((buf, _)) = old.and_then(|k| self.map.remove(&k)) {
                    v = buf;
                }
            }
            self.idx.decode_brick(self.bytes, node, &mut self.scratch)?;
            self.decoded += 1;
            let dt = self.idx.meta.stored_dtype;
            let n = self.idx.geometry.brick_voxels();
            // The file's missing code (quantised files with missing voxels) is missing.
            let code = self.idx.meta.missing_code().map(|c| c as f64);
            v.clear();
            v.extend((0..n).map(|i| {
                let v = dt.read_f64(&self.scratch, i);
                if Some(v) == code {
                    f64::NAN
                } else {
                    v
                }
            }));
            self.map.insert(node, (v, tick));
        }
        Ok(&self.map[&node].0)
    }

    /// The file's bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::{ingest, IngestOptions};
    use crate::synth::{Synth, SynthKind};

    #[test]
    fn evicts_the_least_recently_used_brick() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("c.volt");
        let src = Synth::new(SynthKind::Ocean, [70, 50, 30], DType::F32, 1).unwrap();
        let opts = IngestOptions {
            brick: 16,
            ..IngestOptions::default()
        };
        ingest(Box::new(src), &out, &opts, &|_, _| {}).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        let idx = VoltIndex::parse(&bytes).unwrap();
        let data: Vec<u32> = (0..idx.bricks.len() as u32)
            .filter(|&i| idx.bricks[i as usize].kind == volt_format::BrickKind::Data)
            .take(3)
            .collect();
        let [a, b, c] = data[..] else {
            panic!("fewer than 3 data bricks")
        };
        // bit patterns: the ocean's land is NaN
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let want_a = bits(BrickCache::new(&bytes, &idx, 8).get(a).unwrap());
        let want_b = bits(BrickCache::new(&bytes, &idx, 8).get(b).unwrap());
        let mut cache = BrickCache::new(&bytes, &idx, 2);
        for n in [a, b, a, c] {
            cache.get(n).unwrap();
        }
        assert_eq!(
            cache.decoded, 3,
            "a was used after b: b is the one evicted for c"
        );
        assert_eq!(
            bits(cache.get(a).unwrap()),
            want_a,
            "a kept, with its values"
        );
        assert_eq!(cache.decoded, 3);
        // b had been evicted; it comes back in c's recycled buffer, holding exactly its voxels
        assert_eq!(bits(cache.get(b).unwrap()), want_b);
        assert_eq!(cache.decoded, 4);
    }
}
