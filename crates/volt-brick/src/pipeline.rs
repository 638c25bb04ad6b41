//! The ingest pipeline: streams a volume layer by layer (z increasing) through a pyramid of
//! levels, each holding only the `C + 2G` layers its current row of bricks needs, and writes
//! bricks as soon as their layers are complete.
//!
//! Memory is bounded by tiling: when whole layers of the volume do not fit the budget, the
//! volume is cut into columns of level-`t` bricks (full z); each column runs the pyramid for
//! levels `0..=t` over its region plus a margin of `2·2^t` voxels, so ghosts and averages at
//! the column's edges come out exactly as in one pass (averages only ever combine aligned
//! blocks). Each column hands its level-`t` voxels to a collector; the levels above `t` are
//! made from the collector in a second, small pyramid.
//!
//! Alongside each coarse voxel the pipeline carries the count, mean, M2, min and max of the
//! level-0 voxels it stands for (Chan's parallel merge), so that every brick's error against the
//! finest data (max and RMS) is exact, computed in the same pass.

use std::any::Any;
use std::collections::{BTreeMap, VecDeque};
use std::ops::Range;
use std::sync::mpsc::SyncSender;
use std::sync::{Arc, Mutex};

use rayon::prelude::*;
use volt_format::{BrickKind, BrickStats, Codec, Geometry, VoltWriter};

use crate::voxel::{RunStats, Voxel};

/// Statistics of the level-0 voxels inside one coarse voxel. `Default` is
/// [`FineStats::EMPTY`], the identity of the branch-free `FineStats::merge` (zeros would not
/// be: min = max = 0).
#[derive(Clone, Copy, Debug)]
pub struct FineStats {
    /// Valid level-0 voxels (f64: exact to 2^53).
    pub n: f64,
    /// Their mean.
    pub mean: f64,
    /// Sum of squared deviations from the mean.
    pub m2: f64,
    /// Their minimum.
    pub min: f64,
    /// Their maximum.
    pub max: f64,
}

impl Default for FineStats {
    fn default() -> FineStats {
        FineStats::EMPTY
    }
}

impl FineStats {
    /// No voxel: the identity of `FineStats::merge`.
    pub const EMPTY: FineStats = FineStats {
        n: 0.0,
        mean: 0.0,
        m2: 0.0,
        min: f64::INFINITY,
        max: f64::NEG_INFINITY,
    };

    /// One level-0 voxel (none if it is missing).
    #[inline]
    fn of_voxel<T: Voxel>(v: T) -> FineStats {
        if v.is_missing() {
            return FineStats::EMPTY;
        }
        let v = v.to_f64();
        FineStats {
            n: 1.0,
            mean: v,
            m2: 0.0,
            min: v,
            max: v,
        }
    }

    /// Chan's parallel merge, without branches so that rows of merges pipeline: with either
    /// side empty (n = 0, mean = 0, M2 = 0) it yields the other side's values exactly.
    #[inline]
    fn merge(&mut self, o: &FineStats) {
        let n = self.n + o.n;
        let nn = if n > 0.0 { n } else { 1.0 };
        let d = o.mean - self.mean;
        self.mean += d * (o.n / nn);
        // guarded, not multiplied by a zero weight: d² may overflow for f64 data
        let w = self.n * o.n;
        self.m2 += o.m2 + if w > 0.0 { d * d * (w / nn) } else { 0.0 };
        self.n = n;
        // comparisons, not f64::min/max, whose NaN ordering keeps them scalar and slow
        // (no NaN reaches here: empty sides hold ±inf)
        self.min = if o.min < self.min { o.min } else { self.min };
        self.max = if o.max > self.max { o.max } else { self.max };
    }
}

#[derive(Clone, Copy, Debug, Default)]
struct ErrAcc {
    max: f64,
    sumsq: f64,
    n: f64,
}

/// Chosen payload codec.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CodecChoice {
    /// Uncompressed, page aligned.
    None,
    /// zstd at this level.
    Zstd(i32),
}

/// Running totals, shared by the brick workers.
#[derive(Clone, Debug, Default)]
pub struct Totals {
    /// Valid level-0 voxels.
    pub valid: u64,
    /// Smallest valid level-0 value.
    pub min: f64,
    /// Largest valid level-0 value.
    pub max: f64,
    /// Bricks by kind: data, empty, constant.
    pub kinds: [u64; 3],
    /// Bricks written per level.
    pub per_level: Vec<u64>,
    /// Stored payload bytes.
    pub stored_bytes: u64,
    /// Uncompressed bytes of the data bricks.
    pub raw_bytes: u64,
}

/// Where bricks go and how they are encoded.
pub struct Sink<'a> {
    /// Geometry of the whole volume.
    pub geo: &'a Geometry,
    /// The file being written.
    pub writer: &'a VoltWriter,
    /// Payload codec.
    pub codec: CodecChoice,
    /// Totals.
    pub totals: Mutex<Totals>,
    /// Bricks on their way to the writer thread (set while [`run`] runs).
    pub jobs: Mutex<Option<SyncSender<Job>>>,
    /// Brick buffers (`Vec<T>` of the run's type) back from the writer, for reuse.
    spare: Mutex<Vec<Box<dyn Any + Send>>>,
}

impl<'a> Sink<'a> {
    /// A sink writing `geo`'s bricks to `writer` with `codec`, totals empty.
    pub fn new(geo: &'a Geometry, writer: &'a VoltWriter, codec: CodecChoice) -> Sink<'a> {
        Sink {
            geo,
            writer,
            codec,
            totals: Mutex::new(Totals {
                min: f64::INFINITY,
                max: f64::NEG_INFINITY,
                ..Totals::default()
            }),
            jobs: Mutex::new(None),
            spare: Mutex::new(Vec::new()),
        }
    }

    /// A brick buffer of `len` voxels (of unspecified values), recycled when one is spare: a
    /// fresh brick-sized allocation is faulted in and zeroed by the kernel each time (a fifth
    /// of the ingest's time for f32 bricks), reuse touches warm pages.
    fn brick_buffer<T: Voxel>(&self, len: usize) -> Vec<T> {
        let spare = self.spare.lock().expect("spare buffers").pop();
        match spare.and_then(|b| b.downcast::<Vec<T>>().ok()) {
            Some(mut v) => {
                v.resize(len, T::default());
                *v
            }
            None => vec![T::default(); len],
        }
    }

    /// Keeps a written brick's buffer for [`Sink::brick_buffer`]; a few suffice, as many
    /// as bricks are made at once.
    fn recycle(&self, p: Payload) {
        if let Payload::Voxels(v) = p {
            let mut spare = self.spare.lock().expect("spare buffers");
            if spare.len() < 2 * rayon::current_num_threads() + 2 {
                spare.push(v.into_any());
            }
        }
    }
}

/// One brick for the writer thread. Writes go through one thread because parallel `pwrite`s
/// to one file serialise on the inode lock anyway, and spinning on it costs the workers CPU.
pub struct Job {
    node: u32,
    kind: BrickKind,
    codec: Codec,
    stats: BrickStats,
    bytes: Payload,
}

/// A brick's stored bytes.
enum Payload {
    /// Encoded bytes (zstd, or voxels converted to little-endian on a big-endian host).
    Bytes(Vec<u8>),
    /// The voxels themselves, whose memory is their little-endian bytes on a little-endian
    /// host; recycled after writing.
    Voxels(Box<dyn VoxelBuf>),
}

impl Payload {
    fn bytes(&self) -> &[u8] {
        match self {
            Payload::Bytes(b) => b,
            Payload::Voxels(v) => v.bytes(),
        }
    }
}

/// A `Vec<T>` of voxels, type-erased so that one job queue serves every voxel type.
trait VoxelBuf: Send {
    fn bytes(&self) -> &[u8];
    fn into_any(self: Box<Self>) -> Box<dyn Any + Send>;
}

impl<T: Voxel> VoxelBuf for Vec<T> {
    fn bytes(&self) -> &[u8] {
        bytemuck::cast_slice(self)
    }
    fn into_any(self: Box<Self>) -> Box<dyn Any + Send> {
        self
    }
}

/// Recycled level-0 layer buffers: fresh multi-megabyte allocations are page-faulted and
/// zeroed by the kernel every time, which costs more than the averaging itself.
type LayerPool<T> = Arc<Mutex<Vec<Vec<T>>>>;

/// A recycled buffer resized to `n` when it holds `n` without growing (its pages are warm;
/// columns of a plan differ in size at the volume's edges), else a fresh one of `fill`.
fn reuse<T: Clone>(v: Option<Vec<T>>, n: usize, fill: T) -> Vec<T> {
    match v {
        Some(mut v) if v.capacity() >= n => {
            v.resize(n, fill);
            v
        }
        _ => vec![fill; n],
    }
}

/// A pyramid's buffer pools per level, handed from one column's pyramid to the next, so
/// that every column after the first works in warm buffers.
struct Pools<T> {
    layers: Vec<LayerPool<T>>,
    stats: Vec<Vec<Vec<FineStats>>>,
}

