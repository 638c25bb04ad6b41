//! `volt-render FILE -o PATTERN`: the frame loop with outputs, stats, resume and shards.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use volt_format::Output;
use volt_render::backend::cuda;
use volt_render::frames::{self, OutputPattern, Shard};

use super::scene_args::SceneArgs;
use volt_render::scene::{RefinementMode, Scene, SceneError};
use volt_render::session::{render_params, CpuBackend, Session, SessionOptions, Volume};

/// Longest over shortest world voxel edge above which a render warns that the axes'
/// units probably differ: well above the anisotropy of CT and microscopy stacks (slices up
/// to ~10× the pixel size), well below that of degrees against metres (~100).
const ANISOTROPY_WARNING: f64 = 20.0;

/// When to draw a progress bar.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ProgressMode {
    /// A bar on a terminal, plain lines otherwise.
    Auto,
    /// Always a bar.
    Always,
    /// Nothing.
    Never,
}

/// Which ray caster.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendChoice {
    /// CUDA when a driver, a GPU and NVRTC are found, else the CPU (with a warning).
    Auto,
    /// The CPU reference backend.
    Cpu,
    /// CUDA; fails when no GPU can be used.
    Cuda,
}

/// Render a .volt file.
#[derive(clap::Args, Debug)]
pub struct Render {
    /// The .volt file.
    #[arg(required = true)]
    pub file: Option<PathBuf>,
    /// Output: one file (view.png) or a numbered pattern (out/frame_%04d.png) for several frames.
    #[arg(short, long, required = true)]
    pub output: Option<String>,
    /// Scene file and overrides.
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Backend.
    #[arg(long, value_enum, default_value_t = BackendChoice::Auto)]
    pub backend: BackendChoice,
    /// GPUs to render on: `all` or ordinals `0,1,…` (after CUDA_VISIBLE_DEVICES); frames go to
    /// whichever GPU is free, each with its own brick cache.
    #[arg(long)]
    pub devices: Option<String>,
    /// Frames to render: A..B, A..=B, A.. or A.
    #[arg(long)]
    pub frames: Option<String>,
    /// Render shard I of N (0-based); default from SLURM_ARRAY_TASK_ID/COUNT when set.
    #[arg(long)]
    pub shard: Option<String>,
    /// Brick cache size in MiB (N = cache / brick size).
    #[arg(long)]
    pub cache: Option<u64>,
    /// Uploads per frame (M).
    #[arg(long)]
    pub uploads: Option<u32>,
    /// Refinement: converged per frame, or capped operations per frame.
    #[arg(long)]
    pub capped_ops: Option<usize>,
    /// Do not refine voxels that project under this many pixels.
    #[arg(long)]
    pub pixel_error: Option<f64>,
    /// Sample step in voxels of the sampled level (at least 1/1024).
    #[arg(long)]
    pub step: Option<f64>,
    /// Early ray termination: stop a ray once its opacity exceeds this (default 0.99, i.e. 1 %
    /// transmittance left), or `off`.
    #[arg(long)]
    pub early_termination: Option<String>,
    /// Ground truth: level 0 only, f64, no early termination (use with a fine --step).
    #[arg(long)]
    pub reference: bool,
    /// Also write 32-bit float RGBA images (.npy) by this pattern.
    #[arg(long)]
    pub float_output: Option<String>,
    /// Per-frame statistics as JSON lines (appended with --resume, else the file is replaced).
    #[arg(long)]
    pub stats: Option<PathBuf>,
    /// Skip frames already complete: a PNG that decodes whole at this run's size (and, with
    /// --float-output, its whole float image). Refused when the earlier run's provenance
    /// sidecar records other settings (size, camera path, scene, input…).
    #[arg(long)]
    pub resume: bool,
    /// Replace existing frames (without it, existing frames are an error unless --resume).
    #[arg(long)]
    pub force: bool,
    /// Progress display.
    #[arg(long, value_enum, default_value_t = ProgressMode::Auto)]
    pub progress: ProgressMode,
    /// Converged (batch) frames: decode the bricks of the next N frames on a background thread
    /// while the current one renders, or `off`. Frames are byte-identical either way.
    #[arg(long, default_value = "off")]
    pub prefetch: String,
    /// CUDA backend, converged frames: update the next frame's cut and queue its uploads
    /// while the GPU renders the current one (`off`: one after the other). Frames are
    /// byte-identical either way.
    #[arg(long, value_enum, default_value_t = Toggle::On)]
    pub overlap: Toggle,
}

