//! Options and helpers shared by the subcommands that write `.volt` files.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use volt_brick::ingest::{IngestOptions, IngestReport};
use volt_brick::input::VolumeSource;
use volt_brick::pipeline::CodecChoice;
use volt_brick::quantize::QuantizeOptions;
use volt_brick::units::{format_bytes, parse_bytes};
use volt_format::{Output, WriteIo};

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

/// `--direct-io`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DirectIo {
    /// Direct I/O where the OS and file system allow it.
    Auto,
    /// Through the page cache.
    Off,
}

/// Bricking options common to `ingest` and `synth`.
#[derive(clap::Args, Debug, Clone)]
pub struct BrickArgs {
    /// Stored brick edge in voxels, ghosts included (core = brick − 4).
    #[arg(long, default_value_t = 64)]
    pub brick: u32,
    /// Payload codec: none, zstd or zstd:LEVEL.
    #[arg(long, default_value = "none")]
    pub codec: String,
    /// Memory budget (e.g. 1G, 512M).
    #[arg(long, default_value = "1G")]
    pub memory: String,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Progress display.
    #[arg(long, value_enum, default_value_t = ProgressMode::Auto)]
    pub progress: ProgressMode,
    /// Replace an existing output file.
    #[arg(long)]
    pub force: bool,
    /// Write whole-page payloads straight to the disk (O_DIRECT) where the file system allows
    /// it, past the page cache, which an output larger than memory would only churn; `off`
    /// writes through the page cache: the file stays cached for a reader that follows, and a
    /// network file system whose direct writes are slow (one 1 MiB write at a time) may be
    /// faster that way.
    #[arg(long, value_enum, default_value_t = DirectIo::Auto)]
    pub direct_io: DirectIo,
    /// Store 16- or 8-bit codes with a scale and offset (u16, u8; docs/ACCURACY.md). Missing
    /// voxels become the top code (255, 65535), which the file marks as missing (format 1.1).
    #[arg(long)]
    pub quantize: Option<String>,
    /// Value range LO,HI mapped onto the codes (default: a first pass finds the data range).
    #[arg(long, allow_hyphen_values = true, requires = "quantize")]
    pub quantize_range: Option<String>,
}

/// Parses `none`, `zstd`, `zstd:LEVEL`.
pub fn parse_codec(s: &str) -> anyhow::Result<CodecChoice> {
    match s.split_once(':') {
        None if s == "none" => Ok(CodecChoice::None),
        None if s == "zstd" => Ok(CodecChoice::Zstd(3)),
        Some(("zstd", l)) => {
            let level: i32 = l
                .parse()
                .with_context(|| format!("invalid zstd level {l:?}"))?;
            if !(1..=22).contains(&level) {
                bail!("zstd level {level} is out of range 1..=22");
            }
            Ok(CodecChoice::Zstd(level))
        }
        _ => bail!("unknown codec {s:?} (expected none, zstd or zstd:LEVEL)"),
    }
}

/// Parses `X,Y,Z` as three numbers.
pub fn parse_triple<T: std::str::FromStr>(s: &str, what: &str) -> anyhow::Result<[T; 3]> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 3 {
        bail!("{what} must be X,Y,Z (three comma-separated numbers), got {s:?}");
    }
    let mut out = Vec::with_capacity(3);
    for p in parts {
        out.push(
            p.parse::<T>()
                .map_err(|_| anyhow::anyhow!("{what}: {p:?} is not a valid number"))?,
        );
    }
    let [a, b, c]: [T; 3] = out
        .try_into()
        .map_err(|_| anyhow::anyhow!("three values"))?;
    Ok([a, b, c])
}

static CLEANUP: Mutex<Option<PathBuf>> = Mutex::new(None);

/// Checks `out` as the output of a command reading `inputs` ([`Output::prepare`]: not a
/// directory, device or input; existing only with `--force`), before any work is done, and
/// removes its temporary file if the process is interrupted (SIGINT, or SIGTERM as Slurm
/// sends at a time limit), so that nothing half-written is left behind.
pub fn guard_output(out: &Path, force: bool, inputs: &[&Path]) -> anyhow::Result<Output> {
    let out = Output::prepare(out, force, inputs)?;
    *CLEANUP.lock().expect("cleanup lock") = Some(out.temp().to_path_buf());
    let _ = ctrlc::set_handler(|| {
        if let Some(p) = CLEANUP.lock().ok().and_then(|g| g.clone()) {
            let _ = std::fs::remove_file(p);
        }
        eprintln!("volt-brick: interrupted; no output written");
        std::process::exit(130);
    });
    Ok(out)
}

/// A progress reporter: an indicatif bar on a terminal, plain lines every 10 s otherwise.
pub struct Progress {
    bar: Option<indicatif::ProgressBar>,
    plain: bool,
    /// What the plain lines say of the bytes done ("read").
    verb: &'static str,
    last: Mutex<Instant>,
    start: Instant,
}

