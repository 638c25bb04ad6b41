//! `ingest`: from an opened [`VolumeSource`] to a finished `.volt` file.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;
use volt_format::{
    DType, Geometry, MappedFile, Metadata, MissingPolicy, Provenance, VoltWriter, WriteIo,
};

use crate::input::{InputError, VolumeSource};
use crate::pipeline::{
    self, CodecChoice, LayerBuf, LayerSource, PipelineError, Plan, Sink, Totals,
};
use crate::voxel::Voxel;

/// Options of one ingest run.
#[derive(Clone, Debug)]
pub struct IngestOptions {
    /// Stored brick edge (ghosts included).
    pub brick: u32,
    /// Ghost width.
    pub ghost: u32,
    /// Payload codec.
    pub codec: CodecChoice,
    /// Memory budget in bytes.
    pub memory: u64,
    /// Replace an existing output.
    pub overwrite: bool,
    /// How the output's payloads are written (direct I/O where possible, by default).
    pub io: WriteIo,
    /// Source values that mean "missing" (NaN always does for floats).
    pub fill_values: Vec<f64>,
    /// Voxel spacing (overrides the source's).
    pub spacing: Option<[f64; 3]>,
    /// Options to record in the provenance.
    pub recorded: serde_json::Value,
    /// Store as 8- or 16-bit codes (`--quantize`, see [`crate::quantize`]).
    pub quantize: Option<crate::quantize::QuantizeOptions>,
}

impl Default for IngestOptions {
    fn default() -> Self {
        IngestOptions {
            brick: 64,
            ghost: 2,
            codec: CodecChoice::None,
            memory: 1 << 30,
            overwrite: false,
            io: WriteIo::Auto,
            fill_values: Vec::new(),
            spacing: None,
            recorded: serde_json::Value::Null,
            quantize: None,
        }
    }
}

/// What an ingest run produced.
#[derive(Clone, Debug)]
pub struct IngestReport {
    /// The metadata written.
    pub meta: Metadata,
    /// Brick totals.
    pub totals: Totals,
    /// The tiling used.
    pub plan: Plan,
    /// Final file length.
    pub file_len: u64,
    /// Wall time in seconds.
    pub seconds: f64,
}

