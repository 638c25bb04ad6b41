//! Procedural volumes, generated layer by layer so that 1024³–4096³ test volumes need no raw
//! file on disk. Each kind has analytic structure that tests and benchmarks rely on.

use std::ops::Range;

use rayon::prelude::*;
use volt_format::DType;

use crate::input::{Endian, InputError, VolumeDesc, VolumeSource};

/// Kinds of synthetic volume.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SynthKind {
    /// Ocean-like temperature: warm surface, cold deep water, NaN land and sea floor from a
    /// procedural bathymetry. z = 0 is the deepest layer (up is up).
    Ocean,
    /// Linear ramp `x + y + z + 1.5` at voxel centres (exactly representable averages).
    Ramp,
    /// Soft-edged spheres at seeded positions.
    Spheres,
    /// Fractal value noise in [0, 1].
    Noise,
    /// Constant 1 everywhere (homogeneous slab).
    Constant,
}

impl SynthKind {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            SynthKind::Ocean => "ocean",
            SynthKind::Ramp => "ramp",
            SynthKind::Spheres => "spheres",
            SynthKind::Noise => "noise",
            SynthKind::Constant => "constant",
        }
    }
}

/// A procedural [`VolumeSource`].
pub struct Synth {
    kind: SynthKind,
    seed: u64,
    desc: VolumeDesc,
    spheres: Vec<([f64; 4], f64)>,
}

#[inline]
fn hash(mut x: u64) -> u64 {
    // splitmix64 finaliser: cheap and well mixed, so lattice noise has no visible pattern
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

#[inline]
fn lattice(seed: u64, i: i64, j: i64, k: i64) -> f64 {
    let h = hash(seed ^ hash((i as u64) ^ hash((j as u64) ^ hash(k as u64))));
    (h >> 11) as f64 / (1u64 << 53) as f64
}

fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// Value noise in [0, 1] at `p` (lattice spacing 1).
fn value_noise(seed: u64, p: [f64; 3]) -> f64 {
    let f = p.map(f64::floor);
    let t = [0, 1, 2].map(|a| smooth(p[a] - f[a]));
    let (i, j, k) = (f[0] as i64, f[1] as i64, f[2] as i64);
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { t[0] } else { 1.0 - t[0] })
                    * (if dy == 1 { t[1] } else { 1.0 - t[1] })
                    * (if dz == 1 { t[2] } else { 1.0 - t[2] });
                acc += w * lattice(seed, i + dx, j + dy, k + dz);
            }
        }
    }
    acc
}

fn fbm(seed: u64, p: [f64; 3], octaves: u32) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 0.5, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value_noise(seed.wrapping_add(o as u64), p.map(|c| c * f));
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

impl Synth {
    /// A synthetic volume of `dims` voxels stored as `dtype`.
    pub fn new(
        kind: SynthKind,
        dims: [u64; 3],
        dtype: DType,
        seed: u64,
    ) -> Result<Synth, InputError> {
        let mut spheres = Vec::new();
        if kind == SynthKind::Spheres {
            for s in 0..12u64 {
                let r = |k: u64| lattice(seed, s as i64, k as i64, 7);
                let c = [
                    r(0) * dims[0] as f64,
                    r(1) * dims[1] as f64,
                    r(2) * dims[2] as f64,
                    0.0,
                ];
                let m = dims.iter().copied().min().unwrap_or(1) as f64;
                spheres.push((c, (0.08 + 0.17 * r(3)) * m));
            }
        }
        Ok(Synth {
            kind,
            seed,
            desc: VolumeDesc {
                dims,
                dtype,
                endian: Endian::Little,
                spacing: Some([1.0; 3]),
                origin: None,
                format: "synth",
                source_name: format!("synth:{} seed={seed}", kind.name()),
                source_size: 0,
                notes: Vec::new(),
            },
            spheres,
        })
    }

