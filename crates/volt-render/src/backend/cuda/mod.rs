//! The CUDA backend: the brick cache in a 3D texture, the pager, and the paged ray caster
//! (DESIGN.md §4), plus an in-core marcher for benchmarks.
//!
//! Nothing CUDA is needed to *build* this module: cudarc loads `libcuda.so` and `libnvrtc.so`
//! at run time. Every entry point probes for them first, so a machine without a GPU gets
//! [`CudaError::NoDriver`] / [`CudaError::NoNvrtc`] / [`CudaError::NoDevice`], never a panic.
//! Kernels are compiled at start-up with NVRTC for the device's own architecture and cached on
//! disk ([`nvrtc`]).
//!
//! # Files
//! - [`nvrtc`]: kernel sources (embedded from `kernels/`), compilation, the on-disk cache.
//! - [`cache`]: [`BrickCache`] (3D CUDA array + texture + surface), [`Pager`] (pinned staging
//!   ring filled by CPU threads, paging kernel), [`VolumeTexture`] for the in-core marcher.
//! - [`render`]: [`RayGen`], [`Renderer`] (frame constants, page-table upload, LUT texture,
//!   launch, read-back).
//! - [`session`]: [`CudaBackend`], the session's `Backend` on the GPU.
//! - [`selftest`](mod@selftest): CPU-vs-GPU parity and analytic checks, run on the device machine.
//! - [`bench`](mod@bench): paging, in-core vs paged, and per-frame timing.
//! - `emulation` (tests only): the kernels compiled as host C++ (`kernels/host_emu.h`)
//!   against the CPU backend, on machines without a GPU.
//! - `gpu_tests` (tests only): the self-test and benchmarks as `#[ignore]`d tests, so that
//!   the library's test binary runs them on the GPU machine (`scripts/gpu/run_all.sh`).
//!
//! # Use
//! ```no_run
//! # fn main() -> Result<(), volt_render::backend::cuda::CudaError> {
//! use volt_render::backend::cuda::{available, Gpu};
//! let info = available()?; // Err without a usable GPU; never panics
//! let gpu = Gpu::open(0)?; // compiles (or loads cached) kernels
//! # Ok(()) }
//! ```
//!
//! # Device choice
//! Ordinal 0 is the first device that `CUDA_VISIBLE_DEVICES` leaves visible (the driver
//! applies the variable), so array jobs pinned to one GPU each need nothing more.

#![allow(unsafe_code)] // the driver's arrays, textures and surfaces; each block has a SAFETY note

pub mod bench;
pub mod cache;
mod emulation;
mod gpu_tests;
pub mod nvrtc;
pub mod render;
pub mod selftest;
pub mod session;

use std::sync::Arc;

use cudarc::driver::sys::{self, CUdevice_attribute as Attr};
use cudarc::driver::{CudaContext, CudaFunction, CudaModule, CudaStream, DriverError};
use volt_format::page_table::MAX_BLOCKS;

pub use cache::{
    decode_brick_f32, raw_payload, BrickCache, Overlap, Pager, PagerStats, VolumeTexture,
};
pub use render::{RayGen, RenderKernel, Renderer, BLOCK, BLOCK_SHAPES};
pub use selftest::{selftest, SelftestOptions, SelftestReport};
pub use session::CudaBackend;

