//! The 32-bit device page-table encoding shared by the CPU and CUDA renderers (DESIGN.md §4).
//!
//! Entries are stored breadth-first, one per node of the current tree (above and on the cut).
//! The two high bits give the status; the low 30 bits the payload:
//!
//! | bits 31..30 | meaning     | bits 29..0                                              |
//! |-------------|-------------|---------------------------------------------------------|
//! | `00`        | inner node  | index of the first child in the page table              |
//! | `01`        | data leaf   | cache block x (12 bits, shift 18), y (11, shift 7), z (7) |
//! | `10`        | empty leaf  | zero                                                    |
//! | `11`        | invalid     | —                                                       |
//!
//! `kernels/volt_shared.h` mirrors these constants and the [`DeviceLevel`] layout.

use crate::error::{FormatError, Result};
use crate::geometry::Geometry;

/// Shift of the status bits.
pub const STATUS_SHIFT: u32 = 30;
/// Status `00`.
pub const STATUS_INNER: u32 = 0;
/// Status `01`.
pub const STATUS_DATA: u32 = 1;
/// Status `10`.
pub const STATUS_EMPTY: u32 = 2;
/// Mask of the 30 payload bits.
pub const PAYLOAD_MASK: u32 = (1 << 30) - 1;
/// Bits of the cache block x coordinate.
pub const BLOCK_X_BITS: u32 = 12;
/// Bits of the cache block y coordinate.
pub const BLOCK_Y_BITS: u32 = 11;
/// Bits of the cache block z coordinate.
pub const BLOCK_Z_BITS: u32 = 7;
/// Shift of the cache block x coordinate.
pub const BLOCK_X_SHIFT: u32 = 18;
/// Shift of the cache block y coordinate.
pub const BLOCK_Y_SHIFT: u32 = 7;
/// Largest number of cache blocks along x, y, z the encoding can address.
pub const MAX_BLOCKS: [u32; 3] = [1 << BLOCK_X_BITS, 1 << BLOCK_Y_BITS, 1 << BLOCK_Z_BITS];

/// A decoded page-table entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Entry {
    /// Inner node; its children start at this page-table index.
    Inner {
        /// Page-table index of the first child.
        first_child: u32,
    },
    /// Leaf whose brick is resident in cache block `block`.
    Data {
        /// Cache block coordinates.
        block: [u32; 3],
    },
    /// Leaf with nothing to sample (all missing, transparent or culled).
    Empty,
}

impl Entry {
    /// Encodes, failing if a field does not fit its bits.
    pub fn encode(self) -> Result<u32> {
        match self {
            Entry::Inner { first_child } => {
                if first_child > PAYLOAD_MASK {
                    return Err(FormatError::malformed(
                        "page-table first_child",
                        "< 2^30",
                        first_child,
                    ));
                }
                Ok((STATUS_INNER << STATUS_SHIFT) | first_child)
            }
            Entry::Data { block } => {
                for a in 0..3 {
                    if block[a] >= MAX_BLOCKS[a] {
                        return Err(FormatError::malformed(
                            ["cache block x", "cache block y", "cache block z"][a],
                            format!("< {}", MAX_BLOCKS[a]),
                            block[a],
                        ));
                    }
                }
                Ok((STATUS_DATA << STATUS_SHIFT)
                    | (block[0] << BLOCK_X_SHIFT)
                    | (block[1] << BLOCK_Y_SHIFT)
                    | block[2])
            }
            Entry::Empty => Ok(STATUS_EMPTY << STATUS_SHIFT),
        }
    }

