//! Split-and-collapse working set (DESIGN.md §3): a persistent cut through the octree,
//! refined every frame under two budgets, `N` cache blocks and `M` uploads per frame.
//!
//! # Inputs, once per file and transfer function
//! [`NodeInputs`] carries, per node, what the cut needs from the brick table: the box the node
//! stands for, its own value range, whether its brick is empty, and its data error. A
//! [`CutTree`] turns them, with a transfer-function opacity query, into the static part of
//! the cut: subtree value ranges (bottom up), subtree opacities and dimensionless errors.
//!
//! # Per view
//! - **Visibility.** A node is visible when its box can be seen ([`View::assess`]) and its
//!   subtree range is not fully transparent. Invisible nodes have importance 0, never get a
//!   block, and are empty leaves of the page table.
//! - **Importance** `I(b) = min(I(parent), a(b) · α(b))`, with `a` the fraction of the
//!   viewport covered by the projected box and `α` the largest opacity the transfer function
//!   gives over the subtree range: the share of the image the node can affect, weighted by
//!   how strongly it can affect it. Visible nodes get at least [`MIN_IMPORTANCE`], so a
//!   degenerate sliver is still loaded. A child's importance never exceeds its parent's: `a`
//!   and `α` are both monotone under box and range inclusion, and the `min` makes it exact
//!   under rounding.
//! - **Error** `E(b) = I(b) · D(b)`: roughly the fraction of the image that is wrong times
//!   how wrong, relative to the data range.
//! - **Split gain** `ED(b) = E(b) − mean E(c)` over the visible children (DESIGN.md §3); 0
//!   when `b` may not be split (invisible, a level-0 leaf, or within the pixel tolerance).
//!   Where `ED ≤ 0` but `E(b) > 0` (a coarse node whose children are locally worse than its
//!   average) the gain is `E(b) · `[`STALLED_GAIN_FRACTION`], so that refinement does not
//!   stall above error it can only remove through the children.
//! - **Collapse loss** of a parent whose children are all leaves of the cut: the gain it had
//!   as a split, i.e. the error it adds back. Splits and collapses use one function, so
//!   `Φ = −Σ gain` over the nodes above the cut strictly decreases with every exchange and a
//!   frame's refinement always terminates.
//!
//! # Pixel-error tolerance
//! A node's voxels are `2^scale_log2` level-0 voxels times the spacing along each axis; their
//! projected size is the largest of those edges times [`View::pixels_per_world_unit_at`] of
//! the node's box (an upper bound over the box). A node is split only if that size exceeds
//! `pixel_error` pixels: at tolerance 1, no node is refined once each of its voxels covers at
//! most one pixel anywhere in its box.
//!
//! # A frame
//! 1. Re-score the nodes on and above the cut, top down (`O(|cut|)`, not the volume size).
//! 2. Release the blocks of cut nodes that became invisible; collapse families that are
//!    entirely invisible (no loss, no upload), so the cut stays small where nothing is seen.
//! 3. Rebuild the split max-heap and the collapse min-heap from the cut
//!    (`O(|cut| log |cut|)`): the cut is what persists between frames, and every priority
//!    changes with the view anyway. A cut node enters the split heap with the upper bound
//!    `E(b) ≥ ED(b)`; its exact gain, which needs its children scored, is computed only when
//!    it reaches the top (lazy greedy), and not at all when it is wholly in view (its block
//!    need is then known statically) and its split could neither fit nor pay.
//! 4. Holes — visible cut nodes without a block (they were invisible before) — are filled
//!    first: that work is mandatory and not counted against an operation cap. If they need
//!    more uploads or blocks than are left, the cheapest collapses make room, and if that is
//!    not enough the least important holes are coarsened (their parent's subtree collapses
//!    into one hole) until they fit. With `N ≥ 1` and `M ≥ 1` the cut is then complete: every
//!    visible, non-empty cut node is resident.
//! 5. Refinement: split the highest-gain node if the budgets allow; when memory is full,
//!    collapse the cheapest families if together they free room for the split and lose less
//!    than it gains; skip splits that cannot be paid for; stop when none pays, uploads run
//!    out, or the operation cap of [`Mode::Capped`] is reached. [`Mode::Converged`] retries
//!    the skipped splits after a pass that changed the cut, until a pass changes nothing.
//!
//! Only cut nodes hold blocks: a split releases the parent's block, a collapse re-uploads the
//! parent. The pager applies [`CutUpdate::frees`] before [`CutUpdate::uploads`].

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};
use std::hash::{BuildHasherDefault, Hasher};
use std::sync::Arc;

use volt_format::{BrickEntry, BrickKind, BrickStats, Geometry};

use crate::view::{Aabb, View};

/// Smallest importance of a visible node.
pub const MIN_IMPORTANCE: f64 = f64::MIN_POSITIVE;
/// Fraction of a node's error used as its split gain where `E(b) − mean E(c)` is not positive.
pub const STALLED_GAIN_FRACTION: f64 = 1e-3;
/// Default pixel-error tolerance (pixels per voxel).
pub const DEFAULT_PIXEL_ERROR: f64 = 1.0;
/// Default uploads per frame.
pub const DEFAULT_UPLOADS: usize = 256;

/// An exchange must win by this relative margin, so that rounding cannot make a split and a
/// collapse undo each other frame after frame.
const PAYS_MARGIN: f64 = 1e-9;

/// What the cut needs to know about one node, from the brick table (or fabricated in tests).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NodeInputs {
    /// The part of the volume the node stands for, in **level-0 voxel units**
    /// ([`Geometry::node_fine_range`]). The view converts it to world units with its spacing,
    /// so that spacing has one source of truth.
    pub bbox: Aabb,
    /// The node's own brick value range `(min, max)`, ghosts included; NaN when it has no
    /// valid voxel.
    pub range: (f64, f64),
    /// Whether the node's brick is empty ([`BrickKind::Empty`]: nothing to sample).
    pub empty: bool,
    /// Dimensionless data error `D`: the brick's RMS error against the finest data it stands
    /// for, divided by the value range of the whole volume. RMS rather than max, because the
    /// importance already weights by covered image area, and the mean square over that area
    /// is what a viewer sees; one sharp edge must not mark a whole brick as wrong.
    pub error: f64,
}

impl NodeInputs {
    /// The box of node `node` in level-0 voxel units.
    ///
    /// # Panics
    /// If `node` is not a node of `geometry`.
    pub fn voxel_box(geometry: &Geometry, node: u32) -> Aabb {
        let r = geometry.node_fine_range(node);
        Aabb {
            lo: [0, 1, 2].map(|a| r[a].start as f64),
            hi: [0, 1, 2].map(|a| r[a].end as f64),
        }
    }

    /// Inputs from brick statistics alone: a brick is empty when it has no valid voxel (NaN
    /// min or max, which is what [`BrickKind::Empty`] stores).
    ///
    /// # Panics
    /// If `stats` does not have one entry per node of `geometry`.
    pub fn from_stats(geometry: &Geometry, stats: &[BrickStats]) -> Vec<NodeInputs> {
        assert_eq!(stats.len(), geometry.nodes.len(), "one BrickStats per node");
        build_inputs(geometry, |i| {
            (stats[i], stats[i].min.is_nan() || stats[i].max.is_nan())
        })
    }

    /// Inputs from a file's brick table.
    ///
    /// # Panics
    /// If `entries` does not have one entry per node of `geometry`.
    pub fn from_entries(geometry: &Geometry, entries: &[BrickEntry]) -> Vec<NodeInputs> {
        assert_eq!(
            entries.len(),
            geometry.nodes.len(),
            "one BrickEntry per node"
        );
        build_inputs(geometry, |i| {
            (entries[i].stats, entries[i].kind == BrickKind::Empty)
        })
    }
}

fn build_inputs(geometry: &Geometry, at: impl Fn(usize) -> (BrickStats, bool)) -> Vec<NodeInputs> {
    let n = geometry.nodes.len();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..n {
        let (s, empty) = at(i);
        if !empty && s.min.is_finite() && s.max.is_finite() {
            lo = lo.min(s.min);
            hi = hi.max(s.max);
        }
    }
    let span = hi - lo;
    (0..n)
        .map(|i| {
            let (s, empty) = at(i);
            let error = if span > 0.0 && span.is_finite() {
                s.err_rms / span
            } else {
                // A constant (or empty) volume: every level is exact.
                0.0
            };
            NodeInputs {
                bbox: NodeInputs::voxel_box(geometry, i as u32),
                range: if empty {
                    (f64::NAN, f64::NAN)
                } else {
                    (s.min, s.max)
                },
                empty,
                error,
            }
        })
        .collect()
}