/// Errors of the CUDA backend. Each says what failed and, where there is one, what to do.
#[derive(Debug, thiserror::Error)]
pub enum CudaError {
    /// `libcuda.so` (the driver library) cannot be loaded.
    #[error("no CUDA driver: libcuda.so cannot be loaded (no NVIDIA driver installed, or not on the loader path); use the CPU backend")]
    NoDriver,
    /// `libnvrtc.so` (CUDA's run-time compiler, needed to build the kernels) cannot be loaded.
    #[error("no NVRTC: libnvrtc.so.13 cannot be loaded; install the CUDA 13 toolkit or the `nvidia-cuda-nvrtc` wheel and put its lib folder on LD_LIBRARY_PATH (see scripts/ci/nvrtc.sh)")]
    NoNvrtc,
    /// The driver works but shows no device.
    #[error("no CUDA device visible{}", match .visible { Some(v) => format!(" (CUDA_VISIBLE_DEVICES={v:?})"), None => String::new() })]
    NoDevice {
        /// `CUDA_VISIBLE_DEVICES`, if set.
        visible: Option<String>,
    },
    /// The requested ordinal does not exist.
    #[error("CUDA device {ordinal} requested but only {count} visible")]
    BadOrdinal {
        /// Requested ordinal.
        ordinal: usize,
        /// Devices visible.
        count: usize,
    },
    /// The device has too little memory for what was asked.
    #[error("out of device memory allocating {what} ({} MiB; {} of {} MiB free): try a smaller --cache", .bytes >> 20, .free >> 20, .total >> 20)]
    OutOfMemory {
        /// What was being allocated.
        what: String,
        /// Its size in bytes.
        bytes: usize,
        /// Free device memory at the time, bytes.
        free: usize,
        /// Total device memory, bytes.
        total: usize,
    },
    /// A kernel could not be launched, or failed without losing the device.
    #[error("kernel {kernel} failed: {message}")]
    Launch {
        /// Kernel name.
        kernel: String,
        /// The driver's error.
        message: String,
    },
    /// The context is unusable (illegal address, hardware error, device fell off the bus…):
    /// every later call would fail too. The process must create a new context (restart).
    #[error("the CUDA device was lost during {what}: {message}; results of this context are invalid, restart the process")]
    DeviceLost {
        /// What was running.
        what: String,
        /// The driver's error.
        message: String,
    },
    /// A kernel did not compile: the file and NVRTC's log.
    #[error("compiling kernels/{file} for {arch} failed:\n{log}")]
    Compile {
        /// Kernel file under `kernels/`.
        file: String,
        /// Target architecture (`sm_90`).
        arch: String,
        /// NVRTC's log.
        log: String,
    },
    /// An NVRTC call other than compilation failed.
    #[error("NVRTC: {what}: {message}")]
    Nvrtc {
        /// The call.
        what: String,
        /// NVRTC's error.
        message: String,
    },
    /// The device cannot hold what the page-table encoding or the request needs.
    #[error("device limit: {0}")]
    Limit(String),
    /// The caller asked for something this backend does not do, or passed inconsistent data.
    #[error("{0}")]
    Misuse(String),
    /// Render parameters or the page table are invalid (the same checks as the CPU backend).
    #[error(transparent)]
    Render(#[from] super::RenderError),
    /// A brick could not be decoded.
    #[error("brick {node}: {source}")]
    Brick {
        /// Node of the brick.
        node: u32,
        /// What the format layer said.
        #[source]
        source: volt_format::FormatError,
    },
    /// Any other driver error, with the call that returned it.
    #[error("CUDA driver: {what}: {message}")]
    Driver {
        /// The call or operation.
        what: String,
        /// The driver's error.
        message: String,
    },
}

fn error_name(e: &DriverError) -> String {
    // Naming an error goes through the driver library, which may be absent (tests).
    if !driver_present() {
        return format!("{:?}", e.0);
    }
    match (e.error_name(), e.error_string()) {
        (Ok(n), Ok(s)) => format!("{} ({})", n.to_string_lossy(), s.to_string_lossy()),
        _ => format!("{:?}", e.0),
    }
}

/// Errors after which the context is dead (sticky errors).
fn is_sticky(e: &DriverError) -> bool {
    use sys::CUresult::*;
    matches!(
        e.0,
        CUDA_ERROR_ILLEGAL_ADDRESS
            | CUDA_ERROR_LAUNCH_TIMEOUT
            | CUDA_ERROR_HARDWARE_STACK_ERROR
            | CUDA_ERROR_ILLEGAL_INSTRUCTION
            | CUDA_ERROR_MISALIGNED_ADDRESS
            | CUDA_ERROR_INVALID_ADDRESS_SPACE
            | CUDA_ERROR_INVALID_PC
            | CUDA_ERROR_LAUNCH_FAILED
            | CUDA_ERROR_ECC_UNCORRECTABLE
            | CUDA_ERROR_NVLINK_UNCORRECTABLE
            | CUDA_ERROR_CONTEXT_IS_DESTROYED
            | CUDA_ERROR_DEVICE_UNAVAILABLE
            | CUDA_ERROR_DEINITIALIZED
            | CUDA_ERROR_ASSERT
            | CUDA_ERROR_EXTERNAL_DEVICE
            | CUDA_ERROR_UNKNOWN
    )
}

/// A driver error of `what`, classified (lost device, no device, other).
pub(crate) fn driver_err(what: impl Into<String>, e: DriverError) -> CudaError {
    use sys::CUresult::*;
    let what = what.into();
    let message = error_name(&e);
    if is_sticky(&e) {
        return CudaError::DeviceLost { what, message };
    }
    match e.0 {
        CUDA_ERROR_NO_DEVICE => CudaError::NoDevice {
            visible: std::env::var("CUDA_VISIBLE_DEVICES").ok(),
        },
        _ => CudaError::Driver { what, message },
    }
}

/// A launch error of kernel `kernel`.
pub(crate) fn launch_err(kernel: &str, e: DriverError) -> CudaError {
    if is_sticky(&e) {
        return CudaError::DeviceLost {
            what: format!("kernel {kernel}"),
            message: error_name(&e),
        };
    }
    CudaError::Launch {
        kernel: kernel.into(),
        message: error_name(&e),
    }
}

/// An allocation error: out-of-memory becomes [`CudaError::OutOfMemory`] with the free and
/// total memory at the time.
pub(crate) fn alloc_err(
    ctx: &CudaContext,
    what: impl Into<String>,
    bytes: usize,
    e: DriverError,
) -> CudaError {
    if e.0 == sys::CUresult::CUDA_ERROR_OUT_OF_MEMORY {
        let (free, total) = ctx.mem_get_info().unwrap_or((0, 0));
        return CudaError::OutOfMemory {
            what: what.into(),
            bytes,
            free,
            total,
        };
    }
    driver_err(what, e)
}

/// What [`available`] found.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeviceInfo {
    /// Ordinal among the visible devices.
    pub ordinal: usize,
    /// Devices visible (after `CUDA_VISIBLE_DEVICES`).
    pub device_count: usize,
    /// Device name (e.g. "NVIDIA H100 80GB HBM3").
    pub name: String,
    /// Compute capability (major, minor); kernels are compiled for `sm_{major}{minor}`.
    pub compute_capability: (i32, i32),
    /// Total device memory, bytes.
    pub total_mem: usize,
    /// Multiprocessors.
    pub multiprocessors: i32,
    /// Largest 3D texture, texels along x, y, z.
    pub max_texture_3d: [u32; 3],
    /// Largest 3D surface, elements along x, y, z.
    pub max_surface_3d: [u32; 3],
    /// Largest 1D texture on a CUDA array (bounds the LUT size).
    pub max_texture_1d: u32,
    /// Whether pinned host memory can be mapped into the device's address space.
    pub can_map_host_memory: bool,
    /// Driver API version (e.g. 13000 for CUDA 13.0).
    pub driver_version: i32,
    /// NVRTC version.
    pub nvrtc_version: (i32, i32),
    /// `CUDA_VISIBLE_DEVICES`, if set.
    pub visible_devices: Option<String>,
}

