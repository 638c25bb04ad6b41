//! GPU benchmarks (METHOD.md: device events around the timed region, warm-ups first, medians
//! of repeats, the baseline measured in the same run).
//!
//! - [`bench_paging`]: the pager against the bus: paging-kernel throughput from pinned,
//!   mapped staging memory, the end-to-end rate with CPU threads filling the staging ring,
//!   and plain pinned host-to-device `cuMemcpy` bandwidth of the same bytes, in one run.
//! - [`bench_incore_vs_paged`]: the paged renderer (all level-0 bricks resident, page-table
//!   traversal) against the in-core marcher over one texture of the same level 0, same rays,
//!   step and transfer function; also how far their images differ.
//! - [`bench_frames`]: a camera orbit through the whole out-of-core loop, each frame split
//!   into cut update (host), page-table build (host), paging (device) and rendering (device),
//!   with samples per second.
//!
//! Every result carries the numbers it was computed from; nothing here is hard-coded.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use volt_format::page_table::DeviceGeometry;
use volt_format::{BrickKind, MappedFile, VoltIndex};

use super::{
    driver_err, BrickCache, CudaError, Gpu, Pager, PagerStats, RayGen, RenderKernel, Renderer,
    VolumeTexture, BLOCK_SHAPES,
};
use crate::backend::RenderParams;
use crate::camera::fit_view;
use crate::cut::{Cut, CutTree, FrameParams, NodeInputs, NodeState as CutState};
use crate::pagetable::{self, BlockPool, NodeState};
use crate::transfer::{builtin, TransferFunction};
use crate::view::View;

/// Repetition counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct BenchOptions {
    /// Untimed runs first (module load, caches, clocks).
    pub warmup: usize,
    /// Timed runs; results are medians over these.
    pub repeats: usize,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            warmup: 3,
            repeats: 15,
        }
    }
}

/// Median, minimum and maximum of repeated measurements.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Median.
    pub median: f64,
    /// Smallest.
    pub min: f64,
    /// Largest.
    pub max: f64,
    /// Number of measurements.
    pub n: usize,
}

impl Summary {
    /// Summary of `v` (all zero when empty).
    pub fn of(v: &[f64]) -> Summary {
        if v.is_empty() {
            return Summary::default();
        }
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        let median = if n % 2 == 1 {
            s[n / 2]
        } else {
            0.5 * (s[n / 2 - 1] + s[n / 2])
        };
        Summary {
            median,
            min: s[0],
            max: s[n - 1],
            n,
        }
    }
}

/// Result of [`bench_paging`]. Rates are GB/s (10⁹ bytes) of `f32` voxel bytes.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PagingBench {
    /// Brick edge.
    pub brick: u32,
    /// Bricks per timed pass.
    pub bricks: u64,
    /// Bytes per timed pass.
    pub bytes: u64,
    /// Staging ring: buffers × bricks per buffer.
    pub ring: (usize, usize),
    /// Paging kernel alone (staging already filled), device time.
    pub pager_gbps: Summary,
    /// CPU threads filling the ring plus paging, host wall clock to completion.
    pub end_to_end_gbps: Summary,
    /// Pinned host → device `cuMemcpyHtoDAsync` of the same bytes, in buffers of the ring's
    /// size, device time.
    pub memcpy_gbps: Summary,
    /// Device → device copy of one staging buffer's size (the device memory ceiling),
    /// counting bytes read plus written.
    pub d2d_gbps: Summary,
    /// Paging from a `.volt` file (decode + convert + page), host wall clock: stored and
    /// voxel bytes per second; `None` without a file.
    pub decode: Option<DecodeBench>,
}

/// Paging straight from a file.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct DecodeBench {
    /// Bricks uploaded per pass.
    pub bricks: u64,
    /// File bytes decoded per pass.
    pub stored_bytes: u64,
    /// Stored bytes per second, GB/s.
    pub stored_gbps: Summary,
    /// Voxel (`f32`) bytes per second into the cache, GB/s.
    pub voxel_gbps: Summary,
    /// The same passes with the file's mapping registered ([`Pager::register_source`]):
    /// raw bricks by DMA straight from it. None where the driver refused (`direct_error`).
    pub direct: Option<DirectBench>,
    /// Why the mapping could not be registered, if it could not.
    pub direct_error: Option<String>,
}

