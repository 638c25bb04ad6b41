//! Measuring the speed/accuracy trade: image metrics against a reference render, the sweep
//! behind `volt-render trade`, its tables and plots (docs/ACCURACY.md).
//!
//! # Metrics ([`compare`])
//! Images are compared on their stored (premultiplied, background composited) colour, each
//! channel clamped to `[0, 1]`; alpha is not compared (with an opaque background it is 1).
//! - **PSNR** over R, G and B: `10·log10(1 / MSE)` dB, `None` (∞) for identical images.
//! - **SSIM** (Wang et al. 2004) on luminance `Y = 0.2126 R + 0.7152 G + 0.0722 B`, with an
//!   11-tap Gaussian window of σ = 1.5 (edges clamped), `C1 = (0.01)²`, `C2 = (0.03)²`,
//!   averaged over every pixel.
//! - **Max abs** and **RMS** error over R, G and B.
//!
//! A non-finite pixel value counts as an infinitely wrong one (max abs = ∞).
//!
//! # The sweep ([`run_trade`])
//! One reference render per frame (level 0 only, `f64`, no early termination, a step of half
//! the finest step swept, see [`crate::session::SessionOptions::reference`]), then every
//! setting: the defaults, then each knob's values one at a time with the other knobs at their
//! defaults, then each *variant* file (the same volume ingested another way: brick size, codec,
//! stored precision) at the defaults. Every setting gets a fresh session (nothing cached from
//! the previous setting) and renders the frames in order, as `volt-render` would.
//!
//! Per frame it records the metrics, the frame time (cut update + paging + page table + ray
//! casting; with `repeat > 1` the ray casting is the fastest of the repeats), the bytes read
//! from the file and uploaded, the bricks resident, and the cut's estimated error
//! ([`crate::session::FrameStats::estimated_error`]). It reports how well that estimate
//! tracks the measured error as Spearman rank correlations.
//!
//! Quantised variants are rendered through a *dequantised twin* ([`dequantized_twin`]): an
//! `f32` copy holding exactly the values the CPU store decodes (`code · scale + offset`, as
//! `f32`), with brick statistics in value units. The renderer's culling compares brick
//! statistics (in stored units, i.e. codes) with the transfer function (in value units), so
//! rendering the quantised file itself would cull the wrong bricks; the twin shows what the
//! renderer will draw once it dequantises the statistics too (see docs/ACCURACY.md).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::Serialize;
use volt_format::{
    BrickKind, BrickStats, Codec, DType, MappedFile, Metadata, VoltIndex, VoltWriter,
};

use crate::backend::RenderParams;
use crate::image::Image;
use crate::scene::Scene;
use crate::session::{
    Backend, CpuBackend, FrameStats, PageReport, Session, SessionError, SessionOptions, Volume,
};

/// Size of the transfer-function lookup table (as `volt-render` uses).
pub const LUT_SIZE: usize = crate::session::LUT_SIZE;

/// Default CPU brick cache, MiB (as `volt-render --backend cpu` uses).
pub const DEFAULT_CPU_CACHE_MIB: f64 = 1024.0;

/// Errors of a measurement.
#[derive(Debug, thiserror::Error)]
pub enum AccuracyError {
    /// Two images of different sizes.
    #[error("images of {0}×{1} and {2}×{3} pixels cannot be compared")]
    Size(u32, u32, u32, u32),
    /// A render failed.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// The scene is unusable.
    #[error(transparent)]
    Scene(#[from] crate::scene::SceneError),
    /// A file could not be read or written.
    #[error(transparent)]
    Format(#[from] volt_format::FormatError),
    /// Output could not be written.
    #[error("{path}: {source}")]
    Io {
        /// What was written.
        path: PathBuf,
        /// Why it failed.
        source: std::io::Error,
    },
    /// A knob or an option is unusable.
    #[error("{0}")]
    Options(String),
}

// ------------------------------------------------------------------------------------------
// Metrics

/// Differences of a test image from a reference image (see the module documentation).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Metrics {
    /// Peak signal-to-noise ratio over RGB in dB; `None` when the images are identical.
    pub psnr_db: Option<f64>,
    /// Mean structural similarity of the luminance, 1 for identical images.
    pub ssim: f64,
    /// Largest absolute difference of an R, G or B value.
    pub max_abs: f64,
    /// Root mean square difference over R, G and B.
    pub rms: f64,
}

fn check_sizes(a: &Image, b: &Image) -> Result<(), AccuracyError> {
    if (a.width, a.height) != (b.width, b.height) || a.rgba.len() != b.rgba.len() {
        return Err(AccuracyError::Size(a.width, a.height, b.width, b.height));
    }
    Ok(())
}

#[inline]
fn clamp01(v: f32) -> f64 {
    // NaN stays NaN, so that it is found as an error rather than clamped into range.
    if v.is_nan() {
        f64::NAN
    } else {
        f64::from(v.clamp(0.0, 1.0))
    }
}

/// Mean squared RGB difference and the largest absolute one (∞ for a non-finite value).
fn rgb_errors(a: &Image, b: &Image) -> (f64, f64) {
    let (mut sum, mut max) = (0.0f64, 0.0f64);
    let mut n = 0usize;
    for (pa, pb) in a.rgba.chunks_exact(4).zip(b.rgba.chunks_exact(4)) {
        for c in 0..3 {
            let d = clamp01(pa[c]) - clamp01(pb[c]);
            if d.is_nan() || pa[c].is_infinite() || pb[c].is_infinite() {
                max = f64::INFINITY;
                sum = f64::INFINITY;
            } else {
                max = max.max(d.abs());
                sum += d * d;
            }
            n += 1;
        }
    }
    (sum / n.max(1) as f64, max)
}

/// PSNR over RGB in dB (`None` for identical images).
pub fn psnr(reference: &Image, test: &Image) -> Result<Option<f64>, AccuracyError> {
    check_sizes(reference, test)?;
    let (mse, _) = rgb_errors(reference, test);
    Ok(psnr_of_mse(mse))
}

fn psnr_of_mse(mse: f64) -> Option<f64> {
    if mse == 0.0 {
        None
    } else {
        Some(-10.0 * mse.log10())
    }
}

/// Luminance `0.2126 R + 0.7152 G + 0.0722 B` of each pixel, channels clamped to `[0, 1]`.
pub fn luminance(img: &Image) -> Vec<f64> {
    img.rgba
        .chunks_exact(4)
        .map(|p| 0.2126 * clamp01(p[0]) + 0.7152 * clamp01(p[1]) + 0.0722 * clamp01(p[2]))
        .collect()
}

/// The 11-tap Gaussian of σ = 1.5, normalised.
fn gaussian11() -> [f64; 11] {
    let mut k = [0.0; 11];
    for (i, v) in k.iter_mut().enumerate() {
        let x = i as f64 - 5.0;
        *v = (-x * x / (2.0 * 1.5 * 1.5)).exp();
    }
    let s: f64 = k.iter().sum();
    k.map(|v| v / s)
}

/// Separable Gaussian filter of a `w × h` field, edges clamped.
fn blur(v: &[f64], w: usize, h: usize) -> Vec<f64> {
    let k = gaussian11();
    let mut tmp = vec![0.0; v.len()];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let xx = (x as i64 + j as i64 - 5).clamp(0, w as i64 - 1) as usize;
                s += kv * v[y * w + xx];
            }
            *o = s;
        }
    });
    let mut out = vec![0.0; v.len()];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let yy = (y as i64 + j as i64 - 5).clamp(0, h as i64 - 1) as usize;
                s += kv * tmp[yy * w + x];
            }
            *o = s;
        }
    });
    out
}

/// Mean SSIM of the luminance (see the module documentation). 0 when a value is not finite.
pub fn ssim(reference: &Image, test: &Image) -> Result<f64, AccuracyError> {
    check_sizes(reference, test)?;
    let (w, h) = (reference.width as usize, reference.height as usize);
    if w * h == 0 {
        return Ok(1.0);
    }
    let x = luminance(reference);
    let y = luminance(test);
    if x.iter().chain(&y).any(|v| !v.is_finite()) {
        return Ok(0.0);
    }
    let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
    let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
    let xy: Vec<f64> = x.iter().zip(&y).map(|(a, b)| a * b).collect();
    let (mx, my) = (blur(&x, w, h), blur(&y, w, h));
    let (sxx, syy, sxy) = (blur(&xx, w, h), blur(&yy, w, h), blur(&xy, w, h));
    const C1: f64 = 0.01 * 0.01;
    const C2: f64 = 0.03 * 0.03;
    let mut total = 0.0;
    for i in 0..w * h {
        let (a, b) = (mx[i], my[i]);
        // Variances from E[x²] − E[x]² can round below zero: clamp.
        let va = (sxx[i] - a * a).max(0.0);
        let vb = (syy[i] - b * b).max(0.0);
        let cov = sxy[i] - a * b;
        total += ((2.0 * a * b + C1) * (2.0 * cov + C2)) / ((a * a + b * b + C1) * (va + vb + C2));
    }
    Ok(total / (w * h) as f64)
}

/// All the metrics of `test` against `reference`.
pub fn compare(reference: &Image, test: &Image) -> Result<Metrics, AccuracyError> {
    check_sizes(reference, test)?;
    let (mse, max_abs) = rgb_errors(reference, test);
    Ok(Metrics {
        psnr_db: psnr_of_mse(mse),
        ssim: ssim(reference, test)?,
        max_abs,
        rms: mse.sqrt(),
    })
}

/// Ranks of `v` (1-based), ties sharing their mean rank.
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            r[k] = mean;
        }
        i = j + 1;
    }
    r
}

/// Pearson correlation; `None` with fewer than 3 pairs, a non-finite value or no variance.
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len().min(y.len());
    if n < 3 || x[..n].iter().chain(&y[..n]).any(|v| !v.is_finite()) {
        return None;
    }
    let mx = x[..n].iter().sum::<f64>() / n as f64;
    let my = y[..n].iter().sum::<f64>() / n as f64;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for i in 0..n {
        let (a, b) = (x[i] - mx, y[i] - my);
        sxy += a * b;
        sxx += a * a;
        syy += b * b;
    }
    (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

/// Spearman rank correlation (Pearson on ranks, ties averaged); `None` as for [`pearson`].
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len().min(y.len());
    if x[..n].iter().chain(&y[..n]).any(|v| !v.is_finite()) {
        return None;
    }
    pearson(&ranks(&x[..n]), &ranks(&y[..n]))
}

