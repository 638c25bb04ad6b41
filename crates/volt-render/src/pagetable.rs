//! Building the device page table of a cut, the cache-block pool, and the stackless lookup
//! that both ray casters share (DESIGN.md §4).
//!
//! The page table is breadth-first over the tree *above and on* the cut: every node above
//! the cut ([`NodeState::Above`]) is an inner entry whose children (all of its octree
//! children, contiguous, in the octree's octant order) follow it; every node on the cut
//! ([`NodeState::Leaf`]) is a data leaf (its cache block) or an empty leaf. The root is entry 0.
//! Because the children of an inner entry are exactly the node's octree children in octree
//! order, [`volt_format::page_table::child_containing`]'s rank indexes them directly, which is
//! what lets the lookup descend without consulting the geometry.
//!
//! [`find_leaf`] is the descent, and [`find_leaf_from`] the same descent resumed at the
//! previous leaf's parent when that is on the way. The CUDA kernel mirrors both line by line:
//! keep them explicit.

use volt_format::page_table::{
    child_containing, DeviceGeometry, Entry, BLOCK_X_BITS, BLOCK_X_SHIFT, BLOCK_Y_BITS,
    BLOCK_Y_SHIFT, BLOCK_Z_BITS, MAX_BLOCKS, PAYLOAD_MASK, STATUS_INNER, STATUS_SHIFT,
};
use volt_format::Geometry;

/// Errors building a page table or a block pool.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum PageTableError {
    /// The root was reported [`NodeState::Below`]: a cut must contain at least the root.
    #[error("the root (node 0) is not part of the cut")]
    RootBelow,
    /// A child of a node above the cut was reported [`NodeState::Below`]: the cut has a hole.
    #[error("node {child} (child of node {parent}, which is above the cut) is below the cut: a cut must cover every child of a node above it")]
    ChildBelow {
        /// The node above the cut.
        parent: u32,
        /// Its child that is neither above nor on the cut.
        child: u32,
    },
    /// A level-0 node (a leaf of the octree, which has no children) was reported above the cut.
    #[error("node {node} is a level-0 brick and cannot be above the cut")]
    LeafAbove {
        /// The node.
        node: u32,
    },
    /// An entry field did not fit its bits (block coordinates past the encoding's limits,
    /// or more than 2^30 entries).
    #[error("page-table entry of node {node}: {message}")]
    Encoding {
        /// The node whose entry could not be encoded.
        node: u32,
        /// What the encoder said.
        message: String,
    },
    /// A block-pool grid that is zero along an axis or exceeds what the encoding addresses.
    #[error("block grid {grid:?} must be 1..={max:?} along x, y, z")]
    Grid {
        /// The grid asked for.
        grid: [u32; 3],
        /// The encoding's limits ([`MAX_BLOCKS`]).
        max: [u32; 3],
    },
}

/// What one octree node is in the current cut, as reported to [`build`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NodeState {
    /// Strictly above the cut: an inner entry whose children follow.
    Above,
    /// On the cut: a leaf of the page table.
    Leaf {
        /// Cache block holding the node's brick, or `None` for an empty leaf (nothing to
        /// sample: all missing, transparent under the transfer function, or culled).
        block: Option<[u32; 3]>,
    },
    /// Below the cut (not in the page table). Only valid for nodes whose ancestors include a
    /// node on the cut; [`build`] never asks about such nodes, and reports an error if a child
    /// of an [`NodeState::Above`] node (or the root) says this.
    Below,
}

/// Builds the page table of a cut: one 32-bit entry per node above and on the cut,
/// breadth-first, root first. `state` is called exactly once for each node of that tree (and
/// for no other node), in page-table order.
pub fn build(
    geo: &Geometry,
    state: impl FnMut(u32) -> NodeState,
) -> Result<Vec<u32>, PageTableError> {
    build_traced(geo, state).map(|(pt, _)| pt)
}

