//! The device brick cache and the pager (DESIGN.md §4).
//!
//! [`BrickCache`] is one 3D CUDA array of `f32` holding `grid` cache blocks of `B³` voxels,
//! read by the render kernel through a texture object (hardware trilinear filtering, clamp,
//! unnormalised coordinates) and written by the paging kernel through a surface object. Block
//! `i` sits at [`crate::pagetable::block_coords`]`(grid, i)`, the same numbering as the CPU's
//! [`crate::store::BrickStore`] and [`crate::pagetable::BlockPool`].
//!
//! [`Pager`] uploads bricks: a ring of pinned host buffers; CPU threads (rayon) decode bricks
//! straight into a free buffer, then one DMA copy moves the buffer's filled slots to a device
//! copy and one paging-kernel launch copies those into the cache, up to 16 thread blocks per
//! brick. While the GPU pages one buffer the CPU fills the next, so decoding and transfer
//! overlap. Copies and kernels run on the pager's own two streams, chunks alternating between
//! them so that one chunk's copy runs while the chunk before is paged (on one stream the copy
//! engine idled during each paging kernel), ordered against the [`Gpu`]'s by
//! events ([`Pager::overlap`]): by default an upload follows the work queued before it and the
//! device's stream waits for it, so a render launched after an upload sees the new bricks (the
//! texture cache is coherent again once the paging kernel has finished); a deferred upload is
//! ordered before the next render by [`Pager::join_into`].
//!
//! [`VolumeTexture`] holds a whole level-0 volume in one 3D texture, for the in-core marcher.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use cudarc::driver::sys;
use cudarc::driver::{
    CudaContext, CudaEvent, CudaSlice, CudaStream, DevicePtr, LaunchConfig, PinnedHostSlice,
    PushKernelArg,
};
use rayon::prelude::*;
use volt_format::{BrickKind, Codec, DType, VoltIndex};

use super::{alloc_err, driver_err, launch_err, CudaError, Gpu};
use crate::pagetable::{block_coords, BlockPool};
use crate::store::{BrickStore, StoreError};

/// Bytes of one cache block of edge `brick`.
pub fn block_bytes(brick: u32) -> usize {
    (brick as usize).pow(3) * std::mem::size_of::<f32>()
}

fn array3d(
    ctx: &CudaContext,
    what: &str,
    extent: [usize; 3],
    surface: bool,
) -> Result<sys::CUarray, CudaError> {
    let desc = sys::CUDA_ARRAY3D_DESCRIPTOR {
        Width: extent[0],
        Height: extent[1],
        Depth: extent[2],
        Format: sys::CUarray_format::CU_AD_FORMAT_FLOAT,
        NumChannels: 1,
        Flags: if surface {
            sys::CUDA_ARRAY3D_SURFACE_LDST
        } else {
            0
        },
    };
    ctx.bind_to_thread()
        .map_err(|e| driver_err("binding the context", e))?;
    let mut array: sys::CUarray = std::ptr::null_mut();
    // SAFETY: `desc` is a fully initialised descriptor; `array` receives the handle.
    let r = unsafe { sys::cuArray3DCreate_v2(&mut array, &desc) }.result();
    let bytes = extent.iter().product::<usize>() * 4;
    r.map_err(|e| alloc_err(ctx, what, bytes, e))?;
    Ok(array)
}

fn array_resource(array: sys::CUarray) -> sys::CUDA_RESOURCE_DESC {
    // SAFETY: all-zero bytes are a valid CUDA_RESOURCE_DESC: resType 0 is
    // CU_RESOURCE_TYPE_ARRAY and the rest is a union (any bytes) and an integer.
    let mut res: sys::CUDA_RESOURCE_DESC = unsafe { std::mem::zeroed() };
    res.resType = sys::CUresourcetype::CU_RESOURCE_TYPE_ARRAY;
    res.res.array = sys::CUDA_RESOURCE_DESC_st__bindgen_ty_1__bindgen_ty_1 { hArray: array };
    res
}

/// A texture object over `array`: linear filtering, clamp addressing, unnormalised
/// coordinates (texel `i`'s centre at `i + 0.5`), float reads.
pub(crate) fn linear_texture(
    ctx: &CudaContext,
    array: sys::CUarray,
) -> Result<sys::CUtexObject, CudaError> {
    let res = array_resource(array);
    // SAFETY: all-zero bytes are a valid CUDA_TEXTURE_DESC (address mode 0 = wrap, filter
    // 0 = point, integers and floats), overwritten below where it matters.
    let mut td: sys::CUDA_TEXTURE_DESC = unsafe { std::mem::zeroed() };
    td.addressMode = [sys::CUaddress_mode::CU_TR_ADDRESS_MODE_CLAMP; 3];
    td.filterMode = sys::CUfilter_mode::CU_TR_FILTER_MODE_LINEAR;
    td.flags = 0; // unnormalised coordinates, values as stored (float)
    let mut tex: sys::CUtexObject = 0;
    ctx.bind_to_thread()
        .map_err(|e| driver_err("binding the context", e))?;
    // SAFETY: `res` names a live array, `td` is initialised, no resource view.
    unsafe { sys::cuTexObjectCreate(&mut tex, &res, &td, std::ptr::null()) }
        .result()
        .map_err(|e| driver_err("cuTexObjectCreate", e))?;
    Ok(tex)
}

/// The device brick cache: one 3D texture of `grid · B` voxels per axis.
pub struct BrickCache {
    ctx: Arc<CudaContext>,
    array: sys::CUarray,
    tex: sys::CUtexObject,
    surf: sys::CUsurfObject,
    brick: u32,
    grid: [u32; 3],
    /// Which blocks hold a brick (written by the pager, cleared by [`BrickCache::evict`]).
    resident: Vec<bool>,
    /// One bit per block: its brick, ghosts included, may hold a missing voxel, so the
    /// render kernel checks its samples near texel planes (`volt_sample`). Set by the pager
    /// for every upload, cleared only where the brick is known to be free of them.
    check: Vec<u32>,
}

impl std::fmt::Debug for BrickCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BrickCache")
            .field("brick", &self.brick)
            .field("grid", &self.grid)
            .finish()
    }
}

impl BrickCache {
    /// A cache of `grid` blocks of `brick³` voxels. Fails with [`CudaError::Limit`] if the
    /// grid exceeds what the device's 3D textures/surfaces or the page-table encoding can
    /// address, and with [`CudaError::OutOfMemory`] (suggesting a smaller `--cache`) if the
    /// device cannot hold it.
    pub fn new(gpu: &Gpu, brick: u32, grid: [u32; 3]) -> Result<BrickCache, CudaError> {
        let max = gpu.info().max_block_grid(brick);
        if (0..3).any(|a| grid[a] == 0 || grid[a] > max[a]) {
            return Err(CudaError::Limit(format!(
                "a cache grid of {grid:?} blocks of {brick}³ exceeds this device's {max:?} \
                 (3D texture {:?}, surface {:?}, page-table fields 4096×2048×128)",
                gpu.info().max_texture_3d,
                gpu.info().max_surface_3d
            )));
        }
        let ctx = gpu.ctx.clone();
        let extent = grid.map(|g| (g * brick) as usize);
        let array = array3d(&ctx, "the brick cache", extent, true)?;
        let mut cache = BrickCache {
            ctx,
            array,
            tex: 0,
            surf: 0,
            brick,
            grid,
            resident: vec![false; (grid[0] * grid[1] * grid[2]) as usize],
            check: vec![u32::MAX; (grid[0] * grid[1] * grid[2]).div_ceil(32) as usize],
        };
        // From here on Drop releases whatever was created.
        cache.tex = linear_texture(&cache.ctx, array)?;
        let res = array_resource(array);
        // SAFETY: `res` names the live array, created with CUDA_ARRAY3D_SURFACE_LDST.
        unsafe { sys::cuSurfObjectCreate(&mut cache.surf, &res) }
            .result()
            .map_err(|e| driver_err("cuSurfObjectCreate", e))?;
        Ok(cache)
    }

    /// A cache of at most `bytes` (at least one block) within the device's limits.
    pub fn with_budget(gpu: &Gpu, brick: u32, bytes: usize) -> Result<BrickCache, CudaError> {
        let blocks = u32::try_from((bytes / block_bytes(brick)).max(1)).unwrap_or(u32::MAX);
        let grid = grid_within(blocks, gpu.info().max_block_grid(brick));
        BrickCache::new(gpu, brick, grid)
    }

    /// Brick edge `B`.
    pub fn brick(&self) -> u32 {
        self.brick
    }

    /// Blocks along x, y, z.
    pub fn grid(&self) -> [u32; 3] {
        self.grid
    }

    /// Number of blocks.
    pub fn capacity(&self) -> u32 {
        self.resident.len() as u32
    }

    /// Device bytes of the cache.
    pub fn bytes(&self) -> usize {
        self.capacity() as usize * block_bytes(self.brick)
    }

    /// A block pool of this cache's grid (block indices for [`Pager::upload`]).
    pub fn pool(&self) -> BlockPool {
        BlockPool::new(self.grid).expect("the grid was checked at creation")
    }

    /// Whether block `block` holds a brick.
    pub fn is_resident(&self, block: u32) -> bool {
        self.resident.get(block as usize).copied().unwrap_or(false)
    }

