//! Launching the paged ray caster (`kernels/render.cu`) and the in-core marcher
//! (`kernels/incore.cu`).
//!
//! The CPU backend takes rays from a closure; a kernel cannot, so rays come from the
//! session's [`RayGen`] (camera basis plus the world → voxel map), which the kernel evaluates
//! with the same operations as [`RayGen::voxel_ray`]: give the CPU backend
//! `|x, y| rays.voxel_ray(x, y)` and both cast the same rays to the last bit.

use cudarc::driver::sys;
use cudarc::driver::{CudaEvent, PinnedHostSlice};
use cudarc::driver::{CudaSlice, LaunchConfig, PushKernelArg};
use rayon::prelude::*;
use volt_format::page_table::{DeviceGeometry, Entry, DEVICE_MAX_LEVELS};

use super::cache::{linear_texture, BrickCache, VolumeTexture};
use super::{driver_err, launch_err, CudaError, Gpu};
use crate::backend::{level_step, RenderParams, RenderStats};
use crate::image::Image;
pub use crate::session::RayGen;
use crate::transfer::LutMapping;

// The kernels read `RayGen` as `VoltRayGen` (kernels/volt_march.h); a layout change there
// must show up here.
const _: () = assert!(std::mem::size_of::<RayGen>() == 176);

/// Flags of [`FrameConst::flags`] (`VOLT_FLAG_*` in `kernels/volt_march.h`).
const FLAG_ET: u32 = 1;
const FLAG_SHADING: u32 = 2;
const FLAG_STATS: u32 = 4;
/// The volume has missing voxels: `volt_sample` checks samples near a texel plane for a NaN
/// corner that the texture unit gave a zero weight.
const FLAG_MISSING: u32 = 8;
/// Leaf lookups may resume at the previous leaf's parent ([`crate::pagetable::resume_exact`]).
const FLAG_RESUME: u32 = 16;

/// Everything constant over a frame, as the kernels read it (`VoltFrame` in
/// `kernels/volt_march.h`; the sizes are asserted on both sides).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub(crate) struct FrameConst {
    geo: DeviceGeometry,
    ray: RayGen,
    dims: [f64; 3],
    level_delta: [f64; DEVICE_MAX_LEVELS],
    inv_scale: [[f64; 3]; DEVICE_MAX_LEVELS],
    /// A brick's extent per level and axis in level-0 voxels, `core · 2^scale_log2` (exact), as
    /// `backend::leaf_box` computes it.
    span: [[f64; 3]; DEVICE_MAX_LEVELS],
    inv_unit: f64,
    width: u32,
    height: u32,
    max_visits: u32,
    flags: u32,
    early_termination: f32,
    lut_lo: f32,
    lut_scale: f32,
    lut_max_coord: f32,
    missing: [f32; 4],
    background: [f32; 4],
    ambient: f32,
    diffuse: f32,
    specular: f32,
    shininess: f32,
    spacing: [f32; 3],
    grad_threshold: f32,
    /// Where the page-table buffer holds the cache's per-block check bits
    /// ([`BrickCache::check_words`]); 0: none, every block is checked.
    pub(crate) check_at: u32,
    /// The cache's grid, for the bits' block index.
    pub(crate) cache_grid: [u32; 3],
}
const _: () = assert!(
    std::mem::size_of::<FrameConst>()
        == 800 + 176 + 24 + 192 + 576 + 576 + 8 + 16 + 16 + 16 + 16 + 16 + 16 + 16
);
// Passed by value (a `__grid_constant__` kernel parameter): the kernels read it from the
// constant bank, with no register for its address and no load through the L1 per sample
// (GPU run 49). A launch's parameters may take 4 KiB in all; the other arguments are a few
// pointers and handles.
const _: () = assert!(std::mem::size_of::<FrameConst>() <= 4096 - 256);
// SAFETY: FrameConst is #[repr(C)] plain data (Pod) whose layout is VoltFrame's
// (kernels/volt_march.h; the size is asserted on both sides): the driver copies its bytes into
// the kernel's parameter space.
unsafe impl cudarc::driver::DeviceRepr for FrameConst {}

impl FrameConst {
    /// The frame constants for `params` — each value computed exactly as `backend/cpu.rs`
    /// computes it (in `f64` where it does, then rounded once).
    pub(crate) fn new(
        params: &RenderParams,
        dg: &DeviceGeometry,
        rays: &RayGen,
        stats: bool,
        missing: bool,
        resume: bool,
    ) -> FrameConst {
        let mut level_delta = [0.0; DEVICE_MAX_LEVELS];
        let mut inv_scale = [[0.0; 3]; DEVICE_MAX_LEVELS];
        let mut span = [[0.0; 3]; DEVICE_MAX_LEVELS];
        for l in 0..(dg.num_levels as usize).min(DEVICE_MAX_LEVELS) {
            let s = dg.levels[l].scale_log2;
            level_delta[l] = level_step(dg, l as u32, params.step);
            inv_scale[l] = [0, 1, 2].map(|a| 1.0 / (1u64 << s[a]) as f64);
            span[l] = [0, 1, 2].map(|a| dg.core as f64 * (1u64 << s[a]) as f64);
        }
        let n = params.lut.len();
        let map = LutMapping::new(params.lut_range, n);
        let (lo, hi) = params.lut_range;
        let bg = params.background;
        let b = dg.levels[0].bricks;
        let mut flags = 0;
        if params.early_termination.is_some() {
            flags |= FLAG_ET;
        }
        let sh = params.shading.unwrap_or_default();
        if params.shading.is_some() {
            flags |= FLAG_SHADING;
        }
        if stats {
            flags |= FLAG_STATS;
        }
        if missing {
            flags |= FLAG_MISSING;
        }
        if resume && crate::pagetable::resume_exact(dg) {
            flags |= FLAG_RESUME;
        }
        FrameConst {
            geo: *dg,
            ray: *rays,
            dims: [0, 1, 2].map(|a| dg.dims[a] as f64),
            level_delta,
            inv_scale,
            span,
            inv_unit: 1.0 / params.unit_length,
            width: params.width,
            height: params.height,
            max_visits: 4 * (b[0] + b[1] + b[2]) + 64,
            flags,
            early_termination: params.early_termination.unwrap_or(0.0),
            lut_lo: map.lo,
            lut_scale: map.scale,
            lut_max_coord: map.max_coord,
            missing: params.missing_color,
            background: [bg[0] * bg[3], bg[1] * bg[3], bg[2] * bg[3], bg[3]],
            ambient: sh.ambient,
            diffuse: sh.diffuse,
            specular: sh.specular,
            shininess: sh.shininess,
            spacing: sh.spacing,
            grad_threshold: (sh.min_gradient as f64 * (hi - lo).abs()) as f32,
            check_at: 0,
            cache_grid: [0; 3],
        }
    }
}

/// The transfer function's table as a 1D float4 texture (linear filtering, clamp).
struct LutTexture {
    ctx: std::sync::Arc<cudarc::driver::CudaContext>,
    array: sys::CUarray,
    tex: sys::CUtexObject,
    table: Vec<[f32; 4]>,
}

