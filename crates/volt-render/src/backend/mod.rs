//! Ray casters and what they share: render parameters, statistics, and the ray arithmetic
//! (volume clipping, leaf boxes, the global sample grid) that the CUDA kernel mirrors.
//!
//! # Coordinates
//! Rays are given in level-0 voxel coordinates: voxel `i` spans `[i, i+1)` along each axis,
//! the volume is the box `[0, dims]`. A level-`ℓ` voxel along axis `a` is `2^scale_log2[a]`
//! level-0 voxels; the node with brick coordinate `c` covers level voxels `[c·C, (c+1)·C)`
//! (`C` the core edge), i.e. the level-0 box [`leaf_box`]. Directions are normalised by the
//! renderer, so ray parameters, steps and `unit_length` are all lengths in level-0 voxels.
//!
//! # The sample grid
//! Samples lie on a grid that is *global to the ray* and depends only on the ray, the volume
//! box and the level, never on the bricking ([`SampleGrid`]). With `[t0, t1)` the ray clipped
//! to the volume (`t0 = 0` when the eye is inside) and `Δ_ℓ = step · 2^min_a(scale_log2[a])`
//! the level's step, the ray is cut into segments `[t0 + kΔ_ℓ, t0 + (k+1)Δ_ℓ)`, the last one
//! ending at `t1` instead; sample `k` is the midpoint of segment `k` and stands for its length.
//! A leaf takes exactly the samples whose positions lie in its part `[t_enter, t_exit)` of the
//! ray, so at a uniform level every sample is taken once, whichever leaf takes it, and a
//! volume bricked at `B = 16` and the same volume in one brick sample identical positions
//! with identical weights; the weights add up to exactly `t1 − t0`, which is what makes a
//! homogeneous slab exact for any step.
//!
//! Where the level changes along the ray the two grids do not line up. Each sample then
//! stands for the part of the ray from where the previous sample's segment ended to where its
//! own ends (`weight = end_k − covered`, skipped if not positive), so no stretch of the ray is
//! counted twice and a gap left between two grids goes to the next sample. An empty leaf
//! covers its part of the ray with nothing.
//!
//! # Sampling
//! A sample interpolates its leaf's brick trilinearly at the stored-voxel coordinate
//! `u = p·2^-s − c·C + G − 0.5` (stored voxel `j` centred at `j`); if any of its 8 voxels is
//! missing (NaN) the sample is missing and takes `missing_color`, as hardware filtering, which
//! returns NaN then, makes the GPU do. Otherwise the LUT is read at the value as
//! [`crate::transfer::lut_sample`] reads it.
//!
//! # Compositing
//! Front to back, straight LUT colours: `C += T·α·rgb`, where `α = −expm1((w/unit)·log1p(−α₀))`
//! for a sample of weight `w` whose LUT opacity is `α₀` (DESIGN.md §5), and `T = exp(−τ)` with
//! the optical depth `τ = Σ −(w/unit)·log1p(−α₀)` summed with Kahan compensation. `α₀ = 1`
//! ends the ray (opaque). The pixel's opacity is `−expm1(−τ)`, computed from `τ` in `f64` at
//! the end so that faint rays keep their digits, and the output pixel is `C + T·background`
//! (see [`crate::image::Image`]). The CPU caster's `f32` path carries `T` between flushes of
//! the depth into its Kahan sum as `T·exp(−τ_k)` and re-derives it as `exp(−τ)` every 16
//! visible samples (the reference path: every sample), which bounds the drift of `T` to 16
//! roundings while keeping the exponential off the loop-carried path.

pub mod cpu;
pub mod cuda;

use volt_format::page_table::DeviceGeometry;

/// Gradient shading: Blinn-Phong with a headlight (light at the eye).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Shading {
    /// Ambient coefficient.
    pub ambient: f32,
    /// Diffuse coefficient.
    pub diffuse: f32,
    /// Specular coefficient (white highlights).
    pub specular: f32,
    /// Specular exponent.
    pub shininess: f32,
    /// World size of a level-0 voxel along x, y, z (spacing times any exaggeration), so that
    /// normals are perpendicular to isosurfaces in the world, not in voxel space.
    pub spacing: [f32; 3],
    /// Gradients shorter than this fraction of the LUT range per level-0 voxel are too noisy to
    /// give a normal: such samples are left unshaded.
    pub min_gradient: f32,
}

