//! VTK XML parallel image data (`.pvti`, `<VTKFile type="PImageData">`): what ParaView and
//! VTK's `vtkXMLPImageDataWriter` write for an image saved in parallel. The `.pvti` names the
//! whole image's extent, its point arrays and one `.vti` file per piece (`<Piece Extent=…
//! Source=…/>`, relative to the `.pvti`); neighbouring pieces share the points of their common
//! face (VTK writes each such point in both). Read as one volume: each box comes from the
//! pieces it meets, each piece read as its own `.vti` (vti.rs), in any of its storage modes.
//!
//! Checked at open, from the extents alone: the pieces together cover the whole extent (the
//! first point no piece holds is named), and hold it at most [`OVERLAP_CAP`] times over; then
//! every piece file is a `.vti` of the `.pvti`'s type and of the extent it says. Pieces are
//! opened again as reads need them, a bounded number at a time (`OPEN_MIN`, `OPEN_MAX`).

use std::collections::VecDeque;
use std::ops::Range;
use std::path::Path;

use super::vti::{self, ParallelSpec};
use super::{
    check_box, layout, stream, Endian, InputError, OpenOptions, Overrides, VolumeDesc, VolumeSource,
};

/// Piece files kept open at once at least and at most: twice as many as meet one z-plane of the
/// image (a slab read in z order meets the pieces of at most two such planes), so that pieces
/// that decode forward (compressed, base64, text) are not reopened, and decoded again from
/// their start, within a slab. Each holds a file handle and, compressed, a few decoded layers
/// within an equal share of the one-source cache budget `stream::CACHE_BYTES`; the others are
/// reopened when a read needs them.
const OPEN_MIN: usize = 64;
const OPEN_MAX: usize = 512;

/// A piece's read buffer (a single input's is `stream::READ_BUFFER`, 256 KiB): what an open
/// piece that decodes forward holds, with its decoder's own state, is what many open pieces
/// add to the memory the ingest budget does not see (measured: about 0.6 MB a piece with the
/// single input's buffer, docs/BENCHMARKS.md).
const PIECE_READ_BUFFER: usize = 32 * 1024;

/// Pieces a `.pvti` may list (a run on a quarter of a million ranks).
pub(crate) const MAX_PIECES: usize = 1 << 18;

/// How many times the image's points the pieces may hold together: they share faces and may
/// carry ghost layers (GhostLevel), but a list that names the same file over and over would
/// otherwise be read as often.
const OVERLAP_CAP: u128 = 16;

/// Elementary cells of the pieces' grid beyond which the coverage check refuses the layout
/// (pieces in a grid of P make about 8·P, far below this for any P up to MAX_PIECES; one byte
/// each, for the check only).
const COVER_CAP: u64 = 1 << 24;

struct Piece {
    /// Its box of the volume (point indices from the whole extent's first point), half-open.
    boxes: [Range<u64>; 3],
    extent: [i64; 6],
    source: std::path::PathBuf,
    line: usize,
    src: Option<Box<dyn VolumeSource>>,
}

/// The pieces of a `.pvti` as one volume.
pub(crate) struct ParallelSource {
    desc: VolumeDesc,
    pieces: Vec<Piece>,
    opts: OpenOptions,
    /// Open pieces, least recently used first, and how many may be.
    lru: VecDeque<usize>,
    open_cap: usize,
    /// The point array each piece is read for.
    array: String,
    random: bool,
    scratch: Vec<u8>,
}

/// Opens the `.pvti` at `path` that [`vti::parse_any`] read as `spec`.
pub(crate) fn open(
    path: &Path,
    spec: ParallelSpec,
    ov: &Overrides,
    opts: &OpenOptions,
) -> Result<Box<dyn VolumeSource>, InputError> {
    open_capped(path, spec, ov, opts, None)
}

