//! `verify`: checksums and the structural invariants of a `.volt` file.
//!
//! 1. every payload matches its checksum;
//! 2. every voxel of every level is covered by exactly one brick core;
//! 3. every ghost voxel (and every core voxel past the level's extent) equals the voxel of the
//!    same level it replicates: the neighbour's core voxel, or the clamped edge voxel;
//! 4. every voxel of a coarser level is the mask-aware mean of its children, rounded as the
//!    stored type rounds.
//!
//! Missing voxels are NaN in float files and `quantization.missing_code` in integer files that
//! have one (both compared as NaN): a coarse voxel must be missing exactly when all its children
//! are, and the stored min/max must be those of the valid voxels.
//!
//! Bricks are read whole, through one [`BrickCache`] per worker in the stored type: a brick's
//! ghosts are compared run by run with the bricks they replicate (27 when the ghost is no
//! wider than the core), and a coarse brick's means are recomputed from its children's cores
//! gathered into one block.

use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;
use volt_format::{DType, FormatError, Geometry, VoltIndex};

use crate::access::{round_to, BrickCache};
use crate::voxel::Voxel;

/// A failed invariant.
#[derive(Debug, Clone, thiserror::Error)]
#[error("brick {node} (level {level}, brick {coord:?}): {message}")]
pub struct VerifyError {
    /// Node (brick) index.
    pub node: u32,
    /// Its level.
    pub level: u8,
    /// Its brick coordinate.
    pub coord: [u32; 3],
    /// What is wrong.
    pub message: String,
}

/// What was checked.
#[derive(Debug, Clone, Default)]
pub struct VerifyReport {
    /// Bricks checked.
    pub bricks: u64,
    /// Ghost voxels compared.
    pub ghost_voxels: u64,
    /// Coarse voxels recomputed from their children.
    pub parent_voxels: u64,
}

fn failure(g: &Geometry, node: u32, message: String) -> VerifyError {
    let n = g.nodes[node as usize];
    VerifyError {
        node,
        level: n.level,
        coord: n.coord,
        message,
    }
}

fn same(a: f64, b: f64) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}

/// Checks every invariant; returns the first failing brick (lowest node index).
pub fn verify(bytes: &[u8], idx: &VoltIndex) -> Result<VerifyReport, VerifyError> {
    verify_with_progress(bytes, idx, &|_, _| {})
}