impl DeviceInfo {
    /// `sm_XY` number of the device (90 for compute capability 9.0).
    pub fn sm(&self) -> u32 {
        (self.compute_capability.0 * 10 + self.compute_capability.1) as u32
    }

    /// Largest cache-block grid for bricks of edge `brick`: what both the 3D texture / surface
    /// limits and the page table's 12/11/7-bit block coordinates allow.
    pub fn max_block_grid(&self, brick: u32) -> [u32; 3] {
        let b = brick.max(1);
        [0, 1, 2]
            .map(|a| (self.max_texture_3d[a].min(self.max_surface_3d[a]) / b).min(MAX_BLOCKS[a]))
    }

    /// One line for logs.
    pub fn summary(&self) -> String {
        format!(
            "{} (sm_{}, {} SMs, {} MiB, driver {}.{}, NVRTC {}.{}, 3D texture ≤ {:?})",
            self.name,
            self.sm(),
            self.multiprocessors,
            self.total_mem >> 20,
            self.driver_version / 1000,
            (self.driver_version % 1000) / 10,
            self.nvrtc_version.0,
            self.nvrtc_version.1,
            self.max_texture_3d
        )
    }
}

/// Whether `libcuda.so` can be loaded (calling the driver without this check panics when it
/// is missing).
pub fn driver_present() -> bool {
    // SAFETY: only tries to dlopen the library under its candidate names.
    unsafe { sys::is_culib_present() }
}

/// Device 0 as the backend would use it, or why not: no driver, no NVRTC, no device. Never
/// panics without CUDA. Creates no context (cheap), but initialises the driver.
pub fn available() -> Result<DeviceInfo, CudaError> {
    device_info(0)
}