impl LutTexture {
    fn new(gpu: &Gpu, table: &[[f32; 4]]) -> Result<LutTexture, CudaError> {
        let max = gpu.info().max_texture_1d as usize;
        if table.is_empty() || table.len() > max {
            return Err(CudaError::Limit(format!(
                "a lookup table of {} entries (this device's 1D textures hold 1..={max})",
                table.len()
            )));
        }
        let ctx = gpu.ctx.clone();
        let desc = sys::CUDA_ARRAY_DESCRIPTOR {
            Width: table.len(),
            Height: 0,
            Format: sys::CUarray_format::CU_AD_FORMAT_FLOAT,
            NumChannels: 4,
        };
        ctx.bind_to_thread()
            .map_err(|e| driver_err("binding the context", e))?;
        let mut array: sys::CUarray = std::ptr::null_mut();
        // SAFETY: `desc` is initialised; `array` receives the handle.
        unsafe { sys::cuArrayCreate_v2(&mut array, &desc) }
            .result()
            .map_err(|e| driver_err("creating the LUT array", e))?;
        let mut lut = LutTexture {
            ctx,
            array,
            tex: 0,
            table: table.to_vec(),
        };
        let bytes: &[u8] = bytemuck::cast_slice(table);
        // SAFETY: the array holds `table.len()` float4 texels, exactly `bytes.len()` bytes.
        unsafe { sys::cuMemcpyHtoA_v2(array, 0, bytes.as_ptr() as *const _, bytes.len()) }
            .result()
            .map_err(|e| driver_err("uploading the LUT", e))?;
        lut.tex = linear_texture(&lut.ctx, array)?;
        Ok(lut)
    }
}

impl Drop for LutTexture {
    fn drop(&mut self) {
        let _ = self.ctx.bind_to_thread();
        // SAFETY: handles created by this object, destroyed once.
        unsafe {
            if self.tex != 0 {
                let _ = sys::cuTexObjectDestroy(self.tex);
            }
            if !self.array.is_null() {
                let _ = sys::cuArrayDestroy(self.array);
            }
        }
    }
}

/// Number of counters the kernels keep (`VOLT_NUM_STATS`).
const NUM_STATS: usize = 12;

fn stats_from(c: &[u64]) -> RenderStats {
    RenderStats {
        rays: c[0],
        rays_hit: c[1],
        samples: c[2],
        missing_samples: c[3],
        data_leaves: c[4],
        empty_leaves: c[5],
        early_terminated: c[6],
        opaque: c[7],
        lookup_retries: c[8],
        capped_rays: c[9],
        invalid_rays: c[10],
        nan_pixels: c[11],
    }
}

/// Device time of the parts of one [`Renderer`] call, from CUDA events (milliseconds).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RenderTiming {
    /// Frame constants, page table and (if it changed) LUT to the device.
    pub upload_ms: f64,
    /// The render kernel.
    pub kernel_ms: f64,
    /// Image and counters back to the host.
    pub download_ms: f64,
}

/// Thread block of the render kernels by default: 16 × 8 pixels, so that neighbouring rays
/// (which touch the same bricks) share a multiprocessor's texture cache. A warp is 16 × 2 of
/// them; [`Renderer::block`] (`VOLT_RENDER_BLOCK=WxH`) tries other shapes.
pub const BLOCK: (u32, u32) = (16, 8);

/// Block shapes the benchmarks compare (all of 128 threads, the kernels' launch bounds):
/// warps of 16 × 2, 8 × 4 and 4 × 8 pixels.
pub const BLOCK_SHAPES: [(u32, u32); 3] = [(16, 8), (8, 16), (4, 32)];

/// `VOLT_RENDER_BLOCK=WxH` when it is a 2D block of at most 128 threads whose size is a
/// multiple of 32 (the counters are reduced per warp), else [`BLOCK`].
pub fn block_from_env() -> (u32, u32) {
    std::env::var("VOLT_RENDER_BLOCK")
        .ok()
        .and_then(|v| parse_block(&v))
        .unwrap_or(BLOCK)
}

fn parse_block(v: &str) -> Option<(u32, u32)> {
    let (w, h) = v.split_once('x')?;
    let b = (w.trim().parse().ok()?, h.trim().parse().ok()?);
    valid_block(b).then_some(b)
}

/// At most 128 threads (the kernels' launch bounds), whole warps (the counters' full-mask
/// shuffles).
fn valid_block((w, h): (u32, u32)) -> bool {
    w > 0 && h > 0 && w.checked_mul(h).is_some_and(|n| n <= 128 && n % 32 == 0)
}

/// The frame constants (a kernel argument) and device buffers reused from frame to frame:
/// page table, output image, counters, and the LUT texture (rebuilt only when the table
/// changes).
pub struct Renderer {
    frame: FrameConst,
    /// What the renderer gave up since [`Renderer::take_warnings`] last ran.
    warnings: Vec<String>,
    pt: CudaSlice<u32>,
    pt_len: usize,
    out: CudaSlice<f32>,
    stats: CudaSlice<u64>,
    lut: Option<LutTexture>,
    /// Collect [`RenderStats`] (one atomic per counter and warp; on by default).
    pub collect_stats: bool,
    /// The volume may have missing voxels (on by default): samples near a texel plane are
    /// checked for a NaN corner of zero texture weight (`volt_sample` in kernels/render.cu).
    /// Off only for volumes without one, where the check cannot change a pixel.
    pub missing_voxels: bool,
    /// Leaf lookups resume at the previous leaf's parent where that is exact (on by default;
    /// [`crate::pagetable::find_leaf_from`]): the same leaves, fewer dependent loads. Off
    /// only to measure what it saves.
    pub resume_lookups: bool,
    /// Loop structure and register budget of the render kernel (see [`RenderKernel`]).
    pub kernel: RenderKernel,
    /// Thread block (pixels along x, y): [`block_from_env`]; launches refuse a block that is
    /// not whole warps or has more than 128 threads.
    pub block: (u32, u32),
    /// Page-locked host copy of the image, queued on the render stream right after the kernel
    /// ([`Renderer::launch`]) so that it overlaps what the host does before [`Renderer::read`]
    /// (paging the next frame ahead): a copy into pageable memory is staged by the driver and
    /// only starts when asked for (3.3 ms of a 1920×1080 frame's 8.4 on H100, GPU run 22).
    /// Cached memory, not write-combined: the host reads it.
    image_host: Option<PinnedHostSlice<f32>>,
    /// The download queued by the last launch and not yet read: its floats and the event
    /// recorded after it, which `read` waits for. (This context's event tracking is off, so
    /// `image_host`'s own event is never recorded and waiting on it returns at once.) None
    /// when the last kernel queued no copy: then `read` copies synchronously.
    download: Option<(usize, CudaEvent)>,
    /// The stream the downloads are queued on: [`Renderer`]'s `Drop` waits for it, since freeing
    /// `image_host` does not wait for a copy into it (its own event is never recorded).
    stream: std::sync::Arc<cudarc::driver::CudaStream>,
    /// The `Segments` kernels' buffers, allocated on their first use.
    seg: Option<SegBuffers>,
    /// bx + by + bz of the last prepared geometry's level 0 (for [`seg_cap`]).
    seg_crossing: u32,
    /// `VOLT_SEG_CAP`, read once by [`Renderer::new`]: leaves a ray instead of [`seg_cap`].
    seg_cap_override: Option<u32>,
    /// `VOLT_SEG_WALK`, read once by [`Renderer::new`]: the walk kernel ([`SEG_WALKS`]).
    seg_walk: usize,
}

/// The buffers of the `Segments` kernels (kernels/render.cu `VoltSeg`, `VoltSegTail`).
struct SegBuffers {
    /// Rays they are sized for, and segments per ray: `cap` as asked for ([`seg_cap`]), and
    /// as allocated (`held`; less where the device had too little free memory).
    rays: usize,
    cap: u32,
    held: u32,
    /// `held · rays` segments of [`SEG_BYTES`], segment i of ray r at i · rays + r.
    segs: CudaSlice<u8>,
    /// One 32-byte tail per ray.
    tails: CudaSlice<u8>,
    /// The rays left to the fallback kernel, and their number.
    fallback: CudaSlice<u32>,
    fallback_n: CudaSlice<u32>,
    /// The fallback kernel's stream: it needs only the walk, so it runs beside the march
    /// (its rays are the longest; after the march it would run as a tail of few blocks).
    side: std::sync::Arc<cudarc::driver::CudaStream>,
}