/// Which points `(cost, error)` are on the Pareto front: no other point is at most as costly
/// and at most as wrong, and better in one of the two. Non-finite points are never on it.
pub fn pareto_front(points: &[(f64, f64)]) -> Vec<bool> {
    points
        .iter()
        .map(|&(c, e)| {
            c.is_finite()
                && e.is_finite()
                && !points.iter().any(|&(c2, e2)| {
                    c2.is_finite() && e2.is_finite() && c2 <= c && e2 <= e && (c2 < c || e2 < e)
                })
        })
        .collect()
}

// ------------------------------------------------------------------------------------------
// Settings and knobs

/// The render-time knobs of one setting.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Setting {
    /// Pixel-error tolerance of the cut (LOD).
    pub pixel_error: f64,
    /// Sample step, voxels of the sampled level.
    pub step: f64,
    /// Early ray termination at this opacity; `None`: off.
    pub early_termination: Option<f64>,
    /// Brick cache, MiB.
    pub cache_mib: f64,
}

impl Setting {
    /// The defaults of a scene (its `quality`), with the CPU's default cache when it sets none.
    pub fn from_scene(scene: &Scene) -> Setting {
        let q = &scene.quality;
        Setting {
            pixel_error: q.pixel_error,
            step: q.step,
            early_termination: q.early_termination,
            cache_mib: q
                .cache_mib
                .map(|c| c as f64)
                .unwrap_or(DEFAULT_CPU_CACHE_MIB),
        }
    }
}

/// A knob that `trade` sweeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Knob {
    /// `--pixel-error`.
    PixelError,
    /// `--step`.
    Step,
    /// `--early-termination` (`off` allowed).
    EarlyTermination,
    /// `--cache` in MiB (fractions allowed).
    Cache,
}

impl Knob {
    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Knob::PixelError => "pixel-error",
            Knob::Step => "step",
            Knob::EarlyTermination => "early-termination",
            Knob::Cache => "cache",
        }
    }

    /// Whether the knob changes the cut (and so the estimated error).
    pub fn is_lod(self) -> bool {
        matches!(self, Knob::PixelError | Knob::Cache)
    }

    /// `setting` with this knob set to `v` (`None` only for early termination: off).
    pub fn apply(self, mut setting: Setting, v: Option<f64>) -> Setting {
        match (self, v) {
            (Knob::PixelError, Some(v)) => setting.pixel_error = v,
            (Knob::Step, Some(v)) => setting.step = v,
            (Knob::EarlyTermination, v) => setting.early_termination = v,
            (Knob::Cache, Some(v)) => setting.cache_mib = v,
            _ => {}
        }
        setting
    }

    /// The knob's value in `setting`.
    pub fn value_in(self, s: &Setting) -> Option<f64> {
        match self {
            Knob::PixelError => Some(s.pixel_error),
            Knob::Step => Some(s.step),
            Knob::EarlyTermination => s.early_termination,
            Knob::Cache => Some(s.cache_mib),
        }
    }
}

/// One `--knob NAME=V1,V2,…`.
#[derive(Clone, Debug, PartialEq)]
pub struct KnobSweep {
    /// Which knob.
    pub knob: Knob,
    /// Its values (`None`: early termination off).
    pub values: Vec<Option<f64>>,
}

impl KnobSweep {
    /// Parses `pixel-error=0.5,1,2`, `step=…`, `early-termination=off,0.99,…`, `cache=…`.
    pub fn parse(s: &str) -> Result<KnobSweep, AccuracyError> {
        let bad = |m: String| AccuracyError::Options(m);
        let (name, vals) = s.split_once('=').ok_or_else(|| {
            bad(format!(
                "--knob must be NAME=V1,V2,… (NAME: pixel-error, step, early-termination, cache), got {s:?}"
            ))
        })?;
        let knob = match name.trim() {
            "pixel-error" => Knob::PixelError,
            "step" => Knob::Step,
            "early-termination" => Knob::EarlyTermination,
            "cache" => Knob::Cache,
            other => {
                return Err(bad(format!(
                    "unknown knob {other:?} (pixel-error, step, early-termination, cache; brick \
                     size, precision and codec are file-level: pass --variant files)"
                )))
            }
        };
        let mut values = Vec::new();
        for v in vals.split(',').map(str::trim).filter(|v| !v.is_empty()) {
            if knob == Knob::EarlyTermination && v == "off" {
                values.push(None);
                continue;
            }
            let x: f64 = v
                .parse()
                .map_err(|_| bad(format!("--knob {name}: {v:?} is not a number")))?;
            let ok = match knob {
                Knob::EarlyTermination => (0.0..=1.0).contains(&x),
                // as the scene's quality.step: finer steps never finish (scene::MIN_STEP)
                Knob::Step => x.is_finite() && x >= crate::scene::MIN_STEP,
                _ => x.is_finite() && x > 0.0,
            };
            if !ok {
                return Err(bad(format!(
                    "--knob {name}: {v} is out of range ({})",
                    if knob == Knob::EarlyTermination {
                        "0..=1 or off"
                    } else if knob == Knob::Step {
                        "at least 1/1024 voxel"
                    } else {
                        "finite and > 0"
                    }
                )));
            }
            values.push(Some(x));
        }
        if values.is_empty() {
            return Err(bad(format!("--knob {name}: no values")));
        }
        Ok(KnobSweep { knob, values })
    }
}

/// What to measure.
#[derive(Clone, Debug)]
pub struct TradeConfig {
    /// The scene (command-line overrides applied).
    pub scene: Scene,
    /// Frames of the scene's camera path to render (empty: all).
    pub frames: Vec<usize>,
    /// Knobs to sweep, one at a time.
    pub knobs: Vec<KnobSweep>,
    /// Other files of the same volume (brick size, codec, precision), rendered at the defaults.
    pub variants: Vec<PathBuf>,
    /// Renders per frame and setting; the ray-casting time is the fastest.
    pub repeat: usize,
    /// Step of the reference render (default: half the finest step swept).
    pub reference_step: Option<f64>,
    /// Where dequantised twins are written (removed afterwards); default the system temp dir.
    pub work_dir: Option<PathBuf>,
    /// Write PNGs of the reference and of every setting's first frame here.
    pub images: Option<PathBuf>,
    /// Backend the settings are rendered with (the reference is always the CPU's f64 render).
    pub backend: TradeBackend,
}

/// Which backend renders the settings of a sweep.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TradeBackend {
    /// The CPU backend.
    #[default]
    Cpu,
    /// The CUDA backend on this device ordinal.
    Cuda(usize),
}

/// A session's backend in a sweep: the CPU's, or a GPU's. One type, so that the reference
/// (always CPU) and the settings (either) share the sweep's code.
enum AnyBackend {
    Cpu(CpuBackend),
    Cuda(Box<crate::backend::cuda::CudaBackend>),
}

impl Backend for AnyBackend {
    fn name(&self) -> &'static str {
        match self {
            AnyBackend::Cpu(b) => b.name(),
            AnyBackend::Cuda(b) => b.name(),
        }
    }
    fn grid(&self) -> [u32; 3] {
        match self {
            AnyBackend::Cpu(b) => b.grid(),
            AnyBackend::Cuda(b) => b.grid(),
        }
    }
    fn page(
        &mut self,
        vol: &Volume,
        frees: &[u32],
        loads: &[(u32, u32)],
    ) -> Result<PageReport, SessionError> {
        match self {
            AnyBackend::Cpu(b) => b.page(vol, frees, loads),
            AnyBackend::Cuda(b) => b.page(vol, frees, loads),
        }
    }
    fn render(
        &mut self,
        vol: &Volume,
        params: &RenderParams,
        pt: &[u32],
        rays: &crate::session::RayGen,
    ) -> Result<(Image, crate::backend::RenderStats), SessionError> {
        match self {
            AnyBackend::Cpu(b) => b.render(vol, params, pt, rays),
            AnyBackend::Cuda(b) => b.render(vol, params, pt, rays),
        }
    }
}

impl TradeConfig {
    /// A configuration with no knob, no variant, one repeat.
    pub fn new(scene: Scene) -> TradeConfig {
        TradeConfig {
            scene,
            frames: Vec::new(),
            knobs: Vec::new(),
            variants: Vec::new(),
            repeat: 1,
            reference_step: None,
            work_dir: None,
            images: None,
            backend: TradeBackend::Cpu,
        }
    }
}

/// One frame of one setting.
#[derive(Clone, Debug, Serialize)]
pub struct FrameResult {
    /// Frame of the camera path.
    pub frame: usize,
    /// Against the reference.
    pub metrics: Metrics,
    /// The cut's estimated error.
    pub estimated_error: f64,
    /// Cut update + paging + page table + ray casting, ms.
    pub frame_ms: f64,
    /// Ray casting alone (fastest of the repeats), ms.
    pub render_ms: f64,
    /// Paging (decode and upload), ms.
    pub page_ms: f64,
    /// Stored bytes read from the file.
    pub bytes_read: u64,
    /// Decoded bytes uploaded to the cache.
    pub bytes_uploaded: u64,
    /// Bricks uploaded.
    pub uploads: u64,
    /// Bricks resident (the working set).
    pub resident: usize,
    /// Cache capacity, blocks.
    pub blocks: usize,
    /// Cut nodes per level (finest first).
    pub cut_per_level: Vec<u32>,
    /// Whether the pixel-error tolerance was met under the budgets.
    pub pixel_error_met: bool,
    /// Samples taken.
    pub samples: u64,
    /// Rays stopped early.
    pub early_terminated: u64,
    /// Non-finite pixels replaced by the background (must be 0).
    pub nan_pixels: u64,
}