    /// Whether the block at grid coordinates `c` holds a brick.
    pub fn is_resident_at(&self, c: [u32; 3]) -> bool {
        (0..3).all(|a| c[a] < self.grid[a])
            && self.is_resident(crate::pagetable::block_index(self.grid, c))
    }

    /// Copies block `block`'s `B³` voxels (x fastest) back to the host, waiting for the
    /// device's work queued before (`gpu`'s stream and every pager's uploads it waits for):
    /// what the GPU tests compare paths of the pager with.
    pub fn read_block(&self, gpu: &Gpu, block: u32) -> Result<Vec<f32>, CudaError> {
        if block >= self.capacity() {
            return Err(CudaError::Misuse(format!(
                "block {block} of a {}-block cache",
                self.capacity()
            )));
        }
        gpu.synchronize()?;
        let b = self.brick as usize;
        let c = block_coords(self.grid, block);
        let mut out = vec![0f32; b * b * b];
        let copy = sys::CUDA_MEMCPY3D {
            srcXInBytes: c[0] as usize * b * 4,
            srcY: c[1] as usize * b,
            srcZ: c[2] as usize * b,
            srcLOD: 0,
            srcMemoryType: sys::CUmemorytype::CU_MEMORYTYPE_ARRAY,
            srcHost: std::ptr::null(),
            srcDevice: 0,
            srcArray: self.array,
            reserved0: std::ptr::null_mut(),
            srcPitch: 0,
            srcHeight: 0,
            dstXInBytes: 0,
            dstY: 0,
            dstZ: 0,
            dstLOD: 0,
            dstMemoryType: sys::CUmemorytype::CU_MEMORYTYPE_HOST,
            dstHost: out.as_mut_ptr() as *mut _,
            dstDevice: 0,
            dstArray: std::ptr::null_mut(),
            reserved1: std::ptr::null_mut(),
            dstPitch: b * 4,
            dstHeight: b,
            WidthInBytes: b * 4,
            Height: b,
            Depth: b,
        };
        // SAFETY: the source box is block `block` of the live cache array (inside its extent:
        // `block` < capacity); the destination is `out`, exactly `B³` floats with the pitches
        // described. cuMemcpy3D to pageable memory returns once the copy is done.
        unsafe { sys::cuMemcpy3D_v2(&copy) }
            .result()
            .map_err(|e| driver_err("reading a cache block back", e))?;
        Ok(out)
    }

    /// Forgets what block `block` holds (a freed block of the cut). Its voxels stay until
    /// overwritten; the page table must no longer name it.
    pub fn evict(&mut self, block: u32) {
        if let Some(r) = self.resident.get_mut(block as usize) {
            *r = false;
        }
    }

    /// Whether block `block`'s samples are checked for missing voxels (see `check`).
    pub fn checks(&self, block: u32) -> bool {
        self.check
            .get(block as usize / 32)
            .is_none_or(|w| w >> (block % 32) & 1 == 1)
    }

    fn set_check(&mut self, block: u32, on: bool) {
        if let Some(w) = self.check.get_mut(block as usize / 32) {
            let bit = 1u32 << (block % 32);
            if on {
                *w |= bit;
            } else {
                *w &= !bit;
            }
        }
    }

    /// The check bits, block [`crate::pagetable::block_index`] `i` at bit `i % 32` of word
    /// `i / 32` (`VoltFrame::check_at` in kernels/volt_march.h).
    pub(crate) fn check_words(&self) -> &[u32] {
        &self.check
    }

    /// The texture object (for kernels).
    pub(crate) fn texture(&self) -> sys::CUtexObject {
        self.tex
    }

    /// The surface object (for the pager).
    pub(crate) fn surface(&self) -> sys::CUsurfObject {
        self.surf
    }
}

impl Drop for BrickCache {
    fn drop(&mut self) {
        let _ = self.ctx.bind_to_thread();
        // SAFETY: each handle was created by this cache and is destroyed once; a zero handle
        // was never created. Errors are ignored: nothing can be done about them in Drop.
        unsafe {
            if self.tex != 0 {
                let _ = sys::cuTexObjectDestroy(self.tex);
            }
            if self.surf != 0 {
                let _ = sys::cuSurfObjectDestroy(self.surf);
            }
            if !self.array.is_null() {
                let _ = sys::cuArrayDestroy(self.array);
            }
        }
    }
}

/// A roughly cubic grid of at most `blocks` blocks (at least one) whose axes do not exceed
/// `max`: [`BlockPool::grid_for`] rounds up, but a memory budget must not be exceeded.
pub fn grid_within(blocks: u32, max: [u32; 3]) -> [u32; 3] {
    let n = blocks.max(1) as u64;
    let max = max.map(|m| m.max(1) as u64);
    let gx = ((n as f64).cbrt().ceil() as u64).clamp(1, max[0]);
    let gy = (((n / gx) as f64).sqrt().floor() as u64).clamp(1, max[1]);
    let gz = (n / (gx * gy)).clamp(1, max[2]);
    [gx as u32, gy as u32, gz as u32]
}

/// One upload of the paging kernel's queue (`VoltUpload` in `kernels/pager.cu`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Upload {
    slot: u32,
    block: [u32; 3],
}
const _: () = assert!(std::mem::size_of::<Upload>() == 16);

/// One pinned staging buffer of the ring.
struct Staging {
    voxels: PinnedHostSlice<f32>,
    queue: PinnedHostSlice<u32>,
    /// Device copy of `voxels`, filled by one DMA copy per launch; the paging kernel reads it.
    dev_stage: CudaSlice<f32>,
    dev_queue: u64,
    /// Recorded after the buffer's last paging launch; the CPU waits on it before refilling.
    done: CudaEvent,
    in_flight: bool,
}

/// Counts and times of one [`Pager`] call.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PagerStats {
    /// Bricks uploaded.
    pub bricks: u64,
    /// `f32` bytes written into the cache (`bricks · B³ · 4`).
    pub bytes: u64,
    /// Stored (file) bytes decoded, when uploading from a file.
    pub stored_bytes: u64,
    /// Chunks paged (staging buffers used): one paging-kernel launch each, two where raw
    /// integer bricks share a chunk with CPU-filled ones.
    pub launches: u32,
    /// Host seconds spent decoding/filling staging buffers.
    pub fill_s: f64,
    /// Host seconds spent waiting for a staging buffer the GPU was still paging from.
    pub wait_s: f64,
    /// Bricks copied by DMA straight from the registered file mapping
    /// ([`Pager::register_source`]), not through staging.
    pub direct_bricks: u64,
    /// DMA copies those took: one per run of bricks adjacent in the file and in a chunk
    /// (`adjacent_runs`); `direct_bricks / direct_copies` is the mean copy in bricks.
    pub direct_copies: u64,
}

impl std::ops::AddAssign for PagerStats {
    fn add_assign(&mut self, o: PagerStats) {
        self.bricks += o.bricks;
        self.bytes += o.bytes;
        self.stored_bytes += o.stored_bytes;
        self.launches += o.launches;
        self.fill_s += o.fill_s;
        self.wait_s += o.wait_s;
        self.direct_bricks += o.direct_bricks;
        self.direct_copies += o.direct_copies;
    }
}

/// Staging buffers per ring when none is given: one being filled, one being paged, one spare.
pub const DEFAULT_RING: usize = 3;
/// Bricks per staging buffer when none is given (64 MiB of 64³ bricks).
pub const DEFAULT_SLOTS: usize = 64;

/// Uploads bricks into a [`BrickCache`] through a ring of pinned staging buffers (see the
/// module documentation).
pub struct Pager {
    ctx: Arc<CudaContext>,
    /// The pager's own stream: copies and paging kernels. By default every upload waits for
    /// the work queued on the device's stream before it and that stream waits for the upload
    /// ([`Pager::overlap`] relaxes both), so callers see one order of operations.
    stream: Arc<CudaStream>,
    /// The second stream: every other chunk's copies and paging kernel, so that a chunk's copy
    /// overlaps the paging kernel of the chunk before. It joins `stream` at the start of each
    /// upload and `stream` joins it at the end, so outside an upload the pager is one stream.
    stream2: Arc<CudaStream>,
    /// Chunks launched in this upload (reset by `begin`): chunk `c` runs on `stream` when
    /// `c` is even.
    chunks: u64,
    brick: u32,
    slots: usize,
    ring: Vec<Staging>,
    next: usize,
    overlap: Overlap,
    /// Recorded after the last deferred upload; the device's stream has not waited for it yet.
    pending: Option<CudaEvent>,
    /// The file mapping registered by [`Pager::register_source`]. Declared after `ring`: it
    /// is unregistered after [`Pager`]'s `Drop` has waited for every copy out of it.
    direct: Option<Registered>,
}

/// A read-only host range (a `.volt` file's mapping) registered with the driver
/// (`cuMemHostRegister`, read-only), so that the copy engine reads brick payloads straight out
/// of it instead of the CPU copying them into staging first. Registering pins every page of
/// the range, reading in whatever is not yet in the page cache.
struct Registered {
    ctx: Arc<CudaContext>,
    base: usize,
    len: usize,
}

impl Registered {
    /// Whether `s` lies inside the registered range.
    fn contains(&self, s: &[u8]) -> bool {
        let p = s.as_ptr() as usize;
        p >= self.base && p + s.len() <= self.base + self.len
    }
}