#[derive(Clone, Copy, Debug)]
struct TreeNode {
    first_child: u32,
    parent: u32,
    children: u8,
    level: u8,
    empty: bool,
}

/// Importance and projected voxel size of a node in one view.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Score {
    imp: f64,
    voxel_px: f64,
    contained: bool,
}

/// The static part of a cut, built once per file and transfer function and shared (through
/// `Arc`) by every [`Cut`] of that scene.
#[derive(Clone, Debug)]
pub struct CutTree {
    nodes: Vec<TreeNode>,
    bbox: Vec<Aabb>,
    range: Vec<(f64, f64)>,
    opacity: Vec<f32>,
    /// Children that are not empty and not transparent: the blocks a split needs where the
    /// node is wholly in view (then every child is visible).
    solid_children: Vec<u8>,
    error: Vec<f64>,
    /// Per level: voxel edge in level-0 voxels along x, y, z.
    level_voxel: Vec<[f64; 3]>,
}

const NO_PARENT: u32 = u32::MAX;

impl CutTree {
    /// Builds the tree from the geometry, one [`NodeInputs`] per node, and a transfer
    /// function's opacity query `max_opacity(lo, hi)`: the largest opacity over the value
    /// interval `[lo, hi]` (for example `TransferFunction::max_opacity_in`). A NaN answer
    /// counts as opaque, so that an unknown opacity never culls.
    ///
    /// Subtree ranges are the union of a node's own range and its descendants', computed
    /// bottom up: a parent is an average, so its own range is narrower than its children's,
    /// and culling on it would drop visible children. The data error of a level-0 node is 0;
    /// a node whose own brick is empty but whose subtree holds data gets `D = 1` (it shows
    /// nothing where there is something), so it is refined.
    ///
    /// # Panics
    /// If `inputs` does not have one entry per node.
    pub fn new(
        geometry: &Geometry,
        inputs: &[NodeInputs],
        max_opacity: impl Fn(f64, f64) -> f32,
    ) -> CutTree {
        let n = geometry.nodes.len();
        assert_eq!(inputs.len(), n, "one NodeInputs per node");
        let mut nodes: Vec<TreeNode> = geometry
            .nodes
            .iter()
            .zip(inputs)
            .map(|(g, inp)| TreeNode {
                first_child: g.first_child,
                parent: NO_PARENT,
                children: g.child_count() as u8,
                level: g.level,
                empty: inp.empty,
            })
            .collect();
        for i in 0..n {
            let t = nodes[i];
            for c in t.first_child..t.first_child + t.children as u32 {
                nodes[c as usize].parent = i as u32;
            }
        }
        let mut range: Vec<(f64, f64)> = inputs
            .iter()
            .map(|inp| {
                let (a, b) = inp.range;
                if inp.empty || a.is_nan() || b.is_nan() {
                    (f64::NAN, f64::NAN)
                } else {
                    (a.min(b), a.max(b))
                }
            })
            .collect();
        // Children follow their parent in breadth-first order, so reverse order is bottom up.
        for i in (0..n).rev() {
            let p = nodes[i].parent;
            if p != NO_PARENT {
                let (c, q) = (range[i], &mut range[p as usize]);
                // f64::min/max ignore a NaN side: an empty child adds nothing.
                *q = (q.0.min(c.0), q.1.max(c.1));
            }
        }
        let error = (0..n)
            .map(|i| {
                let t = &nodes[i];
                let e = inputs[i].error;
                // An empty brick over data shows nothing where there is something; an unknown
                // error is assumed the worst: both get refined.
                let missing = t.empty && !range[i].0.is_nan();
                if t.level == 0 {
                    0.0
                } else if missing || e.is_nan() || e == f64::INFINITY {
                    1.0
                } else {
                    e.max(0.0)
                }
            })
            .collect();
        let level_voxel = geometry
            .levels
            .iter()
            .map(|l| l.scale_log2.map(|s| (1u64 << s) as f64))
            .collect();
        let mut tree = CutTree {
            nodes,
            bbox: inputs.iter().map(|i| i.bbox).collect(),
            range,
            opacity: Vec::new(),
            solid_children: Vec::new(),
            error,
            level_voxel,
        };
        tree.set_opacity(max_opacity);
        tree
    }

    /// The same tree under another transfer function (ranges and errors are reused).
    pub fn with_transfer(&self, max_opacity: impl Fn(f64, f64) -> f32) -> CutTree {
        let mut t = CutTree {
            nodes: self.nodes.clone(),
            bbox: self.bbox.clone(),
            range: self.range.clone(),
            opacity: Vec::new(),
            solid_children: Vec::new(),
            error: self.error.clone(),
            level_voxel: self.level_voxel.clone(),
        };
        t.set_opacity(max_opacity);
        t
    }

    fn set_opacity(&mut self, max_opacity: impl Fn(f64, f64) -> f32) {
        let n = self.nodes.len();
        let mut op = Vec::with_capacity(n);
        for i in 0..n {
            let (lo, hi) = self.range[i];
            let mut a = if lo.is_nan() {
                // Nothing valid anywhere below: nothing to see.
                0.0
            } else {
                let a = max_opacity(lo, hi);
                if a.is_nan() {
                    1.0
                } else {
                    a.max(0.0)
                }
            };
            let p = self.nodes[i].parent;
            if p != NO_PARENT {
                // Parents come first; the min keeps opacity monotone whatever the query does.
                a = a.min(op[p as usize]);
            }
            op.push(a);
        }
        self.solid_children = (0..n as u32)
            .map(|i| {
                self.children(i)
                    .filter(|&c| op[c as usize] > 0.0 && !self.nodes[c as usize].empty)
                    .count() as u8
            })
            .collect();
        self.opacity = op;
    }

    /// Number of nodes.
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Level of `node` (0 = finest).
    pub fn level(&self, node: u32) -> u8 {
        self.nodes[node as usize].level
    }

    /// Number of levels.
    pub fn level_count(&self) -> usize {
        self.level_voxel.len()
    }

    /// Parent of `node` (`None` for the root).
    pub fn parent(&self, node: u32) -> Option<u32> {
        let p = self.nodes[node as usize].parent;
        (p != NO_PARENT).then_some(p)
    }

    /// Children of `node`.
    pub fn children(&self, node: u32) -> std::ops::Range<u32> {
        let t = &self.nodes[node as usize];
        t.first_child..t.first_child + t.children as u32
    }

    /// Box of `node` in level-0 voxel units.
    pub fn bbox(&self, node: u32) -> Aabb {
        self.bbox[node as usize]
    }

    /// Value range over the node's whole subtree (`None` when no brick of it holds data).
    pub fn subtree_range(&self, node: u32) -> Option<(f64, f64)> {
        let r = self.range[node as usize];
        (!r.0.is_nan()).then_some(r)
    }

    /// Largest opacity over the subtree range (0: transparent, never loaded).
    pub fn max_opacity(&self, node: u32) -> f32 {
        self.opacity[node as usize]
    }

    /// Dimensionless data error `D` of the node's own brick.
    pub fn data_error(&self, node: u32) -> f64 {
        self.error[node as usize]
    }

    /// Whether the node's own brick is empty (it never needs a block).
    pub fn is_empty(&self, node: u32) -> bool {
        self.nodes[node as usize].empty
    }

    /// Projected size in pixels (upper bound) of one voxel of `node`'s level in its box.
    pub fn voxel_pixels(&self, view: &View, node: u32) -> f64 {
        let wb = view.world_box(&self.bbox[node as usize]);
        self.voxel_world(view, node) * view.pixels_per_world_unit_at(&wb)
    }

    fn voxel_world(&self, view: &View, node: u32) -> f64 {
        let v = self.level_voxel[self.nodes[node as usize].level as usize];
        let s = view.spacing();
        (v[0] * s[0]).max(v[1] * s[1]).max(v[2] * s[2])
    }

    /// Importance and voxel size of `node` given its parent's importance (`INFINITY` for the
    /// root). Everything the cut decides goes through here, so that the per-frame scores and
    /// [`CutTree::importances`] agree exactly.
    fn score(&self, view: &View, node: u32, parent_imp: f64) -> Score {
        let i = node as usize;
        let op = self.opacity[i] as f64;
        if parent_imp.is_nan() || parent_imp <= 0.0 || op <= 0.0 {
            return Score::default();
        }
        let wb = view.world_box(&self.bbox[i]);
        let a = view.assess(&wb);
        if !a.visible {
            return Score::default();
        }
        Score {
            imp: (a.area_fraction * op).min(parent_imp).max(MIN_IMPORTANCE),
            voxel_px: self.voxel_world(view, node) * a.pixels_per_world_unit,
            contained: a.contained,
        }
    }

