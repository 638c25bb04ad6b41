//! Bricks, per-axis levels and the branch-on-need octree (DESIGN.md §1–§2).
//!
//! The octree is built over the brick grid of level 0. With `n` bricks along an axis, that axis
//! has `ceil(log2 n) + 1` levels; the tree depth is the largest of those. At tree depth `d`
//! (level `ℓ = depth − d`) every node spans `2^ℓ` leaf bricks along an axis that is still split
//! there, and an axis splits only if the node's extent exceeds half its span (branch on need),
//! so the nodes of one level are exactly the bricks of one uniform voxel grid: level `ℓ` has
//! voxel scale `2^min(ℓ, log2 S_a)` along axis `a`. An axis whose levels have run out (the z axis
//! of a flat ocean volume after one level) is no longer averaged.

use crate::error::FormatError;

/// Limits on a geometry, so that a hostile header cannot make us allocate without bound.
pub const MAX_NODES: u64 = 1 << 28;
/// Largest brick edge (stored voxels) accepted.
pub const MAX_BRICK: u32 = 256;
/// Smallest brick edge accepted.
pub const MIN_BRICK: u32 = 8;
/// Largest extent along one axis, in voxels.
pub const MAX_DIM: u64 = 1 << 32;
/// Largest number of levels (the page table's shift arithmetic assumes fewer than 32).
pub const MAX_LEVELS: usize = 24;

/// One resolution level: a uniform voxel grid cut into bricks.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Level {
    /// log2 of the voxel size along x, y, z in level-0 voxels.
    pub scale_log2: [u32; 3],
    /// Voxels along x, y, z (`ceil(dims / 2^scale_log2)`).
    pub dims: [u64; 3],
    /// Bricks along x, y, z (`ceil(level dims / core)`).
    pub bricks: [u64; 3],
    /// Index of the first node of this level in the breadth-first node table.
    pub first_node: u32,
}

impl Level {
    /// Number of bricks (nodes) in this level.
    pub fn brick_count(&self) -> u64 {
        self.bricks.iter().product()
    }
    /// Voxel count of this level.
    pub fn voxel_count(&self) -> u64 {
        self.dims.iter().product()
    }
}

/// One octree node; every node owns exactly one brick (same index in the brick table).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Node {
    /// Brick coordinate within its level's brick grid.
    pub coord: [u32; 3],
    /// Index of the first child in the node table (0 for leaves).
    pub first_child: u32,
    /// Level (0 = finest).
    pub level: u8,
    /// Bit `ix + 2·iy + 4·iz` set for each child octant present.
    pub child_mask: u8,
}

impl Node {
    /// Number of children.
    pub fn child_count(&self) -> u32 {
        self.child_mask.count_ones()
    }
    /// Whether the node is a leaf (a level-0 brick).
    pub fn is_leaf(&self) -> bool {
        self.child_mask == 0
    }
}

/// The complete brick geometry of a volume: levels and octree. Derived entirely from
/// `dims`, `brick` and `ghost`, so a reader recomputes it and compares it with the file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Geometry {
    /// Volume extent in voxels (x, y, z).
    pub dims: [u64; 3],
    /// Stored brick edge `B` in voxels, ghosts included.
    pub brick: u32,
    /// Ghost border width `G` on every side.
    pub ghost: u32,
    /// `log2` of the per-axis span `S_a` (next power of two of the leaf brick count).
    pub axis_log2: [u32; 3],
    /// Levels, finest first.
    pub levels: Vec<Level>,
    /// Nodes, breadth first from the root (coarsest level); children of a node contiguous.
    pub nodes: Vec<Node>,
    /// Per level, node index of each brick in raster order (x fastest).
    level_index: Vec<Vec<u32>>,
}

fn ceil_div(a: u64, b: u64) -> u64 {
    a.div_ceil(b)
}

fn ceil_log2(n: u64) -> u32 {
    if n <= 1 {
        0
    } else {
        64 - (n - 1).leading_zeros()
    }
}

impl Geometry {
    /// Builds the levels and the octree. Fails on zero or oversized dims, an unusable brick
    /// size, or a tree with more nodes than [`MAX_NODES`].
    pub fn new(dims: [u64; 3], brick: u32, ghost: u32) -> Result<Geometry, FormatError> {
        Geometry::with_max_nodes(dims, brick, ghost, MAX_NODES)
    }