/// As [`available`], for device `ordinal`.
pub fn device_info(ordinal: usize) -> Result<DeviceInfo, CudaError> {
    if !driver_present() {
        return Err(CudaError::NoDriver);
    }
    let nvrtc_version = nvrtc::nvrtc_version()?;
    cudarc::driver::result::init().map_err(|e| driver_err("cuInit", e))?;
    let count = cudarc::driver::result::device::get_count()
        .map_err(|e| driver_err("cuDeviceGetCount", e))?
        .max(0) as usize;
    if count == 0 {
        return Err(CudaError::NoDevice {
            visible: std::env::var("CUDA_VISIBLE_DEVICES").ok(),
        });
    }
    if ordinal >= count {
        return Err(CudaError::BadOrdinal { ordinal, count });
    }
    let dev = cudarc::driver::result::device::get(ordinal as i32)
        .map_err(|e| driver_err("cuDeviceGet", e))?;
    let attr = |a: Attr| -> Result<i32, CudaError> {
        // SAFETY: `dev` came from cuDeviceGet of a valid ordinal.
        unsafe { cudarc::driver::result::device::get_attribute(dev, a) }
            .map_err(|e| driver_err(format!("cuDeviceGetAttribute({a:?})"), e))
    };
    let u = |v: i32| v.max(0) as u32;
    let name = cudarc::driver::result::device::get_name(dev)
        .map_err(|e| driver_err("cuDeviceGetName", e))?;
    // SAFETY: as above.
    let total_mem = unsafe { cudarc::driver::result::device::total_mem(dev) }
        .map_err(|e| driver_err("cuDeviceTotalMem", e))?;
    let mut driver_version = 0;
    // SAFETY: the library is present and initialised; the pointer is to a live local.
    unsafe { sys::cuDriverGetVersion(&mut driver_version) }
        .result()
        .map_err(|e| driver_err("cuDriverGetVersion", e))?;
    Ok(DeviceInfo {
        ordinal,
        device_count: count,
        name,
        compute_capability: (
            attr(Attr::CU_DEVICE_ATTRIBUTE_COMPUTE_CAPABILITY_MAJOR)?,
            attr(Attr::CU_DEVICE_ATTRIBUTE_COMPUTE_CAPABILITY_MINOR)?,
        ),
        total_mem,
        multiprocessors: attr(Attr::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)?,
        max_texture_3d: [
            u(attr(Attr::CU_DEVICE_ATTRIBUTE_MAXIMUM_TEXTURE3D_WIDTH)?),
            u(attr(Attr::CU_DEVICE_ATTRIBUTE_MAXIMUM_TEXTURE3D_HEIGHT)?),
            u(attr(Attr::CU_DEVICE_ATTRIBUTE_MAXIMUM_TEXTURE3D_DEPTH)?),
        ],
        max_surface_3d: [
            u(attr(Attr::CU_DEVICE_ATTRIBUTE_MAXIMUM_SURFACE3D_WIDTH)?),
            u(attr(Attr::CU_DEVICE_ATTRIBUTE_MAXIMUM_SURFACE3D_HEIGHT)?),
            u(attr(Attr::CU_DEVICE_ATTRIBUTE_MAXIMUM_SURFACE3D_DEPTH)?),
        ],
        max_texture_1d: u(attr(Attr::CU_DEVICE_ATTRIBUTE_MAXIMUM_TEXTURE1D_WIDTH)?),
        can_map_host_memory: attr(Attr::CU_DEVICE_ATTRIBUTE_CAN_MAP_HOST_MEMORY)? != 0,
        driver_version,
        nvrtc_version,
        visible_devices: std::env::var("CUDA_VISIBLE_DEVICES").ok(),
    })
}

/// The loaded kernels.
#[derive(Debug)]
pub(crate) struct Kernels {
    /// The render kernels, in the order of [`RenderKernel::ALL`].
    pub(crate) render: Vec<CudaFunction>,
    pub(crate) find_leaves: CudaFunction,
    pub(crate) probe_texture: CudaFunction,
    pub(crate) pager: CudaFunction,
    /// The paging kernel for raw integer bricks (converted to f32 as it writes them).
    pub(crate) pager_typed: CudaFunction,
    pub(crate) incore: CudaFunction,
    /// The walks and the fallback of the `Segments` variants (their march is in `render`),
    /// the walks in the order of [`render::SEG_WALKS`].
    pub(crate) seg_walk: Vec<CudaFunction>,
    pub(crate) seg_fallback: CudaFunction,
    _modules: Vec<Arc<CudaModule>>,
}

/// How long start-up took and whether the kernels came from the disk cache.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StartupReport {
    /// Seconds spent compiling or reading cached kernels.
    pub compile_s: f64,
    /// Kernel files read from the cache (the rest were compiled).
    pub cached: usize,
    /// Kernel files compiled now.
    pub compiled: usize,
    /// Compiler warnings, per file (empty when clean).
    pub warnings: Vec<(String, String)>,
}