impl Drop for Renderer {
    fn drop(&mut self) {
        if self.image_host.is_some() {
            let _ = self.stream.synchronize();
        }
    }
}

/// Whether `index`'s volume has missing voxels, i.e. [`Renderer::missing_voxels`] must be on:
/// every brick's statistics cover its core's validity (empty bricks: 0).
pub(crate) fn has_missing_voxels(index: &volt_format::VoltIndex) -> bool {
    index.bricks.iter().any(|b| !core_all_valid(index, b))
}

/// Whether brick `b`'s statistics prove every voxel of its core valid. Its `valid_fraction`
/// is an `f32`: one missing voxel among 2^24 or more rounds to 1, so cores that large prove
/// nothing.
pub(crate) fn core_all_valid(index: &volt_format::VoltIndex, b: &volt_format::BrickEntry) -> bool {
    let core = index.geometry.core() as u64;
    b.stats.valid_fraction >= 1.0 && core * core * core < 1 << 24
}

/// The render kernel: one source (kernels/render.cu), two loop structures and register
/// budgets. The nested loops are the CPU's own; the queued loop (`volt_cast_ahead`) keeps a
/// warp's lanes sampling when some of them reach the end of their leaf, where the nested loops
/// make them wait, and does the leaf lookups ahead with the whole warp at once. Fewer
/// registers give more warps per SM to hide texture latency, at the price of spills. Every
/// variant computes the same pixels. docs/BENCHMARKS.md (GPU runs 5–33) has the measurements,
/// and those of the variants dropped since.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RenderKernel {
    /// The nested loops with the compiler's register choice (`volt_render`).
    Compiler,
    /// Queued lookups and per-leaf set-ups, done by the whole warp at once, up to 8 data
    /// leaves with samples, and the samples every lane of a warp has left in its leaf taken in
    /// a tight loop (`volt_render_ahead_run`).
    AheadRun,
    /// The same, up to 4 leaves (`volt_render_ahead4_run`).
    Ahead4Run,
    /// `Ahead4Run` with the refill out of line, so that the walk's and the march's state do
    /// not hold registers at the same time (`volt_render_split`).
    Split,
    /// The refill out of line, at most 96 registers (`volt_render_split_r96`).
    SplitRegs96,
    /// The refill out of line, at most 80 registers (`volt_render_split_r80`).
    SplitRegs80,
    /// The walk and the march in two kernels: `volt_seg_walk` writes each ray's set-up data
    /// leaves to a buffer, `volt_seg_march` marches them with none of the walk's state live
    /// (96 registers, no local memory, against `AheadRun`'s 128 and 656 bytes), and
    /// `volt_seg_fallback` renders as `AheadRun` the rays with more leaves than the buffer
    /// holds per ray ([`seg_cap`]).
    Segments,
    /// `Segments` with the march at most 80 registers (`volt_seg_march_r80`).
    SegmentsRegs80,
    /// `SegmentsRegs80` asking the L2 for a ray's next segment as it takes a leaf
    /// (kernels/render.cu `VOLT_V_PREFETCH`) (`volt_seg_march_r80_pf`).
    SegmentsPrefetch,
    /// `SegmentsRegs80` with one sample an iteration, each lane taking its next leaf where
    /// its own ends, instead of warp-wide runs (`VOLT_V_FLAT`) (`volt_seg_march_r80_flat`).
    SegmentsFlat,
    /// Both (`volt_seg_march_r80_flat_pf`).
    SegmentsFlatPrefetch,
    /// `SegmentsFlat` taking the next leaf after the sample that uses one up, not before each
    /// sample (`VOLT_V_LATE`) (`volt_seg_march_r80_late`).
    SegmentsLate,
    /// `SegmentsLate` ending a ray at the segment the walk marked its last, rather than at a
    /// count reloaded from memory at each take (`VOLT_V_LAST`) (`volt_seg_march_r80_last`).
    SegmentsLast,
    /// `SegmentsLast` asking the L2 for the next segment at each take
    /// (`volt_seg_march_r80_last_pf`).
    SegmentsLastPrefetch,
}

/// The device time (ms) of each of `repeats` calls of `launch`, between events on the render
/// stream.
fn timed(
    gpu: &Gpu,
    repeats: usize,
    mut launch: impl FnMut() -> Result<(), CudaError>,
) -> Result<Vec<f64>, CudaError> {
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let a = gpu.timer()?;
        launch()?;
        let b = gpu.timer()?;
        times.push(super::elapsed_ms(&a, &b)?);
    }
    Ok(times)
}

/// The walk kernels of the `Segments` variants: (`VOLT_SEG_WALK` value, kernels/render.cu
/// function), the default first: the compiler's register choice, and bounded to 72 and 64
/// registers (more resident warps to hide the page-table reads, some spills).
pub const SEG_WALKS: [(&str, &str); 3] = [
    ("", "volt_seg_walk"),
    ("r72", "volt_seg_walk_r72"),
    ("r64", "volt_seg_walk_r64"),
];

/// Index in [`SEG_WALKS`] of the walk `VOLT_SEG_WALK` names (unset or empty: the default);
/// an error naming the known ones otherwise.
fn seg_walk_from_env() -> Result<usize, CudaError> {
    seg_walk_parse(&std::env::var("VOLT_SEG_WALK").unwrap_or_default())
}

fn seg_walk_parse(v: &str) -> Result<usize, CudaError> {
    SEG_WALKS.iter().position(|&(n, _)| n == v).ok_or_else(|| {
        CudaError::Misuse(format!(
            "VOLT_SEG_WALK={v}: no such walk kernel (known: r72, r64, or empty for the default)"
        ))
    })
}

/// What a user is told when the leaf buffer of `rays` rays holds `held` of the `cap` leaves a
/// ray the scene wants: nothing is lost but speed, and what gets it back.
fn leaf_buffer_warning(held: u32, cap: u32, rays: usize) -> String {
    let mib = |n: u32| (rays as u64 * u64::from(n) * SEG_BYTES as u64) as f64 / (1u64 << 20) as f64;
    format!(
        "the GPU had room for {held} of the {cap} leaves a ray the segments render kernel keeps \
         ({:.0} of {:.0} MiB); rays crossing more leaves are rendered by its slower fallback \
         kernel (the same pixels); a smaller --cache or less else on the GPU gives the room back",
        mib(held),
        mib(cap)
    )
}

/// Bytes of one segment (kernels/render.cu `VoltSeg`): a data leaf with samples as the walk
/// set it up.
pub const SEG_BYTES: usize = 32;

/// Device memory the `Segments` kernels' leaf buffer may take (rays × cap × [`SEG_BYTES`]).
pub const SEG_BUDGET_BYTES: usize = 2 << 30;

/// Data leaves with samples the `Segments` kernels keep per ray ([`SEG_BYTES`] each) for `rays`
/// rays over a geometry of `crossing` = bx + by + bz level-0 bricks: as many as a ray can
/// cross (a straight line meets at most bx + by + bz − 2 cells of a grid, and a cut's leaves
/// are unions of them), within [`SEG_BUDGET_BYTES`] but at least 4 (beyond the budget above
/// 16 megapixels). A ray with more is rendered
/// by `volt_seg_fallback`. `VOLT_SEG_CAP` overrides it (benchmarks).
pub fn seg_cap(rays: usize, crossing: u32) -> u32 {
    let budget = (SEG_BUDGET_BYTES / (rays.max(1) * SEG_BYTES)).min(u32::MAX as usize) as u32;
    crossing.min(budget.max(4)).max(1)
}