/// As [`build`], also returning for every page-table entry the octree node it stands for
/// (handy for statistics and for checking a backend's traversal).
pub fn build_traced(
    geo: &Geometry,
    mut state: impl FnMut(u32) -> NodeState,
) -> Result<(Vec<u32>, Vec<u32>), PageTableError> {
    // `order[i]` is the node of page-table entry i; children are appended as their parent is
    // visited, which is what makes the table breadth-first with contiguous siblings.
    let mut order: Vec<u32> = vec![0];
    let mut pt: Vec<u32> = Vec::new();
    let mut parent_of: Vec<u32> = vec![u32::MAX];
    let mut i = 0;
    while i < order.len() {
        let node = order[i];
        let entry = match state(node) {
            NodeState::Below if i == 0 => return Err(PageTableError::RootBelow),
            NodeState::Below => {
                return Err(PageTableError::ChildBelow {
                    parent: parent_of[i],
                    child: node,
                })
            }
            NodeState::Above => {
                if geo.nodes[node as usize].is_leaf() {
                    return Err(PageTableError::LeafAbove { node });
                }
                let first_child = order.len() as u32;
                for c in geo.children(node) {
                    order.push(c);
                    parent_of.push(node);
                }
                Entry::Inner { first_child }
            }
            NodeState::Leaf { block: Some(block) } => Entry::Data { block },
            NodeState::Leaf { block: None } => Entry::Empty,
        };
        let word = entry.encode().map_err(|e| PageTableError::Encoding {
            node,
            message: e.to_string(),
        })?;
        pt.push(word);
        i += 1;
    }
    Ok((pt, order))
}

/// Where [`find_leaf`] stopped: the page-table entry on the cut that contains a point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Leaf {
    /// The raw 32-bit entry (data or empty leaf; see [`volt_format::page_table::Entry`]).
    pub entry: u32,
    /// Its index in the page table.
    pub index: u32,
    /// Its level (0 = finest).
    pub level: u32,
    /// Its brick coordinate within that level.
    pub coord: [u32; 3],
}

/// The cache block coordinates of a data-leaf entry (the payload of status `01`).
#[inline]
pub fn data_block(entry: u32) -> [u32; 3] {
    let p = entry & PAYLOAD_MASK;
    [
        (p >> BLOCK_X_SHIFT) & ((1 << BLOCK_X_BITS) - 1),
        (p >> BLOCK_Y_SHIFT) & ((1 << BLOCK_Y_BITS) - 1),
        p & ((1 << BLOCK_Z_BITS) - 1),
    ]
}

/// An inner entry of the page table from which a descent can resume: the parent of the last
/// leaf found ([`find_leaf_from`]). Consecutive lookups along a ray mostly land in a sibling
/// of the last leaf, so resuming there saves the descent from the root (on the GPU, a chain of
/// dependent loads per level).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Inner {
    /// Its raw entry (status `00`; the payload is its first child's index).
    pub entry: u32,
    /// Its level.
    pub level: u32,
    /// Its brick coordinate within that level.
    pub coord: [u32; 3],
}

/// Whether [`Inner::holds`] is exact for this geometry: every extent at most 2^24 voxels, so
/// that every split plane and node face the descent and the test compare against is an integer
/// that `f32` holds exactly (both then round alike; larger volumes always descend from the root).
#[inline]
pub fn resume_exact(dg: &DeviceGeometry) -> bool {
    dg.dims[..3].iter().all(|&d| d <= 1 << 24)
}

impl Inner {
    /// Whether the descent from the root for `p` passes through this node.
    ///
    /// That descent reaches, at each level, the node whose coordinate is
    /// `min(floor(p / span), bricks − 1)` along each axis (a point below 0 in node 0), because
    /// each split test of [`child_containing`] compares `p` with the face between two nodes
    /// and goes low when the high node does not exist. So the node is on the path exactly when
    /// `p` is at or past its low face (unless it is first along the axis) and before its high
    /// face (unless it is last). Exact only where [`resume_exact`] holds; for a NaN coordinate
    /// (which clipped rays never give) it may answer false where the descent passes, which
    /// only sends the lookup back to the root.
    #[inline(always)]
    pub fn holds(&self, dg: &DeviceGeometry, p: [f32; 3]) -> bool {
        let lv = &dg.levels[self.level as usize];
        (0..3).all(|a| {
            let c = self.coord[a];
            let span = (dg.core as f32) * ((1u32 << lv.scale_log2[a]) as f32);
            (c == 0 || p[a] >= (c as f32) * span)
                && (c + 1 >= lv.bricks[a] || p[a] < ((c + 1) as f32) * span)
        })
    }
}