/// Where the pager's streams stand against the render stream for the block scheduler.
///
/// With `--overlap on`, the next frame's paging kernels run while the current frame renders;
/// a thread block of either that is waiting for an SM is started in priority order, so `Low`
/// lets the render take the SMs first and the uploads fill in behind it. `VOLT_PAGER_PRIORITY=
/// low|same` picks (a benchmark switch: `scripts/gpu/scale.sh` compares both); frames are the
/// same either way, since the streams are ordered by events where they share data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PagerPriority {
    /// The device's lowest stream priority (the render stream has the highest).
    Low,
    /// The render stream's priority.
    Same,
}

/// Whether the pager copies raw bricks ([`raw_payload`]: f32, u8, u16, i16, u32; integers are
/// converted on the device) by DMA straight from the `.volt` file's mapping, registered with
/// the driver ([`Pager::register_source`]), instead of through the staging
/// buffers that CPU threads fill (`VOLT_PAGER_DIRECT`). On a host whose PCIe outruns the CPU's
/// copies into staging (55 GB/s against 39, GPU run 23) the CPU copy is what limits paging.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DirectPaging {
    /// When the file has raw bricks and is at most a quarter of the memory this process
    /// may use ([`host_memory_bytes`]; registering pins all of it at start-up, reading in what
    /// is not cached yet); staging where the driver refuses.
    Auto,
    /// Whenever the file has raw bricks; an error where the driver refuses.
    On,
    /// Never: every brick through staging.
    Off,
}

impl DirectPaging {
    /// The default when `VOLT_PAGER_DIRECT` is unset.
    pub const DEFAULT: DirectPaging = DirectPaging::Auto;

    /// `VOLT_PAGER_DIRECT` (`auto`, `on` or `off`), else [`DirectPaging::DEFAULT`]; any other
    /// value is an error naming the choices.
    pub fn from_env() -> Result<DirectPaging, CudaError> {
        Self::parse(&std::env::var("VOLT_PAGER_DIRECT").unwrap_or_default())
    }

    fn parse(v: &str) -> Result<DirectPaging, CudaError> {
        match v {
            "" | "auto" => Ok(DirectPaging::Auto),
            "on" => Ok(DirectPaging::On),
            "off" => Ok(DirectPaging::Off),
            other => Err(CudaError::Misuse(format!(
                "VOLT_PAGER_DIRECT={other}: expected auto, on or off"
            ))),
        }
    }

    /// Whether to register a mapping of `file_bytes` bytes holding raw bricks (`raw`), on
    /// a host of `host_bytes` of memory (None: unknown).
    pub fn wants(self, raw: bool, file_bytes: u64, host_bytes: Option<u64>) -> bool {
        match self {
            DirectPaging::Off => false,
            DirectPaging::On => raw,
            DirectPaging::Auto => raw && host_bytes.is_some_and(|m| file_bytes <= m / 4),
        }
    }
}

/// The memory this process may use: the host's (`MemTotal` of /proc/meminfo) or the smallest
/// `memory.max` of its cgroup (v2) and the cgroup's ancestors (a batch job's or a container's
/// limit), whichever is smaller; None where neither can be read. Pinned page-cache pages count
/// against a cgroup's limit.
pub fn host_memory_bytes() -> Option<u64> {
    let total = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|info| {
            let line = info.lines().find(|l| l.starts_with("MemTotal:"))?;
            let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
            kib.checked_mul(1024)
        });
    let own = std::fs::read_to_string("/proc/self/cgroup").unwrap_or_default();
    let cgroup = cgroup_dirs(&own)
        .iter()
        .filter_map(|d| std::fs::read_to_string(format!("/sys/fs/cgroup{d}/memory.max")).ok())
        .filter_map(|v| v.trim().parse::<u64>().ok())
        .min();
    match (total, cgroup) {
        (Some(t), Some(c)) => Some(t.min(c)),
        (t, c) => t.or(c),
    }
}

/// The cgroup v2 folders whose `memory.max` bound this process, given /proc/self/cgroup: its
/// own (the `0::PATH` line) and every ancestor, up to the root of the hierarchy as mounted.
fn cgroup_dirs(proc_self_cgroup: &str) -> Vec<String> {
    let Some(path) = proc_self_cgroup
        .lines()
        .find_map(|l| l.strip_prefix("0::"))
        .map(|p| p.trim().trim_end_matches('/'))
    else {
        return vec![String::new()];
    };
    let mut dirs = vec![String::new()];
    let mut at = String::new();
    for part in path.split('/').filter(|p| !p.is_empty()) {
        at.push('/');
        at.push_str(part);
        dirs.push(at.clone());
    }
    dirs
}