/// Paging from a registered file mapping.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct DirectBench {
    /// Seconds `cuMemHostRegister` took for the whole file (pinning every page).
    pub register_s: f64,
    /// File bytes registered.
    pub registered_bytes: u64,
    /// Bricks of a pass copied straight from the mapping (the rest went through staging).
    pub direct_bricks: u64,
    /// DMA copies those took (runs of bricks adjacent in the file share one).
    pub direct_copies: u64,
    /// Voxel (`f32`) bytes per second into the cache, GB/s.
    pub voxel_gbps: Summary,
}

fn gbps(bytes: u64, ms: f64) -> f64 {
    bytes as f64 / (ms * 1e-3) / 1e9
}

/// Measures the pager: `mib` MiB of `brick³` bricks per pass (see [`PagingBench`]), and
/// optionally paging from the level-0 bricks of `volt` (as many as the cache holds).
pub fn bench_paging(
    gpu: &Gpu,
    brick: u32,
    mib: usize,
    volt: Option<&Path>,
    opts: &BenchOptions,
) -> Result<PagingBench, CudaError> {
    let bytes_per = super::cache::block_bytes(brick);
    let mut cache = BrickCache::with_budget(gpu, brick, mib << 20)?;
    let n = cache.capacity();
    let blocks: Vec<u32> = (0..n).collect();
    let bytes = n as u64 * bytes_per as u64;
    let mut pager = Pager::with_defaults(gpu, brick)?;
    let b3 = (brick as usize).pow(3);
    // Not zeros (METHOD.md): a pattern that differs per brick and voxel.
    let fill = |i: usize, out: &mut [f32]| {
        for (k, v) in out.iter_mut().enumerate() {
            *v = ((i * b3 + k) % 1021) as f32 * 0.001;
        }
        Ok(())
    };
    let total = opts.warmup + opts.repeats;
    let mut e2e = Vec::new();
    for r in 0..total {
        gpu.synchronize()?;
        let t = Instant::now();
        pager.upload_with(gpu, &mut cache, &blocks, fill)?;
        gpu.synchronize()?;
        if r >= opts.warmup {
            e2e.push(gbps(bytes, t.elapsed().as_secs_f64() * 1e3));
        }
    }
    let mut pager_rates = Vec::new();
    for r in 0..total {
        let a = gpu.timer()?;
        pager.repage(gpu, &cache, n as usize)?;
        let b = gpu.timer()?;
        if r >= opts.warmup {
            pager_rates.push(gbps(bytes, super::elapsed_ms(&a, &b)?));
        }
    }
    // The same bytes through cuMemcpy from one pinned (write-combined, like the ring) buffer.
    let chunk = pager.slots() * b3;
    // SAFETY: filled right below before any copy reads it.
    let mut host = unsafe { gpu.ctx.alloc_pinned::<f32>(chunk) }
        .map_err(|e| driver_err("allocating pinned memory", e))?;
    {
        let s = host
            .as_mut_slice()
            .map_err(|e| driver_err("pinned memory", e))?;
        fill(0, s)?;
    }
    let mut dev = gpu
        .stream
        .alloc_zeros::<f32>(chunk)
        .map_err(|e| super::alloc_err(&gpu.ctx, "benchmark buffer", chunk * 4, e))?;
    let mut dev2 = gpu
        .stream
        .alloc_zeros::<f32>(chunk)
        .map_err(|e| super::alloc_err(&gpu.ctx, "benchmark buffer", chunk * 4, e))?;
    let copies = (n as usize * b3).div_ceil(chunk).max(1);
    let mut memcpy = Vec::new();
    let mut d2d = Vec::new();
    for r in 0..total {
        let a = gpu.timer()?;
        for _ in 0..copies {
            gpu.stream
                .memcpy_htod(&host, &mut dev)
                .map_err(|e| driver_err("cuMemcpyHtoDAsync", e))?;
        }
        let b = gpu.timer()?;
        for _ in 0..copies {
            gpu.stream
                .memcpy_dtod(&dev, &mut dev2)
                .map_err(|e| driver_err("cuMemcpyDtoDAsync", e))?;
        }
        let c = gpu.timer()?;
        if r >= opts.warmup {
            memcpy.push(gbps(
                (copies * chunk * 4) as u64,
                super::elapsed_ms(&a, &b)?,
            ));
            d2d.push(gbps(
                (2 * copies * chunk * 4) as u64,
                super::elapsed_ms(&b, &c)?,
            ));
        }
    }
    let decode = match volt {
        None => None,
        Some(path) => {
            let map = MappedFile::open(path)
                .map_err(|e| CudaError::Misuse(format!("{}: {e}", path.display())))?;
            let index = VoltIndex::parse(map.bytes())
                .map_err(|e| CudaError::Misuse(format!("{}: {e}", path.display())))?;
            let geo = &index.geometry;
            if geo.brick != brick {
                return Err(CudaError::Misuse(format!(
                    "{} has {}³ bricks; benchmark the pager with --brick {}",
                    path.display(),
                    geo.brick,
                    geo.brick
                )));
            }
            let lv = &geo.levels[0];
            let nodes: Vec<u32> = (lv.first_node..lv.first_node + lv.brick_count() as u32)
                .filter(|&i| index.bricks[i as usize].kind == BrickKind::Data)
                .take(n as usize)
                .collect();
            let loads: Vec<(u32, u32)> = nodes
                .iter()
                .enumerate()
                .map(|(b, &i)| (b as u32, i))
                .collect();
            // `total` uploads of `loads`, each timed from an idle device to its completion.
            let mut passes = |pager: &mut Pager| -> Result<Vec<(PagerStats, f64)>, CudaError> {
                (0..total)
                    .map(|_| {
                        gpu.synchronize()?;
                        let t = Instant::now();
                        let s = pager.upload(gpu, &mut cache, &index, map.bytes(), &loads)?;
                        gpu.synchronize()?;
                        Ok((s, t.elapsed().as_secs_f64() * 1e3))
                    })
                    .collect()
            };
            let staged = passes(&mut pager)?;
            let stored_bytes = staged.last().map_or(0, |p| p.0.stored_bytes);
            let timed = &staged[opts.warmup.min(staged.len())..];
            let stored: Vec<f64> = timed
                .iter()
                .map(|(s, ms)| gbps(s.stored_bytes, *ms))
                .collect();
            let voxel: Vec<f64> = timed.iter().map(|(s, ms)| gbps(s.bytes, *ms)).collect();
            // SAFETY: `map` outlives the registration: unregistered below, on every path,
            // before `map` goes out of scope.
            let direct = match unsafe { pager.register_source(gpu, map.bytes()) } {
                Err(e) => Err(e.to_string()),
                Ok(register_s) => {
                    let r = passes(&mut pager);
                    let u = pager.unregister_source();
                    let direct = r?;
                    u?;
                    let timed = &direct[opts.warmup.min(direct.len())..];
                    let rates: Vec<f64> = timed.iter().map(|(s, ms)| gbps(s.bytes, *ms)).collect();
                    Ok(DirectBench {
                        register_s,
                        registered_bytes: map.bytes().len() as u64,
                        direct_bricks: direct.last().map_or(0, |p| p.0.direct_bricks),
                        direct_copies: direct.last().map_or(0, |p| p.0.direct_copies),
                        voxel_gbps: Summary::of(&rates),
                    })
                }
            };
            Some(DecodeBench {
                bricks: loads.len() as u64,
                stored_bytes,
                stored_gbps: Summary::of(&stored),
                voxel_gbps: Summary::of(&voxel),
                direct_error: direct.as_ref().err().cloned(),
                direct: direct.ok(),
            })
        }
    };
    Ok(PagingBench {
        brick,
        bricks: n as u64,
        bytes,
        ring: (pager.buffers(), pager.slots()),
        pager_gbps: Summary::of(&pager_rates),
        end_to_end_gbps: Summary::of(&e2e),
        memcpy_gbps: Summary::of(&memcpy),
        d2d_gbps: Summary::of(&d2d),
        decode,
    })
}

