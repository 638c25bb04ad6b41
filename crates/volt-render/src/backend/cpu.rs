//! The reference ray caster: the same page table and traversal as the CUDA kernel, on the CPU.
//!
//! Per pixel: clip the ray to the volume; then kd-restart — descend with
//! [`find_leaf_from`] at the current parameter (from the root, or from the previous leaf's
//! parent when the point is inside it: the same leaf either way), march the leaf's part of the ray (or skip it if the
//! leaf is empty), and restart at its exit. Samples lie on the global grid of
//! [`super::SampleGrid`]; each is interpolated trilinearly inside the leaf's brick, coloured by
//! the LUT and composited front to back with opacity correction and a Kahan-summed optical
//! depth (see [`super`] for the exact scheme). Pixels are rendered in square tiles, one rayon
//! task per band of tiles, so that neighbouring rays share cached bricks.
//!
//! The default path computes in `f32` (positions in `f64`, since a far camera puts the eye
//! 10⁸ voxels away), like the GPU; [`RenderParams::reference`] switches interpolation, LUT
//! and compositing to `f64`. The `f32` path evaluates `log1p`, `expm1` and `exp` with short
//! polynomials (relative error below 2e-7; libm's were a third of the frame time).
//!
//! # Leaf lookup at faces
//! The point at a leaf's exit lies on its face, and `f32` rounding can put it back into the
//! leaf just left. So the lookup point is forced across the faces through which the previous
//! leaf was left (`p = face` going up, the `f32` just below the face going down; the split
//! test is `p ≥ split`), and if the leaf found still ends at or before the current parameter,
//! across that leaf's offending faces too (at most a few retries, counted in
//! [`RenderStats::lookup_retries`]). Rays crossing faces at grazing angles, lying in faces, or
//! starting on them all make progress this way; an iteration cap guarantees termination.
//!
//! # Skipping transparent space inside bricks
//! Beyond empty leaves, the CPU caster steps over runs of macro cells ([`crate::store::CELL`]³
//! stored voxels) whose value range the LUT maps to zero opacity (and that hold no missing
//! voxel, unless missing samples are transparent too), found by a 3D DDA along the ray that
//! jumps across boxes of transparent cells (each cell knows its Chebyshev distance to the
//! nearest cell that may be visible, see `BlockMarks::distances`). Inside cells that may be
//! visible, a batch of samples whose every sample's eight trilinear corners are clear voxel
//! cubes (`clear_cubes`: no value between the corners reads an entry of non-zero opacity) is
//! not interpolated. Both are exact: the samples stepped over would have added nothing, and
//! their stretch of the ray is accounted for as if they had been taken, so every pixel is bit
//! for bit what it is without skipping ([`RenderParams::cell_skipping`]); only
//! [`RenderStats::samples`] drops (for the cells). These marks depend on the blocks and the
//! transfer function only, so [`render_cached`] keeps them from frame to frame.
//!
//! # The fast path
//! A batch of samples without missing values or samples of partial weight (the common case)
//! skips the general loop's per-sample tests and composites every sample, transparent ones
//! included (exactly: they add `+0` and multiply by 1), without a branch; it computes what the
//! general loop computes, bit for bit.
//!
//! # Shading in batches
//! Gradient shading (central differences of the interpolated field, six more trilinear reads
//! a sample, then Blinn-Phong with `cos^shininess`) is computed for a whole batch at once, in
//! both paths, when a sample of the batch is visible: `gradients_batch` runs the batched
//! interpolation six times, `March::light_batch` gives every lane's `rgb·lit + spec` factors
//! with a branch-free `powf` (`Real::powf_batch`). Lane by lane these are the one-sample
//! forms' values, bit for bit (a test holds the one-sample forms), at a third of the cost.

use rayon::prelude::*;
use volt_format::page_table::{DeviceGeometry, Entry, STATUS_DATA, STATUS_EMPTY, STATUS_SHIFT};

use super::{clip_ray, leaf_box, level_step, RenderError, RenderParams, RenderStats, SampleGrid};
use crate::image::Image;
use crate::pagetable::{data_block, find_leaf_from, resume_exact, Inner};
use crate::store::{BrickStore, CELL};
use crate::transfer::LutMapping;

/// Renders one image. `rays(x, y)` gives the ray of pixel `(x, y)` (`y` down) as origin and
/// direction in level-0 voxel coordinates (the direction need not be normalised); `pt` is a
/// page table of `dg`'s geometry (see [`crate::pagetable::build`]) whose data leaves name
/// blocks that `store` holds.
///
/// Returns the image (`C + T·background`, premultiplied) and the render's counts.
pub fn render<F>(
    params: &RenderParams,
    pt: &[u32],
    dg: &DeviceGeometry,
    store: &BrickStore,
    rays: F,
) -> Result<(Image, RenderStats), RenderError>
where
    F: Fn(u32, u32) -> ([f64; 3], [f64; 3]) + Sync,
{
    render_cached(params, pt, dg, store, &mut MarchCache::default(), rays)
}

/// [`render`], keeping what the march derives from each block and the transfer function in
/// `cache` for the next frame (the caller keeps one per store).
pub fn render_cached<F>(
    params: &RenderParams,
    pt: &[u32],
    dg: &DeviceGeometry,
    store: &BrickStore,
    cache: &mut MarchCache,
    rays: F,
) -> Result<(Image, RenderStats), RenderError>
where
    F: Fn(u32, u32) -> ([f64; 3], [f64; 3]) + Sync,
{
    render_with(params, pt, dg, store, cache, rays, wide_available())
}

/// [`render`], with the AVX2 build of the march (`wide`, where the CPU has it) or the
/// portable one.
fn render_with<F>(
    params: &RenderParams,
    pt: &[u32],
    dg: &DeviceGeometry,
    store: &BrickStore,
    cache: &mut MarchCache,
    rays: F,
    wide: bool,
) -> Result<(Image, RenderStats), RenderError>
where
    F: Fn(u32, u32) -> ([f64; 3], [f64; 3]) + Sync,
{
    params.validate()?;
    if store.brick() != dg.brick {
        return Err(RenderError::BrickSize {
            store: store.brick(),
            geometry: dg.brick,
        });
    }
    validate_table(pt, dg, store)?;
    let lut = Lut::new(params);
    cache.update(params, &lut, pt, store);
    let ctx = Context::new(params, lut, pt, dg, store, cache);
    let (w, h) = (params.width as usize, params.height as usize);
    let tile = params.tile as usize;
    // Fallible: an image too large for the host is an error, not an abort.
    let mut image = Image::try_new(params.width, params.height)?;
    let stats = image
        .rgba
        .par_chunks_mut(w * 4 * tile)
        .enumerate()
        .map(|(band, rows)| {
            let y0 = band * tile;
            #[cfg(target_arch = "x86_64")]
            if wide {
                // SAFETY: `band_wide` only needs the CPU features that `wide_available`
                // detected at run time (AVX2, FMA and the BMI/LZCNT/POPCNT that come with them).
                #[allow(unsafe_code)]
                return unsafe { band_wide(&ctx, rows, y0, w, tile, &rays) };
            }
            let _ = wide;
            render_band(&ctx, rows, y0, w, tile, &rays)
        })
        .reduce(RenderStats::default, |a, b| a + b);
    debug_assert_eq!(stats.rays as usize, w * h);
    Ok((image, stats))
}

/// Whether the CPU runs [`band_wide`]: x86-64 with AVX2 and FMA, unless the environment
/// variable `VOLT_CPU_PORTABLE` is set (to compare the two builds of the march).
fn wide_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::env::var_os("VOLT_CPU_PORTABLE").is_none()
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && std::arch::is_x86_feature_detected!("bmi1")
            && std::arch::is_x86_feature_detected!("bmi2")
            && std::arch::is_x86_feature_detected!("lzcnt")
            && std::arch::is_x86_feature_detected!("popcnt")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// [`render_band`] compiled for AVX2 and FMA: the same code and the same results (Rust never
/// contracts a multiply and an add into an FMA by itself, and the march calls no `mul_add`),
/// with wider vectors and three-operand instructions.
///
/// Only to be called where the CPU has these features (see [`wide_available`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi1,bmi2,lzcnt,popcnt")]
fn band_wide<F>(
    ctx: &Context<'_>,
    rows: &mut [f32],
    y0: usize,
    w: usize,
    tile: usize,
    rays: &F,
) -> RenderStats
where
    F: Fn(u32, u32) -> ([f64; 3], [f64; 3]) + Sync,
{
    render_band(ctx, rows, y0, w, tile, rays)
}

/// Renders the rows `y0..` of one band of tiles into `rows`.
#[inline(always)]
fn render_band<F>(
    ctx: &Context<'_>,
    rows: &mut [f32],
    y0: usize,
    w: usize,
    tile: usize,
    rays: &F,
) -> RenderStats
where
    F: Fn(u32, u32) -> ([f64; 3], [f64; 3]) + Sync,
{
    let mut stats = RenderStats::default();
    let nrows = rows.len() / (w * 4);
    for x0 in (0..w).step_by(tile) {
        for dy in 0..nrows {
            for x in x0..(x0 + tile).min(w) {
                let (o, d) = rays(x as u32, (y0 + dy) as u32);
                let px = if ctx.params.reference {
                    ctx.ray::<f64>(o, d, &mut stats)
                } else {
                    ctx.ray::<f32>(o, d, &mut stats)
                };
                let px = ctx.finish_pixel(px, &mut stats);
                rows[(dy * w + x) * 4..(dy * w + x) * 4 + 4].copy_from_slice(&px);
            }
        }
    }
    stats
}

/// Checks the table once, so that the traversal can index without failing: every entry
/// reachable from the root is reached once, has a valid status, and, if inner, is above
/// level 0 and has all its octree children (as many as the geometry gives the node) inside
/// the table; data leaves name resident blocks.
fn validate_table(pt: &[u32], dg: &DeviceGeometry, store: &BrickStore) -> Result<(), RenderError> {
    if pt.is_empty() {
        return Err(RenderError::PageTable {
            entry: 0,
            message: "empty page table".into(),
        });
    }
    let mut seen = vec![false; pt.len()];
    // (entry, level, brick coordinate), root first.
    let mut queue = std::collections::VecDeque::from([(0usize, dg.num_levels - 1, [0u32; 3])]);
    while let Some((i, level, coord)) = queue.pop_front() {
        let err = |message: String| RenderError::PageTable { entry: i, message };
        if std::mem::replace(&mut seen[i], true) {
            return Err(err("reached twice (children ranges overlap)".into()));
        }
        match Entry::decode(pt[i]).map_err(|e| err(e.to_string()))? {
            Entry::Inner { first_child } => {
                if level == 0 {
                    return Err(err("inner entry at level 0".into()));
                }
                // The children in `child_containing`'s rank order: x fastest over the axes
                // that split between the two levels, each axis low then (if it exists) high.
                let parent = &dg.levels[level as usize];
                let child = &dg.levels[level as usize - 1];
                let mut options = [[0u32; 2]; 3];
                let mut counts = [1usize; 3];
                for a in 0..3 {
                    if child.scale_log2[a] < parent.scale_log2[a] {
                        let lo = 2 * coord[a];
                        options[a] = [lo, lo + 1];
                        counts[a] = if lo + 1 < child.bricks[a] { 2 } else { 1 };
                    } else {
                        options[a] = [coord[a]; 2];
                    }
                }
                let n = counts[0] * counts[1] * counts[2];
                let fc = first_child as usize;
                if fc <= i || fc + n > pt.len() {
                    return Err(err(format!(
                        "children {fc}..{} outside {}..{}",
                        fc + n,
                        i + 1,
                        pt.len()
                    )));
                }
                let mut rank = fc;
                for z in 0..counts[2] {
                    for y in 0..counts[1] {
                        for x in 0..counts[0] {
                            let c = [options[0][x], options[1][y], options[2][z]];
                            queue.push_back((rank, level - 1, c));
                            rank += 1;
                        }
                    }
                }
            }
            Entry::Data { block } => {
                if store.block_at(block).is_none() {
                    return Err(err(format!("block {block:?} holds no brick")));
                }
            }
            Entry::Empty => {}
        }
    }
    Ok(())
}

/// Per-level constants of the march.
#[derive(Clone, Copy, Debug, Default)]
struct LevelConst {
    /// `2^-scale_log2` per axis: level-0 voxels to level voxels.
    inv_scale: [f64; 3],
    /// Step along the ray, level-0 voxels.
    delta: f64,
}

/// Everything that is constant over the frame.
struct Context<'a> {
    params: &'a RenderParams,
    pt: &'a [u32],
    dg: &'a DeviceGeometry,
    store: &'a BrickStore,
    dims: [f64; 3],
    levels: Vec<LevelConst>,
    lut: Lut,
    /// Largest number of leaves a ray may visit: a ray crosses at most `bx + by + bz`
    /// level-0 bricks, so this is generous, and exists only to guarantee termination.
    max_visits: u32,
    /// Whether lookups may resume at the previous leaf's parent ([`resume_exact`]).
    resume: bool,
    /// Premultiplied background.
    background: [f32; 4],
    /// What the march knows of each block's clear space (empty unless
    /// [`RenderParams::cell_skipping`]).
    marks: &'a MarchCache,
    /// Macro cells per axis of a block.
    cells: usize,
    /// Per level, the LUT's opacities in the form the `f32` march composites with (see
    /// [`OpacityTable`]); empty for the reference path or a LUT with opaque entries.
    opacity: Vec<OpacityTable>,
}

/// The LUT's opacities corrected for one level's step, so that a sample of the `f32` march
/// costs two table reads instead of a `log1p` and an `expm1`: entry `i` holds
/// `[α_Δ(i), τ(i)]`, `τ = −log1p(−α₀)` the optical depth per `unit_length` of entry `i`'s
/// opacity `α₀` and `α_Δ = −expm1(−τ·Δ/unit_length)` the opacity of a sample of the level's
/// full weight `Δ`, both computed in `f64`.
///
/// A sample then interpolates `α_Δ` and `τ` between the two entries instead of interpolating
/// `α₀` and correcting it: the two differ by the curvature of the correction over one LUT
/// step, a second-order term (below 1e-8 for a 1024-entry table of opacities ≤ 0.2, far under
/// `f32` rounding of the image). Zero opacity stays exactly zero, so the samples that count
/// as transparent, and the sample counts, are the same. A sample whose weight is not the full
/// step (the last one of a ray, the first after a change of level) takes `τ·w` through the
/// exact `expm1` instead.
///
/// Each entry carries the LUT's colour too, `[r, g, b, α_Δ, τ, 0, 0, 0]`, 32-byte aligned, so
/// that a sample reads everything it needs from two neighbouring entries with two loads; one
/// entry past the LUT's end repeats its last, so that entry `⌊c⌋ + 1` needs no clamp (a lerp
/// between equal values gives that value, exactly as the clamped read did).
struct OpacityTable {
    /// Full sample weight `Δ` of the level, level-0 voxels.
    delta: f64,
    entries: Vec<LutEntry>,
}

/// One entry of an [`OpacityTable`]: red, green, blue, `α_Δ`, `τ`, three zeros.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
struct LutEntry([f32; 8]);

/// The LUT in both precisions.
struct Lut {
    table: Vec<[f32; 4]>,
    map: LutMapping,
    lo: f64,
    scale: f64,
    max_coord: f64,
    /// `(hi − lo)` for the shading threshold.
    width: f64,
}

impl Lut {
    fn new(params: &RenderParams) -> Lut {
        let n = params.lut.len();
        let (lo, hi) = params.lut_range;
        let scale = if n >= 2 && hi > lo {
            (n - 1) as f64 / (hi - lo)
        } else {
            0.0
        };
        Lut {
            table: params.lut.clone(),
            map: LutMapping::new(params.lut_range, n),
            lo,
            scale,
            max_coord: if scale > 0.0 { (n - 1) as f64 } else { 0.0 },
            width: hi - lo,
        }
    }
}

