//! [`CudaBackend`]: the session's [`Backend`] on the GPU (brick cache, pager, renderer), so
//! that `crate::session::Session` drives the CUDA backend exactly as it drives the CPU one.
//!
//! ```no_run
//! # fn run(vol: volt_render::session::Volume, scene: volt_render::scene::ResolvedScene,
//! #        params: volt_render::backend::RenderParams,
//! #        opts: volt_render::session::SessionOptions) -> anyhow::Result<()> {
//! use volt_render::backend::cuda::{CudaBackend, Gpu};
//! use volt_render::session::Session;
//! let gpu = Gpu::open(0)?;
//! let max = gpu.info().max_block_grid(vol.index.geometry.brick);
//! let mut s = Session::new(vol, scene, params, &opts, |v, g| CudaBackend::new(gpu, v, g), max)?;
//! let (image, stats) = s.frame(0)?;
//! # Ok(()) }
//! ```

use super::{BrickCache, CudaError, DirectPaging, Gpu, Overlap, Pager, Renderer};
use crate::backend::{RenderParams, RenderStats};
use crate::image::Image;
use crate::session::{Backend, DeviceTimes, PageReport, RayGen, SessionError, Volume};

/// The kernels' gradient taps reach one texel beyond a sample, whose interpolation cell
/// reaches half a texel beyond the brick's core: with fewer than 2 ghost voxels they would
/// read the neighbouring cache block, where the CPU clamps to the brick. Volt writes 2.
fn check_ghost(vol: &Volume, params: &RenderParams) -> Result<(), SessionError> {
    let g = vol.index.geometry.ghost;
    if params.shading.is_some() && g < 2 {
        return Err(err(CudaError::Misuse(format!(
            "gradient shading on the GPU needs bricks with 2 ghost voxels; {} has {g} (render with --backend cpu, or without shading)",
            vol.path.display()
        ))));
    }
    Ok(())
}

fn err(e: CudaError) -> SessionError {
    SessionError::Backend {
        backend: "cuda",
        message: e.to_string(),
    }
}

/// The GPU's brick cache, pager and ray caster behind the session's [`Backend`] trait.
pub struct CudaBackend {
    gpu: Gpu,
    cache: BrickCache,
    pager: Pager,
    renderer: Renderer,
    /// Image size of the render started by `render_start` and not yet read.
    in_flight: Option<(u32, u32)>,
    /// Blocks freed since that render started: it may still sample them.
    freed_in_flight: std::collections::HashSet<u32>,
    /// Events of the last render on the render stream: its turn (before it waits for the
    /// uploads), the kernel's start and end ([`Backend::device_times`]).
    events: Option<[cudarc::driver::CudaEvent; 3]>,
    /// The device times of the last render read.
    times: Option<DeviceTimes>,
    /// The file's mapping, held while the pager has it registered (declared after `pager`,
    /// so that the pager unregisters it before the mapping can go).
    _map: Option<volt_format::MappedFile>,
}

impl Drop for CudaBackend {
    fn drop(&mut self) {
        // Fields drop in declaration order, the cache (its array and surface) before the
        // pager: a deferred upload (a frame paged ahead and never rendered) must be done
        // before the cache goes.
        let _ = self.pager.synchronize();
        let _ = self.gpu.synchronize();
    }
}

impl std::fmt::Debug for CudaBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CudaBackend")
            .field("device", &self.gpu.info().name)
            .field("grid", &self.cache.grid())
            .finish()
    }
}

impl CudaBackend {
    /// A cache of `grid` blocks for `vol`'s bricks on `gpu` (fails with an out-of-memory error
    /// that suggests a smaller `--cache` if the device cannot hold it).
    pub fn new(gpu: Gpu, vol: &Volume, grid: [u32; 3]) -> Result<CudaBackend, SessionError> {
        let brick = vol.index.geometry.brick;
        let cache = BrickCache::new(&gpu, brick, grid).map_err(err)?;
        let mut pager = Pager::with_defaults(&gpu, brick).map_err(err)?;
        let map = Self::register(&gpu, &mut pager, vol)?;
        let mut renderer = Renderer::new(&gpu).map_err(err)?;
        renderer.missing_voxels = super::render::has_missing_voxels(&vol.index);
        Ok(CudaBackend {
            gpu,
            cache,
            pager,
            renderer,
            in_flight: None,
            freed_in_flight: Default::default(),
            events: None,
            times: None,
            _map: map,
        })
    }

