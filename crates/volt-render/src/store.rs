//! The CPU brick cache: decoded bricks as `f32`, one per cache block (DESIGN.md §4).
//!
//! The CPU backend's counterpart of the device's 3D brick texture. Block `i` of the store is
//! the block at [`crate::pagetable::block_coords`]`(grid, i)` of the same grid, so a
//! [`crate::pagetable::BlockPool`] of that grid hands out indices for both backends alike.
//! Each loaded block holds the `B³` stored voxels of one brick, ghosts included, x fastest,
//! converted to `f32` (NaN = missing). Integer stored types become their values as `f32`
//! (`200u8` is `200.0`, not normalised), then the file's quantisation, if it declares one
//! (`value = stored · scale + offset`), so that values are in the units of the transfer
//! function. A quantised file's missing code (`quantization.missing_code`, format 1.1)
//! becomes NaN, so that the ray caster treats it exactly as a missing float voxel.
//!
//! [`BrickStore::stage`] decodes many bricks at once with rayon: the CPU's pre-paging, done
//! before the frame so that rendering never waits on I/O or decompression.
//!
//! With each brick the store keeps the value range of every macro cell of [`CELL`]³ stored
//! voxels ([`CellRange`]), so that the ray caster can step over the parts of a brick that the
//! transfer function makes transparent without changing a single sample that matters.

use std::path::Path;

use rayon::prelude::*;
use volt_format::page_table::MAX_BLOCKS;
use volt_format::{
    BrickEntry, BrickKind, BrickStats, Codec, DType, FormatError, Geometry, Metadata,
    MissingPolicy, Provenance, VoltIndex, VoltWriter,
};

use crate::pagetable::{self, BlockPool, NodeState, PageTableError};

/// Errors of the brick store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// Reading or decoding a brick failed.
    #[error("brick {node}: {source}")]
    Format {
        /// The node whose brick failed.
        node: u32,
        /// What the format layer said.
        #[source]
        source: FormatError,
    },
    /// A block index past the store's capacity, or a block named twice in one stage.
    #[error("{0}")]
    Misuse(String),
    /// The file's bricks are not the size the store was made for.
    #[error("the file's bricks are {found}³ voxels, the store holds {expected}³")]
    BrickSize {
        /// The store's brick edge.
        expected: u32,
        /// The file's brick edge.
        found: u32,
    },
    /// The block pool ran out while loading a cut.
    #[error("no free cache block for node {node} ({capacity} blocks)")]
    PoolFull {
        /// The node that found no block.
        node: u32,
        /// The pool's capacity.
        capacity: u32,
    },
    /// The page table could not be built.
    #[error(transparent)]
    PageTable(#[from] PageTableError),
}

/// Counts of one [`BrickStore::stage`] call.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StageReport {
    /// Bricks decoded.
    pub bricks: u64,
    /// Stored (file) bytes read, i.e. payload bytes; bricks that store nothing read none.
    pub stored_bytes: u64,
    /// Bytes of `f32` voxels written into the store.
    pub decoded_bytes: u64,
}

/// Edge, in stored voxels, of the macro cells whose value ranges [`BrickStore`] keeps.
pub const CELL: u32 = 8;

/// Value range that trilinear samples inside one macro cell can read: cell `m` (per axis)
/// holds the sample coordinates `u ∈ [m·CELL, (m+1)·CELL)` (stored voxel `j` centred at `j`),
/// and its range covers stored voxels `m·CELL − 1 ..= (m+1)·CELL + 1`, one more on each side
/// than interpolation needs, so that a position rounded across the cell face is covered too.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellRange {
    /// Smallest valid value (`+∞` when none).
    pub min: f32,
    /// Largest valid value (`−∞` when none).
    pub max: f32,
    /// Whether a voxel of the range is missing (NaN).
    pub missing: bool,
}

impl CellRange {
    const EMPTY: CellRange = CellRange {
        min: f32::INFINITY,
        max: f32::NEG_INFINITY,
        missing: false,
    };

    #[inline]
    fn add(&mut self, v: f32) {
        if v.is_nan() {
            self.missing = true;
        } else {
            self.min = self.min.min(v);
            self.max = self.max.max(v);
        }
    }

    #[inline]
    fn merge(&mut self, o: &CellRange) {
        self.min = self.min.min(o.min);
        self.max = self.max.max(o.max);
        self.missing |= o.missing;
    }
}

/// One cache block's contents.
#[derive(Clone, Debug, Default)]
struct Block {
    /// `B³` voxels; empty for a block never loaded. Kept when a block is evicted or
    /// reloaded, so a steady-state pager does not allocate.
    voxels: Vec<f32>,
    /// Macro-cell ranges, x fastest.
    cells: Vec<CellRange>,
}

/// Decoded bricks, one per cache block (see the module documentation).
#[derive(Clone, Debug)]
pub struct BrickStore {
    brick: u32,
    grid: [u32; 3],
    blocks: Vec<Block>,
    /// Node whose brick each block holds.
    resident: Vec<Option<u32>>,
}