impl<'a> Context<'a> {
    fn new(
        params: &'a RenderParams,
        lut: Lut,
        pt: &'a [u32],
        dg: &'a DeviceGeometry,
        store: &'a BrickStore,
        marks: &'a MarchCache,
    ) -> Self {
        let levels = (0..dg.num_levels)
            .map(|l| {
                let s = dg.levels[l as usize].scale_log2;
                LevelConst {
                    inv_scale: [0, 1, 2].map(|a| 1.0 / (1u64 << s[a]) as f64),
                    delta: level_step(dg, l, params.step),
                }
            })
            .collect();
        let b = dg.levels[0].bricks;
        let bg = params.background;
        let mut ctx = Context {
            params,
            pt,
            dg,
            store,
            dims: [0, 1, 2].map(|a| dg.dims[a] as f64),
            levels,
            lut,
            max_visits: 4 * (b[0] + b[1] + b[2]) + 64,
            resume: resume_exact(dg),
            background: [bg[0] * bg[3], bg[1] * bg[3], bg[2] * bg[3], bg[3]],
            marks,
            cells: store.cells_per_axis() as usize,
            opacity: Vec::new(),
        };
        let finite = |e: &[f32; 4]| (0.0..1.0).contains(&e[3]);
        if !params.reference && params.lut.iter().all(finite) {
            ctx.opacity = ctx
                .levels
                .iter()
                .map(|lc| {
                    let r = lc.delta / params.unit_length;
                    let mut entries: Vec<LutEntry> = params
                        .lut
                        .iter()
                        .map(|e| {
                            let tau = -(-(e[3] as f64)).ln_1p();
                            let alpha = -(-tau * r).exp_m1() as f32;
                            LutEntry([e[0], e[1], e[2], alpha, tau as f32, 0.0, 0.0, 0.0])
                        })
                        .collect();
                    entries.push(*entries.last().expect("validated: the LUT is not empty"));
                    OpacityTable {
                        delta: lc.delta,
                        entries,
                    }
                })
                .collect();
        }
        ctx
    }

    /// Composites over the background; a non-finite pixel (a bug) becomes the background.
    fn finish_pixel(&self, acc: Accum, stats: &mut RenderStats) -> [f32; 4] {
        // Opacity from the optical depth in f64, not as 1 − T: for a faint ray T rounds to
        // within an ulp of 1 and would lose all the digits of its opacity.
        let t = (-acc.tau).exp();
        let opacity = -(-acc.tau).exp_m1();
        let bg = self.background.map(f64::from);
        let px = [
            acc.color[0] + t * bg[0],
            acc.color[1] + t * bg[1],
            acc.color[2] + t * bg[2],
            opacity + t * bg[3],
        ]
        .map(|v| v as f32);
        if px.iter().all(|v| v.is_finite()) {
            px
        } else {
            debug_assert!(false, "non-finite pixel {px:?}");
            stats.nan_pixels += 1;
            self.background
        }
    }

    /// Casts one ray and returns its premultiplied colour and remaining transmittance.
    #[inline(always)]
    fn ray<R: Real>(&self, o: [f64; 3], d: [f64; 3], stats: &mut RenderStats) -> Accum {
        stats.rays += 1;
        let miss = Accum {
            color: [0.0; 3],
            tau: 0.0,
        };
        if !(o.iter().chain(&d).all(|v| v.is_finite())) {
            stats.invalid_rays += 1;
            return miss;
        }
        // Normalise so that `t` is a length in level-0 voxels; scale first so that tiny or
        // huge directions do not underflow or overflow.
        let m = d.iter().fold(0.0f64, |m, c| m.max(c.abs()));
        if m == 0.0 {
            stats.invalid_rays += 1;
            return miss;
        }
        let d = d.map(|c| c / m);
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let d = d.map(|c| c / n);
        let Some((t0, t1)) = clip_ray(o, d, self.dims) else {
            return miss;
        };
        stats.rays_hit += 1;
        let mut march = March::<R>::new(self, o, d, t0, t1);
        let inv_d = d.map(|c| if c == 0.0 { 0.0 } else { 1.0 / c });
        let mut t_cur = t0;
        // Axes through whose faces the previous leaf was left: the lookup point is forced
        // onto the far side of those faces, since `f32` rounding of a point on a face can put
        // it back in the leaf just left.
        let mut crossed: [Option<f32>; 3] = [None; 3];
        let mut visits = 0u32;
        // The previous leaf's parent, where the next lookup resumes when it is on the way.
        let mut resume: Option<Inner> = None;
        while t_cur < t1 {
            visits += 1;
            if visits > self.max_visits {
                stats.capped_rays += 1;
                break;
            }
            // Plain loops rather than `array::map` here and below: inside the march, which is
            // all inlined into one large function, `map`'s closures were left as out-of-line
            // calls (compiled without AVX2, with the arrays passed through memory).
            let mut p = [0.0f32; 3];
            for a in 0..3 {
                let pa = (o[a] + t_cur * d[a]) as f32;
                p[a] = match crossed[a] {
                    Some(face) if d[a] > 0.0 => pa.max(face),
                    Some(face) => pa.min(below(face)),
                    None => pa,
                };
            }
            // Find a leaf that the ray leaves after `t_cur`; each retry moves the point
            // across one more face, so three suffice unless the table is inconsistent.
            let mut found = None;
            for _ in 0..4 {
                let (leaf, parent) = find_leaf_from(self.pt, self.dg, p, resume);
                if self.resume {
                    resume = parent;
                }
                let (lo, hi) = leaf_box(self.dg, leaf.level, leaf.coord);
                let mut exit = [f64::INFINITY; 3];
                for a in 0..3 {
                    if d[a] > 0.0 {
                        exit[a] = (hi[a] - o[a]) * inv_d[a];
                    } else if d[a] < 0.0 {
                        exit[a] = (lo[a] - o[a]) * inv_d[a];
                    }
                }
                let t_exit = exit[0].min(exit[1]).min(exit[2]).min(t1);
                if t_exit > t_cur {
                    for a in 0..3 {
                        crossed[a] = (exit[a] == t_exit)
                            .then(|| if d[a] > 0.0 { hi[a] } else { lo[a] } as f32);
                    }
                    found = Some((leaf, t_exit));
                    break;
                }
                stats.lookup_retries += 1;
                for a in 0..3 {
                    if exit[a] <= t_cur {
                        p[a] = if d[a] > 0.0 {
                            p[a].max(hi[a] as f32)
                        } else {
                            p[a].min(below(lo[a] as f32))
                        };
                    }
                }
            }
            let Some((leaf, t_exit)) = found else {
                stats.capped_rays += 1;
                break;
            };
            match leaf.entry >> STATUS_SHIFT {
                STATUS_DATA => {
                    stats.data_leaves += 1;
                    let block = self.store.block_index(data_block(leaf.entry));
                    let voxels = self
                        .store
                        .block(block)
                        .expect("validated: data leaves name resident blocks");
                    let marks = self
                        .marks
                        .blocks
                        .get(block as usize)
                        .and_then(Option::as_ref);
                    let mask = marks
                        .map(|m| m.distances.as_slice())
                        .filter(|m| !m.is_empty());
                    let cubes = marks.map(|m| m.cubes.as_slice()).filter(|m| !m.is_empty());
                    if march.leaf(
                        voxels, mask, cubes, leaf.level, leaf.coord, t_cur, t_exit, stats,
                    ) {
                        break;
                    }
                }
                STATUS_EMPTY => {
                    stats.empty_leaves += 1;
                    march.skip(t_exit);
                }
                // An inner entry at level 0 cannot come from `build`; nothing to sample.
                _ => march.skip(t_exit),
            }
            t_cur = t_exit;
        }
        march.finish()
    }
}

/// What the march derives from the blocks and the transfer function to skip clear space
/// (see the module documentation), kept from frame to frame: recomputed for a block only
/// when it holds another brick, and for all when the transfer function's clear values or
/// the store change.
#[derive(Debug, Default)]
pub struct MarchCache {
    /// Fingerprint of what the marks depend on besides the blocks' contents.
    key: Option<u64>,
    /// Per store block.
    blocks: Vec<Option<BlockMarks>>,
}

/// One block's marks.
#[derive(Debug)]
struct BlockMarks {
    /// The node whose brick they describe.
    node: u32,
    /// Frames that have named the block since it took the brick (counting stops at the max).
    uses: u32,
    /// Per macro cell `i` (x fastest): 0 when the cell may hold a visible sample, else its
    /// Chebyshev distance in cells to the nearest such cell of the block (capped at 255):
    /// the cells within `d − 1` of a cell of distance `d` are all transparent, so the march
    /// can jump across that box at once. Empty when no cell is clear.
    distances: Vec<u8>,
    /// [`clear_cubes`] from the block's second frame on; empty when no voxel is clear.
    cubes: Vec<u64>,
}

impl MarchCache {
    /// Brings the marks of every block that `pt` names up to date (nothing unless
    /// [`RenderParams::cell_skipping`]); new blocks are computed in parallel.
    fn update(&mut self, params: &RenderParams, lut: &Lut, pt: &[u32], store: &BrickStore) {
        if !params.cell_skipping {
            self.key = None;
            self.blocks.clear();
            return;
        }
        let test = ClearTest::new(params, lut);
        // The cubes serve the `f32` march with an opacity table only (see `Context::opacity`).
        let cubes_used = !params.reference && params.lut.iter().all(|e| (0.0..1.0).contains(&e[3]));
        let key = {
            use std::hash::{Hash, Hasher};
            let mut h = std::collections::hash_map::DefaultHasher::new();
            (store.brick(), store.capacity(), params.lut.len()).hash(&mut h);
            (params.lut_range.0.to_bits(), params.lut_range.1.to_bits()).hash(&mut h);
            test.visible.hash(&mut h);
            test.missing_seen.hash(&mut h);
            cubes_used.hash(&mut h);
            h.finish()
        };
        if self.key != Some(key) {
            self.key = Some(key);
            self.blocks.clear();
        }
        self.blocks.resize_with(store.capacity() as usize, || None);
        let mut todo = Vec::new();
        let mut named = vec![false; self.blocks.len()];
        for &w in pt {
            if w >> STATUS_SHIFT != STATUS_DATA {
                continue;
            }
            let block = store.block_index(data_block(w));
            if std::mem::replace(&mut named[block as usize], true) {
                continue;
            }
            let Some(node) = store.node_in(block) else {
                continue;
            };
            let slot = &mut self.blocks[block as usize];
            match slot {
                Some(m) if m.node == node => {
                    // The cubes on a block's second frame: a single frame would spend more on
                    // them than they save it.
                    if m.uses == 1 {
                        todo.push((block, false));
                    }
                    m.uses = m.uses.saturating_add(1);
                }
                _ => {
                    *slot = Some(BlockMarks {
                        node,
                        uses: 1,
                        distances: Vec::new(),
                        cubes: Vec::new(),
                    });
                    todo.push((block, true));
                }
            }
        }
        let n = store.cells_per_axis() as usize;
        let b = store.brick() as usize;
        let blocks = &self.blocks;
        let done: Vec<(u32, Option<Vec<u8>>, Vec<u64>)> = todo
            .par_iter()
            .map(|&(block, first)| {
                if first {
                    let cells = store.cell_ranges(block).expect("resident: checked above");
                    return (
                        block,
                        Some(clear_distances(&cell_bits(&test, cells), n)),
                        Vec::new(),
                    );
                }
                let clear = blocks[block as usize]
                    .as_ref()
                    .is_some_and(|m| !m.distances.is_empty());
                // Voxel by voxel only where some cell is clear: elsewhere no cube is.
                let cubes = if clear && cubes_used {
                    let voxels = store.block(block).expect("resident: checked above");
                    clear_cubes(&test, voxels, b)
                } else {
                    Vec::new()
                };
                (block, None, cubes)
            })
            .collect();
        for (block, distances, cubes) in done {
            if let Some(m) = self.blocks[block as usize].as_mut() {
                if let Some(d) = distances {
                    m.distances = d;
                }
                m.cubes = cubes;
            }
        }
    }
}

/// Which macro cells of a block (`cells`, its ranges) no sample can see, one bit each: every
/// LUT entry that a sample value there can read has zero opacity, and the cell holds no
/// missing voxel unless missing samples are transparent too.
fn cell_bits(test: &ClearTest, cells: &[crate::store::CellRange]) -> Vec<u64> {
    let mut bits = vec![0u64; cells.len().div_ceil(64)];
    for (i, c) in cells.iter().enumerate() {
        let clear = if c.missing && test.missing_seen {
            false
        } else if c.min > c.max {
            true
        } else {
            test.clear(c.min, c.max)
        };
        if clear {
            bits[i / 64] |= 1 << (i % 64);
        }
    }
    bits
}

/// Whether every LUT entry that an interpolated sample between two voxel values can read has
/// zero opacity.
///
/// Values all equal are read exactly (interpolating equal values gives that value, in either
/// precision), which keeps the common case of a transparent background exact. Otherwise
/// interpolation may round a little outside the voxels' range and the two precisions map
/// values to slightly different coordinates, so the value range is widened by 2^-20 relative
/// and the coordinate range by 10^-3 entries.
struct ClearTest<'l> {
    lut: &'l Lut,
    /// `visible[i]`: entries before `i` with non-zero opacity, for O(1) range queries.
    visible: Vec<u32>,
    /// Whether missing samples are drawn (then a missing voxel is never clear).
    missing_seen: bool,
}

impl<'l> ClearTest<'l> {
    fn new(params: &RenderParams, lut: &'l Lut) -> Self {
        let mut visible = vec![0u32; lut.table.len() + 1];
        for (i, e) in lut.table.iter().enumerate() {
            visible[i + 1] = visible[i] + (e[3] > 0.0) as u32;
        }
        ClearTest {
            lut,
            visible,
            missing_seen: params.missing_color[3] > 0.0,
        }
    }

    /// For valid values `lo ≤ hi`.
    fn clear(&self, lo: f32, hi: f32) -> bool {
        let lut = self.lut;
        let last = lut.table.len() - 1;
        let exact = lo == hi;
        let (lo, hi) = if exact {
            (lo, hi)
        } else {
            let e = lo.abs().max(hi.abs()) * (1.0 / (1u32 << 20) as f32);
            (lo - e, hi + e)
        };
        let d = if exact { 0.0 } else { 1e-3 };
        let c_lo = (lut.map.coord(lo) as f64).min(<f64 as Real>::lut_coord(lut, lo as f64)) - d;
        let c_hi = (lut.map.coord(hi) as f64).max(<f64 as Real>::lut_coord(lut, hi as f64)) + d;
        let (e_lo, e_hi) = (
            c_lo.max(0.0).floor() as usize,
            (c_hi.max(0.0).ceil() as usize).min(last),
        );
        self.visible[e_hi + 1] == self.visible[e_lo]
    }
}

/// Per stored voxel `i` of a `b³` block (x fastest), one bit: set when no sample whose eight
/// trilinear corners are the voxels `i + {0, 1}³` can be seen by the `f32` march (no corner
/// missing, and every LUT entry that a value between the corners can read has zero
/// opacity). A sample's corners are found as [`corners_batch`] finds them, so a batch whose
/// every sample has a clear corner voxel adds nothing and need not be interpolated. Empty
/// when no voxel is clear.
///
/// Each voxel's value is widened as [`ClearTest::clear`] widens a range (by 2^-20 of the
/// block's largest magnitude, at least as much as the range's own, and by 10^-3 entries),
/// mapped to the table entries it can read, and the cube's entries are the union of its
/// corners' (integer minimum and maximum, separable), so that the test costs a few
/// operations a voxel; it is never less conservative than [`ClearTest::clear`] on the
/// corners' range.
fn clear_cubes(test: &ClearTest, voxels: &[f32], b: usize) -> Vec<u64> {
    const MISSING: u32 = u32::MAX;
    let lut = test.lut;
    let last = (lut.table.len() - 1) as u32;
    let m = lut.map;
    let coord = |v: f32| {
        let c = (v - m.lo) * m.scale;
        if c < 0.0 {
            0.0
        } else if c > m.max_coord {
            m.max_coord
        } else {
            c
        }
    };
    let big = voxels
        .iter()
        .filter(|v| v.is_finite())
        .fold(0.0f32, |a, v| a.max(v.abs()));
    let e = big * (1.0 / (1u32 << 20) as f32);
    let mut lo = vec![0u32; voxels.len()];
    let mut hi = vec![0u32; voxels.len()];
    // Branch-free, and the ceiling by hand (`f32::ceil` is a libm call on baseline x86-64):
    // one pass the compiler vectorises.
    for ((l, h), &v) in lo.iter_mut().zip(hi.iter_mut()).zip(voxels) {
        let a = (coord(v - e) - 1e-3).max(0.0);
        let c = coord(v + e) + 1e-3;
        let t = c as i32;
        let up = (t + ((t as f32) < c) as i32) as u32;
        let nan = v.is_nan();
        *l = if nan { 0 } else { a as i32 as u32 };
        *h = if nan { MISSING } else { up.min(last) };
    }
    let (sy, sz) = (b, b * b);
    for stride in [1, sy, sz] {
        for i in 0..voxels.len() - stride {
            lo[i] = lo[i].min(lo[i + stride]);
            hi[i] = hi[i].max(hi[i + stride]);
        }
    }
    let mut bits = vec![0u64; voxels.len().div_ceil(64)];
    let mut any = false;
    for z in 0..b - 1 {
        for y in 0..b - 1 {
            for x in 0..b - 1 {
                let i = x + sy * y + sz * z;
                let (l, h) = (lo[i] as usize, hi[i]);
                if h != MISSING && test.visible[h as usize + 1] == test.visible[l] {
                    bits[i / 64] |= 1 << (i % 64);
                    any = true;
                }
            }
        }
    }
    if any {
        bits
    } else {
        Vec::new()
    }
}

