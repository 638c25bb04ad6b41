//! Cost of one split-and-collapse cut update against volume size, at fixed budgets.
//!
//! For cubic volumes of 512³, 2048³ and 8192³ voxels (64³ bricks; geometry only: the brick
//! statistics are fabricated from an analytic field, a distance-from-centre shell under a
//! transfer function that hides the core), a camera orbits the volume and the cut is updated
//! once per frame with `N = 4096` blocks and `M = 256` uploads. After a warm-up that fills the
//! cache, the per-frame update time is measured. The claim under test (DESIGN.md §3): the cost
//! depends on N and M, not on the volume size.
//!
//! The 512³ volume of 64³ bricks has fewer nodes (890) than N, so its whole tree fits and its
//! cut never fills the cache; a 512³ volume of 32³ bricks (about 8,000 nodes) is added as a
//! small volume whose cut is memory-bound like the large ones.
//!
//! Run with `cargo run --release -p volt-render --example cut_bench [frames]`.

use std::sync::Arc;
use std::time::Instant;

use volt_format::{BrickStats, Geometry};
use volt_render::cut::{Cut, CutTree, FrameParams, NodeInputs};
use volt_render::view::View;

const BLOCKS: usize = 4096;
const UPLOADS: usize = 256;
const WARMUP: usize = 60;

/// Brick statistics of a field `v = |p − c| / |c|` (0 at the centre, 1 at the corners):
/// min/max over the stored brick (core plus two ghost voxels of its level), and an RMS error
/// that grows with the level and varies between bricks.
fn fabricate(g: &Geometry) -> Vec<BrickStats> {
    let c = g.dims.map(|d| d as f64 / 2.0);
    let half_diag = c.iter().map(|x| x * x).sum::<f64>().sqrt();
    (0..g.nodes.len() as u32)
        .map(|i| {
            let n = g.nodes[i as usize];
            let r = g.node_fine_range(i);
            let s = g.levels[n.level as usize].scale_log2;
            let lo = [0, 1, 2].map(|a| (r[a].start as f64 - 2.0 * (1u64 << s[a]) as f64).max(0.0));
            let hi = [0, 1, 2]
                .map(|a| (r[a].end as f64 + 2.0 * (1u64 << s[a]) as f64).min(g.dims[a] as f64));
            let near = (0..3)
                .map(|a| (lo[a] - c[a]).max(c[a] - hi[a]).max(0.0).powi(2))
                .sum::<f64>()
                .sqrt();
            let far = (0..3)
                .map(|a| (c[a] - lo[a]).abs().max((hi[a] - c[a]).abs()).powi(2))
                .sum::<f64>()
                .sqrt();
            let err = if n.level == 0 {
                0.0
            } else {
                0.004 * n.level as f64 * (1.3 + (i as f64 * 0.7).sin())
            };
            BrickStats {
                min: near / half_diag,
                max: far / half_diag,
                mean: 0.5 * (near + far) / half_diag,
                valid_fraction: 1.0,
                err_max: 3.0 * err,
                err_rms: err,
            }
        })
        .collect()
}

fn shell_tf(_lo: f64, hi: f64) -> f32 {
    ((hi - 0.4) / 0.6).clamp(0.0, 1.0) as f32
}

fn orbit(size: f64, frame: usize) -> View {
    let c = [size / 2.0; 3];
    let a = (frame as f64).to_radians();
    let r = 1.3 * size;
    let eye = [c[0] + r * a.cos(), c[1] + r * a.sin(), c[2] + 0.4 * r];
    View::perspective(eye, c, [0.0, 0.0, 1.0], 40.0, 1920, 1080)
}

struct Row {
    edge: u64,
    brick: u32,
    nodes: usize,
    mode: &'static str,
    cut: f64,
    resident: f64,
    uploads: f64,
    mean_us: f64,
    p50_us: f64,
    p99_us: f64,
    static_us: f64,
    clone_us: f64,
}