impl BrickStore {
    /// An empty store of `grid` blocks of `brick³` voxels. Memory is allocated per block on
    /// first load, so a large nominal capacity costs nothing until used.
    pub fn new(brick: u32, grid: [u32; 3]) -> Result<BrickStore, StoreError> {
        if (0..3).any(|a| grid[a] == 0 || grid[a] > MAX_BLOCKS[a]) {
            return Err(PageTableError::Grid {
                grid,
                max: MAX_BLOCKS,
            }
            .into());
        }
        let n = (grid[0] * grid[1] * grid[2]) as usize;
        Ok(BrickStore {
            brick,
            grid,
            blocks: vec![Block::default(); n],
            resident: vec![None; n],
        })
    }

    /// A store matching `pool`'s grid for the bricks of `index`.
    pub fn for_pool(index: &VoltIndex, pool: &BlockPool) -> BrickStore {
        BrickStore::new(index.geometry.brick, pool.grid()).expect("a pool's grid is valid")
    }

    /// Brick edge `B` (stored voxels, ghosts included).
    pub fn brick(&self) -> u32 {
        self.brick
    }

    /// Blocks along x, y, z.
    pub fn grid(&self) -> [u32; 3] {
        self.grid
    }

    /// Number of blocks.
    pub fn capacity(&self) -> u32 {
        self.blocks.len() as u32
    }

    /// Index of the block at grid coordinates `c` (as a data leaf of the page table names it).
    pub fn block_index(&self, c: [u32; 3]) -> u32 {
        pagetable::block_index(self.grid, c)
    }

    /// The node whose brick block `block` holds, if any.
    pub fn node_in(&self, block: u32) -> Option<u32> {
        self.resident.get(block as usize).copied().flatten()
    }

    /// The `B³` voxels of block `block`, if it holds a brick.
    pub fn block(&self, block: u32) -> Option<&[f32]> {
        let b = block as usize;
        match self.resident.get(b) {
            Some(Some(_)) => Some(&self.blocks[b].voxels),
            _ => None,
        }
    }

    /// Macro cells per axis of a block: `ceil(B / CELL)`.
    pub fn cells_per_axis(&self) -> u32 {
        self.brick.div_ceil(CELL)
    }

    /// The macro-cell ranges of block `block` (x fastest, [`BrickStore::cells_per_axis`]
    /// along each axis), if it holds a brick.
    pub fn cell_ranges(&self, block: u32) -> Option<&[CellRange]> {
        let b = block as usize;
        match self.resident.get(b) {
            Some(Some(_)) => Some(&self.blocks[b].cells),
            _ => None,
        }
    }

    /// The voxels of the block at grid coordinates `c`, if it is on the grid and holds a brick.
    pub fn block_at(&self, c: [u32; 3]) -> Option<&[f32]> {
        if (0..3).any(|a| c[a] >= self.grid[a]) {
            return None;
        }
        self.block(self.block_index(c))
    }

    /// Forgets what block `block` holds (its memory is kept for the next load).
    pub fn evict(&mut self, block: u32) {
        if let Some(r) = self.resident.get_mut(block as usize) {
            *r = None;
        }
    }

    fn check(&self, index: &VoltIndex) -> Result<(), StoreError> {
        if index.geometry.brick != self.brick {
            return Err(StoreError::BrickSize {
                expected: self.brick,
                found: index.geometry.brick,
            });
        }
        Ok(())
    }

    fn check_block(&self, block: u32) -> Result<(), StoreError> {
        if block >= self.capacity() {
            return Err(StoreError::Misuse(format!(
                "block {block} is past the store's {} blocks",
                self.capacity()
            )));
        }
        Ok(())
    }

    /// Decodes brick `node` of the file (`index` parsed from `bytes`) into block `block`.
    pub fn load(
        &mut self,
        index: &VoltIndex,
        bytes: &[u8],
        block: u32,
        node: u32,
    ) -> Result<(), StoreError> {
        self.check(index)?;
        self.check_block(block)?;
        let mut scratch = Vec::new();
        let b = block as usize;
        // Mark the block empty first: a failed decode must not leave a half-written brick
        // looking resident.
        self.resident[b] = None;
        decode_into(index, bytes, node, &mut scratch, &mut self.blocks[b])?;
        self.resident[b] = Some(node);
        Ok(())
    }

    /// Checks `loads` of a stage (file, blocks, nodes, no block twice); returns the node wanted
    /// per block.
    fn check_loads(
        &self,
        index: &VoltIndex,
        loads: &[(u32, u32)],
    ) -> Result<Vec<Option<u32>>, StoreError> {
        self.check(index)?;
        let mut want: Vec<Option<u32>> = vec![None; self.blocks.len()];
        for &(block, node) in loads {
            self.check_block(block)?;
            if want[block as usize].replace(node).is_some() {
                return Err(StoreError::Misuse(format!(
                    "block {block} named twice in one stage"
                )));
            }
            if node as usize >= index.bricks.len() {
                return Err(StoreError::Misuse(format!(
                    "node {node} does not exist ({} nodes)",
                    index.bricks.len()
                )));
            }
        }
        Ok(want)
    }