/// Means (sums for bytes) over a setting's frames.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Summary {
    /// PSNR of the mean squared error over all frames (`None`: identical).
    pub psnr_db: Option<f64>,
    /// Mean SSIM.
    pub ssim: f64,
    /// Largest max abs error.
    pub max_abs: f64,
    /// Root of the mean squared error over all frames.
    pub rms: f64,
    /// Mean estimated error.
    pub estimated_error: f64,
    /// Mean frame time, ms.
    pub frame_ms: f64,
    /// Mean ray-casting time, ms.
    pub render_ms: f64,
    /// Stored bytes read over all frames.
    pub bytes_read: u64,
    /// Decoded bytes uploaded over all frames.
    pub bytes_uploaded: u64,
    /// Mean bricks resident.
    pub resident_mean: f64,
    /// Most bricks resident.
    pub resident_max: usize,
}

impl Summary {
    fn of(frames: &[FrameResult]) -> Summary {
        let n = frames.len().max(1) as f64;
        let mse = frames
            .iter()
            .map(|f| f.metrics.rms * f.metrics.rms)
            .sum::<f64>()
            / n;
        Summary {
            psnr_db: psnr_of_mse(mse),
            ssim: frames.iter().map(|f| f.metrics.ssim).sum::<f64>() / n,
            max_abs: frames.iter().map(|f| f.metrics.max_abs).fold(0.0, f64::max),
            rms: mse.sqrt(),
            estimated_error: frames.iter().map(|f| f.estimated_error).sum::<f64>() / n,
            frame_ms: frames.iter().map(|f| f.frame_ms).sum::<f64>() / n,
            render_ms: frames.iter().map(|f| f.render_ms).sum::<f64>() / n,
            bytes_read: frames.iter().map(|f| f.bytes_read).sum(),
            bytes_uploaded: frames.iter().map(|f| f.bytes_uploaded).sum(),
            resident_mean: frames.iter().map(|f| f.resident as f64).sum::<f64>() / n,
            resident_max: frames.iter().map(|f| f.resident).max().unwrap_or(0),
        }
    }
}

/// A variant file's description.
#[derive(Clone, Debug, Serialize)]
pub struct FileInfo {
    /// Path.
    pub path: String,
    /// File bytes.
    pub file_bytes: u64,
    /// Stored payload bytes.
    pub payload_bytes: u64,
    /// Stored brick edge.
    pub brick: u32,
    /// Stored type.
    pub stored_dtype: String,
    /// Codecs of the data bricks (`none`, `zstd` or both).
    pub codecs: String,
    /// The quantisation's largest error, when quantised.
    pub quantization_max_error: Option<f64>,
}

impl FileInfo {
    fn of(path: &Path, index: &VoltIndex) -> FileInfo {
        let data = || index.bricks.iter().filter(|b| b.kind == BrickKind::Data);
        let zstd = data().any(|b| b.codec == Codec::Zstd);
        let none = data().any(|b| b.codec == Codec::None);
        FileInfo {
            path: path.display().to_string(),
            file_bytes: index.header.file_len,
            payload_bytes: index.bricks.iter().map(|b| b.stored_len as u64).sum(),
            brick: index.geometry.brick,
            stored_dtype: index.meta.stored_dtype.name().to_string(),
            codecs: match (none, zstd) {
                (_, false) => "none".into(),
                (false, true) => "zstd".into(),
                (true, true) => "none+zstd".into(),
            },
            quantization_max_error: index.meta.quantization.as_ref().map(|q| q.max_error),
        }
    }
}

/// One row of the trade table.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// `default`, `pixel-error=2`, `file=NAME`, …
    pub label: String,
    /// The knob varied (`None`: the defaults or a variant file).
    pub knob: Option<Knob>,
    /// The settings rendered.
    pub setting: Setting,
    /// The file rendered.
    pub file: FileInfo,
    /// Whether it was rendered through a dequantised twin.
    pub via_twin: bool,
    /// Whether every frame is bit-identical to the default setting's (variants only).
    pub identical_to_default: Option<bool>,
    /// Per frame.
    pub frames: Vec<FrameResult>,
    /// Over the frames.
    pub summary: Summary,
    /// On the Pareto front of (frame time, RMS error).
    pub pareto: bool,
    /// Why the setting could not be rendered (then `frames` is empty).
    pub error: Option<String>,
}

/// How well the cut's estimate tracks the measured error.
#[derive(Clone, Debug, Default, Serialize)]
pub struct EstimateCorrelation {
    /// Which rows: `lod` (defaults, pixel-error and cache rows, where the cut changes) or `all`.
    pub rows: String,
    /// (setting, frame) pairs.
    pub pairs: usize,
    /// Spearman ρ of estimated error vs measured RMS error.
    pub spearman_rms: Option<f64>,
    /// Spearman ρ of estimated error vs 1 − SSIM.
    pub spearman_dssim: Option<f64>,
    /// Pearson r of the same pairs (estimated vs RMS).
    pub pearson_rms: Option<f64>,
}

/// The reference renders.
#[derive(Clone, Debug, Serialize)]
pub struct ReferenceInfo {
    /// Step used.
    pub step: f64,
    /// Mean time per frame, ms.
    pub frame_ms: f64,
    /// Level-0 bricks loaded.
    pub bricks: usize,
    /// Non-finite pixels (must be 0).
    pub nan_pixels: u64,
}

/// Everything `trade` measured.
#[derive(Clone, Debug, Serialize)]
pub struct TradeReport {
    /// The main file.
    pub file: FileInfo,
    /// Volume extent.
    pub dims: [u64; 3],
    /// Image size.
    pub size: [u32; 2],
    /// Frames rendered.
    pub frames: Vec<usize>,
    /// The defaults.
    pub default: Setting,
    /// The reference.
    pub reference: ReferenceInfo,
    /// Rows: defaults, knob values, variants.
    pub rows: Vec<Row>,
    /// Estimate vs measurement.
    pub estimate: Vec<EstimateCorrelation>,
    /// Backend of the settings' renders: `cpu`, or `cuda` with the device (the reference is
    /// always the CPU's).
    pub backend: String,
    /// Threads the renders used.
    pub threads: usize,
    /// Tool version.
    pub tool: String,
}

/// Render parameters and session options for `setting` (what `volt-render` builds from its
/// flags); `reference` gives a level-0 f64 render without early termination.
fn session_for(
    file: &Path,
    scene: &Scene,
    setting: &Setting,
    reference: bool,
    data_range: Option<(f64, f64)>,
    backend: TradeBackend,
) -> Result<Session<AnyBackend>, AccuracyError> {
    let vol = Volume::open(file)?;
    let meta = &vol.index.meta;
    let range = data_range
        .or(meta.value_range.map(|[a, b]| (a, b)))
        .unwrap_or((0.0, 1.0));
    let bbox = scene
        .volume
        .world_bbox(meta.dims, meta.spacing, meta.origin);
    let mut scene = scene.clone();
    scene.quality.pixel_error = setting.pixel_error;
    scene.quality.step = setting.step;
    scene.quality.early_termination = if reference {
        None
    } else {
        setting.early_termination
    };
    let resolved = scene.resolve(range, bbox)?;
    let params = crate::session::render_params(&resolved, meta.spacing, reference);
    let opts = SessionOptions {
        cache_bytes: (setting.cache_mib * (1u64 << 20) as f64) as u64,
        uploads: resolved.quality.uploads_per_frame.map(|u| u as usize),
        capped_ops: 64,
        reference,
    };
    // The reference is the CPU's f64 render whatever the sweep's backend.
    match backend {
        TradeBackend::Cuda(d) if !reference => {
            let gpu = crate::backend::cuda::Gpu::open(d).map_err(|e| SessionError::Backend {
                backend: "cuda",
                message: format!("device {d}: {e}"),
            })?;
            let max = gpu.info().max_block_grid(vol.index.geometry.brick);
            Ok(Session::new(
                vol,
                resolved,
                params,
                &opts,
                |v, g| {
                    crate::backend::cuda::CudaBackend::new(gpu, v, g)
                        .map(|b| AnyBackend::Cuda(Box::new(b)))
                },
                max,
            )?)
        }
        _ => Ok(Session::new(
            vol,
            resolved,
            params,
            &opts,
            |v, g| CpuBackend::new(v, g).map(AnyBackend::Cpu),
            volt_format::page_table::MAX_BLOCKS,
        )?),
    }
}

/// Renders `frames` with a session, `repeat` times each (ray casting: fastest), returning the
/// images and per-frame statistics (with `render_ms` the fastest).
fn render_frames(
    s: &mut Session<AnyBackend>,
    frames: &[usize],
    repeat: usize,
) -> Result<Vec<(Image, FrameStats)>, AccuracyError> {
    let mut out = Vec::with_capacity(frames.len());
    for &f in frames {
        let cam = s.scene.camera.camera_at(f);
        let (img, mut st) = s.render_camera(&cam, f)?;
        for _ in 1..repeat.max(1) {
            let (_, again) = s.render_camera(&cam, f)?;
            st.render_ms = st.render_ms.min(again.render_ms);
        }
        out.push((img, st));
    }
    Ok(out)
}

fn frame_result(m: Metrics, st: &FrameStats) -> FrameResult {
    FrameResult {
        frame: st.frame,
        metrics: m,
        estimated_error: st.estimated_error,
        frame_ms: st.cut_ms + st.page_ms + st.table_ms + st.render_ms,
        render_ms: st.render_ms,
        page_ms: st.page_ms,
        bytes_read: st.bytes_read,
        bytes_uploaded: st.bytes_uploaded,
        uploads: st.uploads,
        resident: st.resident,
        blocks: st.blocks,
        cut_per_level: st.cut_per_level.clone(),
        pixel_error_met: st.pixel_error_met,
        samples: st.render.samples,
        early_terminated: st.render.early_terminated,
        nan_pixels: st.render.nan_pixels,
    }
}

/// File-name-safe form of a label.
fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn write_png(dir: &Path, name: &str, img: &Image) -> Result<(), AccuracyError> {
    let p = dir.join(format!("{}.png", slug(name)));
    img.write_png(&p)
        .map_err(|source| AccuracyError::Io { path: p, source })
}

