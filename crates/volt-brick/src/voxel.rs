//! The stored voxel types, generic so that each pipeline is monomorphised per type.

use volt_format::DType;

/// A stored voxel value.
pub trait Voxel:
    Copy + Send + Sync + PartialEq + Default + std::fmt::Debug + bytemuck::Pod + 'static
{
    /// The format's name for the type.
    const DTYPE: DType;
    /// Never missing, and sums of squares of a few thousand values are exact in f64
    /// (u8, u16, i16): statistics may then use `Σv²` without losing precision.
    const EXACT_SQUARES: bool;
    /// Widens to f64 (NaN for missing).
    fn to_f64(self) -> f64;
    /// Narrows an average: integers rounded to nearest, ties to even (unbiased), clamped to
    /// the type's range; floats rounded to nearest by the cast (f64 → f32 cannot overflow
    /// here because the average of finite f32 values is within the f32 range).
    fn from_f64(v: f64) -> Self;
    /// Whether the value is missing (NaN; integers are never missing).
    fn is_missing(self) -> bool;
    /// The missing marker (NaN for floats; integer types have none and return 0).
    fn missing() -> Self;
    /// Appends the little-endian bytes of `vals` to `out`.
    fn extend_le(vals: &[Self], out: &mut Vec<u8>);
    /// Reads native-endian values from `bytes` of this type.
    fn from_ne_bytes(bytes: &[u8], out: &mut [Self]);
    /// Valid count, sum, min and max of a run of voxels (min > max when none is valid).
    /// Specialised per type so that the per-brick statistics vectorise.
    fn run_stats(vals: &[Self]) -> RunStats;
}

/// Statistics of a run of voxels.
#[derive(Clone, Copy, Debug)]
pub struct RunStats {
    /// Valid voxels.
    pub valid: u64,
    /// Sum of the valid voxels.
    pub sum: f64,
    /// Smallest valid voxel (+∞ when none).
    pub min: f64,
    /// Largest valid voxel (−∞ when none).
    pub max: f64,
}

impl RunStats {
    /// Nothing seen.
    pub const EMPTY: RunStats = RunStats {
        valid: 0,
        sum: 0.0,
        min: f64::INFINITY,
        max: f64::NEG_INFINITY,
    };
    /// Adds another run.
    pub fn add(&mut self, o: RunStats) {
        self.valid += o.valid;
        self.sum += o.sum;
        self.min = self.min.min(o.min);
        self.max = self.max.max(o.max);
    }
}

/// `v.round_ties_even()` without the libm call it becomes on x86-64 without SSE4.1 (a fifth
/// of the averaging's time for integer volumes): below 2^52, adding and subtracting 2^52 rounds
/// to an integer in the default rounding mode, ties to even; larger values are integers
/// already, and NaN stays NaN.
#[inline]
pub fn round_ties_even(v: f64) -> f64 {
    const C: f64 = 4_503_599_627_370_496.0; // 2^52
    let a = v.abs();
    if a < C {
        ((a + C) - C).copysign(v)
    } else {
        v
    }
}