/// A layer's voxels: owned, or level-0 voxels in place in a mapped input file (no copy, and
/// no fresh pages for the kernel to zero: the page cache's pages are mapped).
pub enum LayerBuf<T> {
    /// Voxels of their own.
    Owned(Vec<T>),
    /// `len` voxels at byte `start` of a mapping (aligned for `T`, checked by
    /// [`LayerBuf::mapped`]).
    Mapped {
        /// The file (mapped whole; unmapped when its last layer goes).
        map: Arc<volt_format::MappedFile>,
        /// Byte offset of the first voxel.
        start: usize,
        /// Voxels.
        len: usize,
    },
}

impl<T: Voxel> LayerBuf<T> {
    /// `len` voxels at byte `start` of `map`, if they lie inside it and are aligned for `T`.
    pub fn mapped(map: Arc<volt_format::MappedFile>, start: usize, len: usize) -> Option<Self> {
        let end = start.checked_add(len.checked_mul(std::mem::size_of::<T>())?)?;
        let bytes = map.bytes().get(start..end)?;
        bytemuck::try_cast_slice::<u8, T>(bytes).ok()?;
        Some(LayerBuf::Mapped { map, start, len })
    }

    /// The owned buffer, for reuse.
    fn into_owned(self) -> Option<Vec<T>> {
        match self {
            LayerBuf::Owned(v) => Some(v),
            LayerBuf::Mapped { .. } => None,
        }
    }
}

impl<T: Voxel> std::ops::Deref for LayerBuf<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        match self {
            LayerBuf::Owned(v) => v,
            LayerBuf::Mapped { map, start, len } => {
                bytemuck::cast_slice(&map.bytes()[*start..*start + *len * std::mem::size_of::<T>()])
            }
        }
    }
}

/// A level-`t` layer handed from a column to the collector.
struct Layer<T> {
    z: u64,
    vals: Arc<LayerBuf<T>>,
}

/// One level of a pyramid over a region (x, y ranges in this level's voxels; z is whole).
struct LevelRun<T> {
    l: usize,
    dims: [u64; 3],
    rx: Range<u64>,
    ry: Range<u64>,
    own_bx: Range<u64>,
    own_by: Range<u64>,
    emit: bool,
    window: VecDeque<Layer<T>>,
    next_row: u64,
    err: BTreeMap<u64, Vec<ErrAcc>>,
    pool: Option<LayerPool<T>>,
}

impl<T: Voxel> LevelRun<T> {
    fn nx(&self) -> usize {
        (self.rx.end - self.rx.start) as usize
    }
    fn ny(&self) -> usize {
        (self.ry.end - self.ry.start) as usize
    }

    /// Adds the error contribution of layer `z` (values with their fine statistics).
    fn accumulate_error(&mut self, z: u64, vals: &[T], stats: &[FineStats], core: u64) {
        let row = z / core;
        let nbx = (self.own_bx.end - self.own_bx.start) as usize;
        let nby = (self.own_by.end - self.own_by.start) as usize;
        let (nx, rx0, ry0) = (self.nx(), self.rx.start, self.ry.start);
        let acc = self
            .err
            .entry(row)
            .or_insert_with(|| vec![ErrAcc::default(); nbx * nby]);
        let (dx, dy) = (self.dims[0], self.dims[1]);
        let (bx0, by0) = (self.own_bx.start, self.own_by.start);
        acc.par_chunks_mut(nbx).enumerate().for_each(|(j, accrow)| {
            let by = by0 + j as u64;
            let y_lo = by * core;
            let y_hi = ((by + 1) * core).min(dy);
            for y in y_lo..y_hi {
                let off = (y - ry0) as usize * nx;
                for (i, a) in accrow.iter_mut().enumerate() {
                    let bx = bx0 + i as u64;
                    let x_lo = off + (bx * core - rx0) as usize;
                    let x_hi = off + (((bx + 1) * core).min(dx) - rx0) as usize;
                    for (s, v) in stats[x_lo..x_hi].iter().zip(&vals[x_lo..x_hi]) {
                        // A voxel with no valid level-0 voxel is missing (NaN): it adds nothing.
                        let ok = s.n > 0.0;
                        let p = v.to_f64();
                        let (up, down) = (s.max - p, p - s.min);
                        let e = if up > down { up } else { down };
                        a.max = if ok && e > a.max { e } else { a.max };
                        let d = s.mean - p;
                        a.sumsq += if ok { s.m2 + s.n * d * d } else { 0.0 };
                        a.n += s.n;
                    }
                }
            }
        });
    }

    /// Emits every brick row whose layers are all in the window (all rows if `last`).
    fn emit_ready(&mut self, sink: &Sink<'_>, last: bool) -> Result<(), volt_format::FormatError> {
        let core = sink.geo.core() as u64;
        let g = sink.geo.ghost as u64;
        let rows = sink.geo.levels[self.l].bricks[2];
        while self.next_row < rows {
            let k = self.next_row;
            let need = ((k + 1) * core + g - 1).min(self.dims[2] - 1);
            let have = self.window.back().map(|l| l.z);
            if !last && have.is_none_or(|h| h < need) {
                break;
            }
            if self.emit {
                self.emit_row(sink, k)?;
            }
            self.err.remove(&k);
            self.next_row += 1;
            let keep_from = ((k + 1) * core).saturating_sub(g);
            while self.window.front().is_some_and(|l| l.z < keep_from) {
                let old = self.window.pop_front().expect("front exists");
                let owned = Arc::try_unwrap(old.vals)
                    .ok()
                    .and_then(LayerBuf::into_owned);
                if let (Some(pool), Some(v)) = (&self.pool, owned) {
                    pool.lock().expect("layer pool").push(v);
                }
            }
        }
        Ok(())
    }

    fn emit_row(&self, sink: &Sink<'_>, k: u64) -> Result<(), volt_format::FormatError> {
        let geo = sink.geo;
        let b = geo.brick as usize;
        let core = geo.core() as u64;
        let g = geo.ghost as i64;
        let z0 = self.window.front().map(|l| l.z).unwrap_or(0);
        let err = self.err.get(&k);
        let nbx = (self.own_bx.end - self.own_bx.start) as usize;
        let coords: Vec<(u64, u64)> = self
            .own_by
            .clone()
            .flat_map(|by| self.own_bx.clone().map(move |bx| (bx, by)))
            .collect();
        let (nx, rx0) = (self.nx(), self.rx.start);
        coords.par_iter().try_for_each(|&(bx, by)| {
            let mut vox: Vec<T> = sink.brick_buffer(b * b * b);
            let clamp = |v: i64, d: u64| v.clamp(0, d as i64 - 1) as u64;
            // x: the voxels inside the level copied as one run, clamped ends repeated
            let x_first = (bx * core) as i64 - g;
            let x_last = x_first + b as i64 - 1;
            let lo = x_first.max(0) as u64;
            let hi = (x_last as u64).min(self.dims[0] - 1);
            let (left, right) = (
                (lo as i64 - x_first) as usize,
                (x_last - hi as i64) as usize,
            );
            let (lo_i, hi_i) = ((lo - rx0) as usize, (hi - rx0) as usize);
            for kz in 0..b {
                let z = clamp((k * core) as i64 - g + kz as i64, self.dims[2]);
                let layer = &self.window[(z - z0) as usize].vals;
                for jy in 0..b {
                    let y = clamp((by * core) as i64 - g + jy as i64, self.dims[1]);
                    let row = &layer[(y - self.ry.start) as usize * nx..][..nx];
                    let at = (kz * b + jy) * b;
                    let dst = &mut vox[at..at + b];
                    if left == 0 && right == 0 {
                        copy_row(dst, &row[lo_i..=hi_i]);
                    } else {
                        let (l, rest) = dst.split_at_mut(left);
                        let (m, r) = rest.split_at_mut(rest.len() - right);
                        l.fill(row[lo_i]);
                        m.copy_from_slice(&row[lo_i..=hi_i]);
                        r.fill(row[hi_i]);
                    }
                }
            }
            let e = err.map(|v| {
                v[(by - self.own_by.start) as usize * nbx + (bx - self.own_bx.start) as usize]
            });
            self.write_brick(sink, [bx, by, k], vox, e)
        })
    }

