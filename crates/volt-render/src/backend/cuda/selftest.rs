//! The GPU self-test: renders reference scenes on both backends and compares them, checks the
//! analytic slab on the GPU, and probes the traversal and the texture unit directly.
//!
//! Run it on a machine with a GPU ([`selftest`]; the `volt-render selftest` subcommand). It
//! writes the `.volt` files it needs into a scratch folder, so it needs nothing but the
//! binary. Every check is recorded in the [`SelftestReport`]; a check that fails does not stop
//! the others (a lost device does, since nothing after it can run).
//!
//! # Checks
//! - `traversal/*`: `find_leaf` on the GPU equals [`crate::pagetable::find_leaf`] exactly,
//!   for random points and points on brick faces, on a random mixed-level cut.
//! - `texture/filter`: hardware trilinear filtering of the brick cache against the CPU's
//!   interpolation of the same voxels (8-bit filter weights: error within ~3·2⁻⁹ of the
//!   local voxel differences); `texture/nan`: a NaN corner makes the sample missing in the
//!   renderer as on the CPU, at zero and tiny weights too (the texture unit alone drops a
//!   corner of zero 8-bit weight; `volt_sample` in kernels/render.cu checks for it).
//! - `parity/*`: CPU ([`crate::backend::cpu::render`]) and GPU images of one page table,
//!   one brick set and one [`RayGen`]: PSNR ≥ [`PARITY_PSNR_DB`] and max |Δ| ≤
//!   [`PARITY_MAX_ABS`], over premultiplied RGBA.
//! - `slab/*`: a homogeneous slab, transparent background, early termination off: every
//!   pixel's alpha within [`SLAB_TOLERANCE`] of `1 − e^(−σL)` with `L` the ray's length in
//!   the volume, for several steps, brick sizes and levels.

use std::path::{Path, PathBuf};
use std::time::Instant;

use volt_format::page_table::DeviceGeometry;
use volt_format::{BrickKind, DType, Geometry, MappedFile, VoltIndex};

use super::{BrickCache, CudaError, Gpu, Pager, RayGen, Renderer};
use crate::backend::{clip_ray, cpu, RenderParams, Shading};
use crate::camera::{fit_view, Camera};
use crate::image::Image;
use crate::pagetable::{self, find_leaf, BlockPool, NodeState};
use crate::store::{write_analytic_volume, BrickStore};
use crate::transfer::{builtin, OpacityPoint, TransferFunction};

/// Smallest PSNR (dB) of a GPU image against the CPU's.
pub const PARITY_PSNR_DB: f64 = 45.0;
/// Largest absolute difference of any value between the two images.
pub const PARITY_MAX_ABS: f32 = 3.0 / 255.0;
/// Largest deviation of a slab pixel's opacity from `1 − e^(−σL)`.
pub const SLAB_TOLERANCE: f64 = 1e-4;

/// What the self-test does and where it writes.
#[derive(Clone, Debug)]
pub struct SelftestOptions {
    /// Device ordinal (after `CUDA_VISIBLE_DEVICES`).
    pub ordinal: usize,
    /// Where to write `<check>-cpu.png`, `-gpu.png` and `-difference.png` (difference ×10)
    /// of parity checks: all of them when `write_all`, else only failures. `None`: nowhere.
    pub out_dir: Option<PathBuf>,
    /// Write the images of passing checks too.
    pub write_all: bool,
    /// Scratch folder for the test volumes (default: a new folder in the system temp dir,
    /// removed afterwards).
    pub work_dir: Option<PathBuf>,
    /// Image size of the parity renders.
    pub width: u32,
    /// Image height of the parity renders.
    pub height: u32,
}

impl Default for SelftestOptions {
    fn default() -> Self {
        SelftestOptions {
            ordinal: 0,
            out_dir: None,
            write_all: false,
            work_dir: None,
            width: 256,
            height: 192,
        }
    }
}

/// One check's outcome.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Check {
    /// `group/name`.
    pub name: String,
    /// Whether it met its criterion.
    pub passed: bool,
    /// Numbers behind the verdict, human-readable.
    pub detail: String,
    /// PSNR of the GPU image against the CPU's (parity checks; `None` if identical).
    pub psnr_db: Option<f64>,
    /// Largest absolute difference (parity: image values; slab: opacity).
    pub max_abs: Option<f64>,
    /// CPU render time, ms (host wall clock).
    pub cpu_ms: Option<f64>,
    /// GPU render kernel time, ms (CUDA events).
    pub gpu_ms: Option<f64>,
}

/// Everything [`selftest`] found.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SelftestReport {
    /// The device, one line.
    pub device: String,
    /// Kernel start-up (compile or cache) seconds.
    pub startup_s: f64,
    /// Kernel resources: (name, registers, local bytes, shared bytes).
    pub kernels: Vec<(String, i32, i32, i32)>,
    /// The checks, in the order run.
    pub checks: Vec<Check>,
}

