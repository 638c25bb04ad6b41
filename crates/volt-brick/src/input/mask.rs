//! `--mask`: a second volume whose zero voxels mark missing voxels of the first.
//!
//! Some model output stores land (or any invalid region) as an ordinary value, typically 0.0,
//! with the land mask in a separate file: MITgcm writes `bathymetry.bin`, 0 on land. Wrapping
//! the source in a [`MaskedSource`] turns the voxels where the mask is 0 (or NaN) into NaN. A
//! mask of X×Y×1 applies to every z layer; a mask of X×Y×Z must match the volume. The mask is
//! read box by box like the volume, so memory stays bounded.
//!
//! The mask is applied in the volume's index order as the source hands it out (for NetCDF,
//! after any reorientation: give `--keep-order` if the mask is in file order and the file's axes
//! get flipped).

use std::ops::Range;
use std::path::PathBuf;

use super::{check_box, DType, InputError, VolumeDesc, VolumeSource};
use crate::voxel::Voxel;

/// A source whose voxels are missing (NaN) where a mask volume is 0 or NaN.
pub struct MaskedSource {
    src: Box<dyn VolumeSource>,
    mask: Box<dyn VolumeSource>,
    desc: VolumeDesc,
    /// The mask has one layer, applied to every z.
    per_layer: bool,
    scratch: Vec<u8>,
    mscratch: Vec<u8>,
    vals: Vec<f64>,
    keep: Vec<bool>,
}

/// The type a masked source hands out: floats as they are, integers widened to a float that
/// holds them exactly (so that missing can be NaN).
pub fn masked_dtype(d: DType) -> DType {
    match d {
        DType::U8 | DType::U16 | DType::I16 => DType::F32,
        DType::U32 => DType::F64,
        f => f,
    }
}

/// Wraps `src` so that voxels where `mask` is 0 or NaN are missing. The mask must be X×Y×1 or
/// X×Y×Z of the source's X×Y×Z.
pub fn apply_mask(
    src: Box<dyn VolumeSource>,
    mask: Box<dyn VolumeSource>,
) -> Result<Box<dyn VolumeSource>, InputError> {
    let d = src.desc().dims;
    let m = mask.desc().dims;
    if m[0] != d[0] || m[1] != d[1] || (m[2] != 1 && m[2] != d[2]) {
        return Err(InputError::Invalid {
            path: PathBuf::from(&mask.desc().source_name),
            message: format!(
                "mask is {}×{}×{} but the volume is {}×{}×{}: a mask must be X×Y (applied to \
                 every layer) or X×Y×Z",
                m[0], m[1], m[2], d[0], d[1], d[2]
            ),
        });
    }
    let mut desc = src.desc().clone();
    desc.dtype = masked_dtype(desc.dtype);
    desc.notes.extend(mask.desc().notes.iter().cloned());
    Ok(Box::new(MaskedSource {
        per_layer: m[2] == 1,
        src,
        mask,
        desc,
        scratch: Vec::new(),
        mscratch: Vec::new(),
        vals: Vec::new(),
        keep: Vec::new(),
    }))
}

/// Decodes native-endian voxels of `dt` to f64.
fn decode(bytes: &[u8], dt: DType, out: &mut Vec<f64>) {
    fn go<T: Voxel>(bytes: &[u8], out: &mut Vec<f64>) {
        let mut tmp = vec![T::default(); bytes.len() / T::DTYPE.size()];
        T::from_ne_bytes(bytes, &mut tmp);
        out.clear();
        out.extend(tmp.into_iter().map(Voxel::to_f64));
    }
    match dt {
        DType::U8 => go::<u8>(bytes, out),
        DType::U16 => go::<u16>(bytes, out),
        DType::I16 => go::<i16>(bytes, out),
        DType::U32 => go::<u32>(bytes, out),
        DType::F32 => go::<f32>(bytes, out),
        DType::F64 => go::<f64>(bytes, out),
    }
}

impl VolumeSource for MaskedSource {
    fn desc(&self) -> &VolumeDesc {
        &self.desc
    }

    fn axes(&self) -> Option<&serde_json::Value> {
        self.src.axes()
    }

    fn random_access(&self) -> bool {
        self.src.random_access()
    }