/// Measures the trade for `file` (see the module documentation). `log` receives one line per
/// setting rendered.
pub fn run_trade(
    file: &Path,
    cfg: &TradeConfig,
    log: &mut dyn FnMut(&str),
) -> Result<TradeReport, AccuracyError> {
    let defaults = Setting::from_scene(&cfg.scene);
    let backend = match cfg.backend {
        TradeBackend::Cpu => "cpu".to_string(),
        TradeBackend::Cuda(d) => {
            let info = crate::backend::cuda::Gpu::open(d)
                .map_err(|e| SessionError::Backend {
                    backend: "cuda",
                    message: format!("device {d}: {e}"),
                })?
                .info()
                .clone();
            format!("cuda (device {d}: {})", info.name)
        }
    };
    log(&format!(
        "settings rendered with {backend}; reference on the CPU"
    ));
    let main = Volume::open(file)?;
    let main_info = FileInfo::of(file, &main.index);
    let data_range = main.index.meta.value_range.map(|[a, b]| (a, b));
    let dims = main.index.meta.dims;
    drop(main);
    let total_frames = {
        let s = session_for(file, &cfg.scene, &defaults, false, data_range, cfg.backend)?;
        s.scene.camera.frames()
    };
    let frames: Vec<usize> = if cfg.frames.is_empty() {
        (0..total_frames).collect()
    } else {
        cfg.frames.clone()
    };
    if let Some(&f) = frames.iter().find(|&&f| f >= total_frames) {
        return Err(AccuracyError::Options(format!(
            "frame {f} is past the camera path ({total_frames} frames)"
        )));
    }
    if let Some(d) = &cfg.images {
        std::fs::create_dir_all(d).map_err(|source| AccuracyError::Io {
            path: d.clone(),
            source,
        })?;
    }
    // Reference: half the finest step anyone renders with.
    let finest = cfg
        .knobs
        .iter()
        .filter(|k| k.knob == Knob::Step)
        .flat_map(|k| k.values.iter().flatten().copied())
        .fold(defaults.step, f64::min);
    let ref_step = cfg.reference_step.unwrap_or(finest / 2.0);
    let ref_setting = Setting {
        step: ref_step,
        early_termination: None,
        ..defaults
    };
    let t = std::time::Instant::now();
    let mut rs = session_for(
        file,
        &cfg.scene,
        &ref_setting,
        true,
        data_range,
        TradeBackend::Cpu,
    )?;
    let refs = render_frames(&mut rs, &frames, 1)?;
    let size = [rs.params.width, rs.params.height];
    drop(rs);
    let reference = ReferenceInfo {
        step: ref_step,
        frame_ms: t.elapsed().as_secs_f64() * 1e3 / frames.len().max(1) as f64,
        bricks: refs.first().map(|r| r.1.resident).unwrap_or(0),
        nan_pixels: refs.iter().map(|r| r.1.render.nan_pixels).sum(),
    };
    log(&format!(
        "reference: step {ref_step}, {:.0} ms/frame, {} bricks",
        reference.frame_ms, reference.bricks
    ));
    if let Some(d) = &cfg.images {
        write_png(d, "reference", &refs[0].0)?;
    }

    // The settings: defaults, then each knob's values (skipping the default value).
    let mut todo: Vec<(String, Option<Knob>, Setting)> = vec![("default".into(), None, defaults)];
    for k in &cfg.knobs {
        for &v in &k.values {
            if k.knob.value_in(&defaults) == v {
                continue;
            }
            let label = format!(
                "{}={}",
                k.knob.name(),
                v.map(|x| format!("{x}")).unwrap_or_else(|| "off".into())
            );
            todo.push((label, Some(k.knob), k.knob.apply(defaults, v)));
        }
    }
    // One untimed render first, so that the first row measured does not pay for cold page
    // caches and thread start-up.
    {
        let mut s = session_for(file, &cfg.scene, &defaults, false, data_range, cfg.backend)?;
        render_frames(&mut s, &frames[..1.min(frames.len())], 1)?;
    }
    let mut rows = Vec::new();
    let mut default_images: Vec<Image> = Vec::new();
    let measure = |label: String,
                   knob: Option<Knob>,
                   setting: Setting,
                   path: &Path,
                   info: FileInfo,
                   via_twin: bool,
                   log: &mut dyn FnMut(&str)|
     -> Result<(Row, Vec<Image>), AccuracyError> {
        let res = session_for(path, &cfg.scene, &setting, false, data_range, cfg.backend)
            .and_then(|mut s| render_frames(&mut s, &frames, cfg.repeat));
        let mut row = Row {
            label: label.clone(),
            knob,
            setting,
            file: info,
            via_twin,
            identical_to_default: None,
            frames: Vec::new(),
            summary: Summary::default(),
            pareto: false,
            error: None,
        };
        let mut images = Vec::new();
        match res {
            Ok(out) => {
                for ((img, st), (r, _)) in out.into_iter().zip(&refs) {
                    row.frames.push(frame_result(compare(r, &img)?, &st));
                    images.push(img);
                }
                row.summary = Summary::of(&row.frames);
                log(&format!(
                    "{label}: rms {:.2e}, ssim {:.5}, {:.1} ms/frame, {} bricks",
                    row.summary.rms,
                    row.summary.ssim,
                    row.summary.frame_ms,
                    row.summary.resident_max
                ));
            }
            Err(e) => {
                log(&format!("{label}: not rendered: {e}"));
                row.error = Some(e.to_string());
            }
        }
        if let (Some(d), Some(img)) = (&cfg.images, images.first()) {
            write_png(d, &label, img)?;
        }
        Ok((row, images))
    };
    for (label, knob, setting) in todo {
        let info = main_info.clone();
        let (row, images) = measure(label, knob, setting, file, info, false, log)?;
        if row.label == "default" {
            default_images = images;
        }
        rows.push(row);
    }
    let work = cfg.work_dir.clone().unwrap_or_else(std::env::temp_dir);
    for v in &cfg.variants {
        let vol = Volume::open(v)?;
        let info = FileInfo::of(v, &vol.index);
        if vol.index.meta.dims != dims {
            return Err(AccuracyError::Options(format!(
                "variant {} has dims {:?}, the main file {:?}",
                v.display(),
                vol.index.meta.dims,
                dims
            )));
        }
        let quantized = vol.index.meta.quantization.is_some();
        drop(vol);
        let stem = v
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| v.display().to_string());
        let label = format!("file={stem}");
        let (row, images) = if quantized {
            let twin = work.join(format!(
                ".volt-trade-twin-{}-{}.volt",
                std::process::id(),
                slug(&stem)
            ));
            dequantized_twin(v, &twin)?;
            let r = measure(label, None, defaults, &twin, info, true, log);
            let _ = std::fs::remove_file(&twin);
            r?
        } else {
            measure(label, None, defaults, v, info, false, log)?
        };
        let mut row = row;
        if row.error.is_none() {
            row.identical_to_default = Some(
                images.len() == default_images.len()
                    && images.iter().zip(&default_images).all(|(a, b)| {
                        a.rgba.len() == b.rgba.len()
                            && a.rgba
                                .iter()
                                .zip(&b.rgba)
                                .all(|(x, y)| x.to_bits() == y.to_bits())
                    }),
            );
        }
        rows.push(row);
    }
    let pts: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| {
            if r.error.is_some() {
                (f64::NAN, f64::NAN)
            } else {
                (r.summary.frame_ms, r.summary.rms)
            }
        })
        .collect();
    for (r, p) in rows.iter_mut().zip(pareto_front(&pts)) {
        r.pareto = p;
    }
    let estimate = ["lod", "all"]
        .iter()
        .map(|&which| {
            let (mut est, mut rms, mut dssim) = (Vec::new(), Vec::new(), Vec::new());
            for r in &rows {
                let lod = r.knob.is_none_or(Knob::is_lod) && !r.label.starts_with("file=");
                if which == "lod" && !lod {
                    continue;
                }
                for f in &r.frames {
                    est.push(f.estimated_error);
                    rms.push(f.metrics.rms);
                    dssim.push(1.0 - f.metrics.ssim);
                }
            }
            EstimateCorrelation {
                rows: which.into(),
                pairs: est.len(),
                spearman_rms: spearman(&est, &rms),
                spearman_dssim: spearman(&est, &dssim),
                pearson_rms: pearson(&est, &rms),
            }
        })
        .collect();
    Ok(TradeReport {
        file: main_info,
        dims,
        size,
        frames,
        default: defaults,
        reference,
        rows,
        estimate,
        backend,
        threads: rayon::current_num_threads(),
        tool: format!("volt-render {}", env!("CARGO_PKG_VERSION")),
    })
}

// ------------------------------------------------------------------------------------------
// The dequantised twin