impl RenderKernel {
    /// Every variant, for benchmarks.
    pub const ALL: [RenderKernel; 14] = [
        RenderKernel::SegmentsLast,
        RenderKernel::SegmentsLate,
        RenderKernel::SegmentsFlat,
        RenderKernel::SegmentsRegs80,
        RenderKernel::AheadRun,
        RenderKernel::Compiler,
        RenderKernel::Ahead4Run,
        RenderKernel::Split,
        RenderKernel::SplitRegs96,
        RenderKernel::SplitRegs80,
        RenderKernel::Segments,
        RenderKernel::SegmentsPrefetch,
        RenderKernel::SegmentsFlatPrefetch,
        RenderKernel::SegmentsLastPrefetch,
    ];

    /// The variant used unless `VOLT_RENDER_KERNEL` names another (docs/BENCHMARKS.md, GPU
    /// run 51): `SegmentsLate` (`SegmentsFlat`, one sample an iteration, runs 43–46, with the
    /// take after the sample that uses a leaf up, run 49) ending each ray at the segment the
    /// walk marked its last: 2–5 % less kernel time than `SegmentsLate` on the four benchmark
    /// volumes. Like it, it needs a leaf buffer of up to 2 GiB; `AheadRun` needs none.
    pub const DEFAULT: RenderKernel = RenderKernel::SegmentsLast;

    /// Short name: `segments-flat`, `segments-r80`, `compiler`, `ahead-run`, … (what
    /// `VOLT_RENDER_KERNEL` takes; every one in [`RenderKernel::ALL`]).
    pub fn name(self) -> &'static str {
        match self {
            RenderKernel::Compiler => "compiler",
            RenderKernel::AheadRun => "ahead-run",
            RenderKernel::Ahead4Run => "ahead4-run",
            RenderKernel::Split => "split",
            RenderKernel::SplitRegs96 => "split-r96",
            RenderKernel::SplitRegs80 => "split-r80",
            RenderKernel::Segments => "segments",
            RenderKernel::SegmentsRegs80 => "segments-r80",
            RenderKernel::SegmentsPrefetch => "segments-pf",
            RenderKernel::SegmentsFlat => "segments-flat",
            RenderKernel::SegmentsFlatPrefetch => "segments-flat-pf",
            RenderKernel::SegmentsLate => "segments-late",
            RenderKernel::SegmentsLast => "segments-last",
            RenderKernel::SegmentsLastPrefetch => "segments-last-pf",
        }
    }

    /// The kernel's name in kernels/render.cu.
    pub fn function(self) -> &'static str {
        match self {
            RenderKernel::Compiler => "volt_render",
            RenderKernel::AheadRun => "volt_render_ahead_run",
            RenderKernel::Ahead4Run => "volt_render_ahead4_run",
            RenderKernel::Split => "volt_render_split",
            RenderKernel::SplitRegs96 => "volt_render_split_r96",
            RenderKernel::SplitRegs80 => "volt_render_split_r80",
            RenderKernel::Segments => "volt_seg_march",
            RenderKernel::SegmentsRegs80 => "volt_seg_march_r80",
            RenderKernel::SegmentsPrefetch => "volt_seg_march_r80_pf",
            RenderKernel::SegmentsFlat => "volt_seg_march_r80_flat",
            RenderKernel::SegmentsFlatPrefetch => "volt_seg_march_r80_flat_pf",
            RenderKernel::SegmentsLate => "volt_seg_march_r80_late",
            RenderKernel::SegmentsLast => "volt_seg_march_r80_last",
            RenderKernel::SegmentsLastPrefetch => "volt_seg_march_r80_last_pf",
        }
    }

    /// Whether this variant is the walk, the march and the fallback of `Segments`.
    pub fn segments(self) -> bool {
        matches!(
            self,
            RenderKernel::Segments
                | RenderKernel::SegmentsRegs80
                | RenderKernel::SegmentsPrefetch
                | RenderKernel::SegmentsFlat
                | RenderKernel::SegmentsFlatPrefetch
                | RenderKernel::SegmentsLate
                | RenderKernel::SegmentsLast
                | RenderKernel::SegmentsLastPrefetch
        )
    }

    /// Position in [`RenderKernel::ALL`].
    pub(crate) fn index(self) -> usize {
        RenderKernel::ALL
            .iter()
            .position(|&k| k == self)
            .expect("in ALL")
    }

    /// The variant `VOLT_RENDER_KERNEL` names, [`RenderKernel::DEFAULT`] when it is unset or
    /// empty; an error naming the known variants for any other value (a benchmark script
    /// with a stale name would otherwise time the default without knowing it).
    pub fn from_env() -> Result<RenderKernel, CudaError> {
        Self::parse(&std::env::var("VOLT_RENDER_KERNEL").unwrap_or_default())
    }

    fn parse(v: &str) -> Result<RenderKernel, CudaError> {
        if v.is_empty() {
            return Ok(RenderKernel::DEFAULT);
        }
        RenderKernel::ALL
            .into_iter()
            .find(|k| k.name() == v)
            .ok_or_else(|| {
                let known: Vec<&str> = RenderKernel::ALL.iter().map(|k| k.name()).collect();
                CudaError::Misuse(format!(
                    "VOLT_RENDER_KERNEL={v}: no such render kernel variant (known: {})",
                    known.join(", ")
                ))
            })
    }
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("pt_len", &self.pt_len)
            .field("collect_stats", &self.collect_stats)
            .finish()
    }
}

/// Unused entries after the page table on the device. A child index is at most
/// `first_child + 7`, and [`Renderer::set_page_table`] checks `first_child < len`, so the
/// traversal can never read past the buffer even for a table whose child counts disagree
/// with the geometry.
const PT_PAD: usize = 8;

impl Renderer {
    /// Allocates the small per-frame buffers (the image buffer grows on first use).
    pub fn new(gpu: &Gpu) -> Result<Renderer, CudaError> {
        let s = &gpu.stream;
        let alloc = |what: &str, e| super::alloc_err(&gpu.ctx, what, 0, e);
        Ok(Renderer {
            frame: bytemuck::Zeroable::zeroed(),
            warnings: Vec::new(),
            pt: s
                .alloc_zeros::<u32>(1)
                .map_err(|e| alloc("page table", e))?,
            pt_len: 0,
            out: s.alloc_zeros::<f32>(4).map_err(|e| alloc("image", e))?,
            stats: s
                .alloc_zeros::<u64>(NUM_STATS)
                .map_err(|e| alloc("counters", e))?,
            lut: None,
            collect_stats: true,
            missing_voxels: true,
            resume_lookups: true,
            kernel: RenderKernel::from_env()?,
            block: block_from_env(),
            image_host: None,
            download: None,
            stream: gpu.stream.clone(),
            seg: None,
            seg_crossing: 0,
            seg_cap_override: match std::env::var("VOLT_SEG_CAP") {
                Ok(v) if !v.is_empty() => {
                    Some(v.parse::<u32>().ok().filter(|&c| c > 0).ok_or_else(|| {
                        CudaError::Misuse(format!("VOLT_SEG_CAP={v}: needs a whole number above 0"))
                    })?)
                }
                _ => None,
            },
            seg_walk: seg_walk_from_env()?,
        })
    }