impl Default for Shading {
    fn default() -> Self {
        Shading {
            ambient: 0.3,
            diffuse: 0.7,
            specular: 0.2,
            shininess: 32.0,
            spacing: [1.0; 3],
            min_gradient: 1e-4,
        }
    }
}

/// What a ray caster needs besides the page table, the bricks and the rays.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderParams {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Sample spacing in voxels of the leaf's level (its finest axis): the step along the ray
    /// is `step · 2^min_a scale_log2[a]` level-0 voxels. Default 0.5.
    pub step: f64,
    /// Length (level-0 voxels) for which the LUT's opacities are given. Default 1.
    pub unit_length: f64,
    /// Stop a ray once its transmittance falls below this. Default `Some(0.01)`; `None`
    /// (accuracy tests, reference renders) marches every ray to the end.
    pub early_termination: Option<f32>,
    /// Gradient shading, or `None` for emission-absorption only.
    pub shading: Option<Shading>,
    /// Transfer-function lookup table: straight RGBA, entry `i` at
    /// `lo + i·(hi − lo)/(n − 1)` (see [`crate::transfer`]).
    pub lut: Vec<[f32; 4]>,
    /// Value range `(lo, hi)` of the table.
    pub lut_range: (f64, f64),
    /// Straight RGBA of a missing sample (any of its 8 voxels NaN); its alpha is per
    /// `unit_length` like the LUT's. Default transparent.
    pub missing_color: [f32; 4],
    /// Straight RGBA behind the volume. Default opaque black.
    pub background: [f32; 4],
    /// Accumulate in `f64` (positions, interpolation, LUT, compositing). A reference render
    /// also wants a level-0 page table (`crate::store::load_level` with level 0), a fine
    /// step and `early_termination: None`: providing those is the caller's job.
    pub reference: bool,
    /// Edge of the square pixel tiles rendered in parallel. Default 16.
    pub tile: u32,
    /// Step over macro cells of a brick that the LUT makes transparent (see
    /// [`crate::store::CellRange`]). Exact: it changes no pixel, only the work. Default on;
    /// off to measure what it saves.
    pub cell_skipping: bool,
}

impl RenderParams {
    /// Parameters with every default, for a `width × height` image and a LUT over `lut_range`.
    pub fn new(width: u32, height: u32, lut: Vec<[f32; 4]>, lut_range: (f64, f64)) -> Self {
        RenderParams {
            width,
            height,
            step: 0.5,
            unit_length: 1.0,
            early_termination: Some(0.01),
            shading: None,
            lut,
            lut_range,
            missing_color: [0.0; 4],
            background: [0.0, 0.0, 0.0, 1.0],
            reference: false,
            tile: 16,
            cell_skipping: true,
        }
    }