/// `on` or `off`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Toggle {
    /// Enabled.
    On,
    /// Disabled.
    Off,
}

/// `--prefetch N|off` as a depth (0 = off).
fn prefetch_depth(s: &str) -> anyhow::Result<usize> {
    if s == "off" {
        return Ok(0);
    }
    s.parse()
        .with_context(|| format!("--prefetch must be a number of frames or off, got {s:?}"))
}

/// Builds the scene from the file (or defaults) and the command-line overrides.
fn build_scene(r: &Render) -> anyhow::Result<Scene> {
    let mut scene = r.scene.scene()?;
    let q = &mut scene.quality;
    if let Some(p) = r.pixel_error {
        q.pixel_error = p;
    }
    if let Some(s) = r.step {
        q.step = s;
    }
    if let Some(e) = &r.early_termination {
        q.early_termination = if e == "off" {
            None
        } else {
            Some(e.parse().with_context(|| {
                format!("--early-termination must be a number or off, got {e:?}")
            })?)
        };
    }
    if let Some(c) = r.cache {
        q.cache_mib = Some(c);
    }
    if let Some(u) = r.uploads {
        q.uploads_per_frame = Some(u);
    }
    if r.capped_ops.is_some() {
        q.mode = RefinementMode::Capped;
    }
    // A value that came from a flag is reported as the flag, not as the scene field it
    // overrides (`--cache 0`, not `<scene>: quality.cache_mib`).
    let flags: [(&str, &str, Option<String>); 5] = [
        (
            "quality.pixel_error",
            "--pixel-error",
            r.pixel_error.map(|v| v.to_string()),
        ),
        ("quality.step", "--step", r.step.map(|v| v.to_string())),
        (
            "quality.early_termination",
            "--early-termination",
            r.early_termination.clone(),
        ),
        (
            "quality.cache_mib",
            "--cache",
            r.cache.map(|v| v.to_string()),
        ),
        (
            "quality.uploads_per_frame",
            "--uploads",
            r.uploads.map(|v| v.to_string()),
        ),
    ];
    if let Err(e) = scene.validate() {
        if let SceneError::Invalid { field, message, .. } = &e {
            if let Some((_, flag, Some(v))) = flags.iter().find(|(f, _, _)| f == field) {
                bail!("{flag} {v}: {message}");
            }
        }
        return Err(e.into());
    }
    Ok(scene)
}

/// Refuses an output path whose extension is not `.ext` (any case).
fn check_extension(path: &Path, flag: &str, ext: &str, format: &str) -> anyhow::Result<()> {
    let ok = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case(ext));
    if !ok {
        bail!(
            "{flag} {}: the file name must end in .{ext} ({format} is what is written)",
            path.display()
        );
    }
    Ok(())
}

fn progress_bar(mode: ProgressMode, n: u64) -> Option<indicatif::ProgressBar> {
    let on = match mode {
        ProgressMode::Always => true,
        ProgressMode::Auto => std::io::stderr().is_terminal(),
        ProgressMode::Never => false,
    };
    on.then(|| {
        let pb = indicatif::ProgressBar::new(n);
        pb.set_style(
            indicatif::ProgressStyle::with_template(
                "frames [{elapsed_precise}] {wide_bar} {pos}/{len} eta {eta}",
            )
            .expect("template"),
        );
        pb
    })
}

/// The provenance settings whose change changes the frames: those that differ between an
/// earlier run's sidecar `old` and this run's `new`, as `name: old then, new now`. Settings
/// that leave frames byte-identical (backend, prefetch, overlap, cache size) and which frames
/// are selected may change; a key absent from either sidecar (an older version's) is skipped.
fn resume_conflicts(old: &serde_json::Value, new: &serde_json::Value) -> Vec<String> {
    const SAME_FRAMES: [&str; 4] = ["backend", "prefetch", "overlap", "cache_bytes"];
    let mut out = Vec::new();
    let mut cmp = |name: String, a: Option<&serde_json::Value>, b: Option<&serde_json::Value>| {
        if let (Some(a), Some(b)) = (a, b) {
            if a != b {
                out.push(format!("{name}: {a} then, {b} now"));
            }
        }
    };
    for k in ["bytes", "tables_checksum"] {
        cmp(
            format!("input {k}"),
            old["input"].get(k),
            new["input"].get(k),
        );
    }
    // Not the scene file's or the output's name: the content and the frames' paths count.
    for k in ["scene_content", "float_output"] {
        cmp(k.to_string(), old.get(k), new.get(k));
    }
    if let (Some(a), Some(b)) = (old["settings"].as_object(), new["settings"].as_object()) {
        for (k, v) in b {
            if !SAME_FRAMES.contains(&k.as_str()) {
                cmp(k.clone(), a.get(k), Some(v));
            }
        }
    }
    out
}