/// Stackless descent from the root to the leaf of the cut containing level-0 position `p`.
///
/// At each inner entry the child containing `p` is found with
/// [`child_containing`] (the same `f32` arithmetic as the CUDA kernel), and its entry is
/// `first_child + rank`. A point outside the volume ends in the leaf nearest to it along each
/// axis (the split tests clamp), so callers clip rays to the volume first.
///
/// # Panics
/// If `pt` is not a page table of `dg`'s geometry built by [`build`] (an index out of range);
/// an inner entry at level 0, which [`build`] never writes, ends the descent there.
#[inline]
pub fn find_leaf(pt: &[u32], dg: &DeviceGeometry, p: [f32; 3]) -> Leaf {
    find_leaf_from(pt, dg, p, None).0
}

/// [`find_leaf`], resuming at `start` (the parent of the previous leaf, as this returns it)
/// when `start` is on the root's path to `p` ([`Inner::holds`]; callers pass `None` where
/// [`resume_exact`] does not hold); also returns the parent of the leaf found (`None` for a
/// root leaf). The leaf is the one [`find_leaf`] finds, whatever `start` is.
// Always inlined: the CPU march calls it once per leaf from its AVX2 build, where it was an
// out-of-line call (baseline code, its result returned through memory).
#[inline(always)]
pub fn find_leaf_from(
    pt: &[u32],
    dg: &DeviceGeometry,
    p: [f32; 3],
    start: Option<Inner>,
) -> (Leaf, Option<Inner>) {
    let mut index = 0u32;
    let mut entry = pt[0];
    let mut level = dg.num_levels - 1;
    let mut coord = [0u32; 3];
    if let Some(s) = start.filter(|s| s.holds(dg, p)) {
        entry = s.entry;
        level = s.level;
        coord = s.coord;
    }
    let mut parent = None;
    while (entry >> STATUS_SHIFT) == STATUS_INNER && level > 0 {
        parent = Some(Inner {
            entry,
            level,
            coord,
        });
        let (rank, child) = child_containing(dg, level as usize, coord, p);
        index = (entry & PAYLOAD_MASK) + rank;
        entry = pt[index as usize];
        coord = child;
        level -= 1;
    }
    (
        Leaf {
            entry,
            index,
            level,
            coord,
        },
        parent,
    )
}

/// Cache blocks on a 3D grid (the device's brick texture is `grid · B` voxels along each
/// axis), handed out and taken back by index. Block `i` sits at
/// `(i mod gx, (i / gx) mod gy, i / (gx·gy))`. Blocks are handed out lowest index first, so a
/// fresh pool fills deterministically.
#[derive(Clone, Debug)]
pub struct BlockPool {
    grid: [u32; 3],
    /// Free block indices; popped from the end, so kept in decreasing order initially.
    free: Vec<u32>,
    used: Vec<bool>,
}

impl BlockPool {
    /// A pool of `grid[0]·grid[1]·grid[2]` blocks, all free. Each axis must be in
    /// `1..=MAX_BLOCKS` (4096, 2048, 128), what the page-table encoding can address.
    pub fn new(grid: [u32; 3]) -> Result<BlockPool, PageTableError> {
        if (0..3).any(|a| grid[a] == 0 || grid[a] > MAX_BLOCKS[a]) {
            return Err(PageTableError::Grid {
                grid,
                max: MAX_BLOCKS,
            });
        }
        let n = grid[0] * grid[1] * grid[2];
        Ok(BlockPool {
            grid,
            free: (0..n).rev().collect(),
            used: vec![false; n as usize],
        })
    }

    /// A compact, roughly cubic grid of at least `capacity` blocks (at least 1) whose axes do
    /// not exceed `max` (e.g. a device's 3D-texture limit divided by `B`, itself capped by
    /// [`MAX_BLOCKS`]), or `None` if `capacity` blocks cannot fit.
    pub fn grid_for(capacity: u32, max: [u32; 3]) -> Option<[u32; 3]> {
        let max = [0, 1, 2].map(|a| max[a].min(MAX_BLOCKS[a]));
        if max.contains(&0) {
            return None;
        }
        let n = capacity.max(1) as u64;
        let fit = |gx: u64, gy: u64| {
            let gz = n.div_ceil(gx * gy);
            (gz <= max[2] as u64).then_some([gx as u32, gy as u32, gz as u32])
        };
        // Roughly cubic first; z has the smallest limit (128), so the fallback fills x and y.
        let gx = ((n as f64).cbrt().ceil() as u64).clamp(1, max[0] as u64);
        let gy = ((n.div_ceil(gx) as f64).sqrt().ceil() as u64).clamp(1, max[1] as u64);
        fit(gx, gy).or_else(|| {
            let gx = max[0] as u64;
            fit(gx, n.div_ceil(gx).clamp(1, max[1] as u64))
        })
    }