    /// Queues the copy of the image just rendered into `image_host` (after the kernel, on the
    /// same stream) and records its event, growing the buffer first when the image is larger.
    /// Where page-locked memory cannot be had, queues nothing: [`Renderer::read`] then copies
    /// synchronously, as without it.
    fn queue_download(&mut self, gpu: &Gpu, params: &RenderParams) -> Result<(), CudaError> {
        let n = params.width as usize * params.height as usize * 4;
        if self.image_host.as_ref().is_none_or(|h| h.len() < n) {
            if self.image_host.is_some() {
                // An earlier copy into the old buffer may still be queued: not freed under it.
                gpu.synchronize()?;
            }
            self.image_host = None;
            // SAFETY: page-locked host memory of n floats; nothing reads it before a copy has
            // written the part read (`read` waits for the copy's event, then takes its n).
            self.image_host = unsafe { gpu.ctx.alloc_pinned_with_flags::<f32>(n, 0) }.ok();
        }
        let Some(host) = self.image_host.as_mut() else {
            return Ok(());
        };
        // Exactly n floats: the driver copies the whole destination slice.
        let dst = &mut host
            .as_mut_slice()
            .map_err(|e| driver_err("page-locked image memory", e))?[..n];
        gpu.stream
            .memcpy_dtoh(&self.out.slice(..n), dst)
            .map_err(|e| driver_err("queueing the image's download", e))?;
        let done = gpu
            .stream
            .record_event(None)
            .map_err(|e| driver_err("recording the image's download", e))?;
        self.download = Some((n, done));
        Ok(())
    }

    /// Checks the page table as the CPU backend does (valid statuses, inner entries pointing
    /// forward inside the table, data leaves naming resident blocks of `cache`) and copies it
    /// to the device, padded with empty entries.
    pub fn set_page_table(
        &mut self,
        gpu: &Gpu,
        pt: &[u32],
        cache: &BrickCache,
    ) -> Result<(), CudaError> {
        use crate::backend::RenderError;
        if pt.is_empty() {
            return Err(RenderError::PageTable {
                entry: 0,
                message: "empty page table".into(),
            }
            .into());
        }
        for (i, &w) in pt.iter().enumerate() {
            let err = |message: String| RenderError::PageTable { entry: i, message };
            match Entry::decode(w).map_err(|e| err(e.to_string()))? {
                Entry::Inner { first_child } => {
                    let fc = first_child as usize;
                    if fc <= i || fc >= pt.len() {
                        return Err(err(format!(
                            "first child {fc} outside {}..{}",
                            i + 1,
                            pt.len()
                        ))
                        .into());
                    }
                }
                Entry::Data { block } => {
                    if !cache.is_resident_at(block) {
                        return Err(err(format!("block {block:?} holds no brick")).into());
                    }
                }
                Entry::Empty => {}
            }
        }
        // The cache's check bits follow the padding (FrameConst::check_at).
        let check = cache.check_words();
        let at = pt.len() + PT_PAD;
        let need = at + check.len();
        if self.pt.len() < need {
            self.pt = gpu
                .stream
                .alloc_zeros::<u32>(need.next_power_of_two())
                .map_err(|e| super::alloc_err(&gpu.ctx, "page table", need * 4, e))?;
        }
        let mut padded = Vec::with_capacity(need);
        padded.extend_from_slice(pt);
        padded.resize(at, Entry::Empty.encode().expect("empty encodes"));
        padded.extend_from_slice(check);
        gpu.stream
            .memcpy_htod(&padded, &mut self.pt)
            .map_err(|e| driver_err("uploading the page table", e))?;
        self.pt_len = pt.len();
        Ok(())
    }

    /// Frame constants, LUT, output and counters for a render; `cache` for a paged one (whose
    /// check bits [`Renderer::set_page_table`] put after the padded page table).
    fn prepare(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        dg: &DeviceGeometry,
        rays: &RayGen,
        cache: Option<&BrickCache>,
    ) -> Result<(), CudaError> {
        params.validate()?;
        if params.reference {
            return Err(CudaError::Misuse(
                "reference (f64) renders are CPU-only; the GPU computes in f32 like the CPU's default path".into(),
            ));
        }
        if dg.num_levels == 0 || dg.num_levels as usize > DEVICE_MAX_LEVELS {
            return Err(CudaError::Misuse(format!(
                "device geometry with {} levels",
                dg.num_levels
            )));
        }
        let b0 = &dg.levels[0].bricks;
        self.seg_crossing = b0[0].saturating_add(b0[1]).saturating_add(b0[2]);
        let mut fc = FrameConst::new(
            params,
            dg,
            rays,
            self.collect_stats,
            self.missing_voxels,
            self.resume_lookups,
        );
        if let Some(cache) = cache {
            fc.check_at = u32::try_from(self.pt_len + PT_PAD).map_err(|_| {
                CudaError::Misuse(format!("a page table of {} entries", self.pt_len))
            })?;
            fc.cache_grid = cache.grid();
        }
        self.frame = fc;
        if self.lut.as_ref().map(|l| l.table.as_slice()) != Some(params.lut.as_slice()) {
            // The old texture may still be read by a queued render.
            if self.lut.is_some() {
                gpu.synchronize()?;
            }
            self.lut = Some(LutTexture::new(gpu, &params.lut)?);
        }
        let px = params.width as usize * params.height as usize * 4;
        if self.out.len() < px {
            self.out = gpu
                .stream
                .alloc_zeros::<f32>(px)
                .map_err(|e| super::alloc_err(&gpu.ctx, "the output image", px * 4, e))?;
        }
        if self.collect_stats {
            gpu.stream
                .memset_zeros(&mut self.stats)
                .map_err(|e| driver_err("clearing the counters", e))?;
        }
        Ok(())
    }

    fn grid(block: (u32, u32), params: &RenderParams) -> Result<LaunchConfig, CudaError> {
        if !valid_block(block) {
            return Err(CudaError::Misuse(format!(
                "render block {}×{}: needs a multiple of 32 threads, at most 128",
                block.0, block.1
            )));
        }
        let (bw, bh) = block;
        Ok(LaunchConfig {
            grid_dim: (params.width.div_ceil(bw), params.height.div_ceil(bh), 1),
            block_dim: (bw, bh, 1),
            shared_mem_bytes: 0,
        })
    }

    /// Queues a render of the page table last given to [`Renderer::set_page_table`] (which
    /// must belong to `dg`'s geometry and `cache`); read it with [`Renderer::read`].
    pub fn launch(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        dg: &DeviceGeometry,
        cache: &BrickCache,
        rays: &RayGen,
    ) -> Result<(), CudaError> {
        self.prepare_launch(gpu, params, dg, cache, rays)?;
        self.launch_prepared(gpu, params, cache)?;
        self.queue_download(gpu, params)
    }

    /// What the launches ([`Renderer::launch`], [`Renderer::launch_timed`],
    /// [`Renderer::render_timed`]) do before the kernel: check
    /// the table and the cache's brick size against `dg`, then [`Renderer::prepare`].
    fn prepare_launch(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        dg: &DeviceGeometry,
        cache: &BrickCache,
        rays: &RayGen,
    ) -> Result<(), CudaError> {
        if self.pt_len == 0 {
            return Err(CudaError::Misuse("no page table set".into()));
        }
        if cache.brick() != dg.brick {
            return Err(crate::backend::RenderError::BrickSize {
                store: cache.brick(),
                geometry: dg.brick,
            }
            .into());
        }
        self.prepare(gpu, params, dg, rays, Some(cache))?;
        Ok(())
    }

    /// [`Renderer::launch`] with events on the render stream right before and after the
    /// kernel (after the page table, frame constants and LUT are queued), for its device time.
    pub fn launch_timed(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        dg: &DeviceGeometry,
        cache: &BrickCache,
        rays: &RayGen,
    ) -> Result<(CudaEvent, CudaEvent), CudaError> {
        self.prepare_launch(gpu, params, dg, cache, rays)?;
        let a = gpu.timer()?;
        self.launch_prepared(gpu, params, cache)?;
        let b = gpu.timer()?;
        self.queue_download(gpu, params)?;
        Ok((a, b))
    }