impl PagerPriority {
    /// The default when `VOLT_PAGER_PRIORITY` is unset.
    pub const DEFAULT: PagerPriority = PagerPriority::Same;

    /// `VOLT_PAGER_PRIORITY` (`low` or `same`), else [`PagerPriority::DEFAULT`].
    pub fn from_env() -> PagerPriority {
        Self::parse(&std::env::var("VOLT_PAGER_PRIORITY").unwrap_or_default())
    }

    fn parse(v: &str) -> PagerPriority {
        match v {
            "low" => PagerPriority::Low,
            "same" => PagerPriority::Same,
            _ => PagerPriority::DEFAULT,
        }
    }
}

/// An open device: context, the stream renders and read-backs are ordered on, loaded kernels.
///
/// The pager has a stream of its own, ordered against this one by events (`Pager::overlap`):
/// by default each upload waits for the work queued here and this stream waits for the upload,
/// so the pager's writes through the surface are visible to the texture of any later render
/// (DESIGN.md §4); with a render in flight, uploads into blocks it does not sample run beside
/// it.
pub struct Gpu {
    pub(crate) ctx: Arc<CudaContext>,
    pub(crate) stream: Arc<CudaStream>,
    /// The priority the pager's streams are created with (see [`PagerPriority`]).
    pub(crate) pager_priority: i32,
    pub(crate) kernels: Kernels,
    info: DeviceInfo,
    startup: StartupReport,
}

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gpu").field("info", &self.info).finish()
    }
}

impl Gpu {
    /// Opens device `ordinal`: checks the device limits against the page-table encoding,
    /// creates the context and stream, and compiles (or loads from the disk cache) every
    /// kernel for the device's architecture.
    pub fn open(ordinal: usize) -> Result<Gpu, CudaError> {
        let info = device_info(ordinal)?;
        if info.compute_capability.0 < 5 {
            return Err(CudaError::Limit(format!(
                "{} is compute capability {}.{}; the kernels need 5.0 or newer",
                info.name, info.compute_capability.0, info.compute_capability.1
            )));
        }
        if info.max_block_grid(8).contains(&0) {
            return Err(CudaError::Limit(format!(
                "{}: 3D textures of at most {:?} texels cannot hold one cache block",
                info.name, info.max_texture_3d
            )));
        }
        let ctx = CudaContext::new(ordinal).map_err(|e| driver_err("creating the context", e))?;
        // SAFETY: cudarc's per-buffer events (for cross-stream hazards) are not needed: the
        // pager's device staging is allocated and zeroed on the stream below before the pager's
        // streams fork from it, then used on either pager stream, one chunk at a time: a
        // buffer is written again only after the host has waited for the event recorded after
        // its last paging kernel (cache.rs `Staging::done`), and freed after `Pager::drop` has
        // synchronised both streams; everything else is on the stream below, and the streams
        // are ordered by explicit events where they meet (the brick cache; see cache.rs
        // `Pager::overlap`).
        unsafe { ctx.disable_event_tracking() };
        // The render stream gets the device's highest priority, so that with a render and
        // uploads for the next frame both queued, the block scheduler starts the render's
        // blocks first; the pager's streams get the lowest or the same (see PagerPriority).
        // Devices without priorities report (0, 0), which makes both plain streams.
        ctx.bind_to_thread()
            .map_err(|e| driver_err("binding the context", e))?;
        let (least, greatest) = cudarc::driver::result::stream::get_priority_range()
            .map_err(|e| driver_err("cuCtxGetStreamPriorityRange", e))?;
        let stream = ctx
            .new_stream_with_priority(greatest)
            .map_err(|e| driver_err("creating the stream", e))?;
        let pager_priority = match PagerPriority::from_env() {
            PagerPriority::Low => least,
            PagerPriority::Same => greatest,
        };
        let t = std::time::Instant::now();
        let dir = nvrtc::cache_dir();
        let mut startup = StartupReport::default();
        let mut modules = Vec::new();
        let mut load = |src: &nvrtc::KernelSource| -> Result<Arc<CudaModule>, CudaError> {
            let c = nvrtc::compile_cached(src, info.sm(), dir.as_deref())?;
            if c.from_cache {
                startup.cached += 1;
            } else {
                startup.compiled += 1;
            }
            if !c.log.is_empty() {
                startup.warnings.push((src.file.to_string(), c.log.clone()));
            }
            let m = ctx
                .load_module(cudarc::nvrtc::Ptx::from_binary(c.cubin))
                .map_err(|e| driver_err(format!("loading kernels/{}", src.file), e))?;
            modules.push(m.clone());
            Ok(m)
        };
        let render_m = load(&nvrtc::RENDER)?;
        let pager_m = load(&nvrtc::PAGER)?;
        let incore_m = load(&nvrtc::INCORE)?;
        startup.compile_s = t.elapsed().as_secs_f64();
        let f = |m: &Arc<CudaModule>, name: &str| {
            m.load_function(name)
                .map_err(|e| driver_err(format!("loading kernel {name}"), e))
        };
        let kernels = Kernels {
            render: RenderKernel::ALL
                .iter()
                .map(|k| f(&render_m, k.function()))
                .collect::<Result<_, _>>()?,
            find_leaves: f(&render_m, "volt_find_leaves")?,
            probe_texture: f(&render_m, "volt_probe_texture")?,
            pager: f(&pager_m, "volt_pager")?,
            pager_typed: f(&pager_m, "volt_pager_typed")?,
            incore: f(&incore_m, "volt_incore")?,
            seg_walk: render::SEG_WALKS
                .iter()
                .map(|&(_, name)| f(&render_m, name))
                .collect::<Result<_, _>>()?,
            seg_fallback: f(&render_m, "volt_seg_fallback")?,
            _modules: modules,
        };
        Ok(Gpu {
            ctx,
            stream,
            pager_priority,
            kernels,
            info,
            startup,
        })
    }