    /// As [`Geometry::new`], refusing (before allocating anything) a tree of more than
    /// `max_nodes` nodes: a reader passes the node count its file can actually hold.
    pub fn with_max_nodes(
        dims: [u64; 3],
        brick: u32,
        ghost: u32,
        max_nodes: u64,
    ) -> Result<Geometry, FormatError> {
        for (a, &d) in dims.iter().enumerate() {
            if d == 0 || d > MAX_DIM {
                return Err(FormatError::malformed(
                    ["dims.x", "dims.y", "dims.z"][a],
                    format!("1..={MAX_DIM}"),
                    d,
                ));
            }
        }
        if !(MIN_BRICK..=MAX_BRICK).contains(&brick) {
            return Err(FormatError::malformed(
                "brick_size",
                format!("{MIN_BRICK}..={MAX_BRICK}"),
                brick,
            ));
        }
        // u64: a hostile `ghost` near u32::MAX must not overflow `2 * ghost`.
        if ghost == 0 || 2 * ghost as u64 + 4 > brick as u64 {
            return Err(FormatError::malformed(
                "ghost",
                format!("1..={} for brick size {brick}", (brick - 4) / 2),
                ghost,
            ));
        }
        let core = (brick - 2 * ghost) as u64;
        let leaf_bricks = dims.map(|d| ceil_div(d, core));
        let axis_log2 = leaf_bricks.map(ceil_log2);
        let depth = *axis_log2.iter().max().expect("3 axes");
        let nlev = depth as usize + 1;
        if nlev > MAX_LEVELS {
            return Err(FormatError::limit("levels", MAX_LEVELS as u64, nlev as u64));
        }
        let mut levels = Vec::with_capacity(nlev);
        let mut total: u64 = 0;
        for l in 0..nlev as u32 {
            let scale_log2 = axis_log2.map(|a| l.min(a));
            let ldims = [0, 1, 2].map(|a| ceil_div(dims[a], 1u64 << scale_log2[a]));
            let bricks = ldims.map(|d| ceil_div(d, core));
            // Checked: 2^23 bricks along each of three axes is 2^69 bricks, past u64.
            let count = bricks.iter().try_fold(1u64, |acc, &b| acc.checked_mul(b));
            total = total.saturating_add(count.unwrap_or(u64::MAX));
            levels.push(Level {
                scale_log2,
                dims: ldims,
                bricks,
                first_node: 0,
            });
        }
        let max_nodes = max_nodes.min(MAX_NODES);
        if total > max_nodes {
            return Err(FormatError::limit("nodes", max_nodes, total));
        }
        // Breadth-first from the root; each node's children are appended in octant order.
        let mut nodes: Vec<Node> = Vec::with_capacity(total as usize);
        let mut level_index: Vec<Vec<u32>> = levels
            .iter()
            .map(|lv| vec![u32::MAX; lv.brick_count() as usize])
            .collect();
        nodes.push(Node {
            coord: [0; 3],
            first_child: 0,
            level: depth as u8,
            child_mask: 0,
        });
        level_index[depth as usize][0] = 0;
        levels[depth as usize].first_node = 0;
        let mut i = 0;
        while i < nodes.len() {
            let n = nodes[i];
            if n.level > 0 {
                let cl = n.level as usize - 1;
                if i == 0 || nodes[i - 1].level != n.level {
                    // first node of its level: its children start the next level
                    levels[cl].first_node = nodes.len() as u32;
                }
                let first = nodes.len() as u32;
                let mut mask = 0u8;
                let child = &levels[cl];
                let parent_scale = levels[n.level as usize].scale_log2;
                for oz in 0..2u32 {
                    for oy in 0..2u32 {
                        for ox in 0..2u32 {
                            let o = [ox, oy, oz];
                            let mut cc = [0u32; 3];
                            let mut ok = true;
                            for a in 0..3 {
                                let active = child.scale_log2[a] < parent_scale[a];
                                if !active && o[a] == 1 {
                                    ok = false;
                                    break;
                                }
                                let c = if active {
                                    2 * n.coord[a] + o[a]
                                } else {
                                    n.coord[a]
                                };
                                if c as u64 >= child.bricks[a] {
                                    ok = false;
                                    break;
                                }
                                cc[a] = c;
                            }
                            if ok {
                                mask |= 1 << (ox + 2 * oy + 4 * oz);
                                let idx = nodes.len() as u32;
                                let r = raster(child.bricks, cc);
                                level_index[cl][r] = idx;
                                nodes.push(Node {
                                    coord: cc,
                                    first_child: 0,
                                    level: cl as u8,
                                    child_mask: 0,
                                });
                            }
                        }
                    }
                }
                nodes[i].first_child = first;
                nodes[i].child_mask = mask;
            }
            i += 1;
        }
        debug_assert_eq!(nodes.len() as u64, total);
        Ok(Geometry {
            dims,
            brick,
            ghost,
            axis_log2,
            levels,
            nodes,
            level_index,
        })
    }

