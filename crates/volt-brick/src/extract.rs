//! `extract`: one level's voxels (cores only) as a raw file in the stored type.

use std::fs::OpenOptions;
use std::ops::Range;
use std::os::unix::fs::FileExt;

use volt_format::{FormatError, Output, VoltIndex};

/// Writes `region` (level voxels, `[lo, hi)` per axis) of level `level` to `out` as raw
/// little-endian voxels of the stored type, x fastest; written to `out`'s temporary name and
/// renamed over its target when complete. Every brick read is checked against its checksum
/// first, so that a corrupt file gives an error rather than wrong voxels. Values are as
/// stored: quantised files give their codes (not dequantised), missing voxels as NaN in
/// float files and as `quantization.missing_code` in integer files (empty bricks included,
/// see `VoltIndex::decode_brick`).
pub fn extract(
    bytes: &[u8],
    idx: &VoltIndex,
    level: usize,
    region: [Range<u64>; 3],
    out: &Output,
) -> Result<u64, FormatError> {
    let g = &idx.geometry;
    let lv = g.levels.get(level).ok_or_else(|| {
        FormatError::Misuse(format!(
            "level {level} does not exist (the file has {})",
            g.levels.len()
        ))
    })?;
    for a in 0..3 {
        if region[a].start >= region[a].end || region[a].end > lv.dims[a] {
            return Err(FormatError::Misuse(format!(
                "region {:?} is not inside level {level} (dims {:?})",
                region, lv.dims
            )));
        }
    }
    let s = idx.meta.stored_dtype.size();
    let c = g.core() as u64;
    let b = g.brick as usize;
    let gh = g.ghost as usize;
    let n = region.clone().map(|r| r.end - r.start);
    let tmp = out.temp();
    let f = OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .open(tmp)
        .map_err(|e| FormatError::io(tmp, e))?;
    let cleanup = |e: FormatError| {
        let _ = std::fs::remove_file(tmp);
        e
    };
    let mut brick = Vec::new();
    let bz = (region[2].start / c)..region[2].end.div_ceil(c);
    let by = (region[1].start / c)..region[1].end.div_ceil(c);
    let bx = (region[0].start / c)..region[0].end.div_ceil(c);
    for kz in bz {
        let z0 = (kz * c).max(region[2].start);
        let z1 = ((kz + 1) * c).min(region[2].end);
        for ky in by.clone() {
            let y0 = (ky * c).max(region[1].start);
            let y1 = ((ky + 1) * c).min(region[1].end);
            // one band of whole output rows: (z1-z0) × (y1-y0) × n[0]
            let row = n[0] as usize * s;
            let mut band = vec![0u8; (z1 - z0) as usize * (y1 - y0) as usize * row];
            for kx in bx.clone() {
                let x0 = (kx * c).max(region[0].start);
                let x1 = ((kx + 1) * c).min(region[0].end);
                let node = g
                    .node_index(level, [kx, ky, kz])
                    .expect("brick inside the level");
                idx.verify_brick(bytes, node).map_err(cleanup)?;
                idx.decode_brick(bytes, node, &mut brick).map_err(cleanup)?;
                for z in z0..z1 {
                    for y in y0..y1 {
                        let lz = (z - kz * c) as usize + gh;
                        let ly = (y - ky * c) as usize + gh;
                        let lx = (x0 - kx * c) as usize + gh;
                        let src = ((lz * b + ly) * b + lx) * s;
                        let len = (x1 - x0) as usize * s;
                        let dst = ((z - z0) as usize * (y1 - y0) as usize + (y - y0) as usize)
                            * row
                            + (x0 - region[0].start) as usize * s;
                        band[dst..dst + len].copy_from_slice(&brick[src..src + len]);
                    }
                }
            }
            for z in z0..z1 {
                let part = (y1 - y0) as usize * row;
                let src = &band[(z - z0) as usize * part..][..part];
                let off =
                    (((z - region[2].start) * n[1] + (y0 - region[1].start)) * n[0]) * s as u64;
                f.write_all_at(src, off)
                    .map_err(|e| cleanup(FormatError::io(tmp, e)))?;
            }
        }
    }
    drop(f);
    out.commit()
        .map_err(|e| cleanup(FormatError::io(out.target(), e)))?;
    Ok(n.iter().product::<u64>() * s as u64)
}