    /// The grid, blocks along x, y, z.
    pub fn grid(&self) -> [u32; 3] {
        self.grid
    }

    /// Total number of blocks.
    pub fn capacity(&self) -> u32 {
        self.used.len() as u32
    }

    /// Blocks currently free.
    pub fn available(&self) -> u32 {
        self.free.len() as u32
    }

    /// Blocks currently handed out.
    pub fn in_use(&self) -> u32 {
        self.capacity() - self.available()
    }

    /// Whether block `block` is handed out.
    pub fn is_used(&self, block: u32) -> bool {
        self.used.get(block as usize).copied().unwrap_or(false)
    }

    /// Hands out a free block (lowest index first on a fresh pool), or `None` when full.
    pub fn alloc(&mut self) -> Option<u32> {
        let b = self.free.pop()?;
        self.used[b as usize] = true;
        Some(b)
    }

    /// Takes block `block` back.
    ///
    /// # Panics
    /// If `block` is not a block of this pool or is not handed out: freeing twice would hand
    /// one block to two bricks, silently corrupting images.
    pub fn free(&mut self, block: u32) {
        assert!(
            self.is_used(block),
            "block {block} freed but not in use (capacity {})",
            self.capacity()
        );
        self.used[block as usize] = false;
        self.free.push(block);
    }

    /// Grid coordinates of block `block` (x fastest).
    pub fn coords(&self, block: u32) -> [u32; 3] {
        block_coords(self.grid, block)
    }

    /// Index of the block at grid coordinates `c` (inverse of [`BlockPool::coords`]).
    pub fn index(&self, c: [u32; 3]) -> u32 {
        block_index(self.grid, c)
    }
}

/// Grid coordinates of block `block` on a grid of `grid` blocks (x fastest).
pub fn block_coords(grid: [u32; 3], block: u32) -> [u32; 3] {
    [
        block % grid[0],
        (block / grid[0]) % grid[1],
        block / (grid[0] * grid[1]),
    ]
}

/// Index of the block at grid coordinates `c` on a grid of `grid` blocks (x fastest).
pub fn block_index(grid: [u32; 3], c: [u32; 3]) -> u32 {
    c[0] + grid[0] * (c[1] + grid[1] * c[2])
}