/// Errors of an ingest run.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// The source could not be read.
    #[error(transparent)]
    Input(#[from] InputError),
    /// The output could not be written, or the geometry is unusable.
    #[error(transparent)]
    Format(#[from] volt_format::FormatError),
    /// Reading or writing failed while streaming.
    #[error("{0}")]
    Pipeline(String),
    /// An option is unusable.
    #[error("{0}")]
    Options(String),
}

impl From<PipelineError> for IngestError {
    fn from(e: PipelineError) -> Self {
        match e {
            PipelineError::Format(f) => IngestError::Format(f),
            PipelineError::Source(s) => IngestError::Pipeline(s),
        }
    }
}

/// The stored type for a source type: integers with fill values become floats so that
/// missing can be NaN; everything else is stored as it comes.
pub fn stored_dtype(source: DType, has_fills: bool) -> DType {
    match (source, has_fills) {
        (DType::U32, true) => DType::F64,
        (d, true) if !d.is_float() => DType::F32,
        (d, _) => d,
    }
}

/// Fill values that can occur in `dt` (an integer fill outside the type's range, or with a
/// fraction, can never match and is dropped), in the source type's precision.
pub fn normalise_fills(dt: DType, fills: &[f64]) -> Vec<f64> {
    let (lo, hi) = dt.limits();
    fills
        .iter()
        .filter_map(|&f| match dt {
            DType::F32 => Some(f as f32 as f64),
            DType::F64 => Some(f),
            _ if f.fract() == 0.0 && f >= lo && f <= hi => Some(f),
            _ => None,
        })
        .collect()
}

struct Convert {
    src: Box<dyn VolumeSource>,
    fills: Vec<f64>,
    scratch: Vec<u8>,
}

fn conv<S: Voxel, T: Voxel>(bytes: &[u8], fills: &[f64], out: &mut [T]) {
    let ss = S::DTYPE.size();
    const CH: usize = 1 << 16;
    out.par_chunks_mut(CH)
        .zip(bytes.par_chunks(CH * ss))
        .for_each_init(Vec::new, |tmp, (o, b)| {
            tmp.clear();
            tmp.resize(o.len(), S::default());
            S::from_ne_bytes(b, tmp);
            for (d, &s) in o.iter_mut().zip(tmp.iter()) {
                *d = checked(s.to_f64(), fills);
            }
        });
}

/// A source value as stored: non-finite values (±Inf) and fill values become missing, as
/// they cannot be averaged.
#[inline]
fn checked<T: Voxel>(v: f64, fills: &[f64]) -> T {
    if !v.is_finite() || fills.contains(&v) {
        T::missing()
    } else {
        T::from_f64(v)
    }
}

/// Marks the missing values of voxels stored as they come, in place: non-finite values, and
/// the fill values `f`.
fn mark_missing<T: Voxel>(out: &mut [T], f: &[f64]) {
    out.par_chunks_mut(1 << 16).for_each(|o| {
        if f.is_empty() {
            for v in o {
                if !v.to_f64().is_finite() {
                    *v = T::missing();
                }
            }
        } else {
            for v in o {
                *v = checked(v.to_f64(), f);
            }
        }
    });
}

/// Whether [`mark_missing`] without fill values leaves `vals` as they are: every non-finite
/// value is already the missing marker, bit for bit.
fn already_marked<T: Voxel>(vals: &[T]) -> bool {
    let missing = T::missing();
    let m = bytemuck::bytes_of(&missing);
    vals.par_chunks(1 << 16).all(|c| {
        c.iter()
            .all(|v| v.to_f64().is_finite() || bytemuck::bytes_of(v) == m)
    })
}

impl<T: Voxel> LayerSource<T> for Convert {
    fn read_mapped(
        &mut self,
        z: std::ops::Range<u64>,
        y: std::ops::Range<u64>,
    ) -> Option<Result<Vec<LayerBuf<T>>, String>> {
        let d = self.src.desc();
        // Only with VOLT_INGEST_MAP=1: a mapped input that is truncated while the run reads it
        // kills the process (SIGBUS) where `read` reports which file ended where, so mapping
        // is for inputs known not to change (it saves the f32 ocean ~20 % of its CPU time).
        if d.dtype != T::DTYPE
            || !self.fills.is_empty()
            || std::env::var_os("VOLT_INGEST_MAP").is_none_or(|v| v != "1")
        {
            return None;
        }
        let size = std::mem::size_of::<T>() as u64;
        let [dx, dy, _] = d.dims;
        let area = usize::try_from(dx * (y.end - y.start)).ok()?;
        let len = area as u64 * size;
        let mut layers = Vec::with_capacity((z.end - z.start) as usize);
        let mut map: Option<(&std::path::Path, Arc<MappedFile>)> = None;
        for zi in z {
            let (path, off) = self.src.in_place((zi * dy + y.start) * dx * size, len)?;
            let m = match &map {
                Some((p, m)) if *p == path => m.clone(),
                // a file that cannot be mapped is read as before
                _ => {
                    let m = Arc::new(MappedFile::open(path).ok()?);
                    map = Some((path, m.clone()));
                    m
                }
            };
            let buf = LayerBuf::<T>::mapped(m, usize::try_from(off).ok()?, area)?;
            // Floats: non-finite values become the missing marker; a layer holding any other
            // non-finite value (±Inf, another NaN) is copied and marked as `read` would.
            if T::DTYPE.is_float() && !already_marked(&buf) {
                let mut v = buf.to_vec();
                mark_missing(&mut v, &[]);
                layers.push(LayerBuf::Owned(v));
            } else {
                layers.push(buf);
            }
        }
        Some(Ok(layers))
    }

    fn read(
        &mut self,
        z: std::ops::Range<u64>,
        y: std::ops::Range<u64>,
        x: std::ops::Range<u64>,
        out: &mut [T],
    ) -> Result<(), String> {
        let dt = self.src.desc().dtype;
        let f = &self.fills;
        if dt == T::DTYPE {
            // Stored as it comes: read straight into the layer, then mark missing values in
            // place (integers stored as themselves have none).
            self.src
                .read_box(z, y, x, bytemuck::cast_slice_mut(out))
                .map_err(|e| e.to_string())?;
            if dt.is_float() || !f.is_empty() {
                mark_missing(out, f);
            }
            return Ok(());
        }
        self.scratch.resize(out.len() * dt.size(), 0);
        self.src
            .read_box(z, y, x, &mut self.scratch)
            .map_err(|e| e.to_string())?;
        let b = &self.scratch;
        match dt {
            DType::U8 => conv::<u8, T>(b, f, out),
            DType::U16 => conv::<u16, T>(b, f, out),
            DType::I16 => conv::<i16, T>(b, f, out),
            DType::U32 => conv::<u32, T>(b, f, out),
            DType::F32 => conv::<f32, T>(b, f, out),
            DType::F64 => conv::<f64, T>(b, f, out),
        }
        Ok(())
    }
}

/// Ingests `src` into `out`. `progress(done, total)` counts level-0 voxels read.
pub fn ingest(
    src: Box<dyn VolumeSource>,
    out: &Path,
    opts: &IngestOptions,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<IngestReport, IngestError> {
    if let Some(q) = &opts.quantize {
        return crate::quantize::ingest_quantized(src, out, opts, q, progress);
    }
    let start = Instant::now();
    let desc = src.desc().clone();
    let geo = Geometry::new(desc.dims, opts.brick, opts.ghost)?;
    let fills = normalise_fills(desc.dtype, &opts.fill_values);
    let stored = stored_dtype(desc.dtype, !fills.is_empty());
    let plan = checked_plan(&geo, opts, stored, desc.dtype, src.random_access())?;
    let writer = VoltWriter::create(out, geo.clone(), stored, opts.overwrite)?.with_io(opts.io);
    let sink = Sink::new(&geo, &writer, opts.codec);
    let mut conv = Convert {
        src,
        fills: fills.clone(),
        scratch: Vec::new(),
    };
    let total: u64 = plan_voxels(&geo, &plan);
    let prog = |done: u64| progress(done, total);
    match stored {
        DType::U8 => pipeline::run::<u8>(&sink, &plan, &mut conv, &prog)?,
        DType::U16 => pipeline::run::<u16>(&sink, &plan, &mut conv, &prog)?,
        DType::I16 => pipeline::run::<i16>(&sink, &plan, &mut conv, &prog)?,
        DType::U32 => pipeline::run::<u32>(&sink, &plan, &mut conv, &prog)?,
        DType::F32 => pipeline::run::<f32>(&sink, &plan, &mut conv, &prog)?,
        DType::F64 => pipeline::run::<f64>(&sink, &plan, &mut conv, &prog)?,
    }
    let totals = sink.totals.into_inner().expect("totals");
    let meta = Metadata {
        dims: desc.dims,
        source_dtype: desc.dtype,
        stored_dtype: stored,
        spacing: opts.spacing.or(desc.spacing).unwrap_or([1.0; 3]),
        origin: desc.origin.unwrap_or([0.0; 3]),
        brick_size: geo.brick,
        ghost: geo.ghost,
        levels: geo.levels.iter().map(|l| l.scale_log2).collect(),
        value_range: (totals.valid > 0).then_some([totals.min, totals.max]),
        valid_voxels: totals.valid,
        missing: MissingPolicy {
            nan: desc.dtype.is_float() || !fills.is_empty(),
            fill_values: fills,
        },
        quantization: None,
        provenance: Provenance {
            source_name: desc.source_name.clone(),
            source_format: desc.format.to_string(),
            source_size: desc.source_size,
            tool: format!("volt-brick {}", env!("CARGO_PKG_VERSION")),
            options: opts.recorded.clone(),
        },
        axes: conv.src.axes().cloned(),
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

/// The tiling for `opts.memory`, or an error naming the memory the volume needs. Within
/// [`pipeline::PREFERRED_WORKING_SET`] only for a `random_access` source
/// ([`crate::input::VolumeSource::random_access`]): a forward-decoding one would decode its
/// stream once more for every extra column.
pub(crate) fn checked_plan(
    geo: &Geometry,
    opts: &IngestOptions,
    stored: DType,
    source: DType,
    random_access: bool,
) -> Result<Plan, IngestError> {
    let (tsize, ssize) = (stored.size() as u64, source.size() as u64);
    let plan = if random_access {
        pipeline::plan(geo, opts.memory, tsize, ssize)
    } else {
        pipeline::plan_within(geo, opts.memory, tsize, ssize)
    };
    if !pipeline::plan_fits(&plan, opts.memory) {
        let need = pipeline::min_memory(geo, tsize, ssize);
        return Err(IngestError::Options(format!(
            "memory budget {} is too small for this volume and brick size: the smallest that \
             fits with {} threads is {} (--memory {}M; or fewer --threads, or a smaller --brick)",
            crate::units::format_bytes(opts.memory),
            rayon::current_num_threads(),
            crate::units::format_bytes(need),
            need >> 20
        )));
    }
    Ok(plan)
}

/// Level-0 voxels the plan reads (margins included).
fn plan_voxels(geo: &Geometry, plan: &Plan) -> u64 {
    if plan.top == geo.levels.len() - 1 {
        return geo.voxel_count();
    }
    let s = geo.levels[plan.top].scale_log2;
    let core = geo.core() as u64;
    plan.columns
        .iter()
        .map(|c| {
            let w = [0, 1].map(|a| {
                let m = 2u64 << s[a];
                let lo = ((c[a].start * core) << s[a]).saturating_sub(m);
                let hi = (((c[a].end * core) << s[a]) + m).min(geo.dims[a]);
                hi - lo
            });
            w[0] * w[1] * geo.dims[2]
        })
        .sum()
}