/// An opened `.volt` file with a default transfer function over its value range.
struct Opened {
    map: MappedFile,
    index: VoltIndex,
    dg: DeviceGeometry,
    tf: TransferFunction,
}

fn open(path: &Path) -> Result<Opened, CudaError> {
    let bad = |e: &dyn std::fmt::Display| CudaError::Misuse(format!("{}: {e}", path.display()));
    let map = MappedFile::open(path).map_err(|e| bad(&e))?;
    let index = VoltIndex::parse(map.bytes()).map_err(|e| bad(&e))?;
    let dg = DeviceGeometry::new(&index.geometry).map_err(|e| bad(&e))?;
    let range = index
        .meta
        .value_range
        .map(|r| (r[0], r[1]))
        .filter(|r| r.1 > r.0)
        .unwrap_or((0.0, 1.0));
    // Opacity rising over the upper half of the range: enough structure to be seen through.
    let opacity = vec![
        crate::transfer::OpacityPoint {
            x: range.0,
            alpha: 0.0,
        },
        crate::transfer::OpacityPoint {
            x: range.0 + 0.5 * (range.1 - range.0),
            alpha: 0.01,
        },
        crate::transfer::OpacityPoint {
            x: range.1,
            alpha: 0.1,
        },
    ];
    let tf = TransferFunction::from_colormap(
        &builtin("viridis").expect("built in"),
        range,
        Some(opacity),
    )
    .map_err(|e| bad(&e))?;
    Ok(Opened { map, index, dg, tf })
}