    /// Decodes many bricks in parallel: `loads` lists `(block, node)` pairs, each block at most
    /// once. On error, the blocks named in `loads` that did not decode hold nothing; the others
    /// are loaded.
    pub fn stage(
        &mut self,
        index: &VoltIndex,
        bytes: &[u8],
        loads: &[(u32, u32)],
    ) -> Result<StageReport, StoreError> {
        let want = self.check_loads(index, loads)?;
        let results: Vec<Result<(), StoreError>> = self
            .blocks
            .par_iter_mut()
            .zip(self.resident.par_iter_mut())
            .zip(want.par_iter())
            .filter_map(|((data, res), w)| w.map(|node| (data, res, node)))
            .map_init(Vec::new, |scratch, (data, res, node)| {
                *res = None;
                decode_into(index, bytes, node, scratch, data)?;
                *res = Some(node);
                Ok(())
            })
            .collect();
        results.into_iter().collect::<Result<(), _>>()?;
        let mut report = StageReport::default();
        for &(_, node) in loads {
            report.bricks += 1;
            report.stored_bytes += index.bricks[node as usize].stored_len as u64;
            report.decoded_bytes += (index.geometry.brick_voxels() * 4) as u64;
        }
        Ok(report)
    }
}

/// One brick decoded away from the store (by a prefetching thread), ready to be moved into a
/// block by [`BrickStore::stage_ready`] without decoding it again.
#[derive(Clone, Debug)]
pub struct Decoded {
    node: u32,
    block: Block,
}

impl Decoded {
    /// Decodes brick `node` of the file (`index` parsed from `bytes`) exactly as
    /// [`BrickStore::stage`] would, so that a block filled from it is the same bytes.
    pub fn new(index: &VoltIndex, bytes: &[u8], node: u32) -> Result<Decoded, StoreError> {
        if node as usize >= index.bricks.len() {
            return Err(StoreError::Misuse(format!(
                "node {node} does not exist ({} nodes)",
                index.bricks.len()
            )));
        }
        let mut block = Block::default();
        decode_into(index, bytes, node, &mut Vec::new(), &mut block)?;
        Ok(Decoded { node, block })
    }

    /// The brick's node.
    pub fn node(&self) -> u32 {
        self.node
    }

    /// Its `B³` decoded voxels (x fastest, NaN = missing): what the CUDA pager copies into its
    /// staging buffers.
    pub fn voxels(&self) -> &[f32] {
        &self.block.voxels
    }
}

impl BrickStore {
    /// [`BrickStore::stage`], taking the bricks found in `ready` (by node; taken out of it)
    /// instead of decoding them. Returns the report of the whole step and how many bricks came
    /// from `ready`.
    pub fn stage_ready(
        &mut self,
        index: &VoltIndex,
        bytes: &[u8],
        loads: &[(u32, u32)],
        ready: &mut std::collections::HashMap<u32, Decoded>,
    ) -> Result<(StageReport, u64), StoreError> {
        // All of `loads` is checked before any block changes, as `stage` does.
        self.check_loads(index, loads)?;
        let b = index.geometry.brick as usize;
        let mut rest = Vec::with_capacity(loads.len());
        let mut from_ready = StageReport::default();
        for &(block, node) in loads {
            match ready.remove(&node) {
                // A brick decoded for another brick size cannot be this file's.
                Some(d) if d.block.voxels.len() == b * b * b => {
                    self.blocks[block as usize] = d.block;
                    self.resident[block as usize] = Some(node);
                    from_ready.bricks += 1;
                    from_ready.stored_bytes += index.bricks[node as usize].stored_len as u64;
                    from_ready.decoded_bytes += (index.geometry.brick_voxels() * 4) as u64;
                }
                _ => rest.push((block, node)),
            }
        }
        let mut report = self.stage(index, bytes, &rest)?;
        let taken = from_ready.bricks;
        report.bricks += from_ready.bricks;
        report.stored_bytes += from_ready.stored_bytes;
        report.decoded_bytes += from_ready.decoded_bytes;
        Ok((report, taken))
    }
}

/// Decodes brick `node` into `block` as `f32` and computes its macro-cell ranges.
fn decode_into(
    index: &VoltIndex,
    bytes: &[u8],
    node: u32,
    scratch: &mut Vec<u8>,
    block: &mut Block,
) -> Result<(), StoreError> {
    let b = index.geometry.brick as usize;
    let nc = b.div_ceil(CELL as usize);
    let uniform = decode_voxels(index, bytes, node, scratch, &mut block.voxels)?;
    match uniform {
        Some(v) => {
            let mut c = CellRange::EMPTY;
            c.add(v);
            block.cells.clear();
            block.cells.resize(nc * nc * nc, c);
        }
        None => cell_ranges(&block.voxels, b, &mut block.cells),
    }
    Ok(())
}

/// Decodes brick `node` into `out` as `f32`; returns the value of a brick that stores none
/// (empty: NaN, constant: its value), whose voxels all hold it.
fn decode_voxels(
    index: &VoltIndex,
    bytes: &[u8],
    node: u32,
    scratch: &mut Vec<u8>,
    out: &mut Vec<f32>,
) -> Result<Option<f32>, StoreError> {
    out.resize(index.geometry.brick_voxels(), 0.0);
    decode_voxels_into(index, bytes, node, scratch, out)
}