impl Drop for Registered {
    fn drop(&mut self) {
        let _ = self.ctx.bind_to_thread();
        // SAFETY: `base` was registered in this context by `Pager::register_source` and not
        // unregistered since; the pager waited for every copy out of it before dropping this.
        let _ = unsafe { sys::cuMemHostUnregister(self.base as *mut std::ffi::c_void) };
    }
}

/// How the next upload is ordered against the device's stream (see [`Pager::overlap`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Overlap {
    /// Start without waiting for the work queued on the device's stream (a render in
    /// flight): only for uploads into blocks that work does not read.
    pub concurrent: bool,
    /// Do not make the device's stream wait for the upload now; [`Pager::join_into`] does it
    /// later (so that reading an image rendered before the upload does not wait for it).
    pub deferred: bool,
}

impl std::fmt::Debug for Pager {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pager")
            .field("brick", &self.brick)
            .field("slots", &self.slots)
            .field("buffers", &self.ring.len())
            .finish()
    }
}

impl Pager {
    /// A ring of `buffers` staging buffers of `slots` bricks of `brick³` voxels each, in
    /// pinned host memory (write-combined: CPU threads only write it, the copy engine reads
    /// it), each with a device copy of the same size; the upload queues are mapped.
    pub fn new(gpu: &Gpu, brick: u32, slots: usize, buffers: usize) -> Result<Pager, CudaError> {
        if !gpu.info().can_map_host_memory {
            return Err(CudaError::Limit(format!(
                "{} cannot map pinned host memory, which the pager reads",
                gpu.info().name
            )));
        }
        let (slots, buffers) = (slots.max(1), buffers.max(1));
        let ctx = gpu.ctx.clone();
        let n = (brick as usize).pow(3);
        let flags = sys::CU_MEMHOSTALLOC_DEVICEMAP
            | sys::CU_MEMHOSTALLOC_WRITECOMBINED
            | sys::CU_MEMHOSTALLOC_PORTABLE;
        let mut ring = Vec::with_capacity(buffers);
        for _ in 0..buffers {
            let pinned = |len: usize, what: &str| {
                // SAFETY: the memory is uninitialised; the pager only reads slots that a fill
                // wrote before launching, and `f32`/`u32` have no invalid bit patterns.
                unsafe { ctx.alloc_pinned_with_flags::<f32>(len, flags) }.map_err(|e| {
                    driver_err(
                        format!("allocating {} MiB of pinned {what}", (len * 4) >> 20),
                        e,
                    )
                })
            };
            let voxels = pinned(slots * n, "staging memory")?;
            // SAFETY: as above.
            let queue = unsafe { ctx.alloc_pinned_with_flags::<u32>(slots * 4, flags) }
                .map_err(|e| driver_err("allocating the pinned upload queue", e))?;
            let dev = |p: *const std::ffi::c_void| -> Result<u64, CudaError> {
                let mut d: sys::CUdeviceptr = 0;
                // SAFETY: `p` is the start of a live cuMemHostAlloc allocation made with
                // DEVICEMAP in this context; flags must be 0.
                unsafe { sys::cuMemHostGetDevicePointer_v2(&mut d, p as *mut _, 0) }
                    .result()
                    .map_err(|e| driver_err("cuMemHostGetDevicePointer", e))?;
                Ok(d)
            };
            let dev_stage = gpu
                .stream
                .alloc_zeros::<f32>(slots * n)
                .map_err(|e| alloc_err(&gpu.ctx, "the pager's device staging", slots * n * 4, e))?;
            let dev_queue =
                dev(queue.as_ptr().map_err(|e| driver_err("pinned queue", e))? as *const _)?;
            let done = ctx
                .new_event(None)
                .map_err(|e| driver_err("creating a staging event", e))?;
            ring.push(Staging {
                voxels,
                queue,
                dev_stage,
                dev_queue,
                done,
                in_flight: false,
            });
        }
        // Forked from the device's stream (it waits for the staging's zeroing queued there),
        // at the pager's priority (PagerPriority).
        let stream = gpu
            .ctx
            .new_stream_with_priority(gpu.pager_priority)
            .map_err(|e| driver_err("creating the pager's stream", e))?;
        stream
            .join(&gpu.stream)
            .map_err(|e| driver_err("ordering the pager's stream", e))?;
        let stream2 = gpu
            .ctx
            .new_stream_with_priority(gpu.pager_priority)
            .map_err(|e| driver_err("creating the pager's second stream", e))?;
        stream2
            .join(&stream)
            .map_err(|e| driver_err("ordering the pager's second stream", e))?;
        Ok(Pager {
            ctx,
            stream,
            stream2,
            chunks: 0,
            brick,
            slots,
            ring,
            next: 0,
            overlap: Overlap::default(),
            pending: None,
            direct: None,
        })
    }

    /// Registers `bytes`, a read-only file mapping, with the driver, so that
    /// [`Pager::upload_ready`] copies its raw bricks ([`raw_payload`]) to the device by
    /// DMA straight from it (through no staging buffer and no CPU copy). Replaces an earlier
    /// registration. Returns the seconds registering took: it pins every page of `bytes`, reading
    /// in what is not in the page cache yet, so it costs about one read of the file.
    ///
    /// # Safety
    /// `bytes` must stay mapped and unchanged until this pager is dropped or registers another
    /// range (or [`Pager::unregister_source`]): copies queued out of it read it asynchronously.
    pub unsafe fn register_source(&mut self, gpu: &Gpu, bytes: &[u8]) -> Result<f64, CudaError> {
        self.unregister_source()?;
        if bytes.is_empty() {
            return Err(CudaError::Misuse("registering an empty range".into()));
        }
        let supported = gpu
            .ctx
            .attribute(
                sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_READ_ONLY_HOST_REGISTER_SUPPORTED,
            )
            .map_err(|e| driver_err("querying read-only host registration", e))?;
        if supported == 0 {
            return Err(CudaError::Limit(format!(
                "{} cannot register read-only host memory",
                gpu.info().name
            )));
        }
        let t = Instant::now();
        gpu.ctx
            .bind_to_thread()
            .map_err(|e| driver_err("binding the context", e))?;
        // SAFETY: `bytes` is a live read-only range (the caller keeps it mapped while it is
        // registered); READ_ONLY is what a mapping without write permission needs, and the
        // device only reads it.
        unsafe {
            sys::cuMemHostRegister_v2(
                bytes.as_ptr() as *mut std::ffi::c_void,
                bytes.len(),
                sys::CU_MEMHOSTREGISTER_READ_ONLY,
            )
        }
        .result()
        .map_err(|e| {
            driver_err(
                format!(
                    "registering {} MiB of the file mapping (cuMemHostRegister)",
                    bytes.len() >> 20
                ),
                e,
            )
        })?;
        self.direct = Some(Registered {
            ctx: gpu.ctx.clone(),
            base: bytes.as_ptr() as usize,
            len: bytes.len(),
        });
        Ok(t.elapsed().as_secs_f64())
    }

    /// Waits for the copies out of the registered range and unregisters it (nothing when none
    /// is registered): uploads decode into staging again.
    pub fn unregister_source(&mut self) -> Result<(), CudaError> {
        if self.direct.is_none() {
            return Ok(());
        }
        // Dropped even when waiting fails (a lost device copies nothing any more).
        let r = self.synchronize();
        self.direct = None;
        r
    }

    /// Whether a file mapping is registered ([`Pager::register_source`]).
    pub fn has_source(&self) -> bool {
        self.direct.is_some()
    }

    /// Waits for everything queued on the pager's streams.
    pub fn synchronize(&self) -> Result<(), CudaError> {
        let a = self.stream.synchronize();
        let b = self.stream2.synchronize();
        a.and(b)
            .map_err(|e| driver_err("synchronising the pager's streams", e))
    }

    /// The stream of the next chunk (alternating, see `stream2`).
    fn chunk_stream(&mut self) -> Arc<CudaStream> {
        let s = if self.chunks % 2 == 0 {
            &self.stream
        } else {
            &self.stream2
        };
        self.chunks += 1;
        s.clone()
    }

    /// Sets how the next uploads are ordered against the device's stream.
    pub fn overlap(&mut self, o: Overlap) {
        self.overlap = o;
    }

    /// Makes the device's stream wait for every upload so far (a deferred one included):
    /// what must precede a render that samples the uploaded blocks.
    pub fn join_into(&mut self, gpu: &Gpu) -> Result<(), CudaError> {
        if let Some(e) = self.pending.take() {
            gpu.stream
                .wait(&e)
                .map_err(|e| driver_err("ordering the render after the uploads", e))?;
        }
        Ok(())
    }

    /// Before an upload: unless concurrent, the pager's stream waits for the device's; the
    /// second stream waits for the first (which holds all earlier uploads, see `end`), so that
    /// an upload into a block reused since an earlier upload lands after it.
    fn begin(&mut self, gpu: &Gpu) -> Result<(), CudaError> {
        if !self.overlap.concurrent {
            self.stream
                .join(&gpu.stream)
                .map_err(|e| driver_err("ordering the uploads after earlier work", e))?;
        }
        self.stream2
            .join(&self.stream)
            .map_err(|e| driver_err("ordering the pager's second stream", e))?;
        self.chunks = 0;
        Ok(())
    }