/// [`verify`], calling `progress(bricks checked, bricks)` as it goes (from worker threads).
pub fn verify_with_progress(
    bytes: &[u8],
    idx: &VoltIndex,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<VerifyReport, VerifyError> {
    let g = &idx.geometry;
    let err = |node: u32, message: String| failure(g, node, message);
    // coverage: per level, the brick grid is exactly ceil(level dims / core), each brick once
    for (l, lv) in g.levels.iter().enumerate() {
        let c = g.core() as u64;
        for a in 0..3 {
            if lv.bricks[a] != lv.dims[a].div_ceil(c) {
                return Err(err(
                    lv.first_node,
                    format!("level {l} brick grid does not cover the level"),
                ));
            }
        }
    }
    match idx.meta.stored_dtype {
        DType::U8 => verify_typed::<u8>(bytes, idx, progress),
        DType::U16 => verify_typed::<u16>(bytes, idx, progress),
        DType::I16 => verify_typed::<i16>(bytes, idx, progress),
        DType::U32 => verify_typed::<u32>(bytes, idx, progress),
        DType::F32 => verify_typed::<f32>(bytes, idx, progress),
        DType::F64 => verify_typed::<f64>(bytes, idx, progress),
    }
}

fn verify_typed<T: Voxel>(
    bytes: &[u8],
    idx: &VoltIndex,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<VerifyReport, VerifyError> {
    let g = &idx.geometry;
    let err = |node: u32, message: String| failure(g, node, message);
    // One worker (cache and buffers) per rayon job, kept across the job's run of consecutive
    // nodes: nodes are numbered breadth-first with siblings together, so consecutive bricks of
    // a level are spatial neighbours and share most of their neighbourhoods. With a fresh
    // cache per brick, each brick was decoded once per neighbour reading its ghosts (27 times)
    // and once more for its parent's means.
    let cap = cache_bricks(g.brick_voxels() * std::mem::size_of::<T>());
    let total = g.nodes.len() as u64;
    let done = AtomicU64::new(0);
    let results: Vec<Result<(u64, u64), VerifyError>> = (0..g.nodes.len() as u32)
        .into_par_iter()
        .with_min_len(16)
        .map_init(
            || BrickCache::<T>::new(bytes, idx, cap).map(Worker::new),
            |w, i| {
                let r = match w {
                    Ok(w) => check_brick(w, idx, i),
                    Err(e) => Err(e.to_string()),
                };
                progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
                r.map_err(|m| err(i, m))
            },
        )
        .collect();
    let mut rep = VerifyReport {
        bricks: g.nodes.len() as u64,
        ..Default::default()
    };
    for r in results {
        let (gh, pa) = r?;
        rep.ghost_voxels += gh;
        rep.parent_voxels += pa;
    }
    Ok(rep)
}

/// Bricks each verifying worker keeps decoded: about 128 MiB of them (512 bricks of 64³ u8,
/// 128 of f32), and at least a brick's neighbourhood (27, with the usual ghost no wider than
/// the core) and its children (8) whatever the brick size. Per worker, so verify holds that times the thread count.
fn cache_bricks(brick_bytes: usize) -> usize {
    ((128usize << 20) / brick_bytes.max(1)).max(36)
}

/// What one verifying worker keeps from brick to brick.
struct Worker<'a, T> {
    cache: BrickCache<'a, T>,
    /// The brick being checked, as f64 (NaN for missing).
    own: Vec<f64>,
    /// The finer level's voxels under a coarse brick's core, as stored.
    children: Vec<T>,
}

impl<'a, T: Voxel> Worker<'a, T> {
    fn new(cache: BrickCache<'a, T>) -> Self {
        Worker {
            cache,
            own: Vec::new(),
            children: Vec::new(),
        }
    }
}

fn fe(e: FormatError) -> String {
    e.to_string()
}

fn check_brick<T: Voxel>(w: &mut Worker<T>, idx: &VoltIndex, i: u32) -> Result<(u64, u64), String> {
    idx.verify_brick(w.cache.bytes(), i).map_err(fe)?;
    check_invariants(w, idx, i)
}

/// Invariants 3 and 4 and the statistics of brick `i` (its checksum aside).
///
/// Neighbours and children are read a brick at a time, not a voxel at a time: looking each
/// voxel's owner up (a hash per voxel) was two thirds of verify's time.
fn check_invariants<T: Voxel>(
    w: &mut Worker<T>,
    idx: &VoltIndex,
    i: u32,
) -> Result<(u64, u64), String> {
    let Worker {
        cache,
        own,
        children,
    } = w;
    let val = value_of::<T>(idx);
    own.clear();
    own.extend(cache.get(i).map_err(fe)?.iter().map(|&v| val(v)));
    let e = &idx.bricks[i as usize];
    // the stored statistics bound every stored voxel
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &v in own.iter() {
        if !v.is_nan() {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    if lo <= hi && !(same(lo, e.stats.min) && same(hi, e.stats.max)) {
        return Err(format!(
            "stored min/max {}/{} differ from the payload's {lo}/{hi}",
            e.stats.min, e.stats.max
        ));
    }
    let ghosts = check_ghosts(cache, idx, i, own)?;
    let parents = check_means(cache, children, idx, i, own)?;
    Ok((ghosts, parents))
}

/// A stored voxel as f64: NaN for missing (NaN in float files, the missing code in integer
/// files that have one).
fn value_of<T: Voxel>(idx: &VoltIndex) -> impl Fn(T) -> f64 + Copy {
    let code = idx.meta.missing_code().map(|c| c as f64);
    move |v: T| {
        let x = v.to_f64();
        if Some(x) == code {
            f64::NAN
        } else {
            x
        }
    }
}

/// Every stored voxel outside the brick's own core (ghosts, and core voxels past the level's
/// extent) against the voxel of the level it replicates; the first wrong one in storage order
/// is named.
fn check_ghosts<T: Voxel>(
    cache: &mut BrickCache<T>,
    idx: &VoltIndex,
    i: u32,
    own: &[f64],
) -> Result<u64, String> {
    let g = &idx.geometry;
    let node = g.nodes[i as usize];
    let l = node.level as usize;
    let lv = &g.levels[l];
    let b = g.brick as usize;
    let c = g.core() as u64;
    let gh = g.ghost as u64;
    // Per axis and stored index: the (clamped) level voxel replicated, and whether the index
    // is inside the brick's own core. The owners of the replicated voxels grow with the index,
    // so they fall into runs (three per axis when the ghost is no wider than the core).
    let mut src = [vec![0u64; b], vec![0u64; b], vec![0u64; b]];
    let mut inner = [vec![false; b], vec![false; b], vec![false; b]];
    let mut runs: [Vec<(usize, usize, u64)>; 3] = Default::default();
    for a in 0..3 {
        for loc in 0..b {
            let p = (node.coord[a] as u64 * c + loc as u64) as i64 - gh as i64;
            inner[a][loc] = loc as u64 >= gh && (loc as u64) < gh + c && p < lv.dims[a] as i64;
            src[a][loc] = p.clamp(0, lv.dims[a] as i64 - 1) as u64;
            let owner = src[a][loc] / c;
            match runs[a].last_mut() {
                Some(r) if r.2 == owner => r.1 = loc + 1,
                _ => runs[a].push((loc, loc + 1, owner)),
            }
        }
    }
    // (storage index, stored coordinate, level voxel, wanted, stored) of the first mismatch
    type Bad = (usize, [usize; 3], [u64; 3], f64, f64);
    let mut first: Option<Bad> = None;
    let val = value_of::<T>(idx);
    let mut ghosts = 0u64;
    for &(z0, z1, oz) in &runs[2] {
        for &(y0, y1, oy) in &runs[1] {
            for &(x0, x1, ox) in &runs[0] {
                let owner = [ox, oy, oz];
                let n = g.node_index(l, owner).ok_or_else(|| {
                    format!("the level-{l} brick {owner:?} its ghosts replicate does not exist")
                })?;
                let nb = cache.get(n).map_err(fe)?;
                'run: for z in z0..z1 {
                    for y in y0..y1 {
                        if inner[2][z] && inner[1][y] && (x0..x1).all(|x| inner[0][x]) {
                            continue;
                        }
                        for x in x0..x1 {
                            if inner[2][z] && inner[1][y] && inner[0][x] {
                                continue;
                            }
                            let p = [src[0][x], src[1][y], src[2][z]];
                            let q = [0, 1, 2].map(|a| (p[a] - owner[a] * c + gh) as usize);
                            let want = val(nb[(q[2] * b + q[1]) * b + q[0]]);
                            let at = (z * b + y) * b + x;
                            let got = own[at];
                            if !same(want, got) {
                                if first.is_none_or(|f| at < f.0) {
                                    first = Some((at, [x, y, z], p, want, got));
                                }
                                // later voxels of this run come after it in storage order
                                break 'run;
                            }
                            ghosts += 1;
                        }
                    }
                }
            }
        }
    }
    match first {
        Some((_, loc, p, want, got)) => Err(format!(
            "stored voxel {loc:?} is {got}, but the level-{l} voxel {p:?} it replicates is {want}"
        )),
        None => Ok(ghosts),
    }
}

/// Every core voxel of a coarse brick against the mask-aware mean of its children, rounded
/// as the stored type rounds; the first wrong one (z, y, x order) is named. The children are
/// summed in the order the pipeline sums them.
fn check_means<T: Voxel>(
    cache: &mut BrickCache<T>,
    children: &mut Vec<T>,
    idx: &VoltIndex,
    i: u32,
    own: &[f64],
) -> Result<u64, String> {
    let g = &idx.geometry;
    let node = g.nodes[i as usize];
    let l = node.level as usize;
    if l == 0 {
        return Ok(0);
    }
    let lv = &g.levels[l];
    let cl = &g.levels[l - 1];
    let b = g.brick as usize;
    let c = g.core() as u64;
    let gh = g.ghost as u64;
    let halve = [0, 1, 2].map(|a| cl.scale_log2[a] < lv.scale_log2[a]);
    let r = g.node_core_range(i);
    // The finer level's voxels under the core, [lo, hi) per axis, gathered from the core
    // rows of the (up to 8) bricks that own them.
    let lo = [0, 1, 2].map(|a| if halve[a] { 2 * r[a].start } else { r[a].start });
    let hi = [0, 1, 2].map(|a| {
        if halve[a] {
            (2 * r[a].end).min(cl.dims[a])
        } else {
            r[a].end.min(cl.dims[a])
        }
    });
    if (0..3).any(|a| lo[a] >= hi[a]) {
        return Err(format!(
            "level {l} has no level-{} voxels under this brick",
            l - 1
        ));
    }
    let n = [0, 1, 2].map(|a| (hi[a] - lo[a]) as usize);
    children.clear();
    children.resize(n[0] * n[1] * n[2], T::default());
    for oz in lo[2] / c..=(hi[2] - 1) / c {
        for oy in lo[1] / c..=(hi[1] - 1) / c {
            for ox in lo[0] / c..=(hi[0] - 1) / c {
                let o = [ox, oy, oz];
                let kid = g.node_index(l - 1, o).ok_or_else(|| {
                    format!(
                        "the level-{} brick {o:?} under this brick does not exist",
                        l - 1
                    )
                })?;
                let kb = cache.get(kid).map_err(fe)?;
                let s = [0, 1, 2].map(|a| lo[a].max(o[a] * c));
                let t = [0, 1, 2].map(|a| hi[a].min((o[a] + 1) * c));
                let len = (t[0] - s[0]) as usize;
                for z in s[2]..t[2] {
                    for y in s[1]..t[1] {
                        let from =
                            (((z - o[2] * c + gh) as usize * b + (y - o[1] * c + gh) as usize) * b)
                                + (s[0] - o[0] * c + gh) as usize;
                        let to = ((z - lo[2]) as usize * n[1] + (y - lo[1]) as usize) * n[0]
                            + (s[0] - lo[0]) as usize;
                        children[to..to + len].copy_from_slice(&kb[from..from + len]);
                    }
                }
            }
        }
    }
    // Per axis and coarse voxel: its first child's index in `children`, and 1 or 2 children.
    let kids = |a: usize| -> Vec<(usize, usize)> {
        r[a].clone()
            .map(|p| {
                if halve[a] {
                    let k = if 2 * p + 1 < cl.dims[a] { 2 } else { 1 };
                    ((2 * p - lo[a]) as usize, k)
                } else {
                    ((p - lo[a]) as usize, 1)
                }
            })
            .collect()
    };
    let (kx, ky, kz) = (kids(0), kids(1), kids(2));
    let dt = idx.meta.stored_dtype;
    let val = value_of::<T>(idx);
    let mut means = 0u64;
    for (z, &(cz, nz)) in r[2].clone().zip(&kz) {
        for (y, &(cy, ny)) in r[1].clone().zip(&ky) {
            for (x, &(cx, nx)) in r[0].clone().zip(&kx) {
                let (mut sum, mut k) = (0.0f64, 0u32);
                for zz in cz..cz + nz {
                    for yy in cy..cy + ny {
                        let row = (zz * n[1] + yy) * n[0];
                        for &v in &children[row + cx..row + cx + nx] {
                            let v = val(v);
                            if !v.is_nan() {
                                sum += v;
                                k += 1;
                            }
                        }
                    }
                }
                let want = if k == 0 {
                    f64::NAN
                } else {
                    round_to(dt, sum / k as f64)
                };
                let p = [x, y, z];
                let loc = [0, 1, 2].map(|a| (p[a] - node.coord[a] as u64 * c + gh) as usize);
                let got = own[(loc[2] * b + loc[1]) * b + loc[0]];
                if !same(want, got) {
                    return Err(format!(
                        "level-{l} voxel {p:?} is {got}, but the mask-aware mean of its {k} valid children is {want}"
                    ));
                }
                means += 1;
            }
        }
    }
    Ok(means)
}

#[cfg(test)]
mod tests {
    use std::collections::hash_map::Entry;
    use std::collections::HashMap;

    use volt_format::BrickKind;

    use super::*;
    use crate::ingest::{ingest, IngestOptions};
    use crate::quantize::QuantizeOptions;
    use crate::synth::{Synth, SynthKind};

    /// The invariants checked the plain way, one voxel at a time from its owning brick (what
    /// `verify` did before it read neighbours and children a brick at a time): the oracle the
    /// fast checks must agree with, message for message.
    fn reference(
        bytes: &[u8],
        idx: &VoltIndex,
        i: u32,
        bricks: &mut HashMap<u32, Vec<f64>>,
    ) -> Result<(u64, u64), String> {
        let g = &idx.geometry;
        let dt = idx.meta.stored_dtype;
        let code = idx.meta.missing_code().map(|c| c as f64);
        let decode = |n: u32| -> Result<Vec<f64>, String> {
            let mut raw = Vec::new();
            idx.decode_brick(bytes, n, &mut raw).map_err(fe)?;
            Ok((0..g.brick_voxels())
                .map(|k| {
                    let x = dt.read_f64(&raw, k);
                    if Some(x) == code {
                        f64::NAN
                    } else {
                        x
                    }
                })
                .collect())
        };
        let (c, b, gh) = (g.core() as u64, g.brick as usize, g.ghost as u64);
        let mut voxel = |l: usize, p: [u64; 3]| -> Result<f64, String> {
            let owner = p.map(|v| v / c);
            let n = g.node_index(l, owner).ok_or("outside")?;
            let v = match bricks.entry(n) {
                Entry::Occupied(e) => e.into_mut(),
                Entry::Vacant(e) => e.insert(decode(n)?),
            };
            let q = [0, 1, 2].map(|a| (p[a] - owner[a] * c + gh) as usize);
            Ok(v[(q[2] * b + q[1]) * b + q[0]])
        };
        let node = g.nodes[i as usize];
        let l = node.level as usize;
        let lv = &g.levels[l];
        let own = decode(i)?;
        let e = &idx.bricks[i as usize];
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &v in &own {
            if !v.is_nan() {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
        if lo <= hi && !(same(lo, e.stats.min) && same(hi, e.stats.max)) {
            return Err(format!(
                "stored min/max {}/{} differ from the payload's {lo}/{hi}",
                e.stats.min, e.stats.max
            ));
        }
        let (b, c, gh) = (b as i64, c as i64, gh as i64);
        let mut ghosts = 0u64;
        for kz in 0..b {
            for jy in 0..b {
                for ix in 0..b {
                    let loc = [ix, jy, kz];
                    let inner = (0..3).all(|a| {
                        let p = node.coord[a] as i64 * c - gh + loc[a];
                        loc[a] >= gh && loc[a] < gh + c && p < lv.dims[a] as i64
                    });
                    if inner {
                        continue;
                    }
                    let p = [0, 1, 2].map(|a| {
                        (node.coord[a] as i64 * c - gh + loc[a]).clamp(0, lv.dims[a] as i64 - 1)
                            as u64
                    });
                    let want = voxel(l, p)?;
                    let got = own[((kz * b + jy) * b + ix) as usize];
                    if !same(want, got) {
                        return Err(format!(
                            "stored voxel {loc:?} is {got}, but the level-{l} voxel {p:?} it replicates is {want}"
                        ));
                    }
                    ghosts += 1;
                }
            }
        }
        let mut parents = 0u64;
        if l > 0 {
            let cl = &g.levels[l - 1];
            let halve = [0, 1, 2].map(|a| cl.scale_log2[a] < lv.scale_log2[a]);
            let r = g.node_core_range(i);
            for z in r[2].clone() {
                for y in r[1].clone() {
                    for x in r[0].clone() {
                        let p = [x, y, z];
                        let kids = |a: usize| -> Vec<u64> {
                            if halve[a] {
                                [2 * p[a], 2 * p[a] + 1]
                                    .into_iter()
                                    .filter(|&q| q < cl.dims[a])
                                    .collect()
                            } else {
                                vec![p[a]]
                            }
                        };
                        let (mut sum, mut n) = (0.0f64, 0u32);
                        for &zz in &kids(2) {
                            for &yy in &kids(1) {
                                for &xx in &kids(0) {
                                    let v = voxel(l - 1, [xx, yy, zz])?;
                                    if !v.is_nan() {
                                        sum += v;
                                        n += 1;
                                    }
                                }
                            }
                        }
                        let want = if n == 0 {
                            f64::NAN
                        } else {
                            round_to(dt, sum / n as f64)
                        };
                        let loc = [0, 1, 2]
                            .map(|a| (p[a] as i64 - node.coord[a] as i64 * c + gh) as usize);
                        let got = own[(loc[2] * b as usize + loc[1]) * b as usize + loc[0]];
                        if !same(want, got) {
                            return Err(format!(
                                "level-{l} voxel {p:?} is {got}, but the mask-aware mean of its {n} valid children is {want}"
                            ));
                        }
                        parents += 1;
                    }
                }
            }
        }
        Ok((ghosts, parents))
    }

    fn fast<T: Voxel>(bytes: &[u8], idx: &VoltIndex) -> Vec<Result<(u64, u64), String>> {
        // a small cache, so that eviction runs too
        let mut w = Worker::new(BrickCache::<T>::new(bytes, idx, 9).unwrap());
        (0..idx.geometry.nodes.len() as u32)
            .map(|i| check_invariants(&mut w, idx, i))
            .collect()
    }

    /// The brick-at-a-time checks give exactly the per-voxel oracle's result (counts, or the
    /// first wrong voxel's message) for every brick, on intact files and after corrupting
    /// voxels (ghosts and cores), with NaN land, partial bricks, axes that stop halving
    /// (the ocean's 30 layers), odd cores, ghosts wider than the core, integer types and a
    /// quantised file's missing code.
    #[test]
    fn brick_at_a_time_checks_equal_the_per_voxel_oracle() {
        let dir = tempfile::tempdir().unwrap();
        // (kind, dims, source type, brick, ghost, quantised to)
        let cases = [
            (
                SynthKind::Ocean,
                [70u64, 50, 30],
                DType::F32,
                16u32,
                2u32,
                None,
            ),
            (SynthKind::Spheres, [43, 37, 29], DType::U16, 16, 2, None),
            // f64: sums of f64 children round, so the order of summation shows
            (SynthKind::Ocean, [70, 50, 30], DType::F64, 16, 2, None),
            // odd cores (11): a coarse voxel's two children in different bricks
            (SynthKind::Ocean, [70, 50, 30], DType::F64, 15, 2, None),
            (SynthKind::Spheres, [43, 37, 29], DType::U16, 15, 2, None),
            // ghosts wider than the core: more than three runs per axis
            (SynthKind::Spheres, [23, 19, 17], DType::U16, 16, 6, None),
            // u8 codes with 255 for missing (the land), and empty bricks
            (
                SynthKind::Ocean,
                [70, 50, 30],
                DType::F32,
                16,
                2,
                Some(DType::U8),
            ),
        ];
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        for (n, (kind, dims, source, brick, ghost, quantize)) in cases.into_iter().enumerate() {
            let out = dir.path().join(format!("{n}.volt"));
            let src = Synth::new(kind, dims, source, 3).unwrap();
            let opts = IngestOptions {
                brick,
                ghost,
                quantize: quantize.map(|dtype| QuantizeOptions { dtype, range: None }),
                ..IngestOptions::default()
            };
            ingest(Box::new(src), &out, &opts, &|_, _| {}).unwrap();
            let dt = quantize.unwrap_or(source);
            let kind = format!("{kind:?} {dt} brick {brick} ghost {ghost}");
            let bytes = std::fs::read(&out).unwrap();
            let idx = VoltIndex::parse(&bytes).unwrap();
            let run = |bytes: &[u8]| -> (Vec<_>, Vec<_>) {
                let mut decoded = HashMap::new();
                let want: Vec<_> = (0..idx.geometry.nodes.len() as u32)
                    .map(|i| reference(bytes, &idx, i, &mut decoded))
                    .collect();
                let got = match dt {
                    DType::U8 => fast::<u8>(bytes, &idx),
                    DType::U16 => fast::<u16>(bytes, &idx),
                    DType::F32 => fast::<f32>(bytes, &idx),
                    DType::F64 => fast::<f64>(bytes, &idx),
                    _ => unreachable!("no case of {dt}"),
                };
                (want, got)
            };
            let (want, got) = run(&bytes);
            assert!(want.iter().all(|r| r.is_ok()), "{kind}: {want:?}");
            assert_eq!(got, want, "{kind} intact");
            assert!(
                idx.geometry.levels.len() >= 3,
                "{kind}: coarse levels to check"
            );
            let data: Vec<usize> = (0..idx.bricks.len())
                .filter(|&i| idx.bricks[i].kind == BrickKind::Data)
                .collect();
            let s = dt.size();
            let mut caught = 0;
            let trials = 24;
            for _ in 0..trials {
                // three voxels of one brick: which wrong voxel comes first is checked too
                let i = data[(next() % data.len() as u64) as usize];
                let mut bad = bytes.clone();
                for _ in 0..3 {
                    let k = (next() % idx.geometry.brick_voxels() as u64) as usize;
                    let at = idx.bricks[i].offset as usize + k * s;
                    match dt {
                        DType::F32 => {
                            let v = f32::from_le_bytes(bad[at..at + 4].try_into().unwrap());
                            let w = if v.is_nan() { 1.5 } else { v * 0.5 + 0.75 };
                            bad[at..at + 4].copy_from_slice(&w.to_le_bytes());
                        }
                        DType::F64 => {
                            let v = f64::from_le_bytes(bad[at..at + 8].try_into().unwrap());
                            let w = if v.is_nan() { 1.5 } else { v * 0.5 + 0.75 };
                            bad[at..at + 8].copy_from_slice(&w.to_le_bytes());
                        }
                        // u8: 255 (missing) and back
                        DType::U8 => bad[at] ^= 0xff,
                        _ => {
                            let v = u16::from_le_bytes([bad[at], bad[at + 1]]);
                            bad[at..at + 2].copy_from_slice(&(v ^ 0x0101).to_le_bytes());
                        }
                    }
                }
                let (want, got) = run(&bad);
                assert_eq!(got, want, "{kind}: voxels of brick {i} changed");
                caught += want.iter().any(|r| r.is_err()) as usize;
            }
            assert!(
                caught > trials / 2,
                "{kind}: only {caught} of {trials} corruptions seen"
            );
        }
    }
}