impl SelftestReport {
    /// Whether every check passed (and there was at least one).
    pub fn passed(&self) -> bool {
        !self.checks.is_empty() && self.checks.iter().all(|c| c.passed)
    }

    /// A table, one check per line, and a verdict.
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "device: {}\nkernels ready in {:.2} s\n",
            self.device, self.startup_s
        );
        for (n, r, l, sh) in &self.kernels {
            s += &format!("  {n}: {r} registers, {l} B local, {sh} B shared\n");
        }
        for c in &self.checks {
            s += &format!(
                "{} {:<32} {}\n",
                if c.passed { "PASS" } else { "FAIL" },
                c.name,
                c.detail
            );
        }
        let failed = self.checks.iter().filter(|c| !c.passed).count();
        s += &format!(
            "{}: {} checks, {} failed\n",
            if self.passed() { "PASSED" } else { "FAILED" },
            self.checks.len(),
            failed
        );
        s
    }
}

/// PSNR in dB of `b` against `a` over all values, peak 1 (`None` when identical); `None` too
/// for images of different sizes, which [`Image::max_abs_diff`] reports as infinite.
pub fn psnr(a: &Image, b: &Image) -> Option<f64> {
    if a.rgba.len() != b.rgba.len() || a.rgba.is_empty() {
        return None;
    }
    let mse = a
        .rgba
        .iter()
        .zip(&b.rgba)
        .map(|(x, y)| {
            let d = f64::from(*x) - f64::from(*y);
            d * d
        })
        .sum::<f64>()
        / a.rgba.len() as f64;
    if mse.is_nan() {
        return Some(f64::NEG_INFINITY);
    }
    (mse > 0.0).then(|| 10.0 * (1.0 / mse).log10())
}

/// A deterministic generator, so that failures reproduce.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A test volume with every node loaded into a CPU store, block `i` holding node `i`, and
/// (on the GPU) the same blocks of a brick cache.
pub(crate) struct Volume {
    _map: MappedFile,
    pub(crate) index: VoltIndex,
    pub(crate) dg: DeviceGeometry,
    pub(crate) store: BrickStore,
    pub(crate) pool_grid: [u32; 3],
    cache: Option<BrickCache>,
}

impl Volume {
    /// Writes a volume whose level-ℓ voxel holds `f` at the voxel's centre in level-0
    /// coordinates and loads every node into a CPU store of a grid within `max_grid`.
    pub(crate) fn create(
        dir: &Path,
        name: &str,
        dims: [u64; 3],
        brick: u32,
        f: impl Fn([f64; 3]) -> f64 + Sync,
        max_grid: [u32; 3],
    ) -> Result<Volume, CudaError> {
        let path = dir.join(format!("{name}.volt"));
        let geo = Geometry::new(dims, brick, 2).map_err(misuse)?;
        let scales: Vec<[u32; 3]> = geo.levels.iter().map(|l| l.scale_log2).collect();
        write_analytic_volume(&path, dims, brick, DType::F32, |level, i| {
            let s = scales[level];
            f([0, 1, 2].map(|a| (i[a] as f64 + 0.5) * (1u64 << s[a]) as f64))
        })
        .map_err(misuse)?;
        let map = MappedFile::open(&path).map_err(misuse)?;
        let index = VoltIndex::parse(map.bytes()).map_err(misuse)?;
        let geo = &index.geometry;
        let n = geo.nodes.len() as u32;
        let grid = BlockPool::grid_for(n, max_grid)
            .ok_or_else(|| CudaError::Limit(format!("{n} blocks of {brick}³ do not fit")))?;
        let mut store = BrickStore::new(brick, grid).map_err(misuse)?;
        let loads: Vec<(u32, u32)> = (0..n).map(|i| (i, i)).collect();
        store.stage(&index, map.bytes(), &loads).map_err(misuse)?;
        let dg = DeviceGeometry::new(geo).map_err(misuse)?;
        Ok(Volume {
            _map: map,
            index,
            dg,
            store,
            pool_grid: grid,
            cache: None,
        })
    }

    /// Uploads every block of the store into a GPU cache of the same grid.
    fn upload(&mut self, gpu: &Gpu, pager: &mut Option<Pager>) -> Result<(), CudaError> {
        let brick = self.dg.brick;
        let mut cache = BrickCache::new(gpu, brick, self.pool_grid)?;
        if pager.as_ref().map(Pager::brick) != Some(brick) {
            *pager = Some(Pager::with_defaults(gpu, brick)?);
        }
        let blocks: Vec<u32> = (0..self.index.geometry.nodes.len() as u32).collect();
        pager
            .as_mut()
            .expect("just made")
            .upload_store(gpu, &mut cache, &self.store, &blocks)?;
        self.cache = Some(cache);
        Ok(())
    }