    /// After an upload: the device's stream waits for it now, or at the next
    /// [`Pager::join_into`] when deferred.
    fn end(&mut self, gpu: &Gpu) -> Result<(), CudaError> {
        if let Err(e) = self.stream.join(&self.stream2) {
            // The event below would not cover the second stream's chunks: wait for them here,
            // so that the next upload (which orders itself after `stream` only) still follows.
            let _ = self.stream2.synchronize();
            return Err(driver_err("joining the pager's streams", e));
        }
        let e = self
            .stream
            .record_event(None)
            .map_err(|e| driver_err("recording the uploads' event", e))?;
        if self.overlap.deferred {
            self.pending = Some(e);
            Ok(())
        } else {
            self.pending = None;
            gpu.stream
                .wait(&e)
                .map_err(|e| driver_err("ordering work after the uploads", e))
        }
    }

    /// A pager with the default ring ([`DEFAULT_RING`] buffers of [`DEFAULT_SLOTS`] bricks,
    /// fewer slots for large bricks so that a buffer stays at about 64 MiB).
    pub fn with_defaults(gpu: &Gpu, brick: u32) -> Result<Pager, CudaError> {
        let slots = ((64usize << 20) / block_bytes(brick)).clamp(1, 4 * DEFAULT_SLOTS);
        Pager::new(gpu, brick, slots, DEFAULT_RING)
    }

    /// Brick edge of the staging slots.
    pub fn brick(&self) -> u32 {
        self.brick
    }

    /// Bricks per staging buffer.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// Staging buffers in the ring.
    pub fn buffers(&self) -> usize {
        self.ring.len()
    }

    /// Uploads bricks into blocks `blocks` (indices on the cache's grid, each at most once):
    /// `fill(i, out)` writes brick `i`'s `B³` voxels (x fastest, NaN = missing) into `out`, on
    /// rayon threads, in pinned memory that must only be written. Returns once the last paging
    /// launch is queued; the uploads complete before any later work on the device's stream
    /// (unless [`Overlap::deferred`]: then before the work after [`Pager::join_into`]).
    pub fn upload_with<F>(
        &mut self,
        gpu: &Gpu,
        cache: &mut BrickCache,
        blocks: &[u32],
        fill: F,
    ) -> Result<PagerStats, CudaError>
    where
        F: Fn(usize, &mut [f32]) -> Result<(), CudaError> + Sync,
    {
        self.upload_from(gpu, cache, blocks, &[], DirectKind::F32, fill)
    }

    /// [`Pager::upload_with`], where `direct[i]`, when given, holds brick `i`'s `B³` voxels
    /// as `kind` (little-endian) inside the registered range, copied by DMA from there (`fill`
    /// is not called for it). `direct` may be shorter than `blocks` (missing entries are `None`).
    fn upload_from<F>(
        &mut self,
        gpu: &Gpu,
        cache: &mut BrickCache,
        blocks: &[u32],
        direct: &[Option<&[u8]>],
        kind: DirectKind,
        fill: F,
    ) -> Result<PagerStats, CudaError>
    where
        F: Fn(usize, &mut [f32]) -> Result<(), CudaError> + Sync,
    {
        let n = (self.brick as usize).pow(3);
        let want = n * kind.width();
        for d in direct.iter().flatten() {
            if d.len() != want || !self.direct.as_ref().is_some_and(|r| r.contains(d)) {
                return Err(CudaError::Misuse(format!(
                    "a direct brick of {} bytes outside the registered range (or not {want} bytes)",
                    d.len(),
                )));
            }
        }
        if cache.brick != self.brick {
            return Err(CudaError::Misuse(format!(
                "pager for {}³ bricks used with a cache of {}³ bricks",
                self.brick, cache.brick
            )));
        }
        let mut seen = vec![false; cache.capacity() as usize];
        for &b in blocks {
            if b >= cache.capacity() || std::mem::replace(&mut seen[b as usize], true) {
                return Err(CudaError::Misuse(format!(
                    "block {b} is past the cache's {} blocks or named twice",
                    cache.capacity()
                )));
            }
        }
        let mut stats = PagerStats::default();
        self.begin(gpu)?;
        let r = self.upload_chunks(gpu, cache, blocks, direct, kind, &fill, &mut stats);
        // On every exit, later work on the device's stream follows what was queued (chunks
        // launched before an error still run, and their blocks are marked resident).
        let e = self.end(gpu);
        r?;
        e?;
        Ok(stats)
    }

    #[allow(clippy::too_many_arguments)] // private plumbing of upload_from's arguments
    fn upload_chunks<F>(
        &mut self,
        gpu: &Gpu,
        cache: &mut BrickCache,
        blocks: &[u32],
        direct: &[Option<&[u8]>],
        kind: DirectKind,
        fill: &F,
        stats: &mut PagerStats,
    ) -> Result<(), CudaError>
    where
        F: Fn(usize, &mut [f32]) -> Result<(), CudaError> + Sync,
    {
        let n = (self.brick as usize).pow(3);
        let direct_of = |i: usize| direct.get(i).copied().flatten();
        for (chunk_i, chunk) in blocks.chunks(self.slots).enumerate() {
            let first = chunk_i * self.slots;
            // Slots 0..filled are filled on the CPU and copied from staging; the rest are
            // copied from the registered mapping, in the chunk's order.
            let filled: Vec<usize> = (0..chunk.len())
                .filter(|&j| direct_of(first + j).is_none())
                .collect();
            let copied: Vec<(usize, &[u8])> = (0..chunk.len())
                .filter_map(|j| direct_of(first + j).map(|d| (j, d)))
                .collect();
            let buf = &mut self.ring[self.next];
            if buf.in_flight {
                let t = Instant::now();
                buf.done
                    .synchronize()
                    .map_err(|e| driver_err("waiting for a staging buffer", e))?;
                stats.wait_s += t.elapsed().as_secs_f64();
                buf.in_flight = false;
            }
            let t = Instant::now();
            let voxels = buf
                .voxels
                .as_mut_slice()
                .map_err(|e| driver_err("pinned staging", e))?;
            voxels[..filled.len() * n]
                .par_chunks_mut(n)
                .zip(filled.par_iter())
                .try_for_each(|(out, &j)| fill(first + j, out))?;
            let queue = buf
                .queue
                .as_mut_slice()
                .map_err(|e| driver_err("pinned queue", e))?;
            let order = filled.iter().copied().chain(copied.iter().map(|c| c.0));
            for (slot, j) in order.enumerate() {
                // Raw integer bricks are packed after the f32 slots at their own width, and
                // `volt_pager_typed` reads the queue from its first one: slots count from 0.
                let at = match kind {
                    DirectKind::Int { .. } if slot >= filled.len() => slot - filled.len(),
                    _ => slot,
                };
                let u = Upload {
                    slot: at as u32,
                    block: block_coords(cache.grid, chunk[j]),
                };
                queue[4 * slot..4 * slot + 4].copy_from_slice(bytemuck::cast_slice(&[u]));
            }
            stats.fill_s += t.elapsed().as_secs_f64();
            let sources: Vec<&[u8]> = copied.iter().map(|c| c.1).collect();
            let stream = self.chunk_stream();
            let buf = &mut self.ring[self.next];
            stats.direct_copies += launch_chunk(
                gpu,
                &stream,
                buf,
                cache,
                self.brick,
                filled.len(),
                &sources,
                kind,
            )? as u64;
            stats.direct_bricks += sources.len() as u64;
            self.next = (self.next + 1) % self.ring.len();
            for &b in chunk {
                cache.resident[b as usize] = true;
                // Unknown voxels: checked, unless the caller knows better (upload_ready,
                // upload_store).
                cache.set_check(b, true);
            }
            stats.bricks += chunk.len() as u64;
            stats.bytes += (chunk.len() * n * 4) as u64;
            stats.launches += 1;
        }
        Ok(())
    }

    /// Decodes bricks of a `.volt` file and uploads them: `loads` lists `(block, node)`.
    pub fn upload(
        &mut self,
        gpu: &Gpu,
        cache: &mut BrickCache,
        index: &VoltIndex,
        bytes: &[u8],
        loads: &[(u32, u32)],
    ) -> Result<PagerStats, CudaError> {
        let (stats, _) = self.upload_ready(gpu, cache, index, bytes, loads, &mut HashMap::new())?;
        Ok(stats)
    }