    /// Importance of `node` in `view` (walks the path from the root: `O(depth)`).
    pub fn importance(&self, view: &View, node: u32) -> f64 {
        let mut path = vec![node];
        while let Some(p) = self.parent(*path.last().expect("non-empty")) {
            path.push(p);
        }
        path.iter()
            .rev()
            .fold(f64::INFINITY, |imp, &n| self.score(view, n, imp).imp)
    }

    /// Importance of every node in `view`, top down (`O(nodes)`: for tests and diagnostics,
    /// not per frame).
    pub fn importances(&self, view: &View) -> Vec<f64> {
        let mut imp = Vec::with_capacity(self.nodes.len());
        for i in 0..self.nodes.len() {
            let p = self.nodes[i].parent;
            let pi = if p == NO_PARENT {
                f64::INFINITY
            } else {
                imp[p as usize]
            };
            imp.push(self.score(view, i as u32, pi).imp);
        }
        imp
    }
}

/// How much refinement a frame may do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Split and collapse until no exchange pays (batch renders of camera paths).
    Converged,
    /// At most `ops` split or collapse operations of refinement per frame (interactive style).
    /// Mandatory work (releasing invisible nodes, filling holes) is not counted.
    Capped {
        /// Largest number of refinement operations per frame.
        ops: usize,
    },
}

/// Per-frame parameters of [`Cut::update`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameParams {
    /// `M`: largest number of uploads this frame (`usize::MAX`: unlimited).
    pub uploads: usize,
    /// Pixel-error tolerance: nodes whose voxels project to at most this many pixels are not
    /// split (see the module documentation).
    pub pixel_error: f64,
    /// Refinement mode.
    pub mode: Mode,
}

impl Default for FrameParams {
    fn default() -> Self {
        FrameParams {
            uploads: DEFAULT_UPLOADS,
            pixel_error: DEFAULT_PIXEL_ERROR,
            mode: Mode::Converged,
        }
    }
}

impl FrameParams {
    /// Converged refinement with at most `uploads` uploads.
    pub fn converged(uploads: usize) -> Self {
        FrameParams {
            uploads,
            mode: Mode::Converged,
            ..Default::default()
        }
    }
    /// At most `ops` refinement operations and `uploads` uploads.
    pub fn capped(uploads: usize, ops: usize) -> Self {
        FrameParams {
            uploads,
            mode: Mode::Capped { ops },
            ..Default::default()
        }
    }
    /// The same with another pixel-error tolerance.
    pub fn with_pixel_error(self, pixel_error: f64) -> Self {
        FrameParams {
            pixel_error,
            ..self
        }
    }
}

/// Where a node stands relative to the cut (what the page-table builder needs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NodeState {
    /// Above the cut: an inner node of the page table.
    AboveCut,
    /// On the cut: a leaf of the page table (data if resident, empty otherwise).
    InCut,
    /// Below the cut: not in the page table.
    BelowCut,
}

/// Statistics of one [`Cut::update`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CutStats {
    /// Number of updates so far, this one included.
    pub frame: u64,
    /// Cut nodes per level (index = level, 0 = finest).
    pub cut_per_level: Vec<u32>,
    /// Cut nodes (resident or not).
    pub cut_nodes: usize,
    /// Nodes above the cut.
    pub above_nodes: usize,
    /// Resident cut nodes (blocks in use, ≤ `N`).
    pub resident: usize,
    /// Visible, non-empty cut nodes left without a block (only when `N` or `M` is 0).
    pub holes: usize,
    /// Whether every visible, non-empty cut node is resident.
    pub complete: bool,
    /// Estimated error of the cut: `Σ E` over cut nodes, a hole counting its importance
    /// (`D = 1`: its data is missing).
    pub total_error: f64,
    /// Cut nodes that the pixel tolerance would still let split with a positive gain.
    pub over_tolerance: usize,
    /// Whether the pixel tolerance is met everywhere (`over_tolerance == 0`).
    pub tolerance_met: bool,
    /// Refinement splits.
    pub splits: u32,
    /// Refinement collapses (to make room for splits).
    pub collapses: u32,
    /// Refinement operations (`splits + collapses`), what [`Mode::Capped`] limits.
    pub ops: u32,
    /// Collapses made to find room for holes (mandatory).
    pub room_collapses: u32,
    /// Holes coarsened to their parent to fit the budgets (mandatory).
    pub coarsenings: u32,
    /// Entirely invisible families collapsed (free).
    pub invisible_collapses: u32,
}

/// What changed in one frame: the pager frees [`frees`](CutUpdate::frees), then uploads
/// [`uploads`](CutUpdate::uploads).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CutUpdate {
    /// Nodes that became resident, in the order the cut decided them (holes most important
    /// first, then refinement in gain order); each needs a block and an upload. At most `M`.
    pub uploads: Vec<u32>,
    /// Nodes whose blocks were released (ascending).
    pub frees: Vec<u32>,
    /// Statistics.
    pub stats: CutStats,
}

/// Deterministic hasher for node indices, so that runs (and array-job tasks) are repeatable.
#[derive(Clone, Copy, Default)]
struct NodeHasher(u64);

impl Hasher for NodeHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    fn write_u32(&mut self, n: u32) {
        // Fibonacci hashing: the high bits, which the table uses for its control bytes, mix
        // all of the index.
        self.0 = (self.0 ^ n as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    }
}

type NodeMap<V> = HashMap<u32, V, BuildHasherDefault<NodeHasher>>;

/// A node on or above the cut.
#[derive(Clone, Copy, Debug)]
struct Slot {
    in_cut: bool,
    resident: bool,
    imp: f64,
    err: f64,
    voxel_px: f64,
    /// Split gain as a cut node, collapse loss as a parent above the cut. For a cut node not
    /// yet evaluated this frame (`exact == false`) it is the upper bound `E(b)`.
    gain: f64,
    /// Whether `gain` and `child_blocks` are exact (children scored).
    exact: bool,
    /// Whether the node is wholly in view.
    contained: bool,
    /// Children that would need a block after a split.
    child_blocks: u8,
    /// Version for lazy invalidation of heap entries.
    stamp: u64,
}

/// Heap entry; larger `key` first, ties to the smaller node index (determinism).
#[derive(Clone, Copy, Debug)]
struct Cand {
    key: f64,
    node: u32,
    stamp: u64,
}

impl PartialEq for Cand {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Cand {}
impl PartialOrd for Cand {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Cand {
    fn cmp(&self, o: &Self) -> Ordering {
        self.key
            .total_cmp(&o.key)
            .then_with(|| o.node.cmp(&self.node))
            .then_with(|| self.stamp.cmp(&o.stamp))
    }
}

/// Per-frame working state.
struct Frame<'v> {
    view: &'v View,
    tol: f64,
    uploads_left: usize,
    /// (node, true = upload / false = free), in order.
    events: Vec<(u32, bool)>,
    stats: CutStats,
    /// Whether `collapse_for_room` dropped families from the collapse heap.
    dropped_collapses: bool,
}

/// The working set: a cut through the octree with its resident blocks, refined each frame.
///
/// `Clone` is `O(|cut|)` (the tree is shared), so that a batch renderer can run the cuts of
/// future frames ahead (prefetch) without disturbing the current one.
#[derive(Clone, Debug)]
pub struct Cut {
    tree: Arc<CutTree>,
    blocks: usize,
    slots: NodeMap<Slot>,
    resident: usize,
    cut_sorted: Vec<u32>,
    split_heap: BinaryHeap<Cand>,
    collapse_heap: BinaryHeap<Cand>,
    stamp: u64,
    frame: u64,
}

impl Cut {
    /// A cut holding only the root (not yet resident) with a cache of `blocks` (`N`) blocks.
    pub fn new(tree: Arc<CutTree>, blocks: usize) -> Cut {
        let mut slots = NodeMap::default();
        slots.insert(0, Cut::fresh_slot(true, 1));
        Cut {
            tree,
            blocks,
            slots,
            resident: 0,
            cut_sorted: vec![0],
            split_heap: BinaryHeap::new(),
            collapse_heap: BinaryHeap::new(),
            stamp: 1,
            frame: 0,
        }
    }

    fn fresh_slot(in_cut: bool, stamp: u64) -> Slot {
        Slot {
            in_cut,
            resident: false,
            imp: 0.0,
            err: 0.0,
            voxel_px: 0.0,
            gain: 0.0,
            exact: false,
            contained: false,
            child_blocks: 0,
            stamp,
        }
    }