/// [`open`] with at most `cap` pieces open at once (tests: the reopening path).
pub(crate) fn open_capped(
    path: &Path,
    spec: ParallelSpec,
    ov: &Overrides,
    opts: &OpenOptions,
    cap: Option<usize>,
) -> Result<Box<dyn VolumeSource>, InputError> {
    let refuse = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    super::refuse_data_flags(path, ov, "a .pvti: its pieces describe their own data")?;
    if spec.pieces.len() > MAX_PIECES {
        return Err(refuse(format!(
            "{} pieces: more than the {MAX_PIECES} a .pvti may name",
            spec.pieces.len()
        )));
    }
    let w = spec.whole;
    let dims: [u64; 3] = std::array::from_fn(|a| (w[2 * a + 1] - w[2 * a]) as u64 + 1);
    layout::data_bytes(path, dims, spec.dtype)?;
    let ParallelSpec {
        pieces: listed,
        array,
        ..
    } = spec.clone();
    let pieces: Vec<Piece> = listed
        .into_iter()
        .map(|p| Piece {
            boxes: std::array::from_fn(|a| {
                (p.extent[2 * a] - w[2 * a]) as u64..(p.extent[2 * a + 1] - w[2 * a]) as u64 + 1
            }),
            extent: p.extent,
            source: p.source,
            line: p.line,
            src: None,
        })
        .collect();
    // From the extents alone, before any piece file is opened.
    let held: u128 = pieces
        .iter()
        .map(|p| {
            p.boxes
                .iter()
                .map(|r| u128::from(r.end - r.start))
                .product::<u128>()
        })
        .sum();
    let points: u128 = dims.iter().map(|&d| u128::from(d)).product();
    if held > OVERLAP_CAP * points {
        return Err(refuse(format!(
            "the {} pieces hold {held} points of an image of {points}: more than {OVERLAP_CAP} \
             times over (pieces listed again and again?)",
            pieces.len()
        )));
    }
    if let Some(at) = uncovered(dims, &pieces).map_err(refuse)? {
        return Err(refuse(format!(
            "no piece holds point {:?} (index {at:?} of the WholeExtent {w:?}): the pieces \
             do not cover the image",
            std::array::from_fn::<i64, 3, _>(|a| w[2 * a] + at[a] as i64)
        )));
    }
    let mut notes: Vec<String> = Vec::new();
    let mut random = true;
    let mut sizes: std::collections::HashMap<std::path::PathBuf, u64> = Default::default();
    for p in &pieces {
        let src = open_piece(path, &spec, p, opts)?;
        random &= src.random_access();
        sizes.insert(p.source.clone(), src.desc().source_size);
        for n in &src.desc().notes {
            // Each piece file names its part of the whole image: expected here.
            if !n.contains("(a .pvti piece)") && !notes.contains(n) {
                notes.push(n.clone());
            }
        }
    }
    let spacing = ov.spacing.or(spec.spacing);
    let desc = VolumeDesc {
        dims,
        dtype: spec.dtype,
        endian: Endian::NATIVE,
        spacing,
        origin: vti::first_point(spec.origin, &w, spacing),
        format: "pvti",
        source_name: path.display().to_string(),
        source_size: sizes.values().fold(0u64, |a, &b| a.saturating_add(b)),
        notes,
    };
    let open_cap = cap.unwrap_or_else(|| (2 * plane_width(&pieces)).clamp(OPEN_MIN, OPEN_MAX));
    Ok(Box::new(ParallelSource {
        desc,
        pieces,
        opts: *opts,
        lru: VecDeque::new(),
        open_cap: open_cap.max(1),
        array,
        random,
        scratch: Vec::new(),
    }))
}

/// The most pieces that meet one z-plane of the image.
fn plane_width(pieces: &[Piece]) -> usize {
    // +1 at a piece's first plane, −1 past its last; ends before starts at the same plane.
    let mut events: Vec<(u64, i64)> = pieces
        .iter()
        .flat_map(|p| [(p.boxes[2].start, 1), (p.boxes[2].end, -1)])
        .collect();
    events.sort_unstable();
    let (mut now, mut most) = (0i64, 0i64);
    for (_, d) in events {
        now += d;
        most = most.max(now);
    }
    most as usize
}

/// Piece `p` opened as a `.vti` and checked against what the `.pvti` says of it.
fn open_piece(
    path: &Path,
    spec: &ParallelSpec,
    p: &Piece,
    opts: &OpenOptions,
) -> Result<Box<dyn VolumeSource>, InputError> {
    let bad = |message: String| InputError::Invalid {
        path: path.to_path_buf(),
        message: format!(
            "piece on line {} ({}): {message}",
            p.line,
            p.source.display()
        ),
    };
    let (layout, extent) =
        vti::parse_piece(&p.source, &spec.array).map_err(|e| bad(e.to_string()))?;
    let src = layout::build(layout, opts).map_err(|e| bad(e.to_string()))?;
    let d = src.desc();
    if d.dtype != spec.dtype {
        return Err(bad(format!(
            "holds {} voxels where the .pvti's {:?} is {}",
            d.dtype, spec.array, spec.dtype
        )));
    }
    if extent != p.extent {
        return Err(bad(format!(
            "holds the extent {extent:?} where the .pvti says {:?}",
            p.extent
        )));
    }
    Ok(src)
}

/// The first point (x fastest) that no piece covers, if any: over the grid of the pieces'
/// box boundaries, each cell of which is wholly inside or outside each piece.
fn uncovered(dims: [u64; 3], pieces: &[Piece]) -> Result<Option<[u64; 3]>, String> {
    let cuts: Vec<Vec<u64>> = (0..3)
        .map(|a| {
            let mut c: Vec<u64> = [0, dims[a]]
                .into_iter()
                .chain(
                    pieces
                        .iter()
                        .flat_map(|p| [p.boxes[a].start, p.boxes[a].end]),
                )
                .collect();
            c.sort_unstable();
            c.dedup();
            c
        })
        .collect();
    let n: [usize; 3] = std::array::from_fn(|a| cuts[a].len() - 1);
    let cells = n.iter().map(|&v| v as u64).product::<u64>();
    if cells > COVER_CAP {
        return Err(format!(
            "the {} pieces cut the image into {cells} boxes, too many to check that they cover \
             it (pieces in a grid make about 8 a piece)",
            pieces.len()
        ));
    }
    let mut covered = vec![false; cells as usize];
    let at = |a: usize, v: u64| cuts[a].binary_search(&v).expect("a cut");
    for p in pieces {
        let r: [Range<usize>; 3] =
            std::array::from_fn(|a| at(a, p.boxes[a].start)..at(a, p.boxes[a].end));
        for k in r[2].clone() {
            for j in r[1].clone() {
                let row = (k * n[1] + j) * n[0];
                covered[row + r[0].start..row + r[0].end].fill(true);
            }
        }
    }
    Ok(covered.iter().position(|c| !c).map(|i| {
        let (x, y, z) = (i % n[0], (i / n[0]) % n[1], i / (n[0] * n[1]));
        [cuts[0][x], cuts[1][y], cuts[2][z]]
    }))
}