    fn write_brick(
        &self,
        sink: &Sink<'_>,
        coord: [u64; 3],
        vox: Vec<T>,
        err: Option<ErrAcc>,
    ) -> Result<(), volt_format::FormatError> {
        let geo = sink.geo;
        let b = geo.brick as usize;
        let g = geo.ghost as usize;
        let core = geo.core() as u64;
        // core extent: the voxels inside the level's extent
        let ext = [0, 1, 2].map(|a| (self.dims[a] - coord[a] * core).min(core) as usize);
        // One pass: the whole brick (ghosts included) for min, max and the kind, its core
        // for the valid count and mean. Rows outside the level's extent (ghosts clamped to its
        // edge, and the padding of a brick that the volume ends in: two thirds of the top
        // bricks of an ocean's 80 layers in cores of 60) copy a row of the brick that lies
        // inside, so they add nothing to min, max or "any missing" and are not scanned.
        let repeats = |a: usize, k: usize| {
            let at = (coord[a] * core) as i64 - g as i64 + k as i64;
            at < 0 || at >= self.dims[a] as i64
        };
        let (mut whole, mut cs) = (RunStats::EMPTY, RunStats::EMPTY);
        let mut scanned = 0u64;
        for (ri, row) in vox.chunks_exact(b).enumerate() {
            let (kz, jy) = (ri / b, ri % b);
            if repeats(2, kz) || repeats(1, jy) {
                continue;
            }
            scanned += b as u64;
            if (g..g + ext[2]).contains(&kz) && (g..g + ext[1]).contains(&jy) {
                let (lead, rest) = row.split_at(g);
                let (mid, tail) = rest.split_at(ext[0]);
                let c = T::run_stats(mid);
                cs.add(c);
                whole.add(c);
                whole.add(T::run_stats(lead));
                whole.add(T::run_stats(tail));
            } else {
                whole.add(T::run_stats(row));
            }
        }
        let (min, max) = (whole.min, whole.max);
        let any_missing = whole.valid < scanned;
        // every voxel valid and min = max: constant
        let all_equal = min == max;
        let (valid, sum, cmin, cmax) = (cs.valid, cs.sum, cs.min, cs.max);
        let core_voxels = (ext[0] * ext[1] * ext[2]) as f64;
        let all_missing = min > max;
        let kind = if all_missing {
            BrickKind::Empty
        } else if all_equal && !any_missing {
            BrickKind::Constant
        } else {
            BrickKind::Data
        };
        let (err_max, err_rms) = match err {
            Some(e) if e.n > 0.0 => (e.max, (e.sumsq.max(0.0) / e.n).sqrt()),
            _ => (0.0, 0.0),
        };
        let stats = BrickStats {
            min: if all_missing { f64::NAN } else { min },
            max: if all_missing { f64::NAN } else { max },
            mean: if valid > 0 {
                sum / valid as f64
            } else {
                f64::NAN
            },
            valid_fraction: (valid as f64 / core_voxels) as f32,
            err_max,
            err_rms,
        };
        let node = geo.node_index(self.l, coord).ok_or_else(|| {
            volt_format::FormatError::Misuse(format!("no node at level {} {coord:?}", self.l))
        })?;
        let mut raw_len = 0;
        let full = vox.len() * std::mem::size_of::<T>();
        let (codec, bytes) = if kind != BrickKind::Data {
            sink.recycle(Payload::Voxels(Box::new(vox)));
            (Codec::None, Payload::Bytes(Vec::new()))
        } else {
            raw_len = full as u64;
            // Little-endian hosts write the voxels as they lie in memory; others convert.
            let le = if cfg!(target_endian = "little") {
                Payload::Voxels(Box::new(vox))
            } else {
                let mut b = Vec::new();
                T::extend_le(&vox, &mut b);
                Payload::Bytes(b)
            };
            match sink.codec {
                CodecChoice::None => (Codec::None, le),
                CodecChoice::Zstd(level) => {
                    let c = zstd::bulk::compress(le.bytes(), level).map_err(|e| {
                        volt_format::FormatError::Codec {
                            brick: node,
                            message: e.to_string(),
                        }
                    })?;
                    if c.len() < full {
                        sink.recycle(le);
                        (Codec::Zstd, Payload::Bytes(c))
                    } else {
                        (Codec::None, le)
                    }
                }
            }
        };
        let stored = bytes.bytes().len() as u64;
        let job = Job {
            node,
            kind,
            codec,
            stats,
            bytes,
        };
        let tx = sink.jobs.lock().expect("job queue").clone();
        match tx {
            Some(tx) => tx.send(job).map_err(|_| {
                volt_format::FormatError::Misuse("the writer thread stopped".into())
            })?,
            None => {
                sink.writer
                    .write_brick(node, kind, codec, stats, job.bytes.bytes())?;
                sink.recycle(job.bytes);
            }
        }
        let mut t = sink.totals.lock().expect("totals");
        t.kinds[kind as usize] += 1;
        if t.per_level.len() <= self.l {
            t.per_level.resize(self.l + 1, 0);
        }
        t.per_level[self.l] += 1;
        t.stored_bytes += stored;
        t.raw_bytes += raw_len;
        if self.l == 0 && valid > 0 {
            t.valid += valid;
            t.min = t.min.min(cmin);
            t.max = t.max.max(cmax);
        }
        Ok(())
    }
}

/// Copies a row of brick voxels: rows of the usual brick edges as copies of a known length,
/// which the compiler inlines (a `memmove` call per 64-byte row costs more than the copy).
#[inline]
fn copy_row<T: Copy>(dst: &mut [T], src: &[T]) {
    fn fixed<T: Copy, const N: usize>(dst: &mut [T], src: &[T]) {
        let d: &mut [T; N] = dst.try_into().expect("row of N voxels");
        let s: &[T; N] = src.try_into().expect("row of N voxels");
        *d = *s;
    }
    // up to 128 bytes: longer rows are copied by `memcpy` either way
    match (src.len(), std::mem::size_of::<T>()) {
        (64, 1 | 2) => fixed::<T, 64>(dst, src),
        (32, 1..=4) => fixed::<T, 32>(dst, src),
        (128, 1) => fixed::<T, 128>(dst, src),
        _ => dst.copy_from_slice(src),
    }
}

/// Pending child layer of a pair that is averaged along z.
struct Pending<T> {
    z: u64,
    vals: Arc<LayerBuf<T>>,
    stats: Option<Arc<Vec<FineStats>>>,
}

/// Where the top level of a column pyramid sends its layers.
pub struct Collector<T> {
    level: usize,
    dims: [u64; 3],
    vals: Vec<T>,
    stats: Vec<FineStats>,
}

impl<T: Voxel> Collector<T> {
    fn new(geo: &Geometry, level: usize) -> Self {
        let dims = geo.levels[level].dims;
        let n = (dims[0] * dims[1] * dims[2]) as usize;
        Collector {
            level,
            dims,
            vals: vec![T::missing(); n],
            stats: vec![FineStats::EMPTY; n],
        }
    }
}

/// A pyramid over levels `base..=top` of one region.
struct Pyramid<'s, 'a, T> {
    sink: &'s Sink<'a>,
    levels: Vec<LevelRun<T>>,
    pending: Vec<Option<Pending<T>>>,
    /// Per level, statistics buffers to reuse (see [`LayerPool`]).
    stats_pool: Vec<Vec<Vec<FineStats>>>,
    /// Owned x, y ranges (level-`top` voxels) to copy into the collector.
    collect: Option<(&'s mut Collector<T>, Range<u64>, Range<u64>)>,
}

impl<'s, 'a, T: Voxel> Pyramid<'s, 'a, T> {
    /// `region0`: x, y data ranges at level `base`; `own0`: owned brick ranges at level `top`
    /// expressed as level-`base` voxel ranges (aligned).
    fn new(
        sink: &'s Sink<'a>,
        base: usize,
        top: usize,
        region: [Range<u64>; 2],
        own: [Range<u64>; 2],
        emit_base: bool,
        collect: Option<&'s mut Collector<T>>,
    ) -> Self {
        let geo = sink.geo;
        let core = geo.core() as u64;
        let bs = geo.levels[base].scale_log2;
        let mut levels = Vec::new();
        for l in base..=top {
            let lv = &geo.levels[l];
            let sh = [lv.scale_log2[0] - bs[0], lv.scale_log2[1] - bs[1]];
            let down = |r: &Range<u64>, a: usize| {
                (r.start >> sh[a])..(r.end.div_ceil(1 << sh[a])).min(lv.dims[a])
            };
            let rx = down(&region[0], 0);
            let ry = down(&region[1], 1);
            let ox = down(&own[0], 0);
            let oy = down(&own[1], 1);
            levels.push(LevelRun {
                l,
                dims: lv.dims,
                rx,
                ry,
                own_bx: (ox.start / core)..ox.end.div_ceil(core),
                own_by: (oy.start / core)..oy.end.div_ceil(core),
                emit: l != base || emit_base,
                window: VecDeque::new(),
                next_row: 0,
                err: BTreeMap::new(),
                pool: None,
            });
        }
        let collect = collect.map(|c| {
            let top_run = levels.last().expect("a level");
            let tl = &geo.levels[top];
            let ox = (top_run.own_bx.start * core)..(top_run.own_bx.end * core).min(tl.dims[0]);
            let oy = (top_run.own_by.start * core)..(top_run.own_by.end * core).min(tl.dims[1]);
            (c, ox, oy)
        });
        let n = levels.len();
        for lv in &mut levels {
            lv.pool = Some(Arc::new(Mutex::new(Vec::new())));
        }
        Pyramid {
            sink,
            levels,
            pending: (0..n).map(|_| None).collect(),
            stats_pool: vec![Vec::new(); n],
            collect,
        }
    }