    fn cache(&self) -> Result<&BrickCache, CudaError> {
        self.cache
            .as_ref()
            .ok_or_else(|| CudaError::Misuse("volume not uploaded".into()))
    }

    /// The page table of `t`.
    pub(crate) fn table(&self, t: Table) -> Result<Vec<u32>, CudaError> {
        match t {
            Table::Uniform(l) => self.uniform_table(l),
            Table::Random(seed, p) => self.random_table(seed, p),
        }
    }

    pub(crate) fn geo(&self) -> &Geometry {
        &self.index.geometry
    }

    /// Block coordinates of node `n` (block index = node index).
    pub(crate) fn block(&self, n: u32) -> [u32; 3] {
        pagetable::block_coords(self.pool_grid, n)
    }

    /// The leaf state of `node`: empty bricks become empty leaves.
    fn leaf(&self, node: u32) -> NodeState {
        if self.index.bricks[node as usize].kind == BrickKind::Empty {
            NodeState::Leaf { block: None }
        } else {
            NodeState::Leaf {
                block: Some(self.block(node)),
            }
        }
    }

    pub(crate) fn uniform_table(&self, level: usize) -> Result<Vec<u32>, CudaError> {
        let geo = self.geo();
        let level = level.min(geo.depth() as usize);
        pagetable::build(geo, |n| {
            let l = geo.nodes[n as usize].level as usize;
            if l > level {
                NodeState::Above
            } else {
                self.leaf(n)
            }
        })
        .map_err(|e| CudaError::Misuse(e.to_string()))
    }

    pub(crate) fn random_table(&self, seed: u64, p_split: f64) -> Result<Vec<u32>, CudaError> {
        let geo = self.geo();
        let mut rng = Rng(seed | 1);
        // Decide top-down (breadth-first order visits parents first) which nodes split.
        let mut split = vec![false; geo.nodes.len()];
        let mut on = vec![false; geo.nodes.len()];
        on[0] = true;
        for i in 0..geo.nodes.len() {
            if on[i] && !geo.nodes[i].is_leaf() && rng.unit() < p_split {
                split[i] = true;
                for c in geo.children(i as u32) {
                    on[c as usize] = true;
                }
            }
        }
        pagetable::build(geo, |n| {
            if split[n as usize] {
                NodeState::Above
            } else {
                self.leaf(n)
            }
        })
        .map_err(|e| CudaError::Misuse(e.to_string()))
    }
}

fn misuse(e: impl std::fmt::Display) -> CudaError {
    CudaError::Misuse(e.to_string())
}

/// The transfer function of the parity scenes: viridis over `[0, 1]`, opacity rising to 0.5.
pub(crate) fn parity_lut() -> Vec<[f32; 4]> {
    let opacity = vec![
        OpacityPoint { x: 0.0, alpha: 0.0 },
        OpacityPoint {
            x: 0.35,
            alpha: 0.01,
        },
        OpacityPoint {
            x: 0.6,
            alpha: 0.15,
        },
        OpacityPoint { x: 1.0, alpha: 0.5 },
    ];
    let tf = TransferFunction::from_colormap(
        &builtin("viridis").expect("built in"),
        (0.0, 1.0),
        Some(opacity),
    )
    .expect("valid transfer function");
    tf.lut(256)
}

fn diff_image(a: &Image, b: &Image) -> Image {
    let mut d = Image::new(a.width, a.height);
    for (i, px) in d.rgba.chunks_exact_mut(4).enumerate() {
        let da = (a.rgba[4 * i + 3] - b.rgba[4 * i + 3]).abs();
        for (c, v) in px.iter_mut().take(3).enumerate() {
            let m = (a.rgba[4 * i + c] - b.rgba[4 * i + c]).abs().max(da);
            *v = (10.0 * m).min(1.0);
        }
        px[3] = 1.0;
    }
    d
}

struct Ctx<'a> {
    gpu: &'a Gpu,
    renderer: Renderer,
    opts: &'a SelftestOptions,
    checks: Vec<Check>,
}