    /// [`Pager::upload`], taking the bricks found in `ready` (decoded ahead by the session's
    /// prefetcher; taken out of it) instead of decoding them: the same voxels either way
    /// ([`crate::store::Decoded`] and [`decode_brick_f32`] share one decoder). Returns the
    /// stats and how many bricks came from `ready`. With a registered file mapping
    /// ([`Pager::register_source`]) holding `bytes`, its raw bricks are copied from there
    /// by DMA instead ([`PagerStats::direct_bricks`]).
    pub fn upload_ready(
        &mut self,
        gpu: &Gpu,
        cache: &mut BrickCache,
        index: &VoltIndex,
        bytes: &[u8],
        loads: &[(u32, u32)],
        ready: &mut HashMap<u32, crate::store::Decoded>,
    ) -> Result<(PagerStats, u64), CudaError> {
        if index.geometry.brick != self.brick {
            return Err(CudaError::Misuse(format!(
                "the file's bricks are {}³, the pager's {}³",
                index.geometry.brick, self.brick
            )));
        }
        for &(_, node) in loads {
            if node as usize >= index.bricks.len() {
                return Err(CudaError::Misuse(format!(
                    "node {node} does not exist ({} nodes)",
                    index.bricks.len()
                )));
            }
        }
        // In file order: raw payloads adjacent in the file land in adjacent slots of a chunk
        // and go in one DMA copy (a 1 MiB copy from the registered mapping reached 47.7 GB/s,
        // 8 MiB 54.3 of the link's 55.2: GPU run 24), and the CPU's reads of the others move
        // forward through the mapping. Which block a node goes to is the caller's; the order
        // of the slots is the pager's.
        let mut loads = loads.to_vec();
        loads.sort_by_key(|&(_, node)| index.bricks[node as usize].offset);
        let loads = &loads[..];
        let n = index.geometry.brick_voxels();
        let taken: Vec<Option<crate::store::Decoded>> = loads
            .iter()
            .map(|&(_, node)| ready.remove(&node).filter(|d| d.voxels().len() == n))
            .collect();
        let blocks: Vec<u32> = loads.iter().map(|l| l.0).collect();
        // Raw f32 bricks of a registered mapping go by DMA from there (a decoded copy taken
        // from `ready` is not needed then).
        let kind = DirectKind::of(index.meta.stored_dtype).unwrap_or(DirectKind::F32);
        let direct: Vec<Option<&[u8]>> = match &self.direct {
            Some(r) if r.contains(bytes) => loads
                .iter()
                .map(|&(_, node)| raw_payload(index, bytes, node))
                .collect(),
            _ => Vec::new(),
        };
        let from_ready = (0..loads.len())
            .filter(|&i| taken[i].is_some() && direct.get(i).is_none_or(|d| d.is_none()))
            .count() as u64;
        let mut stats = self.upload_from(gpu, cache, &blocks, &direct, kind, |i, out| match &taken[i] {
            Some(d) => {
                out.copy_from_slice(d.voxels());
                Ok(())
            }
            None => {
                // One scratch buffer per rayon thread and call would allocate per brick; the
                // decoded bytes are at most one brick, so a thread-local buffer is reused.
                thread_local! {
                    static SCRATCH: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
                }
                SCRATCH.with(|s| {
                    decode_brick_f32(index, bytes, loads[i].1, &mut s.borrow_mut(), out)
                })
            }
        })?;
        stats.stored_bytes = loads
            .iter()
            .map(|l| index.bricks[l.1 as usize].stored_len as u64)
            .sum();
        for &(block, node) in loads {
            cache.set_check(block, may_hold_missing(index, node));
        }
        Ok((stats, from_ready))
    }

    /// Uploads blocks of a CPU [`BrickStore`] into the same blocks of the cache (the store
    /// and the cache must have one grid): what the self-test uses so that both backends
    /// sample identical voxels.
    pub fn upload_store(
        &mut self,
        gpu: &Gpu,
        cache: &mut BrickCache,
        store: &BrickStore,
        blocks: &[u32],
    ) -> Result<PagerStats, CudaError> {
        if store.grid() != cache.grid() || store.brick() != cache.brick() {
            return Err(CudaError::Misuse(format!(
                "store grid {:?} of {}³ vs cache grid {:?} of {}³",
                store.grid(),
                store.brick(),
                cache.grid(),
                cache.brick()
            )));
        }
        let stats = self.upload_with(gpu, cache, blocks, |i, out| {
            let src = store.block(blocks[i]).ok_or_else(|| {
                CudaError::Misuse(format!("store block {} holds no brick", blocks[i]))
            })?;
            out.copy_from_slice(src);
            Ok(())
        })?;
        for &b in blocks {
            cache.set_check(b, store_block_checks(store, b));
        }
        Ok(stats)
    }

    /// Re-launches the paging kernel on the staging buffers as they are (already filled),
    /// `bricks` bricks in total: the transfer alone, for benchmarks. Every slot must have been
    /// filled by an earlier upload (the voxels are whatever is there; slots of bricks copied
    /// straight from a registered mapping were never written in host staging).
    pub(crate) fn repage(
        &mut self,
        gpu: &Gpu,
        cache: &BrickCache,
        bricks: usize,
    ) -> Result<u32, CudaError> {
        let mut launches = 0;
        let mut left = bricks;
        let cap = cache.capacity() as usize;
        let mut block = 0usize;
        self.begin(gpu)?;
        let r = (|| -> Result<(), CudaError> {
            while left > 0 {
                let k = left.min(self.slots);
                let buf = &mut self.ring[self.next];
                if buf.in_flight {
                    buf.done
                        .synchronize()
                        .map_err(|e| driver_err("waiting for a staging buffer", e))?;
                }
                let queue = buf
                    .queue
                    .as_mut_slice()
                    .map_err(|e| driver_err("pinned queue", e))?;
                for j in 0..k {
                    let u = Upload {
                        slot: j as u32,
                        block: block_coords(cache.grid, (block % cap) as u32),
                    };
                    block += 1;
                    queue[4 * j..4 * j + 4].copy_from_slice(bytemuck::cast_slice(&[u]));
                }
                let stream = self.chunk_stream();
                let buf = &mut self.ring[self.next];
                launch_chunk(
                    gpu,
                    &stream,
                    buf,
                    cache,
                    self.brick,
                    k,
                    &[],
                    DirectKind::F32,
                )?;
                self.next = (self.next + 1) % self.ring.len();
                left -= k;
                launches += 1;
            }
            Ok(())
        })();
        let e = self.end(gpu);
        r?;
        e?;
        Ok(launches)
    }
}

/// Pages `filled + direct.len()` slots of `buf` (queue filled): one DMA copy of the first
/// `filled` slots' voxels from the pinned buffer into its device copy, one DMA copy per run of
/// `direct` bricks adjacent in the registered file mapping into the slots after those (packed
/// at `kind`'s width), then the paging kernel from there into the cache (`volt_pager`, and
/// `volt_pager_typed` for raw integer bricks), then `done` recorded and the buffer marked in
/// flight (also when a copy or the launch fails, since copies are queued by then); returns the
/// number of copies from the mapping. Copies and kernel run in `stream`'s order, one after the
/// other (the next chunk goes on the pager's other stream, so its copy overlaps this kernel);
/// reading mapped host memory from the kernel instead reached 79 % of the copy engine's rate on
/// H100, the copy followed by a kernel of one block per brick 72 % (docs/BENCHMARKS.md, GPU
/// runs 1–2), which is why the kernel splits bricks over up to 16 blocks ([`pager_split`]).
#[allow(clippy::too_many_arguments)] // private plumbing of upload_chunks' state
fn launch_chunk(
    gpu: &Gpu,
    stream: &Arc<CudaStream>,
    buf: &mut Staging,
    cache: &BrickCache,
    brick: u32,
    filled: usize,
    direct: &[&[u8]],
    kind: DirectKind,
) -> Result<usize, CudaError> {
    let n = (brick as usize).pow(3);
    let k = filled + direct.len();
    if filled > 0 {
        let len = filled * n;
        let host = buf
            .voxels
            .as_slice()
            .map_err(|e| driver_err("pinned staging", e))?;
        // Asynchronous: the pinned slots are not written again before `done` (recorded
        // below, after the copy in stream order) has completed.
        stream
            .memcpy_htod(&host[..len], &mut buf.dev_stage.slice_mut(..len))
            .map_err(|e| driver_err("copying staging to the device", e))?;
    }
    let copies = match copy_direct(stream, buf, filled * n, direct) {
        Ok(c) => c,
        Err(e) => {
            // Copies before the failed one are queued: the buffer is in flight until they ran.
            if buf.done.record(stream).is_err() {
                let _ = stream.synchronize();
            } else {
                buf.in_flight = true;
            }
            return Err(e);
        }
    };
    let surf = cache.surface();
    let block = pager_block(brick);
    // f32 slots (CPU-filled, and raw f32 bricks) in one launch of `volt_pager`; raw integer
    // bricks, packed after the CPU-filled slots, in one of `volt_pager_typed`.
    let (f32_slots, typed) = match kind {
        DirectKind::F32 => (k, None),
        DirectKind::Int { code, .. } => (filled, Some(code).filter(|_| !direct.is_empty())),
    };
    let mut launched = Ok(());
    if f32_slots > 0 {
        let mut launch = stream.launch_builder(&gpu.kernels.pager);
        launch
            .arg(&surf)
            .arg(&buf.dev_stage)
            .arg(&buf.dev_queue)
            .arg(&brick);
        // SAFETY: the arguments match `volt_pager(cudaSurfaceObject_t, const float*,
        // const VoltUpload*, unsigned int)`; `dev_stage` holds the `f32_slots` slots just
        // copied in this stream's order, and the queue (mapped pinned memory) their entries
        // first; both are owned by the ring, and neither is written again (by the host, or by
        // a copy on either pager stream) before the host has waited for `done`, recorded
        // below after this kernel (`upload_chunks`, `repage`).
        launched = unsafe {
            launch.launch(LaunchConfig {
                grid_dim: (f32_slots as u32, pager_split(brick, block), 1),
                block_dim: block,
                shared_mem_bytes: 0,
            })
        }
        .map(|_| ())
        .map_err(|e| launch_err("volt_pager", e));
    }
    if let (Some(code), Ok(())) = (typed, &launched) {
        let (base, _guard) = buf.dev_stage.device_ptr(stream);
        let staging = base + (filled * n * 4) as u64;
        let queue = buf.dev_queue + (filled * std::mem::size_of::<Upload>()) as u64;
        let mut launch = stream.launch_builder(&gpu.kernels.pager_typed);
        launch
            .arg(&surf)
            .arg(&staging)
            .arg(&queue)
            .arg(&brick)
            .arg(&code);
        // SAFETY: the arguments match `volt_pager_typed(cudaSurfaceObject_t, const unsigned
        // char*, const VoltUpload*, unsigned int, unsigned int)`; from `staging` on,
        // `dev_stage` holds the `direct.len()` bricks of B³·width bytes just copied there
        // (`copy_direct`, in this stream's order), and the queue from entry `filled` on
        // their entries, whose slots count from 0 there (`upload_chunks`).
        launched = unsafe {
            launch.launch(LaunchConfig {
                grid_dim: (direct.len() as u32, pager_split(brick, block), 1),
                block_dim: block,
                shared_mem_bytes: 0,
            })
        }
        .map(|_| ())
        .map_err(|e| launch_err("volt_pager_typed", e));
    }
    match buf.done.record(stream) {
        Ok(()) => buf.in_flight = true,
        Err(e) => {
            // Without the event, nothing may refill the buffer before the stream is idle.
            let _ = stream.synchronize();
            buf.in_flight = false;
            launched?;
            return Err(driver_err("recording a staging event", e));
        }
    }
    launched.map(|()| copies)
}