/// Chebyshev distances (see `BlockMarks::distances`) of the `n³` cells whose transparency
/// bits are `bits` (empty for empty): the L∞ distance transform, separable into one pass per
/// axis (`D_a(c) = min over c' on c's line along a of max(|c_a − c'_a|, D_{a−1}(c'))`).
///
/// A block without a clear cell gets none either: its march needs no DDA.
fn clear_distances(bits: &[u64], n: usize) -> Vec<u8> {
    if bits.iter().all(|&b| b == 0) {
        return Vec::new();
    }
    const FAR: u32 = 255;
    let idx = |c: [usize; 3]| c[0] + n * (c[1] + n * c[2]);
    let mut d: Vec<u32> = (0..n * n * n)
        .map(|i| {
            if (bits[i / 64] >> (i % 64)) & 1 == 1 {
                FAR
            } else {
                0
            }
        })
        .collect();
    let mut line = vec![0u32; n];
    for a in 0..3 {
        let (b1, b2) = ((a + 1) % 3, (a + 2) % 3);
        for p in 0..n {
            for q in 0..n {
                let at = |x: usize| {
                    let mut c = [0; 3];
                    c[a] = x;
                    c[b1] = p;
                    c[b2] = q;
                    idx(c)
                };
                for (x, l) in line.iter_mut().enumerate() {
                    *l = (0..n)
                        .map(|y| (x.abs_diff(y) as u32).max(d[at(y)]))
                        .min()
                        .unwrap_or(FAR);
                }
                for (x, &l) in line.iter().enumerate() {
                    d[at(x)] = l.min(FAR);
                }
            }
        }
    }
    d.into_iter().map(|v| v as u8).collect()
}

/// The largest `f32` below `x`: a point there lies on the low side of a split plane at `x`.
fn below(x: f32) -> f32 {
    if x > 0.0 {
        f32::from_bits(x.to_bits() - 1)
    } else if x == 0.0 {
        -f32::from_bits(1)
    } else {
        f32::from_bits(x.to_bits() + 1)
    }
}

/// A ray's result in `f64`, whatever the precision of the march.
#[derive(Clone, Copy, Debug)]
struct Accum {
    /// Premultiplied colour.
    color: [f64; 3],
    /// Optical depth (infinite once an opaque sample was met).
    tau: f64,
}

/// Floating-point arithmetic of the march, so that the `f32` and `f64` paths are one code.
trait Real:
    Copy
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
{
    const ZERO: Self;
    const ONE: Self;
    const INFINITY: Self;
    /// Visible samples between flushes of the optical depth into its Kahan sum.
    const FLUSH: u32;
    fn of(v: f64) -> Self;
    fn of32(v: f32) -> Self;
    fn to64(self) -> f64;
    fn sqrt(self) -> Self;
    fn powf(self, e: Self) -> Self;
    /// [`Real::powf`] of each lane, the same values.
    #[inline(always)]
    fn powf_batch(x: &[Self; BATCH], e: Self) -> [Self; BATCH] {
        let mut out = *x;
        for v in out.iter_mut() {
            *v = v.powf(e);
        }
        out
    }
    fn abs(self) -> Self;
    fn is_nan(self) -> bool;
    fn min(self, o: Self) -> Self;
    /// `⌊self⌋` as an index, for `self ≥ 0` (a truncating cast: no libm call).
    #[cfg(test)]
    fn index(self) -> usize;
    fn of_index(i: usize) -> Self;
    /// `⌊self⌋` for `0 ≤ self < 2^23` by rounding through the mantissa (`self + 2^23` in
    /// `f32`, `2^52` in `f64`) and correcting down: only float adds, a compare and bit
    /// operations, which vectorise, where `as` is a saturating scalar conversion. Outside that
    /// range (not NaN-checked) the result is some index that callers clamp.
    fn floor_index(self) -> u32;
    /// `log1p(−a)` for `0 < a < 1`.
    fn log1p_neg(a: Self) -> Self;
    /// `(exp(x), expm1(x))` for `x ≤ 0`.
    fn exp_expm1(x: Self) -> (Self, Self);
    /// LUT coordinate of value `v` (not NaN), clamped to the table.
    fn lut_coord(lut: &Lut, v: Self) -> Self;
}

impl Real for f32 {
    const ZERO: f32 = 0.0;
    const ONE: f32 = 1.0;
    const INFINITY: f32 = f32::INFINITY;
    const FLUSH: u32 = 16;
    #[inline(always)]
    fn of(v: f64) -> f32 {
        v as f32
    }
    #[inline(always)]
    fn of32(v: f32) -> f32 {
        v
    }
    #[inline(always)]
    fn to64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn sqrt(self) -> f32 {
        f32::sqrt(self)
    }
    #[inline(always)]
    fn powf(self, e: f32) -> f32 {
        // The specular term `cos^shininess`, once per shaded sample: exp(e·ln x) with the
        // polynomial exp and log instead of libm's powf, where that is valid (x > 0 normal,
        // result ≤ 1).
        if self >= f32::MIN_POSITIVE && e >= 0.0 {
            let x = e * log_f32(self);
            if x <= 0.0 {
                return exp_expm1_f32(x).0;
            }
        }
        f32::powf(self, e)
    }
    #[inline(always)]
    fn powf_batch(x: &[f32; BATCH], e: f32) -> [f32; BATCH] {
        // `powf` lane by lane without its branches, so that the batch vectorises: the valid
        // lanes' polynomial result is selected, the others (x = 0 or denormal, rare) take
        // libm's `powf` afterwards, as `powf` does.
        let mut out = [0.0f32; BATCH];
        let mut ok = [false; BATCH];
        for j in 0..BATCH {
            let valid = (x[j] >= f32::MIN_POSITIVE) & (e >= 0.0);
            let y = e * log_f32(if valid { x[j] } else { 1.0 });
            ok[j] = valid & (y <= 0.0);
            out[j] = exp_f32_lanes(if ok[j] { y } else { 0.0 });
        }
        if ok.contains(&false) {
            for j in 0..BATCH {
                if !ok[j] {
                    out[j] = f32::powf(x[j], e);
                }
            }
        }
        out
    }
    #[inline(always)]
    fn abs(self) -> f32 {
        f32::abs(self)
    }
    #[inline(always)]
    fn is_nan(self) -> bool {
        f32::is_nan(self)
    }
    #[inline(always)]
    fn min(self, o: f32) -> f32 {
        f32::min(self, o)
    }
    #[cfg(test)]
    fn index(self) -> usize {
        // Through i32: one truncating conversion instead of the longer saturating one to a
        // 64-bit unsigned; every index here is far below 2^31.
        self as i32 as usize
    }
    #[inline(always)]
    fn of_index(i: usize) -> f32 {
        i as i32 as f32
    }
    #[inline(always)]
    fn floor_index(self) -> u32 {
        const M: f32 = 8_388_608.0;
        let r = self + M;
        let i = r.to_bits() & 0x007f_ffff;
        i.wrapping_sub((r - M > self) as u32)
    }
    #[inline(always)]
    fn log1p_neg(a: f32) -> f32 {
        log1p_neg_f32(a)
    }
    #[inline(always)]
    fn exp_expm1(x: f32) -> (f32, f32) {
        exp_expm1_f32(x)
    }
    #[inline(always)]
    fn lut_coord(lut: &Lut, v: f32) -> f32 {
        // `LutMapping::coord` for a non-NaN value; `lut_sample` clamps to the same bound.
        // Plain comparisons: `clamp`'s NaN and argument checks cost several instructions a
        // sample.
        let c = (v - lut.map.lo) * lut.map.scale;
        if c < 0.0 {
            0.0
        } else if c > lut.map.max_coord {
            lut.map.max_coord
        } else {
            c
        }
    }
}

impl Real for f64 {
    const ZERO: f64 = 0.0;
    const ONE: f64 = 1.0;
    const INFINITY: f64 = f64::INFINITY;
    // Every sample: the reference pays for exactness.
    const FLUSH: u32 = 1;
    #[inline(always)]
    fn of(v: f64) -> f64 {
        v
    }
    #[inline(always)]
    fn of32(v: f32) -> f64 {
        v as f64
    }
    #[inline(always)]
    fn to64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn sqrt(self) -> f64 {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn powf(self, e: f64) -> f64 {
        f64::powf(self, e)
    }
    #[inline(always)]
    fn abs(self) -> f64 {
        f64::abs(self)
    }
    #[inline(always)]
    fn is_nan(self) -> bool {
        f64::is_nan(self)
    }
    #[inline(always)]
    fn min(self, o: f64) -> f64 {
        f64::min(self, o)
    }
    #[cfg(test)]
    fn index(self) -> usize {
        self as i32 as usize
    }
    #[inline(always)]
    fn of_index(i: usize) -> f64 {
        i as i32 as f64
    }
    #[inline(always)]
    fn floor_index(self) -> u32 {
        const M: f64 = 4_503_599_627_370_496.0;
        let r = self + M;
        let i = (r.to_bits() & 0x000f_ffff_ffff_ffff) as u32;
        i.wrapping_sub((r - M > self) as u32)
    }
    #[inline(always)]
    fn log1p_neg(a: f64) -> f64 {
        (-a).ln_1p()
    }
    #[inline(always)]
    fn exp_expm1(x: f64) -> (f64, f64) {
        (x.exp(), x.exp_m1())
    }
    #[inline(always)]
    fn lut_coord(lut: &Lut, v: f64) -> f64 {
        ((v - lut.lo) * lut.scale).clamp(0.0, lut.max_coord)
    }
}

/// `(exp(x), expm1(x))` in `f32` for `x ≤ 0`, within a few ulp, from one range reduction
/// `x = n·ln2 + r` (`|r| ≤ ln2/2`): `expm1(x) = 2^n·expm1(r) + (2^n − 1)`, which keeps the
/// relative accuracy of `expm1` for tiny `x` (`n = 0`) that `exp(x) − 1` would lose. libm's
/// `expm1f`, `expf` and `log1pf` were a third of the frame time; these are a few cycles.
#[inline(always)]
fn exp_expm1_f32(x: f32) -> (f32, f32) {
    // exp(−87.3) is the smallest normal f32: below it the transmittance is 0 for our purposes.
    if x < -87.0 {
        return (0.0, -1.0);
    }
    // n = 0, the common case of one sample's depth, skips the reduction (the result is the
    // same).
    if x > -0.5 * std::f32::consts::LN_2 {
        let p = expm1_poly(x);
        return (p + 1.0, p);
    }
    let (scale, p) = exp_reduced(x, exp_exponent(x));
    (scale * p + scale, scale * p + (scale - 1.0))
}

/// ln 2 split so that `n·LN2_HI` is exact for |n| < 2^15 (Cody–Waite).
const LN2_HI: f32 = 355.0 / 512.0;
const LN2_LO: f32 = -2.121_944_4e-4;

/// The `n` of `x = n·ln2 + r` for `−87 ≤ x ≤ 0`: x·log2e rounded to nearest (truncation toward
/// zero of y − 0.5), and 0 above −ln2/2, where `exp_expm1_f32` takes its shortcut.
#[inline(always)]
fn exp_exponent(x: f32) -> i32 {
    if x > -0.5 * std::f32::consts::LN_2 {
        0
    } else {
        (x * std::f32::consts::LOG2_E - 0.5) as i32
    }
}

/// `(2^n, expm1(r))` for `r = x − n·ln2`.
#[inline(always)]
fn exp_reduced(x: f32, n: i32) -> (f32, f32) {
    let nf = n as f32;
    let r = (x - nf * LN2_HI) - nf * LN2_LO;
    // 2^n by building the exponent: n ≥ −126 here, so it is a normal number.
    (f32::from_bits(((n + 127) as u32) << 23), expm1_poly(r))
}

/// `exp_expm1_f32(x).0` with its branches as selects (a loop over lanes of it vectorises):
/// the same operations, so the same value, for every `x ≤ 0`.
#[inline(always)]
fn exp_f32_lanes(x: f32) -> f32 {
    let tiny = x < -87.0;
    let xs = if tiny { 0.0 } else { x };
    // Where `exp_expm1_f32` takes its shortcut n = 0: r = x and 2^n = 1, exactly.
    let (scale, p) = exp_reduced(xs, exp_exponent(xs));
    if tiny {
        0.0
    } else {
        scale * p + scale
    }
}

/// `expm1(r)` for `|r| ≤ ln2/2` as `r·h(r)`, `h` the degree-5 polynomial through the
/// Chebyshev nodes of `expm1(r)/r` on that interval (relative error 1.2e-8, 1.7e-7 in `f32`),
/// in Estrin's form: the short dependency chain lets consecutive samples overlap.
#[inline(always)]
fn expm1_poly(r: f32) -> f32 {
    let r2 = r * r;
    r * ((1.0 + 0.5 * r)
        + r2 * ((0.166_665_05 + 0.041_666_467 * r) + r2 * (0.008_369_149 + 0.001_393_364_2 * r)))
}

/// `log1p(−a)` in `f32` for `0 < a < 1`, within a few ulp: `log(u)·(−a)/(u − 1)` with
/// `u = 1 − a` rounded, which cancels the rounding of `u` (Goldberg, "What every computer
/// scientist should know", Theorem 4), so tiny opacities keep their digits.
#[inline(always)]
fn log1p_neg_f32(a: f32) -> f32 {
    if a <= 0.125 {
        // The common case of per-voxel opacities, without a division: `a·g(a)`, `g` the
        // degree-4 polynomial through the Chebyshev nodes of `−log1p(−a)/a` on [0, 1/8]
        // (relative error 1.4e-8, 1.8e-7 in `f32`), in Estrin's form.
        let a2 = a * a;
        return -a
            * ((1.0 + 0.499_994_76 * a)
                + a2 * ((0.333_665_43 + 0.242_745_64 * a) + a2 * 0.262_693_08));
    }
    let u = 1.0 - a;
    if u == 1.0 {
        // a < 2^-25: log1p(−a) = −a − a²/2 − …, and a²/2 is below half an ulp of a.
        return -a;
    }
    log_f32(u) * (-a / (u - 1.0))
}

/// Natural logarithm of a positive normal `f32`, within a few ulp: `u = m·2^e` with
/// `m ∈ [√½, √2)`, `log m = 2·atanh(s)`, `s = (m − 1)/(m + 1)`, `|s| ≤ 0.172`.
#[inline(always)]
fn log_f32(u: f32) -> f32 {
    let bits = u.to_bits();
    let mut e = ((bits >> 23) as i32) - 127;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    if m > std::f32::consts::SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    // 2·atanh(s) to s⁹; the first term left out is below 3e-9 relative.
    let lm = 2.0 * s * (1.0 + s2 * (1.0 / 3.0 + s2 * (0.2 + s2 * (1.0 / 7.0 + s2 * (1.0 / 9.0)))));
    let ef = e as f32;
    ef * LN2_HI + (lm + ef * LN2_LO)
}

/// Samples interpolated together before they are composited one by one (see `March::leaf`).
const BATCH: usize = 16;

/// The state of one ray's march.
struct March<'c, 'a, R: Real> {
    ctx: &'c Context<'a>,
    o: [f64; 3],
    d: [f64; 3],
    t0: f64,
    t1: f64,
    /// End of the ray stretch already accounted for (see [`super`], "The sample grid").
    covered: f64,
    /// Colour, depth and transmittance so far.
    acc: Composite<R>,
    /// The ray direction in `R`, for shading.
    dir: [R; 3],
    /// `|d · spacing|`, the world length of the unit voxel-space direction.
    dir_world: R,
    /// What [`March::leaf`] derives from the ray and the level alone, for the level of the
    /// last data leaf: computed once per ray and level instead of once per leaf (it holds
    /// six divisions).
    level_ray: Option<LevelRay>,
}

/// One ray's constants at one level (see [`March::level_ray`]).
#[derive(Clone, Copy, Debug)]
struct LevelRay {
    level: u32,
    grid: SampleGrid,
    /// `o · 2^-s`, the origin in level voxels.
    origin: [f64; 3],
    /// `d · 2^-s`, the direction in level voxels per level-0 voxel of `t`.
    slope: [f64; 3],
    /// `1 / slope` (0 where `slope` is 0).
    inv_slope: [f64; 3],
    /// `CELL / |slope|`, the `t` across one macro cell (∞ where `slope` is 0).
    dt: [f64; 3],
    /// Direction of the DDA's steps per axis.
    step: [i64; 3],
}

impl<'c, 'a, R: Real> March<'c, 'a, R> {
    fn new(ctx: &'c Context<'a>, o: [f64; 3], d: [f64; 3], t0: f64, t1: f64) -> Self {
        let sp = ctx.params.shading.map(|s| s.spacing).unwrap_or([1.0; 3]);
        let dw = [
            d[0] * sp[0] as f64,
            d[1] * sp[1] as f64,
            d[2] * sp[2] as f64,
        ];
        March {
            ctx,
            o,
            d,
            t0,
            t1,
            covered: t0,
            acc: Composite {
                color: [R::ZERO; 3],
                tau: R::ZERO,
                tau_c: R::ZERO,
                tau_part: R::ZERO,
                pending: 0,
                transmittance: R::ONE,
            },
            dir: [R::of(d[0]), R::of(d[1]), R::of(d[2])],
            dir_world: R::of((dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2]).sqrt()),
            level_ray: None,
        }
    }