    /// Registers `vol`'s mapping with `pager` where [`DirectPaging`] (`VOLT_PAGER_DIRECT`)
    /// asks for it, and returns the clone of the mapping that keeps it alive while registered.
    fn register(
        gpu: &Gpu,
        pager: &mut Pager,
        vol: &Volume,
    ) -> Result<Option<volt_format::MappedFile>, SessionError> {
        let policy = DirectPaging::from_env().map_err(err)?;
        let bytes = vol.map.bytes();
        let raw = (0..vol.index.bricks.len() as u32)
            .any(|node| super::raw_payload(&vol.index, bytes, node).is_some());
        if !policy.wants(raw, bytes.len() as u64, super::host_memory_bytes()) {
            return Ok(None);
        }
        let map = vol.map.clone();
        // SAFETY: `map` shares `vol`'s read-only mapping and is kept in the backend until
        // after the pager (see `_map`), so the registered bytes stay mapped while registered;
        // `.volt` files are not written in place (MappedFile::open's caveat).
        match unsafe { pager.register_source(gpu, map.bytes()) } {
            Ok(_) => Ok(Some(map)),
            // Auto: staging, as without registration.
            Err(_) if policy == DirectPaging::Auto => Ok(None),
            Err(e) => Err(err(e)),
        }
    }

    /// Evicts `frees` and orders the coming uploads (see [`Backend::page`] here).
    fn begin_page(&mut self, frees: &[u32], loads: &[(u32, u32)]) {
        for &b in frees {
            self.cache.evict(b);
        }
        let ahead = self.in_flight.is_some();
        if ahead {
            self.freed_in_flight.extend(frees.iter().copied());
        }
        let reuses_freed = loads.iter().any(|(b, _)| self.freed_in_flight.contains(b));
        self.pager.overlap(Overlap {
            concurrent: ahead && !reuses_freed,
            deferred: ahead,
        });
    }

    /// Whether the pager copies the file's raw bricks straight from its registered
    /// mapping ([`DirectPaging`], `VOLT_PAGER_DIRECT`).
    pub fn pages_direct(&self) -> bool {
        self.pager.has_source()
    }

    /// The device.
    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// The brick cache.
    pub fn cache(&self) -> &BrickCache {
        &self.cache
    }
}