impl Ctx<'_> {
    /// Renders `pt` of `vol` on both backends and records the comparison.
    fn parity(
        &mut self,
        name: &str,
        vol: &Volume,
        pt: &[u32],
        params: &RenderParams,
        rays: &RayGen,
    ) -> Result<(), CudaError> {
        let t = Instant::now();
        let (cpu_img, cpu_stats) =
            cpu::render(params, pt, &vol.dg, &vol.store, |x, y| rays.voxel_ray(x, y))?;
        let cpu_ms = t.elapsed().as_secs_f64() * 1e3;
        let (gpu_img, gpu_stats, timing) =
            self.renderer
                .render_timed(self.gpu, params, pt, &vol.dg, vol.cache()?, rays)?;
        let p = psnr(&cpu_img, &gpu_img);
        let m = cpu_img.max_abs_diff(&gpu_img);
        let passed = p.is_none_or(|p| p >= PARITY_PSNR_DB) && m <= PARITY_MAX_ABS;
        let detail = format!(
            "PSNR {} dB, max |Δ| {:.5} ({:.2}/255); CPU (cell skipping) / GPU: samples {} / {}, missing {} / {}, leaves {} / {}, retries {} / {}",
            p.map_or("∞".to_string(), |p| format!("{p:.1}")),
            m,
            m * 255.0,
            cpu_stats.samples,
            gpu_stats.samples,
            cpu_stats.missing_samples,
            gpu_stats.missing_samples,
            cpu_stats.data_leaves,
            gpu_stats.data_leaves,
            cpu_stats.lookup_retries,
            gpu_stats.lookup_retries,
        );
        if let Some(dir) = &self.opts.out_dir {
            if !passed || self.opts.write_all {
                let stem = name.replace('/', "-");
                let _ = std::fs::create_dir_all(dir);
                let _ = cpu_img.write_png(&dir.join(format!("{stem}-cpu.png")));
                let _ = gpu_img.write_png(&dir.join(format!("{stem}-gpu.png")));
                let _ = diff_image(&cpu_img, &gpu_img)
                    .write_png(&dir.join(format!("{stem}-difference.png")));
            }
        }
        self.checks.push(Check {
            name: name.into(),
            passed,
            detail,
            psnr_db: p,
            max_abs: Some(f64::from(m)),
            cpu_ms: Some(cpu_ms),
            gpu_ms: Some(timing.kernel_ms),
        });
        Ok(())
    }

    /// Runs `f`, recording an error as a failed check; stops on a lost device.
    fn run(
        &mut self,
        name: &str,
        f: impl FnOnce(&mut Self) -> Result<(), CudaError>,
    ) -> Result<(), CudaError> {
        match f(self) {
            Ok(()) => Ok(()),
            Err(e @ CudaError::DeviceLost { .. }) => {
                self.checks.push(Check {
                    name: name.into(),
                    passed: false,
                    detail: e.to_string(),
                    psnr_db: None,
                    max_abs: None,
                    cpu_ms: None,
                    gpu_ms: None,
                });
                Err(e)
            }
            Err(e) => {
                self.checks.push(Check {
                    name: name.into(),
                    passed: false,
                    detail: format!("error: {e}"),
                    psnr_db: None,
                    max_abs: None,
                    cpu_ms: None,
                    gpu_ms: None,
                });
                Ok(())
            }
        }
    }

    fn simple(&mut self, name: &str, passed: bool, detail: String, max_abs: Option<f64>) {
        self.checks.push(Check {
            name: name.into(),
            passed,
            detail,
            psnr_db: None,
            max_abs,
            cpu_ms: None,
            gpu_ms: None,
        });
    }
}

/// The smooth test field: values in about `[0.05, 0.95]`, with a NaN "island" (missing
/// data: land under the sea, say) through the lower part of the volume.
pub(crate) fn smooth_field(dims: [u64; 3]) -> impl Fn([f64; 3]) -> f64 + Sync {
    let d = dims.map(|v| v as f64);
    move |p: [f64; 3]| {
        let (cx, cy) = (0.5 * d[0], 0.45 * d[1]);
        let r2 = (p[0] - cx).powi(2) + (p[1] - cy).powi(2);
        if r2 < (0.18 * d[0]).powi(2) && p[2] < 0.35 * d[2] {
            return f64::NAN;
        }
        0.5 + 0.25 * (p[0] / 9.0).sin() * (p[1] / 7.0).cos()
            + 0.2 * (p[2] / d[2] - 0.5)
            + 0.05 * ((p[0] + p[2]) / 5.0).sin()
    }
}

/// Runs every check on device `opts.ordinal`. Returns `Err` only when the device cannot be
/// used at all (no driver, no device, no NVRTC, compile failure) or was lost; every other
/// failure is a failed [`Check`] of the report.
pub fn selftest(opts: &SelftestOptions) -> Result<SelftestReport, CudaError> {
    let gpu = Gpu::open(opts.ordinal)?;
    let (work, remove) = match &opts.work_dir {
        Some(d) => (d.clone(), false),
        None => (
            std::env::temp_dir().join(format!("volt-selftest-{}", std::process::id())),
            true,
        ),
    };
    std::fs::create_dir_all(&work).map_err(misuse)?;
    let mut ctx = Ctx {
        gpu: &gpu,
        renderer: Renderer::new(&gpu)?,
        opts,
        checks: Vec::new(),
    };
    let result = run_checks(&mut ctx, &work);
    if remove {
        let _ = std::fs::remove_dir_all(&work);
    }
    let report = SelftestReport {
        device: gpu.info().summary(),
        startup_s: gpu.startup().compile_s,
        kernels: gpu.kernel_resources(),
        checks: ctx.checks,
    };
    match result {
        Ok(()) | Err(CudaError::DeviceLost { .. }) => Ok(report),
        Err(e) => Err(e),
    }
}

