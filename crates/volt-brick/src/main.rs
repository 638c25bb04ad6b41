//! `volt-brick`: bricks huge volumes into `.volt` files, and inspects, verifies and extracts them.

mod commands;

use clap::Parser;

// The pipeline allocates and frees many layer- and brick-sized buffers; glibc returns each to
// the kernel and faults it in again (seconds of system time per GB), mimalloc reuses them.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let cli = commands::Cli::parse();
    if let Err(e) = cli.run() {
        // A closed pipe (`volt-brick info … | head`) is not an error worth a message.
        if e.chain().any(|c| {
            c.downcast_ref::<std::io::Error>()
                .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
        }) {
            std::process::exit(0);
        }
        eprintln!("volt-brick: error: {e:#}");
        std::process::exit(1);
    }
}