macro_rules! int_voxel {
    ($t:ty, $d:expr, $acc:ty, $total:ty, $chunk:expr, $exact:expr) => {
        impl Voxel for $t {
            const DTYPE: DType = $d;
            const EXACT_SQUARES: bool = $exact;
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline]
            fn from_f64(v: f64) -> Self {
                round_ties_even(v).clamp(<$t>::MIN as f64, <$t>::MAX as f64) as $t
            }
            #[inline]
            fn is_missing(self) -> bool {
                false
            }
            fn missing() -> Self {
                0
            }
            fn extend_le(vals: &[Self], out: &mut Vec<u8>) {
                out.reserve(vals.len() * std::mem::size_of::<$t>());
                for v in vals {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
            fn from_ne_bytes(bytes: &[u8], out: &mut [Self]) {
                const S: usize = std::mem::size_of::<$t>();
                for (o, c) in out.iter_mut().zip(bytes.chunks_exact(S)) {
                    *o = <$t>::from_ne_bytes(c.try_into().expect("chunk"));
                }
            }
            fn run_stats(vals: &[Self]) -> RunStats {
                if vals.is_empty() {
                    return RunStats::EMPTY;
                }
                let (mut lo, mut hi, mut sum) = (<$t>::MAX, <$t>::MIN, 0 as $total);
                // Sums in a narrow accumulator over chunks short enough not to overflow it
                // (the narrow adds vectorise), exact in the wide total.
                for c in vals.chunks($chunk) {
                    let mut part = 0 as $acc;
                    for &v in c {
                        lo = lo.min(v);
                        hi = hi.max(v);
                        part += v as $acc;
                    }
                    sum += part as $total;
                }
                RunStats {
                    valid: vals.len() as u64,
                    sum: sum as f64,
                    min: lo as f64,
                    max: hi as f64,
                }
            }
        }
    };
}
int_voxel!(u8, DType::U8, u32, u64, 1 << 16, true);
int_voxel!(u16, DType::U16, u32, u64, 1 << 15, true);
// signed: the old `v as u64` sum wrapped for negative values
int_voxel!(i16, DType::I16, i32, i64, 1 << 15, true);
int_voxel!(u32, DType::U32, u64, u64, 1 << 16, false);

macro_rules! coded_voxel {
    ($name:ident, $t:ty, $d:expr, $doc:expr) => {
        #[doc = $doc]
        ///
        /// A quantisation code whose top value (`2ⁿ − 1`, [`crate::quantize::missing_code`])
        /// marks a missing voxel, as `quantization.missing_code` says in the file
        /// (docs/FORMAT.md §7): missing wherever a float voxel would be NaN (widened to NaN,
        /// left out of averages and statistics), stored as the raw code.
        #[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
        #[repr(transparent)]
        pub struct $name(pub $t);

        impl $name {
            /// The code of missing voxels.
            pub const MISSING: $t = <$t>::MAX;
        }

        impl Voxel for $name {
            const DTYPE: DType = $d;
            // can be missing
            const EXACT_SQUARES: bool = false;
            #[inline]
            fn to_f64(self) -> f64 {
                if self.0 == Self::MISSING {
                    f64::NAN
                } else {
                    self.0 as f64
                }
            }
            /// As the plain integer (rounded to nearest, ties to even), clamped to the valid
            /// codes `0 ..= 2ⁿ − 2`; NaN is missing.
            #[inline]
            fn from_f64(v: f64) -> Self {
                if v.is_nan() {
                    return $name(Self::MISSING);
                }
                $name(round_ties_even(v).clamp(0.0, (Self::MISSING - 1) as f64) as $t)
            }
            #[inline]
            fn is_missing(self) -> bool {
                self.0 == Self::MISSING
            }
            fn missing() -> Self {
                $name(Self::MISSING)
            }
            fn extend_le(vals: &[Self], out: &mut Vec<u8>) {
                <$t as Voxel>::extend_le(bytemuck::cast_slice(vals), out)
            }
            fn from_ne_bytes(bytes: &[u8], out: &mut [Self]) {
                <$t as Voxel>::from_ne_bytes(bytes, bytemuck::cast_slice_mut(out))
            }
            fn run_stats(vals: &[Self]) -> RunStats {
                let (mut lo, mut hi, mut sum, mut n) = (Self::MISSING, 0 as $t, 0u64, 0u64);
                // Branch-free, so that it vectorises: a missing code adds nothing to the
                // sum and count and stands in for neither extreme.
                for c in vals.chunks(1 << 15) {
                    let (mut part, mut cnt) = (0u32, 0u32);
                    for &$name(v) in c {
                        let ok = v != Self::MISSING;
                        cnt += ok as u32;
                        part += if ok { v as u32 } else { 0 };
                        lo = lo.min(v);
                        hi = hi.max(if ok { v } else { 0 });
                    }
                    sum += part as u64;
                    n += cnt as u64;
                }
                if n == 0 {
                    return RunStats::EMPTY;
                }
                RunStats {
                    valid: n,
                    sum: sum as f64,
                    min: lo as f64,
                    max: hi as f64,
                }
            }
        }
    };
}
coded_voxel!(
    Coded8,
    u8,
    DType::U8,
    "A `u8` quantisation code (`--quantize u8`)."
);
coded_voxel!(
    Coded16,
    u16,
    DType::U16,
    "A `u16` quantisation code (`--quantize u16`)."
);

macro_rules! float_voxel {
    ($t:ty, $d:expr) => {
        impl Voxel for $t {
            const DTYPE: DType = $d;
            const EXACT_SQUARES: bool = false;
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
            #[inline]
            fn from_f64(v: f64) -> Self {
                v as $t
            }
            #[inline]
            fn is_missing(self) -> bool {
                self.is_nan()
            }
            fn missing() -> Self {
                <$t>::NAN
            }
            fn extend_le(vals: &[Self], out: &mut Vec<u8>) {
                out.reserve(vals.len() * std::mem::size_of::<$t>());
                for v in vals {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
            fn from_ne_bytes(bytes: &[u8], out: &mut [Self]) {
                const S: usize = std::mem::size_of::<$t>();
                for (o, c) in out.iter_mut().zip(bytes.chunks_exact(S)) {
                    *o = <$t>::from_ne_bytes(c.try_into().expect("chunk"));
                }
            }
            fn run_stats(vals: &[Self]) -> RunStats {
                // Eight independent lanes, so that the loop vectorises: `f32::min` orders
                // NaN and so cannot; a comparison leaves NaN out of min and max by itself.
                const L: usize = 8;
                let mut lo = [<$t>::INFINITY; L];
                let mut hi = [<$t>::NEG_INFINITY; L];
                let mut sum = [0.0f64; L];
                let mut n = [0u64; L];
                // min/max and count/sum in separate loops: each then vectorises on its own
                let chunks = vals.chunks_exact(L);
                let rest = chunks.remainder();
                for c in chunks.clone() {
                    let c: &[$t; L] = c.try_into().expect("chunks_exact");
                    for l in 0..L {
                        lo[l] = if c[l] < lo[l] { c[l] } else { lo[l] };
                        hi[l] = if c[l] > hi[l] { c[l] } else { hi[l] };
                    }
                }
                for c in chunks {
                    let c: &[$t; L] = c.try_into().expect("chunks_exact");
                    for l in 0..L {
                        let ok = !c[l].is_nan();
                        n[l] += ok as u64;
                        sum[l] += if ok { c[l] as f64 } else { 0.0 };
                    }
                }
                for (l, &v) in rest.iter().enumerate() {
                    lo[l] = if v < lo[l] { v } else { lo[l] };
                    hi[l] = if v > hi[l] { v } else { hi[l] };
                    let ok = !v.is_nan();
                    n[l] += ok as u64;
                    sum[l] += if ok { v as f64 } else { 0.0 };
                }
                let mut r = RunStats::EMPTY;
                for l in 0..L {
                    r.add(RunStats {
                        valid: n[l],
                        sum: sum[l],
                        min: lo[l] as f64,
                        max: hi[l] as f64,
                    });
                }
                r
            }
        }
    };
}
float_voxel!(f32, DType::F32);
float_voxel!(f64, DType::F64);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_matches_the_library() {
        let mut x = 0x1234_5678_9abc_def0u64;
        let mut vals = vec![
            0.5,
            1.5,
            2.5,
            -0.5,
            -1.5,
            -2.5,
            0.49999999999999994,
            4503599627370495.5,
            4503599627370496.0,
            -4503599627370497.0,
            1e300,
            -1e-300,
            0.0,
            -0.0,
            f64::INFINITY,
            f64::NEG_INFINITY,
            65534.5,
            254.5,
            255.5,
        ];
        for _ in 0..10_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            vals.push(f64::from_bits(x));
            vals.push((x % 1_000_000) as f64 / 8.0 - 60_000.0);
        }
        for v in vals {
            let (a, b) = (round_ties_even(v), v.round_ties_even());
            assert!(
                a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                "{v}: {a} {b}"
            );
        }
    }

    #[test]
    fn integer_rounding_is_unbiased_and_clamped() {
        assert_eq!(u8::from_f64(2.5), 2);
        assert_eq!(u8::from_f64(3.5), 4);
        assert_eq!(u8::from_f64(-3.0), 0);
        assert_eq!(u8::from_f64(300.0), 255);
        assert_eq!(i16::from_f64(-2.5), -2);
        assert_eq!(u32::from_f64(4294967295.4), u32::MAX);
    }

    #[test]
    fn run_stats_sum_signed_values_and_skip_nan() {
        let r = i16::run_stats(&[-5, 3, -2, i16::MIN, i16::MAX]);
        assert_eq!((r.valid, r.sum, r.min, r.max), (5, -5.0, -32768.0, 32767.0));
        // more than one chunk of lanes, NaN in several lanes and in the remainder
        let mut v: Vec<f32> = (0..19).map(|i| i as f32 - 4.0).collect();
        for k in [0, 9, 17] {
            v[k] = f32::NAN;
        }
        let r = f32::run_stats(&v);
        let want: f64 = v.iter().filter(|x| !x.is_nan()).map(|&x| x as f64).sum();
        assert_eq!((r.valid, r.sum, r.min, r.max), (16, want, -3.0, 14.0));
        let r = f32::run_stats(&[f32::NAN; 11]);
        assert_eq!(r.valid, 0);
        assert!(r.min > r.max);
    }

    #[test]
    fn missing_codes_are_missing() {
        let m = Coded16(u16::MAX);
        assert!(m.is_missing() && m.to_f64().is_nan());
        assert_eq!(Coded16::missing(), m);
        assert_eq!(Coded16::from_f64(f64::NAN), m);
        // averages never become the missing code
        assert_eq!(Coded16::from_f64(65534.6), Coded16(65534));
        assert_eq!(Coded8::from_f64(254.9), Coded8(254));
        assert_eq!(Coded8::from_f64(2.5), Coded8(2));
        assert_eq!(Coded8(7).to_f64(), 7.0);
        // more than one chunk, missing codes everywhere, min and max ignore them
        let mut v: Vec<Coded8> = (0..70_000).map(|i| Coded8((i % 200) as u8 + 3)).collect();
        let want_sum: f64 = v.iter().map(|c| c.0 as f64).sum::<f64>() - 3.0 - 202.0;
        v[0] = Coded8(255); // was 3
        v[199] = Coded8(255); // was 202
        let r = Coded8::run_stats(&v);
        assert_eq!(
            (r.valid, r.sum, r.min, r.max),
            (69_998, want_sum, 3.0, 202.0)
        );
        let r = Coded16::run_stats(&[Coded16(u16::MAX); 9]);
        assert_eq!(r.valid, 0);
        assert!(r.min > r.max);
        let r = Coded16::run_stats(&[Coded16(u16::MAX), Coded16(0), Coded16(u16::MAX)]);
        assert_eq!((r.valid, r.sum, r.min, r.max), (1, 0.0, 0.0, 0.0));
    }

    #[test]
    fn floats_keep_extremes() {
        let m = f32::MAX as f64;
        assert_eq!(f32::from_f64((m + m) / 2.0), f32::MAX);
        assert!(f32::missing().is_missing());
        let d = f32::from_bits(1) as f64;
        assert_eq!(f32::from_f64((d + d) / 2.0), f32::from_bits(1));
    }
}