impl Backend for CudaBackend {
    fn name(&self) -> &'static str {
        "cuda"
    }

    fn grid(&self) -> [u32; 3] {
        self.cache.grid()
    }

    /// Frees, uploads, and waits for the uploads to land, so that the session's paging time
    /// includes the transfer rather than hiding it in the render that follows. While a render
    /// is in flight (the session pages the next frame ahead) it does not wait, and the uploads
    /// run on the pager's streams beside the render: the session puts loads into blocks that
    /// were free before this update where it can, which the render in flight does not sample;
    /// if any load reuses a block freed now (one the render may still sample), the uploads
    /// wait for the render first. The image's read-back does not wait for them; the next
    /// render does ([`Pager::join_into`]).
    fn page(
        &mut self,
        vol: &Volume,
        frees: &[u32],
        loads: &[(u32, u32)],
    ) -> Result<PageReport, SessionError> {
        // Nothing decoded ahead: what `Pager::upload` does too.
        let (report, _) = self.page_ready(vol, frees, loads, &mut Default::default())?;
        Ok(report)
    }

    /// Not the raw bricks of a registered mapping: the pager copies those from the file.
    fn decodes(&self, vol: &Volume, node: u32) -> bool {
        !self.pages_direct() || super::raw_payload(&vol.index, vol.map.bytes(), node).is_none()
    }

    /// [`Backend::page`] with the bricks the prefetcher decoded ahead copied instead of
    /// decoded.
    fn page_ready(
        &mut self,
        vol: &Volume,
        frees: &[u32],
        loads: &[(u32, u32)],
        ready: &mut std::collections::HashMap<u32, crate::store::Decoded>,
    ) -> Result<(PageReport, u64), SessionError> {
        self.begin_page(frees, loads);
        let r = self.pager.upload_ready(
            &self.gpu,
            &mut self.cache,
            &vol.index,
            vol.bytes(),
            loads,
            ready,
        );
        self.pager.overlap(Overlap::default());
        let (s, taken) = r.map_err(err)?;
        if self.in_flight.is_none() {
            self.gpu.synchronize().map_err(err)?;
        }
        Ok((
            PageReport {
                bricks: s.bricks,
                bytes: s.bytes,
                stored_bytes: s.stored_bytes,
                direct: s.direct_bricks,
            },
            taken,
        ))
    }

    fn render(
        &mut self,
        vol: &Volume,
        params: &RenderParams,
        pt: &[u32],
        rays: &RayGen,
    ) -> Result<(Image, RenderStats), SessionError> {
        if self.in_flight.is_some() {
            return Err(err(CudaError::Misuse(
                "render with a render in flight".into(),
            )));
        }
        self.start(vol, params, pt, rays)?;
        self.finish(params.width, params.height)
    }

    /// Uploads the page table and launches the render kernel; the GPU renders while the
    /// session pages the next frame.
    fn render_start(
        &mut self,
        vol: &Volume,
        params: &RenderParams,
        pt: &[u32],
        rays: &RayGen,
    ) -> Result<Option<(Image, RenderStats)>, SessionError> {
        if self.in_flight.is_some() {
            return Err(err(CudaError::Misuse(
                "render_start with a render in flight".into(),
            )));
        }
        self.start(vol, params, pt, rays)?;
        self.in_flight = Some((params.width, params.height));
        self.freed_in_flight.clear();
        Ok(None)
    }

    fn render_finish(&mut self) -> Result<(Image, RenderStats), SessionError> {
        let (w, h) = self.in_flight.take().ok_or_else(|| {
            err(CudaError::Misuse(
                "render_finish without a render in flight".into(),
            ))
        })?;
        self.finish(w, h)
    }

    fn device_times(&self) -> Option<DeviceTimes> {
        self.times
    }

    fn take_warnings(&mut self) -> Vec<String> {
        self.renderer.take_warnings()
    }
}

impl CudaBackend {
    /// Queues a render behind the uploads, with the events of [`CudaBackend::events`].
    fn start(
        &mut self,
        vol: &Volume,
        params: &RenderParams,
        pt: &[u32],
        rays: &RayGen,
    ) -> Result<(), SessionError> {
        check_ghost(vol, params)?;
        self.times = None;
        let turn = self.gpu.timer().map_err(err)?;
        self.pager.join_into(&self.gpu).map_err(err)?;
        self.renderer
            .set_page_table(&self.gpu, pt, &self.cache)
            .map_err(err)?;
        let (a, b) = self
            .renderer
            .launch_timed(&self.gpu, params, &vol.dg, &self.cache, rays)
            .map_err(err)?;
        self.events = Some([turn, a, b]);
        Ok(())
    }

    /// Reads the image of the render queued by [`CudaBackend::start`] and its device times.
    fn finish(&mut self, w: u32, h: u32) -> Result<(Image, RenderStats), SessionError> {
        let out = self.renderer.read(&self.gpu, w, h).map_err(err)?;
        // Best effort: a good image is not lost to a failed event query.
        self.times = self.events.take().and_then(|[turn, a, b]| {
            Some(DeviceTimes {
                wait_ms: super::elapsed_ms(&turn, &a).ok()?,
                kernel_ms: super::elapsed_ms(&a, &b).ok()?,
            })
        });
        Ok(out)
    }
}