/// [`decode_voxels`] into a slice of exactly one brick (`B³` values, x fastest): what both
/// the CPU store and the CUDA pager's staging buffers hold. Empty bricks are NaN, constant
/// bricks their value, integers their value (then the file's quantisation, if any); NaN and
/// the file's `quantization.missing_code` mark missing voxels. `scratch` holds the decoded
/// bytes between calls (one brick at most).
pub(crate) fn decode_voxels_into(
    index: &VoltIndex,
    bytes: &[u8],
    node: u32,
    scratch: &mut Vec<u8>,
    out: &mut [f32],
) -> Result<Option<f32>, StoreError> {
    let n = index.geometry.brick_voxels();
    if out.len() != n {
        return Err(StoreError::Misuse(format!(
            "brick buffer of {} voxels for {n}-voxel bricks",
            out.len()
        )));
    }
    let entry = index
        .entry(node)
        .map_err(|source| StoreError::Format { node, source })?;
    let q = index
        .meta
        .quantization
        .as_ref()
        .map(|q| (q.scale, q.offset));
    // Bricks that store nothing need no byte conversion (and no scratch buffer).
    match entry.kind {
        BrickKind::Empty => {
            out.fill(f32::NAN);
            return Ok(Some(f32::NAN));
        }
        BrickKind::Constant => {
            let v = dequantize(entry.stats.min, q);
            out.fill(v);
            return Ok(Some(v));
        }
        BrickKind::Data => {}
    }
    index
        .decode_brick(bytes, node, scratch)
        .map_err(|source| StoreError::Format { node, source })?;
    let dt = index.meta.stored_dtype;
    let s = scratch.as_slice();
    // The missing code of a quantised file with missing voxels (format 1.1) is missing, as
    // NaN is in a float file: never dequantised.
    let code = index.meta.missing_code().map(|c| c as f64);
    macro_rules! convert {
        ($t:ty, $w:expr) => {{
            let voxels = out.iter_mut().zip(s.chunks_exact($w));
            let value = |c: &[u8]| <$t>::from_le_bytes(c.try_into().expect("chunk width"));
            match code {
                None => {
                    for (o, c) in voxels {
                        let v = value(c);
                        *o = match q {
                            None => v as f32,
                            Some(q) => dequantize(v as f64, Some(q)),
                        };
                    }
                }
                Some(code) => {
                    for (o, c) in voxels {
                        let v = value(c) as f64;
                        *o = if v == code {
                            f32::NAN
                        } else {
                            dequantize(v, q)
                        };
                    }
                }
            }
        }};
    }
    match dt {
        DType::U8 => convert!(u8, 1),
        DType::U16 => convert!(u16, 2),
        DType::I16 => convert!(i16, 2),
        DType::U32 => convert!(u32, 4),
        DType::F32 => convert!(f32, 4),
        DType::F64 => convert!(f64, 8),
    }
    Ok(None)
}

/// The [`CellRange`] of every macro cell of a `b³` brick, separably: ranges of x runs per
/// row, merged over y runs, then over z runs (each voxel read once, not once per cell).
fn cell_ranges(v: &[f32], b: usize, out: &mut Vec<CellRange>) {
    let s = CELL as usize;
    let n = b.div_ceil(s);
    // Stored voxels a cell's samples can read, with one voxel of margin on each side.
    let span = |m: usize| (m * s).saturating_sub(1)..=((m + 1) * s + 1).min(b - 1);
    let mut rows = vec![CellRange::EMPTY; b * b * n];
    for (row, r) in v.chunks_exact(b).enumerate() {
        for mx in 0..n {
            let c = &mut rows[row * n + mx];
            for &x in &r[span(mx)] {
                c.add(x);
            }
        }
    }
    let mut planes = vec![CellRange::EMPTY; b * n * n];
    for z in 0..b {
        for my in 0..n {
            for y in span(my) {
                for mx in 0..n {
                    let src = rows[(z * b + y) * n + mx];
                    planes[(z * n + my) * n + mx].merge(&src);
                }
            }
        }
    }
    out.clear();
    out.resize(n * n * n, CellRange::EMPTY);
    for mz in 0..n {
        for z in span(mz) {
            for k in 0..n * n {
                let src = planes[z * n * n + k];
                out[mz * n * n + k].merge(&src);
            }
        }
    }
}

fn dequantize(v: f64, q: Option<(f64, f64)>) -> f32 {
    match q {
        None => v as f32,
        Some((scale, offset)) => (v * scale + offset) as f32,
    }
}

/// Loads every brick of `level` into `store` (blocks from `pool`) and returns the page table
/// whose cut is that level: the uniform cut a reference render wants (`level` 0), or a coarse
/// preview. Bricks for which `is_empty` holds become empty leaves and are not loaded; pass
/// `|e| e.kind == BrickKind::Empty` to skip only bricks without a valid voxel, or also test
/// the statistics against the transfer function to cull transparent bricks. `level` past the
/// root puts the root on the cut.
pub fn load_level(
    store: &mut BrickStore,
    pool: &mut BlockPool,
    index: &VoltIndex,
    bytes: &[u8],
    level: usize,
    is_empty: impl Fn(&BrickEntry) -> bool,
) -> Result<(Vec<u32>, StageReport), StoreError> {
    let geo = &index.geometry;
    let mut loads = Vec::new();
    let mut full = None;
    let pt = pagetable::build(geo, |node| {
        pagetable::uniform_state(geo, level, node, |n| {
            if is_empty(&index.bricks[n as usize]) {
                return None;
            }
            match pool.alloc() {
                Some(b) => {
                    loads.push((b, n));
                    Some(pool.coords(b))
                }
                None => {
                    full.get_or_insert(n);
                    None
                }
            }
        })
    })?;
    if let Some(node) = full {
        for &(b, _) in &loads {
            pool.free(b);
        }
        return Err(StoreError::PoolFull {
            node,
            capacity: pool.capacity(),
        });
    }
    let report = store.stage(index, bytes, &loads)?;
    Ok((pt, report))
}