impl Render {
    /// Whether frame `f` is complete for `--resume`: its PNG decodes whole at this run's size
    /// and, with a float output, that file is there whole too.
    fn frame_complete(
        &self,
        pattern: &OutputPattern,
        float_pattern: &Option<OutputPattern>,
        r: &volt_render::scene::ResolvedScene,
        f: usize,
    ) -> bool {
        frames::is_complete_png(&pattern.path(f), r.width, r.height)
            && float_pattern
                .as_ref()
                .is_none_or(|fp| frames::is_complete_npy(&fp.path(f), r.width, r.height))
    }

    /// Runs the render; returns the exit code (1 when any frame failed).
    pub fn run(&self) -> anyhow::Result<i32> {
        let file = self.file.as_ref().context("a .volt file is required")?;
        let output = self.output.as_ref().context("-o OUTPUT is required")?;
        let pattern = OutputPattern::parse(output)?;
        let float_pattern = self
            .float_output
            .as_deref()
            .map(OutputPattern::parse)
            .transpose()?;
        // The writers pick no format from the name: a frame is PNG and a float image .npy
        // whatever the path says, so a path that names another format would mislabel it.
        check_extension(&pattern.path(0), "-o", "png", "PNG")?;
        if let Some(fp) = &float_pattern {
            check_extension(&fp.path(0), "--float-output", "npy", "NumPy .npy")?;
        }
        let scene = build_scene(self)?;
        let vol = Volume::open(file)?;
        let meta = &vol.index.meta;
        let data_range = meta.value_range.map(|[a, b]| (a, b)).unwrap_or((0.0, 1.0));
        let bbox = scene
            .volume
            .world_bbox(meta.dims, meta.spacing, meta.origin);
        // Axes in different units (NetCDF degrees against metres) draw a needle or a sheet;
        // say so, unless the scene or the flags chose the geometry.
        let (ratio, long, short) = scene.volume.anisotropy(meta.spacing);
        if ratio > ANISOTROPY_WARNING && scene.volume == volt_render::scene::Volume::default() {
            let axis = |a: usize| ["x", "y", "z"][a];
            // The source's units where ingest recorded them (NetCDF coordinates).
            let unit = |a: usize| {
                meta.axes
                    .as_ref()
                    .and_then(|x| x[axis(a)]["units"].as_str())
                    .map_or(String::new(), |u| format!(" {u}"))
            };
            eprintln!(
                "volt-render: warning: {} has voxels {ratio:.0}× longer along {} than along {} \
                 (spacing {}{} against {}{}), as when axes are in different units (degrees, \
                 metres): the picture may be a needle or a sheet. --spacing 1,1,1 draws voxels \
                 as cubes; --exaggeration Z stretches z (scene: volume.spacing_override, \
                 volume.vertical_exaggeration)",
                file.display(),
                axis(long),
                axis(short),
                meta.spacing[long],
                unit(long),
                meta.spacing[short],
                unit(short),
            );
        }
        let resolved = scene.resolve(data_range, bbox)?;
        // Before any work: a size within the limits (65536²) may still need more memory
        // than the host can give, which would otherwise abort mid-frame.
        volt_render::image::check_frame_memory(
            resolved.width,
            resolved.height,
            float_pattern.is_some(),
        )?;
        let total = resolved.camera.frames();
        let range = match &self.frames {
            Some(s) => frames::parse_range(s, total)?,
            None => 0..total,
        };
        // One selected frame may go to a plain file name; several need a number in the name.
        if range.len() > 1 && !pattern.is_numbered() {
            return Err(frames::FramesError::NeedsPattern {
                frames: range.len(),
                pattern: output.clone(),
            }
            .into());
        }
        let shard = match &self.shard {
            Some(s) => Shard::parse(s)?,
            None => Shard::from_env(|k| std::env::var(k).ok())?.unwrap_or(Shard::ALL),
        };
        let mine = frames::shard_frames(range, shard);
        // Refuse to overwrite complete frames by accident; --resume skips them, --force redoes them.
        let todo: Vec<usize> = mine
            .iter()
            .copied()
            .filter(|&f| {
                !(self.resume && self.frame_complete(&pattern, &float_pattern, &resolved, f))
            })
            .collect();
        if !self.resume && !self.force {
            if let Some(f) = todo.iter().find(|&&f| pattern.path(f).exists()) {
                bail!(
                    "{} exists (use --resume to skip complete frames or --force to replace them)",
                    pattern.path(*f).display()
                );
            }
        }
        let patterns: Vec<&OutputPattern> = std::iter::once(&pattern)
            .chain(float_pattern.as_ref())
            .collect();
        for p in todo
            .iter()
            .flat_map(|&f| patterns.iter().map(move |pat| pat.path(f)))
        {
            if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating output folder {}", dir.display()))?;
            }
            // A frame path that cannot be written (a directory, a device, the input) is an
            // error now, not after the first frame has rendered.
            Output::prepare(&p, true, &[file.as_path()])?;
        }
        let q = &resolved.quality;
        let params = render_params(&resolved, meta.spacing, self.reference);
        let use_cuda = match self.backend {
            BackendChoice::Cpu => false,
            BackendChoice::Cuda => true,
            BackendChoice::Auto => match cuda::available() {
                Ok(_) => true,
                Err(why) => {
                    eprintln!(
                        "volt-render: warning: CUDA not usable ({why}); rendering on the CPU"
                    );
                    false
                }
            },
        };
        // Defaults: 4 GiB of GPU memory, or 1 GiB of host memory for the CPU backend.
        let default_cache_mib = if use_cuda { 4096 } else { 1024 };
        let prefetch = prefetch_depth(&self.prefetch)?;
        if prefetch > 0 && (q.mode == RefinementMode::Capped || self.reference) {
            eprintln!(
                "volt-render: warning: --prefetch works with converged frames only (not with \
                 capped refinement or --reference); ignored here"
            );
        }
        let opts = SessionOptions {
            cache_bytes: q.cache_mib.unwrap_or(default_cache_mib) << 20,
            uploads: q.uploads_per_frame.map(|u| u as usize),
            capped_ops: self.capped_ops.unwrap_or(64),
            reference: self.reference,
        };
        // The scene as rendered (file and flags); the cache size leaves frames unchanged.
        let mut scene_content = serde_json::to_value(&scene)?;
        scene_content["quality"]["cache_mib"] = serde_json::Value::Null;
        let provenance = serde_json::json!({
            "tool": format!("volt-render {}", env!("CARGO_PKG_VERSION")),
            "input": {
                "path": file, "bytes": vol.index.header.file_len,
                "tables_checksum": format!("{:016x}", vol.index.header.tables_checksum),
                "source": meta.provenance.source_name,
            },
            "scene": self.scene.scene, "output": output, "frames": mine, "shard": [shard.index, shard.count],
            "settings": {
                "size": [resolved.width, resolved.height], "step": q.step, "pixel_error": q.pixel_error,
                "early_termination": q.early_termination, "cache_bytes": opts.cache_bytes,
                "uploads": opts.uploads, "mode": format!("{:?}", q.mode), "reference": self.reference,
                "shading": resolved.shading.enabled, "transfer_function": resolved.transfer.name(),
                "range": resolved.transfer.range(), "backend": format!("{:?}", self.backend),
                "prefetch": prefetch,
                "overlap": self.overlap == Toggle::On,
            },
            "jitter": "none",
            // what the frames look like beyond the settings above, so that --resume can tell
            // a run of another camera path or transfer function (see resume_conflicts)
            "scene_content": scene_content, "float_output": self.float_output,
        });
        let dir0 = pattern.path(mine.first().copied().unwrap_or(0));
        let prov_name = frames::provenance_file(output, shard.index, shard.count);
        let prov_path = match dir0.parent().filter(|d| !d.as_os_str().is_empty()) {
            Some(d) => d.join(&prov_name),
            None => PathBuf::from(&prov_name),
        };
        if self.resume {
            // Frames of another run's settings must not be mixed in: refuse, naming them.
            if let Ok(text) = std::fs::read_to_string(&prov_path) {
                let old: serde_json::Value = serde_json::from_str(&text).with_context(|| {
                    format!(
                        "--resume: reading the earlier run's {}",
                        prov_path.display()
                    )
                })?;
                let diff = resume_conflicts(&old, &provenance);
                if !diff.is_empty() {
                    bail!(
                        "--resume: the frames beside {} were rendered with other settings ({}); \
                         rerun with those, or use --force (without --resume) to replace them",
                        prov_path.display(),
                        diff.join("; ")
                    );
                }
            }
        }
        let text = serde_json::to_string_pretty(&provenance)?;
        volt_render::image::write_atomic(&prov_path, |w| w.write_all(text.as_bytes()))?;