    /// The device.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    /// How the kernels were obtained.
    pub fn startup(&self) -> &StartupReport {
        &self.startup
    }

    /// Free and total device memory, bytes.
    pub fn mem_info(&self) -> Result<(usize, usize), CudaError> {
        self.ctx
            .mem_get_info()
            .map_err(|e| driver_err("cuMemGetInfo", e))
    }

    /// Waits for all queued work; reports the first asynchronous failure (a kernel that
    /// faulted shows up here as [`CudaError::DeviceLost`]).
    pub fn synchronize(&self) -> Result<(), CudaError> {
        self.stream
            .synchronize()
            .map_err(|e| driver_err("synchronising the stream", e))
    }

    /// Registers, local memory (spills) and static shared memory of each kernel, for logs:
    /// a render kernel with local memory has spilled, which costs time.
    pub fn kernel_resources(&self) -> Vec<(String, i32, i32, i32)> {
        let k = &self.kernels;
        RenderKernel::ALL
            .iter()
            .map(|r| (r.function(), &k.render[r.index()]))
            .chain([
                ("volt_pager", &k.pager),
                ("volt_pager_typed", &k.pager_typed),
                ("volt_incore", &k.incore),
                ("volt_seg_fallback", &k.seg_fallback),
            ])
            .chain(render::SEG_WALKS.iter().map(|&(_, n)| n).zip(&k.seg_walk))
            .map(|(n, f)| {
                (
                    n.to_string(),
                    f.num_regs().unwrap_or(-1),
                    f.local_size_bytes().unwrap_or(-1),
                    f.shared_size_bytes().unwrap_or(-1),
                )
            })
            .collect()
    }

    /// A timing event on the stream (for benchmarks).
    pub(crate) fn timer(&self) -> Result<cudarc::driver::CudaEvent, CudaError> {
        let e = self
            .ctx
            .new_event(Some(sys::CUevent_flags::CU_EVENT_DEFAULT))
            .map_err(|e| driver_err("creating an event", e))?;
        e.record(&self.stream)
            .map_err(|e| driver_err("recording an event", e))?;
        Ok(e)
    }
}