/// Runs of slices adjacent in memory, in order: `(start, bytes)` of each, one DMA copy apiece.
fn adjacent_runs(slices: &[&[u8]]) -> Vec<(*const u8, usize)> {
    let mut runs: Vec<(*const u8, usize)> = Vec::new();
    for d in slices {
        match runs.last_mut() {
            Some((start, len)) if start.wrapping_add(*len) == d.as_ptr() => *len += d.len(),
            _ => runs.push((d.as_ptr(), d.len())),
        }
    }
    runs
}

/// Queues DMA copies of `direct` (each one brick's payload, inside the pager's registered
/// mapping, checked by [`Pager::upload_from`]) into `buf`'s device copy from float `at` on,
/// packed,
/// one copy per run of bricks adjacent in the file ([`adjacent_runs`]; the pager puts a
/// chunk's bricks in file order); returns the number of copies.
fn copy_direct(
    stream: &Arc<CudaStream>,
    buf: &Staging,
    at: usize,
    direct: &[&[u8]],
) -> Result<usize, CudaError> {
    if direct.is_empty() {
        return Ok(0);
    }
    let total: usize = direct.iter().map(|d| d.len()).sum();
    if at * 4 + total > buf.dev_stage.len() * 4 {
        return Err(CudaError::Misuse(format!(
            "{} direct bytes after float {at} of a {}-float staging copy",
            total,
            buf.dev_stage.len()
        )));
    }
    let runs = adjacent_runs(direct);
    let (base, _guard) = buf.dev_stage.device_ptr(stream);
    let mut dst = base + (at * 4) as u64;
    for &(start, len) in &runs {
        // SAFETY: [start, start + len) lies in the registered, page-locked file mapping (each
        // brick checked by `upload_from`, runs only joined where adjacent), which stays mapped
        // until the pager is dropped after waiting for its copies; [dst, dst + len) lies in
        // `dev_stage` (checked above), which no other copy writes before the host has waited
        // for this buffer's `done` event, recorded after the paging kernel that reads it.
        unsafe {
            sys::cuMemcpyHtoDAsync_v2(
                dst,
                start as *const std::ffi::c_void,
                len,
                stream.cu_stream(),
            )
        }
        .result()
        .map_err(|e| driver_err("copying bricks from the registered file mapping", e))?;
        dst += len as u64;
    }
    Ok(runs.len())
}

impl Drop for Pager {
    fn drop(&mut self) {
        // The pinned buffers may still be read by a queued paging launch.
        let _ = self.ctx.bind_to_thread();
        for b in &self.ring {
            if b.in_flight {
                let _ = b.done.synchronize();
            }
        }
        let _ = self.stream.synchronize();
        let _ = self.stream2.synchronize();
    }
}

/// Thread-block shape of the paging kernel for bricks of edge `brick`: x covers a brick row
/// (in warps), y the rows, 256 threads in all.
fn pager_block(brick: u32) -> (u32, u32, u32) {
    let x = brick.div_ceil(32).clamp(1, 4) * 32;
    (x, 256 / x, 1)
}

/// Thread blocks per brick: at least 16 row steps each, at most 16 blocks. With one block per
/// brick a launch of 64 bricks of 64³ kept half the H100's SMs idle and paged at 72 % of the
/// copy engine's rate (docs/BENCHMARKS.md, GPU run 2).
fn pager_split(brick: u32, block: (u32, u32, u32)) -> u32 {
    (brick * brick / block.1 / 16).clamp(1, 16)
}

/// Whether block `b` of a CPU store, uploaded by [`Pager::upload_store`], is checked for
/// missing voxels: exactly when its voxels (ghosts included) hold a NaN, or it holds no brick.
pub(crate) fn store_block_checks(store: &BrickStore, b: u32) -> bool {
    store.block(b).is_none_or(|v| v.iter().any(|x| x.is_nan()))
}

/// Whether node `node`'s brick may hold a missing voxel, ghosts included: its own core or the
/// core of a brick of the same level next to it (the ghosts are copies of those, DESIGN.md §1)
/// has one. From the brick statistics alone (`valid_fraction`, which covers a core), so
/// without reading a payload; at the volume's boundary the ghosts repeat the brick's own
/// voxels. A ghost border wider than the core (the format allows it; volt-brick writes 2)
/// reaches bricks further away: then always true.
pub(crate) fn may_hold_missing(index: &VoltIndex, node: u32) -> bool {
    let geo = &index.geometry;
    if geo.ghost > geo.core() {
        return true;
    }
    let Some(n) = geo.nodes.get(node as usize) else {
        return true;
    };
    let level = n.level as usize;
    let c = n.coord.map(i64::from);
    for dz in -1..=1 {
        for dy in -1..=1 {
            for dx in -1..=1 {
                let q = [c[0] + dx, c[1] + dy, c[2] + dz];
                if q.iter().any(|&v| v < 0) {
                    continue;
                }
                let Some(m) = geo.node_index(level, q.map(|v| v as u64)) else {
                    continue;
                };
                if index
                    .bricks
                    .get(m as usize)
                    .is_none_or(|b| !super::render::core_all_valid(index, b))
                {
                    return true;
                }
            }
        }
    }
    false
}

/// How the paging kernels read a raw payload copied straight from the file: `F32` as the
/// texels themselves (`volt_pager`), the integer types converted to f32 as the CPU's decoder
/// converts them (`volt_pager_typed`, its `kind` argument).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DirectKind {
    /// Little-endian f32, the texels.
    F32,
    /// An integer type converted on the device.
    Int {
        /// The code `volt_pager_typed` takes: 1 u8, 2 u16, 3 i16, 4 u32.
        code: u32,
        /// Bytes per voxel.
        width: usize,
    },
}

impl DirectKind {
    /// The kind for a stored type; None for f64 (no smaller than the texels it becomes).
    pub fn of(dt: DType) -> Option<DirectKind> {
        let int = |code, width| Some(DirectKind::Int { code, width });
        match dt {
            DType::F32 => Some(DirectKind::F32),
            DType::U8 => int(1, 1),
            DType::U16 => int(2, 2),
            DType::I16 => int(3, 2),
            DType::U32 => int(4, 4),
            DType::F64 => None,
        }
    }

    /// Bytes per voxel of the payload.
    pub fn width(self) -> usize {
        match self {
            DirectKind::F32 => 4,
            DirectKind::Int { width, .. } => width,
        }
    }
}

/// The stored bytes of `node` when the paging kernels can turn them into the `B³` texels the
/// cache holds by themselves: a raw payload of an f32, u8, u16, i16 or u32 file without
/// quantisation or missing code (NaN is missing in a float file, as in the cache; integers
/// have no missing value then), little-endian. What [`Pager::upload_ready`] copies straight
/// from a registered file mapping instead of decoding (see [`DirectKind`]); None for every
/// other brick.
pub fn raw_payload<'a>(index: &VoltIndex, bytes: &'a [u8], node: u32) -> Option<&'a [u8]> {
    let m = &index.meta;
    let kind = DirectKind::of(m.stored_dtype)?;
    if !cfg!(target_endian = "little") || m.quantization.is_some() || m.missing_code().is_some() {
        return None;
    }
    let e = index.entry(node).ok()?;
    if e.kind != BrickKind::Data || e.codec != Codec::None {
        return None;
    }
    let w = kind.width();
    let p = index.try_payload(bytes, node).ok()?;
    (p.len() == index.geometry.brick_voxels() * w && (p.as_ptr() as usize) % w == 0).then_some(p)
}