/// Result of [`bench_incore_vs_paged`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct IncoreBench {
    /// Volume extent.
    pub dims: [u64; 3],
    /// Brick edge.
    pub brick: u32,
    /// Image size.
    pub image: (u32, u32),
    /// Step (level-0 voxels).
    pub step: f64,
    /// Whether early termination was on.
    pub early_termination: bool,
    /// Level-0 bricks resident in the paged renderer (non-empty ones).
    pub resident_bricks: u64,
    /// Paged render kernel, ms.
    pub paged_ms: Summary,
    /// In-core kernel, ms.
    pub incore_ms: Summary,
    /// Samples per frame, paged.
    pub paged_samples: u64,
    /// Samples per frame, in-core.
    pub incore_samples: u64,
    /// Paged samples per second (median time), 10⁹/s.
    pub paged_gsamples_per_s: f64,
    /// In-core samples per second (median time), 10⁹/s.
    pub incore_gsamples_per_s: f64,
    /// Paged time over in-core time (medians).
    pub slowdown: f64,
    /// PSNR of the paged image against the in-core one (`None`: identical).
    pub psnr_db: Option<f64>,
    /// Largest absolute difference of the two images.
    pub max_abs: f32,
    /// Paged render kernel time per variant ([`RenderKernel`]: name, ms), the renderer's
    /// default being `paged_ms`; `missing_check` whether `volt_sample`'s check ran.
    pub kernels: Vec<(String, Summary)>,
    /// Variants whose image differs from the default variant's (should be none).
    pub kernels_differing: Vec<String>,
    /// Rays of the image that the `segments` variants' walk left to their fallback kernel
    /// (more data leaves than [`super::render::seg_cap`] per ray, or leaves that do not pack).
    pub segment_fallback_rays: u32,
    /// Per thread-block shape ([`BLOCK_SHAPES`], `WxH`): the nested and the `split-r96` paged
    /// kernel and the in-core kernel, ms.
    pub blocks: Vec<BlockTiming>,
    /// Whether the volume has missing voxels (`volt_sample` checks samples near texel planes).
    pub missing_check: bool,
    /// Of the volume's data bricks, those whose samples are checked (they, or the bricks their
    /// ghosts copy, hold a missing voxel: `cache::may_hold_missing`).
    pub checked_bricks: (usize, usize),
    /// The default variant, without the missing-voxel check (what a volume without missing
    /// voxels costs), ms.
    pub paged_no_check_ms: Summary,
    /// The default variant with every leaf lookup from the root ([`Renderer::resume_lookups`]
    /// off), ms: what resuming at the last leaf's parent saves.
    pub paged_no_resume_ms: Summary,
    /// [`RenderKernel::SplitRegs96`] with every lookup from the root, ms.
    pub split_no_resume_ms: Summary,
}