    /// Waits for the last render and returns its image and counters (counters are zero when
    /// [`Renderer::collect_stats`] is off).
    pub fn read(
        &mut self,
        gpu: &Gpu,
        width: u32,
        height: u32,
    ) -> Result<(Image, RenderStats), CudaError> {
        let n = width as usize * height as usize * 4;
        let mut rgba = vec![0f32; n];
        match (self.download.take(), self.image_host.as_ref()) {
            (Some((queued, done)), Some(host)) if queued == n => {
                done.synchronize()
                    .map_err(|e| driver_err("waiting for the image's download", e))?;
                let src = &host
                    .as_slice()
                    .map_err(|e| driver_err("page-locked image memory", e))?[..n];
                // Several threads: one copies ~10 GB/s, and the fresh Vec's pages fault in
                // on first touch.
                rgba.par_chunks_mut(1 << 16)
                    .zip(src.par_chunks(1 << 16))
                    .for_each(|(d, s)| d.copy_from_slice(s));
            }
            _ => gpu
                .stream
                .memcpy_dtoh(&self.out.slice(..n), &mut rgba)
                .map_err(|e| driver_err("reading the image", e))?,
        }
        let c = gpu
            .stream
            .clone_dtoh(&self.stats)
            .map_err(|e| driver_err("reading the counters", e))?;
        gpu.synchronize()?;
        let stats = if self.collect_stats {
            stats_from(&c)
        } else {
            RenderStats::default()
        };
        Ok((
            Image {
                width,
                height,
                rgba,
            },
            stats,
        ))
    }

    /// Renders one image from the brick cache: [`Renderer::set_page_table`], then
    /// [`Renderer::launch`], then [`Renderer::read`]. The GPU counterpart of
    /// [`crate::backend::cpu::render`] with rays from `rays`.
    pub fn render(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        pt: &[u32],
        dg: &DeviceGeometry,
        cache: &BrickCache,
        rays: &RayGen,
    ) -> Result<(Image, RenderStats), CudaError> {
        self.set_page_table(gpu, pt, cache)?;
        self.launch(gpu, params, dg, cache, rays)?;
        self.read(gpu, params.width, params.height)
    }

    /// As [`Renderer::render`], with the device time of its parts.
    pub fn render_timed(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        pt: &[u32],
        dg: &DeviceGeometry,
        cache: &BrickCache,
        rays: &RayGen,
    ) -> Result<(Image, RenderStats, RenderTiming), CudaError> {
        let e0 = gpu.timer()?;
        self.set_page_table(gpu, pt, cache)?;
        self.prepare_launch(gpu, params, dg, cache, rays)?;
        let e1 = gpu.timer()?;
        self.launch_prepared(gpu, params, cache)?;
        let e2 = gpu.timer()?;
        let (img, st) = self.read(gpu, params.width, params.height)?;
        let e3 = gpu.timer()?;
        gpu.synchronize()?;
        let t = RenderTiming {
            upload_ms: super::elapsed_ms(&e0, &e1)?,
            kernel_ms: super::elapsed_ms(&e1, &e2)?,
            download_ms: super::elapsed_ms(&e2, &e3)?,
        };
        Ok((img, st, t))
    }

    /// Launches the render kernel with what [`Renderer::prepare`] left on the device.
    fn launch_prepared(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        cache: &BrickCache,
    ) -> Result<(), CudaError> {
        // A copy queued before this kernel holds the image of an earlier one.
        self.download = None;
        let tex = cache.texture();
        let lut = self.lut.as_ref().expect("prepared").tex;
        let name = self.kernel.function();
        let cfg = Self::grid(self.block, params)?;
        if self.kernel.segments() {
            return self.launch_segments(gpu, params, tex, lut, cfg);
        }
        let mut l = gpu
            .stream
            .launch_builder(&gpu.kernels.render[self.kernel.index()]);
        l.arg(&self.frame)
            .arg(&self.pt)
            .arg(&tex)
            .arg(&lut)
            .arg(&mut self.out)
            .arg(&mut self.stats);
        // SAFETY: as in `launch`.
        unsafe { l.launch(cfg) }.map_err(|e| launch_err(name, e))?;
        Ok(())
    }

    /// The `Segments` variants' three launches: walk, march, fallback (see [`RenderKernel`]).
    fn launch_segments(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        tex: sys::CUtexObject,
        lut: sys::CUtexObject,
        cfg: LaunchConfig,
    ) -> Result<(), CudaError> {
        let rays = params.width as usize * params.height as usize;
        let cap = self
            .seg_cap_override
            .unwrap_or_else(|| seg_cap(rays, self.seg_crossing));
        if self
            .seg
            .as_ref()
            .is_none_or(|b| b.rays < rays || b.cap != cap)
        {
            // Freed first: the old buffers may be most of the room for the new ones (the
            // stream orders the free after any kernel still reading them).
            self.seg = None;
            let s = &gpu.stream;
            // The small buffers and the stream first, so that the leaf buffer may take what
            // is left.
            let tails = s
                .alloc_zeros::<u8>(rays * 32)
                .map_err(|e| super::alloc_err(&gpu.ctx, "the segment tails", rays * 32, e))?;
            let fallback = s
                .alloc_zeros::<u32>(rays)
                .map_err(|e| super::alloc_err(&gpu.ctx, "the fallback list", rays * 4, e))?;
            let fallback_n = s
                .alloc_zeros::<u32>(1)
                .map_err(|e| super::alloc_err(&gpu.ctx, "the fallback count", 4, e))?;
            // The render stream's priority (the device's highest, Gpu::open), so that the
            // block scheduler does not hold the fallback's blocks back behind the march's;
            // ordered after the walk by the join below, each frame.
            let side = {
                let side = |e| driver_err("creating the fallback kernel's stream", e);
                let (_, greatest) =
                    cudarc::driver::result::stream::get_priority_range().map_err(side)?;
                gpu.ctx.new_stream_with_priority(greatest).map_err(side)?
            };
            // Where the device lacks the room (a small card, a large cache), fewer leaves a
            // ray: the rays with more go to the fallback kernel, slower but the same pixels.
            let mut held = cap;
            let segs = loop {
                let seg_bytes = rays * held as usize * SEG_BYTES;
                match s.alloc_zeros::<u8>(seg_bytes) {
                    Ok(b) => break b,
                    Err(e) if held > 1 && e.0 == sys::CUresult::CUDA_ERROR_OUT_OF_MEMORY => {
                        held /= 2;
                    }
                    Err(e) => {
                        let what = format!(
                            "the segments render kernel's leaf buffer ({held} leaves a ray; \
                             another VOLT_RENDER_KERNEL, e.g. ahead-run, needs none)"
                        );
                        return Err(super::alloc_err(&gpu.ctx, what, seg_bytes, e));
                    }
                }
            };
            if held < cap {
                self.warnings.push(leaf_buffer_warning(held, cap, rays));
            }
            self.seg = Some(SegBuffers {
                rays,
                cap,
                held,
                segs,
                tails,
                fallback,
                fallback_n,
                side,
            });
        }
        let b = self.seg.as_mut().expect("allocated above");
        gpu.stream
            .memset_zeros(&mut b.fallback_n)
            .map_err(|e| driver_err("clearing the fallback count", e))?;
        let k = &gpu.kernels;
        let walk = SEG_WALKS[self.seg_walk].1;
        let mut l = gpu.stream.launch_builder(&k.seg_walk[self.seg_walk]);
        l.arg(&self.frame)
            .arg(&self.pt)
            .arg(&mut b.segs)
            .arg(&mut b.tails)
            .arg(&mut b.fallback)
            .arg(&mut b.fallback_n)
            .arg(&b.held);
        // SAFETY: the arguments are volt_seg_walk's, in order: frame constants and page table
        // as for the render kernels; `segs` holds held · rays segments and `tails`, `fallback`
        // one entry per ray of this launch's grid (sized above), `fallback_n` one counter.
        unsafe { l.launch(cfg) }.map_err(|e| launch_err(walk, e))?;
        let fork = |e| driver_err("ordering the fallback kernel after the walk", e);
        b.side.join(&gpu.stream).map_err(fork)?;
        let march = self.kernel.function();
        let mut l = gpu.stream.launch_builder(&k.render[self.kernel.index()]);
        l.arg(&self.frame)
            .arg(&tex)
            .arg(&lut)
            .arg(&b.segs)
            .arg(&b.tails)
            .arg(&mut self.out)
            .arg(&mut self.stats);
        // SAFETY: volt_seg_march's arguments in order, over the buffers the walk just wrote
        // (same stream, so after it); `out` and `stats` as for the render kernels.
        unsafe { l.launch(cfg) }.map_err(|e| launch_err(march, e))?;
        // At most as many threads as the device keeps resident at 4 blocks an SM: the list
        // is usually empty or short, and the kernel strides over it.
        let blocks = (gpu.info().multiprocessors.max(1) as usize * 4).min(rays.div_ceil(128));
        let fb = LaunchConfig {
            grid_dim: (blocks.max(1) as u32, 1, 1),
            block_dim: (128, 1, 1),
            shared_mem_bytes: 0,
        };
        let mut l = b.side.launch_builder(&k.seg_fallback);
        l.arg(&self.frame)
            .arg(&self.pt)
            .arg(&tex)
            .arg(&lut)
            .arg(&mut self.out)
            .arg(&mut self.stats)
            .arg(&b.fallback)
            .arg(&b.fallback_n);
        // SAFETY: volt_seg_fallback's arguments in order; it reads `fallback_n` entries of
        // `fallback` (at most one per ray, written by the walk, which its stream waits for)
        // and writes their pixels, which the march leaves alone; counters are atomic adds.
        unsafe { l.launch(fb) }.map_err(|e| launch_err("volt_seg_fallback", e))?;
        // Whatever follows on the render stream (the image's download, the next frame's
        // walk, which rewrites the list) waits for it.
        gpu.stream
            .join(&b.side)
            .map_err(|e| driver_err("ordering the frame after the fallback kernel", e))?;
        Ok(())
    }