    /// Core edge `B − 2G`: the voxels a brick owns along each axis.
    pub fn core(&self) -> u32 {
        self.brick - 2 * self.ghost
    }

    /// Tree depth (number of levels − 1).
    pub fn depth(&self) -> u32 {
        self.levels.len() as u32 - 1
    }

    /// Voxels in one stored brick (`B³`).
    pub fn brick_voxels(&self) -> usize {
        (self.brick as usize).pow(3)
    }

    /// Number of leaves (level-0 bricks).
    pub fn leaf_count(&self) -> u64 {
        self.levels[0].brick_count()
    }

    /// Number of inner nodes.
    pub fn inner_count(&self) -> u64 {
        self.nodes.len() as u64 - self.leaf_count()
    }

    /// Node index of brick `coord` of level `level`, if it exists.
    pub fn node_index(&self, level: usize, coord: [u64; 3]) -> Option<u32> {
        let lv = self.levels.get(level)?;
        if (0..3).any(|a| coord[a] >= lv.bricks[a]) {
            return None;
        }
        let c = coord.map(|c| c as u32);
        Some(self.level_index[level][raster(lv.bricks, c)])
    }

    /// Children of node `i` (empty for leaves).
    ///
    /// # Panics
    /// If `i` is not a node index (`i >= nodes.len()`).
    pub fn children(&self, i: u32) -> std::ops::Range<u32> {
        let n = &self.nodes[i as usize];
        n.first_child..n.first_child + n.child_count()
    }

    /// Voxel range (in its own level's voxels) covered by the core of node `i`,
    /// clipped to the level's extent: `[lo, hi)` per axis.
    ///
    /// # Panics
    /// If `i` is not a node index.
    pub fn node_core_range(&self, i: u32) -> [std::ops::Range<u64>; 3] {
        let n = &self.nodes[i as usize];
        let lv = &self.levels[n.level as usize];
        let c = self.core() as u64;
        [0, 1, 2].map(|a| {
            let lo = n.coord[a] as u64 * c;
            lo..((lo + c).min(lv.dims[a]))
        })
    }

    /// The part of the volume (level-0 voxels, `[lo, hi)` per axis) that node `i` stands for.
    ///
    /// # Panics
    /// If `i` is not a node index.
    pub fn node_fine_range(&self, i: u32) -> [std::ops::Range<u64>; 3] {
        let n = &self.nodes[i as usize];
        let lv = &self.levels[n.level as usize];
        let r = self.node_core_range(i);
        [0, 1, 2].map(|a| {
            let s = lv.scale_log2[a];
            (r[a].start << s)..((r[a].end << s).min(self.dims[a]))
        })
    }

    /// Total voxel count of the volume (64-bit: 2560³ is 1.7·10¹⁰).
    pub fn voxel_count(&self) -> u64 {
        self.dims.iter().product()
    }
}