    /// The ray's [`LevelRay`] at `level`, computed on first use.
    #[inline(always)]
    fn level_ray(&mut self, level: u32) -> LevelRay {
        if let Some(lr) = self.level_ray.filter(|lr| lr.level == level) {
            return lr;
        }
        let lc = self.ctx.levels[level as usize];
        let cell = CELL as f64;
        let mut lr = LevelRay {
            level,
            grid: SampleGrid::new(self.t0, self.t1, lc.delta),
            origin: [0.0; 3],
            slope: [0.0; 3],
            inv_slope: [0.0; 3],
            dt: [f64::INFINITY; 3],
            step: [0; 3],
        };
        for a in 0..3 {
            lr.origin[a] = self.o[a] * lc.inv_scale[a];
            let s = self.d[a] * lc.inv_scale[a];
            lr.slope[a] = s;
            if s != 0.0 {
                let inv = 1.0 / s;
                lr.inv_slope[a] = inv;
                lr.dt[a] = cell * inv.abs();
                lr.step[a] = if s > 0.0 { 1 } else { -1 };
            }
        }
        self.level_ray = Some(lr);
        lr
    }

    fn skip(&mut self, t_exit: f64) {
        self.covered = self.covered.max(t_exit);
    }

    fn finish(&mut self) -> Accum {
        let acc = &mut self.acc;
        acc.flush();
        Accum {
            color: [
                acc.color[0].to64(),
                acc.color[1].to64(),
                acc.color[2].to64(),
            ],
            tau: acc.tau.to64() - acc.tau_c.to64(),
        }
    }

    /// Marches the samples of a data leaf between `t_enter` and `t_exit`; true when the ray
    /// is finished (opaque or terminated early).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn leaf(
        &mut self,
        voxels: &[f32],
        transparent: Option<&[u8]>,
        cubes: Option<&[u64]>,
        level: u32,
        coord: [u32; 3],
        t_enter: f64,
        t_exit: f64,
        stats: &mut RenderStats,
    ) -> bool {
        let ctx = self.ctx;
        let params = ctx.params;
        let lc = ctx.levels[level as usize];
        let lr = self.level_ray(level);
        let grid = lr.grid;
        let k_lo = grid.first_at_or_after(t_enter);
        let k_hi = grid.first_at_or_after(t_exit);
        if k_lo >= k_hi {
            return false;
        }
        let b = ctx.dg.brick as usize;
        let g = ctx.dg.ghost as f64;
        let core = ctx.dg.core as f64;
        // Continuous stored-voxel coordinate of a level-0 position, shifted by −0.5 so that
        // stored voxel j's centre is at j: u = p·2^-s − c·C + G − 0.5 = base + t·slope.
        let slope = lr.slope;
        let mut base = [0.0; 3];
        for a in 0..3 {
            base[a] = lr.origin[a] - coord[a] as f64 * core + g - 0.5;
        }
        let inv_unit = 1.0 / params.unit_length;
        let et = params.early_termination.map(R::of32);
        let mc = params.missing_color;
        let missing = [
            R::of32(mc[0]),
            R::of32(mc[1]),
            R::of32(mc[2]),
            R::of32(mc[3]),
        ];
        let shading = params.shading;
        let table = &ctx.lut.table;
        let last = table.len() - 1;
        let opacity = ctx.opacity.get(level as usize);
        // A weight within rounding of the full step reads `α_Δ` from the table; t is at most
        // ~1e8 voxels (a far camera), so rounding of `w` stays well inside this.
        // A gap between two levels' grids makes a weight larger than `Δ`: exact path too.
        let full = opacity.map_or((0.0, 0.0), |o| {
            (o.delta * (1.0 - 1e-7), o.delta * (1.0 + 1e-7))
        });
        // Such a sample's depth is `τ·Δ/unit_length`, as its `α_Δ` is `1 − exp(−τ·Δ/unit_length)`.
        let tau_full = R::of(opacity.map_or(0.0, |o| o.delta) * inv_unit);
        // Where every `t` of the ray is within 10⁶ steps of 0, the weights `end(k) − end(k−1)`
        // differ from `Δ` by a few roundings of `t` (below 10⁻⁹·Δ): all are full, unchecked.
        let near = grid.t0.abs().max(grid.t1.abs()) <= 1e6 * grid.delta;
        // Runs of macro cells along the ray, by a 3D DDA in stored-voxel space (cells are
        // boxes [m·CELL, (m+1)·CELL) of u): consecutive cells of one kind make one run.
        let cell = CELL as f64;
        let nc = ctx.cells as i64;
        // `match`, not `Option::map`: the closure was an out-of-line call (see `ray`).
        #[allow(clippy::manual_map)]
        let mut dda = match transparent {
            None => None,
            Some(mask) => Some({
                let t = grid.pos(k_lo);
                let mut m = [0i64; 3];
                let mut next = [f64::INFINITY; 3];
                let (dt, step) = (lr.dt, lr.step);
                for a in 0..3 {
                    let u = base[a] + t * slope[a];
                    m[a] = ((u.max(0.0) / cell) as i64).min(nc - 1);
                    if slope[a] != 0.0 {
                        let face = if slope[a] > 0.0 { m[a] + 1 } else { m[a] } as f64 * cell;
                        next[a] = (face - base[a]) * lr.inv_slope[a];
                    }
                }
                let dist = move |m: [i64; 3]| mask[(m[0] + nc * (m[1] + nc * m[2])) as usize];
                (m, next, dt, step, dist)
            }),
        };
        let inv_slope = lr.inv_slope;
        // Counted locally: a counter in `stats` would be a store per sample.
        let (mut samples, mut n_missing) = (0u64, 0u64);
        let mut done = false;
        let mut k = k_lo;
        'cells: while k < k_hi {
            let mut k_end = k_hi;
            if let Some((m, next, dt, step, dist)) = dda.as_mut() {
                // Extend the run while the next cell is of the same kind; `t_out` is where it
                // ends (∞: at the end of the leaf).
                let clear = |m: [i64; 3]| dist(m) != 0;
                let run_clear = clear(*m);
                let mut t_out = f64::INFINITY;
                loop {
                    let r = dist(*m) as i64;
                    if r >= 2 {
                        // Inside a box of clear cells (radius r − 1 around m): jump to where
                        // the ray leaves it instead of stepping through its cells. The cell
                        // found there is re-derived from the position, kept inside the box
                        // except along the exit axis (a rounding error there moves a
                        // position by far less than the voxel of margin that the cell
                        // ranges include, see `CellRange`).
                        let mut t_box = f64::INFINITY;
                        let mut axis = 3;
                        for a in 0..3 {
                            if step[a] != 0 {
                                let face = if step[a] > 0 { m[a] + r } else { m[a] - r + 1 };
                                let t = (face as f64 * cell - base[a]) * inv_slope[a];
                                if t < t_box {
                                    t_box = t;
                                    axis = a;
                                }
                            }
                        }
                        if t_box >= t_exit || axis == 3 {
                            break;
                        }
                        let mut out = false;
                        for a in 0..3 {
                            let c = if a == axis {
                                m[a] + if step[a] > 0 { r } else { -r }
                            } else {
                                let u = base[a] + t_box * slope[a];
                                ((u / cell).floor() as i64).clamp(m[a] - r + 1, m[a] + r - 1)
                            };
                            m[a] = c;
                            out |= c < 0 || c >= nc;
                            if step[a] != 0 {
                                let face = if step[a] > 0 { c + 1 } else { c };
                                next[a] = (face as f64 * cell - base[a]) * inv_slope[a];
                            }
                        }
                        if out {
                            break;
                        }
                        if clear(*m) != run_clear {
                            t_out = t_box;
                            break;
                        }
                        continue;
                    }
                    let a = if next[0] <= next[1] && next[0] <= next[2] {
                        0
                    } else if next[1] <= next[2] {
                        1
                    } else {
                        2
                    };
                    if next[a] >= t_exit {
                        break;
                    }
                    let t_face = next[a];
                    m[a] += step[a];
                    next[a] += dt[a];
                    if m[a] < 0 || m[a] >= nc {
                        // Out of the brick: no sample of the leaf lies there.
                        break;
                    }
                    if clear(*m) != run_clear {
                        t_out = t_face;
                        break;
                    }
                }
                if t_out < f64::INFINITY {
                    // A run may hold no sample at all (shorter than a step): then k stays.
                    k_end = grid.first_at_or_after(t_out).min(k_hi);
                }
                if k_end <= k {
                    continue;
                }
                if run_clear {
                    // Every sample here has opacity 0: account for its stretch of the ray as
                    // marching it would, and take none.
                    self.covered = self.covered.max(grid.end(k_end - 1.0));
                    k = k_end;
                    continue;
                }
            }
            while k < k_end {
                // Batches of samples: the interpolations and table reads of a batch do not
                // depend on each other, so they are computed first, without a branch between
                // them, and overlap in the CPU; only compositing is sequential. The batch
                // computes exactly what one sample at a time would: a sample that compositing
                // never reaches (the ray ended) is computed and dropped, never counted.
                let n = ((k_end - k) as usize).min(BATCH);
                // Structure of arrays: every step below is one loop over the batch's lanes
                // with no branch inside, which the compiler turns into vector instructions
                // (all but the voxel and table reads). Lanes at or past `n` compute clamped,
                // valid values that are dropped. Each lane computes exactly what one sample
                // at a time did.
                let mut ts = [0.0f64; BATCH];
                for (j, t) in ts.iter_mut().enumerate() {
                    *t = grid.t0 + (k + j as f64 + 0.5) * grid.delta;
                }
                if k + BATCH as f64 > grid.count - 1.0 {
                    // The last sample of the ray lies elsewhere (see `SampleGrid::pos`).
                    for (j, t) in ts.iter_mut().enumerate().take(n) {
                        *t = grid.pos(k + j as f64);
                    }
                }
                let mut pos = [[R::ZERO; BATCH]; 3];
                for a in 0..3 {
                    for j in 0..BATCH {
                        pos[a][j] = R::of(base[a] + ts[j] * slope[a]);
                    }
                }
                let (corner, frac) = corners_batch(b, &pos);
                // Where the previous sample's stretch ends: the batch follows on from it
                // when `covered` is there (not a skip's or another level's end).
                let e_prev = grid.t0 + k * grid.delta;
                if let Some(cubes) = cubes.filter(|_| opacity.is_some()) {
                    // Every sample's corners clear (see `clear_cubes`): nothing to interpolate,
                    // the batch adds nothing (shaded or not); the same as the all-clear batch below.
                    if k + (n as f64) < grid.count && self.covered == e_prev {
                        let mut clear = true;
                        for &c in corner.iter().take(n) {
                            clear &= (cubes[c as usize / 64] >> (c % 64)) & 1 == 1;
                        }
                        if clear {
                            self.covered = grid.t0 + (k + n as f64) * grid.delta;
                            samples += n as u64;
                            k += n as f64;
                            continue;
                        }
                    }
                }
                let val = interpolate_batch(voxels, b, &corner, &frac);
                // The LUT read as `transfer::lut_sample` does (entries ⌊c⌋ and ⌊c⌋ + 1),
                // opacity first: most samples are transparent and need no colour. A NaN
                // (missing) value reads entry 0 here and is replaced below.
                let mut i0s = [0u32; BATCH];
                let mut fs = [R::ZERO; BATCH];
                for j in 0..BATCH {
                    let v = val[j];
                    let c = R::lut_coord(&ctx.lut, if v.is_nan() { R::ZERO } else { v });
                    let i0 = c.floor_index().min(last as u32);
                    i0s[j] = i0;
                    fs[j] = c - R::of_index(i0 as usize);
                }
                // Shading's factors for the batch, if a sample of it is visible (the others add
                // nothing whatever their colour), for both paths below: six batched
                // interpolations for the gradients (what one-sample trilinear reads give,
                // vectorised; one sample at a time they cost seven times the sample's own).
                // A lane's interpolated opacity (`α_Δ`, or the LUT's own without a table).
                let alpha_at = |j: usize| {
                    let i0 = i0s[j] as usize;
                    let i1 = (i0 + 1).min(last);
                    let (a0, a1) = match opacity {
                        Some(op) => (op.entries[i0].0[3], op.entries[i1].0[3]),
                        None => (table[i0][3], table[i1][3]),
                    };
                    lerp(R::of32(a0), R::of32(a1), fs[j])
                };
                let light = match &shading {
                    Some(s) => {
                        let mut any = false;
                        for (j, v) in val.iter().enumerate().take(n) {
                            any |= (alpha_at(j) > R::ZERO) & !v.is_nan();
                        }
                        #[allow(clippy::manual_map)]
                        match any {
                            true => {
                                Some(self.light_batch(&gradients_batch(voxels, b, &pos, lc), s))
                            }
                            false => None,
                        }
                    }
                    None => None,
                };
                // The common case, without the general loop's per-sample branches: no missing
                // value, and every sample of the batch inside the ray (not its last) and of the
                // level's full weight, the first following the previous sample (not a skip's or
                // another level's end). The same arithmetic as the general loop below, sample
                // for sample, shaded or not.
                if let Some(op) = opacity {
                    let end = |j: usize| grid.t0 + (k + j as f64 + 1.0) * grid.delta;
                    let mut ok = k + (n as f64) < grid.count && self.covered == e_prev;
                    // `&` and `|`, not `&&` and `||`: one vectorised pass without branches.
                    for (j, v) in val.iter().enumerate() {
                        ok &= (j >= n) | !v.is_nan();
                    }
                    if ok && !near {
                        let mut prev = e_prev;
                        for j in 0..n {
                            let w = end(j) - prev;
                            ok &= (w >= full.0) & (w <= full.1);
                            prev = end(j);
                        }
                    }
                    if ok {
                        // Two copies of the loop, unshaded and shaded, so that the unshaded one
                        // (the common case) carries nothing of the shading.
                        let hit = match &light {
                            None => composite_batch(
                                &mut self.acc,
                                op,
                                &i0s,
                                &fs,
                                n,
                                tau_full,
                                et,
                                |_, e| [e[0], e[1], e[2]],
                            ),
                            Some((lit, spec)) => composite_batch(
                                &mut self.acc,
                                op,
                                &i0s,
                                &fs,
                                n,
                                tau_full,
                                et,
                                |j, e| lit_rgb([e[0], e[1], e[2]], lit[j], spec[j]),
                            ),
                        };
                        stats.early_terminated += hit.is_some() as u64;
                        if let Some(j) = hit {
                            self.covered = end(j);
                            samples += j as u64 + 1;
                            done = true;
                            break 'cells;
                        }
                        self.covered = end(n - 1);
                        samples += n as u64;
                        k += n as f64;
                        continue;
                    }
                }
                let mut alpha = [R::ZERO; BATCH];
                for (j, a) in alpha.iter_mut().enumerate() {
                    *a = alpha_at(j);
                }
                if (0..n).all(|j| alpha[j] <= R::ZERO && !val[j].is_nan()) {
                    // A batch that adds nothing (common in the soft shells of features):
                    // what the loop below does with it, without the per-sample branches.
                    for j in 0..n {
                        let end = grid.end(k + j as f64);
                        if end > self.covered {
                            self.covered = end;
                            samples += 1;
                        }
                    }
                    k += n as f64;
                    continue;
                }
                let shade = |j: usize, rgb: [R; 3]| match &light {
                    Some((lit, spec)) => lit_rgb(rgb, lit[j], spec[j]),
                    None => rgb,
                };
                for j in 0..n {
                    let kk = k + j as f64;
                    let end = grid.end(kk);
                    let w = end - self.covered;
                    if w <= 0.0 {
                        continue;
                    }
                    self.covered = end;
                    samples += 1;
                    let (v, f) = (val[j], fs[j]);
                    let i0 = i0s[j] as usize;
                    let i1 = (i0 + 1).min(last);
                    let rgb_at = || {
                        let (e0, e1) = (table[i0], table[i1]);
                        [
                            lerp(R::of32(e0[0]), R::of32(e1[0]), f),
                            lerp(R::of32(e0[1]), R::of32(e1[1]), f),
                            lerp(R::of32(e0[2]), R::of32(e1[2]), f),
                        ]
                    };
                    let (a0, rgb, is_missing) = if v.is_nan() {
                        n_missing += 1;
                        (missing[3], [missing[0], missing[1], missing[2]], true)
                    } else if let Some(op) = opacity {
                        let a = alpha[j];
                        if a <= R::ZERO {
                            continue;
                        }
                        let rgb = match shading {
                            Some(_) => shade(j, rgb_at()),
                            None => rgb_at(),
                        };
                        let (q0, q1) = (op.entries[i0].0, op.entries[i1].0);
                        let full_w = w >= full.0 && w <= full.1;
                        let w_unit = if full_w {
                            tau_full
                        } else {
                            R::of(w * inv_unit)
                        };
                        let tau_k = w_unit * lerp(R::of32(q0[4]), R::of32(q1[4]), f);
                        let (keep, alpha) = if full_w {
                            (R::ONE - a, a)
                        } else {
                            let (keep, em) = R::exp_expm1(-tau_k);
                            (keep, -em)
                        };
                        if self.composite(rgb, alpha, keep, tau_k, et, stats) {
                            done = true;
                            break 'cells;
                        }
                        continue;
                    } else {
                        let a0 = alpha[j];
                        if a0 <= R::ZERO {
                            continue;
                        }
                        (a0, rgb_at(), false)
                    };
                    // LUT entries and the missing colour are finite (validated): no NaN here.
                    let a0 = if a0 > R::ONE { R::ONE } else { a0 };
                    if a0 <= R::ZERO {
                        continue;
                    }
                    let rgb = match (shading, is_missing) {
                        (Some(_), false) => shade(j, rgb),
                        _ => rgb,
                    };
                    if a0 >= R::ONE {
                        // α₀ = 1 is opaque at any step: nothing behind matters.
                        let acc = &mut self.acc;
                        let tr = acc.transmittance;
                        for (c, &x) in acc.color.iter_mut().zip(&rgb) {
                            *c = *c + tr * x;
                        }
                        acc.transmittance = R::ZERO;
                        acc.tau = R::INFINITY;
                        acc.tau_c = R::ZERO;
                        acc.tau_part = R::ZERO;
                        acc.pending = 0;
                        stats.opaque += 1;
                        done = true;
                        break 'cells;
                    }
                    let tau_k = -R::of(w * inv_unit) * R::log1p_neg(a0);
                    let (keep, em) = R::exp_expm1(-tau_k);
                    if self.composite(rgb, -em, keep, tau_k, et, stats) {
                        done = true;
                        break 'cells;
                    }
                }
                k += n as f64;
            }
        }
        stats.samples += samples;
        stats.missing_samples += n_missing;
        done
    }

    /// Adds a sample of opacity `alpha` (transmittance factor `keep = 1 − alpha`, optical
    /// depth `tau_k`) and colour `rgb`; true when the ray terminates early.
    #[inline(always)]
    fn composite(
        &mut self,
        rgb: [R; 3],
        alpha: R,
        keep: R,
        tau_k: R,
        et: Option<R>,
        stats: &mut RenderStats,
    ) -> bool {
        let done = self.acc.add(rgb, alpha, keep, tau_k, et, true);
        stats.early_terminated += done as u64;
        done
    }

    /// Blinn-Phong with a headlight: light and view both along `−d`, so the half vector is
    /// the light direction and the highlight is `cos^shininess`. Two-sided, since the
    /// gradient's sign says nothing about which side of a feature the eye is on.
    ///
    /// Lighting factors per lane from the batch's gradients ([`gradients_batch`]): the
    /// shaded colour is `rgb·lit + spec`; a lane left unshaded (a gradient too short for a
    /// normal, or NaN from a missing neighbour) gets `(1, 0)`, which gives `rgb` exactly.
    // Always inlined: out of line it was compiled without the AVX2 build's features.
    #[inline(always)]
    fn light_batch(&self, grad: &[[R; BATCH]; 3], s: &super::Shading) -> ([R; BATCH], [R; BATCH]) {
        let thr = R::of(s.min_gradient as f64 * self.ctx.lut.width.abs());
        let sp = [
            R::of32(s.spacing[0]),
            R::of32(s.spacing[1]),
            R::of32(s.spacing[2]),
        ];
        let mut lit = [R::ONE; BATCH];
        let mut cos = [R::ONE; BATCH];
        let mut shaded = [false; BATCH];
        for j in 0..BATCH {
            let g = [grad[0][j], grad[1][j], grad[2][j]];
            let gv = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            // `>` is false for NaN.
            let on = gv > thr;
            let gw = [g[0] / sp[0], g[1] / sp[1], g[2] / sp[2]];
            let gwn = (gw[0] * gw[0] + gw[1] * gw[1] + gw[2] * gw[2]).sqrt();
            // World normal · world direction: the spacing cancels in the dot product.
            let dot = g[0] * self.dir[0] + g[1] * self.dir[1] + g[2] * self.dir[2];
            let c = (dot.abs() / (gwn * self.dir_world)).min(R::ONE);
            shaded[j] = on;
            cos[j] = if on { c } else { R::ONE };
            lit[j] = if on {
                R::of32(s.ambient) + R::of32(s.diffuse) * c
            } else {
                R::ONE
            };
        }
        let p = R::powf_batch(&cos, R::of32(s.shininess));
        let mut spec = [R::ZERO; BATCH];
        for j in 0..BATCH {
            spec[j] = if shaded[j] {
                R::of32(s.specular) * p[j]
            } else {
                R::ZERO
            };
        }
        (lit, spec)
    }
}