    /// What the renderer gave up since the last call (once each): a leaf buffer smaller than
    /// the scene wants, allocated where the device had too little free memory.
    pub fn take_warnings(&mut self) -> Vec<String> {
        std::mem::take(&mut self.warnings)
    }

    /// Rays the last `Segments` launch left to the fallback kernel (None for other variants
    /// or before one): how well [`seg_cap`] fits the scene, for benchmarks.
    pub fn fallback_rays(&self, gpu: &Gpu) -> Result<Option<u32>, CudaError> {
        if !self.kernel.segments() {
            return Ok(None);
        }
        let Some(b) = self.seg.as_ref() else {
            return Ok(None);
        };
        let v = gpu
            .stream
            .clone_dtoh(&b.fallback_n)
            .map_err(|e| driver_err("reading the fallback count", e))?;
        gpu.synchronize()?;
        Ok(v.first().copied())
    }

    /// Only the render kernel, `repeats` times, with everything already on the device from a
    /// previous [`Renderer::render`] of the same `params` and `cache`: the device time of
    /// each launch (ms), for benchmarks.
    pub fn time_kernel(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        cache: &BrickCache,
        repeats: usize,
    ) -> Result<Vec<f64>, CudaError> {
        timed(gpu, repeats, || self.launch_prepared(gpu, params, cache))
    }

    /// Renders with the in-core marcher over `volume` (level 0 only, no page table): same
    /// rays, grid, LUT, compositing and shading as the paged renderer.
    pub fn render_incore(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        dg: &DeviceGeometry,
        volume: &VolumeTexture,
        rays: &RayGen,
    ) -> Result<(Image, RenderStats), CudaError> {
        if volume.dims() != [dg.dims[0], dg.dims[1], dg.dims[2]] {
            return Err(CudaError::Misuse(format!(
                "in-core volume {:?} for a geometry of {:?}",
                volume.dims(),
                &dg.dims[..3]
            )));
        }
        self.prepare(gpu, params, dg, rays, None)?;
        self.launch_incore_prepared(gpu, params, volume)?;
        self.read(gpu, params.width, params.height)
    }

    fn launch_incore_prepared(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        volume: &VolumeTexture,
    ) -> Result<(), CudaError> {
        self.download = None;
        let tex = volume.texture();
        let lut = self.lut.as_ref().expect("prepared").tex;
        let cfg = Self::grid(self.block, params)?;
        let mut l = gpu.stream.launch_builder(&gpu.kernels.incore);
        l.arg(&self.frame)
            .arg(&tex)
            .arg(&lut)
            .arg(&mut self.out)
            .arg(&mut self.stats);
        // SAFETY: arguments match `volt_incore(VoltFrame, cudaTextureObject_t,
        // cudaTextureObject_t, float4*, unsigned long long*)`; buffers as in `launch`.
        unsafe { l.launch(cfg) }.map_err(|e| launch_err("volt_incore", e))?;
        Ok(())
    }

    /// Only the in-core kernel, `repeats` times, after a [`Renderer::render_incore`] of the
    /// same `params` and `volume`: device time of each launch (ms).
    pub fn time_incore(
        &mut self,
        gpu: &Gpu,
        params: &RenderParams,
        volume: &VolumeTexture,
        repeats: usize,
    ) -> Result<Vec<f64>, CudaError> {
        timed(gpu, repeats, || {
            self.launch_incore_prepared(gpu, params, volume)
        })
    }

    /// Runs the traversal alone for `points` (level-0 positions): `(entry, index, level,
    /// coord)` per point, as [`crate::pagetable::find_leaf`] returns — the self-test's check
    /// that both sides descend identically.
    pub fn find_leaves(
        &mut self,
        gpu: &Gpu,
        dg: &DeviceGeometry,
        points: &[[f32; 3]],
    ) -> Result<Vec<crate::pagetable::Leaf>, CudaError> {
        if self.pt_len == 0 {
            return Err(CudaError::Misuse("no page table set".into()));
        }
        let mut fc: FrameConst = bytemuck::Zeroable::zeroed();
        fc.geo = *dg;
        let flat: Vec<f32> = points.iter().flatten().copied().collect();
        let pts = gpu
            .stream
            .clone_htod(&flat)
            .map_err(|e| driver_err("uploading points", e))?;
        let mut out = gpu
            .stream
            .alloc_zeros::<u32>(points.len() * 8)
            .map_err(|e| driver_err("allocating leaves", e))?;
        let n = points.len() as u32;
        let mut l = gpu.stream.launch_builder(&gpu.kernels.find_leaves);
        l.arg(&fc).arg(&self.pt).arg(&pts).arg(&n).arg(&mut out);
        // SAFETY: arguments match `volt_find_leaves(VoltFrame, const unsigned*, const
        // float*, unsigned, uint4*)`; `pts` holds 3n floats, `out` 2n uint4.
        unsafe { l.launch(LaunchConfig::for_num_elems(n.max(1))) }
            .map_err(|e| launch_err("volt_find_leaves", e))?;
        let v = gpu
            .stream
            .clone_dtoh(&out)
            .map_err(|e| driver_err("reading leaves", e))?;
        gpu.synchronize()?;
        Ok(v.chunks_exact(8)
            .map(|c| crate::pagetable::Leaf {
                entry: c[0],
                index: c[1],
                level: c[2],
                coord: [c[3], c[4], c[5]],
            })
            .collect())
    }
}