impl ParallelSource {
    /// Piece i's source, reopened if it was closed (closing the least recently used beyond
    /// `open_cap`).
    fn piece(&mut self, i: usize) -> Result<&mut Box<dyn VolumeSource>, InputError> {
        if self.pieces[i].src.is_some() {
            if let Some(pos) = self.lru.iter().position(|&j| j == i) {
                self.lru.remove(pos);
            }
        } else {
            if self.lru.len() >= self.open_cap {
                if let Some(old) = self.lru.pop_front() {
                    self.pieces[old].src = None;
                }
            }
            let (layout, _) = vti::parse_piece(&self.pieces[i].source, &self.array)?;
            let budget = stream::Budget {
                cache_bytes: stream::CACHE_BYTES / self.pieces.len().clamp(1, self.open_cap) as u64,
                read_buffer: PIECE_READ_BUFFER,
            };
            self.pieces[i].src = Some(layout::build_with_budget(layout, &self.opts, budget)?);
        }
        self.lru.push_back(i);
        Ok(self.pieces[i].src.as_mut().expect("opened above"))
    }
}

impl VolumeSource for ParallelSource {
    fn desc(&self) -> &VolumeDesc {
        &self.desc
    }

    fn read_box(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [u8],
    ) -> Result<(), InputError> {
        let (_, ny, nx) = check_box(&self.desc, &z, &y, &x, out.len())?;
        let bs = self.desc.dtype.size();
        let want = [x, y, z];
        // Byte offset in `out` of point (x, y, z) of the box.
        let at = |x: u64, y: u64, z: u64| {
            (((z - want[2].start) as usize * ny + (y - want[1].start) as usize) * nx
                + (x - want[0].start) as usize)
                * bs
        };
        for i in 0..self.pieces.len() {
            let b = &self.pieces[i].boxes;
            let inter: [Range<u64>; 3] =
                std::array::from_fn(|a| want[a].start.max(b[a].start)..want[a].end.min(b[a].end));
            if inter.iter().any(|r| r.start >= r.end) {
                continue;
            }
            let lo: [u64; 3] = std::array::from_fn(|a| b[a].start);
            let [lx, ly, lz]: [Range<u64>; 3] =
                std::array::from_fn(|a| inter[a].start - lo[a]..inter[a].end - lo[a]);
            let (x0, x1) = (inter[0].start, inter[0].end);
            let (y0, y1) = (inter[1].start, inter[1].end);
            if inter[0] == want[0] && inter[1] == want[1] {
                // Whole layers of the box: one read straight into `out`.
                let (z0, z1) = (inter[2].start, inter[2].end);
                let dst = &mut out[at(x0, y0, z0)..at(x0, y0, z1)];
                self.piece(i)?.read_box(lz, ly, lx, dst)?;
                continue;
            }
            // Layer by layer, so that no buffer exceeds a layer of the piece: rows straight
            // into `out` where they are whole rows of the box, else through `scratch`.
            let row = (x1 - x0) as usize * bs;
            let mut scratch = std::mem::take(&mut self.scratch);
            let whole_rows = inter[0] == want[0];
            if !whole_rows {
                scratch.resize(row * (y1 - y0) as usize, 0);
            }
            let mut result = Ok(());
            for zz in inter[2].clone() {
                let lzz = zz - lo[2]..zz - lo[2] + 1;
                let src = match self.piece(i) {
                    Ok(s) => s,
                    Err(e) => {
                        result = Err(e);
                        break;
                    }
                };
                if whole_rows {
                    let dst = &mut out[at(x0, y0, zz)..at(x0, y1, zz)];
                    if let Err(e) = src.read_box(lzz, ly.clone(), lx.clone(), dst) {
                        result = Err(e);
                        break;
                    }
                    continue;
                }
                if let Err(e) = src.read_box(lzz, ly.clone(), lx.clone(), &mut scratch) {
                    result = Err(e);
                    break;
                }
                for (yy, r) in (y0..y1).zip(scratch.chunks_exact(row)) {
                    let d = at(x0, yy, zz);
                    out[d..d + row].copy_from_slice(r);
                }
            }
            self.scratch = scratch;
            result?;
        }
        Ok(())
    }

    fn random_access(&self) -> bool {
        self.random
    }
}