    /// Checks values that would make a render meaningless or non-finite.
    pub fn validate(&self) -> Result<(), RenderError> {
        let bad = |m: String| Err(RenderError::Params(m));
        if self.width == 0 || self.height == 0 {
            return bad(format!("image of {}×{} pixels", self.width, self.height));
        }
        if !(self.step.is_finite() && self.step > 0.0) {
            return bad(format!("step {} (must be finite and > 0)", self.step));
        }
        if !(self.unit_length.is_finite() && self.unit_length > 0.0) {
            return bad(format!(
                "unit_length {} (must be finite and > 0)",
                self.unit_length
            ));
        }
        if let Some(t) = self.early_termination {
            if !(0.0..=1.0).contains(&t) {
                return bad(format!(
                    "early termination threshold {t} (must be in [0, 1])"
                ));
            }
        }
        if self.lut.is_empty() {
            return bad("empty lookup table".into());
        }
        if let Some(i) = self
            .lut
            .iter()
            .position(|e| !e.iter().all(|c| c.is_finite()))
        {
            return bad(format!("lookup table entry {i} is not finite"));
        }
        let (lo, hi) = self.lut_range;
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            return bad(format!("LUT range ({lo}, {hi})"));
        }
        for (name, c) in [
            ("missing_color", self.missing_color),
            ("background", self.background),
        ] {
            if !c.iter().all(|v| v.is_finite()) {
                return bad(format!("{name} {c:?} is not finite"));
            }
        }
        if let Some(s) = &self.shading {
            let all = [
                s.ambient,
                s.diffuse,
                s.specular,
                s.shininess,
                s.min_gradient,
            ];
            if !all.iter().all(|v| v.is_finite())
                || !s.spacing.iter().all(|v| v.is_finite() && *v > 0.0)
            {
                return bad(format!("shading {s:?}"));
            }
        }
        if self.tile == 0 {
            return bad("tile size 0".into());
        }
        Ok(())
    }
}

/// Counts from one render; they add up over tiles and frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RenderStats {
    /// Rays cast (pixels).
    pub rays: u64,
    /// Rays that met the volume.
    pub rays_hit: u64,
    /// Samples taken (interpolated positions). The CPU caster does not count the samples it
    /// steps over in transparent macro cells (see [`RenderParams::cell_skipping`]).
    pub samples: u64,
    /// Samples with a missing voxel among their 8.
    pub missing_samples: u64,
    /// Data leaves visited (a leaf entered by several rays counts once per ray).
    pub data_leaves: u64,
    /// Empty leaves skipped.
    pub empty_leaves: u64,
    /// Rays stopped because the transmittance fell below the threshold.
    pub early_terminated: u64,
    /// Rays stopped by a fully opaque sample (`α = 1`; exact, not an approximation).
    pub opaque: u64,
    /// Extra leaf lookups needed because `f32` rounding put a point in a leaf it had left.
    pub lookup_retries: u64,
    /// Rays cut short by the traversal's iteration cap (should stay 0).
    pub capped_rays: u64,
    /// Rays whose origin or direction was not finite, or whose direction was zero
    /// (rendered as background).
    pub invalid_rays: u64,
    /// Pixels that came out non-finite and were replaced by the background (should stay 0).
    pub nan_pixels: u64,
}

impl std::ops::AddAssign for RenderStats {
    fn add_assign(&mut self, o: RenderStats) {
        self.rays += o.rays;
        self.rays_hit += o.rays_hit;
        self.samples += o.samples;
        self.missing_samples += o.missing_samples;
        self.data_leaves += o.data_leaves;
        self.empty_leaves += o.empty_leaves;
        self.early_terminated += o.early_terminated;
        self.opaque += o.opaque;
        self.lookup_retries += o.lookup_retries;
        self.capped_rays += o.capped_rays;
        self.invalid_rays += o.invalid_rays;
        self.nan_pixels += o.nan_pixels;
    }
}

impl std::ops::Add for RenderStats {
    type Output = RenderStats;
    fn add(mut self, o: RenderStats) -> RenderStats {
        self += o;
        self
    }
}

/// Errors of a render.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// Unusable parameters.
    #[error("invalid render parameters: {0}")]
    Params(String),
    /// The page table is malformed, or names a block that holds no brick.
    #[error("page table entry {entry}: {message}")]
    PageTable {
        /// Index of the offending entry.
        entry: usize,
        /// What is wrong.
        message: String,
    },
    /// The brick store's bricks are not the geometry's.
    #[error("the store holds {store}³ bricks, the geometry's are {geometry}³")]
    BrickSize {
        /// Brick edge of the store.
        store: u32,
        /// Brick edge of the geometry.
        geometry: u32,
    },
    /// The image could not be allocated.
    #[error(transparent)]
    Memory(#[from] crate::image::ImageMemoryError),
}

