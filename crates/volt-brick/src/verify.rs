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
//! have one ([`BrickCache`] reads both as NaN): a coarse voxel must be missing exactly when all
//! its children are, and the stored min/max must be those of the valid voxels.

use rayon::prelude::*;
use volt_format::{FormatError, VoltIndex};

use crate::access::{round_to, BrickCache};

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

fn same(a: f64, b: f64) -> bool {
    a == b || (a.is_nan() && b.is_nan())
}

/// Checks every invariant; returns the first failing brick (lowest node index).
pub fn verify(bytes: &[u8], idx: &VoltIndex) -> Result<VerifyReport, VerifyError> {
    let g = &idx.geometry;
    let err = |node: u32, message: String| {
        let n = g.nodes[node as usize];
        VerifyError {
            node,
            level: n.level,
            coord: n.coord,
            message,
        }
    };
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
    // One cache per rayon job, kept across the job's run of consecutive nodes: nodes are
    // numbered breadth-first with siblings together, so consecutive bricks of a level are
    // spatial neighbours and share most of their neighbourhoods. With a fresh cache per
    // brick, each brick was decoded once per neighbour reading its ghosts (27 times) and once
    // more for its parent's means.
    let cap = cache_bricks(g.brick_voxels());
    let results: Vec<Result<(u64, u64), VerifyError>> = (0..g.nodes.len() as u32)
        .into_par_iter()
        .with_min_len(16)
        .map_init(
            || BrickCache::new(bytes, idx, cap),
            |cache, i| check_brick(cache, idx, i).map_err(|m| err(i, m)),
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

/// Bricks each verifying worker keeps decoded (as f64): about 128 MiB of them (64 bricks of
/// 64³), and at least a brick's neighbourhood (27) and its children (8) whatever the brick
/// size. Per worker, so verify holds that times the thread count.
fn cache_bricks(brick_voxels: usize) -> usize {
    ((128usize << 20) / (8 * brick_voxels.max(1))).max(36)
}

fn check_brick(cache: &mut BrickCache, idx: &VoltIndex, i: u32) -> Result<(u64, u64), String> {
    let fe = |e: FormatError| e.to_string();
    idx.verify_brick(cache.bytes(), i).map_err(fe)?;
    let g = &idx.geometry;
    let node = g.nodes[i as usize];
    let l = node.level as usize;
    let lv = &g.levels[l];
    let b = g.brick as i64;
    let c = g.core() as i64;
    let gh = g.ghost as i64;
    let own: Vec<f64> = cache.get(i).map_err(fe)?.to_vec();
    let e = &idx.bricks[i as usize];
    // the stored statistics bound every stored voxel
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
                    (node.coord[a] as i64 * c - gh + loc[a]).clamp(0, lv.dims[a] as i64 - 1) as u64
                });
                let want = cache.voxel(l, p).map_err(fe)?;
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
        let dt = idx.meta.stored_dtype;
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
                    let (kx, ky, kz) = (kids(0), kids(1), kids(2));
                    let (mut sum, mut n) = (0.0f64, 0u32);
                    for &zz in &kz {
                        for &yy in &ky {
                            for &xx in &kx {
                                let v = cache.voxel(l - 1, [xx, yy, zz]).map_err(fe)?;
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
                    let loc =
                        [0, 1, 2].map(|a| (p[a] as i64 - node.coord[a] as i64 * c + gh) as usize);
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