/// Decodes brick `node` of a `.volt` file into `out` (`B³` values, x fastest) as `f32`, with
/// the CPU store's decoder ([`crate::store`]): empty bricks are NaN, constant bricks their
/// value, integers their value (then the file's quantisation, if any); NaN and the file's
/// `quantization.missing_code` mark missing voxels (the device texture holds `f32` values, so
/// the kernels see a missing quantised voxel exactly as a missing float voxel). `scratch` holds
/// the decoded bytes between calls (one brick at most).
pub fn decode_brick_f32(
    index: &VoltIndex,
    bytes: &[u8],
    node: u32,
    scratch: &mut Vec<u8>,
    out: &mut [f32],
) -> Result<(), CudaError> {
    match crate::store::decode_voxels_into(index, bytes, node, scratch, out) {
        Ok(_) => Ok(()),
        Err(StoreError::Format { node, source }) => Err(CudaError::Brick { node, source }),
        Err(e) => Err(CudaError::Misuse(e.to_string())),
    }
}

/// A whole level-0 volume in one 3D texture (linear filtering, clamp), for the in-core
/// marcher. Texel `i` is voxel `i`.
pub struct VolumeTexture {
    ctx: Arc<CudaContext>,
    array: sys::CUarray,
    tex: sys::CUtexObject,
    dims: [u32; 3],
}

impl std::fmt::Debug for VolumeTexture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VolumeTexture")
            .field("dims", &self.dims)
            .finish()
    }
}

impl VolumeTexture {
    /// Uploads `voxels` (`dims` product values, x fastest, NaN = missing).
    pub fn from_voxels(
        gpu: &Gpu,
        dims: [u32; 3],
        voxels: &[f32],
    ) -> Result<VolumeTexture, CudaError> {
        let n: usize = dims.iter().map(|&d| d as usize).product();
        if voxels.len() != n || n == 0 {
            return Err(CudaError::Misuse(format!(
                "{} voxels for a {dims:?} volume",
                voxels.len()
            )));
        }
        let max = gpu.info().max_texture_3d;
        if (0..3).any(|a| dims[a] > max[a]) {
            return Err(CudaError::Limit(format!(
                "a {dims:?} volume exceeds this device's largest 3D texture {max:?}"
            )));
        }
        let ctx = gpu.ctx.clone();
        let array = array3d(&ctx, "the in-core volume", dims.map(|d| d as usize), false)?;
        let mut vt = VolumeTexture {
            ctx,
            array,
            tex: 0,
            dims,
        };
        let row = dims[0] as usize * 4;
        let copy = sys::CUDA_MEMCPY3D {
            srcXInBytes: 0,
            srcY: 0,
            srcZ: 0,
            srcLOD: 0,
            srcMemoryType: sys::CUmemorytype::CU_MEMORYTYPE_HOST,
            srcHost: voxels.as_ptr() as *const _,
            srcDevice: 0,
            srcArray: std::ptr::null_mut(),
            reserved0: std::ptr::null_mut(),
            srcPitch: row,
            srcHeight: dims[1] as usize,
            dstXInBytes: 0,
            dstY: 0,
            dstZ: 0,
            dstLOD: 0,
            dstMemoryType: sys::CUmemorytype::CU_MEMORYTYPE_ARRAY,
            dstHost: std::ptr::null_mut(),
            dstDevice: 0,
            dstArray: array,
            reserved1: std::ptr::null_mut(),
            dstPitch: 0,
            dstHeight: 0,
            WidthInBytes: row,
            Height: dims[1] as usize,
            Depth: dims[2] as usize,
        };
        // SAFETY: the source is `voxels`, which holds exactly the `row · H · D` bytes described;
        // the destination is the array just created with these extents. cuMemcpy3D from
        // pageable memory returns once the source has been read.
        unsafe { sys::cuMemcpy3D_v2(&copy) }
            .result()
            .map_err(|e| driver_err("uploading the in-core volume", e))?;
        vt.tex = linear_texture(&vt.ctx, array)?;
        Ok(vt)
    }

    /// Assembles level 0 of a `.volt` file (the cores of its level-0 bricks) and uploads it.
    pub fn from_volt(
        gpu: &Gpu,
        index: &VoltIndex,
        bytes: &[u8],
    ) -> Result<VolumeTexture, CudaError> {
        let geo = &index.geometry;
        let dims = geo.dims.map(|d| d as u32);
        let voxels = assemble_level0(index, bytes)?;
        VolumeTexture::from_voxels(gpu, dims, &voxels)
    }

    /// Extent in voxels.
    pub fn dims(&self) -> [u32; 3] {
        self.dims
    }

    pub(crate) fn texture(&self) -> sys::CUtexObject {
        self.tex
    }
}

impl Drop for VolumeTexture {
    fn drop(&mut self) {
        let _ = self.ctx.bind_to_thread();
        // SAFETY: handles created by this object, destroyed once.
        unsafe {
            if self.tex != 0 {
                let _ = sys::cuTexObjectDestroy(self.tex);
            }
            if !self.array.is_null() {
                let _ = sys::cuArrayDestroy(self.array);
            }
        }
    }
}

