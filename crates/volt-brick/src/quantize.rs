//! `ingest --quantize u16|u8`: store float (or wide integer) data as 16- or 8-bit codes with a
//! linear map `value = code · scale + offset` recorded in the metadata (`quantization`, see
//! docs/FORMAT.md §4), which renderers apply when they decode a brick.
//!
//! # How
//! 1. **Range.** `scale` and `offset` come from the range `[lo, hi]` of the valid source
//!    values: either given (`--quantize-range LO,HI`: values outside are clamped, and the
//!    clamping counts in the reported error), or read by a first pass over the source (one
//!    sequential read of the input; compressed sources are decoded twice). For inputs too large
//!    to read twice, or to share one scale across several files (time steps), give the range.
//! 2. **Codes.** Valid codes are `0 ..= 2ⁿ − 2`: `lo` is code 0, `hi` is code `2ⁿ − 2`,
//!    `scale = (hi − lo) / (2ⁿ − 2)`, `offset = lo`, and a value becomes
//!    `round((clamp(v, lo, hi) − lo) / scale)`. The top code `2ⁿ − 1` is reserved for missing
//!    voxels ([`missing_code`]): no valid value is ever stored as it.
//! 3. **Missing voxels.** A missing source voxel (NaN, ±Inf, a `--missing` fill value, a
//!    masked voxel) becomes the missing code, and the file records it as
//!    `quantization.missing_code` (format 1.1, docs/FORMAT.md §7; header flag `MISSING_CODE`,
//!    which 1.0 readers refuse). The pipeline then runs over [`Coded8`]/[`Coded16`], for which
//!    the code is missing exactly where a float voxel is NaN: coarser voxels are the mean of
//!    their valid children and the missing code only where all children are missing; brick
//!    statistics, the valid fraction, the data errors and the value range leave it out;
//!    bricks with no valid voxel are empty (no payload); ghosts replicate it like any voxel.
//!    A volume without missing voxels gets no missing code and stays a 1.0 file (with
//!    `--quantize-range`, which skips the first pass, that is decided once the volume has been
//!    read: the code is reserved all the same).
//! 4. **Pyramid.** The codes are level 0; the ordinary pipeline builds the coarser levels by
//!    averaging codes (rounded to nearest, ties to even), exactly as for any integer volume,
//!    so `volt-brick verify` checks quantised files like any other (with the missing code as
//!    missing), and brick statistics (min, max, mean, errors) are in code units, like every
//!    stored value.
//! 5. **Error.** While converting, the largest `|dequantised − source|` over the valid
//!    level-0 voxels is kept and recorded as `quantization.max_error` (source units; at most
//!    `scale / 2` without clamping); the RMS error (valid voxels too), the number of clamped
//!    voxels and the reserved code go into `provenance.options.quantize`. `volt-brick info`
//!    shows all of them.
//!
//! # Limits
//! - The missing code is always the top code, so a volume gets `2ⁿ − 1` valid codes whether
//!   or not it has missing voxels (scale `(hi − lo) / (2ⁿ − 2)`).
//! - A file with missing voxels is format 1.1: readers of format 1.0 refuse it (they would
//!   read the code as the value `hi + scale`). Renderers of this version decode the missing
//!   code to NaN, so that it is drawn exactly like a missing float voxel.
//! - `volt-brick extract` writes the codes as stored, missing voxels as the missing code.

use std::ops::Range;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use volt_format::{DType, Geometry, Metadata, MissingPolicy, Provenance, Quantization, VoltWriter};

use crate::ingest::{normalise_fills, IngestError, IngestOptions, IngestReport};
use crate::input::VolumeSource;
use crate::pipeline::{self, LayerSource, Plan, Sink};
use crate::voxel::{Coded16, Coded8, Voxel};

/// What `--quantize` asks for.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantizeOptions {
    /// Stored type: [`DType::U8`] or [`DType::U16`].
    pub dtype: DType,
    /// Value range mapped onto the codes; `None`: the valid range of the source (first pass).
    pub range: Option<[f64; 2]>,
}