/// The render kernels with one thread-block shape.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct BlockTiming {
    /// `WxH` threads.
    pub block: String,
    /// The renderer's default kernel ([`RenderKernel::DEFAULT`] unless `VOLT_RENDER_KERNEL`
    /// names another), ms.
    pub default_ms: Summary,
    /// [`RenderKernel::Compiler`] (nested loops), ms.
    pub nested_ms: Summary,
    /// [`RenderKernel::SplitRegs96`], ms.
    pub split_ms: Summary,
    /// The in-core kernel, ms.
    pub incore_ms: Summary,
}

/// Paged (level-0 cut, everything resident) against in-core rendering of `volt`, same rays,
/// step and transfer function, `width × height`, with and without early termination.
pub fn bench_incore_vs_paged(
    gpu: &Gpu,
    volt: &Path,
    width: u32,
    height: u32,
    step: f64,
    opts: &BenchOptions,
) -> Result<Vec<IncoreBench>, CudaError> {
    let o = open(volt)?;
    let geo = &o.index.geometry;
    let lv0 = &geo.levels[0];
    let first = lv0.first_node;
    let count = lv0.brick_count() as u32;
    let data: Vec<u32> = (first..first + count)
        .filter(|&i| o.index.bricks[i as usize].kind != BrickKind::Empty)
        .collect();
    let max = gpu.info().max_block_grid(geo.brick);
    let grid = BlockPool::grid_for(data.len().max(1) as u32, max).ok_or_else(|| {
        CudaError::Limit(format!(
            "{} level-0 bricks do not fit one cache",
            data.len()
        ))
    })?;
    let mut cache = BrickCache::new(gpu, geo.brick, grid)?;
    let mut pager = Pager::with_defaults(gpu, geo.brick)?;
    let mut block_of = vec![u32::MAX; geo.nodes.len()];
    let loads: Vec<(u32, u32)> = data
        .iter()
        .enumerate()
        .map(|(b, &n)| {
            block_of[n as usize] = b as u32;
            (b as u32, n)
        })
        .collect();
    pager.upload(gpu, &mut cache, &o.index, o.map.bytes(), &loads)?;
    let checked = loads.iter().filter(|&&(b, _)| cache.checks(b)).count();
    let pt = pagetable::build(geo, |n| {
        let node = &geo.nodes[n as usize];
        if node.level > 0 {
            NodeState::Above
        } else if block_of[n as usize] == u32::MAX {
            NodeState::Leaf { block: None }
        } else {
            NodeState::Leaf {
                block: Some(pagetable::block_coords(grid, block_of[n as usize])),
            }
        }
    })
    .map_err(|e| CudaError::Misuse(e.to_string()))?;
    let volume = VolumeTexture::from_volt(gpu, &o.index, o.map.bytes())?;
    let dims_f = geo.dims.map(|d| d as f64);
    let cam = fit_view(
        [0.0; 3],
        dims_f,
        30.0,
        f64::from(width) / f64::from(height),
        35.0,
        30.0,
    );
    let rays = RayGen::new(&cam, width, height, [0.0; 3], [1.0; 3]);
    let mut renderer = Renderer::new(gpu)?;
    let missing = super::render::has_missing_voxels(&o.index);
    renderer.missing_voxels = missing;
    let mut out = Vec::new();
    for et in [true, false] {
        let mut p = RenderParams::new(width, height, o.tf.lut(1024), o.tf.range());
        p.step = step;
        if !et {
            p.early_termination = None;
        }
        let default_kernel = renderer.kernel;
        // The renderer's current settings: its image, then its kernel time after a warm-up.
        let timed = |renderer: &mut Renderer| -> Result<(crate::image::Image, Summary), CudaError> {
            let (img, _) = renderer.render(gpu, &p, &pt, &o.dg, &cache, &rays)?;
            renderer.time_kernel(gpu, &p, &cache, opts.warmup)?;
            let t = renderer.time_kernel(gpu, &p, &cache, opts.repeats)?;
            Ok((img, Summary::of(&t)))
        };
        let (reference, _) = renderer.render(gpu, &p, &pt, &o.dg, &cache, &rays)?;
        let mut kernels = Vec::new();
        let mut kernels_differing = Vec::new();
        let mut segment_fallback_rays = 0;
        for k in RenderKernel::ALL {
            renderer.kernel = k;
            let (img, t) = timed(&mut renderer)?;
            if img != reference {
                kernels_differing.push(k.name().to_string());
            }
            if let Some(n) = renderer.fallback_rays(gpu)? {
                segment_fallback_rays = n;
            }
            kernels.push((k.name().to_string(), t));
        }
        let default_block = renderer.block;
        let mut blocks = Vec::new();
        for shape in BLOCK_SHAPES {
            renderer.block = shape;
            let mut t = Vec::new();
            for k in [
                default_kernel,
                RenderKernel::Compiler,
                RenderKernel::SplitRegs96,
            ] {
                renderer.kernel = k;
                t.push(timed(&mut renderer)?.1);
            }
            renderer.render_incore(gpu, &p, &o.dg, &volume, &rays)?;
            renderer.time_incore(gpu, &p, &volume, opts.warmup)?;
            let incore = Summary::of(&renderer.time_incore(gpu, &p, &volume, opts.repeats)?);
            blocks.push(BlockTiming {
                block: format!("{}x{}", shape.0, shape.1),
                default_ms: t[0],
                nested_ms: t[1],
                split_ms: t[2],
                incore_ms: incore,
            });
        }
        renderer.block = default_block;
        renderer.kernel = default_kernel;
        renderer.missing_voxels = false;
        renderer.render(gpu, &p, &pt, &o.dg, &cache, &rays)?;
        let no_check = renderer.time_kernel(gpu, &p, &cache, opts.repeats)?;
        renderer.missing_voxels = missing;
        let resume = renderer.resume_lookups;
        renderer.resume_lookups = false;
        let mut no_resume = Vec::new();
        for k in [default_kernel, RenderKernel::SplitRegs96] {
            renderer.kernel = k;
            let (img, t) = timed(&mut renderer)?;
            if img != reference {
                kernels_differing.push(format!("{} without resume", k.name()));
            }
            no_resume.push(t);
        }
        renderer.resume_lookups = resume;
        renderer.kernel = default_kernel;
        let (paged_img, paged_stats) = renderer.render(gpu, &p, &pt, &o.dg, &cache, &rays)?;
        renderer.time_kernel(gpu, &p, &cache, opts.warmup)?;
        let paged = renderer.time_kernel(gpu, &p, &cache, opts.repeats)?;
        let (incore_img, incore_stats) = renderer.render_incore(gpu, &p, &o.dg, &volume, &rays)?;
        renderer.time_incore(gpu, &p, &volume, opts.warmup)?;
        let incore = renderer.time_incore(gpu, &p, &volume, opts.repeats)?;
        let (ps, is) = (Summary::of(&paged), Summary::of(&incore));
        out.push(IncoreBench {
            dims: geo.dims,
            brick: geo.brick,
            image: (width, height),
            step,
            early_termination: et,
            resident_bricks: data.len() as u64,
            paged_ms: ps,
            incore_ms: is,
            paged_samples: paged_stats.samples,
            incore_samples: incore_stats.samples,
            paged_gsamples_per_s: paged_stats.samples as f64 / (ps.median * 1e-3) / 1e9,
            incore_gsamples_per_s: incore_stats.samples as f64 / (is.median * 1e-3) / 1e9,
            slowdown: ps.median / is.median,
            psnr_db: super::selftest::psnr(&incore_img, &paged_img),
            max_abs: incore_img.max_abs_diff(&paged_img),
            kernels,
            kernels_differing,
            segment_fallback_rays,
            blocks,
            missing_check: missing,
            checked_bricks: (if missing { checked } else { 0 }, loads.len()),
            paged_no_check_ms: Summary::of(&no_check),
            paged_no_resume_ms: no_resume[0],
            split_no_resume_ms: no_resume[1],
        });
    }
    Ok(out)
}

