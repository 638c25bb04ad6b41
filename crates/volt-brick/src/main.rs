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
        eprintln!("volt-brick: error: {}", chain(&e));
        std::process::exit(1);
    }
}

/// The error and its causes, `: `-separated like anyhow's `{:#}`, but each cause once: the
/// input errors carry their OS or decoder error in their message and as their source, which
/// `{:#}` printed twice ("cannot open: No such file or directory (os error 2): No such file or
/// directory (os error 2)").
fn chain(e: &anyhow::Error) -> String {
    let mut msg = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !msg.ends_with(&c) {
            msg.push_str(": ");
            msg.push_str(&c);
        }
    }
    msg
}
