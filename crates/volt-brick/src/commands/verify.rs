//! `volt-brick verify`.

use std::path::PathBuf;

use volt_format::{MappedFile, VoltIndex};

/// Check every checksum and the structural invariants of a .volt file.
#[derive(clap::Args, Debug)]
pub struct Verify {
    /// The .volt file.
    pub file: PathBuf,
}

impl Verify {
    /// Runs the subcommand.
    pub fn run(&self) -> anyhow::Result<()> {
        let Verify { file } = self;
        let map = MappedFile::open(file)?;
        let idx = VoltIndex::parse(map.bytes()).map_err(|e| e.in_file(file))?;
        let rep = volt_brick::verify::verify(map.bytes(), &idx)
            .map_err(|e| anyhow::anyhow!("{}: verification failed: {e}", file.display()))?;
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
