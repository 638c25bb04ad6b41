//! `volt-render`: renders `.volt` files to image sequences along camera paths.

mod cli;

use clap::Parser;

fn main() {
    let args = cli::Cli::parse();
    match args.run() {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("volt-render: error: {e:#}");
            std::process::exit(1);
        }
    }
}