impl Progress {
    /// A reporter for `mode`.
    pub fn new(mode: ProgressMode, label: &str) -> Progress {
        let tty = std::io::stderr().is_terminal();
        let bar = match mode {
            ProgressMode::Always => true,
            ProgressMode::Auto => tty,
            ProgressMode::Never => false,
        };
        let pb = bar.then(|| {
            let pb = indicatif::ProgressBar::new(0);
            pb.set_style(
                indicatif::ProgressStyle::with_template(
                    "{msg} [{elapsed_precise}] {wide_bar} {percent}% {binary_bytes_per_sec} eta {eta}",
                )
                .expect("template")
                .progress_chars("=> "),
            );
            pb.set_message(label.to_string());
            pb
        });
        Progress {
            bar: pb,
            plain: mode == ProgressMode::Auto && !tty,
            verb: "read",
            last: Mutex::new(Instant::now()),
            start: Instant::now(),
        }
    }

    /// The same reporter, saying `verb` of the bytes done in its plain lines.
    pub fn with_verb(self, verb: &'static str) -> Progress {
        Progress { verb, ..self }
    }

    /// Reports `done` of `total` units of `unit_bytes` bytes.
    pub fn update(&self, done: u64, total: u64, unit_bytes: u64) {
        if let Some(pb) = &self.bar {
            pb.set_length(total * unit_bytes);
            pb.set_position(done * unit_bytes);
        } else if self.plain {
            let mut last = self.last.lock().expect("progress lock");
            if last.elapsed() >= Duration::from_secs(10) || done == total {
                *last = Instant::now();
                let t = self.start.elapsed().as_secs_f64();
                let rate = done as f64 * unit_bytes as f64 / t.max(1e-9);
                eprintln!(
                    "volt-brick: {:5.1}% {} of {} {}, {}/s, {:.0} s",
                    100.0 * done as f64 / total.max(1) as f64,
                    format_bytes(done * unit_bytes),
                    format_bytes(total * unit_bytes),
                    self.verb,
                    format_bytes(rate as u64),
                    t
                );
            }
        }
    }

    /// Clears the bar.
    pub fn finish(&self) {
        if let Some(pb) = &self.bar {
            pb.finish_and_clear();
        }
    }
}

/// Runs the ingest pipeline with the common options; prints a one-paragraph summary.
pub fn run_ingest(
    src: Box<dyn VolumeSource>,
    inputs: &[&Path],
    out: &Path,
    args: &BrickArgs,
    fill_values: Vec<f64>,
    spacing: Option<[f64; 3]>,
    recorded: serde_json::Value,
) -> anyhow::Result<IngestReport> {
    let memory = parse_bytes(&args.memory).map_err(anyhow::Error::msg)?;
    let codec = parse_codec(&args.codec)?;
    let opts = IngestOptions {
        brick: args.brick,
        ghost: 2,
        codec,
        memory,
        overwrite: args.force,
        io: match args.direct_io {
            DirectIo::Auto => WriteIo::Auto,
            DirectIo::Off => WriteIo::Buffered,
        },
        fill_values,
        spacing,
        recorded,
        quantize: (args.quantize.as_deref())
            .map(|q| QuantizeOptions::parse(q, args.quantize_range.as_deref()))
            .transpose()
            .map_err(anyhow::Error::msg)?,
    };
    guard_output(out, args.force, inputs)?;
    for n in &src.desc().notes {
        eprintln!("volt-brick: warning: {n}");
    }
    // A fill value the input's type cannot hold never matches a voxel: most likely a typo or
    // the fill of another file, so say so rather than ingest as if none were given.
    let dt = src.desc().dtype;
    for f in &opts.fill_values {
        if volt_brick::ingest::normalise_fills(dt, &[*f]).is_empty() {
            eprintln!(
                "volt-brick: warning: --missing {f}: a {dt} input holds no such value; it marks nothing"
            );
        }
    }
    let unit = src.desc().dtype.size() as u64;
    let progress = Progress::new(args.progress, "bricking");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()
        .context("starting worker threads")?;
    let rep = pool
        .install(|| {
            volt_brick::ingest::ingest(src, out, &opts, &|d, t| progress.update(d, t, unit))
        })
        .with_context(|| format!("writing {}", out.display()))?;
    progress.finish();
    // Clamping is what --quantize-range asks for, but a range that cuts off much of the data
    // is usually a mistake that only `info` would reveal later.
    let clamped = rep.meta.provenance.options["quantize"]["clamped_voxels"].as_u64();
    if let Some(n) = clamped.filter(|&n| n > 0) {
        let total: u64 = rep.meta.dims.iter().product();
        eprintln!(
            "volt-brick: warning: {n} voxels ({:.2} % of level 0) lay outside --quantize-range \
             and were clamped to it",
            100.0 * n as f64 / total.max(1) as f64
        );
    }
    let t = &rep.totals;
    eprintln!(
        "volt-brick: wrote {} ({}, {} levels, {} bricks: {} data, {} empty, {} constant) in {:.2} s",
        out.display(),
        format_bytes(rep.file_len),
        rep.meta.levels.len(),
        t.kinds.iter().sum::<u64>(),
        t.kinds[0],
        t.kinds[1],
        t.kinds[2],
        rep.seconds
    );
    Ok(rep)
}