    fn read_box(
        &mut self,
        z: Range<u64>,
        y: Range<u64>,
        x: Range<u64>,
        out: &mut [u8],
    ) -> Result<(), InputError> {
        let (nz, ny, nx) = check_box(&self.desc, &z, &y, &x, out.len())?;
        let layer = ny * nx;
        let sdt = self.src.desc().dtype;
        let mdt = self.mask.desc().dtype;
        let mz = if self.per_layer { 0..1 } else { z.clone() };
        let mlen = (mz.end - mz.start) as usize * layer;
        self.mscratch.resize(mlen * mdt.size(), 0);
        self.mask
            .read_box(mz, y.clone(), x.clone(), &mut self.mscratch)?;
        decode(&self.mscratch, mdt, &mut self.vals);
        self.keep.clear();
        self.keep
            .extend(self.vals.iter().map(|&v| v != 0.0 && !v.is_nan()));
        self.scratch.resize(nz * layer * sdt.size(), 0);
        self.src.read_box(z, y, x, &mut self.scratch)?;
        decode(&self.scratch, sdt, &mut self.vals);
        let keep = &self.keep;
        let osz = self.desc.dtype.size();
        for (i, (o, &v)) in out.chunks_exact_mut(osz).zip(&self.vals).enumerate() {
            let k = if self.per_layer { i % layer } else { i };
            let v = if keep[k] { v } else { f64::NAN };
            if osz == 8 {
                o.copy_from_slice(&v.to_ne_bytes());
            } else {
                o.copy_from_slice(&(v as f32).to_ne_bytes());
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::{Endian, Overrides};

    /// An in-memory source for tests.
    struct Mem {
        desc: VolumeDesc,
        data: Vec<u8>,
    }

    impl Mem {
        fn boxed(dims: [u64; 3], dtype: DType, data: Vec<u8>) -> Box<dyn VolumeSource> {
            Box::new(Mem {
                desc: VolumeDesc {
                    dims,
                    dtype,
                    endian: Endian::NATIVE,
                    spacing: None,
                    origin: None,
                    format: "raw",
                    source_name: "mem".into(),
                    source_size: 0,
                    notes: Vec::new(),
                },
                data,
            })
        }
    }

    impl VolumeSource for Mem {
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
            check_box(&self.desc, &z, &y, &x, out.len())?;
            let d = self.desc.dims;
            let s = self.desc.dtype.size();
            let mut o = 0;
            for k in z {
                for j in y.clone() {
                    let a = ((k * d[1] + j) * d[0] + x.start) as usize * s;
                    let b = a + (x.end - x.start) as usize * s;
                    out[o..o + b - a].copy_from_slice(&self.data[a..b]);
                    o += b - a;
                }
            }
            Ok(())
        }
    }

    fn f32s(b: &[u8]) -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_ne_bytes(c.try_into().unwrap()))
            .collect()
    }

    #[test]
    fn two_d_mask_applies_to_every_layer_and_widens_integers() {
        let vol: Vec<u8> = (0..24u16).flat_map(|v| v.to_ne_bytes()).collect();
        let src = Mem::boxed([3, 2, 4], DType::U16, vol);
        let m: Vec<u8> = [1u8, 0, 2, 0, 5, 1].to_vec();
        let mask = Mem::boxed([3, 2, 1], DType::U8, m);
        let mut s = apply_mask(src, mask).unwrap();
        assert_eq!(s.desc().dtype, DType::F32);
        let mut out = vec![0u8; 24 * 4];
        s.read_box(0..4, 0..2, 0..3, &mut out).unwrap();
        let v = f32s(&out);
        for (i, x) in v.iter().enumerate() {
            if [1, 3].contains(&(i % 6)) {
                assert!(x.is_nan(), "{i}: {x}");
            } else {
                assert_eq!(*x, i as f32);
            }
        }
        // A sub-box.
        let mut out = vec![0u8; 2 * 2 * 4];
        s.read_box(1..3, 1..2, 1..3, &mut out).unwrap();
        let v = f32s(&out);
        assert_eq!(v[0], 10.0);
        assert_eq!(v[1], 11.0);
        assert_eq!(v[2], 16.0);
    }

    #[test]
    fn three_d_mask_with_nan_and_wrong_shapes() {
        let vol: Vec<u8> = (0..8).flat_map(|v| (v as f32).to_ne_bytes()).collect();
        let m: Vec<u8> = [1.0f32, f32::NAN, 0.0, 1.0, 1.0, 1.0, -0.0, 3.0]
            .iter()
            .flat_map(|v| v.to_ne_bytes())
            .collect();
        let mut s = apply_mask(
            Mem::boxed([2, 2, 2], DType::F32, vol.clone()),
            Mem::boxed([2, 2, 2], DType::F32, m),
        )
        .unwrap();
        let mut out = vec![0u8; 32];
        s.read_box(0..2, 0..2, 0..2, &mut out).unwrap();
        let v = f32s(&out);
        let missing: Vec<usize> = (0..8).filter(|&i| v[i].is_nan()).collect();
        assert_eq!(missing, vec![1, 2, 6]);
        let e = apply_mask(
            Mem::boxed([2, 2, 2], DType::F32, vol),
            Mem::boxed([2, 3, 1], DType::U8, vec![1; 6]),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("2×3×1") && e.contains("2×2×2"), "{e}");
    }

    #[test]
    fn mitgcm_bathymetry_masks_land_in_lev_t() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/data/mitgcm_global_ocean");
        assert!(
            root.exists(),
            "shared test data missing: {}",
            root.display()
        );
        let ov = |dims| Overrides {
            dims: Some(dims),
            dtype: Some(DType::F32),
            endian: Some(Endian::Big),
            ..Overrides::default()
        };
        let src = crate::input::open_with(
            &root.join("lev_t.bin"),
            &ov([90, 40, 15]),
            &crate::input::OpenOptions {
                allow_trailing_bytes: true,
            },
        )
        .unwrap();
        let mask = crate::input::open(&root.join("bathymetry.bin"), &ov([90, 40, 1])).unwrap();
        let mut s = apply_mask(src, mask).unwrap();
        let mut out = vec![0u8; 90 * 40 * 15 * 4];
        s.read_box(0..15, 0..40, 0..90, &mut out).unwrap();
        let v = f32s(&out);
        let nan = v.iter().filter(|x| x.is_nan()).count();
        // 1,285 land cells of 3,600 (data README), in each of the 15 layers.
        assert_eq!(nan, 1285 * 15);
        // Land holds 0.0 in lev_t; every masked voxel was 0 there.
        let raw = std::fs::read(root.join("lev_t.bin")).unwrap();
        for (i, x) in v.iter().enumerate() {
            let r = f32::from_be_bytes(raw[i * 4..i * 4 + 4].try_into().unwrap());
            if x.is_nan() {
                assert_eq!(r, 0.0, "voxel {i}");
            } else {
                assert_eq!(*x, r, "voxel {i}");
            }
        }
    }
}