    /// The shared static tree.
    pub fn tree(&self) -> &Arc<CutTree> {
        &self.tree
    }

    /// Replaces the tree (after a transfer-function change); the next update frees what
    /// became transparent and fills what became visible.
    ///
    /// # Panics
    /// If the new tree has a different node count.
    pub fn set_tree(&mut self, tree: Arc<CutTree>) {
        assert_eq!(tree.node_count(), self.tree.node_count(), "same geometry");
        self.tree = tree;
    }

    /// `N`: the cache size in blocks.
    pub fn blocks(&self) -> usize {
        self.blocks
    }

    /// Number of resident cut nodes.
    pub fn resident_count(&self) -> usize {
        self.resident
    }

    /// Number of cut nodes.
    pub fn cut_size(&self) -> usize {
        self.cut_sorted.len()
    }

    /// Current cut nodes, ascending (breadth-first order).
    pub fn nodes(&self) -> impl Iterator<Item = u32> + '_ {
        self.cut_sorted.iter().copied()
    }

    /// Whether `node` is on the cut.
    pub fn is_in_cut(&self, node: u32) -> bool {
        self.slots.get(&node).is_some_and(|s| s.in_cut)
    }

    /// Whether `node` is on the cut and holds a block.
    pub fn is_resident(&self, node: u32) -> bool {
        self.slots
            .get(&node)
            .is_some_and(|s| s.in_cut && s.resident)
    }

    /// Where `node` stands relative to the cut.
    pub fn state(&self, node: u32) -> NodeState {
        match self.slots.get(&node) {
            Some(s) if s.in_cut => NodeState::InCut,
            Some(_) => NodeState::AboveCut,
            None => NodeState::BelowCut,
        }
    }

    /// Importance of a node on or above the cut in the last updated view.
    pub fn last_importance(&self, node: u32) -> Option<f64> {
        self.slots.get(&node).map(|s| s.imp)
    }

    fn next_stamp(&mut self) -> u64 {
        self.stamp += 1;
        self.stamp
    }

    fn needs_block(&self, node: u32, s: &Slot) -> bool {
        s.imp > 0.0 && !self.tree.nodes[node as usize].empty
    }

    fn slot(&self, node: u32) -> &Slot {
        self.slots.get(&node).expect("node on or above the cut")
    }

    fn slot_mut(&mut self, node: u32) -> &mut Slot {
        self.slots.get_mut(&node).expect("node on or above the cut")
    }

    /// Gain from a node's score and its children's `(importance, error)`.
    fn gain_of(
        &self,
        tol: f64,
        node: u32,
        s: &Slot,
        kids: impl Iterator<Item = (f64, f64)>,
    ) -> f64 {
        if !self.splittable(tol, node, s) {
            return 0.0;
        }
        let (mut sum, mut n) = (0.0, 0usize);
        for (imp, err) in kids {
            if imp > 0.0 {
                sum += err;
                n += 1;
            }
        }
        let ed = s.err - if n > 0 { sum / n as f64 } else { 0.0 };
        if ed > 0.0 {
            ed
        } else {
            // Positive and at most E(b) even where the product underflows, so that the upper
            // bound of `upper_gain` holds and "gain > 0" is the same test as `splittable`.
            let g = s.err * STALLED_GAIN_FRACTION;
            if g > 0.0 {
                g
            } else {
                s.err
            }
        }
    }

    /// Whether `gain_of` is positive: visible, not a level-0 leaf, voxels over the tolerance,
    /// and some error to remove.
    fn splittable(&self, tol: f64, node: u32, s: &Slot) -> bool {
        s.imp > 0.0
            && self.tree.nodes[node as usize].children > 0
            && s.voxel_px > tol
            && s.err > 0.0
    }

    /// Upper bound of a cut node's split gain without scoring its children (`ED ≤ E`): the
    /// heap key until the node reaches the top, where its exact gain replaces it (lazy
    /// greedy), so a frame scores the children of only the nodes it actually considers.
    fn upper_gain(&self, tol: f64, node: u32, s: &Slot) -> f64 {
        if self.splittable(tol, node, s) {
            s.err
        } else {
            0.0
        }
    }

    /// Split gain and child block count of a cut node, scoring its children on the fly.
    fn cut_gain(&self, fr: &Frame, node: u32) -> (f64, u8) {
        let s = *self.slot(node);
        let t = &self.tree;
        if !self.splittable(fr.tol, node, &s) {
            return (0.0, 0);
        }
        let mut kids = [(0.0, 0.0); 8];
        let mut blocks = 0u8;
        let range = t.children(node);
        for (k, c) in range.clone().enumerate() {
            let sc = t.score(fr.view, c, s.imp);
            kids[k] = (sc.imp, sc.imp * t.error[c as usize]);
            if sc.imp > 0.0 && !t.nodes[c as usize].empty {
                blocks += 1;
            }
        }
        let g = self.gain_of(fr.tol, node, &s, kids[..range.len()].iter().copied());
        (g, blocks)
    }

    /// Collapse loss and child block count of a node above the cut, from its children's
    /// slots (they are all on or above the cut).
    fn above_gain(&self, fr: &Frame, node: u32) -> (f64, u8) {
        let s = *self.slot(node);
        let mut blocks = 0u8;
        for c in self.tree.children(node) {
            let cs = self.slot(c);
            if self.needs_block(c, cs) {
                blocks += 1;
            }
        }
        let kids = self.tree.children(node).map(|c| {
            let cs = self.slot(c);
            (cs.imp, cs.err)
        });
        (self.gain_of(fr.tol, node, &s, kids), blocks)
    }

    fn family_in_cut(&self, node: u32) -> bool {
        self.tree
            .children(node)
            .all(|c| self.slots.get(&c).is_some_and(|s| s.in_cut))
    }

    fn push_split(&mut self, node: u32) {
        let s = self.slot(node);
        if s.in_cut && s.gain > 0.0 {
            let c = Cand {
                key: s.gain,
                node,
                stamp: s.stamp,
            };
            self.split_heap.push(c);
        }
    }

    fn push_collapse(&mut self, node: u32) {
        let s = self.slot(node);
        if !s.in_cut && self.family_in_cut(node) {
            let c = Cand {
                key: -s.gain,
                node,
                stamp: s.stamp,
            };
            self.collapse_heap.push(c);
        }
    }

    /// The valid split candidate of highest key (an exact gain or an upper bound).
    fn pop_split(&mut self) -> Option<Cand> {
        while let Some(c) = self.split_heap.pop() {
            let Some(s) = self.slots.get(&c.node) else {
                continue;
            };
            if s.in_cut && s.stamp == c.stamp && s.gain > 0.0 {
                return Some(c);
            }
        }
        None
    }

    /// Replaces a cut node's upper-bound gain by the exact one and queues it again.
    fn evaluate(&mut self, fr: &Frame, node: u32) {
        let (g, cb) = self.cut_gain(fr, node);
        debug_assert!(
            !self.slot(node).contained || cb == self.tree.solid_children[node as usize],
            "a node wholly in view has every solid child visible"
        );
        let st = self.next_stamp();
        let s = self.slot_mut(node);
        s.gain = g;
        s.child_blocks = cb;
        s.exact = true;
        s.stamp = st;
        self.push_split(node);
    }

    /// Loss of the cheapest valid collapse candidate, dropping stale entries on top.
    fn peek_collapse_loss(&mut self) -> Option<f64> {
        while let Some(c) = self.collapse_heap.peek().copied() {
            let ok = self
                .slots
                .get(&c.node)
                .is_some_and(|s| !s.in_cut && s.stamp == c.stamp)
                && self.family_in_cut(c.node);
            if ok {
                return Some(-c.key);
            }
            self.collapse_heap.pop();
        }
        None
    }

    /// Blocks that collapsing the family of `p` frees (resident children minus `p`'s own).
    fn collapse_frees(&self, p: u32) -> i64 {
        let need = self.needs_block(p, self.slot(p)) as i64;
        let held = self
            .tree
            .children(p)
            .filter(|&k| self.slot(k).resident)
            .count() as i64;
        held - need
    }

    fn pop_collapse(&mut self) -> Option<Cand> {
        while let Some(c) = self.collapse_heap.pop() {
            if let Some(s) = self.slots.get(&c.node) {
                if !s.in_cut && s.stamp == c.stamp && self.family_in_cut(c.node) {
                    return Some(c);
                }
            }
        }
        None
    }

