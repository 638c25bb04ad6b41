//! `volt-brick verify`.

use std::path::PathBuf;

use anyhow::Context;
use volt_format::{MappedFile, VoltIndex};

use super::common::{Progress, ProgressMode};

/// Check every checksum and the structural invariants of a .volt file.
#[derive(clap::Args, Debug)]
pub struct Verify {
    /// The .volt file.
    pub file: PathBuf,
    /// Worker threads (default: all cores). Each holds about 128 MiB of decoded bricks.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Progress display.
    #[arg(long, value_enum, default_value_t = ProgressMode::Auto)]
    pub progress: ProgressMode,
}

impl Verify {
    /// Runs the subcommand.
    pub fn run(&self) -> anyhow::Result<()> {
        let Verify {
            file,
            threads,
            progress,
        } = self;
        let map = MappedFile::open(file)?;
        let idx = VoltIndex::parse(map.bytes()).map_err(|e| e.in_file(file))?;
        // progress in decoded bytes: bricks of the stored type
        let unit = idx.geometry.brick_voxels() as u64 * idx.meta.stored_dtype.size() as u64;
        let bar = Progress::new(*progress, "verifying").with_verb("checked");
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.unwrap_or(0))
            .build()
            .context("starting worker threads")?;
        let rep = pool.install(|| {
            volt_brick::verify::verify_with_progress(map.bytes(), &idx, &|d, t| {
                bar.update(d, t, unit)
            })
        });
        bar.finish();
        let rep =
            rep.map_err(|e| anyhow::anyhow!("{}: verification failed: {e}", file.display()))?;
        println!(
            "{}: ok ({} bricks, {} ghost voxels and {} coarse voxels checked)",
            file.display(),
            rep.bricks,
            rep.ghost_voxels,
            rep.parent_voxels
        );
        Ok(())
    }
}