/// The [`NodeState`] every node has in [`load_level`]'s cut, for callers that build their own.
pub fn level_state(geo: &Geometry, level: usize, node: u32) -> NodeState {
    pagetable::uniform_state(geo, level, node, |_| Some([0, 0, 0]))
}

/// Writes a `.volt` file of extent `dims` and brick edge `brick` (ghost 2) whose voxel `idx`
/// of level `level` (level voxel indices) holds `f(level, idx)`, converted to `stored` (`as`
/// conversion: integers saturate, NaN becomes 0). Every node's brick is filled from `f`,
/// ghosts included and clamped at the level's extent, so `f` must itself be consistent
/// across levels (the mean of its children) for the file to be a faithful multiresolution
/// volume; constant and linear functions evaluated at the voxel centre are. Bricks with no
/// valid voxel are stored as empty, constant ones as constant, others raw (uncompressed).
/// Statistics carry zero approximation error. For tests, examples and benchmarks.
pub fn write_analytic_volume(
    path: &Path,
    dims: [u64; 3],
    brick: u32,
    stored: DType,
    f: impl Fn(usize, [u64; 3]) -> f64 + Sync,
) -> Result<(), FormatError> {
    write_analytic(path, dims, brick, stored, f, false)
}

/// [`write_analytic_volume`], but with every brick above level 0 declaring its value range
/// (`max − min`) as its approximation error, a crude upper bound that makes split-and-collapse
/// refine towards level 0 where the view asks for it, so that a camera path keeps changing
/// the cut (paging and prefetch tests).
pub fn write_analytic_volume_refinable(
    path: &Path,
    dims: [u64; 3],
    brick: u32,
    stored: DType,
    f: impl Fn(usize, [u64; 3]) -> f64 + Sync,
) -> Result<(), FormatError> {
    write_analytic(path, dims, brick, stored, f, true)
}

fn write_analytic(
    path: &Path,
    dims: [u64; 3],
    brick: u32,
    stored: DType,
    f: impl Fn(usize, [u64; 3]) -> f64 + Sync,
    range_errors: bool,
) -> Result<(), FormatError> {
    let geo = Geometry::new(dims, brick, 2)?;
    let writer = VoltWriter::create(path, geo.clone(), stored, true)?;
    let b = brick as usize;
    let (g, c) = (geo.ghost as i64, geo.core() as i64);
    let size = stored.size();
    // Per level-0 node: (valid voxels, min, max) over its core, for the metadata.
    let level0: Vec<(u64, f64, f64)> = (0..geo.nodes.len() as u32)
        .into_par_iter()
        .map(|i| -> Result<(u64, f64, f64), FormatError> {
            let node = geo.nodes[i as usize];
            let lv = &geo.levels[node.level as usize];
            let mut raw = vec![0u8; b * b * b * size];
            let mut vals = vec![0f64; b * b * b];
            let idx = |a: usize, j: usize| -> u64 {
                let v = node.coord[a] as i64 * c - g + j as i64;
                v.clamp(0, lv.dims[a] as i64 - 1) as u64
            };
            for z in 0..b {
                for y in 0..b {
                    for x in 0..b {
                        let v = f(node.level as usize, [idx(0, x), idx(1, y), idx(2, z)]);
                        let k = x + b * (y + b * z);
                        let v = store_value(stored, v, &mut raw[k * size..(k + 1) * size]);
                        vals[k] = v;
                    }
                }
            }
            let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
            for &v in vals.iter().filter(|v| !v.is_nan()) {
                min = min.min(v);
                max = max.max(v);
            }
            let (mut sum, mut valid, mut core_n) = (0f64, 0u64, 0u64);
            let (mut cmin, mut cmax) = (f64::INFINITY, f64::NEG_INFINITY);
            let r = geo.node_core_range(i);
            let j = |a: usize, v: u64| (v as i64 - node.coord[a] as i64 * c + g) as usize;
            for z in r[2].clone() {
                for y in r[1].clone() {
                    for x in r[0].clone() {
                        let v = vals[j(0, x) + b * (j(1, y) + b * j(2, z))];
                        core_n += 1;
                        if !v.is_nan() {
                            valid += 1;
                            sum += v;
                            cmin = cmin.min(v);
                            cmax = cmax.max(v);
                        }
                    }
                }
            }
            let any_valid = min <= max;
            let stats = BrickStats {
                min: if any_valid { min } else { f64::NAN },
                max: if any_valid { max } else { f64::NAN },
                mean: if valid > 0 {
                    sum / valid as f64
                } else {
                    f64::NAN
                },
                valid_fraction: valid as f32 / core_n.max(1) as f32,
                err_max: if range_errors && node.level > 0 && any_valid {
                    max - min
                } else {
                    0.0
                },
                err_rms: if range_errors && node.level > 0 && any_valid {
                    0.5 * (max - min)
                } else {
                    0.0
                },
            };
            let all_valid = vals.iter().all(|v| !v.is_nan());
            if !any_valid {
                writer.write_brick(i, BrickKind::Empty, Codec::None, stats, &[])?;
            } else if all_valid && min == max {
                let stats = BrickStats { mean: min, ..stats };
                writer.write_brick(i, BrickKind::Constant, Codec::None, stats, &[])?;
            } else {
                writer.write_brick(i, BrickKind::Data, Codec::None, stats, &raw)?;
            }
            Ok(if node.level == 0 {
                (valid, cmin, cmax)
            } else {
                (0, f64::INFINITY, f64::NEG_INFINITY)
            })
        })
        .collect::<Result<_, _>>()?;
    let valid_voxels = level0.iter().map(|v| v.0).sum();
    let lo = level0.iter().fold(f64::INFINITY, |m, v| m.min(v.1));
    let hi = level0.iter().fold(f64::NEG_INFINITY, |m, v| m.max(v.2));
    let meta = Metadata {
        dims,
        source_dtype: stored,
        stored_dtype: stored,
        spacing: [1.0; 3],
        origin: [0.0; 3],
        brick_size: brick,
        ghost: geo.ghost,
        levels: geo.levels.iter().map(|l| l.scale_log2).collect(),
        value_range: (lo <= hi).then_some([lo, hi]),
        valid_voxels,
        missing: MissingPolicy {
            nan: stored.is_float(),
            fill_values: Vec::new(),
        },
        quantization: None,
        provenance: Provenance {
            source_name: "analytic".into(),
            source_format: "synth".into(),
            source_size: 0,
            tool: format!("volt-render {}", env!("CARGO_PKG_VERSION")),
            options: serde_json::Value::Null,
        },
        axes: None,
    };
    writer.finish(&meta)?;
    Ok(())
}