impl QuantizeOptions {
    /// Parses `--quantize u16|u8` and `--quantize-range LO,HI`.
    pub fn parse(dtype: &str, range: Option<&str>) -> Result<QuantizeOptions, String> {
        let dtype = match dtype {
            "u16" => DType::U16,
            "u8" => DType::U8,
            other => {
                return Err(format!(
                    "--quantize must be u16 or u8, got {other:?} (omit it to store the source type)"
                ))
            }
        };
        let range = match range {
            None => None,
            Some(r) => {
                let v: Vec<f64> = r
                    .split(',')
                    .map(|p| p.trim().parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| format!("--quantize-range must be LO,HI, got {r:?}"))?;
                match v[..] {
                    [lo, hi] if lo.is_finite() && hi.is_finite() && lo < hi => Some([lo, hi]),
                    _ => {
                        return Err(format!(
                        "--quantize-range must be two finite numbers LO,HI with LO < HI, got {r:?}"
                    ))
                    }
                }
            }
        };
        Ok(QuantizeOptions { dtype, range })
    }
}

/// The code reserved for missing voxels in a quantised file of `dtype`: its largest value
/// (`255` for `u8`, `65535` for `u16`). No valid value is ever stored as this code.
pub fn missing_code(dtype: DType) -> u64 {
    dtype.limits().1 as u64
}

/// The linear map of one quantisation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Map {
    /// `value = code · scale + offset`.
    pub scale: f64,
    /// Value of code 0.
    pub offset: f64,
    /// Largest valid code (`2ⁿ − 2`).
    pub top: f64,
    /// Upper end of the range (values above are clamped to it).
    pub hi: f64,
}

impl Map {
    /// The map of `[lo, hi]` onto codes `0 ..= 2ⁿ − 2` of `dtype`. A single value (`lo == hi`)
    /// is code 0 with scale 1 (the format wants a non-zero scale).
    pub fn new(lo: f64, hi: f64, dtype: DType) -> Map {
        let top = (missing_code(dtype) - 1) as f64;
        let scale = if hi > lo { (hi - lo) / top } else { 1.0 };
        Map {
            scale,
            offset: lo,
            top,
            hi: hi.max(lo),
        }
    }

    /// Code of a finite value (clamped to the range).
    #[inline]
    pub fn code(&self, v: f64) -> f64 {
        let c = ((v.clamp(self.offset, self.hi) - self.offset) / self.scale).round_ties_even();
        c.clamp(0.0, self.top)
    }

    /// Value of a code.
    #[inline]
    pub fn value(&self, code: f64) -> f64 {
        code * self.scale + self.offset
    }
}

/// Reads `z` layers of full rows from `src` as f64 (NaN for missing), calling `f` per value.
fn scan(
    src: &mut dyn VolumeSource,
    fills: &[f64],
    mut f: impl FnMut(f64),
) -> Result<(), IngestError> {
    let d = src.desc().clone();
    let layer = (d.dims[0] * d.dims[1]) as usize * d.dtype.size();
    let per = ((32usize << 20) / layer.max(1)).clamp(1, d.dims[2].max(1) as usize) as u64;
    let mut buf = Vec::new();
    let mut z = 0;
    while z < d.dims[2] {
        let n = per.min(d.dims[2] - z);
        buf.resize(layer * n as usize, 0);
        src.read_box(z..z + n, 0..d.dims[1], 0..d.dims[0], &mut buf)?;
        for i in 0..buf.len() / d.dtype.size() {
            f(source_value(d.dtype, &buf, i, fills));
        }
        z += n;
    }
    Ok(())
}

/// Voxel `i` of native-endian `bytes` of `dt` as f64, NaN when missing (NaN, ±Inf, a fill).
#[inline]
fn source_value(dt: DType, bytes: &[u8], i: usize, fills: &[f64]) -> f64 {
    let s = dt.size();
    let b = &bytes[i * s..i * s + s];
    let v = match dt {
        DType::U8 => b[0] as f64,
        DType::U16 => u16::from_ne_bytes([b[0], b[1]]) as f64,
        DType::I16 => i16::from_ne_bytes([b[0], b[1]]) as f64,
        DType::U32 => u32::from_ne_bytes([b[0], b[1], b[2], b[3]]) as f64,
        DType::F32 => f32::from_ne_bytes([b[0], b[1], b[2], b[3]]) as f64,
        DType::F64 => f64::from_ne_bytes(b.try_into().expect("8 bytes")),
    };
    if !v.is_finite() || fills.contains(&v) {
        f64::NAN
    } else {
        v
    }
}

/// Quantisation error totals over the converted level-0 voxels.
#[derive(Clone, Copy, Debug, Default)]
struct ErrTotals {
    max: f64,
    sumsq: f64,
    n: u64,
    clamped: u64,
}

