//! The command line: `volt-render FILE -o PATTERN [options]`, or `volt-render selftest`.

mod render;
mod scene_args;
mod trade;

use clap::{Parser, Subcommand};

/// Renders a .volt file along a camera path (PNG sequences, optional float images).
#[derive(Parser, Debug)]
#[command(
    name = "volt-render",
    version,
    about,
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
pub struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    render: render::Render,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Render built-in reference scenes on every available backend and compare them.
    Selftest(render::Selftest),
    /// Measure the speed/accuracy trade against a reference render (docs/ACCURACY.md).
    Trade(Box<trade::Trade>),
}

impl Cli {
    /// Runs; returns the process exit code.
    pub fn run(&self) -> anyhow::Result<i32> {
        match &self.command {
            Some(Command::Selftest(s)) => s.run(),
            Some(Command::Trade(t)) => t.run(),
            None => self.render.run(),
        }
    }
}
