//! Opens arbitrary bytes as a volt-brick input file (NRRD, MetaImage, legacy VTK, VTK XML image
//! data, TIFF or raw, chosen by the first byte, which also sets `--time` or a raw file's dims from its name) and,
//! when that succeeds, reads the volume's first and last layers. Nothing may panic, abort, overflow, or allocate past the RSS limit: every header
//! problem must be an `InputError`.
//!
//! The bytes go through a real file (the readers take paths: detached data files, byte skips
//! and sizes are file properties), one per fuzzing process, rewritten for each input.

#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use volt_brick::input::{open_with, OpenOptions, Overrides};

/// Voxel bytes read per input at most (a header may claim a huge volume over a tiny file).
const READ_BUDGET: u64 = 16 << 20;

fn dir() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = std::env::temp_dir().join(format!("volt-fuzz-headers-{}", std::process::id()));
        std::fs::create_dir_all(&d).expect("temp dir");
        d
    })
}

fuzz_target!(|data: &[u8]| {
    let Some((&kind, body)) = data.split_first() else {
        return;
    };
    // Bit 7: VTK XML image data, with bit 6 TIFF (kind bytes below 128 keep the mapping of
    // the first seeds).
    let ext = if kind & 0xc0 == 0xc0 {
        "tif"
    } else if kind & 0x80 != 0 {
        "vti"
    } else {
        ["nrrd", "nhdr", "mhd", "mha", "vtk", "raw"][kind as usize % 6]
    };
    // Bit 3 of the kind byte: --time (a step from bits 4–6); for raw, dims and type from an
    // Open SciVis name instead of the flags.
    // (TIFF: bits 4–5, bit 6 being its own)
    let step_bits = if ext == "tif" { 3 } else { 7 };
    let time = (kind & 0x08 != 0).then_some(u64::from((kind >> 4) & step_bits));
    let name = if ext == "raw" && time.is_some() {
        "input_2x3x2_uint16.raw".to_string()
    } else {
        format!("input.{ext}")
    };
    let path = dir().join(name);
    if std::fs::write(&path, body).is_err() {
        return;
    }
    let ov = if ext == "raw" && time.is_none() {
        // Raw needs its description from the flags: take it from the second byte.
        let d = body.first().map_or(1, |&b| u64::from(b % 8) + 1);
        Overrides {
            dims: Some([d, d, d]),
            dtype: Some(volt_brick::input::DType::U8),
            ..Overrides::default()
        }
    } else {
        Overrides {
            // (VTK and VTK XML refuse --time before parsing: leave it to the parser.)
            record: time.filter(|_| !matches!(ext, "raw" | "vtk" | "vti")),
            ..Overrides::default()
        }
    };
    let opts = OpenOptions {
        allow_trailing_bytes: kind & 0x80 != 0,
    };
    let Ok(mut src) = open_with(&path, &ov, &opts) else {
        return;
    };
    let d = src.desc().clone();
    let [nx, ny, nz] = d.dims;
    if nz == 0 {
        return;
    }
    let layer = nx
        .checked_mul(ny)
        .and_then(|a| a.checked_mul(d.dtype.size() as u64));
    let Some(layer) = layer.filter(|&l| l <= READ_BUDGET) else {
        return;
    };
    let mut out = vec![0u8; layer as usize];
    let _ = src.read_box(0..1, 0..ny, 0..nx, &mut out);
    let _ = src.read_box(nz - 1..nz, 0..ny, 0..nx, &mut out);
});