fn run_checks(ctx: &mut Ctx<'_>, work: &Path) -> Result<(), CudaError> {
    let gpu = ctx.gpu;
    let (w, h) = (ctx.opts.width, ctx.opts.height);
    let mut pager = None;

    // ---- the smooth volume: 8×7×6 bricks of 16³, four levels -------------------------------
    let max = gpu.info().max_block_grid(16);
    let mut vol = Volume::create(
        work,
        "smooth",
        SMOOTH_DIMS,
        16,
        smooth_field(SMOOTH_DIMS),
        max,
    )?;
    vol.upload(gpu, &mut pager)?;
    let dims = SMOOTH_DIMS;

    // Traversal: identical leaves for random points and points on brick faces.
    ctx.run("traversal/random-cut", |c| {
        let pt = vol.random_table(0x5eed, 0.7)?;
        c.renderer.set_page_table(gpu, &pt, vol.cache()?)?;
        let mut rng = Rng(42);
        let core = vol.dg.core as f64;
        let mut pts: Vec<[f32; 3]> = (0..20000)
            .map(|_| [0, 1, 2].map(|a| (rng.unit() * dims[a] as f64) as f32))
            .collect();
        for _ in 0..5000 {
            // On a face of a level-0 or coarser brick, and just below it.
            let a = (rng.next() % 3) as usize;
            let mut p = [0, 1, 2].map(|k| (rng.unit() * dims[k] as f64) as f32);
            let k = (rng.next() % 8) as f64 * core * (1u64 << (rng.next() % 3)) as f64;
            p[a] = (k as f32).min(dims[a] as f32);
            pts.push(p);
            p[a] = f32::from_bits(p[a].to_bits().saturating_sub(1));
            pts.push(p);
        }
        let got = c.renderer.find_leaves(gpu, &vol.dg, &pts)?;
        let mismatches: Vec<String> = pts
            .iter()
            .zip(&got)
            .filter(|(p, g)| find_leaf(&pt, &vol.dg, **p) != **g)
            .take(3)
            .map(|(p, g)| format!("{p:?}: GPU {g:?} CPU {:?}", find_leaf(&pt, &vol.dg, *p)))
            .collect();
        let n_bad = pts
            .iter()
            .zip(&got)
            .filter(|(p, g)| find_leaf(&pt, &vol.dg, **p) != **g)
            .count();
        c.simple(
            "traversal/random-cut",
            n_bad == 0,
            format!(
                "{} of {} points differ{}",
                n_bad,
                pts.len(),
                if mismatches.is_empty() {
                    String::new()
                } else {
                    format!(": {}", mismatches.join("; "))
                }
            ),
            None,
        );
        Ok(())
    })?;

    // Texture unit: filtering error and NaN propagation at zero weight.
    ctx.run("texture/filter", |c| {
        let b = vol.dg.brick as usize;
        let mut rng = Rng(7);
        let mut coords = Vec::new();
        let mut want = Vec::new();
        let mut bound = Vec::new();
        let n = vol.geo().nodes.len() as u32;
        for _ in 0..20000 {
            let node = (rng.next() % n as u64) as u32;
            let Some(vox) = vol.store.block(node) else {
                continue;
            };
            let blk = vol.block(node);
            // Stored-voxel coordinate u (voxel j's centre at j), inside the brick.
            let u = [0, 1, 2].map(|_| 1.0 + rng.unit() * (b as f64 - 3.0));
            let (v, spread) = trilinear_ref(vox, b, u);
            if v.is_nan() {
                continue;
            }
            coords.push([0, 1, 2].map(|a| (blk[a] as f64 * b as f64 + u[a] + 0.5) as f32));
            want.push(v);
            bound.push(spread);
        }
        let got: Vec<f32> = super::render::probe_texture(gpu, vol.cache()?, &coords)?
            .into_iter()
            .map(|p| p[0])
            .collect();
        let mut worst = 0.0f64;
        let mut worst_ratio = 0.0f64;
        for ((g, w), s) in got.iter().zip(&want).zip(&bound) {
            let e = (f64::from(*g) - w).abs();
            worst = worst.max(e);
            // 8 fractional bits per weight: each of the 7 lerps errs by at most 2⁻⁹ of its
            // span; 4·2⁻⁸ of the cell's spread bounds all of them with room for coordinate
            // rounding.
            // The 2⁻¹⁶ of the value allows weights that sum to 1 only to float precision.
            let allowed = 4.0 * s / 256.0 + w.abs() * (1.0 / 65536.0) + 1e-6;
            worst_ratio = worst_ratio.max(e / allowed);
        }
        c.simple(
            "texture/filter",
            worst_ratio <= 1.0 && !got.is_empty(),
            format!(
                "{} probes, max |Δ| {worst:.2e}, worst error / (4·2⁻⁸·cell spread) = {worst_ratio:.2}",
                got.len()
            ),
            Some(worst),
        );
        // Missing corners: a valid voxel whose +x neighbour is NaN, probed at the valid
        // voxel's centre (the NaN's weight is 0) and 1/1000, 1/300, 1/100 and 1/2 of a voxel
        // towards it (tiny weights, which 8-bit weights may round to 0). The CPU's rule: any
        // NaN corner makes the sample missing. What the renderer samples (`volt_sample`) must
        // agree with it at every probe; what the texture unit alone gives is reported.
        const OFFSETS: [f64; 5] = [0.0, 1e-3, 1.0 / 300.0, 0.01, 0.5];
        let mut nan_coords = Vec::new();
        let mut cpu_nan = Vec::new();
        let mut sites = 0;
        'outer: for node in 0..n {
            let Some(vox) = vol.store.block(node) else {
                continue;
            };
            for z in 1..b - 1 {
                for y in 1..b - 1 {
                    for x in 1..b - 2 {
                        let i = x + b * (y + b * z);
                        if !vox[i].is_nan() && vox[i + 1].is_nan() {
                            let blk = vol.block(node);
                            for dx in OFFSETS {
                                let u = [x as f64 + dx, y as f64, z as f64];
                                nan_coords.push([0, 1, 2].map(|a| {
                                    (blk[a] as f64 * b as f64 + u[a] + 0.5) as f32
                                }));
                                cpu_nan.push(trilinear_ref(vox, b, u).0.is_nan());
                            }
                            sites += 1;
                            if sites >= 64 {
                                break 'outer;
                            }
                        }
                    }
                }
            }
        }
        let got = super::render::probe_texture(gpu, vol.cache()?, &nan_coords)?;
        let per_offset = |k: usize, which: usize| {
            got.iter()
                .skip(k)
                .step_by(OFFSETS.len())
                .filter(|p| p[which].is_nan())
                .count()
        };
        let unit: Vec<String> = (0..OFFSETS.len())
            .map(|k| format!("{}: {}", OFFSETS[k], per_offset(k, 0)))
            .collect();
        let agree = got
            .iter()
            .zip(&cpu_nan)
            .filter(|(g, c)| g[1].is_nan() == **c)
            .count();
        c.simple(
            "texture/nan",
            !got.is_empty() && agree == got.len(),
            format!(
                "{} probes at {sites} valid voxels beside a NaN: renderer agrees with the CPU \
                 at {agree}; CPU NaN {}; texture unit alone NaN per offset {{{}}} of {sites}",
                got.len(),
                cpu_nan.iter().filter(|&&c| c).count(),
                unit.join(", ")
            ),
            None,
        );
        Ok(())
    })?;

    for sc in smooth_scenes(dims, w, h) {
        ctx.run(&sc.name, |c| {
            let pt = vol.table(sc.table)?;
            c.parity(&sc.name, &vol, &pt, &sc.params, &sc.rays)
        })?;
    }
    drop(vol);

    // ---- a flat, ocean-like volume: z stops splitting after one level ----------------------
    let fdims = FLAT_DIMS;
    let mut flat = Volume::create(work, "flat", fdims, 16, smooth_field(fdims), max)?;
    flat.upload(gpu, &mut pager)?;
    for sc in flat_scenes(fdims, w, h) {
        ctx.run(&sc.name, |c| {
            let pt = flat.table(sc.table)?;
            c.parity(&sc.name, &flat, &pt, &sc.params, &sc.rays)
        })?;
    }
    drop(flat);

    // ---- homogeneous slabs -----------------------------------------------------------------
    for (brick, sdims) in [(16u32, [24u64, 20, 50]), (32, [40, 36, 70])] {
        let mut slab = Volume::create(
            work,
            &format!("slab{brick}"),
            sdims,
            brick,
            |_| 0.5,
            gpu.info().max_block_grid(brick),
        )?;
        slab.upload(gpu, &mut pager)?;
        let alpha0 = 0.05f32;
        let lut = vec![[0.8, 0.6, 0.2, alpha0]; 16];
        for level in 0..slab.geo().levels.len().min(3) {
            for step in [0.5, 0.37, 1.0, 2.3] {
                for oblique in [false, true] {
                    let name = format!(
                        "slab/B{brick}-level{level}-step{step}{}",
                        if oblique { "-oblique" } else { "" }
                    );
                    ctx.run(&name, |c| {
                        let pt = slab.uniform_table(level)?;
                        let (sw, sh) = (48u32, 40u32);
                        let mut p = RenderParams::new(sw, sh, lut.clone(), (0.0, 1.0));
                        p.step = step;
                        p.early_termination = None;
                        p.background = [0.0; 4];
                        let d = sdims.map(|v| v as f64);
                        let cam = if oblique {
                            Camera {
                                fov_y_deg: 20.0,
                                ..Camera::looking_at(
                                    [0.5 * d[0] + 7.0, 0.5 * d[1] - 5.0, -60.0],
                                    [0.5 * d[0], 0.5 * d[1], 0.5 * d[2]],
                                )
                            }
                        } else {
                            Camera {
                                orthographic: Some(0.9 * d[1]),
                                ..Camera::looking_at(
                                    [0.5 * d[0], 0.5 * d[1], -10.0],
                                    [0.5 * d[0], 0.5 * d[1], 0.5 * d[2]],
                                )
                            }
                        };
                        let rays = RayGen::new(&cam, sw, sh, [0.0; 3], [1.0; 3]);
                        let (img, stats) =
                            c.renderer.render(gpu, &p, &pt, &slab.dg, slab.cache()?, &rays)?;
                        let sigma = -(1.0 - f64::from(alpha0)).ln();
                        let mut worst = 0.0f64;
                        let mut hits = 0;
                        for y in 0..sh {
                            for x in 0..sw {
                                let (o, dir) = rays.voxel_ray(x, y);
                                let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
                                let dn = dir.map(|v| v / n);
                                let want = match clip_ray(o, dn, d) {
                                    Some((t0, t1)) => {
                                        hits += 1;
                                        1.0 - (-sigma * (t1 - t0)).exp()
                                    }
                                    None => 0.0,
                                };
                                let got = f64::from(img.pixel(x, y)[3]);
                                worst = worst.max((got - want).abs());
                            }
                        }
                        c.simple(
                            &name,
                            worst <= SLAB_TOLERANCE && hits > 0,
                            format!(
                                "max |α − (1 − e^(−σL))| = {worst:.2e} over {hits} rays ({} samples)",
                                stats.samples
                            ),
                            Some(worst),
                        );
                        Ok(())
                    })?;
                }
            }
        }
    }
    Ok(())
}