        let mut stats_out = match &self.stats {
            Some(p) => Some(std::io::BufWriter::new(
                std::fs::OpenOptions::new()
                    .create(true)
                    .write(true)
                    .append(self.resume)
                    .truncate(!self.resume)
                    .open(p)
                    .with_context(|| format!("opening stats file {}", p.display()))?,
            )),
            None => None,
        };
        if todo.is_empty() {
            eprintln!(
                "volt-render: nothing to do ({} frames of this shard already complete)",
                mine.len()
            );
            return Ok(0);
        }
        guard_frames(&todo.iter().map(|&f| pattern.path(f)).collect::<Vec<_>>());
        let pb = progress_bar(self.progress, todo.len() as u64);
        let failed = std::sync::atomic::AtomicUsize::new(0);
        let stats_out = std::sync::Mutex::new(stats_out.take());
        // Writes one frame's outputs (workers of several GPUs call this concurrently).
        let emit = |f: usize,
                    device: Option<usize>,
                    res: anyhow::Result<(
            volt_render::image::Image,
            volt_render::session::FrameStats,
        )>| {
            let res = res.and_then(|(img, mut st)| {
                st.device = device;
                for w in &st.warnings {
                    eprintln!("volt-render: warning: frame {f}: {w}");
                }
                if st.render.rays_hit == 0 {
                    eprintln!("volt-render: warning: frame {f}: the camera sees no part of the volume (background only)");
                }
                let p = pattern.path(f);
                img.write_png(&p).with_context(|| format!("writing {}", p.display()))?;
                if let Some(fp) = &float_pattern {
                    let q = fp.path(f);
                    img.write_npy(&q).with_context(|| format!("writing {}", q.display()))?;
                }
                if let Some(w) = stats_out.lock().expect("stats lock").as_mut() {
                    writeln!(w, "{}", serde_json::to_string(&st)?)?;
                    w.flush()?;
                }
                Ok(())
            });
            if let Err(e) = res {
                failed.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                eprintln!("volt-render: frame {f} failed: {e:#}");
            }
            if let Some(pb) = &pb {
                pb.inc(1);
            }
        };
        let devices = match &self.devices {
            Some(d) if use_cuda => {
                let visible = cuda::available().map(|i| i.device_count).unwrap_or(0);
                frames::parse_devices(d, visible)?
            }
            Some(_) => {
                bail!("--devices needs the CUDA backend (--backend cuda or auto with a GPU)")
            }
            None => vec![0],
        };
        if use_cuda {
            // CUDA_VISIBLE_DEVICES (honoured by the driver) chooses the GPUs; ordinal 0 is the
            // first visible one, which is what a Slurm task with one GPU gets. With several
            // devices, each has its own cache and session, and frames go to whichever is free:
            // converged frames do not depend on what a session rendered before, so the output
            // is byte-identical to a one-GPU run.
            let queue = frames::FrameQueue::new(todo.clone());
            let one = |d: usize, vol: Volume| -> anyhow::Result<()> {
                let gpu = cuda::Gpu::open(d).map_err(|e| {
                    anyhow::anyhow!(
                        "--backend cuda: device {d}: {e} (use --backend cpu, or auto to fall back)"
                    )
                })?;
                let max = gpu.info().max_block_grid(vol.index.geometry.brick);
                let mut s = Session::new(
                    vol,
                    resolved.clone(),
                    params.clone(),
                    &opts,
                    |v, g| cuda::CudaBackend::new(gpu, v, g),
                    max,
                )
                .map_err(|e| {
                    anyhow::anyhow!("device {d}: {e} (a smaller --cache may fit the GPU)")
                })?;
                s.set_prefetch(prefetch, todo.clone())?;
                // Each frame's successor is claimed before it renders, so that its cut and
                // uploads can be prepared while the GPU renders (Session::frame_then).
                // With several devices a frame claimed early waits for its device while
                // another may be idle: claim early only where it is paged ahead.
                let claim_early = self.overlap == Toggle::On
                    && q.mode != RefinementMode::Capped
                    && !self.reference;
                let mut next = queue.next();
                while let Some(f) = next {
                    next = if claim_early { queue.next() } else { None };
                    emit(
                        f,
                        self.devices.as_ref().map(|_| d),
                        s.frame_then(f, next).map_err(Into::into),
                    );
                    if !claim_early {
                        next = queue.next();
                    }
                }
                Ok(())
            };
            if devices.len() == 1 {
                one(devices[0], vol)?;
            } else {
                drop(vol);
                std::thread::scope(|sc| -> anyhow::Result<()> {
                    let handles: Vec<_> = devices
                        .iter()
                        .map(|&d| {
                            let one = &one;
                            sc.spawn(move || one(d, Volume::open(file)?))
                        })
                        .collect();
                    for h in handles {
                        h.join()
                            .map_err(|_| anyhow::anyhow!("a device worker panicked"))??;
                    }
                    Ok(())
                })?;
            }
        } else {
            let max = volt_format::page_table::MAX_BLOCKS;
            let mut s = Session::new(vol, resolved, params, &opts, CpuBackend::new, max)?;
            s.set_prefetch(prefetch, todo.clone())?;
            for &f in &todo {
                emit(f, None, s.frame(f).map_err(Into::into));
            }
        }
        let failed = failed.into_inner();
        if let Some(pb) = pb {
            pb.finish_and_clear();
        }
        let first = pattern.path(todo[0]);
        eprintln!(
            "volt-render: {} of {} frames written ({}{}), provenance {}",
            todo.len() - failed,
            todo.len(),
            first.display(),
            if todo.len() > 1 { " …" } else { "" },
            prov_path.display()
        );
        Ok(if failed > 0 { 1 } else { 0 })
    }
}