    fn upload(&mut self, fr: &mut Frame, node: u32) {
        let s = self.slot_mut(node);
        debug_assert!(s.in_cut && !s.resident);
        s.resident = true;
        self.resident += 1;
        debug_assert!(self.resident <= self.blocks);
        fr.uploads_left -= 1;
        fr.events.push((node, true));
    }

    fn free(&mut self, fr: &mut Frame, node: u32) {
        let s = self.slot_mut(node);
        debug_assert!(s.resident);
        s.resident = false;
        self.resident -= 1;
        fr.events.push((node, false));
    }

    /// Removes everything on and above the cut below `p` and puts `p` on the cut without a
    /// block. Returns how many holes went with it.
    fn collapse_subtree(&mut self, fr: &mut Frame, p: u32) -> usize {
        let mut holes = 0;
        let mut stack: Vec<u32> = self.tree.children(p).collect();
        while let Some(c) = stack.pop() {
            let Some(s) = self.slots.remove(&c) else {
                continue;
            };
            if s.in_cut {
                if s.resident {
                    self.resident -= 1;
                    fr.events.push((c, false));
                } else if self.needs_block(c, &s) {
                    holes += 1;
                }
            } else {
                stack.extend(self.tree.children(c));
            }
        }
        let st = self.next_stamp();
        let s = self.slot_mut(p);
        s.in_cut = true;
        s.resident = false;
        s.stamp = st;
        holes
    }

    /// Collapses the family of `p` (children all on the cut), uploading `p` if it needs a
    /// block; the caller has checked the budgets. Returns the holes removed.
    fn collapse(&mut self, fr: &mut Frame, p: u32) -> usize {
        let holes = self.collapse_subtree(fr, p);
        if self.needs_block(p, self.slot(p)) {
            self.upload(fr, p);
        }
        self.push_split(p);
        if let Some(q) = self.tree.parent(p) {
            self.push_collapse(q);
        }
        holes
    }

    /// Splits cut node `b`, uploading the children that need blocks; the caller has checked
    /// the budgets.
    fn split(&mut self, fr: &mut Frame, b: u32) {
        if self.slot(b).resident {
            self.free(fr, b);
        }
        let st = self.next_stamp();
        let sb = {
            let s = self.slot_mut(b);
            s.in_cut = false;
            s.stamp = st;
            *s
        };
        let t = Arc::clone(&self.tree);
        for c in t.children(b) {
            let sc = t.score(fr.view, c, sb.imp);
            let st = self.next_stamp();
            let mut s = Cut::fresh_slot(true, st);
            s.imp = sc.imp;
            s.err = sc.imp * t.error[c as usize];
            s.voxel_px = sc.voxel_px;
            s.contained = sc.contained;
            self.slots.insert(c, s);
            if self.needs_block(c, &s) {
                self.upload(fr, c);
            }
            let g = self.upper_gain(fr.tol, c, &s);
            self.slot_mut(c).gain = g;
            self.push_split(c);
        }
        self.push_collapse(b);
        fr.stats.splits += 1;
    }

    /// Phase 1: importance, error and voxel size of every node on and above the cut, top
    /// down (parents precede children in ascending index).
    fn rescore(&mut self, fr: &Frame, keys: &[u32]) {
        for &n in keys {
            let pimp = match self.tree.parent(n) {
                None => f64::INFINITY,
                Some(p) => self.slot(p).imp,
            };
            let sc = self.tree.score(fr.view, n, pimp);
            let st = self.next_stamp();
            let err = sc.imp * self.tree.error[n as usize];
            let s = self.slot_mut(n);
            s.imp = sc.imp;
            s.err = err;
            s.voxel_px = sc.voxel_px;
            s.contained = sc.contained;
            s.stamp = st;
            s.gain = 0.0;
            s.exact = false;
            s.child_blocks = 0;
        }
    }

    /// Phase 2: release blocks no longer needed; collapse entirely invisible families.
    fn release_invisible(&mut self, fr: &mut Frame, keys: &[u32]) {
        for &n in keys {
            let s = *self.slot(n);
            if s.in_cut && s.resident && !self.needs_block(n, &s) {
                self.free(fr, n);
            }
        }
        // Descending: children before parents, so whole invisible subtrees fold up in one pass.
        for &n in keys.iter().rev() {
            let Some(s) = self.slots.get(&n) else {
                continue;
            };
            if !s.in_cut && s.imp == 0.0 && self.family_in_cut(n) {
                self.collapse_subtree(fr, n);
                fr.stats.invisible_collapses += 1;
            }
        }
    }

    /// Phase 3: gains and both heaps, from the cut.
    fn rebuild_queues(&mut self, fr: &Frame, keys: &[u32]) {
        self.split_heap.clear();
        self.collapse_heap.clear();
        for &n in keys {
            let Some(s) = self.slots.get(&n) else {
                continue;
            };
            let (g, cb, exact) = if s.in_cut {
                (self.upper_gain(fr.tol, n, s), 0, false)
            } else {
                let (g, cb) = self.above_gain(fr, n);
                (g, cb, true)
            };
            let s = self.slot_mut(n);
            s.gain = g;
            s.child_blocks = cb;
            s.exact = exact;
            if s.in_cut {
                self.push_split(n);
            } else {
                self.push_collapse(n);
            }
        }
    }

    /// The cheapest valid collapse that frees at least one block, affordable with
    /// `uploads_for_it` uploads (excluding the family of `keep`), performed. Returns the
    /// holes it removed, or `None` when there is none.
    ///
    /// Families that free nothing are dropped from the heap (their residency cannot change
    /// before the holes are filled); `fill_holes` rebuilds the heap afterwards.
    fn collapse_for_room(&mut self, fr: &mut Frame, uploads_for_it: usize) -> Option<usize> {
        let mut aside = Vec::new();
        let mut done = None;
        while let Some(c) = self.pop_collapse() {
            let p = c.node;
            if self.collapse_frees(p) <= 0 {
                fr.dropped_collapses = true;
                continue;
            }
            if (self.needs_block(p, self.slot(p)) as usize) <= uploads_for_it {
                done = Some(self.collapse(fr, p));
                fr.stats.room_collapses += 1;
                break;
            }
            aside.push(c);
        }
        self.collapse_heap.extend(aside);
        done
    }

    fn rebuild_collapse_heap(&mut self) {
        self.collapse_heap.clear();
        let mut above: Vec<u32> = self
            .slots
            .iter()
            .filter(|(_, s)| !s.in_cut)
            .map(|(&n, _)| n)
            .collect();
        above.sort_unstable();
        for n in above {
            self.push_collapse(n);
        }
    }

    /// Phase 4: fill holes, making room or coarsening until they fit. Returns the holes left.
    fn fill_holes(&mut self, fr: &mut Frame) -> usize {
        let mut heap = BinaryHeap::new();
        let mut count = 0usize;
        for (&n, s) in &self.slots {
            if s.in_cut && !s.resident && self.needs_block(n, s) {
                heap.push(Cand {
                    key: -s.imp,
                    node: n,
                    stamp: s.stamp,
                });
                count += 1;
            }
        }
        let valid = |cut: &Cut, c: &Cand| {
            cut.slots.get(&c.node).is_some_and(|s| {
                s.in_cut && !s.resident && s.stamp == c.stamp && cut.needs_block(c.node, s)
            })
        };
        // Without an upload or a block nothing can be filled, and coarsening would only throw
        // resident data away.
        while count > 0 && fr.uploads_left > 0 && self.blocks > 0 {
            let over_up = count > fr.uploads_left;
            let over_blocks = self.resident + count > self.blocks;
            if !over_up && !over_blocks {
                break;
            }
            if !over_up {
                if let Some(h) = self.collapse_for_room(fr, fr.uploads_left - count) {
                    count -= h;
                    continue;
                }
            }
            // Coarsen the least important hole: its parent's subtree becomes one hole.
            let h = loop {
                match heap.pop() {
                    Some(c) if valid(self, &c) => break Some(c),
                    Some(_) => continue,
                    None => break None,
                }
            };
            let Some(h) = h else { break };
            let Some(p) = self.tree.parent(h.node) else {
                heap.push(h);
                break;
            };
            count -= self.collapse_subtree(fr, p);
            fr.stats.coarsenings += 1;
            let s = *self.slot(p);
            if self.needs_block(p, &s) {
                heap.push(Cand {
                    key: -s.imp,
                    node: p,
                    stamp: s.stamp,
                });
                count += 1;
            }
            self.push_split(p);
            if let Some(q) = self.tree.parent(p) {
                self.push_collapse(q);
            }
        }
        if fr.dropped_collapses {
            self.rebuild_collapse_heap();
            fr.dropped_collapses = false;
        }
        let mut holes: Vec<Cand> = heap.into_iter().filter(|c| valid(self, c)).collect();
        // Most important first (the key is the negated importance).
        holes.sort_by(|a, b| a.key.total_cmp(&b.key).then(a.node.cmp(&b.node)));
        holes.dedup_by_key(|c| c.node);
        let mut left = 0;
        for c in holes {
            if fr.uploads_left > 0 && self.resident < self.blocks {
                self.upload(fr, c.node);
            } else {
                left += 1;
            }
        }
        left
    }

