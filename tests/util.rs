//! Helpers: locating the binaries and the shared data, running commands, reading raw files.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Path of a workspace binary built alongside this test (target/<profile>/NAME).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>");
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} not found: build the binaries first (`cargo build --workspace --bins`; scripts/test.sh does)",
        p.display()
    );
    p
}

/// The shared test data (../shared/data beside the checkout). Tests that need it fail, with
/// this message, when it is absent: they must not pass by skipping.
pub fn data(rel: &str) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    let p = root.join(rel);
    assert!(
        p.exists(),
        "shared test data missing: {} (expected ../shared/data beside the checkout)",
        p.display()
    );
    p
}

/// Runs `volt-brick ARGS`, returning its output.
pub fn brick(args: &[&str]) -> Output {
    Command::new(bin("volt-brick"))
        .args(args)
        .output()
        .expect("run volt-brick")
}

/// Runs `volt-brick ARGS` and asserts success.
pub fn brick_ok(args: &[&str]) -> Output {
    let o = brick(args);
    assert!(
        o.status.success(),
        "volt-brick {args:?} failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// Runs `volt-brick ARGS`, asserts failure, returns stderr.
pub fn brick_err(args: &[&str]) -> String {
    let o = brick(args);
    assert!(
        !o.status.success(),
        "volt-brick {args:?} should have failed"
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A path string.
pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// Reads little-endian f32 values.
pub fn read_f32(p: &Path) -> Vec<f32> {
    std::fs::read(p)
        .expect("read")
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// Writes little-endian f32 values.
pub fn write_f32(p: &Path, v: &[f32]) {
    let b: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(p, b).expect("write");
}

/// `info --json` of a file.
pub fn info(p: &Path) -> serde_json::Value {
    let o = brick_ok(&["info", "--json", s(p)]);
    serde_json::from_slice(&o.stdout).expect("info json")
}

/// A small deterministic generator (xorshift) for test data.
pub struct Rng(pub u64);
impl Rng {
    /// Next value in [0, 1).
    pub fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Runs `volt-render ARGS`, returning its output.
pub fn render(args: &[&str]) -> Output {
    Command::new(bin("volt-render"))
        .args(args)
        .output()
        .expect("run volt-render")
}

/// Runs `volt-render ARGS` and asserts success.
pub fn render_ok(args: &[&str]) -> Output {
    let o = render(args);
    assert!(
        o.status.success(),
        "volt-render {args:?} failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// Runs `volt-render ARGS`, asserts failure, returns stderr.
pub fn render_err(args: &[&str]) -> String {
    let o = render(args);
    assert!(
        !o.status.success(),
        "volt-render {args:?} should have failed"
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `volt-brick synth spheres` of 64×48×40 voxels in 16³ bricks at `dir/name`, with `extra`
/// flags (a codec, say): the small volume of the render and accuracy tests.
pub fn small_spheres(dir: &Path, name: &str, extra: &[&str]) -> PathBuf {
    let f = dir.join(name);
    let mut args = vec![
        "synth",
        "spheres",
        "--dims",
        "64,48,40",
        "-o",
        s(&f),
        "--brick",
        "16",
        "--progress",
        "never",
    ];
    args.extend_from_slice(extra);
    brick_ok(&args);
    f
}

/// Width, height and RGBA8 pixels of a PNG.
pub fn png_rgba(p: &Path) -> (u32, u32, Vec<u8>) {
    let dec = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(p).expect("open png"),
    ));
    let mut r = dec.read_info().expect("png header");
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).expect("png data");
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

/// The first line of a `--stats` JSON-lines file.
pub fn first_stats(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap();
    serde_json::from_str(text.lines().next().expect("a stats line")).unwrap()
}

/// After byte surgery on a `.volt` file's tables: recomputes `tables_checksum` and
/// `header_checksum` as the writer does (docs/FORMAT.md §3), so that only the edited value is
/// wrong.
pub fn rechecksum_tables(b: &mut [u8]) {
    let u64_at = |b: &[u8], o: usize| u64::from_le_bytes(b[o..o + 8].try_into().unwrap());
    let (meta_off, meta_len) = (u64_at(b, 24) as usize, u64_at(b, 32) as usize);
    let (nodes_off, nodes) = (u64_at(b, 40) as usize, u64_at(b, 48) as usize);
    let (bricks_off, bricks) = (u64_at(b, 56) as usize, u64_at(b, 64) as usize);
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    h.update(&b[meta_off..meta_off + meta_len]);
    h.update(&b[nodes_off..nodes_off + 20 * nodes]);
    h.update(&b[bricks_off..bricks_off + 72 * bricks]);
    b[96..104].copy_from_slice(&h.digest().to_le_bytes());
    let sum = xxhash_rust::xxh3::xxh3_64(&b[..120]);
    b[120..128].copy_from_slice(&sum.to_le_bytes());
}