/// One frame of [`bench_frames`]. Host times are wall clock, device times CUDA events.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct FrameTiming {
    /// Frame index.
    pub frame: usize,
    /// `Cut::update`, host ms.
    pub cut_ms: f64,
    /// Page-table build, host ms.
    pub table_ms: f64,
    /// Decoding into the staging ring, host ms (part of paging).
    pub fill_ms: f64,
    /// From the first upload to the last paging kernel done, device ms.
    pub paging_ms: f64,
    /// Page table + frame constants upload, device ms.
    pub upload_ms: f64,
    /// Render kernel, device ms.
    pub render_ms: f64,
    /// Whole frame, host wall clock ms (cut update to image on the host).
    pub total_ms: f64,
    /// Bricks uploaded.
    pub uploads: usize,
    /// Blocks freed.
    pub frees: usize,
    /// Resident bricks after the update.
    pub resident: usize,
    /// Page-table entries.
    pub table_entries: usize,
    /// Samples taken.
    pub samples: u64,
}

/// Result of [`bench_frames`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FrameBench {
    /// Volume extent.
    pub dims: [u64; 3],
    /// Brick edge.
    pub brick: u32,
    /// Cache blocks.
    pub cache_blocks: u32,
    /// Uploads allowed per frame.
    pub uploads_per_frame: usize,
    /// Image size.
    pub image: (u32, u32),
    /// Every frame.
    pub frames: Vec<FrameTiming>,
    /// Medians over the frames after the first (which fills the cache).
    pub cut_ms: Summary,
    /// Page-table build.
    pub table_ms: Summary,
    /// Paging (device).
    pub paging_ms: Summary,
    /// Rendering (device).
    pub render_ms: Summary,
    /// Whole frame (host).
    pub total_ms: Summary,
    /// Samples per second of the render kernel (all frames' samples over their render time),
    /// 10⁹/s.
    pub gsamples_per_s: f64,
}