    /// Phase 5: refinement by splits and paying exchanges.
    fn refine(&mut self, fr: &mut Frame, cap: Option<usize>) {
        let mut ops = 0usize;
        let mut no_uploads: Vec<Cand> = Vec::new();
        'passes: loop {
            let mut progressed = false;
            let mut deferred: Vec<Cand> = Vec::new();
            while let Some(cand) = self.pop_split() {
                if cap.is_some_and(|c| ops >= c) {
                    deferred.push(cand);
                    self.split_heap.extend(deferred);
                    break 'passes;
                }
                let b = cand.node;
                let s = *self.slot(b);
                if !s.exact {
                    // Lazy greedy: score the children only if the split might happen. Wholly
                    // in view, every solid child is visible, so the blocks are known already;
                    // and a split that needs room cannot pay if its upper bound does not
                    // beat the cheapest collapse.
                    if s.contained {
                        let need = self.tree.solid_children[b as usize] as usize;
                        if need > fr.uploads_left {
                            no_uploads.push(cand);
                            continue;
                        }
                        let free = self.blocks as i64 - self.resident as i64;
                        if need as i64 - s.resident as i64 > free {
                            let bar = s.gain * (1.0 - PAYS_MARGIN);
                            if self.peek_collapse_loss().is_none_or(|l| l >= bar) {
                                deferred.push(cand);
                                continue;
                            }
                        }
                    }
                    self.evaluate(fr, b);
                    continue;
                }
                let need_up = s.child_blocks as usize;
                if need_up > fr.uploads_left {
                    // Uploads only shrink within a frame: retry next frame.
                    no_uploads.push(cand);
                    continue;
                }
                let free = self.blocks as i64 - self.resident as i64;
                let delta = need_up as i64 - s.resident as i64;
                if delta <= free {
                    self.split(fr, b);
                    ops += 1;
                    progressed = true;
                    continue;
                }
                // Memory is full: the cheapest families must pay for the room. If even the
                // cheapest loses as much as this split gains, no plan can pay.
                let bar = s.gain * (1.0 - PAYS_MARGIN);
                if self.peek_collapse_loss().is_none_or(|l| l >= bar) {
                    deferred.push(cand);
                    continue;
                }
                let deficit = delta - free;
                let parent = self.tree.parent(b);
                let (mut plan, mut aside) = (Vec::new(), Vec::new());
                let (mut freed, mut loss, mut ups) = (0i64, 0.0f64, need_up);
                while freed < deficit && loss < bar {
                    let Some(c) = self.pop_collapse() else { break };
                    let p = c.node;
                    if Some(p) == parent {
                        aside.push(c);
                        continue;
                    }
                    let frees = self.collapse_frees(p);
                    if frees <= 0 {
                        // Its children's residency cannot change while it is a family: it
                        // will never free room this frame.
                        continue;
                    }
                    freed += frees;
                    loss += self.slot(p).gain;
                    ups += self.needs_block(p, self.slot(p)) as usize;
                    plan.push(c);
                }
                let fits_cap = cap.is_none_or(|c| ops + plan.len() < c);
                let pays = loss < bar;
                if freed >= deficit && pays && ups <= fr.uploads_left && fits_cap {
                    for c in &plan {
                        self.collapse(fr, c.node);
                        fr.stats.collapses += 1;
                        ops += 1;
                    }
                    self.split(fr, b);
                    ops += 1;
                    progressed = true;
                } else {
                    self.collapse_heap.extend(plan);
                    deferred.push(cand);
                }
                self.collapse_heap.extend(aside);
            }
            // New families formed by collapses can pay for a deferred split: try again.
            let again = cap.is_none() && progressed && !deferred.is_empty();
            self.split_heap.extend(deferred);
            if !again {
                break;
            }
        }
        self.split_heap.extend(no_uploads);
    }

    /// Advances the cut to `view`: see the module documentation for the phases.
    pub fn update(&mut self, view: &View, params: &FrameParams) -> CutUpdate {
        let tol = if params.pixel_error.is_nan() {
            DEFAULT_PIXEL_ERROR
        } else {
            params.pixel_error.max(0.0)
        };
        let mut fr = Frame {
            view,
            tol,
            uploads_left: params.uploads,
            events: Vec::new(),
            stats: CutStats::default(),
            dropped_collapses: false,
        };
        let cap = match params.mode {
            Mode::Converged => None,
            Mode::Capped { ops } => Some(ops),
        };
        let mut keys: Vec<u32> = self.slots.keys().copied().collect();
        keys.sort_unstable();
        self.rescore(&fr, &keys);
        self.release_invisible(&mut fr, &keys);
        keys.retain(|n| self.slots.contains_key(n));
        self.rebuild_queues(&fr, &keys);
        let holes = self.fill_holes(&mut fr);
        self.refine(&mut fr, cap);
        self.finish(fr, holes)
    }

    fn finish(&mut self, fr: Frame, holes: usize) -> CutUpdate {
        self.frame += 1;
        // Net effect per node: a block freed and taken again in one frame is kept.
        let mut first: NodeMap<(bool, usize)> = NodeMap::default();
        for (k, &(n, up)) in fr.events.iter().enumerate() {
            first.entry(n).or_insert((up, k));
        }
        let mut last: NodeMap<(bool, usize)> = NodeMap::default();
        for (k, &(n, up)) in fr.events.iter().enumerate() {
            last.insert(n, (up, k));
        }
        let mut uploads: Vec<(usize, u32)> = Vec::new();
        let mut frees: Vec<u32> = Vec::new();
        for (&n, &(first_up, _)) in &first {
            let (last_up, at) = last[&n];
            let was = !first_up;
            match (was, last_up) {
                (false, true) => uploads.push((at, n)),
                (true, false) => frees.push(n),
                _ => {}
            }
        }
        uploads.sort_unstable();
        frees.sort_unstable();

        let mut stats = fr.stats;
        stats.frame = self.frame;
        stats.ops = stats.splits + stats.collapses;
        stats.cut_per_level = vec![0; self.tree.level_count()];
        self.cut_sorted.clear();
        let mut total = 0.0;
        let mut above = 0;
        for (&n, s) in &self.slots {
            if s.in_cut {
                self.cut_sorted.push(n);
                stats.cut_per_level[self.tree.level(n) as usize] += 1;
                let hole = !s.resident && self.needs_block(n, s);
                total += if hole { s.imp } else { s.err };
                if s.gain > 0.0 {
                    stats.over_tolerance += 1;
                }
            } else {
                above += 1;
            }
        }
        self.cut_sorted.sort_unstable();
        stats.cut_nodes = self.cut_sorted.len();
        stats.above_nodes = above;
        stats.resident = self.resident;
        stats.holes = holes;
        stats.complete = holes == 0;
        stats.total_error = total;
        stats.tolerance_met = stats.over_tolerance == 0;
        CutUpdate {
            uploads: uploads.into_iter().map(|(_, n)| n).collect(),
            frees,
            stats,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    /// A synthetic volume: value = distance from the centre over the half diagonal (0 at the
    /// centre, 1 at the corners), missing where x ≥ `mask_x` (a "land" slab).
    struct Fixture {
        geometry: Geometry,
        inputs: Vec<NodeInputs>,
    }

    fn fixture(dims: [u64; 3], brick: u32) -> Fixture {
        let geometry = Geometry::new(dims, brick, 2).unwrap();
        let c = dims.map(|d| d as f64 / 2.0);
        let half_diag = c.iter().map(|x| x * x).sum::<f64>().sqrt();
        let mask_x = dims[0] as f64 * 0.85;
        let stats: Vec<BrickStats> = (0..geometry.nodes.len() as u32)
            .map(|i| {
                let n = geometry.nodes[i as usize];
                let b = NodeInputs::voxel_box(&geometry, i);
                // the stored brick: core plus two ghost voxels of its level
                let s = geometry.levels[n.level as usize].scale_log2;
                let g = [0, 1, 2].map(|a| 2.0 * (1u64 << s[a]) as f64);
                let lo = [0, 1, 2].map(|a| (b.lo[a] - g[a]).max(0.0));
                let hi = [0, 1, 2].map(|a| (b.hi[a] + g[a]).min(dims[a] as f64));
                if lo[0] >= mask_x {
                    return BrickStats {
                        min: f64::NAN,
                        max: f64::NAN,
                        mean: f64::NAN,
                        ..Default::default()
                    };
                }
                let hi_valid = [hi[0].min(mask_x), hi[1], hi[2]];
                let near = (0..3)
                    .map(|a| (lo[a] - c[a]).max(c[a] - hi_valid[a]).max(0.0).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let far = (0..3)
                    .map(|a| (c[a] - lo[a]).abs().max((hi_valid[a] - c[a]).abs()).powi(2))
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
            .collect();
        let inputs = NodeInputs::from_stats(&geometry, &stats);
        Fixture { geometry, inputs }
    }

    fn small() -> Fixture {
        fixture([480, 360, 120], 16)
    }

    /// Opacity zero below 0.4 (the core of the volume is transparent), ramping up beyond.
    fn shell_tf(_lo: f64, hi: f64) -> f32 {
        ((hi - 0.4) / 0.6).clamp(0.0, 1.0) as f32
    }

    fn tree(f: &Fixture, tf: impl Fn(f64, f64) -> f32) -> Arc<CutTree> {
        Arc::new(CutTree::new(&f.geometry, &f.inputs, tf))
    }

    fn orbit(f: &Fixture, angle_deg: f64, dist: f64, fov: f64) -> View {
        let d = f.geometry.dims.map(|x| x as f64);
        let c = d.map(|x| x / 2.0);
        let r = dist * d.iter().cloned().fold(0.0, f64::max);
        let a = angle_deg.to_radians();
        let eye = [c[0] + r * a.cos(), c[1] + r * a.sin(), c[2] + 0.3 * r];
        View::perspective(eye, c, [0.0, 0.0, 1.0], fov, 640, 480)
    }

    /// The cut covers the tree: from the root, above-cut nodes lead to cut nodes only.
    fn check_structure(cut: &Cut) {
        let t = cut.tree();
        let mut stack = vec![0u32];
        let mut found = 0;
        while let Some(n) = stack.pop() {
            match cut.state(n) {
                NodeState::InCut => found += 1,
                NodeState::AboveCut => stack.extend(t.children(n)),
                NodeState::BelowCut => panic!("node {n} below the cut under an above-cut node"),
            }
        }
        assert_eq!(found, cut.cut_size());
        let mut prev = None;
        for n in cut.nodes() {
            assert!(cut.is_in_cut(n));
            assert!(prev < Some(n), "ascending");
            prev = Some(n);
        }
    }

    /// Replays a frame on a model of the pager and checks everything the cut promises.
    fn check_frame(
        cut: &Cut,
        up: &CutUpdate,
        view: &View,
        params: &FrameParams,
        pager: &mut HashSet<u32>,
    ) {
        let t = cut.tree();
        assert!(
            up.uploads.len() <= params.uploads,
            "{} uploads",
            up.uploads.len()
        );
        assert!(cut.resident_count() <= cut.blocks());
        assert_eq!(up.stats.resident, cut.resident_count());
        if let Mode::Capped { ops } = params.mode {
            assert!(up.stats.ops as usize <= ops);
        }
        for n in &up.frees {
            assert!(pager.remove(n), "freed {n} that was not resident");
        }
        for &n in &up.uploads {
            assert!(pager.insert(n), "uploaded {n} twice");
            assert!(t.max_opacity(n) > 0.0, "uploaded transparent node {n}");
            assert!(!t.is_empty(n), "uploaded empty node {n}");
            assert!(
                view.intersects(&view.world_box(&t.bbox(n))),
                "uploaded off-screen {n}"
            );
        }
        let resident: HashSet<u32> = cut.nodes().filter(|&n| cut.is_resident(n)).collect();
        assert_eq!(&resident, pager);
        check_structure(cut);
        if cut.blocks() >= 1 && params.uploads >= 1 {
            assert!(up.stats.complete, "holes left: {:?}", up.stats);
            // complete: every visible non-empty cut node is resident
            for n in cut.nodes() {
                let visible = t.importance(view, n) > 0.0;
                assert_eq!(cut.is_resident(n), visible && !t.is_empty(n), "node {n}");
            }
        }
        assert!(up.stats.total_error.is_finite() && up.stats.total_error >= 0.0);
    }

    fn camera_path(f: &Fixture) -> Vec<View> {
        let mut v = Vec::new();
        for k in 0..24 {
            v.push(orbit(f, 15.0 * k as f64, 1.2 - 0.04 * k as f64, 45.0));
        }
        let c = f.geometry.dims.map(|x| x as f64 / 2.0);
        // inside the volume, looking around; then looking away; then far
        for k in 0..8 {
            let a = (45.0 * k as f64).to_radians();
            v.push(View::perspective(
                c,
                [c[0] + a.cos(), c[1] + a.sin(), c[2]],
                [0.0, 0.0, 1.0],
                70.0,
                320,
                240,
            ));
        }
        v.push(View::perspective(
            [-500.0, 0.0, 0.0],
            [-1000.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
            45.0,
            640,
            480,
        ));
        v.push(orbit(f, 30.0, 50.0, 45.0));
        v.push(orbit(f, 30.0, 0.7, 45.0));
        v.push(View::orthographic(
            [c[0], -400.0, c[2]],
            c,
            [0.0, 0.0, 1.0],
            300.0,
            400,
            300,
        ));
        v
    }

    #[test]
    fn budgets_hold_on_a_camera_path() {
        let f = small();
        let t = tree(&f, shell_tf);
        for params in [
            FrameParams::converged(16),
            FrameParams::capped(16, 5),
            FrameParams::capped(3, 100),
            FrameParams::converged(usize::MAX),
            FrameParams::converged(1).with_pixel_error(4.0),
        ] {
            for blocks in [1, 7, 60, 400] {
                let mut cut = Cut::new(Arc::clone(&t), blocks);
                let mut pager = HashSet::new();
                for view in camera_path(&f) {
                    let up = cut.update(&view, &params);
                    check_frame(&cut, &up, &view, &params, &mut pager);
                }
            }
        }
    }

    #[test]
    fn zero_budgets_are_safe() {
        let f = small();
        let t = tree(&f, shell_tf);
        // no blocks at all: nothing resident, holes reported
        let mut cut = Cut::new(Arc::clone(&t), 0);
        let up = cut.update(&orbit(&f, 0.0, 1.0, 45.0), &FrameParams::default());
        assert!(up.uploads.is_empty() && !up.stats.complete && up.stats.holes == 1);
        // uploads stop now and then: what is resident stays, holes wait for the next upload
        let mut cut = Cut::new(Arc::clone(&t), 120);
        let mut pager = HashSet::new();
        for (k, view) in camera_path(&f).iter().enumerate() {
            let params = FrameParams::converged(if k % 3 == 2 { 0 } else { 12 });
            let before = cut.resident_count();
            let up = cut.update(view, &params);
            if params.uploads == 0 {
                assert!(up.uploads.is_empty());
                assert_eq!(up.stats.coarsenings, 0);
                assert_eq!(cut.resident_count() + up.frees.len(), before);
                for n in &up.frees {
                    assert!(pager.remove(n));
                }
                check_structure(&cut);
            } else {
                check_frame(&cut, &up, view, &params, &mut pager);
            }
        }
    }

    #[test]
    fn child_importance_never_exceeds_parent() {
        let f = small();
        let t = tree(&f, shell_tf);
        let mut views = camera_path(&f);
        views.push(View::perspective(
            [240.0, 180.0, 60.0],
            [0.0; 3],
            [0.0, 0.0, 1.0],
            170.0,
            100,
            1000,
        ));
        views.push(View::perspective(
            [240.0, 180.0, 1e9],
            [240.0, 180.0, 60.0],
            [0.0, 1.0, 0.0],
            1e-3,
            1920,
            1080,
        ));
        for view in &views {
            let imp = t.importances(view);
            for n in 0..t.node_count() as u32 {
                assert!(imp[n as usize].is_finite() && imp[n as usize] >= 0.0);
                if let Some(p) = t.parent(n) {
                    assert!(imp[n as usize] <= imp[p as usize], "node {n} {view:?}");
                }
                if t.max_opacity(n) == 0.0 {
                    assert_eq!(imp[n as usize], 0.0);
                }
            }
            // the cut's per-frame scores are the same function
            let mut cut = Cut::new(Arc::clone(&t), 300);
            cut.update(view, &FrameParams::converged(64));
            for n in cut.nodes() {
                assert_eq!(cut.last_importance(n), Some(imp[n as usize]));
            }
        }
    }

    #[test]
    fn static_camera_converges_then_uploads_nothing() {
        let f = small();
        let t = tree(&f, shell_tf);
        let view = orbit(&f, 20.0, 1.0, 45.0);
        for params in [FrameParams::converged(10), FrameParams::capped(10, 3)] {
            let mut cut = Cut::new(Arc::clone(&t), 250);
            let mut pager = HashSet::new();
            let mut quiet = 0;
            for frame in 0..400 {
                let up = cut.update(&view, &params);
                check_frame(&cut, &up, &view, &params, &mut pager);
                if up.uploads.is_empty() && up.frees.is_empty() && up.stats.ops == 0 {
                    quiet += 1;
                } else {
                    assert_eq!(quiet, 0, "activity after convergence at frame {frame}");
                }
                if quiet == 5 {
                    break;
                }
            }
            assert_eq!(quiet, 5, "did not converge");
            // No split needs more than 7 blocks beyond its own, so at most that many stay free.
            assert!(cut.resident_count() + 7 >= 250, "memory should be used");
        }
        // unlimited uploads: the first frame converges
        let mut cut = Cut::new(Arc::clone(&t), 250);
        let first = cut.update(&view, &FrameParams::converged(usize::MAX));
        assert!(!first.uploads.is_empty());
        let second = cut.update(&view, &FrameParams::converged(usize::MAX));
        assert!(
            second.uploads.is_empty() && second.frees.is_empty(),
            "{:?}",
            second.stats
        );
    }

    #[test]
    fn transparent_and_offscreen_bricks_are_never_uploaded() {
        let f = small();
        // fully transparent transfer function: nothing at all
        let clear = tree(&f, |_, _| 0.0);
        let mut cut = Cut::new(clear, 100);
        for view in camera_path(&f) {
            let up = cut.update(&view, &FrameParams::converged(usize::MAX));
            assert!(up.uploads.is_empty());
            assert_eq!(cut.nodes().collect::<Vec<_>>(), vec![0]);
        }
        // looking away: nothing; then turning to it loads, turning away frees everything
        let t = tree(&f, shell_tf);
        let mut cut = Cut::new(Arc::clone(&t), 300);
        let away = View::perspective(
            [-10.0, 180.0, 60.0],
            [-20.0, 180.0, 60.0],
            [0.0, 0.0, 1.0],
            60.0,
            640,
            480,
        );
        let up = cut.update(&away, &FrameParams::default());
        assert!(up.uploads.is_empty() && cut.resident_count() == 0);
        let toward = orbit(&f, 0.0, 1.0, 45.0);
        let up = cut.update(&toward, &FrameParams::converged(usize::MAX));
        assert!(!up.uploads.is_empty());
        let before = cut.resident_count();
        let up = cut.update(&away, &FrameParams::default());
        assert_eq!(up.frees.len(), before);
        assert_eq!(cut.resident_count(), 0);
        assert_eq!(
            cut.nodes().collect::<Vec<_>>(),
            vec![0],
            "invisible families fold up"
        );
        // transparent core and a narrow view: the path checks in check_frame cover every upload
        let mut pager = HashSet::new();
        let narrow = View::perspective(
            [240.0, -300.0, 60.0],
            [100.0, 180.0, 60.0],
            [0.0, 0.0, 1.0],
            10.0,
            640,
            480,
        );
        let mut cut = Cut::new(Arc::clone(&t), 2000);
        let params = FrameParams::converged(usize::MAX);
        let up = cut.update(&narrow, &params);
        check_frame(&cut, &up, &narrow, &params, &mut pager);
        let some_core =
            (0..t.node_count() as u32).any(|n| t.max_opacity(n) == 0.0 && t.level(n) == 0);
        assert!(some_core, "fixture has transparent bricks");
        // a transfer-function change frees what became transparent
        let opaque_far = Arc::new(t.with_transfer(|_, hi| if hi > 0.9 { 1.0 } else { 0.0 }));
        cut.set_tree(Arc::clone(&opaque_far));
        let up = cut.update(&narrow, &params);
        assert!(!up.frees.is_empty());
        check_frame(&cut, &up, &narrow, &params, &mut pager);
    }

    #[test]
    fn pixel_error_keeps_far_views_coarse() {
        let f = small();
        let t = tree(&f, |_, _| 0.5);
        let depth = t.level_count() - 1;
        let params = FrameParams::converged(usize::MAX);
        let mut far = Cut::new(Arc::clone(&t), 100_000);
        let up = far.update(&orbit(&f, 10.0, 100.0, 45.0), &params);
        assert!(up.stats.tolerance_met);
        assert_eq!(far.nodes().collect::<Vec<_>>(), vec![0], "{:?}", up.stats);
        let mut mid = Cut::new(Arc::clone(&t), 100_000);
        let up_mid = mid.update(&orbit(&f, 10.0, 3.0, 45.0), &params);
        assert!(up_mid.stats.tolerance_met);
        let finest = |s: &CutStats| s.cut_per_level.iter().position(|&c| c > 0).unwrap();
        assert!(finest(&up_mid.stats) > 0 && finest(&up_mid.stats) < depth);
        let mut near = Cut::new(Arc::clone(&t), 100_000);
        let up_near = near.update(&orbit(&f, 10.0, 0.8, 45.0), &params);
        assert!(up_near.stats.tolerance_met);
        assert!(finest(&up_near.stats) < finest(&up_mid.stats));
        assert!(up_near.stats.cut_nodes > up_mid.stats.cut_nodes);
        // every cut node that could still be split shows its voxels within the tolerance
        let view = orbit(&f, 10.0, 0.8, 45.0);
        for n in near.nodes() {
            if t.level(n) > 0 && t.importance(&view, n) > 0.0 && t.data_error(n) > 0.0 {
                assert!(t.voxel_pixels(&view, n) <= 1.0);
            }
        }
        // moving away again: memory is not needed, but a looser tolerance lets it collapse
        // for free when it is (covered by the exchange); the cut stays valid
        let up = near.update(&orbit(&f, 10.0, 100.0, 45.0), &params);
        assert!(up.stats.tolerance_met);
        check_structure(&near);
    }

    #[test]
    fn root_only_with_one_block() {
        let f = small();
        let t = tree(&f, shell_tf);
        let mut cut = Cut::new(Arc::clone(&t), 1);
        assert_eq!(cut.nodes().collect::<Vec<_>>(), vec![0]);
        assert_eq!(cut.state(0), NodeState::InCut);
        assert_eq!(cut.state(1), NodeState::BelowCut);
        let mut pager = HashSet::new();
        let params = FrameParams::converged(usize::MAX);
        for (k, view) in camera_path(&f).iter().take(20).enumerate() {
            let up = cut.update(view, &params);
            check_frame(&cut, &up, view, &params, &mut pager);
            assert!(cut.resident_count() <= 1);
            if k == 0 {
                assert_eq!(up.uploads, vec![0]);
                assert_eq!(cut.nodes().collect::<Vec<_>>(), vec![0]);
            }
        }
    }

    #[test]
    fn clones_run_ahead_identically() {
        let f = small();
        let t = tree(&f, shell_tf);
        let path = camera_path(&f);
        let params = FrameParams::converged(12);
        let mut a = Cut::new(Arc::clone(&t), 150);
        a.update(&path[0], &params);
        let mut ahead = a.clone();
        let run: Vec<CutUpdate> = path[1..6]
            .iter()
            .map(|v| ahead.update(v, &params))
            .collect();
        for (v, expect) in path[1..6].iter().zip(&run) {
            assert_eq!(&a.update(v, &params), expect);
        }
        assert_eq!(
            a.nodes().collect::<Vec<_>>(),
            ahead.nodes().collect::<Vec<_>>()
        );
    }

    #[test]
    fn flat_volume_and_empty_bricks() {
        // ocean-like: flat, with a masked slab; z stops averaging after one level
        let f = fixture([900, 600, 24], 16);
        let t = tree(&f, shell_tf);
        assert!((0..t.node_count() as u32).any(|n| t.is_empty(n)));
        let mut cut = Cut::new(Arc::clone(&t), 500);
        let mut pager = HashSet::new();
        let params = FrameParams::capped(32, 40);
        for k in 0..30 {
            let view = orbit(&f, 12.0 * k as f64, 0.9, 50.0).with_spacing([1.0, 1.0, 10.0]);
            let up = cut.update(&view, &params);
            check_frame(&cut, &up, &view, &params, &mut pager);
        }
    }
}