fn raster(bricks: [u64; 3], c: [u32; 3]) -> usize {
    ((c[2] as u64 * bricks[1] + c[1] as u64) * bricks[0] + c[0] as u64) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_tree(g: &Geometry) {
        // children contiguous, levels decreasing by one, every node reachable exactly once
        let mut seen = vec![0u32; g.nodes.len()];
        seen[0] += 1;
        for (i, n) in g.nodes.iter().enumerate() {
            for c in g.children(i as u32) {
                seen[c as usize] += 1;
                assert_eq!(g.nodes[c as usize].level + 1, n.level);
                assert!(c as usize > i, "breadth-first order");
            }
            if n.level == 0 {
                assert!(n.is_leaf());
            } else {
                assert!(matches!(n.child_count(), 1 | 2 | 4 | 8), "{n:?}");
            }
        }
        assert!(seen.iter().all(|&s| s == 1));
        // levels are contiguous runs in the table
        for (l, lv) in g.levels.iter().enumerate() {
            let first = lv.first_node as usize;
            for k in 0..lv.brick_count() as usize {
                assert_eq!(g.nodes[first + k].level as usize, l);
            }
        }
    }

    /// Every voxel of every level lies in exactly one brick core.
    fn check_cover(g: &Geometry) {
        for (l, lv) in g.levels.iter().enumerate() {
            let mut cover = vec![0u8; lv.voxel_count() as usize];
            for i in lv.first_node..lv.first_node + lv.brick_count() as u32 {
                assert_eq!(g.nodes[i as usize].level as usize, l);
                let r = g.node_core_range(i);
                for z in r[2].clone() {
                    for y in r[1].clone() {
                        for x in r[0].clone() {
                            cover[((z * lv.dims[1] + y) * lv.dims[0] + x) as usize] += 1;
                        }
                    }
                }
            }
            assert!(cover.iter().all(|&c| c == 1), "level {l}");
        }
    }

    #[test]
    fn ocean_shape_counts() {
        let g = Geometry::new([3602, 2394, 80], 64, 2).unwrap();
        assert_eq!(g.core(), 60);
        assert_eq!(g.levels[0].bricks, [61, 40, 2]);
        assert_eq!(g.leaf_count(), 4880);
        assert_eq!(g.inner_count(), 837);
        assert_eq!(g.depth(), 6);
        // z is averaged once, then kept
        assert_eq!(g.levels[1].scale_log2, [1, 1, 1]);
        assert_eq!(g.levels[6].scale_log2, [6, 6, 1]);
        check_tree(&g);
    }

    #[test]
    fn single_voxel() {
        let g = Geometry::new([1, 1, 1], 64, 2).unwrap();
        assert_eq!(g.nodes.len(), 1);
        assert_eq!(g.depth(), 0);
        assert!(g.nodes[0].is_leaf());
        check_tree(&g);
        check_cover(&g);
    }

    #[test]
    fn prime_extents_cover() {
        for dims in [[251, 241, 239], [1, 1, 97], [61, 1, 7], [2, 2, 2]] {
            for b in [16, 32, 64] {
                let g = Geometry::new(dims, b, 2).unwrap();
                check_tree(&g);
                check_cover(&g);
            }
        }
    }

    #[test]
    fn big_cube_counts() {
        let g = Geometry::new([2560, 2560, 2560], 64, 2).unwrap();
        assert_eq!(g.levels[0].bricks, [43, 43, 43]);
        assert_eq!(g.leaf_count(), 79507);
        assert_eq!(g.depth(), 6);
        assert_eq!(g.voxel_count(), 16_777_216_000);
        check_tree(&g);
        // every inner node of a full level splits along all three axes except at the ragged edge
        let root = g.nodes[0];
        assert_eq!(root.child_count(), 8);
    }

    #[test]
    fn rejects_bad_geometry() {
        assert!(Geometry::new([0, 1, 1], 64, 2).is_err());
        assert!(Geometry::new([1, 1, 1], 7, 2).is_err());
        assert!(Geometry::new([1, 1, 1], 8, 3).is_err());
        assert!(Geometry::new([1 << 33, 1, 1], 64, 2).is_err());
        assert!(Geometry::new([1 << 32, 1 << 32, 1 << 20], 16, 2).is_err());
    }

    /// Found in review: both of these overflowed (a panic in debug builds) before the checks.
    #[test]
    fn hostile_values_do_not_overflow() {
        // 2^23 leaf bricks per axis: 24 levels, within MAX_LEVELS, but 2^69 bricks.
        let d = (1u64 << 23) * 4;
        assert!(matches!(
            Geometry::new([d, d, d], 8, 2),
            Err(FormatError::Limit { .. })
        ));
        assert!(Geometry::new([1, 1, 1], 64, u32::MAX).is_err());
        assert!(Geometry::new([1, 1, 1], 64, 1 << 31).is_err());
    }

    #[test]
    fn node_lookup_matches_coords() {
        let g = Geometry::new([200, 130, 70], 32, 2).unwrap();
        for (i, n) in g.nodes.iter().enumerate() {
            let c = n.coord.map(|c| c as u64);
            assert_eq!(g.node_index(n.level as usize, c), Some(i as u32));
        }
    }
}