/// A ray's compositing state.
#[derive(Clone, Copy)]
struct Composite<R: Real> {
    /// Premultiplied colour.
    color: [R; 3],
    /// Kahan sum of the optical depth and its compensation.
    tau: R,
    tau_c: R,
    /// Depth of the samples since the last flush into the Kahan sum, and their number.
    tau_part: R,
    pending: u32,
    /// Transmittance before the next sample: `exp(−tau)` at a flush, carried as
    /// `T·exp(−τ_k)` between flushes.
    transmittance: R,
}

impl<R: Real> Composite<R> {
    /// Adds the pending depth to the Kahan sum and re-derives the transmittance from it.
    #[inline(always)]
    fn flush(&mut self) {
        if self.pending == 0 {
            return;
        }
        // Kahan: the compensation keeps millions of tiny depths from being rounded away.
        let y = self.tau_part - self.tau_c;
        let s = self.tau + y;
        self.tau_c = (s - self.tau) - y;
        self.tau = s;
        self.tau_part = R::ZERO;
        self.pending = 0;
        self.transmittance = R::exp_expm1(-self.tau).0;
    }

    /// Adds a sample as [`March::composite`] describes; true when the ray terminates early
    /// (the caller counts it). A sample that is not `visible` (`alpha = 0`) does not count
    /// towards the next flush.
    #[inline(always)]
    fn add(
        &mut self,
        rgb: [R; 3],
        alpha: R,
        keep: R,
        tau_k: R,
        et: Option<R>,
        visible: bool,
    ) -> bool {
        let tr = self.transmittance;
        let contrib = tr * alpha;
        self.color[0] = self.color[0] + contrib * rgb[0];
        self.color[1] = self.color[1] + contrib * rgb[1];
        self.color[2] = self.color[2] + contrib * rgb[2];
        // Between flushes T is carried as T·exp(−τ_k): one multiply instead of an exp on the
        // loop-carried path; the flush every `R::FLUSH` visible samples bounds the drift to
        // that many roundings (the depth itself stays exact).
        self.tau_part = self.tau_part + tau_k;
        self.pending += visible as u32;
        if self.pending >= R::FLUSH {
            self.flush();
        } else {
            self.transmittance = tr * keep;
        }
        matches!(et, Some(th) if self.transmittance < th)
    }
}

/// The fast path's compositing of a batch's first `n` samples (see `March::leaf`): the table
/// entries `i0s`/`fs` read with one 8-wide lerp each, the colour passed through `tint` (the
/// lane and the entry; shading), full-weight depth `tau_full·τ`; the lane where the ray
/// terminates early, if it does.
///
/// Transparent samples are composited too, without a branch (which mispredicts in the soft
/// shells of features): with `α = 0` the colour gains `T·0·rgb = +0`, `T` is multiplied by 1
/// and the depth gains 0 (selected, not `Δ·τ`: a zero interpolated opacity may interpolate a
/// depth that is not quite 0), all exactly; only visible samples count towards the next flush.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn composite_batch<R: Real>(
    acc: &mut Composite<R>,
    op: &OpacityTable,
    i0s: &[u32; BATCH],
    fs: &[R; BATCH],
    n: usize,
    tau_full: R,
    et: Option<R>,
    tint: impl Fn(usize, &[R; 8]) -> [R; 3],
) -> Option<usize> {
    for j in 0..n {
        let i0 = i0s[j] as usize;
        let (e0, e1) = (&op.entries[i0].0, &op.entries[i0 + 1].0);
        let f = fs[j];
        // All of the entry at once (one vector operation).
        let mut e = [R::ZERO; 8];
        for c in 0..8 {
            e[c] = lerp(R::of32(e0[c]), R::of32(e1[c]), f);
        }
        let a = e[3];
        let visible = a > R::ZERO;
        let tau_k = if visible { tau_full * e[4] } else { R::ZERO };
        if acc.add(tint(j, &e), a, R::ONE - a, tau_k, et, visible) {
            return Some(j);
        }
    }
    None
}

/// Central-difference gradients of the interpolated field for a batch of positions
/// (`u[axis][lane]`, stored-voxel coordinates of a brick of level constants `lc`): per lane and
/// axis `(f(u + e_a) − f(u − e_a))·2^-s/2`, the difference of two trilinear reads ±1 voxel
/// of the leaf's level apart (2·2^s level-0 voxels), lane by lane the same arithmetic.
#[inline(always)]
fn gradients_batch<R: Real>(
    voxels: &[f32],
    b: usize,
    u: &[[R; BATCH]; 3],
    lc: LevelConst,
) -> [[R; BATCH]; 3] {
    let mut grad = [[R::ZERO; BATCH]; 3];
    for a in 0..3 {
        let (mut up, mut dn) = (*u, *u);
        for j in 0..BATCH {
            up[a][j] = u[a][j] + R::ONE;
            dn[a][j] = u[a][j] - R::ONE;
        }
        let (cu, fu) = corners_batch(b, &up);
        let vu = interpolate_batch(voxels, b, &cu, &fu);
        let (cd, fd) = corners_batch(b, &dn);
        let vd = interpolate_batch(voxels, b, &cd, &fd);
        let scale = R::of(0.5 * lc.inv_scale[a]);
        for j in 0..BATCH {
            grad[a][j] = (vu[j] - vd[j]) * scale;
        }
    }
    grad
}

/// Trilinear interpolation of a `b³` brick for a batch of continuous stored-voxel coordinates
/// (`u[axis][lane]`, voxel `j`'s centre at `j`), written as loops over the lanes so that they
/// vectorise, in two halves: this one gives per lane the index of the lowest of the eight
/// corner voxels and the fractions along each axis, [`interpolate_batch`] the values.
///
/// Any NaN corner makes the result NaN, even with a zero weight: the rule for missing
/// samples, which the GPU renderer follows too (the texture unit alone drops zero-weight
/// corners; `volt_sample` in kernels/render.cu re-fetches). `u` is clamped to the brick, so a
/// position a rounding error outside it reads the border instead of panicking. (The tests
/// hold the one-sample form this must equal, `trilinear`.)
#[inline(always)]
fn corners_batch<R: Real>(b: usize, u: &[[R; BATCH]; 3]) -> ([u32; BATCH], [[R; BATCH]; 3]) {
    let top = R::of_index(b - 1);
    let mut f = [[R::ZERO; BATCH]; 3];
    let mut base = [0u32; BATCH];
    let (sy, sz) = (b, b * b);
    let stride = [1u32, sy as u32, sz as u32];
    for a in 0..3 {
        for j in 0..BATCH {
            let x = if u[a][j] < R::ZERO {
                R::ZERO
            } else if u[a][j] > top {
                top
            } else {
                u[a][j]
            };
            let fl = x.floor_index().min(b as u32 - 2);
            f[a][j] = x - R::of_index(fl as usize);
            base[j] += fl * stride[a];
        }
    }
    (base, f)
}

/// The second half of [`corners_batch`].
#[inline(always)]
fn interpolate_batch<R: Real>(
    voxels: &[f32],
    b: usize,
    base: &[u32; BATCH],
    f: &[[R; BATCH]; 3],
) -> [R; BATCH] {
    let (sy, sz) = (b, b * b);
    let mut c = [[R::ZERO; BATCH]; 4];
    for j in 0..BATCH {
        let i = base[j] as usize;
        let s = &voxels[i..i + sz + sy + 2];
        let v = |k: usize| R::of32(s[k]);
        c[0][j] = lerp(v(0), v(1), f[0][j]);
        c[1][j] = lerp(v(sy), v(sy + 1), f[0][j]);
        c[2][j] = lerp(v(sz), v(sz + 1), f[0][j]);
        c[3][j] = lerp(v(sz + sy), v(sz + sy + 1), f[0][j]);
    }
    let mut out = [R::ZERO; BATCH];
    for j in 0..BATCH {
        let c0 = lerp(c[0][j], c[1][j], f[1][j]);
        let c1 = lerp(c[2][j], c[3][j], f[1][j]);
        out[j] = lerp(c0, c1, f[2][j]);
    }
    out
}

/// A colour lit by [`March::light_batch`]'s factors of its lane: `rgb·lit + spec`.
#[inline(always)]
fn lit_rgb<R: Real>(rgb: [R; 3], lit: R, spec: R) -> [R; 3] {
    [
        rgb[0] * lit + spec,
        rgb[1] * lit + spec,
        rgb[2] * lit + spec,
    ]
}