/// The [`NodeState`] of `node` for the uniform cut at `level` (every node of that level on the
/// cut, every coarser node above it), given the block (or `None`, empty) of each node on the
/// cut. Clamped to the tree: a `level` past the root puts the root on the cut.
pub fn uniform_state(
    geo: &Geometry,
    level: usize,
    node: u32,
    block: impl FnOnce(u32) -> Option<[u32; 3]>,
) -> NodeState {
    let level = level.min(geo.depth() as usize);
    let l = geo.nodes[node as usize].level as usize;
    match l.cmp(&level) {
        std::cmp::Ordering::Greater => NodeState::Above,
        std::cmp::Ordering::Equal => NodeState::Leaf { block: block(node) },
        std::cmp::Ordering::Less => NodeState::Below,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use volt_format::page_table::{STATUS_DATA, STATUS_EMPTY};

    /// A deterministic pseudo-random generator (xorshift), so the tests need no crate.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn unit(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// A random cut: each node is split with probability `p_split` (level-0 nodes never).
    fn random_cut(geo: &Geometry, seed: u64, p_split: f64) -> Vec<NodeState> {
        let mut rng = Rng(seed | 1);
        let mut st = vec![NodeState::Below; geo.nodes.len()];
        let mut stack = vec![0u32];
        let mut next_block = 0u32;
        while let Some(n) = stack.pop() {
            let node = &geo.nodes[n as usize];
            if !node.is_leaf() && rng.unit() < p_split {
                st[n as usize] = NodeState::Above;
                stack.extend(geo.children(n));
            } else if rng.unit() < 0.2 {
                st[n as usize] = NodeState::Leaf { block: None };
            } else {
                let b = next_block;
                next_block += 1;
                st[n as usize] = NodeState::Leaf {
                    block: Some([b % 4096, (b / 4096) % 2048, b / (4096 * 2048)]),
                };
            }
        }
        st
    }

    fn contains(geo: &Geometry, node: u32, p: [f32; 3]) -> bool {
        let r = geo.node_fine_range(node);
        (0..3).all(|a| r[a].start as f32 <= p[a] && p[a] < r[a].end as f32)
    }

    #[test]
    fn round_trip_with_traversal() {
        for (dims, b) in [
            ([3602u64, 2394, 80], 64u32),
            ([200, 130, 70], 16),
            ([61, 1, 7], 8),
            ([50, 50, 50], 64),
            ([1000, 999, 3], 16),
        ] {
            let geo = Geometry::new(dims, b, 2).unwrap();
            let dg = DeviceGeometry::new(&geo).unwrap();
            for seed in 1..6u64 {
                let states = random_cut(&geo, seed * 7919, 0.8);
                let mut calls = 0;
                let (pt, order) = build_traced(&geo, |n| {
                    calls += 1;
                    states[n as usize]
                })
                .unwrap();
                // one entry per node above or on the cut, each asked about once
                let expected = states
                    .iter()
                    .filter(|s| !matches!(s, NodeState::Below))
                    .count();
                assert_eq!(pt.len(), expected);
                assert_eq!(calls, expected);
                // entries decode to what the states said; inner children are the octree's
                for (i, (&w, &node)) in pt.iter().zip(&order).enumerate() {
                    match (Entry::decode(w).unwrap(), states[node as usize]) {
                        (Entry::Inner { first_child }, NodeState::Above) => {
                            let kids: Vec<u32> = geo.children(node).collect();
                            let fc = first_child as usize;
                            assert!(fc > i);
                            assert_eq!(&order[fc..fc + kids.len()], &kids[..]);
                        }
                        (Entry::Data { block }, NodeState::Leaf { block: Some(b) }) => {
                            assert_eq!(block, b)
                        }
                        (Entry::Empty, NodeState::Leaf { block: None }) => {}
                        (e, s) => panic!("entry {i}: {e:?} for {s:?}"),
                    }
                }
                // the lookup finds, for random points, the cut node containing the point
                let mut rng = Rng(seed);
                for _ in 0..500 {
                    let p = [0, 1, 2].map(|a| (rng.unit() * dims[a] as f64) as f32);
                    let p =
                        [0, 1, 2].map(|a| p[a].min(f32::from_bits((dims[a] as f32).to_bits() - 1)));
                    let leaf = find_leaf(&pt, &dg, p);
                    let node = order[leaf.index as usize];
                    assert_eq!(leaf.entry, pt[leaf.index as usize]);
                    let n = &geo.nodes[node as usize];
                    assert_eq!(n.level as u32, leaf.level);
                    assert_eq!(n.coord, leaf.coord);
                    assert!(contains(&geo, node, p), "{p:?} not in node {node}");
                    assert!(matches!(states[node as usize], NodeState::Leaf { .. }));
                }
            }
        }
    }

    #[test]
    fn data_block_decodes() {
        for b in [[0, 0, 0], [4095, 2047, 127], [17, 1000, 3]] {
            assert_eq!(data_block(Entry::Data { block: b }.encode().unwrap()), b);
        }
    }

    #[test]
    fn uniform_cut_sizes() {
        let geo = Geometry::new([200, 130, 70], 16, 2).unwrap();
        let dg = DeviceGeometry::new(&geo).unwrap();
        for level in 0..=geo.depth() as usize {
            let pt = build(&geo, |n| uniform_state(&geo, level, n, |_| Some([0, 0, 0]))).unwrap();
            let above: u64 = geo.levels[level + 1..]
                .iter()
                .map(|l| l.brick_count())
                .sum();
            assert_eq!(pt.len() as u64, above + geo.levels[level].brick_count());
            let leaves = pt
                .iter()
                .filter(|&&w| w >> STATUS_SHIFT == STATUS_DATA)
                .count();
            assert_eq!(leaves as u64, geo.levels[level].brick_count());
            let leaf = find_leaf(&pt, &dg, [199.5, 0.0, 69.9]);
            assert_eq!(leaf.level as usize, level);
        }
        // the root on the cut: one entry
        let pt = build(&geo, |_| NodeState::Leaf { block: None }).unwrap();
        assert_eq!(pt, vec![STATUS_EMPTY << STATUS_SHIFT]);
        let leaf = find_leaf(&pt, &dg, [1.0, 2.0, 3.0]);
        assert_eq!((leaf.index, leaf.level), (0, geo.depth()));
    }

    #[test]
    fn invalid_cuts_refused() {
        let geo = Geometry::new([200, 130, 70], 16, 2).unwrap();
        assert_eq!(
            build(&geo, |_| NodeState::Below),
            Err(PageTableError::RootBelow)
        );
        let first = geo.children(0).start;
        let r = build(&geo, |n| {
            if n == 0 {
                NodeState::Above
            } else {
                NodeState::Below
            }
        });
        assert_eq!(
            r,
            Err(PageTableError::ChildBelow {
                parent: 0,
                child: first
            })
        );
        let r = build(&geo, |_| NodeState::Above);
        assert!(matches!(r, Err(PageTableError::LeafAbove { .. })), "{r:?}");
        let r = build(&geo, |_| NodeState::Leaf {
            block: Some([4096, 0, 0]),
        });
        assert!(matches!(r, Err(PageTableError::Encoding { node: 0, .. })));
    }

    #[test]
    fn block_pool() {
        assert!(BlockPool::new([0, 1, 1]).is_err());
        assert!(BlockPool::new([4097, 1, 1]).is_err());
        assert!(BlockPool::new([1, 1, 129]).is_err());
        let mut pool = BlockPool::new([3, 2, 2]).unwrap();
        assert_eq!(pool.capacity(), 12);
        let got: Vec<u32> = std::iter::from_fn(|| pool.alloc()).collect();
        assert_eq!(got, (0..12).collect::<Vec<_>>());
        assert_eq!(pool.alloc(), None);
        let mut seen = std::collections::HashSet::new();
        for &b in &got {
            let c = pool.coords(b);
            assert!(c[0] < 3 && c[1] < 2 && c[2] < 2);
            assert_eq!(pool.index(c), b);
            assert!(seen.insert(c));
        }
        pool.free(5);
        pool.free(7);
        assert_eq!(pool.available(), 2);
        let a = pool.alloc().unwrap();
        let b = pool.alloc().unwrap();
        assert_eq!([a.min(b), a.max(b)], [5, 7]);
        assert_eq!(pool.in_use(), 12);
    }

    #[test]
    #[should_panic(expected = "not in use")]
    fn double_free_panics() {
        let mut pool = BlockPool::new([2, 1, 1]).unwrap();
        let b = pool.alloc().unwrap();
        pool.free(b);
        pool.free(b);
    }

    #[test]
    fn grid_for_fits() {
        for cap in [1u32, 2, 7, 64, 100, 1000, 4096, 100_000] {
            let g = BlockPool::grid_for(cap, [256, 256, 256]).unwrap();
            let n = g.iter().map(|&x| x as u64).product::<u64>();
            assert!(n >= cap as u64, "{cap} {g:?}");
            assert!(g[2] <= 128);
            assert!(n < 2 * cap as u64 + 64, "{cap} {g:?} wasteful");
        }
        assert_eq!(BlockPool::grid_for(10, [2, 2, 2]), None);
        assert_eq!(BlockPool::grid_for(8, [2, 2, 2]), Some([2, 2, 2]));
    }

    /// Points to look up in a volume of `dims` with node faces every `core · 2^s` voxels:
    /// random ones, ones exactly on faces and one float either side of them, and ones outside.
    fn probe_points(rng: &mut Rng, dims: [u64; 3], core: u32, n: usize) -> Vec<[f32; 3]> {
        (0..n)
            .map(|i| {
                [0, 1, 2].map(|a| {
                    let d = dims[a] as f64;
                    match i % 4 {
                        0 => (rng.unit() * d) as f32,
                        1 | 2 => {
                            let span = core as u64 * (1u64 << (rng.next() % 4));
                            let f = ((rng.next() % (dims[a] / span + 1)) * span) as f32;
                            match rng.next() % 3 {
                                0 => f,
                                1 => f32::from_bits(f.to_bits() + 1),
                                _ if f > 0.0 => f32::from_bits(f.to_bits() - 1),
                                _ => -0.0,
                            }
                        }
                        _ => ((rng.unit() * 1.2 - 0.1) * d) as f32,
                    }
                })
            })
            .collect()
    }

    /// The (level, coord) of every node the descent from the root passes for `p`.
    fn root_path(pt: &[u32], dg: &DeviceGeometry, p: [f32; 3]) -> Vec<(u32, [u32; 3])> {
        let mut path = Vec::new();
        let mut entry = pt[0];
        let mut level = dg.num_levels - 1;
        let mut coord = [0u32; 3];
        path.push((level, coord));
        while (entry >> STATUS_SHIFT) == STATUS_INNER && level > 0 {
            let (rank, child) = child_containing(dg, level as usize, coord, p);
            entry = pt[((entry & PAYLOAD_MASK) + rank) as usize];
            coord = child;
            level -= 1;
            path.push((level, coord));
        }
        path
    }

    #[test]
    fn holds_is_exactly_the_root_path() {
        for (dims, b) in [
            ([3602u64, 2394, 80], 64u32),
            ([200, 130, 70], 16),
            ([61, 1, 7], 8),
            ([1000, 999, 3], 16),
        ] {
            let geo = Geometry::new(dims, b, 2).unwrap();
            let dg = DeviceGeometry::new(&geo).unwrap();
            assert!(resume_exact(&dg));
            for seed in 1..4u64 {
                let states = random_cut(&geo, seed * 104729, 0.9);
                let (pt, order) = build_traced(&geo, |n| states[n as usize]).unwrap();
                let inner: Vec<Inner> = pt
                    .iter()
                    .zip(&order)
                    .filter(|(&w, _)| w >> STATUS_SHIFT == STATUS_INNER)
                    .map(|(&w, &node)| {
                        let n = &geo.nodes[node as usize];
                        Inner {
                            entry: w,
                            level: n.level as u32,
                            coord: n.coord,
                        }
                    })
                    .collect();
                let mut rng = Rng(seed * 31 + 7);
                let (mut on, mut off) = (0, 0);
                for p in probe_points(&mut rng, dims, dg.core, 400) {
                    let path = root_path(&pt, &dg, p);
                    for n in &inner {
                        let expected = path.contains(&(n.level, n.coord));
                        assert_eq!(n.holds(&dg, p), expected, "{dims:?} {n:?} at {p:?}");
                        if expected {
                            on += 1;
                        } else {
                            off += 1;
                        }
                    }
                }
                assert!(on > 400 && off > 400, "both answers exercised: {on} {off}");
            }
        }
    }

    #[test]
    fn resumed_lookups_equal_root_lookups() {
        for (dims, b) in [
            ([3602u64, 2394, 80], 64u32),
            ([200, 130, 70], 16),
            ([61, 1, 7], 8),
        ] {
            let geo = Geometry::new(dims, b, 2).unwrap();
            let dg = DeviceGeometry::new(&geo).unwrap();
            for seed in 1..4u64 {
                let states = random_cut(&geo, seed * 7907, 0.9);
                let pt = build(&geo, |n| states[n as usize]).unwrap();
                let mut rng = Rng(seed);
                let (mut resumed, mut lookups) = (0, 0);
                // walks along random rays, resuming every lookup at the previous one's parent
                for _ in 0..200 {
                    let o = [0, 1, 2].map(|a| rng.unit() * dims[a] as f64);
                    let d = [0, 1, 2].map(|_| rng.unit() - 0.5);
                    let mut start = None;
                    for k in 0..64 {
                        let t = k as f64 * (dims[0] + dims[1]) as f64 / 256.0;
                        let p = [0, 1, 2].map(|a| (o[a] + t * d[a]) as f32);
                        let root = find_leaf(&pt, &dg, p);
                        if start.is_some_and(|s: Inner| s.holds(&dg, p)) {
                            resumed += 1;
                        }
                        let (leaf, parent) = find_leaf_from(&pt, &dg, p, start);
                        assert_eq!(leaf, root, "{p:?} from {start:?}");
                        lookups += 1;
                        start = parent;
                    }
                }
                assert!(resumed * 4 > lookups, "{resumed} of {lookups} resumed");
            }
        }
    }
}