/// Milliseconds between two events made by [`Gpu::timer`].
pub(crate) fn elapsed_ms(
    a: &cudarc::driver::CudaEvent,
    b: &cudarc::driver::CudaEvent,
) -> Result<f64, CudaError> {
    a.elapsed_ms(b)
        .map(f64::from)
        .map_err(|e| driver_err("reading event times", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Without a driver (this machine) `available` reports it instead of panicking; with one,
    /// it describes a device or says why there is none.
    #[test]
    fn available_never_panics() {
        match available() {
            Ok(info) => {
                assert!(!info.name.is_empty());
                eprintln!("CUDA device: {}", info.summary());
            }
            Err(e) => eprintln!("skipped: no CUDA device ({e})"),
        }
        if !driver_present() {
            assert!(matches!(available(), Err(CudaError::NoDriver)));
            assert!(matches!(Gpu::open(0), Err(CudaError::NoDriver)));
        }
    }

    #[test]
    fn pager_priority_names() {
        assert_eq!(PagerPriority::parse("low"), PagerPriority::Low);
        assert_eq!(PagerPriority::parse("same"), PagerPriority::Same);
        // Anything else (unset included) is the default, as VOLT_RENDER_KERNEL does.
        assert_eq!(PagerPriority::parse(""), PagerPriority::DEFAULT);
        assert_eq!(PagerPriority::parse("LOW"), PagerPriority::DEFAULT);
    }

    #[test]
    fn direct_paging_choice() {
        assert!(matches!(DirectPaging::parse(""), Ok(DirectPaging::Auto)));
        assert!(matches!(
            DirectPaging::parse("auto"),
            Ok(DirectPaging::Auto)
        ));
        assert!(matches!(DirectPaging::parse("on"), Ok(DirectPaging::On)));
        assert!(matches!(DirectPaging::parse("off"), Ok(DirectPaging::Off)));
        let e = DirectPaging::parse("yes").unwrap_err().to_string();
        assert!(
            e.contains("VOLT_PAGER_DIRECT=yes") && e.contains("auto, on or off"),
            "{e}"
        );
        let gib = 1u64 << 30;
        // Auto: raw bricks and at most a quarter of the host's memory.
        assert!(DirectPaging::Auto.wants(true, 4 * gib, Some(16 * gib)));
        assert!(!DirectPaging::Auto.wants(true, 4 * gib + 1, Some(16 * gib)));
        assert!(!DirectPaging::Auto.wants(false, gib, Some(16 * gib)));
        assert!(!DirectPaging::Auto.wants(true, gib, None));
        assert!(DirectPaging::On.wants(true, 64 * gib, Some(16 * gib)));
        assert!(!DirectPaging::On.wants(false, gib, Some(16 * gib)));
        assert!(!DirectPaging::Off.wants(true, gib, Some(16 * gib)));
        assert!(host_memory_bytes().is_some_and(|m| m > 1 << 20));
    }

    #[test]
    fn cgroup_folders_from_proc_self_cgroup() {
        let v2 = "0::/system.slice/slurmstepd.scope/job_42\n";
        assert_eq!(
            cgroup_dirs(v2),
            [
                "",
                "/system.slice",
                "/system.slice/slurmstepd.scope",
                "/system.slice/slurmstepd.scope/job_42"
            ]
        );
        // a container's namespace: its own cgroup is the root
        assert_eq!(cgroup_dirs("0::/\n"), [""]);
        // cgroup v1 only: no 0:: line, only the mount's root is tried
        assert_eq!(
            cgroup_dirs("4:memory:/user.slice\n1:name=systemd:/x\n"),
            [""]
        );
    }

    #[test]
    fn block_grid_respects_encoding_and_texture_limits() {
        let mut info = DeviceInfo {
            ordinal: 0,
            device_count: 1,
            name: "test".into(),
            compute_capability: (9, 0),
            total_mem: 80 << 30,
            multiprocessors: 132,
            max_texture_3d: [16384, 16384, 16384],
            max_surface_3d: [16384, 16384, 16384],
            max_texture_1d: 131072,
            can_map_host_memory: true,
            driver_version: 13000,
            nvrtc_version: (13, 0),
            visible_devices: None,
        };
        assert_eq!(info.sm(), 90);
        // B = 64: the texture allows 256 blocks per axis; z is capped by the 7-bit field.
        assert_eq!(info.max_block_grid(64), [256, 256, 128]);
        // B = 8: the encoding (4096, 2048, 128) is the limit.
        assert_eq!(info.max_block_grid(8), [2048, 2048, 128]);
        info.max_surface_3d = [4096, 4096, 4096];
        assert_eq!(info.max_block_grid(64), [64, 64, 64]);
    }

    #[test]
    fn errors_say_what_to_do() {
        let e = CudaError::OutOfMemory {
            what: "brick cache".into(),
            bytes: 8 << 30,
            free: 1 << 30,
            total: 80 << 30,
        };
        let m = e.to_string();
        assert!(m.contains("--cache") && m.contains("8192 MiB"), "{m}");
        assert!(CudaError::NoNvrtc.to_string().contains("nvrtc.sh"));
        let lost = launch_err(
            "volt_render",
            DriverError(sys::CUresult::CUDA_ERROR_ILLEGAL_ADDRESS),
        );
        assert!(matches!(lost, CudaError::DeviceLost { .. }), "{lost}");
        let l = launch_err(
            "volt_render",
            DriverError(sys::CUresult::CUDA_ERROR_LAUNCH_OUT_OF_RESOURCES),
        );
        assert!(matches!(l, CudaError::Launch { .. }), "{l}");
    }
}