/// The pipeline's layer source: source voxels → codes.
struct QuantSource {
    src: Box<dyn VolumeSource>,
    fills: Vec<f64>,
    map: Map,
    scratch: Vec<u8>,
    err: Mutex<ErrTotals>,
    saw_missing: AtomicBool,
}

impl<T: Voxel> LayerSource<T> for QuantSource {
    fn read(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [T],
    ) -> Result<(), String> {
        let dt = self.src.desc().dtype;
        self.scratch.resize(out.len() * dt.size(), 0);
        self.src
            .read_box(z, y, x, &mut self.scratch)
            .map_err(|e| e.to_string())?;
        let m = self.map;
        let mut e = ErrTotals::default();
        for (i, o) in out.iter_mut().enumerate() {
            let v = source_value(dt, &self.scratch, i, &self.fills);
            if v.is_nan() {
                // The missing code for [`Coded8`]/[`Coded16`]; a run over plain codes, which
                // the first pass found to have no missing voxel, is refused at the end.
                self.saw_missing.store(true, Ordering::Relaxed);
                *o = T::missing();
                continue;
            }
            let c = m.code(v);
            let d = (m.value(c) - v).abs();
            e.max = e.max.max(d);
            e.sumsq += d * d;
            e.n += 1;
            if v < m.offset || v > m.hi {
                e.clamped += 1;
            }
            *o = T::from_f64(c);
        }
        let mut t = self.err.lock().expect("error totals");
        t.max = t.max.max(e.max);
        t.sumsq += e.sumsq;
        t.n += e.n;
        t.clamped += e.clamped;
        Ok(())
    }
}

/// What a quantised ingest reports besides the [`IngestReport`].
#[derive(Clone, Debug, PartialEq)]
pub struct QuantizeReport {
    /// The map used.
    pub map: Map,
    /// Largest |dequantised − source| over the level-0 voxels, source units.
    pub max_error: f64,
    /// RMS of the same (voxels read twice at column margins count twice).
    pub rms_error: f64,
    /// Voxels clamped into `--quantize-range`.
    pub clamped: u64,
}