/// Writes `dst`: an `f32` copy of the quantised file `src` holding exactly what the CPU store
/// decodes from it (`(code · scale + offset) as f32`; the file's `quantization.missing_code`,
/// if it has one, as NaN), with brick statistics in value units. A file that is not quantised
/// is an error.
pub fn dequantized_twin(src: &Path, dst: &Path) -> Result<(), AccuracyError> {
    let map = MappedFile::open(src)?;
    let index = VoltIndex::parse(map.bytes()).map_err(|e| e.in_file(src))?;
    let q = index
        .meta
        .quantization
        .clone()
        .ok_or_else(|| AccuracyError::Options(format!("{} is not quantised", src.display())))?;
    let missing = index.meta.missing_code().map(|c| c as f64);
    let geo = index.geometry.clone();
    let writer = VoltWriter::create(dst, geo.clone(), DType::F32, true)?;
    let deq = |c: f64| -> f32 {
        if Some(c) == missing {
            f32::NAN
        } else {
            (c * q.scale + q.offset) as f32
        }
    };
    let (a, b) = (q.scale, q.offset);
    let lin = |v: f64| v * a + b;
    let dt = index.meta.stored_dtype;
    (0..geo.nodes.len() as u32)
        .into_par_iter()
        .try_for_each_init(
            Vec::new,
            |scratch: &mut Vec<u8>, node| -> Result<(), AccuracyError> {
                let e = index.bricks[node as usize];
                let s = e.stats;
                let scaled = BrickStats {
                    min: lin(s.min.min(s.max)),
                    max: lin(s.max.max(s.min)),
                    mean: lin(s.mean),
                    valid_fraction: s.valid_fraction,
                    err_max: s.err_max * a.abs(),
                    err_rms: s.err_rms * a.abs(),
                };
                match e.kind {
                    BrickKind::Constant => {
                        let v = f64::from(deq(s.min));
                        let st = BrickStats {
                            min: v,
                            max: v,
                            mean: v,
                            ..scaled
                        };
                        writer.write_brick(node, BrickKind::Constant, Codec::None, st, &[])?;
                    }
                    BrickKind::Empty => {
                        writer.write_brick(node, BrickKind::Empty, Codec::None, s, &[])?;
                    }
                    BrickKind::Data => {
                        index.decode_brick(map.bytes(), node, scratch)?;
                        let n = geo.brick_voxels();
                        let mut out = Vec::with_capacity(n * 4);
                        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
                        for i in 0..n {
                            let v = deq(dt.read_f64(scratch, i));
                            if !v.is_nan() {
                                lo = lo.min(v);
                                hi = hi.max(v);
                            }
                            out.extend_from_slice(&v.to_le_bytes());
                        }
                        if lo > hi {
                            let st = BrickStats {
                                min: f64::NAN,
                                max: f64::NAN,
                                mean: f64::NAN,
                                valid_fraction: 0.0,
                                ..scaled
                            };
                            writer.write_brick(node, BrickKind::Empty, Codec::None, st, &[])?;
                        } else {
                            let st = BrickStats {
                                min: f64::from(lo),
                                max: f64::from(hi),
                                ..scaled
                            };
                            writer.write_brick(node, BrickKind::Data, Codec::None, st, &out)?;
                        }
                    }
                }
                Ok(())
            },
        )?;
    let m = &index.meta;
    let meta = Metadata {
        stored_dtype: DType::F32,
        quantization: None,
        ..m.clone()
    };
    writer.finish(&meta)?;
    Ok(())
}

// ------------------------------------------------------------------------------------------
// Tables and plots

fn fmt_opt_psnr(p: Option<f64>) -> String {
    p.map(|v| format!("{v:.2}")).unwrap_or_else(|| "∞".into())
}

fn mib(b: u64) -> String {
    format!("{:.2}", b as f64 / (1u64 << 20) as f64)
}

fn fmt_rho(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "n/a".into())
}

/// The Markdown table of a report.
pub fn markdown(rep: &TradeReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "`{}`: {}×{}×{} voxels, {}³ bricks, {}; image {}×{}, frames {:?}; settings rendered \
         with {}, {} CPU threads.\n",
        rep.file.path,
        rep.dims[0],
        rep.dims[1],
        rep.dims[2],
        rep.file.brick,
        rep.file.stored_dtype,
        rep.size[0],
        rep.size[1],
        rep.frames,
        rep.backend,
        rep.threads
    );
    let d = &rep.default;
    let _ = writeln!(
        s,
        "Defaults: pixel-error {}, step {}, early termination {}, cache {} MiB. Reference: level 0, \
         f64, step {}, no early termination ({:.0} ms/frame, {} bricks).\n",
        d.pixel_error,
        d.step,
        d.early_termination
            .map(|e| e.to_string())
            .unwrap_or_else(|| "off".into()),
        d.cache_mib,
        rep.reference.step,
        rep.reference.frame_ms,
        rep.reference.bricks
    );
    let _ = writeln!(
        s,
        "| setting | PSNR dB | SSIM | max abs | RMS | est. error | frame ms | cast ms | MiB read | bricks mean/max | Pareto |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|:-:|");
    for r in &rep.rows {
        if let Some(e) = &r.error {
            let _ = writeln!(
                s,
                "| {} | — | — | — | — | — | — | — | — | — | not rendered: {} |",
                r.label,
                e.replace('|', "/")
            );
            continue;
        }
        let m = &r.summary;
        let _ = writeln!(
            s,
            "| {}{} | {} | {:.5} | {:.4} | {:.2e} | {:.2e} | {:.1} | {:.1} | {} | {:.0}/{} | {} |",
            r.label,
            if r.via_twin { " †" } else { "" },
            fmt_opt_psnr(m.psnr_db),
            m.ssim,
            m.max_abs,
            m.rms,
            m.estimated_error,
            m.frame_ms,
            m.render_ms,
            mib(m.bytes_read),
            m.resident_mean,
            m.resident_max,
            if r.pareto { "★" } else { "" }
        );
    }
    let variants: Vec<&Row> = rep
        .rows
        .iter()
        .filter(|r| r.label.starts_with("file="))
        .collect();
    if !variants.is_empty() {
        let _ = writeln!(
            s,
            "\n| file | brick | stored | codec | file MiB | payload MiB | quantisation max error | identical to default |"
        );
        let _ = writeln!(s, "|---|---:|---|---|---:|---:|---:|:-:|");
        let mut all = vec![("(main)".to_string(), &rep.file, None)];
        for r in &variants {
            all.push((r.label.clone(), &r.file, r.identical_to_default));
        }
        for (label, f, same) in all {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                label,
                f.brick,
                f.stored_dtype,
                f.codecs,
                mib(f.file_bytes),
                mib(f.payload_bytes),
                f.quantization_max_error
                    .map(|e| format!("{e:.3e}"))
                    .unwrap_or_else(|| "—".into()),
                match same {
                    Some(true) => "yes",
                    Some(false) => "no",
                    None => "",
                }
            );
        }
        if variants.iter().any(|r| r.via_twin) {
            let _ = writeln!(
                s,
                "\n† rendered through a dequantised f32 twin (see docs/ACCURACY.md, \"Stored precision\"): \
                 the error is the quantised file's; bytes read are the twin's (f32)."
            );
        }
    }
    let _ = writeln!(
        s,
        "\nEstimated error (the cut's Σ importance × data error) against the measured error, Spearman ρ:\n"
    );
    let _ = writeln!(
        s,
        "| rows | pairs | ρ(est, RMS) | ρ(est, 1−SSIM) | Pearson r(est, RMS) |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|");
    for e in &rep.estimate {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} |",
            e.rows,
            e.pairs,
            fmt_rho(e.spearman_rms),
            fmt_rho(e.spearman_dssim),
            fmt_rho(e.pearson_rms)
        );
    }
    s
}

/// One series of a plot.
#[derive(Clone, Debug)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// CSS colour.
    pub color: String,
    /// Points `(x, y, label)`.
    pub points: Vec<(f64, f64, String)>,
    /// Join the points with a line (in the order given).
    pub line: bool,
}

/// A scatter/line plot written as SVG by [`Plot::to_svg`].
#[derive(Clone, Debug)]
pub struct Plot {
    /// Title.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// Logarithmic x axis.
    pub x_log: bool,
    /// Logarithmic y axis.
    pub y_log: bool,
    /// The data.
    pub series: Vec<Series>,
}

/// Colours of successive series.
const PALETTE: [&str; 8] = [
    "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf",
];

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn tick_label(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1e4 || v.abs() < 1e-2 {
        format!("{v:.0e}")
    } else if v.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        format!("{v}")
    }
}

/// Axis range and ticks for values `v`.
fn axis(v: &[f64], log: bool) -> (f64, f64, Vec<f64>) {
    let ok: Vec<f64> = v
        .iter()
        .copied()
        .filter(|x| x.is_finite() && (!log || *x > 0.0))
        .collect();
    let (mut lo, mut hi) = ok
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    if lo > hi {
        (lo, hi) = if log { (1.0, 10.0) } else { (0.0, 1.0) };
    }
    if log {
        let (a, b) = (
            lo.log10().floor(),
            hi.log10().ceil().max(lo.log10().floor() + 1.0),
        );
        let ticks = (a as i32..=b as i32).map(|e| 10f64.powi(e)).collect();
        (10f64.powf(a), 10f64.powf(b), ticks)
    } else {
        if hi == lo {
            hi = lo + 1.0;
        }
        let pad = 0.05 * (hi - lo);
        let (lo, hi) = (
            (lo - pad).min(if lo >= 0.0 { lo.min(0.0) } else { lo }),
            hi + pad,
        );
        let raw = (hi - lo) / 6.0;
        let mag = 10f64.powf(raw.log10().floor());
        let step = [1.0, 2.0, 5.0, 10.0]
            .iter()
            .map(|m| m * mag)
            .find(|s| *s >= raw)
            .unwrap_or(10.0 * mag);
        let mut t = (lo / step).ceil() * step;
        let mut ticks = Vec::new();
        while t <= hi + 1e-9 * step {
            ticks.push(t);
            t += step;
        }
        (lo, hi, ticks)
    }
}