    /// Value in [0, 1] (or NaN for missing; the ramp is unnormalised for float types).
    fn value(&self, x: u64, y: u64, z: u64, column: Option<(f64, f64)>) -> f64 {
        let d = self.desc.dims;
        let c = [x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5];
        match self.kind {
            SynthKind::Ramp => c[0] + c[1] + c[2],
            SynthKind::Constant => 1.0,
            SynthKind::Noise => {
                let scale = 16.0 / d.iter().copied().max().unwrap_or(1) as f64;
                fbm(self.seed, c.map(|v| v * scale * 4.0), 4)
            }
            SynthKind::Spheres => {
                let mut v: f64 = 0.0;
                for (s, r) in &self.spheres {
                    let dd =
                        ((c[0] - s[0]).powi(2) + (c[1] - s[1]).powi(2) + (c[2] - s[2]).powi(2))
                            .sqrt();
                    let e = (1.0 - dd / r).clamp(0.0, 1.0);
                    v = v.max(smooth(e));
                }
                v
            }
            SynthKind::Ocean => {
                let (floor, lat) = column.expect("ocean columns");
                // depth fraction: 0 at the surface (top layer), 1 at the deepest layer
                let depth = 1.0 - c[2] / d[2] as f64;
                if depth > floor {
                    return f64::NAN;
                }
                let surface = 28.0 * lat.cos().powi(2) - 1.5;
                let t = -1.0 + (surface + 1.0) * (-depth * 6.0).exp();
                let eddy = 1.5
                    * (fbm(self.seed ^ 0xE, c.map(|v| v / 24.0), 3) - 0.5)
                    * (-depth * 3.0).exp();
                t + eddy
            }
        }
    }

    /// Ocean floor depth fraction (values ≤ 0 are land) and latitude of column (x, y).
    fn column(&self, x: u64, y: u64) -> (f64, f64) {
        let d = self.desc.dims;
        let u = (x as f64 + 0.5) / d[0] as f64;
        let v = (y as f64 + 0.5) / d[1] as f64;
        let lat = (v - 0.5) * std::f64::consts::PI * 0.9;
        let n = fbm(self.seed ^ 0xB, [u * 6.0, v * 4.0, 0.0], 5);
        // continents where the noise is low; shelves and basins elsewhere
        let floor = ((n - 0.42) * 3.5).clamp(-1.0, 1.0);
        (if floor <= 0.0 { -1.0 } else { floor.sqrt() }, lat)
    }

    fn encode(&self, v: f64, out: &mut [u8]) {
        let dt = self.desc.dtype;
        let scaled = |max: f64| {
            if self.kind == SynthKind::Ramp {
                v
            } else {
                v * max
            }
        };
        match dt {
            DType::U8 => out[0] = scaled(255.0).round().clamp(0.0, 255.0) as u8,
            DType::U16 => out.copy_from_slice(
                &(scaled(65535.0).round().clamp(0.0, 65535.0) as u16).to_ne_bytes(),
            ),
            DType::I16 => out.copy_from_slice(
                &(scaled(32767.0).round().clamp(-32768.0, 32767.0) as i16).to_ne_bytes(),
            ),
            DType::U32 => out.copy_from_slice(
                &(scaled(1e6).round().clamp(0.0, u32::MAX as f64) as u32).to_ne_bytes(),
            ),
            DType::F32 => out.copy_from_slice(&(v as f32).to_ne_bytes()),
            DType::F64 => out.copy_from_slice(&v.to_ne_bytes()),
        }
    }
}

impl VolumeSource for Synth {
    fn desc(&self) -> &VolumeDesc {
        &self.desc
    }

    fn random_access(&self) -> bool {
        true
    }

    fn read_box(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [u8],
    ) -> Result<(), InputError> {
        let s = self.desc.dtype.size();
        let nx = (x.end - x.start) as usize;
        let ny = (y.end - y.start) as usize;
        let cols: Option<Vec<(f64, f64)>> = (self.kind == SynthKind::Ocean).then(|| {
            (0..ny * nx)
                .into_par_iter()
                .map(|i| self.column(x.start + (i % nx) as u64, y.start + (i / nx) as u64))
                .collect()
        });
        let this = &*self;
        out.par_chunks_mut(nx * s).enumerate().for_each(|(r, row)| {
            let zz = z.start + (r / ny) as u64;
            let yy = y.start + (r % ny) as u64;
            for (i, o) in row.chunks_exact_mut(s).enumerate() {
                let col = cols.as_ref().map(|c| c[(r % ny) * nx + i]);
                let v = this.value(x.start + i as u64, yy, zz, col);
                this.encode(v, o);
            }
        });
        Ok(())
    }
}