/// Extent of the smooth parity volume: 8×7×6 bricks of 16³, four levels.
pub(crate) const SMOOTH_DIMS: [u64; 3] = [96, 80, 64];
/// Extent of the flat parity volume: z stops splitting after one level.
pub(crate) const FLAT_DIMS: [u64; 3] = [200, 150, 12];

/// Which cut a scene renders.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Table {
    /// Every node of this level on the cut.
    Uniform(usize),
    /// A random cut: seed, split probability.
    Random(u64, f64),
}

/// One parity scene: a cut, render parameters, rays.
pub(crate) struct Scene {
    pub(crate) name: String,
    pub(crate) table: Table,
    pub(crate) params: RenderParams,
    pub(crate) rays: RayGen,
}

/// The parity scenes of the smooth volume (`dims` = [`SMOOTH_DIMS`]).
pub(crate) fn smooth_scenes(dims: [u64; 3], w: u32, h: u32) -> Vec<Scene> {
    let base = RenderParams::new(w, h, parity_lut(), (0.0, 1.0));
    let bbox = ([0.0; 3], dims.map(|d| d as f64));
    let aspect = f64::from(w) / f64::from(h);
    let persp = |az: f64, el: f64| {
        let cam = fit_view(bbox.0, bbox.1, 35.0, aspect, az, el);
        RayGen::new(&cam, w, h, [0.0; 3], [1.0; 3])
    };
    let scene = |name: &str, table, params: RenderParams, rays| Scene {
        name: format!("parity/{name}"),
        table,
        params,
        rays,
    };
    let mut v = vec![scene(
        "level0-perspective",
        Table::Uniform(0),
        base.clone(),
        persp(35.0, 25.0),
    )];
    let mut p = base.clone();
    p.shading = Some(Shading::default());
    v.push(scene(
        "level0-shaded",
        Table::Uniform(0),
        p,
        persp(120.0, 40.0),
    ));
    let mut p = base.clone();
    p.missing_color = [1.0, 0.1, 0.1, 0.3];
    p.background = [0.1, 0.2, 0.3, 1.0];
    p.step = 0.37;
    let cam = Camera {
        orthographic: Some(1.1 * dims[0] as f64),
        ..fit_view(bbox.0, bbox.1, 35.0, aspect, 200.0, -20.0)
    };
    v.push(scene(
        "level1-ortho-missing",
        Table::Uniform(1),
        p,
        RayGen::new(&cam, w, h, [0.0; 3], [1.0; 3]),
    ));
    let mut p = base.clone();
    p.early_termination = None;
    p.unit_length = 2.0;
    v.push(scene(
        "mixed-cut-no-et",
        Table::Random(0xc0ffee, 0.6),
        p,
        persp(300.0, 10.0),
    ));
    let mut p = base.clone();
    p.shading = Some(Shading {
        spacing: [1.0, 1.0, 2.5],
        ..Shading::default()
    });
    v.push(scene(
        "mixed-cut-shaded",
        Table::Random(0xbeef, 0.8),
        p,
        persp(80.0, 60.0),
    ));
    let cam = Camera {
        fov_y_deg: 80.0,
        ..Camera::looking_at([30.0, 20.0, 40.0], [90.0, 70.0, 10.0])
    };
    v.push(scene(
        "eye-inside",
        Table::Uniform(0),
        base,
        RayGen::new(&cam, w, h, [0.0; 3], [1.0; 3]),
    ));
    v
}