impl Plot {
    /// The plot as a standalone SVG document (points with a non-positive value on a log axis
    /// are drawn at the axis minimum, hollow).
    pub fn to_svg(&self) -> String {
        let (w, h) = (720.0, 480.0);
        let (l, r, t, b) = (80.0, 190.0, 40.0, 60.0);
        let xs: Vec<f64> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.0))
            .collect();
        let ys: Vec<f64> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.1))
            .collect();
        let (x0, x1, xt) = axis(&xs, self.x_log);
        let (y0, y1, yt) = axis(&ys, self.y_log);
        let fx = |v: f64| -> f64 {
            let u = if self.x_log {
                (v.max(x0).log10() - x0.log10()) / (x1.log10() - x0.log10())
            } else {
                (v - x0) / (x1 - x0)
            };
            l + u.clamp(0.0, 1.0) * (w - l - r)
        };
        let fy = |v: f64| -> f64 {
            let u = if self.y_log {
                (v.max(y0).log10() - y0.log10()) / (y1.log10() - y0.log10())
            } else {
                (v - y0) / (y1 - y0)
            };
            h - b - u.clamp(0.0, 1.0) * (h - t - b)
        };
        let mut s = String::new();
        let _ = writeln!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="12">"#
        );
        let _ = writeln!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
        let _ = writeln!(
            s,
            r#"<text x="{}" y="22" text-anchor="middle" font-size="14">{}</text>"#,
            (l + w - r) / 2.0,
            esc(&self.title)
        );
        for &v in &xt {
            let x = fx(v);
            let _ = writeln!(
                s,
                r##"<line x1="{x:.1}" y1="{t}" x2="{x:.1}" y2="{}" stroke="#e0e0e0"/><text x="{x:.1}" y="{}" text-anchor="middle">{}</text>"##,
                h - b,
                h - b + 16.0,
                tick_label(v)
            );
        }
        for &v in &yt {
            let y = fy(v);
            let _ = writeln!(
                s,
                r##"<line x1="{l}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#e0e0e0"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
                w - r,
                l - 6.0,
                y + 4.0,
                tick_label(v)
            );
        }
        let _ = writeln!(
            s,
            r#"<rect x="{l}" y="{t}" width="{}" height="{}" fill="none" stroke="black"/>"#,
            w - l - r,
            h - t - b
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
            (l + w - r) / 2.0,
            h - 18.0,
            esc(&self.x_label)
        );
        let _ = writeln!(
            s,
            r#"<text x="18" y="{}" text-anchor="middle" transform="rotate(-90 18 {})">{}</text>"#,
            (t + h - b) / 2.0,
            (t + h - b) / 2.0,
            esc(&self.y_label)
        );
        for (k, se) in self.series.iter().enumerate() {
            if se.line && se.points.len() > 1 {
                let pts: Vec<String> = se
                    .points
                    .iter()
                    .map(|p| format!("{:.1},{:.1}", fx(p.0), fy(p.1)))
                    .collect();
                let _ = writeln!(
                    s,
                    r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="1.5" stroke-dasharray="5,3"/>"#,
                    pts.join(" "),
                    se.color
                );
            }
            for (x, y, label) in &se.points {
                if !(x.is_finite() && y.is_finite()) {
                    continue;
                }
                let clipped = (self.x_log && *x <= 0.0) || (self.y_log && *y <= 0.0);
                if !se.line {
                    let _ = writeln!(
                        s,
                        r#"<circle cx="{:.1}" cy="{:.1}" r="4" fill="{}" stroke="{}"><title>{}</title></circle>"#,
                        fx(*x),
                        fy(*y),
                        if clipped { "white" } else { &se.color },
                        se.color,
                        esc(label)
                    );
                    if !label.is_empty() {
                        let _ = writeln!(
                            s,
                            r#"<text x="{:.1}" y="{:.1}" font-size="9" fill="{}">{}</text>"#,
                            fx(*x) + 5.0,
                            fy(*y) - 5.0,
                            se.color,
                            esc(label)
                        );
                    }
                }
            }
            let ly = t + 10.0 + 18.0 * k as f64;
            let lx = w - r + 12.0;
            let _ = writeln!(
                s,
                r#"<rect x="{lx}" y="{}" width="10" height="10" fill="{}"/><text x="{}" y="{}">{}</text>"#,
                ly - 9.0,
                se.color,
                lx + 16.0,
                ly,
                esc(&se.name)
            );
        }
        s.push_str("</svg>\n");
        s
    }
}

/// Error against frame time, one series per knob, with the Pareto front.
pub fn error_vs_time_plot(rep: &TradeReport) -> Plot {
    let mut groups: BTreeMap<String, Vec<(f64, f64, String)>> = BTreeMap::new();
    for r in rep.rows.iter().filter(|r| r.error.is_none()) {
        let g = match (r.knob, r.label.starts_with("file=")) {
            (_, true) => "files".to_string(),
            (Some(k), _) => k.name().to_string(),
            (None, _) => "default".to_string(),
        };
        let short = r.label.split_once('=').map(|x| x.1).unwrap_or(&r.label);
        groups
            .entry(g)
            .or_default()
            .push((r.summary.frame_ms, r.summary.rms, short.to_string()));
    }
    let mut series: Vec<Series> = groups
        .into_iter()
        .enumerate()
        .map(|(i, (name, points))| Series {
            name,
            color: PALETTE[i % PALETTE.len()].into(),
            points,
            line: false,
        })
        .collect();
    let mut front: Vec<(f64, f64, String)> = rep
        .rows
        .iter()
        .filter(|r| r.pareto)
        .map(|r| (r.summary.frame_ms, r.summary.rms, String::new()))
        .collect();
    front.sort_by(|a, b| a.0.total_cmp(&b.0));
    series.push(Series {
        name: "Pareto front".into(),
        color: "#444444".into(),
        points: front,
        line: true,
    });
    Plot {
        title: format!("Error vs frame time ({})", file_name(&rep.file.path)),
        x_label: "frame time, ms (CPU)".into(),
        y_label: "RMS error vs reference (RGB)".into(),
        x_log: false,
        y_log: true,
        series,
    }
}

fn file_name(p: &str) -> String {
    Path::new(p)
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.to_string())
}

/// Estimated error against measured RMS error, per (setting, frame), LOD rows.
pub fn estimate_plot(rep: &TradeReport) -> Plot {
    let mut groups: BTreeMap<String, Vec<(f64, f64, String)>> = BTreeMap::new();
    for r in rep.rows.iter().filter(|r| r.error.is_none()) {
        if r.label.starts_with("file=") || !r.knob.is_none_or(Knob::is_lod) {
            continue;
        }
        let g = r
            .knob
            .map(|k| k.name().to_string())
            .unwrap_or_else(|| "default".into());
        for f in &r.frames {
            groups.entry(g.clone()).or_default().push((
                f.estimated_error,
                f.metrics.rms,
                String::new(),
            ));
        }
    }
    let rho = rep
        .estimate
        .iter()
        .find(|e| e.rows == "lod")
        .and_then(|e| e.spearman_rms);
    Plot {
        title: format!(
            "Estimated vs measured error ({}; LOD rows ρ = {})",
            file_name(&rep.file.path),
            fmt_rho(rho)
        ),
        x_label:
            "estimated error of the cut (FrameStats.estimated_error; 0: hollow, at the left edge)"
                .into(),
        y_label: "measured RMS error".into(),
        x_log: true,
        y_log: true,
        series: groups
            .into_iter()
            .enumerate()
            .map(|(i, (name, points))| Series {
                name,
                color: PALETTE[i % PALETTE.len()].into(),
                points,
                line: false,
            })
            .collect(),
    }
}