#[inline(always)]
fn lerp<R: Real>(a: R, b: R, t: R) -> R {
    a + (b - a) * t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Shading;
    use crate::camera::Camera;
    use crate::pagetable::{self, BlockPool, NodeState};
    use crate::store::{load_level, write_analytic_volume};
    use std::path::Path;
    use volt_format::{BrickKind, DType, MappedFile, VoltIndex};

    /// Trilinear interpolation of one position, the form that [`corners_batch`] and
    /// [`interpolate_batch`] must equal lane by lane (the march's before it was batched).
    fn trilinear<R: Real>(voxels: &[f32], b: usize, u: [R; 3]) -> R {
        let top = R::of_index(b - 1);
        let mut i = [0usize; 3];
        let mut f = [R::ZERO; 3];
        for a in 0..3 {
            // Plain comparisons, not `max`/`min` (whose NaN rules cost several instructions):
            // positions are never NaN.
            let x = if u[a] < R::ZERO {
                R::ZERO
            } else if u[a] > top {
                top
            } else {
                u[a]
            };
            // x ≥ 0, so truncation is the floor; b − 2 keeps the +1 neighbour inside.
            let fl = x.index().min(b - 2);
            i[a] = fl;
            f[a] = x - R::of_index(fl);
        }
        let (sy, sz) = (b, b * b);
        let base = i[0] + sy * i[1] + sz * i[2];
        // One bounds check for the 2×2×2 neighbourhood instead of eight.
        let s = &voxels[base..base + sz + sy + 2];
        let v = |k: usize| R::of32(s[k]);
        let c00 = lerp(v(0), v(1), f[0]);
        let c10 = lerp(v(sy), v(sy + 1), f[0]);
        let c01 = lerp(v(sz), v(sz + 1), f[0]);
        let c11 = lerp(v(sz + sy), v(sz + sy + 1), f[0]);
        let c0 = lerp(c00, c10, f[1]);
        let c1 = lerp(c01, c11, f[1]);
        lerp(c0, c1, f[2])
    }

    /// A file, its index, and a ready page table, store and device geometry for one cut.
    struct Scene {
        map: MappedFile,
        index: VoltIndex,
        dg: DeviceGeometry,
    }

    impl Scene {
        fn new(
            dir: &Path,
            name: &str,
            dims: [u64; 3],
            brick: u32,
            f: impl Fn(usize, [u64; 3]) -> f64 + Sync,
        ) -> Scene {
            let path = dir.join(name);
            write_analytic_volume(&path, dims, brick, DType::F32, f).unwrap();
            let map = MappedFile::open(&path).unwrap();
            let index = VoltIndex::parse(map.bytes()).unwrap();
            let dg = DeviceGeometry::new(&index.geometry).unwrap();
            Scene { map, index, dg }
        }

        /// The uniform cut at `level`; bricks without a valid voxel become empty leaves when
        /// `cull_empty`.
        fn level(&self, level: usize, cull_empty: bool) -> (Vec<u32>, BrickStore) {
            let n = self.index.geometry.nodes.len() as u32;
            let mut pool =
                BlockPool::new(BlockPool::grid_for(n, [4096, 2048, 128]).unwrap()).unwrap();
            let mut store = BrickStore::for_pool(&self.index, &pool);
            let (pt, _) = load_level(
                &mut store,
                &mut pool,
                &self.index,
                self.map.bytes(),
                level,
                |e| cull_empty && e.kind == BrickKind::Empty,
            )
            .unwrap();
            (pt, store)
        }

        /// A cut from a per-node decision (split or not); every leaf loaded.
        fn cut(&self, split: impl Fn(u32) -> bool) -> (Vec<u32>, BrickStore) {
            let geo = &self.index.geometry;
            let n = geo.nodes.len() as u32;
            let mut pool =
                BlockPool::new(BlockPool::grid_for(n, [4096, 2048, 128]).unwrap()).unwrap();
            let mut store = BrickStore::for_pool(&self.index, &pool);
            let mut loads = Vec::new();
            let pt = pagetable::build(geo, |node| {
                if !geo.nodes[node as usize].is_leaf() && split(node) {
                    NodeState::Above
                } else {
                    let b = pool.alloc().unwrap();
                    loads.push((b, node));
                    NodeState::Leaf {
                        block: Some(pool.coords(b)),
                    }
                }
            })
            .unwrap();
            store.stage(&self.index, self.map.bytes(), &loads).unwrap();
            (pt, store)
        }
    }

    fn params(w: u32, h: u32, lut: Vec<[f32; 4]>, range: (f64, f64)) -> RenderParams {
        RenderParams {
            early_termination: None,
            background: [0.0; 4],
            ..RenderParams::new(w, h, lut, range)
        }
    }

    /// A LUT of one colour and opacity whatever the value.
    fn flat_lut(rgb: [f32; 3], alpha: f32) -> Vec<[f32; 4]> {
        vec![[rgb[0], rgb[1], rgb[2], alpha]; 4]
    }

    /// A LUT whose colour and opacity vary with the value over `[0, 1]`.
    fn ramp_lut() -> Vec<[f32; 4]> {
        (0..256)
            .map(|i| {
                let x = i as f32 / 255.0;
                [x, 1.0 - x, 0.5 + 0.5 * (6.0 * x).sin(), 0.08 * x]
            })
            .collect()
    }

    /// [`ramp_lut`] made transparent below 0.6: most of a smooth volume is clear.
    fn sparse_lut() -> Vec<[f32; 4]> {
        ramp_lut()
            .into_iter()
            .enumerate()
            .map(|(i, mut e)| {
                e[3] = if i < 153 {
                    0.0
                } else {
                    0.3 * (i - 153) as f32 / 102.0
                };
                e
            })
            .collect()
    }

    fn smooth(_l: usize, i: [u64; 3]) -> f64 {
        let [x, y, z] = i.map(|v| v as f64 + 0.5);
        0.5 + 0.45 * (0.2 * x).sin() * (0.15 * y + 0.4).cos() * (0.1 * z + 0.3).sin()
    }

    /// Rays of pixel `(x, y)` from a list (row-major, `w` per row).
    fn listed(
        rays: &[([f64; 3], [f64; 3])],
        w: u32,
    ) -> impl Fn(u32, u32) -> ([f64; 3], [f64; 3]) + Sync + '_ {
        move |x, y| rays[(y * w + x) as usize]
    }

    fn camera_rays(
        cam: Camera,
        w: u32,
        h: u32,
    ) -> impl Fn(u32, u32) -> ([f64; 3], [f64; 3]) + Sync {
        move |x, y| {
            let r = cam.ray(x as f64, y as f64, w, h);
            (r.origin, r.dir)
        }
    }

    fn unit(d: [f64; 3]) -> [f64; 3] {
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        d.map(|c| c / n)
    }

    /// Length of the ray inside the volume (an independent slab computation).
    fn inside_length(o: [f64; 3], d: [f64; 3], dims: [u64; 3]) -> f64 {
        let d = unit(d);
        let dims = dims.map(|v| v as f64);
        clip_ray(o, d, dims).map_or(0.0, |(a, b)| b - a)
    }

    /// Rays that cross the volume of `dims` along each axis, both ways, and obliquely.
    fn slab_rays(dims: [u64; 3]) -> Vec<([f64; 3], [f64; 3])> {
        let [x, y, z] = dims.map(|v| v as f64);
        let mut rays = vec![
            ([-3.0, 0.43 * y, 0.52 * z], [1.0, 0.0, 0.0]),
            ([0.61 * x, y + 5.0, 0.25 * z], [0.0, -1.0, 0.0]),
            ([0.37 * x, 0.81 * y, -1.0], [0.0, 0.0, 1.0]),
            ([x + 1.0, 0.5 * y, 0.5 * z], [-1.0, 0.0, 0.0]),
        ];
        for k in 0..12 {
            let a = k as f64 * 0.5;
            let d = unit([a.cos(), a.sin(), 0.3 + 0.1 * k as f64]);
            let centre = [0.5 * x + 3.0 * a.sin(), 0.5 * y, 0.5 * z];
            let o = [0, 1, 2].map(|i| centre[i] - 1000.0 * d[i]);
            rays.push((o, d));
        }
        rays
    }

    #[test]
    fn homogeneous_slab_is_exact_for_any_step_brick_and_level() {
        let dir = tempfile::tempdir().unwrap();
        let dims = [130u64, 70, 40];
        let rays = slab_rays(dims);
        let rgb = [0.2f32, 0.7, 0.9];
        for brick in [16u32, 32, 64] {
            for (name, f) in [
                ("constant", (|_, _| 1.0) as fn(usize, [u64; 3]) -> f64),
                ("varying", |l, i| {
                    (i[0] + 2 * i[1] + 3 * i[2] + l as u64) as f64
                }),
            ] {
                let sc = Scene::new(dir.path(), &format!("{name}-{brick}.volt"), dims, brick, f);
                let depth = sc.index.geometry.depth() as usize;
                assert!(depth >= 2, "the test wants at least three levels");
                for level in [0, 1, depth] {
                    let (pt, store) = sc.level(level, false);
                    for (alpha0, unit_len) in [(0.01f32, 1.0f64), (0.3, 7.5), (1e-6, 1.0)] {
                        for step in [0.1, 0.5, 1.0, 2.3] {
                            for reference in [false, true] {
                                let p = RenderParams {
                                    step,
                                    unit_length: unit_len,
                                    reference,
                                    ..params(
                                        rays.len() as u32,
                                        1,
                                        flat_lut(rgb, alpha0),
                                        (0.0, 1.0),
                                    )
                                };
                                let (im, st) = render(
                                    &p,
                                    &pt,
                                    &sc.dg,
                                    &store,
                                    listed(&rays, rays.len() as u32),
                                )
                                .unwrap();
                                assert_eq!(st.nan_pixels + st.capped_rays, 0);
                                for (i, &(o, d)) in rays.iter().enumerate() {
                                    let l = inside_length(o, d, dims);
                                    assert!(l > 10.0);
                                    let want =
                                        -((l / unit_len) * (-(alpha0 as f64)).ln_1p()).exp_m1();
                                    let px = im.pixel(i as u32, 0);
                                    let rel = (px[3] as f64 - want).abs() / want;
                                    let ctx = format!(
                                        "{name} B={brick} level {level} α₀={alpha0} step {step} \
                                         ref {reference} ray {i}: {} vs {want}",
                                        px[3]
                                    );
                                    assert!(rel <= 1e-4, "{ctx} (rel {rel:e})");
                                    for c in 0..3 {
                                        let want_c = rgb[c] as f64 * want;
                                        let rel = (px[c] as f64 - want_c).abs() / want_c;
                                        assert!(rel <= 1e-4, "{ctx} channel {c} (rel {rel:e})");
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn seams_are_invisible() {
        let dir = tempfile::tempdir().unwrap();
        let dims = [50u64, 50, 50];
        let small = Scene::new(dir.path(), "b16.volt", dims, 16, smooth);
        let one = Scene::new(dir.path(), "b64.volt", dims, 64, smooth);
        assert_eq!(one.index.geometry.nodes.len(), 1);
        assert!(small.index.geometry.leaf_count() == 125);
        let (pt_s, st_s) = small.level(0, false);
        let (pt_1, st_1) = one.level(0, false);
        let (w, h) = (64, 48);
        let mut cam = Camera::looking_at([-30.0, -45.0, 70.0], [25.0, 25.0, 25.0]);
        cam.fov_y_deg = 40.0;
        for shading in [None, Some(Shading::default())] {
            for reference in [false, true] {
                for step in [0.5, 0.37] {
                    let p = RenderParams {
                        shading,
                        reference,
                        step,
                        ..params(w, h, ramp_lut(), (0.0, 1.0))
                    };
                    let (a, sa) =
                        render(&p, &pt_s, &small.dg, &st_s, camera_rays(cam, w, h)).unwrap();
                    let (b, sb) =
                        render(&p, &pt_1, &one.dg, &st_1, camera_rays(cam, w, h)).unwrap();
                    let diff = a.max_abs_diff(&b);
                    assert!(
                        diff <= 1e-5,
                        "shading {} ref {reference} step {step}: max diff {diff}",
                        shading.is_some()
                    );
                    assert_eq!(sa.samples, sb.samples, "same sample positions");
                    assert!(sa.data_leaves > sb.data_leaves);
                    assert!(a.rgba.chunks(4).any(|px| px[3] > 0.1), "sees the volume");
                }
            }
        }
    }

    #[test]
    fn reference_and_f32_paths_agree() {
        let dir = tempfile::tempdir().unwrap();
        let sc = Scene::new(dir.path(), "r.volt", [50, 40, 30], 16, smooth);
        let (pt, store) = sc.level(0, false);
        let cam = Camera::looking_at([-20.0, -40.0, 60.0], [25.0, 20.0, 15.0]);
        for shading in [None, Some(Shading::default())] {
            let p = RenderParams {
                shading,
                ..params(40, 40, ramp_lut(), (0.0, 1.0))
            };
            let (a, _) = render(&p, &pt, &sc.dg, &store, camera_rays(cam, 40, 40)).unwrap();
            let p = RenderParams {
                reference: true,
                ..p
            };
            let (b, _) = render(&p, &pt, &sc.dg, &store, camera_rays(cam, 40, 40)).unwrap();
            let diff = a.max_abs_diff(&b);
            assert!(diff <= 1e-4, "{diff}");
        }
    }

    /// Expected sample count of a uniform-level render: every grid sample of every ray.
    fn grid_samples(rays: &[([f64; 3], [f64; 3])], dims: [u64; 3], delta: f64) -> u64 {
        rays.iter()
            .filter_map(|&(o, d)| clip_ray(o, unit(d), dims.map(|v| v as f64)))
            .map(|(a, b)| SampleGrid::new(a, b, delta).count as u64)
            .sum()
    }

    #[test]
    fn hard_cameras_and_rays() {
        let dir = tempfile::tempdir().unwrap();
        let dims = [50u64, 40, 30];
        let [dx, dy, dz] = dims.map(|v| v as f64);
        let sc = Scene::new(dir.path(), "h.volt", dims, 16, |_, i| {
            1.0 + 0.01 * i[0] as f64
        });
        let (pt, store) = sc.level(0, false);
        let alpha0 = 0.05f32;
        let lut = flat_lut([1.0; 3], alpha0);
        let check = |name: &str, im: &Image, st: &RenderStats, must_see: bool| {
            assert_eq!(st.nan_pixels, 0, "{name}");
            assert_eq!(st.capped_rays, 0, "{name}");
            assert!(im.rgba.iter().all(|v| v.is_finite()), "{name}");
            if must_see {
                assert!(
                    im.rgba.chunks(4).any(|p| p[3] > 0.01),
                    "{name}: all background"
                );
            }
        };
        let p = params(32, 32, lut.clone(), (0.0, 2.0));

        // inside the volume: every ray starts inside, so every pixel sees something
        let mut cam = Camera::looking_at([25.0, 20.0, 15.0], [40.0, 35.0, 5.0]);
        cam.fov_y_deg = 90.0;
        let (im, st) = render(&p, &pt, &sc.dg, &store, camera_rays(cam, 32, 32)).unwrap();
        check("inside", &im, &st, true);
        assert_eq!(st.rays_hit, 32 * 32);
        assert!(im.rgba.chunks(4).all(|p| p[3] > 0.2));

        // on a face, looking in
        let cam = Camera::looking_at([0.0, 20.0, 15.0], [50.0, 20.0, 15.0]);
        let (im, st) = render(&p, &pt, &sc.dg, &store, camera_rays(cam, 32, 32)).unwrap();
        check("on a face", &im, &st, true);
        assert_eq!(st.rays_hit, 32 * 32);

        // far away: 10⁶ volume sizes, a field of view that just holds the volume
        let centre = [25.0, 20.0, 15.0];
        let dist = 1e6 * 50.0;
        let cam = Camera {
            position: [
                centre[0] + dist * 0.6,
                centre[1] - dist * 0.64,
                centre[2] + dist * 0.48,
            ],
            look_at: centre,
            up: [0.0, 0.0, 1.0],
            fov_y_deg: (2.0 * (40.0f64 / dist).atan()).to_degrees(),
            orthographic: None,
        };
        let (im, st) = render(&p, &pt, &sc.dg, &store, camera_rays(cam, 32, 32)).unwrap();
        check("far", &im, &st, true);
        assert!(im.pixel(16, 16)[3] > 0.5);

        // exactly axis-aligned rays, on brick faces (multiples of 12) and volume faces
        let mut rays = Vec::new();
        for axis in 0..3 {
            for sign in [1.0, -1.0] {
                let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                for a in [0.0, 0.5, 11.999, 12.0, 24.0, 29.5, 30.0] {
                    for b in [0.0, 12.0, 12.25, 30.0] {
                        let mut o = [0.0; 3];
                        o[axis] = if sign > 0.0 {
                            -2.0
                        } else {
                            dims[axis] as f64 + 2.0
                        };
                        o[u] = a.min(dims[u] as f64);
                        o[v] = b.min(dims[v] as f64);
                        let mut d = [0.0; 3];
                        d[axis] = sign;
                        rays.push((o, d));
                    }
                }
            }
        }
        // grazing rays: nearly parallel to brick faces and volume faces, crossing them
        for eps in [1e-3, 1e-7, 1e-12] {
            rays.push(([-1.0, 12.0 - 0.5 * eps * 52.0, 7.0], [1.0, eps, 0.0]));
            rays.push(([-1.0, 24.0 + 0.5 * eps * 52.0, 7.0], [1.0, -eps, 0.0]));
            rays.push(([-1.0, 7.0, 12.0], [1.0, 0.0, -eps]));
            rays.push(([-1.0, dy - 1e-9, 12.0], [1.0, eps, eps]));
            rays.push(([dx + 1.0, 0.5 * eps, 24.0], [-1.0, -eps, 0.0]));
            rays.push(([-1.0, 12.0, 24.0], [1.0, eps, -eps]));
        }
        // rays lying in a volume face
        rays.push(([-1.0, 0.0, 5.0], [1.0, 0.0, 0.0]));
        rays.push(([-1.0, dy, dz], [1.0, 0.0, 0.0]));
        rays.push(([0.0, -1.0, 0.0], [0.0, 1.0, 0.0]));
        let n = rays.len() as u32;
        for step in [0.5, 0.1] {
            let p = RenderParams {
                step,
                ..params(n, 1, lut.clone(), (0.0, 2.0))
            };
            let (im, st) = render(&p, &pt, &sc.dg, &store, listed(&rays, n)).unwrap();
            check("axis-aligned and grazing", &im, &st, true);
            // every sample of every ray's grid taken exactly once, and the slab law holds
            assert_eq!(st.samples, grid_samples(&rays, dims, step));
            for (i, &(o, d)) in rays.iter().enumerate() {
                let l = inside_length(o, d, dims);
                let want = -((l) * (-(alpha0 as f64)).ln_1p()).exp_m1();
                let got = im.pixel(i as u32, 0)[3] as f64;
                assert!(
                    (got - want).abs() <= 1e-4 * want.max(1e-30),
                    "ray {i} {o:?} {d:?}: {got} vs {want} (L = {l})"
                );
            }
        }

        // rays that miss, and degenerate ones
        let bad = [
            ([-1.0, -1.0, -1.0], [-1.0, 0.0, 0.0]),
            ([-1.0, 40.5, 3.0], [1.0, 0.0, 0.0]),
            ([5.0, 5.0, 5.0], [0.0, 0.0, 0.0]),
            ([f64::NAN, 5.0, 5.0], [1.0, 0.0, 0.0]),
            ([5.0, 5.0, 5.0], [1e-300, 1e-310, 0.0]),
            ([5.0, 5.0, 5.0], [1e300, 1e300, 1e300]),
        ];
        let p = params(bad.len() as u32, 1, lut.clone(), (0.0, 2.0));
        let (im, st) = render(&p, &pt, &sc.dg, &store, listed(&bad, bad.len() as u32)).unwrap();
        check("bad rays", &im, &st, false);
        assert_eq!(st.invalid_rays, 2);
        assert_eq!(&im.rgba[..16], &[0.0; 16]);
        assert!(im.pixel(4, 0)[3] > 0.0 && im.pixel(5, 0)[3] > 0.0);
    }

    #[test]
    fn random_rays_take_every_sample_once() {
        let dir = tempfile::tempdir().unwrap();
        let dims = [61u64, 37, 25];
        let sc = Scene::new(dir.path(), "rr.volt", dims, 8, |_, i| i[1] as f64);
        let (pt, store) = sc.level(0, false);
        let mut s = 0x9E3779B97F4A7C15u64;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut rays = Vec::new();
        for k in 0..4000 {
            // origins on integer and brick-face coordinates often, to provoke ties
            let coord = |r: f64, n: u64| {
                if k % 3 == 0 {
                    ((r * n as f64 / 4.0).round() * 4.0).min(n as f64)
                } else {
                    r * (n as f64 + 20.0) - 10.0
                }
            };
            let o = [
                coord(rnd(), dims[0]),
                coord(rnd(), dims[1]),
                coord(rnd(), dims[2]),
            ];
            let mut d = [rnd() - 0.5, rnd() - 0.5, rnd() - 0.5];
            if k % 5 == 0 {
                d[k % 3] = 0.0;
            }
            if k % 7 == 0 {
                d[(k + 1) % 3] *= 1e-9;
            }
            rays.push((o, d));
        }
        let n = rays.len() as u32;
        let p = RenderParams {
            step: 0.3,
            ..params(n, 1, flat_lut([1.0; 3], 0.02), (0.0, 100.0))
        };
        let (im, st) = render(&p, &pt, &sc.dg, &store, listed(&rays, n)).unwrap();
        assert_eq!(st.nan_pixels + st.capped_rays, 0);
        assert_eq!(st.samples, grid_samples(&rays, dims, 0.3));
        for (i, &(o, d)) in rays.iter().enumerate() {
            let l = inside_length(o, d, dims);
            let want = -(l * (-0.02f64).ln_1p()).exp_m1();
            let got = im.pixel(i as u32, 0)[3] as f64;
            assert!(
                (got - want).abs() <= 1e-4 * want + 1e-7,
                "ray {i}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn mixed_cut_stays_close_to_the_slab_law() {
        let dir = tempfile::tempdir().unwrap();
        let dims = [130u64, 70, 40];
        let sc = Scene::new(dir.path(), "m.volt", dims, 16, |_, _| 1.0);
        let geo = &sc.index.geometry;
        // split nodes whose index is not a multiple of 3: a ragged cut over all levels
        let (pt, store) = sc.cut(|n| n % 3 != 0);
        let levels: std::collections::HashSet<u8> =
            (0..geo.nodes.len()).map(|i| geo.nodes[i].level).collect();
        assert!(levels.len() > 2);
        let rays = slab_rays(dims);
        let n = rays.len() as u32;
        for step in [0.5, 1.0] {
            let p = RenderParams {
                step,
                ..params(n, 1, flat_lut([1.0; 3], 0.02), (0.0, 2.0))
            };
            let (im, st) = render(&p, &pt, &sc.dg, &store, listed(&rays, n)).unwrap();
            assert_eq!(st.nan_pixels + st.capped_rays, 0);
            let max_delta = step * (1u64 << geo.depth()) as f64;
            for (i, &(o, d)) in rays.iter().enumerate() {
                let l = inside_length(o, d, dims);
                let got = im.pixel(i as u32, 0)[3] as f64;
                let law = |l: f64| -(l * (-0.02f64).ln_1p()).exp_m1();
                assert!(
                    law(l - max_delta) - 1e-6 <= got && got <= law(l) + 1e-6,
                    "ray {i}: {got} outside [{}, {}]",
                    law(l - max_delta),
                    law(l)
                );
            }
        }
    }

    #[test]
    fn empty_leaves_missing_voxels_and_early_termination() {
        let dir = tempfile::tempdir().unwrap();
        let dims = [60u64, 12, 12];
        // x < 24 missing: level-0 brick 0 has no valid voxel (an empty leaf), brick 1 some
        let sc = Scene::new(dir.path(), "e.volt", dims, 16, |l, i| {
            if (i[0] << l) < 24 {
                f64::NAN
            } else {
                1.0
            }
        });
        let (pt_cull, st_cull) = sc.level(0, true);
        let (pt_all, st_all) = sc.level(0, false);
        let alpha0 = 0.05f32;
        let rays: Vec<_> = (0..8)
            .map(|k| ([-1.0, 1.5 + k as f64, 6.3], [1.0, 0.0, 0.0]))
            .collect();
        let p = RenderParams {
            step: 0.1,
            ..params(8, 1, flat_lut([1.0; 3], alpha0), (0.0, 2.0))
        };
        // without cell skipping, to count what the leaves alone save
        let p_plain = RenderParams {
            cell_skipping: false,
            ..p.clone()
        };
        let (a, sa) = render(&p_plain, &pt_cull, &sc.dg, &st_cull, listed(&rays, 8)).unwrap();
        let (b, sb) = render(&p_plain, &pt_all, &sc.dg, &st_all, listed(&rays, 8)).unwrap();
        assert_eq!(sa.empty_leaves, 8, "one empty leaf per ray");
        assert_eq!(sb.empty_leaves, 0);
        assert!(sa.samples < sb.samples, "empty leaves are not sampled");
        assert!(sa.missing_samples > 0 && sb.missing_samples > sa.missing_samples);
        assert!(a.max_abs_diff(&b) <= 1e-6, "culling changes nothing");
        // cell skipping steps over the missing (transparent) cells: same image, less work
        let (c, sc_) = render(&p, &pt_all, &sc.dg, &st_all, listed(&rays, 8)).unwrap();
        assert_eq!(c, b);
        assert!(
            sc_.samples < sa.samples,
            "{} vs {}",
            sc_.samples,
            sa.samples
        );
        // missing voxels are transparent: samples below x = 24.5 touch a missing voxel
        let law = |l: f64| -(l * (-(alpha0 as f64)).ln_1p()).exp_m1();
        for x in 0..8 {
            let got = a.pixel(x, 0)[3] as f64;
            assert!(
                law(35.5 - 0.11) <= got && got <= law(35.5 + 0.11),
                "{got} vs {}",
                law(35.5)
            );
        }
        // ...unless they are given a colour: opaque red stops the ray at the first one
        let p_red = RenderParams {
            missing_color: [1.0, 0.0, 0.0, 1.0],
            ..p.clone()
        };
        let (r, sr) = render(&p_red, &pt_all, &sc.dg, &st_all, listed(&rays, 8)).unwrap();
        assert_eq!(r.pixel(3, 0), [1.0, 0.0, 0.0, 1.0]);
        assert_eq!(sr.opaque, 8);

        // early termination: a dense volume
        let p_dense = RenderParams {
            step: 0.5,
            ..params(8, 1, flat_lut([1.0; 3], 0.3), (0.0, 2.0))
        };
        let (full, sf) = render(&p_dense, &pt_cull, &sc.dg, &st_cull, listed(&rays, 8)).unwrap();
        let p_et = RenderParams {
            early_termination: Some(0.01),
            ..p_dense
        };
        let (et, se) = render(&p_et, &pt_cull, &sc.dg, &st_cull, listed(&rays, 8)).unwrap();
        assert_eq!(sf.early_terminated, 0);
        assert_eq!(se.early_terminated, 8);
        // ~13 voxels of the 35.5 visible ones bring T under 0.01 (σ = 0.357 per voxel)
        assert!(
            se.samples + 8 * 40 < sf.samples,
            "{} vs {}",
            se.samples,
            sf.samples
        );
        assert!(full.max_abs_diff(&et) <= 0.01);
        assert!(et.rgba.chunks(4).all(|p| p[3] >= 0.99));
    }

    #[test]
    fn fast_f32_functions_are_accurate() {
        let mut worst = [0f64; 3];
        let mut x = 1e-12f64;
        while x < 90.0 {
            let xf = -(x as f32);
            let (e, em) = exp_expm1_f32(xf);
            let (we, wem) = ((xf as f64).exp(), (xf as f64).exp_m1());
            if we > 1e-37 {
                worst[0] = worst[0].max((e as f64 - we).abs() / we);
            }
            worst[1] = worst[1].max((em as f64 - wem).abs() / wem.abs());
            if x < 1.0 {
                let a = x as f32;
                let l = log1p_neg_f32(a) as f64;
                let wl = (-(a as f64)).ln_1p();
                worst[2] = worst[2].max((l - wl).abs() / wl.abs());
            }
            x *= 1.0007;
        }
        for a in [0.5f32, 0.9, 0.999, 0.999_999, 1.0 - f32::EPSILON / 2.0] {
            let wl = (-(a as f64)).ln_1p();
            worst[2] = worst[2].max((log1p_neg_f32(a) as f64 - wl).abs() / wl.abs());
        }
        assert!(worst.iter().all(|&w| w < 4e-7), "relative errors {worst:?}");
        assert_eq!(exp_expm1_f32(0.0), (1.0, 0.0));
        assert_eq!(exp_expm1_f32(-100.0), (0.0, -1.0));
    }

    /// The batched forms that the march runs equal, bit for bit and lane by lane, the
    /// one-sample forms they replaced: trilinear reads (clamped at the brick's faces, NaN from
    /// any missing corner), central-difference gradients, `powf` and `exp`.
    #[test]
    fn batched_forms_equal_the_one_sample_forms() {
        fn same<R: Real>(a: R, b: R) -> bool {
            a.to64().to_bits() == b.to64().to_bits() || (a.is_nan() && b.is_nan())
        }
        fn check<R: Real + std::fmt::Debug>(
            voxels: &[f32],
            b: usize,
            lc: LevelConst,
            seed: u64,
        ) -> usize {
            let mut rng = seed;
            let mut next = move || {
                rng = rng
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (rng >> 11) as f64 / (1u64 << 53) as f64
            };
            let mut nan = 0;
            for _ in 0..200 {
                // Past the faces too, where the reads clamp.
                let mut u = [[R::ZERO; BATCH]; 3];
                for x in u.iter_mut().flatten() {
                    *x = R::of(-1.5 + next() * (b as f64 + 2.0));
                }
                let (c, f) = corners_batch(b, &u);
                let v = interpolate_batch(voxels, b, &c, &f);
                let g = gradients_batch(voxels, b, &u, lc);
                for lane in 0..BATCH {
                    let p = [u[0][lane], u[1][lane], u[2][lane]];
                    let one = trilinear(voxels, b, p);
                    assert!(
                        same(v[lane], one),
                        "{p:?}: {:?} vs {:?}",
                        v[lane].to64(),
                        one.to64()
                    );
                    nan += one.is_nan() as usize;
                    for a in 0..3 {
                        let (mut up, mut dn) = (p, p);
                        up[a] = up[a] + R::ONE;
                        dn[a] = dn[a] - R::ONE;
                        let d = (trilinear(voxels, b, up) - trilinear(voxels, b, dn))
                            * R::of(0.5 * lc.inv_scale[a]);
                        assert!(same(g[a][lane], d), "{p:?} axis {a}");
                    }
                }
            }
            nan
        }
        let b = 12;
        let mut voxels: Vec<f32> = (0..b * b * b)
            .map(|i| ((i * 7919) % 1000) as f32 * 0.37 - 50.0)
            .collect();
        let lc = LevelConst {
            inv_scale: [0.5, 0.25, 1.0],
            delta: 0.5,
        };
        assert_eq!(check::<f32>(&voxels, b, lc, 1), 0);
        assert_eq!(check::<f64>(&voxels, b, lc, 2), 0);
        for i in (0..voxels.len()).step_by(97) {
            voxels[i] = f32::NAN;
        }
        assert!(
            check::<f32>(&voxels, b, lc, 3) > 0,
            "some reads meet a missing voxel"
        );
        assert!(check::<f64>(&voxels, b, lc, 4) > 0);

        // exp: both sides of the shortcut's bound and of the underflow cut, and a sweep.
        let edge = -0.5 * std::f32::consts::LN_2;
        let mut xs = vec![0.0f32, -0.0, -87.0, -87.5, -1e-30, -200.0, f32::MIN];
        for x0 in [edge, -87.0] {
            let mut x = x0;
            for _ in 0..20 {
                xs.extend([x, -x.abs()]);
                x = f32::from_bits(x.to_bits() + 1);
            }
            let mut x = x0;
            for _ in 0..20 {
                xs.push(x);
                x = f32::from_bits(x.to_bits() - 1);
            }
        }
        xs.extend((0..20_000).map(|k| -(k as f32) * 0.0047));
        for &x in &xs {
            assert_eq!(
                exp_f32_lanes(x).to_bits(),
                exp_expm1_f32(x).0.to_bits(),
                "{x}"
            );
        }
        // powf: zero, denormals and the normal range, integer and other exponents.
        let mut bases = vec![0.0f32, 1e-40, f32::MIN_POSITIVE, 1.0, 0.5];
        bases.extend((1..4000).map(|k| k as f32 / 4000.0));
        for e in [0.0f32, 1.0, 7.5, 32.0, 128.0] {
            for chunk in bases.chunks(BATCH) {
                let mut x = [1.0f32; BATCH];
                x[..chunk.len()].copy_from_slice(chunk);
                let got = <f32 as Real>::powf_batch(&x, e);
                for lane in 0..BATCH {
                    assert_eq!(
                        got[lane].to_bits(),
                        <f32 as Real>::powf(x[lane], e).to_bits(),
                        "{}^{e}",
                        x[lane]
                    );
                }
            }
        }
    }

    /// `light_batch` gives, lane by lane, the colour that one-sample Blinn-Phong shading gave
    /// (`rgb·lit + spec`, or `rgb` itself where the gradient is too short or NaN), bit for bit.
    #[test]
    fn batched_lighting_equals_one_sample_shading() {
        let dir = tempfile::tempdir().unwrap();
        let sc = Scene::new(dir.path(), "l.volt", [20, 20, 20], 16, smooth);
        let (pt, store) = sc.level(0, false);
        let shading = Shading {
            spacing: [1.0, 2.5, 0.5],
            shininess: 7.5,
            ..Shading::default()
        };
        let p = RenderParams {
            shading: Some(shading),
            ..params(8, 8, ramp_lut(), (0.0, 4.0))
        };
        let lut = Lut::new(&p);
        let cache = MarchCache::default();
        let ctx = Context::new(&p, lut, &pt, &sc.dg, &store, &cache);
        let d = unit([0.3, -0.8, 0.52]);
        let march = March::<f32>::new(&ctx, [10.0, 30.0, -5.0], d, 0.0, 10.0);
        let thr = shading.min_gradient * 4.0;
        let one = |g: [f32; 3], rgb: [f32; 3]| -> [f32; 3] {
            // The march's shading before it was batched.
            let gv = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
            if gv.is_nan() || gv <= thr {
                return rgb;
            }
            let sp = shading.spacing;
            let gw = [g[0] / sp[0], g[1] / sp[1], g[2] / sp[2]];
            let gwn = (gw[0] * gw[0] + gw[1] * gw[1] + gw[2] * gw[2]).sqrt();
            let dot = g[0] * march.dir[0] + g[1] * march.dir[1] + g[2] * march.dir[2];
            let cos = (dot.abs() / (gwn * march.dir_world)).min(1.0);
            let lit = shading.ambient + shading.diffuse * cos;
            let spec = shading.specular * <f32 as Real>::powf(cos, shading.shininess);
            rgb.map(|c| c * lit + spec)
        };
        let mut grads = vec![
            [0.0, 0.0, 0.0],
            [thr * 0.5, 0.0, 0.0],
            [f32::NAN, 1.0, 0.0],
            // Perpendicular to the ray: cos = 0, the `powf` of zero.
            [0.8, 0.3, 0.0],
        ];
        let dots = [march.dir[0], march.dir[1], march.dir[2]];
        grads.push(dots.map(|c| c * 3.0));
        for k in 0..400 {
            let t = k as f32 * 0.731;
            grads.push([
                t.sin() * 2.0,
                (1.3 * t).cos() * 0.01,
                (0.7 * t).sin() * 40.0,
            ]);
        }
        let rgb = [0.25f32, 0.0, 1.0];
        let mut unshaded = 0;
        for chunk in grads.chunks(BATCH) {
            let mut g = [[0.0f32; BATCH]; 3];
            for (lane, v) in chunk.iter().enumerate() {
                for a in 0..3 {
                    g[a][lane] = v[a];
                }
            }
            let (lit, spec) = march.light_batch(&g, &shading);
            for (lane, v) in chunk.iter().enumerate() {
                let got = rgb.map(|c| c * lit[lane] + spec[lane]);
                let want = one(*v, rgb);
                assert_eq!(got.map(f32::to_bits), want.map(f32::to_bits), "{v:?}");
                unshaded += (want == rgb) as usize;
            }
        }
        assert!(unshaded >= 3, "the unshaded cases are there");
    }

    #[test]
    fn fast_powf_is_accurate() {
        let mut worst = 0f64;
        for i in 1..=2000 {
            let c = i as f32 / 2000.0;
            for e in [0.0f32, 1.0, 8.0, 32.0, 100.0] {
                let got = <f32 as Real>::powf(c, e) as f64;
                let want = (c as f64).powf(e as f64);
                if want > 1e-30 {
                    worst = worst.max((got - want).abs() / want);
                }
            }
        }
        assert!(worst < 2e-5, "{worst}");
        assert_eq!(<f32 as Real>::powf(0.0, 32.0), 0.0);
        assert_eq!(<f32 as Real>::powf(1.0, 32.0), 1.0);
    }

    #[test]
    fn lut_read_matches_transfer_module() {
        let lut = ramp_lut();
        let range = (-3.0, 7.5);
        let l = Lut {
            table: lut.clone(),
            map: LutMapping::new(range, lut.len()),
            lo: 0.0,
            scale: 0.0,
            max_coord: 0.0,
            width: 0.0,
        };
        for k in 0..10_000 {
            let v = -5.0 + k as f32 * 0.0013;
            let c = <f32 as Real>::lut_coord(&l, v);
            assert_eq!(c, l.map.coord(v));
            let last = lut.len() - 1;
            let i0 = c.index().min(last);
            let i1 = (i0 + 1).min(last);
            let f = c - i0 as f32;
            let got: [f32; 4] = [0, 1, 2, 3].map(|j| lerp(lut[i0][j], lut[i1][j], f));
            assert_eq!(got, crate::transfer::lut_sample(&lut, c), "{v}");
        }
    }

    #[test]
    fn cell_skipping_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let sc = Scene::new(dir.path(), "cs.volt", [50, 50, 50], 32, smooth);
        let (pt, store) = sc.level(0, false);
        // opaque only above 0.6: most of the volume is transparent
        let lut: Vec<[f32; 4]> = sparse_lut();
        let cam = Camera::looking_at([-30.0, -45.0, 70.0], [25.0, 25.0, 25.0]);
        for shading in [None, Some(Shading::default())] {
            for reference in [false, true] {
                let on = RenderParams {
                    shading,
                    reference,
                    ..params(48, 48, lut.clone(), (0.0, 1.0))
                };
                let off = RenderParams {
                    cell_skipping: false,
                    ..on.clone()
                };
                // The second frame of a kept cache: the cells' and the voxel cubes' marks.
                let mut cache = MarchCache::default();
                for _ in 0..2 {
                    render_cached(
                        &on,
                        &pt,
                        &sc.dg,
                        &store,
                        &mut cache,
                        camera_rays(cam, 48, 48),
                    )
                    .unwrap();
                }
                let on_cubes = cache
                    .blocks
                    .iter()
                    .flatten()
                    .filter(|m| !m.cubes.is_empty());
                assert_eq!(
                    on_cubes.count() > 0,
                    !reference,
                    "cubes where they are read"
                );
                let rays = camera_rays(cam, 48, 48);
                let (a, sa) = render_cached(&on, &pt, &sc.dg, &store, &mut cache, rays).unwrap();
                let (b, sb) = render(&off, &pt, &sc.dg, &store, camera_rays(cam, 48, 48)).unwrap();
                assert_eq!(a, b, "bit for bit");
                assert!(a.rgba.chunks(4).any(|p| p[3] > 0.05));
                assert!(
                    sa.samples * 10 < sb.samples * 9,
                    "{} vs {}",
                    sa.samples,
                    sb.samples
                );
            }
        }
    }

    /// No sample inside a cube that `clear_cubes` marks can read an entry of non-zero
    /// opacity or a missing voxel, and the marks are never bolder than `ClearTest::clear` on
    /// the corners' range; a constant block and a block without clear cube are handled.
    #[test]
    fn clear_cubes_hide_only_invisible_samples() {
        let b = 12usize;
        let mut seed = 99u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 40) as f32 / (1u64 << 24) as f32
        };
        // Opacity zero below 0.6 and in a gap [0.75, 0.8]: two clear value intervals.
        let lut: Vec<[f32; 4]> = sparse_lut()
            .into_iter()
            .enumerate()
            .map(|(i, mut e)| {
                if (191..=204).contains(&i) {
                    e[3] = 0.0;
                }
                e
            })
            .collect();
        for missing_alpha in [0.0f32, 0.5] {
            let params = RenderParams {
                missing_color: [1.0, 0.0, 0.0, missing_alpha],
                ..super::super::RenderParams::new(8, 8, lut.clone(), (0.0, 1.0))
            };
            let l = Lut::new(&params);
            let test = ClearTest::new(&params, &l);
            let voxels: Vec<f32> = (0..b * b * b)
                .map(|i| {
                    let (x, z) = ((i % b) as f32, (i / (b * b)) as f32);
                    if i % 97 == 5 {
                        f32::NAN
                    } else {
                        (0.3 + 0.035 * x + 0.015 * z + 0.03 * rnd()).min(1.0)
                    }
                })
                .collect();
            let cubes = clear_cubes(&test, &voxels, b);
            let (mut clear, mut visible) = (0, 0);
            for z in 0..b - 1 {
                for y in 0..b - 1 {
                    for x in 0..b - 1 {
                        let i = x + b * y + b * b * z;
                        let corners: Vec<f32> = (0..8)
                            .map(|c| voxels[i + (c & 1) + b * ((c >> 1) & 1) + b * b * (c >> 2)])
                            .collect();
                        let marked = !cubes.is_empty() && (cubes[i / 64] >> (i % 64)) & 1 == 1;
                        if !marked {
                            visible += 1;
                            continue;
                        }
                        clear += 1;
                        assert!(
                            corners.iter().all(|v| !v.is_nan()),
                            "cube {i} holds a missing voxel"
                        );
                        let lo = corners.iter().fold(f32::INFINITY, |a, &v| a.min(v));
                        let hi = corners.iter().fold(f32::NEG_INFINITY, |a, &v| a.max(v));
                        assert!(test.clear(lo, hi), "cube {i} bolder than ClearTest");
                        for _ in 0..20 {
                            let u = [x as f32 + rnd(), y as f32 + rnd(), z as f32 + rnd()];
                            let v = trilinear::<f32>(&voxels, b, u);
                            let c = <f32 as Real>::lut_coord(&l, v);
                            let i0 = (c.floor_index() as usize).min(lut.len() - 1);
                            let i1 = (i0 + 1).min(lut.len() - 1);
                            assert!(
                                lut[i0][3] == 0.0 && lut[i1][3] == 0.0,
                                "cube {i}: {v} visible"
                            );
                        }
                    }
                }
            }
            assert!(clear > 100 && visible > 100, "{clear} clear, {visible} not");
        }
        let params = super::super::RenderParams::new(8, 8, lut.clone(), (0.0, 1.0));
        let l = Lut::new(&params);
        let test = ClearTest::new(&params, &l);
        let flat = |v: f32| vec![v; b * b * b];
        let all = clear_cubes(&test, &flat(0.2), b);
        assert!((0..(b - 1).pow(3)).all(|j| {
            let i = j % (b - 1) + b * ((j / (b - 1)) % (b - 1)) + b * b * (j / (b - 1).pow(2));
            (all[i / 64] >> (i % 64)) & 1 == 1
        }));
        assert!(
            clear_cubes(&test, &flat(0.9), b).is_empty(),
            "nothing clear: no marks"
        );
    }

    /// A cache kept across frames gives the images of a fresh one when the transfer
    /// function changes between frames, and when a block's brick changes.
    #[test]
    fn march_cache_follows_the_transfer_function_and_the_blocks() {
        let dir = tempfile::tempdir().unwrap();
        // Clear (0) near the origin, so that level 0's first brick is mostly clear and the
        // level-1 brick that takes its block later is not.
        let field = |l: usize, i: [u64; 3]| {
            // (Scene's field takes level-`l` voxel indices.)
            if (i[0] + i[1] + i[2]) << l < 75 {
                0.0
            } else {
                smooth(l, i)
            }
        };
        let sc = Scene::new(dir.path(), "mc.volt", [50, 50, 50], 32, field);
        let (pt, store) = sc.level(0, false);
        let cam = Camera::looking_at([-30.0, -45.0, 70.0], [25.0, 25.0, 25.0]);
        let sparse = params(40, 40, sparse_lut(), (0.0, 1.0));
        let dense = params(40, 40, ramp_lut(), (0.0, 1.0));
        let mut cache = MarchCache::default();
        for p in [&sparse, &dense, &sparse, &sparse] {
            let rays = || camera_rays(cam, 40, 40);
            let (a, _) = render_cached(p, &pt, &sc.dg, &store, &mut cache, rays()).unwrap();
            let (b, _) = render(p, &pt, &sc.dg, &store, rays()).unwrap();
            assert_eq!(a, b);
        }
        // The same blocks holding level 1's bricks: the cache must not keep level 0's marks.
        let (pt1, store1) = sc.level(1, false);
        let rays = || camera_rays(cam, 40, 40);
        let (a, sa) = render_cached(&sparse, &pt1, &sc.dg, &store1, &mut cache, rays()).unwrap();
        let (b, _) = render(&sparse, &pt1, &sc.dg, &store1, rays()).unwrap();
        assert!(sa.samples > 0 && a.rgba.chunks(4).any(|p| p[3] > 0.05));
        assert_eq!(a, b);
    }

    #[test]
    fn clear_distances_are_chebyshev_distances() {
        let n = 6usize;
        let mut seed = 12345u64;
        for density in [0u64, 1, 3, 20, 64] {
            let mut bits = vec![0u64; (n * n * n).div_ceil(64)];
            let mut opaque = Vec::new();
            for i in 0..n * n * n {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                if (seed >> 58) >= density {
                    bits[i / 64] |= 1 << (i % 64);
                } else {
                    opaque.push([i % n, (i / n) % n, i / (n * n)]);
                }
            }
            let d = clear_distances(&bits, n);
            if opaque.len() == n * n * n {
                // No clear cell: nothing for a DDA to skip.
                assert!(d.is_empty(), "density {density}");
                continue;
            }
            assert_eq!(d.len(), n * n * n);
            for (i, &di) in d.iter().enumerate() {
                let c = [i % n, (i / n) % n, i / (n * n)];
                let want = opaque
                    .iter()
                    .map(|o| (0..3).map(|a| c[a].abs_diff(o[a])).max().unwrap())
                    .min()
                    .map_or(255, |v| v as u8);
                assert_eq!(di, want, "cell {c:?}, density {density}");
            }
        }
        assert!(clear_distances(&[], 4).is_empty());
    }

    #[test]
    fn wide_and_portable_builds_agree() {
        if !wide_available() {
            eprintln!("no AVX2/FMA here: only the portable build runs");
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let sc = Scene::new(dir.path(), "wp.volt", [50, 50, 50], 32, smooth);
        let (pt, store) = sc.level(0, false);
        let cam = Camera::looking_at([-30.0, -45.0, 70.0], [25.0, 25.0, 25.0]);
        let sparse: Vec<[f32; 4]> = sparse_lut();
        for lut in [ramp_lut(), sparse] {
            for shading in [None, Some(Shading::default())] {
                for reference in [false, true] {
                    let p = RenderParams {
                        shading,
                        reference,
                        ..params(40, 40, lut.clone(), (0.0, 1.0))
                    };
                    let build = |wide| {
                        let rays = camera_rays(cam, 40, 40);
                        let mut cache = MarchCache::default();
                        render_with(&p, &pt, &sc.dg, &store, &mut cache, rays, wide).unwrap()
                    };
                    let ((a, sa), (b, sb)) = (build(true), build(false));
                    assert_eq!(a, b, "bit for bit");
                    assert_eq!(sa.samples, sb.samples);
                    assert!(a.rgba.chunks(4).any(|p| p[3] > 0.05));
                }
            }
        }
    }

    #[test]
    fn background_and_validation() {
        let dir = tempfile::tempdir().unwrap();
        let sc = Scene::new(dir.path(), "bg.volt", [20, 20, 20], 16, |_, _| 1.0);
        let (pt, store) = sc.level(0, false);
        let rays = [
            ([-1.0, 10.0, 10.0], [1.0, 0.0, 0.0]),
            ([-1.0, -10.0, 10.0], [1.0, 0.0, 0.0]),
        ];
        let p = RenderParams {
            background: [0.0, 0.0, 1.0, 1.0],
            ..params(2, 1, flat_lut([1.0, 0.0, 0.0], 0.1), (0.0, 2.0))
        };
        let (im, _) = render(&p, &pt, &sc.dg, &store, listed(&rays, 2)).unwrap();
        let t = 0.9f64.powi(20);
        let px = im.pixel(0, 0);
        assert!((px[0] as f64 - (1.0 - t)).abs() < 1e-6);
        assert!((px[2] as f64 - t).abs() < 1e-6);
        assert_eq!(px[3], 1.0);
        assert_eq!(im.pixel(1, 0), [0.0, 0.0, 1.0, 1.0]);
        // bad parameters and tables are errors, not panics
        for bad in [
            RenderParams {
                step: 0.0,
                ..p.clone()
            },
            RenderParams {
                width: 0,
                ..p.clone()
            },
            RenderParams {
                unit_length: f64::NAN,
                ..p.clone()
            },
            RenderParams {
                lut: vec![],
                ..p.clone()
            },
            RenderParams {
                lut_range: (2.0, 1.0),
                ..p.clone()
            },
        ] {
            assert!(render(&bad, &pt, &sc.dg, &store, listed(&rays, 2)).is_err());
        }
        let wrong_block = vec![Entry::Data { block: [5, 5, 5] }.encode().unwrap()];
        let r = render(&p, &wrong_block, &sc.dg, &store, listed(&rays, 2));
        assert!(matches!(r, Err(RenderError::PageTable { .. })));
        assert!(render(&p, &[0xC000_0000], &sc.dg, &store, listed(&rays, 2)).is_err());
        assert!(render(&p, &[], &sc.dg, &store, listed(&rays, 2)).is_err());
        // a 20³ volume at B=16 has 2×2×2 leaves under the root
        let inner = |fc: u32| Entry::Inner { first_child: fc }.encode().unwrap();
        let empty = Entry::Empty.encode().unwrap();
        let short = vec![inner(1), empty, empty, empty];
        let r = render(&p, &short, &sc.dg, &store, listed(&rays, 2));
        assert!(
            matches!(r, Err(RenderError::PageTable { entry: 0, .. })),
            "{r:?}"
        );
        let deep = vec![
            inner(1),
            inner(2),
            empty,
            empty,
            empty,
            empty,
            empty,
            empty,
            empty,
        ];
        let r = render(&p, &deep, &sc.dg, &store, listed(&rays, 2));
        assert!(
            matches!(r, Err(RenderError::PageTable { entry: 1, .. })),
            "{r:?}"
        );
        let ok = [vec![inner(1)], vec![empty; 8]].concat();
        assert!(render(&p, &ok, &sc.dg, &store, listed(&rays, 2)).is_ok());
    }
}