    /// Decodes; `11` and a non-zero empty payload are errors.
    pub fn decode(word: u32) -> Result<Entry> {
        let payload = word & PAYLOAD_MASK;
        match word >> STATUS_SHIFT {
            STATUS_INNER => Ok(Entry::Inner {
                first_child: payload,
            }),
            STATUS_DATA => Ok(Entry::Data {
                block: [
                    (payload >> BLOCK_X_SHIFT) & ((1 << BLOCK_X_BITS) - 1),
                    (payload >> BLOCK_Y_SHIFT) & ((1 << BLOCK_Y_BITS) - 1),
                    payload & ((1 << BLOCK_Z_BITS) - 1),
                ],
            }),
            STATUS_EMPTY if payload == 0 => Ok(Entry::Empty),
            s => Err(FormatError::malformed(
                "page-table entry",
                "status 00, 01 or 10 (empty with zero payload)",
                format!("{word:#010x} (status {s:02b})"),
            )),
        }
    }
}

/// Per-level constants the traversal needs, laid out for the device (`#[repr(C)]`, 32 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct DeviceLevel {
    /// Bricks along x, y, z; `w` unused (zero).
    pub bricks: [u32; 4],
    /// log2 of the voxel scale along x, y, z; `w` unused (zero).
    pub scale_log2: [u32; 4],
}

/// Largest level count the device geometry holds.
pub const DEVICE_MAX_LEVELS: usize = 24;

/// Volume-wide constants of the traversal (`#[repr(C)]`, mirrored in `kernels/volt_shared.h`).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct DeviceGeometry {
    /// Volume extent in level-0 voxels; `w` unused.
    pub dims: [u32; 4],
    /// Stored brick edge.
    pub brick: u32,
    /// Ghost width.
    pub ghost: u32,
    /// Core edge.
    pub core: u32,
    /// Number of levels.
    pub num_levels: u32,
    /// Per level, finest first.
    pub levels: [DeviceLevel; DEVICE_MAX_LEVELS],
}

const _: () = assert!(std::mem::size_of::<DeviceLevel>() == 32);
const _: () = assert!(std::mem::size_of::<DeviceGeometry>() == 32 + 32 * DEVICE_MAX_LEVELS);

impl DeviceGeometry {
    /// Device constants for a geometry. Volumes whose extents exceed `u32` along an axis are
    /// refused (the device traverses in 32-bit voxel coordinates).
    pub fn new(g: &Geometry) -> Result<DeviceGeometry> {
        let mut levels = [DeviceLevel::default(); DEVICE_MAX_LEVELS];
        if g.levels.len() > DEVICE_MAX_LEVELS {
            return Err(FormatError::limit(
                "levels",
                DEVICE_MAX_LEVELS as u64,
                g.levels.len() as u64,
            ));
        }
        let mut dims = [0u32; 4];
        for (d, &gd) in dims.iter_mut().zip(&g.dims) {
            *d = u32::try_from(gd)
                .map_err(|_| FormatError::limit("device dims", u32::MAX as u64, gd))?;
        }
        for (l, lv) in g.levels.iter().enumerate() {
            levels[l] = DeviceLevel {
                bricks: [
                    lv.bricks[0] as u32,
                    lv.bricks[1] as u32,
                    lv.bricks[2] as u32,
                    0,
                ],
                scale_log2: [lv.scale_log2[0], lv.scale_log2[1], lv.scale_log2[2], 0],
            };
        }
        Ok(DeviceGeometry {
            dims,
            brick: g.brick,
            ghost: g.ghost,
            core: g.core(),
            num_levels: g.levels.len() as u32,
            levels,
        })
    }
}

