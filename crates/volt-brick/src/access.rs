//! Decoded bricks of a `.volt` file, whole, in a least-recently-used cache (used by `verify`),
//! and the stored types' rounding.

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

/// Decoded bricks of a file stored as `T`, cached by node, least recently used evicted first.
/// Kept in the stored type, not widened: 8× more u8 bricks fit the same memory, and widening
/// every decode was most of what a decode cost.
pub struct BrickCache<'a, T> {
    bytes: &'a [u8],
    idx: &'a VoltIndex,
    /// Decoded voxels and the tick of their last use.
    map: HashMap<u32, (Vec<T>, u64)>,
    scratch: Vec<u8>,
    cap: usize,
    tick: u64,
    /// Bricks decoded so far (misses).
    pub decoded: u64,
}

impl<'a, T: Voxel> BrickCache<'a, T> {
    /// A cache holding at most `cap` (≥ 1) bricks of a file whose stored type is `T`.
    pub fn new(bytes: &'a [u8], idx: &'a VoltIndex, cap: usize) -> Result<Self, FormatError> {
        if idx.meta.stored_dtype != T::DTYPE {
            return Err(FormatError::Misuse(format!(
                "a cache of {} bricks for a file stored as {}",
                T::DTYPE,
                idx.meta.stored_dtype
            )));
        }
        Ok(BrickCache {
            bytes,
            idx,
            map: HashMap::new(),
            scratch: Vec::new(),
            cap: cap.max(1),
            tick: 0,
            decoded: 0,
        })
    }

    /// The decoded voxels of brick `node` (as stored: the missing code of a quantised file is
    /// returned as it is).
    pub fn get(&mut self, node: u32) -> Result<&[T], FormatError> {
        self.tick += 1;
        let tick = self.tick;
        if let Some(e) = self.map.get_mut(&node) {
            e.1 = tick;
        } else {
            // The evicted brick's buffer is reused (same length: no zeroing, no fresh pages).
            let mut v = Vec::new();
            if self.map.len() >= self.cap {
                let old = self.map.iter().min_by_key(|(_, e)| e.1).map(|(&k, _)| k);
                if let Some((buf, _)) = old.and_then(|k| self.map.remove(&k)) {
                    v = buf;
                }
            }
            self.idx.decode_brick(self.bytes, node, &mut self.scratch)?;
            self.decoded += 1;
            from_le(self.idx.meta.stored_dtype, &self.scratch, &mut v);
            self.map.insert(node, (v, tick));
        }
        Ok(&self.map[&node].0)
    }

    /// The file's bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }
}

/// The little-endian voxels `bytes` of type `dt` (`T`'s) into `out`.
fn from_le<T: Voxel>(dt: DType, bytes: &[u8], out: &mut Vec<T>) {
    debug_assert_eq!(dt.size(), std::mem::size_of::<T>());
    let n = bytes.len() / dt.size();
    if out.len() != n {
        out.clear();
        out.resize(n, T::default());
    }
    if cfg!(target_endian = "little") {
        bytemuck::cast_slice_mut::<T, u8>(out).copy_from_slice(&bytes[..n * dt.size()]);
    } else {
        // exact: every stored value is one of T's
        for (k, o) in out.iter_mut().enumerate() {
            *o = T::from_f64(dt.read_f64(bytes, k));
        }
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
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let fresh = || BrickCache::<f32>::new(&bytes, &idx, 8).unwrap();
        let want_a = bits(fresh().get(a).unwrap());
        let want_b = bits(fresh().get(b).unwrap());
        assert!(
            BrickCache::<u8>::new(&bytes, &idx, 8).is_err(),
            "an f32 file read as u8"
        );
        let mut cache = BrickCache::<f32>::new(&bytes, &idx, 2).unwrap();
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
