//! One module per subcommand, each a clap struct with `fn run(&self)`.

mod common;
mod extract;
mod info;
mod ingest;
mod synth;
mod verify;

use clap::{Parser, Subcommand};

/// Streams huge volumes into bricked multiresolution .volt files.
#[derive(Parser, Debug)]
#[command(name = "volt-brick", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Brick a raw, NRRD, MetaImage or NetCDF volume into a .volt file.
    Ingest(ingest::Ingest),
    /// Describe a .volt file.
    Info(info::Info),
    /// Check every checksum and the structural invariants of a .volt file.
    Verify(verify::Verify),
    /// Write one level (or a region of it) as a raw file.
    Extract(extract::Extract),
    /// Generate a procedural volume (as .volt, or as raw with --raw).
    Synth(synth::Synth),
}

impl Cli {
    /// Runs the chosen subcommand.
    pub fn run(&self) -> anyhow::Result<()> {
        match &self.command {
            Command::Ingest(c) => c.run(),
            Command::Info(c) => c.run(),
            Command::Verify(c) => c.run(),
            Command::Extract(c) => c.run(),
            Command::Synth(c) => c.run(),
        }
    }
}