fn run(
    (edge, brick): (u64, u32),
    tree: &Arc<CutTree>,
    mode: &'static str,
    params: FrameParams,
    frames: usize,
) -> Row {
    let mut cut = Cut::new(Arc::clone(tree), BLOCKS);
    for f in 0..WARMUP {
        cut.update(&orbit(edge as f64, f), &params);
    }
    let mut times = Vec::with_capacity(frames);
    let (mut cut_n, mut res, mut ups) = (0usize, 0usize, 0usize);
    for f in WARMUP..WARMUP + frames {
        let view = orbit(edge as f64, f);
        let t = Instant::now();
        let up = cut.update(&view, &params);
        times.push(t.elapsed().as_secs_f64() * 1e6);
        cut_n += up.stats.cut_nodes;
        res += up.stats.resident;
        ups += up.uploads.len();
        assert!(up.uploads.len() <= UPLOADS && up.stats.resident <= BLOCKS);
    }
    // A camera that stops: the converged cut re-scored with nothing to do.
    let still = orbit(edge as f64, WARMUP + frames);
    for _ in 0..20 {
        cut.update(&still, &params);
    }
    let t = Instant::now();
    for _ in 0..20 {
        cut.update(&still, &params);
    }
    let static_us = t.elapsed().as_secs_f64() * 1e6 / 20.0;
    let t = Instant::now();
    let copy = cut.clone();
    let clone_us = t.elapsed().as_secs_f64() * 1e6;
    drop(copy);
    let mean = times.iter().sum::<f64>() / frames as f64;
    times.sort_by(f64::total_cmp);
    let k = frames as f64;
    Row {
        edge,
        brick,
        nodes: tree.node_count(),
        mode,
        cut: cut_n as f64 / k,
        resident: res as f64 / k,
        uploads: ups as f64 / k,
        mean_us: mean,
        p50_us: times[frames / 2],
        p99_us: times[((frames * 99) / 100).min(frames - 1)],
        static_us,
        clone_us,
    }
}

fn main() {
    let frames: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(300);
    println!(
        "cut update cost: N = {BLOCKS} blocks, M = {UPLOADS} uploads/frame, 1920×1080, \
         orbit 1°/frame, {WARMUP} warm-up + {frames} timed frames"
    );
    let mut rows = Vec::new();
    for (edge, brick) in [(512u64, 32u32), (512, 64), (2048, 64), (8192, 64)] {
        let t = Instant::now();
        let g = Geometry::new([edge; 3], brick, 2).expect("geometry");
        let stats = fabricate(&g);
        let inputs = NodeInputs::from_stats(&g, &stats);
        drop(stats);
        let tree = Arc::new(CutTree::new(&g, &inputs, shell_tf));
        drop(inputs);
        println!(
            "built {edge}³ of {brick}³ bricks: {} nodes, {} levels, in {:.2} s \
             (once per file + transfer function)",
            tree.node_count(),
            tree.level_count(),
            t.elapsed().as_secs_f64()
        );
        let c = (edge, brick);
        let converged = FrameParams::converged(UPLOADS);
        rows.push(run(c, &tree, "converged", converged, frames));
        rows.push(run(
            c,
            &tree,
            "capped64",
            FrameParams::capped(UPLOADS, 64),
            frames,
        ));
    }
    println!();
    println!(
        "{:>6} {:>5} {:>8} {:>9} {:>6} {:>8} {:>6} {:>8} {:>8} {:>8} {:>6} {:>8} {:>8}",
        "volume",
        "brick",
        "nodes",
        "mode",
        "cut",
        "resident",
        "up/fr",
        "mean µs",
        "p50 µs",
        "p99 µs",
        "ratio",
        "still µs",
        "clone µs"
    );
    // ratio: against the smallest volume whose cut is memory-bound (512³ of 32³ bricks)
    for r in &rows {
        let base = rows
            .iter()
            .find(|b| b.edge == 512 && b.brick == 32 && b.mode == r.mode)
            .expect("base row")
            .mean_us;
        println!(
            "{:>5}³ {:>4}³ {:>8} {:>9} {:>6.0} {:>8.0} {:>6.1} {:>8.0} {:>8.0} {:>8.0} {:>6.2} {:>8.0} {:>8.0}",
            r.edge,
            r.brick,
            r.nodes,
            r.mode,
            r.cut,
            r.resident,
            r.uploads,
            r.mean_us,
            r.p50_us,
            r.p99_us,
            r.mean_us / base,
            r.static_us,
            r.clone_us
        );
    }
    println!(
        "(ratio: mean µs/update against 512³ of 32³ bricks, the smallest volume whose cut fills N)"
    );
    for mode in ["converged", "capped64"] {
        // rows of one mode, in order: 512³/32³, 512³/64³, 2048³, 8192³
        let m: Vec<&Row> = rows.iter().filter(|r| r.mode == mode).collect();
        let ratio = |a: usize, b: usize| {
            format!(
                "{:.2} (nodes × {:.0})",
                m[a].mean_us / m[b].mean_us,
                m[a].nodes as f64 / m[b].nodes as f64
            )
        };
        println!(
            "{mode}: mean µs/update 8192³ / 2048³ = {}; 8192³ / 512³(32³ bricks) = {}; \
             8192³ / 512³(64³ bricks, whole tree < N) = {}",
            ratio(3, 2),
            ratio(3, 0),
            ratio(3, 1)
        );
    }
}