/// Level 0 of a `.volt` file as one `f32` array (x fastest), from the cores of its level-0
/// bricks, decoded in parallel.
pub fn assemble_level0(index: &VoltIndex, bytes: &[u8]) -> Result<Vec<f32>, CudaError> {
    let geo = &index.geometry;
    let [dx, dy, dz] = geo.dims.map(|d| d as usize);
    let mut out = vec![f32::NAN; dx * dy * dz];
    let lv = &geo.levels[0];
    let (b, g, c) = (geo.brick as usize, geo.ghost as usize, geo.core() as usize);
    let bricks_xy = (lv.bricks[0] * lv.bricks[1]) as usize;
    // One z-slab of bricks per task: slabs own disjoint z ranges of the output.
    let slab = dx * dy * c;
    out.par_chunks_mut(slab)
        .enumerate()
        .try_for_each(|(bz, dst)| -> Result<(), CudaError> {
            let mut scratch = Vec::new();
            let mut brick = vec![0f32; b * b * b];
            for k in 0..bricks_xy {
                let (bx, by) = (k % lv.bricks[0] as usize, k / lv.bricks[0] as usize);
                let node = geo
                    .node_index(0, [bx as u64, by as u64, bz as u64])
                    .expect("a level-0 brick");
                decode_brick_f32(index, bytes, node, &mut scratch, &mut brick)?;
                let nz = dst.len() / (dx * dy);
                for z in 0..nz {
                    for y in (by * c)..((by + 1) * c).min(dy) {
                        let x0 = bx * c;
                        let x1 = ((bx + 1) * c).min(dx);
                        let src = (g + z) * b * b + (g + y - by * c) * b + g;
                        let d = z * dx * dy + y * dx;
                        dst[d + x0..d + x1].copy_from_slice(&brick[src..src + (x1 - x0)]);
                    }
                }
            }
            Ok(())
        })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::write_analytic_volume;
    use volt_format::DType;
    use volt_format::MappedFile;

    fn f(level: usize, i: [u64; 3]) -> f64 {
        if i == [3, 4, 5] && level == 0 {
            return f64::NAN;
        }
        ((i[0] * 7 + i[1] * 3 + i[2] * 11 + level as u64) % 250) as f64
    }

    /// The pager's decoder must give the CPU store's voxels bit for bit, for every type.
    /// Decodes every brick of `path` as the pager does and checks it against the CPU store's
    /// block, bit for bit (any NaN for a NaN); `each` sees every decoded brick.
    fn decode_equals_store(path: &std::path::Path, what: &str, mut each: impl FnMut(&[f32])) {
        let map = MappedFile::open(path).unwrap();
        let index = VoltIndex::parse(map.bytes()).unwrap();
        let n = index.geometry.nodes.len() as u32;
        let mut store = BrickStore::new(16, [n, 1, 1]).unwrap();
        let mut scratch = Vec::new();
        let mut out = vec![0f32; 16 * 16 * 16];
        for node in 0..n {
            store.load(&index, map.bytes(), node, node).unwrap();
            decode_brick_f32(&index, map.bytes(), node, &mut scratch, &mut out).unwrap();
            let want = store.block(node).unwrap();
            assert!(
                want.iter()
                    .zip(&out)
                    .all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())),
                "{what} node {node}"
            );
            each(&out);
        }
    }

    #[test]
    fn decode_matches_brick_store() {
        let dir = tempfile::tempdir().unwrap();
        for dt in DType::ALL {
            let path = dir.path().join(format!("v-{dt}.volt"));
            write_analytic_volume(&path, [40, 23, 17], 16, dt, f).unwrap();
            decode_equals_store(&path, &dt.to_string(), |_| {});
            let map = MappedFile::open(&path).unwrap();
            let index = VoltIndex::parse(map.bytes()).unwrap();
            let n = index.geometry.nodes.len() as u32;
            let mut scratch = Vec::new();
            let mut out = vec![0f32; 16 * 16 * 16];
            assert!(matches!(
                decode_brick_f32(&index, map.bytes(), n, &mut scratch, &mut out),
                Err(CudaError::Brick { .. })
            ));
            assert!(matches!(
                decode_brick_f32(&index, map.bytes(), 0, &mut scratch, &mut out[..5]),
                Err(CudaError::Misuse(_))
            ));
        }
    }

    /// One DMA copy per run: slices are joined only where one ends where the next begins.
    #[test]
    fn adjacent_runs_join_only_touching_slices() {
        let buf = [0u8; 64];
        let p = buf.as_ptr();
        // [0,8) [8,16) touch; [20,24) does not; [24,32) touches it; [0,8) again is not after 32
        let s: Vec<&[u8]> = vec![
            &buf[0..8],
            &buf[8..16],
            &buf[20..24],
            &buf[24..32],
            &buf[0..8],
        ];
        let runs = adjacent_runs(&s);
        let got: Vec<(usize, usize)> = runs
            .iter()
            .map(|&(a, l)| (a as usize - p as usize, l))
            .collect();
        assert_eq!(got, vec![(0, 16), (20, 12), (0, 8)]);
        assert!(adjacent_runs(&[]).is_empty());
        // out of order: adjacent, but the later one first, is two runs
        assert_eq!(adjacent_runs(&[&buf[8..16], &buf[0..8]]).len(), 2);
    }

    /// Exactly the raw data bricks of f32, u8, u16, i16 and u32 files may skip the decoder,
    /// and their payload, read as the paging kernels read it (the value as f32, rounded to
    /// nearest: `volt_pager_typed`), is then the decoder's output bit for bit; nothing of
    /// another type (or constant, or empty) does.
    #[test]
    fn raw_payload_is_the_decoded_brick() {
        let dir = tempfile::tempdir().unwrap();
        for dt in DType::ALL {
            let path = dir.path().join(format!("r-{dt}.volt"));
            // constant where x ≥ 30: bricks that store no payload
            write_analytic_volume(&path, [40, 23, 17], 16, dt, |l, i| {
                if i[0] >= 30 {
                    7.0
                } else {
                    f(l, i)
                }
            })
            .unwrap();
            let map = MappedFile::open(&path).unwrap();
            let index = VoltIndex::parse(map.bytes()).unwrap();
            let kind = DirectKind::of(dt);
            let mut scratch = Vec::new();
            let mut out = vec![0f32; 16 * 16 * 16];
            let (mut raw, mut data) = (0, 0);
            for node in 0..index.bricks.len() as u32 {
                let p = raw_payload(&index, map.bytes(), node);
                let is_data = index.bricks[node as usize].kind == BrickKind::Data;
                data += is_data as u32;
                match (p, kind) {
                    (Some(p), Some(kind)) => {
                        raw += 1;
                        assert!(is_data, "{dt} node {node}");
                        assert_eq!(p.len(), out.len() * kind.width(), "{dt} node {node}");
                        decode_brick_f32(&index, map.bytes(), node, &mut scratch, &mut out)
                            .unwrap();
                        let as_kernel: Vec<u32> = p
                            .chunks_exact(kind.width())
                            .map(|c| {
                                let v = match dt {
                                    DType::U8 => c[0] as f32,
                                    DType::U16 => u16::from_le_bytes([c[0], c[1]]) as f32,
                                    DType::I16 => i16::from_le_bytes([c[0], c[1]]) as f32,
                                    DType::U32 => u32::from_le_bytes(c.try_into().unwrap()) as f32,
                                    DType::F32 => f32::from_le_bytes(c.try_into().unwrap()),
                                    DType::F64 => unreachable!("f64 is never direct"),
                                };
                                v.to_bits()
                            })
                            .collect();
                        let want: Vec<u32> = out.iter().map(|v| v.to_bits()).collect();
                        assert!(as_kernel == want, "{dt} node {node}");
                    }
                    (Some(_), None) => panic!("{dt} node {node}: f64 is never direct"),
                    (None, _) => assert!(kind.is_none() || !is_data, "{dt} node {node}"),
                }
            }
            assert!(
                data > 0 && (data as usize) < index.bricks.len(),
                "{dt}: data and other bricks"
            );
            assert_eq!(raw > 0, kind.is_some(), "{dt}");
            assert_eq!(
                raw_payload(&index, map.bytes(), index.bricks.len() as u32),
                None
            );
        }
    }

    /// The same for a quantised file with a missing code: the pager's texels are NaN where
    /// the CPU store's are, so the kernels see missing quantised voxels as missing floats.
    #[test]
    fn decode_matches_brick_store_with_a_missing_code() {
        let dir = tempfile::tempdir().unwrap();
        let src = dir.path().join("f.volt");
        write_analytic_volume(&src, [40, 23, 17], 16, DType::F32, |l, i| {
            if i[0] < 13 || f(l, i).is_nan() {
                f64::NAN
            } else {
                f(l, i)
            }
        })
        .unwrap();
        for dt in [DType::U8, DType::U16] {
            let path = dir.path().join(format!("q-{dt}.volt"));
            crate::store::write_coded_copy(&src, &path, dt, 0.0, 250.0);
            let mut nan = 0;
            decode_equals_store(&path, &dt.to_string(), |out| {
                nan += out.iter().filter(|v| v.is_nan()).count();
                // a code decoded as a value would be 250 + scale or more
                assert!(out.iter().all(|&v| v.is_nan() || v <= 250.0), "{dt}");
            });
            assert!(nan > 0);
            // quantised, with a missing code: never copied raw (the kernels would not apply
            // either)
            let map = MappedFile::open(&path).unwrap();
            let index = VoltIndex::parse(map.bytes()).unwrap();
            assert!((0..index.bricks.len() as u32)
                .all(|n| raw_payload(&index, map.bytes(), n).is_none()));
        }
    }

    /// `may_hold_missing` never clears a block whose brick holds a NaN anywhere, ghosts
    /// included, and does clear the others: checked against every decoded brick of a volume
    /// whose missing voxels sit in one brick's core (level 0, next to a brick face, so the
    /// neighbour's ghosts copy them) and in a box at level 1.
    #[test]
    fn may_hold_missing_covers_every_brick_with_a_nan() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.volt");
        // 16³ bricks, cores of 12: level-0 voxel x = 12 is brick 1's first core voxel and
        // brick 0's ghost.
        write_analytic_volume(&path, [60, 44, 30], 16, DType::F32, |l, i| {
            if (l == 0 && i == [12, 5, 5]) || (l == 1 && (i[0] >= 20 && i[1] < 3)) {
                f64::NAN
            } else {
                ((i[0] + 2 * i[1] + 3 * i[2]) % 97) as f64
            }
        })
        .unwrap();
        let map = MappedFile::open(&path).unwrap();
        let index = VoltIndex::parse(map.bytes()).unwrap();
        let mut scratch = Vec::new();
        let mut out = vec![0f32; 16 * 16 * 16];
        let (mut clear, mut ghost_only) = (0, 0);
        for node in 0..index.geometry.nodes.len() as u32 {
            decode_brick_f32(&index, map.bytes(), node, &mut scratch, &mut out).unwrap();
            let nan = out.iter().any(|v| v.is_nan());
            let flagged = may_hold_missing(&index, node);
            assert!(
                flagged || !nan,
                "node {node} holds a NaN but is not flagged"
            );
            if !flagged {
                clear += 1;
            }
            if nan && index.bricks[node as usize].stats.valid_fraction == 1.0 {
                ghost_only += 1;
            }
        }
        assert!(clear > 0, "no brick cleared");
        assert!(ghost_only > 0, "no brick whose only NaN are ghosts");
        assert!(may_hold_missing(&index, u32::MAX));
    }

    #[test]
    fn level0_assembly_is_the_volume() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.volt");
        let dims = [37u64, 29, 21];
        write_analytic_volume(&path, dims, 16, DType::F32, f).unwrap();
        let map = MappedFile::open(&path).unwrap();
        let index = VoltIndex::parse(map.bytes()).unwrap();
        let v = assemble_level0(&index, map.bytes()).unwrap();
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let got = v[((z * dims[1] + y) * dims[0] + x) as usize];
                    let want = f(0, [x, y, z]) as f32;
                    assert!(
                        got == want || (got.is_nan() && want.is_nan()),
                        "{x} {y} {z}"
                    );
                }
            }
        }
    }

    #[test]
    fn grid_within_budget() {
        for n in [1u32, 2, 7, 64, 100, 1000, 4095, 100_000, 1 << 22] {
            let g = grid_within(n, [256, 256, 128]);
            let p = g.iter().map(|&x| x as u64).product::<u64>();
            assert!(p <= n as u64 && g.iter().all(|&x| x >= 1), "{n} {g:?}");
            assert!(g[0] <= 256 && g[1] <= 256 && g[2] <= 128);
            if (64..256 * 256 * 128).contains(&n) {
                assert!(p * 10 >= n as u64 * 7, "{n}: {g:?} wastes the budget");
            }
        }
        assert_eq!(grid_within(1 << 30, [256, 256, 128]), [256, 256, 128]);
    }

    #[test]
    fn pager_block_shapes() {
        assert_eq!(pager_block(64), (64, 4, 1));
        assert_eq!(pager_block(16), (32, 8, 1));
        assert_eq!(pager_block(256), (128, 2, 1));
        assert_eq!(pager_block(33), (64, 4, 1));
        assert_eq!(pager_split(64, pager_block(64)), 16);
        assert_eq!(pager_split(16, pager_block(16)), 2);
        assert_eq!(pager_split(8, pager_block(8)), 1);
    }
}