/// The ray `o + t·d` (`d` of any non-zero length) clipped to the box `[0, dims]`, as the
/// parameter interval `(t0, t1)` with `0 ≤ t0 < t1`; `None` if it misses (or only touches an
/// edge or corner). A zero direction component is handled without dividing by it: the ray
/// is inside that slab for every `t` if `0 ≤ o ≤ dims` there (faces included, so a ray lying
/// in a face of the volume samples the face), else it misses. Inputs must be finite.
#[inline]
pub fn clip_ray(o: [f64; 3], d: [f64; 3], dims: [f64; 3]) -> Option<(f64, f64)> {
    let mut t0 = 0.0f64;
    let mut t1 = f64::INFINITY;
    for a in 0..3 {
        if d[a] == 0.0 {
            if !(o[a] >= 0.0 && o[a] <= dims[a]) {
                return None;
            }
        } else {
            let inv = 1.0 / d[a];
            let (ta, tb) = ((0.0 - o[a]) * inv, (dims[a] - o[a]) * inv);
            let (ta, tb) = if ta <= tb { (ta, tb) } else { (tb, ta) };
            t0 = t0.max(ta);
            t1 = t1.min(tb);
        }
    }
    (t0 < t1).then_some((t0, t1))
}

/// The level-0 box `[lo, hi)` of the node at `level`, brick coordinate `coord`:
/// `c·C·2^s` to `min((c+1)·C·2^s, dims)` per axis.
#[inline]
pub fn leaf_box(dg: &DeviceGeometry, level: u32, coord: [u32; 3]) -> ([f64; 3], [f64; 3]) {
    let s = dg.levels[level as usize].scale_log2;
    let core = dg.core as f64;
    let mut lo = [0.0; 3];
    let mut hi = [0.0; 3];
    for a in 0..3 {
        let span = core * (1u64 << s[a]) as f64;
        lo[a] = coord[a] as f64 * span;
        hi[a] = (lo[a] + span).min(dg.dims[a] as f64);
    }
    (lo, hi)
}

/// Step along the ray at `level`, in level-0 voxels: `step · 2^min_a scale_log2[a]`.
#[inline]
pub fn level_step(dg: &DeviceGeometry, level: u32, step: f64) -> f64 {
    let s = dg.levels[level as usize].scale_log2;
    step * (1u64 << s[0].min(s[1]).min(s[2])) as f64
}

/// The sample grid of one level along one ray (see the module documentation): segment `k`
/// is `[t0 + kΔ, t0 + (k+1)Δ)` clipped to `t1`, sample `k` its midpoint. Indices are `f64`
/// (exact integers), so rays of any length work.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SampleGrid {
    /// Where the ray enters the volume.
    pub t0: f64,
    /// Where it leaves.
    pub t1: f64,
    /// Step `Δ` of the level.
    pub delta: f64,
    /// Number of segments, `ceil((t1 − t0)/Δ)` (at least 1).
    pub count: f64,
}

impl SampleGrid {
    /// The grid for `t0 < t1` and step `delta > 0`.
    #[inline]
    pub fn new(t0: f64, t1: f64, delta: f64) -> SampleGrid {
        SampleGrid {
            t0,
            t1,
            delta,
            count: ceil((t1 - t0) / delta).max(1.0),
        }
    }

    /// Position of sample `k` (`0 ≤ k < count`).
    #[inline]
    pub fn pos(&self, k: f64) -> f64 {
        if k < self.count - 1.0 {
            self.t0 + (k + 0.5) * self.delta
        } else {
            0.5 * (self.t0 + (self.count - 1.0) * self.delta + self.t1)
        }
    }

    /// End of segment `k`.
    #[inline]
    pub fn end(&self, k: f64) -> f64 {
        if k < self.count - 1.0 {
            self.t0 + (k + 1.0) * self.delta
        } else {
            self.t1
        }
    }

    /// The first sample whose position is at or after `t` (`count` if none). A leaf spanning
    /// `[a, b)` takes samples `first_at_or_after(a) .. first_at_or_after(b)`, so leaves that
    /// share a boundary share no sample and miss none.
    #[inline]
    pub fn first_at_or_after(&self, t: f64) -> f64 {
        let k = ceil((t - self.t0) / self.delta - 0.5).max(0.0);
        if k < self.count - 1.0 {
            k
        } else if self.pos(self.count - 1.0) >= t {
            self.count - 1.0
        } else {
            self.count
        }
    }
}