/// Which child of node (`level`, `coord`) contains level-0 position `p`, as (rank among the
/// contiguous children, child coordinate). The same arithmetic runs in the CUDA kernel:
/// per axis that halves its scale between the two levels, the child is the high one when `p`
/// lies past the split plane and the high child exists.
///
/// # Panics
/// If `level` is 0 or not below `g.num_levels` (a caller bug: the traversal descends only
/// from inner nodes).
#[inline]
pub fn child_containing(
    g: &DeviceGeometry,
    level: usize,
    coord: [u32; 3],
    p: [f32; 3],
) -> (u32, [u32; 3]) {
    let parent = &g.levels[level];
    let child = &g.levels[level - 1];
    let mut rank = 0u32;
    let mut stride = 1u32;
    let mut cc = coord;
    for a in 0..3 {
        if child.scale_log2[a] < parent.scale_log2[a] {
            let lo = 2 * coord[a];
            let has_high = lo + 1 < child.bricks[a];
            let split =
                ((lo + 1) as f32) * (g.core as f32) * ((1u32 << child.scale_log2[a]) as f32);
            let bit = (has_high && p[a] >= split) as u32;
            cc[a] = lo + bit;
            rank += bit * stride;
            stride *= 1 + has_high as u32;
        }
    }
    (rank, cc)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_at_bit_boundaries() {
        for x in [0, 1, 2047, 2048, 4095] {
            for y in [0, 1, 1023, 1024, 2047] {
                for z in [0, 1, 63, 64, 127] {
                    let e = Entry::Data { block: [x, y, z] };
                    let w = e.encode().unwrap();
                    assert_eq!(w >> 30, 1);
                    assert_eq!(Entry::decode(w).unwrap(), e);
                }
            }
        }
        for fc in [0, 1, (1 << 29) - 1, 1 << 29, (1 << 30) - 1] {
            let e = Entry::Inner { first_child: fc };
            assert_eq!(Entry::decode(e.encode().unwrap()).unwrap(), e);
        }
        assert_eq!(
            Entry::decode(Entry::Empty.encode().unwrap()).unwrap(),
            Entry::Empty
        );
        assert_eq!(Entry::Empty.encode().unwrap(), 0x8000_0000);
    }

    #[test]
    fn out_of_range_fields_refused() {
        assert!(Entry::Data {
            block: [4096, 0, 0]
        }
        .encode()
        .is_err());
        assert!(Entry::Data {
            block: [0, 2048, 0]
        }
        .encode()
        .is_err());
        assert!(Entry::Data { block: [0, 0, 128] }.encode().is_err());
        assert!(Entry::Inner {
            first_child: 1 << 30
        }
        .encode()
        .is_err());
        assert!(Entry::decode(0xC000_0000).is_err());
        assert!(Entry::decode(0x8000_0001).is_err());
    }

    #[test]
    fn field_positions() {
        let w = Entry::Data {
            block: [4095, 0, 0],
        }
        .encode()
        .unwrap();
        assert_eq!(w, 0x4000_0000 | (4095 << 18));
        let w = Entry::Data {
            block: [0, 2047, 0],
        }
        .encode()
        .unwrap();
        assert_eq!(w, 0x4000_0000 | (2047 << 7));
        let w = Entry::Data { block: [0, 0, 127] }.encode().unwrap();
        assert_eq!(w, 0x4000_0000 | 127);
    }

    #[test]
    fn child_containing_matches_geometry() {
        let geo = Geometry::new([3602, 2394, 80], 64, 2).unwrap();
        let dg = DeviceGeometry::new(&geo).unwrap();
        // descend from the root to the leaf holding a point; it must contain the point
        for p in [
            [0.5f32, 0.5, 0.5],
            [3601.5, 2393.5, 79.5],
            [1800.0, 61.0, 60.5],
            [59.9, 60.0, 0.0],
        ] {
            let mut idx = 0u32;
            let mut coord = [0u32; 3];
            let mut level = geo.depth() as usize;
            while level > 0 {
                let (rank, cc) = child_containing(&dg, level, coord, p);
                idx = geo.nodes[idx as usize].first_child + rank;
                coord = cc;
                level -= 1;
                assert_eq!(geo.nodes[idx as usize].coord, cc);
                assert_eq!(geo.nodes[idx as usize].level as usize, level);
            }
            let r = geo.node_fine_range(idx);
            for a in 0..3 {
                assert!(
                    r[a].start as f32 <= p[a] && p[a] < r[a].end as f32,
                    "{p:?} {r:?}"
                );
            }
        }
    }
}