/// Render reference scenes on every available backend and compare them.
#[derive(clap::Args, Debug)]
pub struct Selftest {
    /// Fail (instead of reporting "skipped") when no CUDA device can be used.
    #[arg(long)]
    pub require_gpu: bool,
    /// Folder for the test volumes and images.
    #[arg(long, default_value = "volt-selftest")]
    pub dir: PathBuf,
}

impl Selftest {
    /// Runs the self-test; returns the exit code.
    pub fn run(&self) -> anyhow::Result<i32> {
        std::fs::create_dir_all(&self.dir)
            .with_context(|| format!("creating {}", self.dir.display()))?;
        let opts = cuda::SelftestOptions {
            out_dir: Some(self.dir.clone()),
            work_dir: Some(self.dir.join("work")),
            ..Default::default()
        };
        let ok = match cuda::selftest(&opts) {
            Ok(report) => {
                print!("{}", report.to_text());
                std::fs::write(
                    self.dir.join("selftest.json"),
                    serde_json::to_string_pretty(&report)?,
                )?;
                report.passed()
            }
            Err(
                e @ (cuda::CudaError::NoDriver
                | cuda::CudaError::NoNvrtc
                | cuda::CudaError::NoDevice { .. }),
            ) => {
                if self.require_gpu {
                    // The failure goes to stderr, where a job log shows errors; stdout alone
                    // said "skipped", which reads like success.
                    eprintln!("selftest: error: no GPU usable ({e}), and --require-gpu was given");
                    return Ok(1);
                }
                println!(
                    "selftest: skipped: no CUDA device ({e}); nothing was tested (pass \
                     --require-gpu to make this an error)"
                );
                true
            }
            Err(e) => return Err(e.into()),
        };
        Ok(if ok { 0 } else { 1 })
    }
}

/// On SIGINT or SIGTERM (Slurm's `scancel` and time limit), removes this process's temporary
/// frame files (`*.tmp-<pid>` beside the frames) so that nothing half-written is left, and
/// exits: complete frames stay, and `--resume` carries on from them.
fn guard_frames(paths: &[PathBuf]) {
    let mut dirs: Vec<PathBuf> = paths
        .iter()
        .map(|p| match p.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        })
        .collect();
    dirs.sort();
    dirs.dedup();
    let suffix = format!(".tmp-{}", std::process::id());
    let _ = ctrlc::set_handler(move || {
        for d in &dirs {
            for e in std::fs::read_dir(d).into_iter().flatten().flatten() {
                if e.file_name().to_string_lossy().ends_with(&suffix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        eprintln!("volt-render: interrupted; complete frames are kept (rerun with --resume)");
        std::process::exit(130);
    });
}