/// Writes `trade.json`, `trade.md`, `error_vs_time.svg` and `estimate_vs_measured.svg` into
/// `dir` (created if needed).
pub fn write_report(rep: &TradeReport, dir: &Path) -> Result<(), AccuracyError> {
    let io = |path: PathBuf| move |source| AccuracyError::Io { path, source };
    std::fs::create_dir_all(dir).map_err(io(dir.to_path_buf()))?;
    let json = serde_json::to_string_pretty(rep)
        .map_err(|e| AccuracyError::Options(format!("report does not serialise: {e}")))?;
    for (name, text) in [
        ("trade.json", json),
        ("trade.md", markdown(rep)),
        ("error_vs_time.svg", error_vs_time_plot(rep).to_svg()),
        ("estimate_vs_measured.svg", estimate_plot(rep).to_svg()),
    ] {
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(io(p.clone()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    //! Metrics, and the numerical-stability cases of issue 6 (DESIGN.md §5), each with its
    //! expected outcome asserted. End-to-end cases over the binaries are in tests/accuracy.rs.

    use super::*;
    use crate::backend::cpu;
    use crate::pagetable::BlockPool;
    use crate::store::{load_level, write_analytic_volume, BrickStore};
    use volt_format::page_table::DeviceGeometry;
    use volt_format::Geometry;

    fn img(w: u32, h: u32, f: impl Fn(u32, u32) -> [f32; 3]) -> Image {
        let mut im = Image::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let c = f(x, y);
                let i = ((y * w + x) * 4) as usize;
                im.rgba[i..i + 4].copy_from_slice(&[c[0], c[1], c[2], 1.0]);
            }
        }
        im
    }

    #[test]
    fn metrics_of_known_differences() {
        let a = img(16, 9, |x, y| {
            [0.8 * x as f32 / 16.0, 0.8 * y as f32 / 9.0, 0.5]
        });
        let m = compare(&a, &a).unwrap();
        assert_eq!(m.psnr_db, None);
        assert_eq!((m.max_abs, m.rms), (0.0, 0.0));
        assert!((m.ssim - 1.0).abs() < 1e-12, "{}", m.ssim);
        // every channel off by 0.1: MSE 0.01, PSNR exactly 20 dB
        let b = img(16, 9, |x, y| {
            [0.8 * x as f32 / 16.0 + 0.1, 0.8 * y as f32 / 9.0 + 0.1, 0.6]
        });
        let m = compare(&a, &b).unwrap();
        assert!((m.psnr_db.unwrap() - 20.0).abs() < 1e-4, "{m:?}");
        assert!((m.max_abs - 0.1).abs() < 1e-6 && (m.rms - 0.1).abs() < 1e-6);
        // a uniform shift keeps the structure: SSIM near 1, noise lowers it
        assert!(m.ssim > 0.9, "{m:?}");
        let noisy = img(16, 9, |x, y| {
            let h = (u64::from(x) * 0x9E37_79B9 + u64::from(y) * 0x85EB_CA6B)
                .wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
            let n = (h >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
            [0.8 * x as f32 / 16.0 + 0.3 * n, 0.8 * y as f32 / 9.0, 0.5]
        });
        let mn = compare(&a, &noisy).unwrap();
        assert!(
            mn.ssim < 0.99 && mn.ssim > 0.0 && mn.psnr_db.is_some(),
            "{mn:?}"
        );
        // 1×1 images work; sizes must match; NaN is infinitely wrong
        let one = img(1, 1, |_, _| [0.2, 0.2, 0.2]);
        assert_eq!(compare(&one, &one).unwrap().ssim, 1.0);
        assert!(compare(&one, &a).is_err());
        let nan = img(1, 1, |_, _| [f32::NAN, 0.2, 0.2]);
        let m = compare(&one, &nan).unwrap();
        assert_eq!(m.max_abs, f64::INFINITY);
        assert_eq!(m.ssim, 0.0);
    }

    #[test]
    fn rank_correlation_and_pareto() {
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(spearman(&x, &[10.0, 20.0, 30.0, 40.0, 1e9]), Some(1.0));
        assert_eq!(spearman(&x, &[5.0, 4.0, 3.0, 2.0, 1.0]), Some(-1.0));
        // ties share ranks
        let r = ranks(&[3.0, 1.0, 3.0, 2.0]);
        assert_eq!(r, vec![3.5, 1.0, 3.5, 2.0]);
        assert_eq!(spearman(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]), None);
        assert_eq!(spearman(&[1.0, 2.0], &[1.0, 2.0]), None);
        let p = pareto_front(&[
            (1.0, 5.0),
            (2.0, 1.0),
            (3.0, 1.0),
            (1.0, 6.0),
            (f64::NAN, 0.0),
        ]);
        assert_eq!(p, vec![true, true, false, false, false]);
    }

    #[test]
    fn knob_parsing() {
        let k = KnobSweep::parse("early-termination=off,0.99").unwrap();
        assert_eq!(k.knob, Knob::EarlyTermination);
        assert_eq!(k.values, vec![None, Some(0.99)]);
        assert!(KnobSweep::parse("step=0").is_err());
        assert!(KnobSweep::parse("brick=32").is_err());
        assert!(KnobSweep::parse("cache").is_err());
        assert!(KnobSweep::parse("early-termination=1.5").is_err());
    }

    /// Constant value 1 everywhere.
    fn constant(dir: &Path, name: &str, dims: [u64; 3], brick: u32) -> PathBuf {
        let p = dir.join(name);
        write_analytic_volume(&p, dims, brick, DType::F32, |_, _| 1.0).unwrap();
        p
    }

    /// Opacity of one ray along +z through the middle of a constant slab file, with a LUT of
    /// constant opacity `p` per `unit` voxels, step `step`.
    fn slab_opacity(
        path: &Path,
        p: f32,
        unit: f64,
        step: f64,
        reference: bool,
    ) -> (f64, RenderStats) {
        let map = MappedFile::open(path).unwrap();
        let index = VoltIndex::parse(map.bytes()).unwrap();
        let dg = DeviceGeometry::new(&index.geometry).unwrap();
        let mut pool = BlockPool::new(
            crate::session::cache_grid(
                index.bricks.len() as u64,
                volt_format::page_table::MAX_BLOCKS,
            )
            .unwrap(),
        )
        .unwrap();
        let mut store = BrickStore::for_pool(&index, &pool);
        let (pt, _) = load_level(&mut store, &mut pool, &index, map.bytes(), 0, |e| {
            e.kind == BrickKind::Empty
        })
        .unwrap();
        let mut params = RenderParams::new(1, 1, vec![[1.0, 1.0, 1.0, p]; 4], (0.0, 2.0));
        params.step = step;
        params.unit_length = unit;
        params.early_termination = None;
        params.reference = reference;
        let d = index.meta.dims;
        let o = [d[0] as f64 / 2.0, d[1] as f64 / 2.0, -3.0];
        let (im, st) = cpu::render(&params, &pt, &dg, &store, |_, _| (o, [0.0, 0.0, 1.0])).unwrap();
        (f64::from(im.rgba[0]), st)
    }

    use crate::backend::RenderStats;

    /// DESIGN.md §5: a homogeneous slab gives `1 − e^(−σL)` for any step. Expected: per-step
    /// opacities from 1e-8 to 1 with up to 10⁶ steps per ray stay within 1e-4 relative of
    /// `1 − e^(−σL)` for σL up to 50, in the f32 path and the f64 (reference) path; an opaque
    /// step gives exactly 1.
    #[test]
    fn slab_opacity_at_the_extremes() {
        let dir = tempfile::tempdir().unwrap();
        // 16³ bricks (12-voxel cores): the ray crosses 9 brick faces.
        let path = constant(dir.path(), "slab.volt", [2, 2, 100], 16);
        let len = 100.0f64;
        let cases: [(f32, u64); 13] = [
            (1e-8, 1_000_000),
            (1e-7, 1_000_000),
            (1e-6, 1_000_000),
            (5e-5, 1_000_000),
            (1e-4, 10_000),
            (1e-4, 500_000),
            (1e-2, 100),
            (1e-2, 4_975),
            (0.1, 474),
            (0.5, 72),
            (0.9, 21),
            (0.999, 7),
            (1.0, 10),
        ];
        for (p, steps) in cases {
            let step = len / steps as f64;
            // unit length = step: the LUT opacity is the opacity per step
            let sigma_l = -(steps as f64) * f64::from(p).ln_1p().max(-f64::MAX);
            let want = if p == 1.0 { 1.0 } else { -(-sigma_l).exp_m1() };
            assert!(
                sigma_l <= 50.0 || p == 1.0,
                "case out of range: σL {sigma_l}"
            );
            for reference in [false, true] {
                let (got, st) = slab_opacity(&path, p, step, step, reference);
                let rel = (got - want).abs() / want;
                assert!(
                    rel <= 1e-4,
                    "p {p:e}, {steps} steps (σL {sigma_l:.3}), reference {reference}: got {got}, want {want} (rel {rel:.2e})"
                );
                assert_eq!(st.nan_pixels, 0);
                if p < 1.0 {
                    // every step sampled (±1 for the clipped last segment)
                    assert!(
                        st.samples.abs_diff(steps) <= 1,
                        "{} samples for {steps}",
                        st.samples
                    );
                }
            }
        }
    }

    /// A resolved session of `scene_json` over `path`, rendering frame 0.
    fn render_scene(
        path: &Path,
        scene_json: &str,
        setting: Option<Setting>,
        reference: bool,
    ) -> (Image, FrameStats) {
        let scene = Scene::from_json_str(scene_json, ".").unwrap();
        let mut s0 = Setting::from_scene(&scene);
        if let Some(s) = setting {
            s0 = s;
        }
        let mut s = session_for(path, &scene, &s0, reference, None, TradeBackend::Cpu).unwrap();
        let cam = s.scene.camera.camera_at(0);
        s.render_camera(&cam, 0).unwrap()
    }

    /// No NaN and no value outside [0, 1] anywhere in the image.
    fn assert_clean(im: &Image, st: &FrameStats, what: &str) {
        assert_eq!(st.render.nan_pixels, 0, "{what}: NaN pixels");
        if let Some(v) = im
            .rgba
            .iter()
            .find(|v| !(v.is_finite() && (-1e-6..=1.0 + 1e-5).contains(*v)))
        {
            panic!("{what}: pixel value {v}");
        }
    }

    /// White at value 1, opacity 0.05 per voxel everywhere: a pixel's red is its opacity.
    const OPAQUE_TF: &str = r#""transfer_function": {"colormap": "grayscale", "range": [0, 1], "opacity": [[0, 0.05], [1, 0.05]]}"#;

    /// Extents 1×1×1, 1×1×N, 2×2×2, prime 251×241×239 and the ocean's 3602×2394×80 shape
    /// scaled down ÷8, bricks 16 to 256. Expected: every render finite, rays hit the volume,
    /// the reference (level 0) image is the same whatever the brick size (the sample grid is
    /// global to the ray), and an axis-aligned orthographic centre ray through a constant
    /// volume gives the slab opacity `1 − 0.95^depth` within 1e-4.
    #[test]
    fn odd_extents_and_brick_sizes() {
        let dir = tempfile::tempdir().unwrap();
        let shapes: [([u64; 3], &[u32]); 5] = [
            ([1, 1, 1], &[16, 64, 256]),
            ([1, 1, 37], &[16, 32, 128]),
            ([2, 2, 2], &[16, 256]),
            ([451, 300, 10], &[16, 64]),
            ([251, 241, 239], &[32, 128]),
        ];
        for (dims, bricks) in shapes {
            let c = dims.map(|d| d as f64 / 2.0);
            let ortho = format!(
                r#"{{"image": {{"width": 33, "height": 33}}, {OPAQUE_TF}, "camera": {{"position": [{}, {}, {}], "look_at": [{}, {}, 0], "up": [0, 1, 0], "orthographic": {}}}}}"#,
                c[0],
                c[1],
                dims[2] as f64 + 10.0,
                c[0],
                c[1],
                1.2 * dims[0].max(dims[1]) as f64
            );
            // odd sizes: the centre pixel's ray goes through the volume's centre (a 1-voxel needle
            // can fall between pixel centres otherwise)
            let persp = format!(r#"{{"image": {{"width": 25, "height": 21}}, {OPAQUE_TF}}}"#);
            let mut first: Option<Image> = None;
            for &b in bricks {
                let p = constant(
                    dir.path(),
                    &format!("c{}x{}x{}-{b}.volt", dims[0], dims[1], dims[2]),
                    dims,
                    b,
                );
                let what = format!("{dims:?} brick {b}");
                let (im, st) = render_scene(&p, &ortho, None, true);
                assert_clean(&im, &st, &what);
                let want = 1.0 - 0.95f64.powf(dims[2] as f64);
                let got = f64::from(im.pixel(16, 16)[0]);
                assert!(
                    (got - want).abs() <= 1e-4 * want,
                    "{what}: centre {got}, want {want}"
                );
                match &first {
                    None => first = Some(im),
                    Some(f) => {
                        let d = f.max_abs_diff(&im);
                        assert!(
                            d <= 1e-6,
                            "{what}: reference differs from the first brick size by {d}"
                        );
                    }
                }
                let (im, st) = render_scene(&p, &persp, None, false);
                assert_clean(&im, &st, &format!("{what} (LOD)"));
                assert!(st.render.rays_hit > 0, "{what}: no ray hit");
            }
        }
    }

    /// More than 2³² voxels: 4097×1024×1025 (4.3·10⁹) with 64³ bricks. Expected: the voxel
    /// count, the brick grid, the last leaf's ranges and level-0 box, and the device
    /// geometry all come out exact (64-bit arithmetic), with no payload written.
    #[test]
    fn geometry_past_32_bits() {
        let dims = [4097u64, 1024, 1025];
        let g = Geometry::new(dims, 64, 2).unwrap();
        assert_eq!(g.voxel_count(), 4097 * 1024 * 1025);
        assert!(g.voxel_count() > 1 << 32);
        let l0 = &g.levels[0];
        assert_eq!(l0.bricks, [69, 18, 18]);
        let last = l0.first_node + l0.brick_count() as u32 - 1;
        let r = g.node_fine_range(last);
        assert_eq!([r[0].end, r[1].end, r[2].end], dims);
        let dg = DeviceGeometry::new(&g).unwrap();
        let coord = g.nodes[last as usize].coord;
        let (lo, hi) = crate::backend::leaf_box(&dg, 0, coord);
        assert_eq!(hi, dims.map(|d| d as f64));
        assert_eq!(lo, [68.0 * 60.0, 17.0 * 60.0, 17.0 * 60.0]);
        // every level's bricks cover its extent
        for lv in &g.levels {
            for a in 0..3 {
                assert_eq!(lv.bricks[a], lv.dims[a].div_ceil(60));
            }
        }
        // a byte offset of the last voxel needs 64 bits
        let last_offset = (g.voxel_count() - 1) * 4;
        assert!(last_offset > u32::MAX as u64);
    }

    /// All-missing volume, constant volume, a single valid voxel. Expected: the all-missing
    /// volume (no value range: the transfer function falls back to [0, 1]) renders the
    /// background only; the constant volume is exact (see above); a single valid voxel is invisible (each
    /// sample touching a missing voxel is missing) unless a missing colour is set, and no
    /// render has a NaN pixel.
    #[test]
    fn degenerate_volumes() {
        let dir = tempfile::tempdir().unwrap();
        let none = dir.path().join("none.volt");
        write_analytic_volume(&none, [20, 20, 20], 16, DType::F32, |_, _| f64::NAN).unwrap();
        // Without a value range the renderer (like `volt-render`) falls back to [0, 1].
        let tf =
            r#"{"image": {"width": 16, "height": 16}, "transfer_function": {"range": [0, 1]}}"#;
        let plain = r#"{"image": {"width": 16, "height": 16}}"#;
        for (scene, reference) in [(tf, false), (tf, true), (plain, false)] {
            let (im, st) = render_scene(&none, scene, None, reference);
            assert_clean(&im, &st, "all missing");
            assert!(
                im.rgba.chunks_exact(4).all(|p| p == [0.0, 0.0, 0.0, 1.0]),
                "all missing: not background"
            );
        }
        let one = dir.path().join("one.volt");
        write_analytic_volume(&one, [8, 8, 8], 16, DType::F32, |_, i| {
            if i == [3, 3, 3] {
                1.0
            } else {
                f64::NAN
            }
        })
        .unwrap();
        let look = r#""camera": {"position": [3.5, 3.5, 40], "look_at": [3.5, 3.5, 0], "up": [0, 1, 0], "orthographic": 4}"#;
        let plain = format!(r#"{{"image": {{"width": 9, "height": 9}}, {OPAQUE_TF}, {look}}}"#);
        let (im, st) = render_scene(&one, &plain, None, true);
        assert_clean(&im, &st, "single voxel");
        assert!(st.render.missing_samples > 0);
        assert!(
            im.rgba.chunks_exact(4).all(|p| p == [0.0, 0.0, 0.0, 1.0]),
            "single voxel: visible without a missing colour"
        );
        let red = format!(
            r#"{{"image": {{"width": 9, "height": 9}}, {OPAQUE_TF}, {look}, "missing": {{"color": [1, 0, 0, 0.5]}}}}"#
        );
        let (im, st) = render_scene(&one, &red, None, true);
        assert_clean(&im, &st, "single voxel, missing colour");
        assert!(
            im.pixel(4, 4)[0] > 0.5,
            "missing colour not drawn: {:?}",
            im.pixel(4, 4)
        );
    }

    /// Cameras inside the volume, on a face, 10⁶ volume sizes away; exactly axis-aligned and
    /// grazing rays; 1e-3° and 170° fields of view; 1×1 and 8192×8192 images. Expected: no
    /// NaN; the centre ray of the inside, face and far cameras (exactly along +x) gives the
    /// slab opacity of the path it crosses (16, 32 and 32 voxels) within 1e-4 relative, in
    /// the f32 path and the reference path.
    #[test]
    fn extreme_cameras_and_images() {
        let dir = tempfile::tempdir().unwrap();
        let p = constant(dir.path(), "c32.volt", [32, 32, 32], 16);
        let slab = |n: f64| 1.0 - 0.95f64.powf(n);
        let cam = |pos: [f64; 3], at: [f64; 3], fov: f64, w: u32, h: u32| {
            format!(
                r#"{{"image": {{"width": {w}, "height": {h}}}, {OPAQUE_TF}, "camera": {{"position": {pos:?}, "look_at": {at:?}, "up": [0, 0, 1], "fov_y_deg": {fov}}}}}"#
            )
        };
        let far = 32.0 * 1e6;
        let far_fov = 2.0 * (20.0f64 / far).atan().to_degrees();
        for (what, pos, fov, want) in [
            ("inside", [16.0, 16.0, 16.0], 60.0, slab(16.0)),
            ("on a face", [0.0, 16.0, 16.0], 60.0, slab(32.0)),
            (
                "1e6 sizes away",
                [16.0 - far, 16.0, 16.0],
                far_fov,
                slab(32.0),
            ),
        ] {
            for reference in [false, true] {
                let s = cam(pos, [40.0, 16.0, 16.0], fov, 33, 33);
                let (im, st) = render_scene(&p, &s, None, reference);
                assert_clean(&im, &st, what);
                let got = f64::from(im.pixel(16, 16)[0]);
                assert!(
                    (got - want).abs() <= 1e-4 * want,
                    "{what} (reference {reference}): centre {got}, want {want}"
                );
            }
        }
        // grazing: rays in the plane of a face (z = 32) and just inside it
        for z in [32.0, 32.0 - 1e-9, 32.0 + 1e-9] {
            let s = format!(
                r#"{{"image": {{"width": 17, "height": 17}}, {OPAQUE_TF}, "camera": {{"position": [-10, 16, {z}], "look_at": [40, 16, {z}], "up": [0, 0, 1], "orthographic": 1e-6}}}}"#
            );
            let (im, st) = render_scene(&p, &s, None, false);
            assert_clean(&im, &st, &format!("grazing z = {z}"));
        }
        // a slightly tilted grazing perspective view along the top face
        let s = cam([-50.0, 16.0, 32.0 + 1e-7], [40.0, 16.5, 32.0], 10.0, 31, 31);
        let (im, st) = render_scene(&p, &s, None, false);
        assert_clean(&im, &st, "tilted grazing");
        // fields of view and image sizes (odd sizes: the centre ray, through the volume's
        // centre, is a pixel's)
        for (fov, w, h) in [
            (1e-3, 15, 15),
            (170.0, 15, 15),
            (30.0, 1, 1),
            (30.0, 8191, 1),
            (30.0, 1, 8191),
        ] {
            let s = cam([16.0, -60.0, 30.0], [16.0, 16.0, 16.0], fov, w, h);
            let (im, st) = render_scene(&p, &s, None, false);
            assert_clean(&im, &st, &format!("fov {fov}, {w}×{h}"));
            assert!(st.render.rays_hit > 0, "fov {fov}, {w}×{h}: no ray hit");
        }
    }

    /// An 8192×8192 image (6.7·10⁷ rays, 1 GiB of f32 RGBA). Expected: no NaN, and the rays
    /// that see the (small, distant) volume hit it.
    #[test]
    fn image_8192_square() {
        let dir = tempfile::tempdir().unwrap();
        let p = constant(dir.path(), "c8.volt", [8, 8, 8], 16);
        let s = format!(
            r#"{{"image": {{"width": 8192, "height": 8192}}, {OPAQUE_TF}, "camera": {{"position": [4, -400, 4], "look_at": [4, 4, 4], "up": [0, 0, 1], "fov_y_deg": 40}}}}"#
        );
        let (im, st) = render_scene(&p, &s, None, false);
        assert_eq!((im.width, im.height), (8192, 8192));
        assert_clean(&im, &st, "8192²");
        assert!(st.render.rays_hit > 1000, "{} rays hit", st.render.rays_hit);
    }

    /// The quantised-file twin decodes to exactly what the store makes of the quantised file.
    #[test]
    fn twin_matches_store_decoding() {
        let dir = tempfile::tempdir().unwrap();
        let q = dir.path().join("q.volt");
        write_analytic_volume(&q, [20, 18, 16], 16, DType::U16, |_, i| {
            (i[0] * 300 + i[1] * 7 + i[2]) as f64
        })
        .unwrap();
        // mark it quantised (value = code · 0.5 − 3)
        let map = MappedFile::open(&q).unwrap();
        let index = VoltIndex::parse(map.bytes()).unwrap();
        let q2 = dir.path().join("q2.volt");
        let w = VoltWriter::create(&q2, index.geometry.clone(), DType::U16, true).unwrap();
        for n in 0..index.bricks.len() as u32 {
            let e = index.bricks[n as usize];
            w.write_brick(n, e.kind, e.codec, e.stats, index.payload(map.bytes(), n))
                .unwrap();
        }
        let mut meta = index.meta.clone();
        meta.quantization = Some(volt_format::Quantization {
            scale: 0.5,
            offset: -3.0,
            max_error: 0.25,
            missing_code: None,
        });
        w.finish(&meta).unwrap();
        let twin = dir.path().join("twin.volt");
        dequantized_twin(&q2, &twin).unwrap();
        let load = |p: &Path| {
            let map = MappedFile::open(p).unwrap();
            let index = VoltIndex::parse(map.bytes()).unwrap();
            let mut pool = BlockPool::new([4, 4, 4]).unwrap();
            let mut store = BrickStore::for_pool(&index, &pool);
            let (pt, _) =
                load_level(&mut store, &mut pool, &index, map.bytes(), 0, |_| false).unwrap();
            (store, pt, index)
        };
        let (a, pa, ia) = load(&q2);
        let (b, pb, ib) = load(&twin);
        assert_eq!(pa, pb);
        for blk in 0..a.capacity() {
            assert_eq!(a.block(blk), b.block(blk), "block {blk}");
        }
        // statistics in value units in the twin
        let n = ia.geometry.levels[0].first_node as usize;
        assert_eq!(ib.bricks[n].stats.min, ia.bricks[n].stats.min * 0.5 - 3.0);
        assert!(ib.meta.quantization.is_none());
    }
}