/// Writes `v` as one voxel of `dt` into `out` and returns the value stored (as f64).
fn store_value(dt: DType, v: f64, out: &mut [u8]) -> f64 {
    match dt {
        DType::U8 => {
            let x = v as u8;
            out.copy_from_slice(&[x]);
            x as f64
        }
        DType::U16 => {
            let x = v as u16;
            out.copy_from_slice(&x.to_le_bytes());
            x as f64
        }
        DType::I16 => {
            let x = v as i16;
            out.copy_from_slice(&x.to_le_bytes());
            x as f64
        }
        DType::U32 => {
            let x = v as u32;
            out.copy_from_slice(&x.to_le_bytes());
            x as f64
        }
        DType::F32 => {
            let x = v as f32;
            out.copy_from_slice(&x.to_le_bytes());
            x as f64
        }
        DType::F64 => {
            out.copy_from_slice(&v.to_le_bytes());
            v
        }
    }
}

/// Test helper: writes `dst`, the float file `src` quantised into codes of `dt` (`u8` or
/// `u16`) as `volt-brick ingest --quantize` stores them (format 1.1): `value = code · scale +
/// offset`, missing voxels (NaN) as the top code, which the metadata declares as
/// `quantization.missing_code`; empty bricks stay empty. Returns the scale.
#[cfg(test)]
pub(crate) fn write_coded_copy(src: &Path, dst: &Path, dt: DType, lo: f64, hi: f64) -> f64 {
    let map = volt_format::MappedFile::open(src).unwrap();
    let index = VoltIndex::parse(map.bytes()).unwrap();
    let code = dt.limits().1;
    let scale = (hi - lo) / (code - 1.0);
    let to_code = |v: f64| ((v - lo) / scale).round().clamp(0.0, code - 1.0);
    let geo = index.geometry.clone();
    let w = VoltWriter::create(dst, geo.clone(), dt, true)
        .unwrap()
        .with_missing_code(code as i64)
        .unwrap();
    let sdt = index.meta.stored_dtype;
    let mut scratch = Vec::new();
    for node in 0..geo.nodes.len() as u32 {
        let e = index.bricks[node as usize];
        let s = e.stats;
        let coded = |v: f64| if v.is_nan() { f64::NAN } else { to_code(v) };
        let stats = BrickStats {
            min: coded(s.min),
            max: coded(s.max),
            mean: if s.mean.is_nan() {
                f64::NAN
            } else {
                (s.mean - lo) / scale
            },
            err_max: s.err_max / scale,
            err_rms: s.err_rms / scale,
            ..s
        };
        if e.kind != BrickKind::Data {
            w.write_brick(node, e.kind, Codec::None, stats, &[])
                .unwrap();
            continue;
        }
        index.decode_brick(map.bytes(), node, &mut scratch).unwrap();
        let mut raw = vec![0u8; geo.brick_voxels() * dt.size()];
        let (mut cmin, mut cmax) = (f64::INFINITY, f64::NEG_INFINITY);
        for i in 0..geo.brick_voxels() {
            let v = sdt.read_f64(&scratch, i);
            let c = if v.is_nan() { code } else { to_code(v) };
            if c != code {
                cmin = cmin.min(c);
                cmax = cmax.max(c);
            }
            store_value(dt, c, &mut raw[i * dt.size()..(i + 1) * dt.size()]);
        }
        let stats = BrickStats {
            min: cmin,
            max: cmax,
            ..stats
        };
        w.write_brick(node, BrickKind::Data, Codec::None, stats, &raw)
            .unwrap();
    }
    let mut meta = index.meta.clone();
    meta.stored_dtype = dt;
    meta.quantization = Some(volt_format::Quantization {
        scale,
        offset: lo,
        max_error: scale / 2.0,
        missing_code: Some(code as i64),
    });
    w.finish(&meta).unwrap();
    scale
}

