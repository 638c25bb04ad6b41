//! `volt-brick synth`.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context};
use volt_brick::input::VolumeSource;
use volt_brick::synth::{Synth as Gen, SynthKind};
use volt_format::DType;

use super::common::{guard_output, parse_triple, run_ingest, BrickArgs, Progress};

/// Generate a procedural volume straight into a .volt file (or a raw file with --raw).
#[derive(clap::Args, Debug)]
pub struct Synth {
    /// What to generate.
    #[arg(value_enum)]
    pub kind: SynthKind,
    /// Dimensions X,Y,Z.
    #[arg(long)]
    pub dims: String,
    /// Output file (.volt, or raw with --raw).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Voxel type.
    #[arg(long, default_value = "f32")]
    pub dtype: String,
    /// Seed of the procedural structure.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write a raw little-endian file instead of a .volt file (to benchmark ingest).
    #[arg(long)]
    pub raw: bool,
    #[command(flatten)]
    pub brick: BrickArgs,
}

impl Synth {
    /// Runs the subcommand.
    pub fn run(&self) -> anyhow::Result<()> {
        let Synth {
            kind,
            dims,
            output,
            dtype,
            seed,
            raw,
            brick,
        } = self;
        let dims = parse_triple::<u64>(dims, "--dims")?;
        let dt = DType::parse(dtype).with_context(|| {
            format!("unknown --dtype {dtype:?} (expected one of u8, u16, i16, u32, f32, f64)")
        })?;
        let mut src = Gen::new(*kind, dims, dt, *seed)?;
        if !*raw {
            let recorded = serde_json::json!({
                "command": "synth", "kind": kind.name(), "seed": seed, "dtype": dtype,
                "brick": brick.brick, "codec": brick.codec, "memory": brick.memory,
            });
            run_ingest(
                Box::new(src),
                &[],
                output,
                brick,
                Vec::new(),
                None,
                recorded,
            )?;
            return Ok(());
        }
        let out = guard_output(output, brick.force, &[])?;
        let tmp = out.temp();
        let f =
            std::fs::File::create(tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let mut w = std::io::BufWriter::with_capacity(8 << 20, f);
        let layer = (dims[0] * dims[1]) as usize * dt.size();
        let per = ((64usize << 20) / layer.max(1)).clamp(1, dims[2] as usize) as u64;
        let progress = Progress::new(brick.progress, "synth");
        let mut buf = Vec::new();
        let mut z = 0;
        let res: anyhow::Result<()> = (|| {
            while z < dims[2] {
                let n = per.min(dims[2] - z);
                buf.resize(layer * n as usize, 0);
                src.read_box(z..z + n, 0..dims[1], 0..dims[0], &mut buf)?;
                if cfg!(target_endian = "big") {
                    bail!("--raw on a big-endian host is not supported");
                }
                w.write_all(&buf)
                    .with_context(|| format!("writing {}", tmp.display()))?;
                z += n;
                progress.update(z, dims[2], layer as u64);
            }
            w.flush()
                .with_context(|| format!("writing {}", tmp.display()))?;
            Ok(())
        })();
        progress.finish();
        if let Err(e) = res {
            let _ = std::fs::remove_file(tmp);
            return Err(e);
        }
        out.commit()
            .with_context(|| format!("renaming to {}", output.display()))?;
        eprintln!(
            "volt-brick: wrote {} ({}×{}×{} {dt}, raw little-endian)",
            output.display(),
            dims[0],
            dims[1],
            dims[2]
        );
        Ok(())
    }
}