/// The parity scenes of the flat volume (`dims` = [`FLAT_DIMS`]): levels 0 and 2, shaded with
/// anisotropic spacing.
pub(crate) fn flat_scenes(dims: [u64; 3], w: u32, h: u32) -> Vec<Scene> {
    let aspect = f64::from(w) / f64::from(h);
    let fb = ([0.0; 3], dims.map(|d| d as f64));
    let cam = fit_view(fb.0, fb.1, 30.0, aspect, 20.0, 35.0);
    let rays = RayGen::new(&cam, w, h, [0.0; 3], [1.0; 3]);
    let mut p = RenderParams::new(w, h, parity_lut(), (0.0, 1.0));
    p.shading = Some(Shading {
        spacing: [1.0, 1.0, 4.0],
        ..Shading::default()
    });
    [0usize, 2]
        .into_iter()
        .map(|level| Scene {
            name: format!("parity/flat-level{level}"),
            table: Table::Uniform(level),
            params: p.clone(),
            rays,
        })
        .collect()
}

/// Trilinear interpolation as `backend/cpu.rs` does it, in `f64`, at stored-voxel coordinate
/// `u` of a `b³` brick; also the spread (max − min) of the 8 corners.
fn trilinear_ref(v: &[f32], b: usize, u: [f64; 3]) -> (f64, f64) {
    let mut i = [0usize; 3];
    let mut f = [0.0; 3];
    for a in 0..3 {
        let x = u[a].clamp(0.0, (b - 1) as f64);
        let fl = x.floor().min((b - 2) as f64);
        i[a] = fl as usize;
        f[a] = x - fl;
    }
    let at = |dx: usize, dy: usize, dz: usize| {
        f64::from(v[(i[0] + dx) + b * ((i[1] + dy) + b * (i[2] + dz))])
    };
    let l = |a: f64, c: f64, t: f64| a + (c - a) * t;
    let c00 = l(at(0, 0, 0), at(1, 0, 0), f[0]);
    let c10 = l(at(0, 1, 0), at(1, 1, 0), f[0]);
    let c01 = l(at(0, 0, 1), at(1, 0, 1), f[0]);
    let c11 = l(at(0, 1, 1), at(1, 1, 1), f[0]);
    let val = l(l(c00, c10, f[1]), l(c01, c11, f[1]), f[2]);
    let corners = [
        at(0, 0, 0),
        at(1, 0, 0),
        at(0, 1, 0),
        at(1, 1, 0),
        at(0, 0, 1),
        at(1, 0, 1),
        at(0, 1, 1),
        at(1, 1, 1),
    ];
    let lo = corners.iter().fold(f64::INFINITY, |m, &c| m.min(c));
    let hi = corners.iter().fold(f64::NEG_INFINITY, |m, &c| m.max(c));
    (val, hi - lo)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn psnr_of_known_difference() {
        let a = Image::filled(4, 4, [0.5; 4]);
        let mut b = a.clone();
        assert_eq!(psnr(&a, &b), None);
        for v in &mut b.rgba {
            *v += 0.01;
        }
        let p = psnr(&a, &b).unwrap();
        assert!((p - 40.0).abs() < 1e-3, "{p}");
    }

    #[test]
    fn reference_trilinear_matches_corners() {
        let b = 4;
        let v: Vec<f32> = (0..64).map(|i| i as f32).collect();
        assert_eq!(trilinear_ref(&v, b, [1.0, 2.0, 3.0]).0, 1.0 + 8.0 + 48.0);
        let (m, s) = trilinear_ref(&v, b, [1.5, 1.5, 1.5]);
        assert_eq!(m, 1.5 + 1.5 * 4.0 + 1.5 * 16.0);
        assert_eq!(s, 21.0);
    }

    /// Without a GPU the self-test reports why instead of panicking.
    #[test]
    fn selftest_without_gpu_is_an_error() {
        if super::super::available().is_ok() {
            eprintln!("a GPU is present: run the self-test itself instead");
            return;
        }
        let e = selftest(&SelftestOptions::default()).unwrap_err();
        eprintln!("skipped: no CUDA device ({e})");
    }
}
