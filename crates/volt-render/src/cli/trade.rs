//! `volt-render trade FILE --out DIR`: the speed/accuracy trade of the render-time knobs (and of
//! variant files) against a reference render; see docs/ACCURACY.md and
//! [`volt_render::accuracy`].

use std::path::PathBuf;

use anyhow::{bail, Context};
use volt_render::accuracy::{self, KnobSweep, TradeConfig};
use volt_render::frames;

use super::scene_args::SceneArgs;

/// Measure the speed/accuracy trade: render each setting and compare it with a reference.
#[derive(clap::Args, Debug)]
pub struct Trade {
    /// The .volt file (its level 0 is the reference).
    pub file: PathBuf,
    /// Output folder: trade.json, trade.md, error_vs_time.svg, estimate_vs_measured.svg.
    #[arg(long)]
    pub out: PathBuf,
    /// Scene file (its quality settings are the defaults) and overrides.
    #[command(flatten)]
    pub scene: SceneArgs,
    /// Frames to render: A..B, A..=B, A.. or A (default: all of the camera path).
    #[arg(long)]
    pub frames: Option<String>,
    /// A knob and its values, NAME=V1,V2,… (pixel-error, step, early-termination with `off`,
    /// cache in MiB); repeat for several. Default: pixel-error=0.5,1,2,4
    /// step=0.25,0.5,1,2 early-termination=off,0.999,0.99,0.95.
    #[arg(long = "knob")]
    pub knobs: Vec<String>,
    /// Another file of the same volume (other brick size, codec or precision), rendered at the
    /// defaults and compared with this file's reference; repeat for several.
    #[arg(long = "variant")]
    pub variants: Vec<PathBuf>,
    /// Renders per frame and setting (the ray-casting time reported is the fastest).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// Step of the reference render (default: half the finest step swept).
    #[arg(long)]
    pub reference_step: Option<f64>,
    /// Also write PNGs of the reference and of each setting's first frame to DIR/images.
    #[arg(long)]
    pub images: bool,
    /// Backend that renders the settings (the reference is always the CPU's f64 render):
    /// `cpu`, or `cuda` for the GPU columns (fails when no GPU can be used).
    #[arg(long, default_value = "cpu", value_parser = ["cpu", "cuda"])]
    pub backend: String,
    /// CUDA device ordinal for `--backend cuda`.
    #[arg(long, default_value_t = 0)]
    pub device: usize,
}

/// The knobs swept when none is given.
pub const DEFAULT_KNOBS: [&str; 3] = [
    "pixel-error=0.5,1,2,4",
    "step=0.25,0.5,1,2",
    "early-termination=off,0.999,0.99,0.95",
];

impl Trade {
    /// Runs the measurement; returns the exit code (1 when any render had non-finite pixels).
    pub fn run(&self) -> anyhow::Result<i32> {
        let Trade {
            file,
            out,
            scene,
            frames: frame_range,
            knobs,
            variants,
            repeat,
            reference_step,
            images,
            backend,
            device,
        } = self;
        let sc = scene.scene()?;
        sc.validate()?;
        let knob_texts: Vec<&str> = if knobs.is_empty() {
            DEFAULT_KNOBS.to_vec()
        } else {
            knobs.iter().map(String::as_str).collect()
        };
        let mut cfg = TradeConfig::new(sc);
        cfg.knobs = knob_texts
            .iter()
            .map(|k| KnobSweep::parse(k))
            .collect::<Result<_, _>>()?;
        cfg.variants = variants.clone();
        cfg.backend = match backend.as_str() {
            "cuda" => accuracy::TradeBackend::Cuda(*device),
            _ => accuracy::TradeBackend::Cpu,
        };
        cfg.repeat = (*repeat).max(1);
        if let Some(st) = reference_step {
            // Half the finest step a sweep may hold; below that a reference never finishes.
            let min = volt_render::scene::MIN_STEP / 2.0;
            if !(st.is_finite() && *st >= min) {
                bail!("--reference-step must be at least 1/2048 = {min} voxel, got {st}");
            }
        }
        cfg.reference_step = *reference_step;
        cfg.work_dir = Some(out.clone());
        if *images {
            cfg.images = Some(out.join("images"));
        }
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        if let Some(fr) = frame_range {
            // The path length is known once the scene is resolved against the file; parse
            // against a generous bound here and let the sweep check the frames.
            let total = {
                let vol = volt_render::session::Volume::open(file)?;
                let m = &vol.index.meta;
                let bbox = cfg.scene.volume.world_bbox(m.dims, m.spacing, m.origin);
                let r = m.value_range.map(|[a, b]| (a, b)).unwrap_or((0.0, 1.0));
                cfg.scene.resolve(r, bbox)?.camera.frames()
            };
            cfg.frames = frames::parse_range(fr, total)?.collect();
        }
        let rep = accuracy::run_trade(file, &cfg, &mut |line| {
            eprintln!("volt-render trade: {line}")
        })?;
        accuracy::write_report(&rep, out)?;
        print!("{}", accuracy::markdown(&rep));
        eprintln!(
            "volt-render trade: wrote {}/trade.{{json,md}} and plots",
            out.display()
        );
        let nan: u64 = rep
            .rows
            .iter()
            .flat_map(|r| r.frames.iter().map(|f| f.nan_pixels))
            .sum::<u64>()
            + rep.reference.nan_pixels;
        if nan > 0 {
            eprintln!("volt-render trade: {nan} non-finite pixels were rendered");
            return Ok(1);
        }
        Ok(0)
    }
}