    /// Takes over `pools` (from the previous column's pyramid over the same levels).
    fn with_pools(mut self, pools: Option<Pools<T>>) -> Self {
        if let Some(p) = pools.filter(|p| p.layers.len() == self.levels.len()) {
            for (lv, q) in self.levels.iter_mut().zip(p.layers) {
                lv.pool = Some(q);
            }
            self.stats_pool = p.stats;
        }
        self
    }

    /// The pools, with whatever buffers came back to them, for the next column.
    fn into_pools(self) -> Pools<T> {
        let layers = self
            .levels
            .into_iter()
            .map(|lv| lv.pool.unwrap_or_default())
            .collect();
        Pools {
            layers,
            stats: self.stats_pool,
        }
    }

    fn push(
        &mut self,
        i: usize,
        z: u64,
        vals: Arc<LayerBuf<T>>,
        stats: Option<Arc<Vec<FineStats>>>,
    ) -> Result<(), volt_format::FormatError> {
        let core = self.sink.geo.core() as u64;
        {
            let lv = &mut self.levels[i];
            if lv.emit {
                if let Some(s) = &stats {
                    lv.accumulate_error(z, &vals, s, core);
                }
            }
            lv.window.push_back(Layer {
                z,
                vals: vals.clone(),
            });
            lv.emit_ready(self.sink, false)?;
        }
        if i + 1 < self.levels.len() {
            let geo = self.sink.geo;
            let (cl, pl) = (self.levels[i].l, self.levels[i + 1].l);
            let halve_z = geo.levels[pl].scale_log2[2] > geo.levels[cl].scale_log2[2];
            if halve_z && z % 2 == 0 {
                if z + 1 < self.levels[i].dims[2] {
                    self.pending[i] = Some(Pending { z, vals, stats });
                    return Ok(());
                }
                return self.make_parent(i, None, Pending { z, vals, stats });
            }
            let prev = if halve_z {
                self.pending[i].take()
            } else {
                None
            };
            self.make_parent(i, prev, Pending { z, vals, stats })
        } else if let Some((c, ox, oy)) = &mut self.collect {
            let lv = &self.levels[i];
            let s = stats.expect("collector levels have statistics");
            for y in oy.clone() {
                let src = (y - lv.ry.start) as usize * lv.nx();
                let dst = ((z * c.dims[1] + y) * c.dims[0]) as usize;
                for x in ox.clone() {
                    let k = src + (x - lv.rx.start) as usize;
                    c.vals[dst + x as usize] = vals[k];
                    c.stats[dst + x as usize] = s[k];
                }
            }
            Ok(())
        } else {
            Ok(())
        }
    }

    /// Averages one or two child layers of level run `i` into a layer of run `i + 1`.
    fn make_parent(
        &mut self,
        i: usize,
        a: Option<Pending<T>>,
        b: Pending<T>,
    ) -> Result<(), volt_format::FormatError> {
        let geo = self.sink.geo;
        let (c, p) = (&self.levels[i], &self.levels[i + 1]);
        let hx = geo.levels[p.l].scale_log2[0] > geo.levels[c.l].scale_log2[0];
        let hy = geo.levels[p.l].scale_log2[1] > geo.levels[c.l].scale_log2[1];
        let halve_z = geo.levels[p.l].scale_log2[2] > geo.levels[c.l].scale_log2[2];
        let pz = if halve_z { b.z / 2 } else { b.z };
        let (pnx, pny) = (p.nx(), p.ny());
        let (cnx, crx, cry) = (c.nx(), c.rx.clone(), c.ry.clone());
        let (prx0, pry0) = (p.rx.start, p.ry.start);
        let srcs: Vec<&Pending<T>> = a.iter().chain(std::iter::once(&b)).collect();
        let n = pnx * pny;
        let reuse_v = p
            .pool
            .as_ref()
            .and_then(|q| q.lock().expect("layer pool").pop());
        // Every element of both buffers is written below: recycled ones need no clearing.
        let mut pv = reuse(reuse_v, n, T::missing());
        let mut ps = reuse(self.stats_pool[i + 1].pop(), n, FineStats::EMPTY);
        // The parent region is the child region halved, so the first child of every parent
        // voxel exists; only the second can fall past the region's end.
        let x_base = (if hx { 2 * prx0 } else { prx0 } - crx.start) as usize;
        let level0_children = srcs.iter().all(|s| s.stats.is_none());
        pv.par_chunks_mut(pnx)
            .zip(ps.par_chunks_mut(pnx))
            .enumerate()
            .for_each_init(
                || (Vec::new(), Vec::new()),
                |(sum, cnt), (j, (vrow, srow))| {
                    let py = pry0 + j as u64;
                    let y0 = if hy { 2 * py } else { py };
                    let rows = [
                        Some((y0 - cry.start) as usize * cnx),
                        (hy && y0 + 1 < cry.end).then(|| (y0 + 1 - cry.start) as usize * cnx),
                    ];
                    // child rows in z, y order (x within each row): the order verify adds them
                    let mut kids: [(&[T], Option<&[FineStats]>); 4] = [(&[], None); 4];
                    let mut nk = 0;
                    for src in &srcs {
                        for &r in rows.iter().flatten() {
                            let at = r + x_base..r + cnx;
                            kids[nk] = (&src.vals[at.clone()], src.stats.as_ref().map(|s| &s[at]));
                            nk += 1;
                        }
                    }
                    let kids = &kids[..nk];
                    if level0_children && T::EXACT_SQUARES {
                        level0_exact(kids, hx, vrow, srow);
                        return;
                    }
                    if level0_children {
                        level0_two_pass(kids, hx, vrow, srow);
                        return;
                    }
                    sum.clear();
                    sum.resize(pnx, -0.0f64);
                    cnt.clear();
                    cnt.resize(pnx, 0u32);
                    for (r, _) in kids {
                        sum_children(r, hx, sum, cnt);
                    }
                    for ((o, &s), &c) in vrow.iter_mut().zip(sum.iter()).zip(cnt.iter()) {
                        *o = if c == 0 {
                            T::missing()
                        } else {
                            T::from_f64(s / c as f64)
                        };
                    }
                    srow.fill(FineStats::EMPTY);
                    for &(r, st) in kids {
                        merge_children(r, st, hx, srow);
                    }
                },
            );
        drop(srcs);
        for used in a.into_iter().chain(std::iter::once(b)) {
            if let Some(Ok(v)) = used.stats.map(Arc::try_unwrap) {
                self.stats_pool[i].push(v);
            }
        }
        self.push(i + 1, pz, Arc::new(LayerBuf::Owned(pv)), Some(Arc::new(ps)))
    }