#[cfg(test)]
mod tests {
    use super::*;
    use volt_format::MappedFile;

    fn open(path: &Path) -> (MappedFile, VoltIndex) {
        let map = MappedFile::open(path).unwrap();
        let index = VoltIndex::parse(map.bytes()).unwrap();
        (map, index)
    }

    /// Level voxel value of a test function: distinct per voxel, a few NaNs for float types.
    fn f(level: usize, i: [u64; 3]) -> f64 {
        if i == [3, 4, 5] && level == 0 {
            return f64::NAN;
        }
        ((i[0] * 7 + i[1] * 3 + i[2] * 11 + level as u64) % 250) as f64
    }

    #[test]
    fn decodes_every_dtype_to_values() {
        let dir = tempfile::tempdir().unwrap();
        let dims = [40, 23, 17];
        for dt in DType::ALL {
            let path = dir.path().join(format!("v-{dt}.volt"));
            write_analytic_volume(&path, dims, 16, dt, f).unwrap();
            let (map, index) = open(&path);
            let geo = &index.geometry;
            let mut store = BrickStore::new(16, [4, 1, 1]).unwrap();
            for node in [0u32, 5, geo.nodes.len() as u32 - 1] {
                store.load(&index, map.bytes(), 2, node).unwrap();
                assert_eq!(store.node_in(2), Some(node));
                let data = store.block(2).unwrap();
                let n = geo.nodes[node as usize];
                let lv = &geo.levels[n.level as usize];
                let idx = |a: usize, j: usize| {
                    (n.coord[a] as i64 * 12 - 2 + j as i64).clamp(0, lv.dims[a] as i64 - 1) as u64
                };
                for (k, &got) in data.iter().enumerate() {
                    let (x, y, z) = (k % 16, (k / 16) % 16, k / 256);
                    let want = f(n.level as usize, [idx(0, x), idx(1, y), idx(2, z)]);
                    let want = if want.is_nan() && !dt.is_float() {
                        0.0
                    } else {
                        want
                    };
                    assert!(
                        got == want as f32 || (got.is_nan() && want.is_nan()),
                        "{dt} node {node} voxel {k}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn empty_and_constant_bricks() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ec.volt");
        // x < 20: NaN (level-0 brick 0 has no valid voxel, ghosts included), else 3.
        write_analytic_volume(&path, [60, 12, 12], 16, DType::F32, |l, i| {
            if (i[0] << l) < 20 {
                f64::NAN
            } else {
                3.0
            }
        })
        .unwrap();
        let (map, index) = open(&path);
        let geo = &index.geometry;
        let n0 = geo.node_index(0, [0, 0, 0]).unwrap();
        let n4 = geo.node_index(0, [4, 0, 0]).unwrap();
        assert_eq!(index.bricks[n0 as usize].kind, BrickKind::Empty);
        assert_eq!(index.bricks[n4 as usize].kind, BrickKind::Constant);
        let mut store = BrickStore::new(16, [2, 1, 1]).unwrap();
        store.load(&index, map.bytes(), 0, n0).unwrap();
        store.load(&index, map.bytes(), 1, n4).unwrap();
        assert!(store.block(0).unwrap().iter().all(|v| v.is_nan()));
        assert!(store.block(1).unwrap().iter().all(|&v| v == 3.0));
        store.evict(0);
        assert!(store.block(0).is_none());
        assert!(store.block_at([1, 0, 0]).is_some());
        assert!(store.block_at([2, 0, 0]).is_none());
    }

    /// A quantised file's missing code decodes to NaN (missing), in data bricks and empty
    /// ones, and every other code to its value: the float file's voxels within scale / 2.
    #[test]
    fn missing_codes_decode_to_nan() {
        let dir = tempfile::tempdir().unwrap();
        let src = dir.path().join("f.volt");
        // x < 20: all missing (empty level-0 bricks), a scattered land mask, a ramp
        let fun = |l: usize, i: [u64; 3]| {
            if (i[0] << l) < 20 || (i[0] * 3 + i[1] * 5 + i[2]) % 11 == 0 {
                f64::NAN
            } else {
                -1.5 + 0.25 * (i[0] + 2 * i[1] + 3 * i[2]) as f64
            }
        };
        write_analytic_volume(&src, [60, 20, 14], 16, DType::F32, fun).unwrap();
        let (fmap, findex) = open(&src);
        let n = findex.geometry.nodes.len() as u32;
        let mut fstore = BrickStore::new(16, [n, 1, 1]).unwrap();
        for node in 0..n {
            fstore.load(&findex, fmap.bytes(), node, node).unwrap();
        }
        for dt in [DType::U8, DType::U16] {
            let dst = dir.path().join(format!("q-{dt}.volt"));
            let scale = write_coded_copy(&src, &dst, dt, -1.5, 40.0);
            let (map, index) = open(&dst);
            assert_eq!(index.header.minor, 1);
            let empty = (0..n)
                .filter(|&i| index.bricks[i as usize].kind == BrickKind::Empty)
                .count();
            assert!(empty > 0, "the test wants empty bricks");
            let mut store = BrickStore::new(16, [n, 1, 1]).unwrap();
            let mut nan = 0;
            for node in 0..n {
                store.load(&index, map.bytes(), node, node).unwrap();
                let (got, want) = (store.block(node).unwrap(), fstore.block(node).unwrap());
                for (k, (&g, &w)) in got.iter().zip(want).enumerate() {
                    assert_eq!(
                        g.is_nan(),
                        w.is_nan(),
                        "{dt} node {node} voxel {k}: {g} vs {w}"
                    );
                    nan += g.is_nan() as usize;
                    assert!(
                        g.is_nan() || ((g - w).abs() as f64) <= scale / 2.0 + 1e-5,
                        "{dt} node {node} voxel {k}: {g} vs {w}"
                    );
                }
            }
            assert!(nan > 0);
        }
    }

    #[test]
    fn cell_ranges_cover_what_samples_read() {
        let b = 16usize;
        let v: Vec<f32> = (0..b * b * b)
            .map(|k| {
                if k % 97 == 5 {
                    f32::NAN
                } else {
                    ((k * 7919) % 1000) as f32
                }
            })
            .collect();
        let mut cells = Vec::new();
        cell_ranges(&v, b, &mut cells);
        let n = b.div_ceil(CELL as usize);
        assert_eq!(cells.len(), n * n * n);
        let s = CELL as i64;
        for mz in 0..n {
            for my in 0..n {
                for mx in 0..n {
                    let m = [mx, my, mz];
                    let mut want = CellRange::EMPTY;
                    let r = |a: usize| {
                        (m[a] as i64 * s - 1).max(0)..=((m[a] as i64 + 1) * s + 1).min(b as i64 - 1)
                    };
                    for z in r(2) {
                        for y in r(1) {
                            for x in r(0) {
                                want.add(v[(x + b as i64 * (y + b as i64 * z)) as usize]);
                            }
                        }
                    }
                    assert_eq!(cells[mx + n * (my + n * mz)], want, "{m:?}");
                }
            }
        }
    }

    #[test]
    fn stage_matches_load() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.volt");
        write_analytic_volume(&path, [70, 50, 30], 16, DType::U16, f).unwrap();
        let (map, index) = open(&path);
        let n = index.geometry.nodes.len() as u32;
        let loads: Vec<(u32, u32)> = (0..n).map(|i| ((i * 7) % n, i)).collect();
        let mut a = BrickStore::new(16, [n, 1, 1]).unwrap();
        let rep = a.stage(&index, map.bytes(), &loads).unwrap();
        assert_eq!(rep.bricks, n as u64);
        let mut b = BrickStore::new(16, [n, 1, 1]).unwrap();
        for &(blk, node) in &loads {
            b.load(&index, map.bytes(), blk, node).unwrap();
        }
        for blk in 0..n {
            assert_eq!(a.node_in(blk), b.node_in(blk));
            assert_eq!(a.block(blk), b.block(blk));
        }
        // misuse is reported, not a panic
        assert!(a.stage(&index, map.bytes(), &[(0, 1), (0, 2)]).is_err());
        assert!(a.stage(&index, map.bytes(), &[(n, 1)]).is_err());
        assert!(a.stage(&index, map.bytes(), &[(0, n)]).is_err());
        let mut wrong = BrickStore::new(32, [1, 1, 1]).unwrap();
        assert!(matches!(
            wrong.load(&index, map.bytes(), 0, 0),
            Err(StoreError::BrickSize { .. })
        ));
    }

    #[test]
    fn load_level_builds_a_cut() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.volt");
        write_analytic_volume(&path, [70, 50, 30], 16, DType::F32, f).unwrap();
        let (map, index) = open(&path);
        let geo = &index.geometry;
        let mut pool = BlockPool::new([8, 8, 2]).unwrap();
        let mut store = BrickStore::for_pool(&index, &pool);
        let (pt, rep) = load_level(&mut store, &mut pool, &index, map.bytes(), 0, |e| {
            e.kind == BrickKind::Empty
        })
        .unwrap();
        assert_eq!(rep.bricks, geo.leaf_count());
        assert_eq!(pool.in_use() as u64, geo.leaf_count());
        assert_eq!(pt.len(), geo.nodes.len());
        // too small a pool: an error, and the pool is left as it was
        let mut small = BlockPool::new([4, 1, 1]).unwrap();
        let mut s2 = BrickStore::for_pool(&index, &small);
        let r = load_level(&mut s2, &mut small, &index, map.bytes(), 0, |_| false);
        assert!(matches!(r, Err(StoreError::PoolFull { .. })), "{r:?}");
        assert_eq!(small.in_use(), 0);
    }
}