/// `x.ceil()`, exactly, without the libm call that `f64::ceil` is on x86-64 without SSE4.1
/// (a few per leaf and macro cell add up over a frame).
#[inline(always)]
fn ceil(x: f64) -> f64 {
    // Past 2^52 every f64 is an integer (and NaN or ±∞ are returned as they are).
    if x.is_nan() || x.abs() >= 4_503_599_627_370_496.0 {
        return x;
    }
    // Truncation is the ceiling for negative x and the floor for positive x.
    let t = x as i64 as f64;
    if t < x {
        t + 1.0
    } else {
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ceil_matches_std() {
        for x in [
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            1.5,
            -1.5,
            2.999_999,
            1e15 + 0.5,
            -1e15 - 0.5,
            4.6e15,
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            1e-300,
            -1e-300,
        ] {
            assert_eq!(ceil(x), x.ceil(), "{x}");
        }
        assert!(ceil(f64::NAN).is_nan());
    }

    #[test]
    fn clip_handles_axis_aligned_and_inside() {
        let dims = [10.0, 20.0, 30.0];
        // axis aligned, through the middle
        assert_eq!(
            clip_ray([-5.0, 3.0, 4.0], [1.0, 0.0, 0.0], dims),
            Some((5.0, 15.0))
        );
        // negative zero component and a ray lying in a face
        assert_eq!(
            clip_ray([3.0, 20.0, -1.0], [-0.0, 0.0, 1.0], dims),
            Some((1.0, 31.0))
        );
        // parallel, outside the slab
        assert_eq!(clip_ray([3.0, 20.5, -1.0], [0.0, 0.0, 1.0], dims), None);
        // inside: t0 = 0
        assert_eq!(
            clip_ray([5.0, 5.0, 5.0], [0.0, -1.0, 0.0], dims),
            Some((0.0, 5.0))
        );
        // behind the eye
        assert_eq!(clip_ray([5.0, 5.0, 40.0], [0.0, 0.0, 1.0], dims), None);
        // touching an edge only
        assert_eq!(clip_ray([-1.0, 19.0, 5.0], [1.0, 1.0, 0.0], dims), None);
    }

    #[test]
    fn grid_partitions_any_interval() {
        for (t0, t1, d) in [
            (0.0, 10.0, 1.0),
            (0.3, 10.0, 2.3),
            (5.0, 5.1, 0.5),
            (1e8, 1e8 + 257.3, 0.1),
        ] {
            let g = SampleGrid::new(t0, t1, d);
            // weights add up to the interval, positions inside their segments
            let mut total = 0.0;
            let mut prev = t0;
            for k in 0..g.count as u64 {
                let k = k as f64;
                let (p, e) = (g.pos(k), g.end(k));
                assert!(prev <= p && p < e, "{k}: {prev} {p} {e}");
                total += e - prev;
                prev = e;
            }
            assert!((total - (t1 - t0)).abs() <= 1e-9 * t1.abs().max(1.0));
            // splitting into pieces takes every sample exactly once
            let cuts = [t0, t0 + 0.37 * (t1 - t0), t0 + 0.5 * (t1 - t0), t1];
            let mut n = 0.0;
            for w in cuts.windows(2) {
                let (a, b) = (g.first_at_or_after(w[0]), g.first_at_or_after(w[1]));
                assert!(a <= b);
                for k in a as u64..b as u64 {
                    let p = g.pos(k as f64);
                    // positions are rounded; what matters is that no sample is lost
                    let tol = 1e-12 * t1.abs().max(1.0);
                    assert!(
                        w[0] - tol <= p && p < w[1] + tol,
                        "{t0} {t1} {d}: {w:?} {p}"
                    );
                }
                n += b - a;
            }
            assert_eq!(n, g.count);
        }
    }
}