    /// Flushes every level once the last base layer has been pushed.
    fn finish(&mut self) -> Result<(), volt_format::FormatError> {
        for i in 0..self.levels.len() {
            if let Some(p) = self.pending[i].take() {
                self.make_parent(i, None, p)?;
            }
            self.levels[i].emit_ready(self.sink, true)?;
        }
        Ok(())
    }
}

/// Adds one child row to the per-parent sums and counts of valid children. With `hx`,
/// parent `i` has children `2i` and `2i + 1` (the last may have only the first); without,
/// child `i`. Missing children add −0.0, the identity of f64 addition, so the sums are those
/// of the valid children alone, in the same order.
fn sum_children<T: Voxel>(r: &[T], hx: bool, sum: &mut [f64], cnt: &mut [u32]) {
    let add = |s: &mut f64, c: &mut u32, v: T| {
        let ok = !v.is_missing();
        *s += if ok { v.to_f64() } else { -0.0 };
        *c += ok as u32;
    };
    if !hx {
        for ((s, c), &v) in sum.iter_mut().zip(cnt.iter_mut()).zip(r) {
            add(s, c, v);
        }
        return;
    }
    let pairs = (r.len() / 2).min(sum.len());
    for ((s, c), p) in sum.iter_mut().zip(cnt.iter_mut()).zip(r.chunks_exact(2)) {
        add(s, c, p[0]);
        add(s, c, p[1]);
    }
    if pairs < sum.len() {
        add(&mut sum[pairs], &mut cnt[pairs], r[2 * pairs]);
    }
}

/// The children of parent `i` in a row of parents, in the order [`sum_children`] adds them:
/// row by row (z, then y), `2i` then `2i + 1` along x with `hx` (the last parent may have
/// only the first), child `i` without.
#[inline(always)]
fn each_child<T: Voxel>(
    kids: &[(&[T], Option<&[FineStats]>)],
    hx: bool,
    i: usize,
    mut f: impl FnMut(T),
) {
    for (r, _) in kids {
        if hx {
            if let Some(&v) = r.get(2 * i) {
                f(v);
            }
            if let Some(&v) = r.get(2 * i + 1) {
                f(v);
            }
        } else if let Some(&v) = r.get(i) {
            f(v);
        }
    }
}

/// Values and statistics of parents whose children are level-0 voxels that may be missing, or
/// whose squares do not sum exactly (floats, u32, codes): per parent, in registers, the sum and
/// count of its valid children (as [`sum_children`] adds them), the value and the mean, then M2
/// about that mean (the two-pass formula, exact where `Σv² − n·mean²` is not), min and max, and
/// one store. The children of a row of parents are at most four short rows, which stay in cache
/// while the parents are walked; the same operations in the same order as summing row by row
/// and then passing over the rows again, without writing and re-reading sums and statistics
/// for each child row.
fn level0_two_pass<T: Voxel>(
    kids: &[(&[T], Option<&[FineStats]>)],
    hx: bool,
    vals: &mut [T],
    out: &mut [FineStats],
) {
    for (i, (o, v)) in out.iter_mut().zip(vals.iter_mut()).enumerate() {
        // −0.0, the identity of f64 addition, for missing children (see `sum_children`)
        let (mut s, mut c) = (-0.0f64, 0u32);
        each_child(kids, hx, i, |x: T| {
            let ok = !x.is_missing();
            s += if ok { x.to_f64() } else { -0.0 };
            c += ok as u32;
        });
        let n = c as f64;
        *v = if c == 0 {
            T::missing()
        } else {
            T::from_f64(s / n)
        };
        let mut st = FineStats {
            n,
            mean: if c > 0 { s / n } else { 0.0 },
            ..FineStats::EMPTY
        };
        each_child(kids, hx, i, |x: T| {
            let ok = !x.is_missing();
            let x = x.to_f64();
            let d = x - st.mean;
            st.m2 += if ok { d * d } else { 0.0 };
            // a comparison with the NaN of a missing voxel is false: it leaves min and max alone
            st.min = if x < st.min { x } else { st.min };
            st.max = if x > st.max { x } else { st.max };
        });
        *o = st;
    }
}

/// Parents of level-0 children of a type that is never missing and whose squares sum exactly
/// ([`Voxel::EXACT_SQUARES`]): values and statistics in one pass, with M2 as
/// `(n·Σv² − (Σv)²) / n`, exact but for that one division (the two-pass formula rounds at
/// every term). The values are those of [`sum_children`]: the same exact sums.
fn level0_exact<T: Voxel>(
    kids: &[(&[T], Option<&[FineStats]>)],
    hx: bool,
    vals: &mut [T],
    out: &mut [FineStats],
) {
    // Eight parents at a time in lanes (so the loop vectorises) while all their children are
    // there: the sums are of small integers, exact in any order, so they equal the per-parent
    // sums of `kids_value`. Their count is then a power of two (1, 2 or 4 rows, 1 or 2
    // children each), and dividing by it is multiplying by its exact reciprocal.
    let np = out.len();
    let rows = kids.len();
    let full = match (hx, kids.first()) {
        (true, Some((r, _))) => (r.len() / 2).min(np),
        (false, Some((r, _))) => r.len().min(np),
        (_, None) => 0,
    };
    let per = if hx { 2 } else { 1 };
    let count = rows * per;
    let mut i = 0;
    if count.is_power_of_two() {
        // the child stride as a constant, so that the lanes' loads are plain vector loads
        i = if hx {
            exact_lanes::<T, 2>(kids, full, count, vals, out)
        } else {
            exact_lanes::<T, 1>(kids, full, count, vals, out)
        };
    }
    // Per parent in registers, one store of its statistics: the rows of children are few
    // (at most 4) and short, so they stay in cache while the parents are walked.
    for (i, (o, v)) in out.iter_mut().zip(vals.iter_mut()).enumerate().skip(i) {
        let mut acc = [0.0, 0.0, 0.0, f64::INFINITY, f64::NEG_INFINITY];
        kids_value(kids, hx, i, &mut acc);
        // every parent has at least one child, and integer children are never missing: n ≥ 1
        let [n, s, q, lo, hi] = acc;
        *v = T::from_f64(s / n);
        *o = FineStats {
            n,
            mean: s / n,
            m2: (n * q - s * s) / n,
            min: lo,
            max: hi,
        };
    }
}

/// The lanes of [`level0_exact`] over parents `0..full` in blocks of eight, `P` children per
/// row each, `count` children in all (a power of two); returns where the blocks end.
#[inline]
fn exact_lanes<T: Voxel, const P: usize>(
    kids: &[(&[T], Option<&[FineStats]>)],
    full: usize,
    count: usize,
    vals: &mut [T],
    out: &mut [FineStats],
) -> usize {
    const L: usize = 8;
    let n = count as f64;
    let inv = 1.0 / n;
    let mut i = 0;
    while i + L <= full {
        let mut s = [0.0f64; L];
        let mut q = [0.0f64; L];
        let mut lo = [f64::INFINITY; L];
        let mut hi = [f64::NEG_INFINITY; L];
        for (r, _) in kids {
            let c: &[T] = &r[P * i..P * (i + L)];
            for k in 0..P {
                for l in 0..L {
                    let x = c[P * l + k].to_f64();
                    s[l] += x;
                    q[l] += x * x;
                    lo[l] = if x < lo[l] { x } else { lo[l] };
                    hi[l] = if x > hi[l] { x } else { hi[l] };
                }
            }
        }
        for l in 0..L {
            let mean = s[l] * inv;
            vals[i + l] = T::from_f64(mean);
            out[i + l] = FineStats {
                n,
                mean,
                m2: (n * q[l] - s[l] * s[l]) * inv,
                min: lo[l],
                max: hi[l],
            };
        }
        i += L;
    }
    i
}

/// Adds the children of parent `i` to `acc` = [n, Σv, Σv², min, max].
#[inline]
fn kids_value<T: Voxel>(
    kids: &[(&[T], Option<&[FineStats]>)],
    hx: bool,
    i: usize,
    acc: &mut [f64; 5],
) {
    let mut one = |v: T| {
        let x = v.to_f64();
        acc[0] += 1.0;
        acc[1] += x;
        acc[2] += x * x;
        acc[3] = if x < acc[3] { x } else { acc[3] };
        acc[4] = if x > acc[4] { x } else { acc[4] };
    };
    for (r, _) in kids {
        if hx {
            one(r[2 * i]);
            if let Some(&v) = r.get(2 * i + 1) {
                one(v);
            }
        } else {
            one(r[i]);
        }
    }
}

/// Merges one child row's statistics into its parents' (children without statistics are
/// level-0 voxels and stand for themselves).
fn merge_children<T: Voxel>(r: &[T], st: Option<&[FineStats]>, hx: bool, out: &mut [FineStats]) {
    let of = |k: usize| match st {
        Some(s) => s[k],
        None => FineStats::of_voxel(r[k]),
    };
    if !hx {
        for (k, o) in out.iter_mut().enumerate().take(r.len()) {
            o.merge(&of(k));
        }
        return;
    }
    for (i, o) in out.iter_mut().enumerate() {
        o.merge(&of(2 * i));
        if 2 * i + 1 < r.len() {
            o.merge(&of(2 * i + 1));
        }
    }
}

/// How the volume is cut to fit the memory budget.
#[derive(Clone, Debug)]
pub struct Plan {
    /// Top level of the column pyramids (`levels − 1` when the volume runs as one column).
    pub top: usize,
    /// Column rectangles in level-`top` brick coordinates (x range, y range).
    pub columns: Vec<[Range<u64>; 2]>,
    /// Estimated peak bytes of the pipeline.
    pub estimate: u64,
}

const STATS_BYTES: u64 = std::mem::size_of::<FineStats>() as u64;

/// Estimated bytes held by a column pyramid with a level-0 region of `wx × wy` voxels.
fn column_bytes(geo: &Geometry, top: usize, wx: u64, wy: u64, tsize: u64, ssize: u64) -> u64 {
    let win = (geo.core() + 2 * geo.ghost + 2) as u64;
    let mut total = 0u64;
    for l in 0..=top {
        let s = geo.levels[l].scale_log2;
        let area = wx.div_ceil(1 << s[0]) * wy.div_ceil(1 << s[1]);
        total += win * area * tsize;
        if l > 0 {
            total += 3 * area * STATS_BYTES;
        }
    }
    // read-ahead queue (core layers) and the conversion buffer
    total + (geo.core() as u64 + 2) * wx * wy * tsize + 8 * wx * wy * ssize
}

/// The working set [`plan`] keeps to (besides the per-thread brick buffers) when the budget
/// allows more and a plan fits this one. A larger one was slower, not faster: its buffers are
/// fresh pages, which the kernel must fault in and zero (docs/BENCHMARKS.md, "The planner's
/// working set": the ocean-like 1801×1197×80 f32 raw file in three columns estimated at
/// 802 MiB took 3.2–3.4 s, 2.0 s of it system time, against 2.3–2.6 s in six of 391 MiB,
/// alternated on the 2-core dev machine). Measured there only, on raw input.
pub const PREFERRED_WORKING_SET: u64 = 512 << 20;

/// Per-thread brick buffers [`plan_within`] counts, which grow with the thread count.
fn per_brick_bytes(geo: &Geometry, tsize: u64) -> u64 {
    (geo.brick_voxels() as u64) * (tsize + 1) * 4 * rayon::current_num_threads() as u64
}

/// Chooses the tiling for a memory budget. `tsize`: stored voxel bytes, `ssize`: source bytes.
/// Within [`PREFERRED_WORKING_SET`] (plus the per-thread buffers) when a plan fits it, else
/// within `memory`; for random-access sources only (each column reads its own z range: a
/// forward-decoding source would decode again, see `ingest::checked_plan`). Any tiling gives
/// the same voxels, and statistics equal to rounding (`tests/brick.rs`,
/// `memory_tiling_gives_identical_levels_and_statistics`).
pub fn plan(geo: &Geometry, memory: u64, tsize: u64, ssize: u64) -> Plan {
    // the share plan_within plans with is 15/16 of its budget
    let pref = (PREFERRED_WORKING_SET + per_brick_bytes(geo, tsize)) / 15 * 16;
    if memory > pref {
        let p = plan_within(geo, pref, tsize, ssize);
        if plan_fits(&p, pref) {
            return p;
        }
    }
    plan_within(geo, memory, tsize, ssize)
}

/// [`plan`] for exactly `memory`: one column (whole layers) when it fits, else the smallest
/// collector level and the widest columns that do.
pub fn plan_within(geo: &Geometry, memory: u64, tsize: u64, ssize: u64) -> Plan {
    let top_all = geo.levels.len() - 1;
    let whole = column_bytes(geo, top_all, geo.dims[0], geo.dims[1], tsize, ssize);
    // headroom for the allocator, the output writer and the per-thread brick buffers
    let budget = memory - memory / 16;
    let per_brick = per_brick_bytes(geo, tsize);
    if whole + per_brick <= budget {
        return Plan {
            top: top_all,
            columns: vec![[0..1, 0..1]],
            estimate: whole + per_brick,
        };
    }
    let core = geo.core() as u64;
    // the smallest `top` whose collector fits a quarter of the budget; then the widest bands
    for top in 0..top_all {
        let lv = &geo.levels[top];
        let collector = lv.voxel_count() * (tsize + STATS_BYTES);
        if collector > budget / 4 {
            continue;
        }
        let s = lv.scale_log2;
        let margin = [2u64 << s[0], 2u64 << s[1]];
        let span = [core << s[0], core << s[1]];
        let avail = budget - collector - per_brick.min(budget - collector);
        let fits = |gx: u64, gy: u64| {
            let wx = (gx * span[0] + 2 * margin[0]).min(geo.dims[0]);
            let wy = (gy * span[1] + 2 * margin[1]).min(geo.dims[1]);
            column_bytes(geo, top, wx, wy, tsize, ssize) <= avail
        };
        let (nbx, nby) = (lv.bricks[0], lv.bricks[1]);
        // prefer full rows in x (contiguous reads), as many bricks of y as fit
        let (gx, gy) = if fits(nbx, 1) {
            let mut gy = 1;
            while gy < nby && fits(nbx, gy + 1) {
                gy += 1;
            }
            (nbx, gy)
        } else if fits(1, 1) {
            let mut gx = 1;
            while gx < nbx && fits(gx + 1, 1) {
                gx += 1;
            }
            (gx, 1)
        } else {
            continue;
        };
        let mut columns = Vec::new();
        let mut y = 0;
        while y < nby {
            let mut x = 0;
            while x < nbx {
                columns.push([x..(x + gx).min(nbx), y..(y + gy).min(nby)]);
                x += gx;
            }
            y += gy;
        }
        let wx = (gx * span[0] + 2 * margin[0]).min(geo.dims[0]);
        let wy = (gy * span[1] + 2 * margin[1]).min(geo.dims[1]);
        let estimate = collector + column_bytes(geo, top, wx, wy, tsize, ssize) + per_brick;
        return Plan {
            top,
            columns,
            estimate,
        };
    }
    // nothing fits: run with the smallest columns at level 0 and say what it will take
    let lv = &geo.levels[0];
    let mut columns = Vec::new();
    for y in 0..lv.bricks[1] {
        for x in 0..lv.bricks[0] {
            columns.push([x..x + 1, y..y + 1]);
        }
    }
    let w = core + 4;
    let estimate = lv.voxel_count() * (tsize + STATS_BYTES)
        + column_bytes(geo, 0, w, w, tsize, ssize)
        + per_brick;
    Plan {
        top: 0,
        columns,
        estimate,
    }
}

/// Whether `plan` (made for `memory`) runs within it: its estimate within the share of the
/// budget that [`plan`] itself plans with (the rest is headroom for the allocator).
pub fn plan_fits(plan: &Plan, memory: u64) -> bool {
    plan.estimate <= memory - memory / 16
}

/// The smallest memory budget, in whole MiB, whose [`plan`] fits it ([`plan_fits`]), for the
/// error that refuses a smaller one. Not the estimate of the plan `plan` returns when nothing
/// fits (its level-0 fallback holds a whole level-0 collector and can be larger than the
/// budget that does fit by orders of magnitude), though that one counts where it fits.
/// Fitting is monotone in the budget (each fit test in `plan` compares a need that does not
/// depend on the budget with a share of it that grows with it), so a bisection finds the edge.
/// Like `plan`, it depends on the number of rayon threads (per-thread brick buffers).
pub fn min_memory(geo: &Geometry, tsize: u64, ssize: u64) -> u64 {
    const MIB: u64 = 1 << 20;
    let fits = |mib: u64| plan_fits(&plan(geo, mib * MIB, tsize, ssize), mib * MIB);
    let mut hi = 1u64;
    while !fits(hi) {
        if hi >= 1 << 40 {
            return hi * MIB; // 2^60 bytes: no budget anyone can give fits then
        }
        hi *= 2;
    }
    let mut lo = hi / 2; // does not fit (or is 0)
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if fits(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi * MIB
}

/// A source of level-0 layers for a region: fills `out` with layers `z` (x fastest) of the
/// region `x × y`, already converted to the stored type.
pub trait LayerSource<T>: Send {
    /// Reads layers `z` of region (`x`, `y`) into `out`.
    fn read(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [T],
    ) -> Result<(), String>;

    /// Layers `z` of rows `y` (whole rows in x), one buffer per layer, in place in a mapped
    /// file where the source's voxels need no conversion (the values [`LayerSource::read`]
    /// would give, bit for bit); `None` (the default) where they cannot be: use `read`.
    fn read_mapped(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
    ) -> Option<Result<Vec<LayerBuf<T>>, String>> {
        let _ = (z, y);
        None
    }
}

/// Errors of a pipeline run.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// Reading the source failed.
    #[error("{0}")]
    Source(String),
    /// Writing the output failed.
    #[error(transparent)]
    Format(#[from] volt_format::FormatError),
}

/// Runs the whole pipeline: every column, then the levels above the columns.
/// `progress(voxels)` is called with level-0 voxels read so far (regions include margins).
pub fn run<T: Voxel>(
    sink: &Sink<'_>,
    plan: &Plan,
    source: &mut dyn LayerSource<T>,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(), PipelineError> {
    let (tx, rx) = std::sync::mpsc::sync_channel::<Job>(2 * rayon::current_num_threads() + 2);
    *sink.jobs.lock().expect("job queue") = Some(tx);
    std::thread::scope(|s| {
        let writer = s.spawn(|| -> Result<(), volt_format::FormatError> {
            for j in rx {
                sink.writer
                    .write_brick(j.node, j.kind, j.codec, j.stats, j.bytes.bytes())?;
                sink.recycle(j.bytes);
            }
            Ok(())
        });
        let r = run_columns(sink, plan, source, progress);
        // closing the queue ends the writer once it has written what is queued
        sink.jobs.lock().expect("job queue").take();
        let w = writer.join().expect("writer thread");
        // the writer's error (a full disk, say) is the cause of any send failure: report it
        w?;
        r
    })
}

fn run_columns<T: Voxel>(
    sink: &Sink<'_>,
    plan: &Plan,
    source: &mut dyn LayerSource<T>,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(), PipelineError> {
    let geo = sink.geo;
    let pool: LayerPool<T> = Arc::new(Mutex::new(Vec::new()));
    let top_all = geo.levels.len() - 1;
    let core = geo.core() as u64;
    let whole = plan.top == top_all;
    let mut collector = (!whole).then(|| Collector::<T>::new(geo, plan.top));
    let mut done_voxels = 0u64;
    let mut pools: Option<Pools<T>> = None;
    for col in &plan.columns {
        let (region, own) = if whole {
            (
                [0..geo.dims[0], 0..geo.dims[1]],
                [0..geo.dims[0], 0..geo.dims[1]],
            )
        } else {
            let s = geo.levels[plan.top].scale_log2;
            let own = [0, 1].map(|a| {
                let lo = (col[a].start * core) << s[a];
                let hi = ((col[a].end * core) << s[a]).min(geo.dims[a]);
                lo..hi
            });
            let region = [0, 1].map(|a| {
                let m = 2u64 << s[a];
                own[a].start.saturating_sub(m)..(own[a].end + m).min(geo.dims[a])
            });
            (region, own)
        };
        let mut pyr = Pyramid::new(
            sink,
            0,
            plan.top,
            region.clone(),
            own,
            true,
            collector.as_mut(),
        )
        .with_pools(pools.take());
        // level-0 buffers are shared with the reader thread, across columns
        pyr.levels[0].pool = Some(pool.clone());
        let (nx, ny) = (
            region[0].end - region[0].start,
            region[1].end - region[1].start,
        );
        let area = (nx * ny) as usize;
        // Read ahead on a second thread so that I/O overlaps the averaging and bricking.
        let chunk = (core as usize / 4).max(1) as u64;
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Vec<Arc<LayerBuf<T>>>, String>>(4);
        // Layers in place (mapped) where each is one run of the file (whole rows) and most
        // layer buffers would be fresh, which is when mapping pays: the window and the
        // read-ahead hold half the volume's layers or more, so few buffers come back from the
        // pool warm (the f32 ocean: 80 layers), and the kernel would zero each fresh one.
        // Recycled buffers are cheaper than mapped pages (faults, 4 KiB TLB entries).
        let held = (core + 2 * geo.ghost as u64 + 2) + 5 * chunk;
        let dims_z = geo.dims[2];
        let whole_rows = region[0] == (0..geo.dims[0]) && 2 * held >= dims_z;
        let res: Result<(), PipelineError> = std::thread::scope(|s| {
            let reg = region.clone();
            let src = &mut *source;
            let pool = pool.clone();
            s.spawn(move || {
                let mut z = 0;
                while z < dims_z {
                    let n = chunk.min(dims_z - z);
                    let mapped = if whole_rows {
                        src.read_mapped(z..z + n, reg[1].clone())
                    } else {
                        None
                    };
                    if let Some(m) = mapped {
                        let msg = m.map(|v| v.into_iter().map(Arc::new).collect());
                        let failed = msg.is_err();
                        if tx.send(msg).is_err() || failed {
                            return;
                        }
                        z += n;
                        continue;
                    }
                    let mut layers = Vec::with_capacity(n as usize);
                    let mut r = Ok(());
                    for k in 0..n {
                        let reused = pool.lock().expect("layer pool").pop();
                        let mut buf = reuse(reused, area, T::default());
                        r = src.read(z + k..z + k + 1, reg[1].clone(), reg[0].clone(), &mut buf);
                        if r.is_err() {
                            break;
                        }
                        layers.push(Arc::new(LayerBuf::Owned(buf)));
                    }
                    let msg = r.map(|()| layers);
                    let failed = msg.is_err();
                    if tx.send(msg).is_err() || failed {
                        return;
                    }
                    z += n;
                }
            });
            let mut z = 0u64;
            for msg in rx {
                let layers = msg.map_err(PipelineError::Source)?;
                for l in layers {
                    pyr.push(0, z, l, None)?;
                    z += 1;
                    done_voxels += area as u64;
                    progress(done_voxels);
                }
            }
            if z != dims_z {
                return Err(PipelineError::Source(format!(
                    "source ended after {z} of {dims_z} layers"
                )));
            }
            pyr.finish()?;
            Ok(())
        });
        res?;
        pools = Some(pyr.into_pools());
    }
    // The columns' buffers are not needed above them.
    drop((pools, pool));
    if let Some(c) = collector {
        // The levels above the columns, from the collected level-`top` grid.
        let top = c.level;
        let d = c.dims;
        let mut pyr = Pyramid::<T>::new(
            sink,
            top,
            top_all,
            [0..d[0], 0..d[1]],
            [0..d[0], 0..d[1]],
            false,
            None,
        );
        let area = (d[0] * d[1]) as usize;
        for z in 0..d[2] {
            let r = z as usize * area..(z as usize + 1) * area;
            pyr.push(
                0,
                z,
                Arc::new(LayerBuf::Owned(c.vals[r.clone()].to_vec())),
                Some(Arc::new(c.stats[r].to_vec())),
            )?;
        }
        pyr.finish()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two-pass statistics of a list of valid values (the reference).
    fn reference(vals: &[f64]) -> FineStats {
        let n = vals.len() as f64;
        let mean = vals.iter().sum::<f64>() / n;
        FineStats {
            n,
            mean,
            m2: vals.iter().map(|v| (v - mean) * (v - mean)).sum(),
            min: vals.iter().cloned().fold(f64::INFINITY, f64::min),
            max: vals.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        }
    }

    /// Four rows of `w` pseudo-random u16 values (an LCG from `seed`).
    fn random_rows(mut seed: u64, w: usize) -> Vec<Vec<u16>> {
        let mut next = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as u16
        };
        (0..4).map(|_| (0..w).map(|_| next()).collect()).collect()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-12 * a.abs().max(b.abs()).max(1.0)
    }

    #[test]
    fn min_memory_is_the_edge_of_the_budgets_that_fit() {
        // plan's per-thread buffers depend on the pool: fix it, as --threads 2 would
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(min_memory_edges);
    }

    fn min_memory_edges() {
        const MIB: u64 = 1 << 20;
        // the ocean file (f32), and a 3000³ u8 volume that ingested within 1 GiB (BENCHMARKS)
        for (dims, tsize) in [
            ([1801, 1197, 80], 4),
            ([3000, 3000, 3000], 1),
            ([300, 200, 40], 4),
        ] {
            let geo = Geometry::new(dims, 64, 2).unwrap();
            let need = min_memory(&geo, tsize, tsize);
            assert_eq!(need % MIB, 0);
            assert!(
                plan_fits(&plan(&geo, need, tsize, tsize), need),
                "{dims:?}: {need}"
            );
            let below = need - MIB;
            assert!(
                !plan_fits(&plan(&geo, below, tsize, tsize), below),
                "{dims:?}: {need}"
            );
            // what the refusal used to quote: the fallback plan, far above the real need
            let fallback = plan(&geo, MIB, tsize, tsize).estimate;
            assert!(fallback > need, "{dims:?}: {fallback} vs {need}");
            if dims == [3000, 3000, 3000] {
                assert!(need <= 1 << 30 && fallback > 1 << 40, "{need} {fallback}");
            }
        }
    }

    #[test]
    fn plans_keep_to_the_preferred_working_set() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        pool.install(|| {
            const GIB: u64 = 1 << 30;
            // the ocean file: within 1 GiB alone the planner takes 3 columns of 802 MiB
            // (peak RSS 680 MiB), within the preferred set narrower ones
            let geo = Geometry::new([1801, 1197, 80], 64, 2).unwrap();
            let pref = (PREFERRED_WORKING_SET + per_brick_bytes(&geo, 4)) / 15 * 16;
            let wide = plan_within(&geo, GIB, 4, 4);
            assert!(plan_fits(&wide, GIB) && !plan_fits(&wide, pref), "{wide:?}");
            for memory in [pref + 1, GIB, 4 * GIB, 64 * GIB] {
                let p = plan(&geo, memory, 4, 4);
                assert!(plan_fits(&p, pref), "{memory}: {p:?}");
                assert!(p.columns.len() > wide.columns.len(), "{memory}: {p:?}");
                assert_eq!(p.estimate, plan_within(&geo, pref, 4, 4).estimate);
            }
            // a volume whose whole layers fit the preferred set still runs as one column
            let small = Geometry::new([300, 200, 40], 64, 2).unwrap();
            assert_eq!(plan(&small, GIB, 4, 4).top, small.levels.len() - 1);
            // one that needs more than the preferred set gets the budget
            let big = Geometry::new([3000, 3000, 3000], 64, 2).unwrap();
            let pref1 = (PREFERRED_WORKING_SET + per_brick_bytes(&big, 1)) / 15 * 16;
            assert!(min_memory(&big, 1, 1) > pref1);
            let p = plan(&big, GIB, 1, 1);
            assert!(
                plan_fits(&p, GIB) && !plan_fits(&p, pref1),
                "{}",
                p.estimate
            );
            assert_eq!(p.estimate, plan_within(&big, GIB, 1, 1).estimate);
        });
    }

    /// The row-by-row second pass that [`level0_two_pass`] replaced: its oracle, operation for
    /// operation.
    fn level0_stats<T: Voxel>(
        kids: &[(&[T], Option<&[FineStats]>)],
        hx: bool,
        sum: &[f64],
        cnt: &[u32],
        out: &mut [FineStats],
    ) {
        for ((o, &s), &c) in out.iter_mut().zip(sum).zip(cnt) {
            let n = c as f64;
            *o = FineStats {
                n,
                mean: if c > 0 { s / n } else { 0.0 },
                ..FineStats::EMPTY
            };
        }
        let add = |o: &mut FineStats, v: T| {
            let ok = !v.is_missing();
            let x = v.to_f64();
            let d = x - o.mean;
            o.m2 += if ok { d * d } else { 0.0 };
            // a comparison with the NaN of a missing voxel is false: it leaves min and max alone
            o.min = if x < o.min { x } else { o.min };
            o.max = if x > o.max { x } else { o.max };
        };
        for (r, _) in kids {
            if !hx {
                for (o, &v) in out.iter_mut().zip(r.iter()) {
                    add(o, v);
                }
                continue;
            }
            let pairs = (r.len() / 2).min(out.len());
            for (o, p) in out.iter_mut().zip(r.chunks_exact(2)) {
                add(o, p[0]);
                add(o, p[1]);
            }
            if pairs < out.len() {
                add(&mut out[pairs], r[2 * pairs]);
            }
        }
    }

    #[test]
    fn row_kernels_match_per_voxel_reference() {
        // odd row length: the last parent has one child in x
        let w: usize = 11;
        let rows = random_rows(12345, w);
        for hx in [true, false] {
            for nk in [1, 2, 4] {
                let kids: Vec<(&[u16], Option<&[FineStats]>)> =
                    rows[..nk].iter().map(|r| (&r[..], None)).collect();
                let np = if hx { w.div_ceil(2) } else { w };
                let mut vals = vec![0u16; np];
                let mut st = vec![FineStats::EMPTY; np];
                level0_exact(&kids, hx, &mut vals, &mut st);
                // the generic path (floats' two passes) on the same rows
                let (mut sum, mut cnt) = (vec![-0.0; np], vec![0u32; np]);
                for (r, _) in &kids {
                    sum_children(r, hx, &mut sum, &mut cnt);
                }
                let mut st2 = vec![FineStats::EMPTY; np];
                level0_stats(&kids, hx, &sum, &cnt, &mut st2);
                for i in 0..np {
                    let xs: Vec<usize> = if hx {
                        (2 * i..(2 * i + 2).min(w)).collect()
                    } else {
                        vec![i]
                    };
                    let kv: Vec<f64> = rows[..nk]
                        .iter()
                        .flat_map(|r| xs.iter().map(|&x| r[x] as f64))
                        .collect();
                    let want = reference(&kv);
                    let v = u16::from_f64(kv.iter().sum::<f64>() / kv.len() as f64);
                    assert_eq!(vals[i], v, "value of parent {i} (hx {hx}, {nk} rows)");
                    for s in [&st[i], &st2[i]] {
                        assert_eq!((s.n, s.min, s.max), (want.n, want.min, want.max));
                        assert!(
                            close(s.mean, want.mean) && close(s.m2, want.m2),
                            "{s:?} {want:?}"
                        );
                    }
                    assert_eq!(sum[i], kv.iter().sum::<f64>());
                }
            }
        }
    }

    #[test]
    fn exact_lanes_equal_the_per_parent_sums_bit_for_bit() {
        let w: usize = 77;
        let rows = random_rows(99, w);
        for hx in [true, false] {
            for nk in [1, 2, 4] {
                let kids: Vec<(&[u16], Option<&[FineStats]>)> =
                    rows[..nk].iter().map(|r| (&r[..], None)).collect();
                let np = if hx { w.div_ceil(2) } else { w };
                let mut vals = vec![0u16; np];
                let mut st = vec![FineStats::EMPTY; np];
                level0_exact(&kids, hx, &mut vals, &mut st);
                for i in 0..np {
                    let mut acc = [0.0, 0.0, 0.0, f64::INFINITY, f64::NEG_INFINITY];
                    kids_value(&kids, hx, i, &mut acc);
                    let [n, s, q, lo, hi] = acc;
                    let want = [n, s / n, (n * q - s * s) / n, lo, hi].map(f64::to_bits);
                    let o = &st[i];
                    let got = [o.n, o.mean, o.m2, o.min, o.max].map(f64::to_bits);
                    assert_eq!(got, want, "parent {i} (hx {hx}, {nk} rows)");
                    assert_eq!(vals[i], u16::from_f64(s / n));
                }
            }
        }
    }

    /// The per-parent two-pass kernel gives, bit for bit, what summing the child rows one by
    /// one and passing over them again gives: float children with missing ones (NaN, and a
    /// parent with none valid), huge and tiny values, odd widths, one, two and four rows, with
    /// and without halving x; and u16 children.
    #[test]
    fn two_pass_kernel_equals_the_row_passes_bit_for_bit() {
        fn check<T: Voxel>(rows: &[Vec<T>], w: usize) {
            for hx in [true, false] {
                for nk in [1, 2, 4] {
                    let kids: Vec<(&[T], Option<&[FineStats]>)> =
                        rows[..nk].iter().map(|r| (&r[..], None)).collect();
                    let np = if hx { w.div_ceil(2) } else { w };
                    let mut vals = vec![T::default(); np];
                    let mut st = vec![FineStats::EMPTY; np];
                    level0_two_pass(&kids, hx, &mut vals, &mut st);
                    let (mut sum, mut cnt) = (vec![-0.0; np], vec![0u32; np]);
                    for (r, _) in &kids {
                        sum_children(r, hx, &mut sum, &mut cnt);
                    }
                    let mut want = vec![FineStats::EMPTY; np];
                    level0_stats(&kids, hx, &sum, &cnt, &mut want);
                    for i in 0..np {
                        let bits =
                            |o: &FineStats| [o.n, o.mean, o.m2, o.min, o.max].map(f64::to_bits);
                        assert_eq!(
                            bits(&st[i]),
                            bits(&want[i]),
                            "parent {i} (hx {hx}, {nk} rows)"
                        );
                        let v = if cnt[i] == 0 {
                            T::missing()
                        } else {
                            T::from_f64(sum[i] / cnt[i] as f64)
                        };
                        assert_eq!(
                            vals[i].to_f64().to_bits(),
                            v.to_f64().to_bits(),
                            "value of parent {i} (hx {hx}, {nk} rows)"
                        );
                    }
                }
            }
        }
        for w in [1usize, 2, 11, 64, 77] {
            let ints = random_rows(7 + w as u64, w);
            check(&ints, w);
            let floats: Vec<Vec<f32>> = ints
                .iter()
                .enumerate()
                .map(|(j, r)| {
                    r.iter()
                        .enumerate()
                        .map(|(x, &v)| match (v % 7, x + j) {
                            (0, _) => f32::NAN,
                            // parent 2 (x 4, 5) has no valid child in any row
                            (_, _) if x / 2 == 2 && w > 5 => f32::NAN,
                            (1, _) => 3.0e38 * if v % 2 == 0 { 1.0 } else { -1.0 },
                            (2, _) => f32::from_bits(1 + v as u32),
                            _ => v as f32 * 0.37 - 9000.0,
                        })
                        .collect()
                })
                .collect();
            check(&floats, w);
        }
    }

    #[test]
    fn missing_children_drop_out_of_sums_and_statistics() {
        let r = [1.5f32, f32::NAN, f32::NAN, f32::NAN, -2.0, 4.0];
        let (mut sum, mut cnt) = (vec![-0.0; 3], vec![0u32; 3]);
        sum_children(&r, true, &mut sum, &mut cnt);
        assert_eq!(cnt, [1, 0, 2]);
        assert_eq!((sum[0], sum[2]), (1.5, 2.0));
        let kids = [(&r[..], None)];
        let mut st = vec![FineStats::EMPTY; 3];
        level0_stats(&kids, true, &sum, &cnt, &mut st);
        assert_eq!(
            (st[0].n, st[0].m2, st[0].min, st[0].max),
            (1.0, 0.0, 1.5, 1.5)
        );
        assert_eq!(
            (st[1].n, st[1].min, st[1].max),
            (0.0, f64::INFINITY, f64::NEG_INFINITY)
        );
        assert_eq!((st[2].n, st[2].mean, st[2].m2), (2.0, 1.0, 18.0));
    }

    #[test]
    fn merge_with_empty_is_exact_and_matches_two_pass() {
        let a = reference(&[3.25, -1.0, 7.5]);
        let mut m = FineStats::EMPTY;
        m.merge(&a);
        assert_eq!(
            (m.n, m.mean, m.m2, m.min, m.max),
            (a.n, a.mean, a.m2, a.min, a.max)
        );
        m.merge(&FineStats::EMPTY);
        assert_eq!(
            (m.n, m.mean, m.m2, m.min, m.max),
            (a.n, a.mean, a.m2, a.min, a.max)
        );
        let b = reference(&[1e6, 1e6 + 1.0]);
        m.merge(&b);
        let all = reference(&[3.25, -1.0, 7.5, 1e6, 1e6 + 1.0]);
        assert_eq!((m.n, m.min, m.max), (all.n, all.min, all.max));
        assert!(
            close(m.mean, all.mean) && close(m.m2, all.m2),
            "{m:?} {all:?}"
        );
        let mut e = FineStats::EMPTY;
        e.merge(&FineStats::EMPTY);
        assert_eq!((e.n, e.mean, e.m2), (0.0, 0.0, 0.0));
    }
}