/// [`crate::ingest::ingest`] with `opts.quantize` set: the same pipeline over codes (see the
/// module documentation). Called by `ingest` itself.
pub fn ingest_quantized(
    mut src: Box<dyn VolumeSource>,
    out: &Path,
    opts: &IngestOptions,
    q: &QuantizeOptions,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<IngestReport, IngestError> {
    let start = Instant::now();
    let desc = src.desc().clone();
    let geo = Geometry::new(desc.dims, opts.brick, opts.ghost)?;
    let fills = normalise_fills(desc.dtype, &opts.fill_values);
    let stored = q.dtype;
    // missing voxels found by the first pass (none without one)
    let (lo, hi, first_pass_missing) = match q.range {
        Some([lo, hi]) => (lo, hi, None),
        None => {
            let (mut lo, mut hi, mut missing) = (f64::INFINITY, f64::NEG_INFINITY, 0u64);
            scan(&mut *src, &fills, |v| {
                if v.is_nan() {
                    missing += 1;
                } else {
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            })?;
            if lo > hi {
                // Every voxel missing: any map will do, no code but the missing one is used.
                (0.0, 0.0, Some(missing))
            } else {
                (lo, hi, Some(missing))
            }
        }
    };
    // Codes that can be missing unless the first pass found no missing voxel: then the plain
    // integer pipeline (and a 1.0 file, exactly as before the missing code existed).
    let coded = first_pass_missing != Some(0);
    let code = missing_code(stored) as i64;
    let map = Map::new(lo, hi, stored);
    let plan: Plan =
        crate::ingest::checked_plan(&geo, opts, stored, desc.dtype, src.random_access())?;
    let writer = VoltWriter::create(out, geo.clone(), stored, opts.overwrite)?.with_io(opts.io);
    let writer = if coded {
        writer.with_missing_code(code)?
    } else {
        writer
    };
    let sink = Sink::new(&geo, &writer, opts.codec);
    let mut qs = QuantSource {
        src,
        fills: fills.clone(),
        map,
        scratch: Vec::new(),
        err: Mutex::new(ErrTotals::default()),
        saw_missing: AtomicBool::new(false),
    };
    let total = geo.voxel_count();
    let prog = |done: u64| progress(done, total);
    let run = match (stored, coded) {
        (DType::U8, false) => pipeline::run::<u8>(&sink, &plan, &mut qs, &prog),
        (DType::U16, false) => pipeline::run::<u16>(&sink, &plan, &mut qs, &prog),
        (DType::U8, true) => pipeline::run::<Coded8>(&sink, &plan, &mut qs, &prog),
        (DType::U16, true) => pipeline::run::<Coded16>(&sink, &plan, &mut qs, &prog),
        (other, _) => {
            return Err(IngestError::Options(format!(
                "--quantize to {other} is not supported (u16 or u8)"
            )))
        }
    };
    run?;
    let saw_missing = qs.saw_missing.load(Ordering::Relaxed);
    if saw_missing && !coded {
        // The writer is dropped unfinished, which removes its temporary file.
        return Err(IngestError::Pipeline(
            "--quantize: the source changed between the two passes (the first found no \
             missing voxel, the second did); give --quantize-range to read it once"
                .into(),
        ));
    }
    let totals = sink.totals.into_inner().expect("totals");
    let e = qs.err.into_inner().expect("error totals");
    let rms = if e.n > 0 {
        (e.sumsq / e.n as f64).sqrt()
    } else {
        0.0
    };
    let mut recorded = opts.recorded.clone();
    let qjson = serde_json::json!({
        "dtype": stored.name(), "range": [lo, hi], "range_from": if q.range.is_some() { "option" } else { "data" },
        "scale": map.scale, "offset": map.offset, "missing_code": missing_code(stored),
        "max_error": e.max, "rms_error": rms, "clamped_voxels": e.clamped,
    });
    match recorded.as_object_mut() {
        Some(o) => {
            o.insert("quantize".into(), qjson);
        }
        None => recorded = serde_json::json!({ "quantize": qjson }),
    }
    let meta = Metadata {
        dims: desc.dims,
        source_dtype: desc.dtype,
        stored_dtype: stored,
        spacing: opts.spacing.or(desc.spacing).unwrap_or([1.0; 3]),
        origin: desc.origin.unwrap_or([0.0; 3]),
        brick_size: geo.brick,
        ghost: geo.ghost,
        levels: geo.levels.iter().map(|l| l.scale_log2).collect(),
        // The totals are codes; the range is of the stored (dequantised) values.
        value_range: (totals.valid > 0).then_some([map.value(totals.min), map.value(totals.max)]),
        valid_voxels: totals.valid,
        missing: MissingPolicy {
            nan: desc.dtype.is_float() || !fills.is_empty(),
            fill_values: fills,
        },
        quantization: Some(Quantization {
            scale: map.scale,
            offset: map.offset,
            max_error: e.max,
            // Only a volume with missing voxels needs it (and so format 1.1).
            missing_code: saw_missing.then_some(code),
        }),
        provenance: Provenance {
            source_name: desc.source_name.clone(),
            source_format: desc.format.to_string(),
            source_size: desc.source_size,
            tool: format!("volt-brick {}", env!("CARGO_PKG_VERSION")),
            options: recorded,
        },
        axes: qs.src.axes().cloned(),
    };
    let rep = writer.finish(&meta)?;
    Ok(IngestReport {
        meta,
        totals,
        plan,
        file_len: rep.file_len,
        seconds: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_round_trips_within_half_a_step() {
        for dt in [DType::U8, DType::U16] {
            let m = Map::new(-5.59, 30.27, dt);
            assert_eq!(m.code(-5.59), 0.0);
            assert_eq!(m.code(30.27), m.top);
            assert!(m.top < missing_code(dt) as f64);
            for k in 0..1000 {
                let v = -5.59 + 35.86 * k as f64 / 999.0;
                let back = m.value(m.code(v));
                assert!(
                    (back - v).abs() <= 0.5 * m.scale * (1.0 + 1e-9),
                    "{dt} {v} {back}"
                );
            }
            // clamped
            assert_eq!(m.code(-100.0), 0.0);
            assert_eq!(m.code(1e30), m.top);
        }
        let one = Map::new(3.0, 3.0, DType::U8);
        assert_eq!(one.scale, 1.0);
        assert_eq!(one.value(one.code(3.0)), 3.0);
    }

    #[test]
    fn parse_options() {
        let q = QuantizeOptions::parse("u8", Some("-2,30")).unwrap();
        assert_eq!(q.dtype, DType::U8);
        assert_eq!(q.range, Some([-2.0, 30.0]));
        assert!(QuantizeOptions::parse("u32", None).is_err());
        assert!(QuantizeOptions::parse("u16", Some("3,3")).is_err());
        assert!(QuantizeOptions::parse("u16", Some("nan,3")).is_err());
        assert!(QuantizeOptions::parse("u16", Some("1")).is_err());
    }
}