/// A camera orbit of `frames` frames around `volt` through the whole loop: cut update
/// (converged, at most `uploads` uploads per frame, `cache_mib` of cache), frees and uploads
/// through the pager, page-table build and render.
pub fn bench_frames(
    gpu: &Gpu,
    volt: &Path,
    cache_mib: usize,
    uploads: usize,
    frames: usize,
    width: u32,
    height: u32,
) -> Result<FrameBench, CudaError> {
    let o = open(volt)?;
    let geo = &o.index.geometry;
    let mut cache = BrickCache::with_budget(gpu, geo.brick, cache_mib << 20)?;
    let mut pool = cache.pool();
    let mut pager = Pager::with_defaults(gpu, geo.brick)?;
    let inputs = NodeInputs::from_entries(geo, &o.index.bricks);
    let tf = o.tf.clone();
    let tree = CutTree::new(geo, &inputs, |lo, hi| tf.max_opacity_in(lo, hi));
    let mut cut = Cut::new(Arc::new(tree), pool.capacity() as usize);
    let mut block_of = vec![u32::MAX; geo.nodes.len()];
    let mut renderer = Renderer::new(gpu)?;
    let p = RenderParams::new(width, height, o.tf.lut(1024), o.tf.range());
    let dims_f = geo.dims.map(|d| d as f64);
    let aspect = f64::from(width) / f64::from(height);
    let mut out = Vec::with_capacity(frames);
    for f in 0..frames {
        let az = 360.0 * f as f64 / frames.max(1) as f64;
        let cam = fit_view([0.0; 3], dims_f, 30.0, aspect, az, 30.0);
        let view = View::perspective(
            cam.position,
            cam.look_at,
            cam.up,
            cam.fov_y_deg,
            width,
            height,
        );
        let rays = RayGen::new(&cam, width, height, [0.0; 3], [1.0; 3]);
        let t_frame = Instant::now();
        let t = Instant::now();
        let update = cut.update(&view, &FrameParams::converged(uploads));
        let cut_ms = t.elapsed().as_secs_f64() * 1e3;
        for &n in &update.frees {
            let b = std::mem::replace(&mut block_of[n as usize], u32::MAX);
            if b != u32::MAX {
                pool.free(b);
                cache.evict(b);
            }
        }
        let mut loads = Vec::with_capacity(update.uploads.len());
        for &n in &update.uploads {
            let b = pool.alloc().ok_or_else(|| {
                CudaError::Misuse(format!(
                    "the cut asked for more than the {} blocks it was given",
                    pool.capacity()
                ))
            })?;
            block_of[n as usize] = b;
            loads.push((b, n));
        }
        let a = gpu.timer()?;
        let ps = pager.upload(gpu, &mut cache, &o.index, o.map.bytes(), &loads)?;
        let b = gpu.timer()?;
        let t = Instant::now();
        let pt = pagetable::build(geo, |n| match cut.state(n) {
            CutState::AboveCut => NodeState::Above,
            CutState::InCut => {
                let blk = block_of[n as usize];
                NodeState::Leaf {
                    block: (cut.is_resident(n) && blk != u32::MAX)
                        .then(|| pagetable::block_coords(cache.grid(), blk)),
                }
            }
            CutState::BelowCut => NodeState::Below,
        })
        .map_err(|e| CudaError::Misuse(e.to_string()))?;
        let table_ms = t.elapsed().as_secs_f64() * 1e3;
        let (_img, stats, timing) = renderer.render_timed(gpu, &p, &pt, &o.dg, &cache, &rays)?;
        let paging_ms = super::elapsed_ms(&a, &b)?;
        out.push(FrameTiming {
            frame: f,
            cut_ms,
            table_ms,
            fill_ms: ps.fill_s * 1e3,
            paging_ms,
            upload_ms: timing.upload_ms,
            render_ms: timing.kernel_ms,
            total_ms: t_frame.elapsed().as_secs_f64() * 1e3,
            uploads: loads.len(),
            frees: update.frees.len(),
            resident: cut.resident_count(),
            table_entries: pt.len(),
            samples: stats.samples,
        });
    }
    let steady: Vec<&FrameTiming> = out.iter().skip(1).collect();
    let pick =
        |f: fn(&FrameTiming) -> f64| Summary::of(&steady.iter().map(|t| f(t)).collect::<Vec<_>>());
    let samples: u64 = out.iter().map(|t| t.samples).sum();
    let render_s: f64 = out.iter().map(|t| t.render_ms).sum::<f64>() * 1e-3;
    Ok(FrameBench {
        dims: geo.dims,
        brick: geo.brick,
        cache_blocks: cache.capacity(),
        uploads_per_frame: uploads,
        image: (width, height),
        cut_ms: pick(|t| t.cut_ms),
        table_ms: pick(|t| t.table_ms),
        paging_ms: pick(|t| t.paging_ms),
        render_ms: pick(|t| t.render_ms),
        total_ms: pick(|t| t.total_ms),
        gsamples_per_s: if render_s > 0.0 {
            samples as f64 / render_s / 1e9
        } else {
            0.0
        },
        frames: out,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_median() {
        let s = Summary::of(&[3.0, 1.0, 2.0]);
        assert_eq!((s.median, s.min, s.max, s.n), (2.0, 1.0, 3.0, 3));
        assert_eq!(Summary::of(&[4.0, 1.0, 2.0, 3.0]).median, 2.5);
        assert_eq!(Summary::of(&[]).n, 0);
    }
}