/// Samples the brick cache's texture at texel coordinates `coords` (hardware trilinear): the
/// self-test's check of the filtering against the CPU's interpolation and of NaN propagation.
pub fn probe_texture(
    gpu: &Gpu,
    cache: &BrickCache,
    coords: &[[f32; 3]],
) -> Result<Vec<[f32; 2]>, CudaError> {
    let flat: Vec<f32> = coords.iter().flatten().copied().collect();
    let c = gpu
        .stream
        .clone_htod(&flat)
        .map_err(|e| driver_err("uploading coordinates", e))?;
    let mut out = gpu
        .stream
        .alloc_zeros::<f32>(2 * coords.len().max(1))
        .map_err(|e| driver_err("allocating probes", e))?;
    let n = coords.len() as u32;
    let tex = cache.texture();
    let mut l = gpu.stream.launch_builder(&gpu.kernels.probe_texture);
    l.arg(&tex).arg(&c).arg(&n).arg(&mut out);
    // SAFETY: arguments match `volt_probe_texture(cudaTextureObject_t, const float*,
    // unsigned, float*)`; `c` holds 3n floats and `out` 2n.
    unsafe { l.launch(LaunchConfig::for_num_elems(n.max(1))) }
        .map_err(|e| launch_err("volt_probe_texture", e))?;
    let v = gpu
        .stream
        .clone_dtoh(&out)
        .map_err(|e| driver_err("reading probes", e))?;
    gpu.synchronize()?;
    Ok(v.chunks_exact(2)
        .take(coords.len())
        .map(|p| [p[0], p[1]])
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_shapes_parse_and_fit_the_launch_bounds() {
        assert_eq!(parse_block("8x16"), Some((8, 16)));
        assert_eq!(parse_block(" 32 x 4 "), Some((32, 4)));
        // more than the kernels' 128-thread launch bounds, not whole warps, zero
        for bad in ["16x16", "4x4", "0x32", "8", "ax4", "8x-4"] {
            assert_eq!(parse_block(bad), None, "{bad}");
        }
        let p = RenderParams::new(64, 64, vec![[0.0; 4]; 2], (0.0, 1.0));
        assert!(Renderer::grid((16, 8), &p).is_ok());
        for bad in [(16, 16), (5, 8), (0, 32), (u32::MAX, 2)] {
            assert!(Renderer::grid(bad, &p).is_err(), "{bad:?}");
        }
        for s in BLOCK_SHAPES.into_iter().chain([BLOCK]) {
            assert_eq!(parse_block(&format!("{}x{}", s.0, s.1)), Some(s));
        }
    }

    #[test]
    fn segment_cap_covers_a_ray_within_the_budget() {
        // 512³ in 60³ cores at 1280×720: every ray's leaves (at most 9 + 9 + 9 − 2).
        assert_eq!(seg_cap(1280 * 720, 27), 27);
        // 2560³ (43 a side) at 1920×1080: the 2 GiB budget's 32 a ray.
        assert_eq!(seg_cap(1920 * 1080, 129), 32);
        // 8K: the floor of 4 (the rest go to the fallback kernel), and never 0.
        assert_eq!(seg_cap(7680 * 4320, 129), 4);
        assert_eq!(seg_cap(16, 0), 1);
    }

    #[test]
    fn unknown_kernel_variant_is_an_error() {
        assert_eq!(RenderKernel::parse("").unwrap(), RenderKernel::DEFAULT);
        assert_eq!(
            RenderKernel::parse("split-r96").unwrap(),
            RenderKernel::SplitRegs96
        );
        let e = RenderKernel::parse("flat").unwrap_err().to_string();
        assert!(
            e.contains("VOLT_RENDER_KERNEL=flat") && e.contains("split-r80"),
            "{e}"
        );
    }

    #[test]
    fn walk_kernels_parse_and_name_their_functions() {
        assert_eq!(seg_walk_parse("").unwrap(), 0);
        assert_eq!(
            SEG_WALKS[seg_walk_parse("r64").unwrap()].1,
            "volt_seg_walk_r64"
        );
        let e = seg_walk_parse("r80").unwrap_err().to_string();
        assert!(e.contains("VOLT_SEG_WALK=r80") && e.contains("r72"), "{e}");
        for (_, f) in SEG_WALKS {
            assert!(super::super::nvrtc::RENDER.kernels.contains(&f), "{f}");
        }
    }

    #[test]
    fn kernel_variants_name_their_functions() {
        for k in RenderKernel::ALL {
            assert_eq!(RenderKernel::ALL[k.index()], k);
            assert!(super::super::nvrtc::RENDER.kernels.contains(&k.function()));
        }
        // the GPU scripts' list of variants (scripts/gpu/variants.sh) is this one
        let sh = include_str!("../../../../../scripts/gpu/variants.sh");
        let list = sh
            .lines()
            .find_map(|l| l.strip_prefix("VOLT_KERNEL_VARIANTS="))
            .expect("VOLT_KERNEL_VARIANTS in variants.sh")
            .trim_matches('"');
        let names: Vec<&str> = RenderKernel::ALL.iter().map(|k| k.name()).collect();
        assert_eq!(list.split_whitespace().collect::<Vec<_>>(), names);
        assert_eq!(names[0], RenderKernel::DEFAULT.name());
    }

    #[test]
    fn leaf_buffer_warning_names_both_sizes_and_the_remedy() {
        let w = leaf_buffer_warning(16, 64, 1280 * 720);
        assert!(w.contains("16 of the 64 leaves"), "{w}");
        // 1280·720 rays × 32 bytes = 28.125 MiB a leaf.
        assert!(w.contains("(450 of 1800 MiB)"), "{w}");
        assert!(!w.contains("  "), "one space between words: {w}");
        assert!(!w.contains("  "), "one space between words: {w}");
        assert!(w.contains("--cache"), "{w}");
    }

    #[test]
    fn frame_constants_follow_the_cpu() {
        let geo = volt_format::Geometry::new([200, 130, 70], 16, 2).unwrap();
        let dg = DeviceGeometry::new(&geo).unwrap();
        let mut p = RenderParams::new(8, 4, vec![[0.0; 4], [1.0; 4]], (271.0, 305.0));
        p.step = 0.37;
        p.unit_length = 3.0;
        p.background = [0.5, 0.25, 1.0, 0.5];
        let rays = RayGen::new(
            &crate::camera::Camera::looking_at([-10.0; 3], [0.0; 3]),
            8,
            4,
            [0.0; 3],
            [1.0; 3],
        );
        let f = FrameConst::new(&p, &dg, &rays, true, false, true);
        for l in 0..dg.num_levels {
            assert_eq!(f.level_delta[l as usize], level_step(&dg, l, 0.37));
        }
        assert_eq!(f.inv_scale[2], [0.25, 0.25, 0.25]);
        for l in 0..dg.num_levels {
            let (lo, _) = crate::backend::leaf_box(&dg, l, [1, 1, 1]);
            assert_eq!(f.span[l as usize], lo);
        }
        assert_eq!(f.background, [0.25, 0.125, 0.5, 0.5]);
        let m = LutMapping::new((271.0, 305.0), 2);
        assert_eq!(
            (f.lut_lo, f.lut_scale, f.lut_max_coord),
            (m.lo, m.scale, m.max_coord)
        );
        assert_eq!(f.flags, FLAG_ET | FLAG_STATS | FLAG_RESUME);
        let b = dg.levels[0].bricks;
        assert_eq!(f.max_visits, 4 * (b[0] + b[1] + b[2]) + 64);
    }
}
