//! The frame loop shared by both backends: camera → view → cut update (split-and-collapse) →
//! pager (frees, then uploads) → page table → ray casting. A [`Backend`] owns the brick cache
//! and the ray caster; everything else is here, so the CPU and CUDA backends see the same cut
//! and the same page table for the same frame.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;
use volt_format::page_table::DeviceGeometry;
use volt_format::{BrickKind, MappedFile, VoltIndex};

use crate::backend::{RenderParams, RenderStats, Shading};
use crate::camera::{sane_fov, Camera};
use crate::cut::{Cut, CutStats, CutTree, FrameParams, Mode, NodeInputs, NodeState};
use crate::image::Image;
use crate::pagetable::{self, BlockPool};
use crate::scene::{RefinementMode, ResolvedScene};
use crate::view::View;

/// Errors of a render session.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The `.volt` file cannot be used.
    #[error(transparent)]
    Format(#[from] volt_format::FormatError),
    /// The cache budget or the backend cannot hold what is needed.
    #[error("{0}")]
    Budget(String),
    /// The backend failed.
    #[error("{backend} backend: {message}")]
    Backend {
        /// Backend name.
        backend: &'static str,
        /// What failed.
        message: String,
    },
    /// The page table could not be built.
    #[error(transparent)]
    PageTable(#[from] pagetable::PageTableError),
}

/// An opened `.volt` file: the mapping, its parsed tables and the device constants.
pub struct Volume {
    /// The mapping.
    pub map: MappedFile,
    /// Parsed header, metadata, geometry and brick table.
    pub index: VoltIndex,
    /// Traversal constants for the page table.
    pub dg: DeviceGeometry,
    /// Path opened.
    pub path: PathBuf,
}

impl Volume {
    /// Maps and validates `path`.
    pub fn open(path: &Path) -> Result<Volume, SessionError> {
        let map = MappedFile::open(path)?;
        let index = VoltIndex::parse(map.bytes()).map_err(|e| e.in_file(path))?;
        let dg = DeviceGeometry::new(&index.geometry).map_err(|e| e.in_file(path))?;
        Ok(Volume {
            map,
            index,
            dg,
            path: path.to_path_buf(),
        })
    }

    /// The file's bytes.
    pub fn bytes(&self) -> &[u8] {
        self.map.bytes()
    }

    /// Bytes of one decoded brick on a backend (f32 voxels).
    pub fn block_bytes(&self) -> u64 {
        self.index.geometry.brick_voxels() as u64 * 4
    }
}

/// How pixels map to rays in level-0 voxel coordinates: the camera's ray (camera.rs) mapped
/// from world space by `voxel = (world − offset) / scale`. `#[repr(C)]` so the CUDA kernel can
/// take it as a parameter and cast exactly the same rays.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RayGen {
    /// Eye (perspective) or the centre of the view plane (orthographic), world units.
    pub origin: [f64; 3],
    /// Screen right, unit length.
    pub right: [f64; 3],
    /// Screen up, unit length.
    pub up: [f64; 3],
    /// View direction, unit length.
    pub forward: [f64; 3],
    /// World → voxel: subtract this…
    pub offset: [f64; 3],
    /// …then divide by this (spacing, z times the exaggeration).
    pub scale: [f64; 3],
    /// `tan(fov/2)` (perspective).
    pub tan_half: f64,
    /// Half the view height in world units (orthographic), 0 for perspective.
    pub ortho_half: f64,
    /// Image width in pixels.
    pub width: f64,
    /// Image height in pixels.
    pub height: f64,
}

impl RayGen {
    /// The rays of `cam` for a `width × height` image of a volume placed by `offset`, `scale`.
    pub fn new(cam: &Camera, width: u32, height: u32, offset: [f64; 3], scale: [f64; 3]) -> RayGen {
        let b = cam.basis();
        let ortho_half = match cam.orthographic {
            Some(h) if h.is_finite() && h > 0.0 => 0.5 * h,
            Some(_) => 0.5,
            None => 0.0,
        };
        RayGen {
            origin: cam.position,
            right: b.right,
            up: b.up,
            forward: b.forward,
            offset,
            scale,
            tan_half: (0.5 * sane_fov(cam.fov_y_deg)).to_radians().tan(),
            ortho_half,
            width: f64::from(width.max(1)),
            height: f64::from(height.max(1)),
        }
    }

    /// Ray of pixel `(x, y)` (y down) as origin and direction in level-0 voxel coordinates.
    #[inline]
    pub fn voxel_ray(&self, x: u32, y: u32) -> ([f64; 3], [f64; 3]) {
        let aspect = self.width / self.height;
        let sx = (x as f64 + 0.5) / self.width * 2.0 - 1.0;
        let sy = 1.0 - (y as f64 + 0.5) / self.height * 2.0;
        // Loops, not `array::map`: called per pixel from the CPU march's AVX2 build, where the
        // `map` closures stayed out-of-line calls.
        let (mut o, mut d) = (self.origin, self.forward);
        if self.ortho_half > 0.0 {
            let h = self.ortho_half;
            for (a, o) in o.iter_mut().enumerate() {
                *o = self.origin[a] + self.right[a] * sx * h * aspect + self.up[a] * sy * h;
            }
        } else {
            let t = self.tan_half;
            for (a, d) in d.iter_mut().enumerate() {
                *d = self.forward[a] + self.right[a] * sx * t * aspect + self.up[a] * sy * t;
            }
        }
        for a in 0..3 {
            o[a] = (o[a] - self.offset[a]) / self.scale[a];
            d[a] /= self.scale[a];
        }
        (o, d)
    }
}

/// Timings and counts of one paging step.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct PageReport {
    /// Bricks uploaded.
    pub bricks: u64,
    /// Bytes uploaded (decoded f32 bricks).
    pub bytes: u64,
    /// Stored (file) bytes read.
    pub stored_bytes: u64,
    /// Bricks copied by DMA straight from the file's mapping, not decoded on the host (the
    /// CUDA backend's raw bricks, `VOLT_PAGER_DIRECT`).
    pub direct: u64,
}

/// Device times of a render (CUDA events on the render stream), where the backend has them.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DeviceTimes {
    /// From the render's turn on its stream to the kernel's start: waiting for the uploads
    /// it must see, then the page table, frame constants and LUT copies. An upper bound: the
    /// turn is recorded before the host checks and queues the table, so an idle stream also
    /// counts that host time.
    pub wait_ms: f64,
    /// The render kernel.
    pub kernel_ms: f64,
}

/// A brick cache and a ray caster.
pub trait Backend {
    /// Short name (`cpu`, `cuda`).
    fn name(&self) -> &'static str;
    /// Cache blocks along x, y, z.
    fn grid(&self) -> [u32; 3];
    /// Frees `frees` (blocks), then loads `loads` (`(block, node)` pairs).
    fn page(
        &mut self,
        vol: &Volume,
        frees: &[u32],
        loads: &[(u32, u32)],
    ) -> Result<PageReport, SessionError>;
    /// Whether paging `node` decodes it on the host, which is what prefetching does ahead: a
    /// backend that copies some bricks straight from the file says no for those, and they
    /// are not prefetched. The default: every brick is decoded.
    fn decodes(&self, vol: &Volume, node: u32) -> bool {
        let _ = (vol, node);
        true
    }
    /// [`Backend::page`], given bricks already decoded by the prefetcher (taken out of
    /// `ready` when used); returns the report and how many loads came from `ready`. The
    /// default decodes everything itself.
    fn page_ready(
        &mut self,
        vol: &Volume,
        frees: &[u32],
        loads: &[(u32, u32)],
        ready: &mut HashMap<u32, crate::store::Decoded>,
    ) -> Result<(PageReport, u64), SessionError> {
        let _ = ready;
        Ok((self.page(vol, frees, loads)?, 0))
    }
    /// Renders with page table `pt`.
    fn render(
        &mut self,
        vol: &Volume,
        params: &RenderParams,
        pt: &[u32],
        rays: &RayGen,
    ) -> Result<(Image, RenderStats), SessionError>;
    /// Starts [`Backend::render`]: a backend that renders asynchronously returns `None` at
    /// once, and [`Backend::render_finish`] returns the image; until then the caller may
    /// page (the uploads must not disturb the render in flight). The default renders.
    fn render_start(
        &mut self,
        vol: &Volume,
        params: &RenderParams,
        pt: &[u32],
        rays: &RayGen,
    ) -> Result<Option<(Image, RenderStats)>, SessionError> {
        self.render(vol, params, pt, rays).map(Some)
    }
    /// The image of the render [`Backend::render_start`] started.
    fn render_finish(&mut self) -> Result<(Image, RenderStats), SessionError> {
        Err(SessionError::Backend {
            backend: self.name(),
            message: "render_finish without a render in flight".into(),
        })
    }
    /// The device times of the last render whose image was returned; none for a backend
    /// without them (the CPU's render time is `render_ms`).
    fn device_times(&self) -> Option<DeviceTimes> {
        None
    }
    /// What the backend had to give up since the last call, once each (e.g. a GPU without
    /// the room for the fast render kernel's buffers): same pixels, but slower than asked for.
    fn take_warnings(&mut self) -> Vec<String> {
        Vec::new()
    }
}

/// The CPU backend: a [`crate::store::BrickStore`] and [`crate::backend::cpu::render`].
pub struct CpuBackend {
    store: crate::store::BrickStore,
    /// The march's marks of the store's blocks, kept between frames.
    marks: crate::backend::cpu::MarchCache,
}

impl CpuBackend {
    /// A CPU cache of `grid` blocks for `vol`'s bricks.
    pub fn new(vol: &Volume, grid: [u32; 3]) -> Result<CpuBackend, SessionError> {
        let store = crate::store::BrickStore::new(vol.index.geometry.brick, grid).map_err(|e| {
            SessionError::Backend {
                backend: "cpu",
                message: e.to_string(),
            }
        })?;
        Ok(CpuBackend {
            store,
            marks: Default::default(),
        })
    }
}

impl Backend for CpuBackend {
    fn name(&self) -> &'static str {
        "cpu"
    }
    fn grid(&self) -> [u32; 3] {
        self.store.grid()
    }
    fn page(
        &mut self,
        vol: &Volume,
        frees: &[u32],
        loads: &[(u32, u32)],
    ) -> Result<PageReport, SessionError> {
        Ok(self.page_ready(vol, frees, loads, &mut HashMap::new())?.0)
    }
    fn page_ready(
        &mut self,
        vol: &Volume,
        frees: &[u32],
        loads: &[(u32, u32)],
        ready: &mut HashMap<u32, crate::store::Decoded>,
    ) -> Result<(PageReport, u64), SessionError> {
        for &b in frees {
            self.store.evict(b);
        }
        let err = |e: crate::store::StoreError| SessionError::Backend {
            backend: "cpu",
            message: e.to_string(),
        };
        let (_, taken) = self
            .store
            .stage_ready(&vol.index, vol.bytes(), loads, ready)
            .map_err(err)?;
        let stored: u64 = loads
            .iter()
            .map(|&(_, n)| vol.index.bricks[n as usize].stored_len as u64)
            .sum();
        let report = PageReport {
            bricks: loads.len() as u64,
            bytes: loads.len() as u64 * vol.block_bytes(),
            stored_bytes: stored,
            direct: 0,
        };
        Ok((report, taken))
    }
    fn render(
        &mut self,
        vol: &Volume,
        params: &RenderParams,
        pt: &[u32],
        rays: &RayGen,
    ) -> Result<(Image, RenderStats), SessionError> {
        crate::backend::cpu::render_cached(
            params,
            pt,
            &vol.dg,
            &self.store,
            &mut self.marks,
            |x, y| rays.voxel_ray(x, y),
        )
        .map_err(|e| SessionError::Backend {
            backend: "cpu",
            message: e.to_string(),
        })
    }
}

/// Everything measured about one frame (one JSON line of `--stats`).
#[derive(Clone, Debug, Serialize)]
pub struct FrameStats {
    /// Frame number on the camera path.
    pub frame: usize,
    /// Backend that rendered it.
    pub backend: &'static str,
    /// CUDA device ordinal (with `--devices`), or none.
    pub device: Option<usize>,
    /// Milliseconds in the cut update.
    pub cut_ms: f64,
    /// Milliseconds paging (decode and upload).
    pub page_ms: f64,
    /// Milliseconds building the page table.
    pub table_ms: f64,
    /// Milliseconds ray casting, as the host sees it: from the launch to the image, so with the
    /// CUDA backend the image's download too, and with an asynchronous backend the paging of
    /// the next frame ahead where that took longer (`device_times` has the kernel alone).
    pub render_ms: f64,
    /// The render's device times (CUDA backend): the kernel alone, and how long the render
    /// stream waited before it (for this frame's uploads, and the table and constants): what
    /// `render_ms`, a host time, does not separate from the paging done ahead beside it.
    pub device_times: Option<DeviceTimes>,
    /// Milliseconds from the call to the image: what the frame cost the caller (without the
    /// cut and paging done ahead, when `paged_ahead`; with the next frame's, where paging it
    /// ahead took longer than this render).
    pub wall_ms: f64,
    /// Whether the cut update and paging were done while the previous frame rendered
    /// ([`Session::frame_then`]); `cut_ms` and `page_ms` are then that earlier work.
    pub paged_ahead: bool,
    /// Cut nodes per level (index 0 = finest).
    pub cut_per_level: Vec<u32>,
    /// Resident blocks after the update.
    pub resident: usize,
    /// Cache capacity in blocks (`N`).
    pub blocks: usize,
    /// Bricks uploaded this frame.
    pub uploads: u64,
    /// Bytes uploaded this frame (decoded bricks).
    pub bytes_uploaded: u64,
    /// Stored bytes read from the file this frame.
    pub bytes_read: u64,
    /// Estimated error of the cut (Σ importance × data error; see cut.rs).
    pub estimated_error: f64,
    /// Whether the pixel-error tolerance was met everywhere under the budgets.
    pub pixel_error_met: bool,
    /// Whether every visible cut node was resident (no brick missing at render time).
    pub complete: bool,
    /// Visible cut nodes without a brick (rendered as empty; 0 whenever N, M ≥ 1).
    pub missing_bricks: usize,
    /// Page-table entries.
    pub page_table_entries: usize,
    /// Uploads this frame whose bricks the prefetcher had decoded ahead (`--prefetch`).
    pub prefetched: u64,
    /// Uploads this frame copied by DMA straight from the file's mapping instead of decoded
    /// on the host (CUDA backend, raw bricks; `VOLT_PAGER_DIRECT`).
    pub uploads_direct: u64,
    /// Milliseconds of `page_ms` spent waiting for the prefetcher to finish bricks this
    /// frame needs that were queued or being decoded.
    pub prefetch_wait_ms: f64,
    /// Ray-caster counts.
    pub render: RenderStatsJson,
    /// What the backend gave up for this frame and said so once ([`Backend::take_warnings`]).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// [`RenderStats`] as JSON.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct RenderStatsJson {
    /// Rays that met the volume.
    pub rays_hit: u64,
    /// Samples taken.
    pub samples: u64,
    /// Samples touching a missing voxel.
    pub missing_samples: u64,
    /// Data leaves entered.
    pub data_leaves: u64,
    /// Empty leaves skipped.
    pub empty_leaves: u64,
    /// Rays stopped early.
    pub early_terminated: u64,
    /// Non-finite pixels replaced by the background (must stay 0).
    pub nan_pixels: u64,
}

impl From<RenderStats> for RenderStatsJson {
    fn from(s: RenderStats) -> Self {
        RenderStatsJson {
            rays_hit: s.rays_hit,
            samples: s.samples,
            missing_samples: s.missing_samples,
            data_leaves: s.data_leaves,
            empty_leaves: s.empty_leaves,
            early_terminated: s.early_terminated,
            nan_pixels: s.nan_pixels,
        }
    }
}

/// Quality and budget settings of a session.
#[derive(Clone, Debug)]
pub struct SessionOptions {
    /// Cache budget in bytes (`N` = budget / block bytes).
    pub cache_bytes: u64,
    /// Uploads per frame (`M`); `None`: unlimited in converged mode.
    pub uploads: Option<usize>,
    /// Refinement operations per frame in capped mode.
    pub capped_ops: usize,
    /// Render from level 0 only, f64, with the caller's fine step and no early termination.
    pub reference: bool,
}

/// A render session: one file, one scene, one backend, frames in any order.
pub struct Session<B: Backend> {
    /// The file.
    pub vol: Volume,
    /// The resolved scene.
    pub scene: ResolvedScene,
    /// Ray-caster parameters (from the scene and the command line).
    pub params: RenderParams,
    backend: B,
    cut: Cut,
    pool: BlockPool,
    blocks_of: HashMap<u32, u32>,
    frame_params: FrameParams,
    offset: [f64; 3],
    scale: [f64; 3],
    reference: Option<Vec<u32>>,
    prefetch: Option<Prefetcher>,
    /// A frame paged while the previous one rendered ([`Session::frame_then`]): its number
    /// and the result (or the error that paging it gave, which is that frame's).
    ahead: Option<(usize, Result<Prepared, SessionError>)>,
}

/// A frame's cut update and paging, done ([`Session::frame_then`] may do it ahead).
struct Prepared {
    cut_stats: CutStats,
    page: PageReport,
    prefetched: u64,
    wait_ms: f64,
    cut_ms: f64,
    page_ms: f64,
}

/// Decodes, on a background thread, the bricks that the next frames of a batch will upload,
/// while the current frame renders (`--prefetch N`).
///
/// The camera path is known in advance: after a frame is paged, the cuts of the next `depth`
/// frames of the run's order are computed (as those frames will compute them: converged from
/// the root, so they depend on nothing else), and their nodes that are not resident are sent
/// to the thread, which decodes them with [`crate::store::Decoded::new`], the code the pager
/// runs. The pager moves a prefetched brick into its block instead of decoding it, so every
/// block holds the same bytes with or without prefetching and the frames are byte-identical;
/// only the time moves off the frame's critical path. A brick that is needed while it is still
/// queued or being decoded is waited for (see [`Prefetcher::collect`]); one the thread failed
/// on, or that was never requested, is decoded by the pager as usual (which reports any error).
struct Prefetcher {
    depth: usize,
    /// The order in which frames will be rendered.
    order: Vec<usize>,
    requests: std::sync::mpsc::Sender<Vec<u32>>,
    results: std::sync::mpsc::Receiver<(u32, Option<crate::store::Decoded>)>,
    /// Sent, not yet received.
    pending: std::collections::HashSet<u32>,
    ready: HashMap<u32, crate::store::Decoded>,
}

impl Prefetcher {
    fn new(
        path: &Path,
        expected: &VoltIndex,
        depth: usize,
        order: Vec<usize>,
    ) -> Result<Prefetcher, SessionError> {
        // The thread maps the file itself: the session's mapping stays the session's. The
        // file must still be the one the session opened (same header and brick table, with
        // every payload's checksum), or prefetched blocks would come from another file.
        let vol = Volume::open(path)?;
        if vol.index.header != expected.header || vol.index.bricks != expected.bricks {
            return Err(SessionError::Backend {
                backend: "prefetch",
                message: format!(
                    "{} changed since it was opened; not prefetching from it",
                    path.display()
                ),
            });
        }
        let (requests, rx) = std::sync::mpsc::channel::<Vec<u32>>();
        let (tx, results) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name("volt-prefetch".into())
            .spawn(move || {
                for nodes in rx {
                    for n in nodes {
                        let d = crate::store::Decoded::new(&vol.index, vol.bytes(), n).ok();
                        if tx.send((n, d)).is_err() {
                            return;
                        }
                    }
                }
            })
            .map_err(|e| SessionError::Backend {
                backend: "prefetch",
                message: format!("cannot start the prefetch thread: {e}"),
            })?;
        Ok(Prefetcher {
            depth,
            order,
            requests,
            results,
            pending: Default::default(),
            ready: HashMap::new(),
        })
    }

    fn receive(&mut self, (n, d): (u32, Option<crate::store::Decoded>)) {
        self.pending.remove(&n);
        if let Some(d) = d {
            self.ready.insert(n, d);
        }
    }

    /// Takes what the thread has finished; waits for those of `need` still on their way (the
    /// thread works through its requests in order, and each request lists the next frame's
    /// bricks first, so this waits at most for bricks of this frame and of frames before it).
    fn collect(&mut self, need: &[(u32, u32)]) {
        while let Ok(r) = self.results.try_recv() {
            self.receive(r);
        }
        while need.iter().any(|(_, n)| self.pending.contains(n)) {
            match self.results.recv() {
                Ok(r) => self.receive(r),
                Err(_) => {
                    // The thread is gone: the pager decodes everything itself from now on.
                    self.pending.clear();
                    break;
                }
            }
        }
    }

    /// The frames after `frame` in the run's order, at most `depth`.
    fn ahead(&self, frame: usize) -> Vec<usize> {
        match self.order.iter().position(|&f| f == frame) {
            Some(i) => self.order[i + 1..]
                .iter()
                .take(self.depth)
                .copied()
                .collect(),
            None => Vec::new(),
        }
    }

    /// Asks for `wanted` (the nodes of the next frames' cuts) minus what is resident, ready or
    /// on its way; forgets ready bricks no longer wanted, so memory stays bounded by the
    /// next frames' uploads.
    fn request(&mut self, wanted: Vec<u32>, resident: &HashMap<u32, u32>) {
        let keep: std::collections::HashSet<u32> = wanted.iter().copied().collect();
        let wanted: Vec<u32> = {
            let mut seen = std::collections::HashSet::new();
            wanted.into_iter().filter(|n| seen.insert(*n)).collect()
        };
        self.ready
            .retain(|n, _| keep.contains(n) && !resident.contains_key(n));
        let mut send = Vec::new();
        for n in wanted {
            if !resident.contains_key(&n) && !self.ready.contains_key(&n) && self.pending.insert(n)
            {
                send.push(n);
            }
        }
        if !send.is_empty() && self.requests.send(send.clone()).is_err() {
            for n in send {
                self.pending.remove(&n);
            }
        }
    }
}

/// Entries of the transfer function's lookup table that renders use.
pub const LUT_SIZE: usize = 1024;

/// The ray caster's parameters for a resolved scene (what `volt-render` and `volt-render
/// trade` render with): image size, LUT, step, opacity unit, early termination (none for a
/// `reference` render), missing colour, background, and shading scaled to the world size of a
/// voxel (`spacing`: the file's voxel spacing).
pub fn render_params(scene: &ResolvedScene, spacing: [f64; 3], reference: bool) -> RenderParams {
    let q = &scene.quality;
    let mut params = RenderParams::new(
        scene.width,
        scene.height,
        scene.transfer.lut(LUT_SIZE),
        scene.transfer.range(),
    );
    params.step = q.step;
    params.unit_length = scene.transfer.unit_length();
    params.early_termination = if reference {
        None
    } else {
        q.early_termination.map(|o| (1.0 - o) as f32)
    };
    params.missing_color = scene.missing_color;
    params.background = scene.background;
    params.reference = reference;
    if scene.shading.enabled {
        let s = scene.shading;
        let ws = scene.volume.world_scale(spacing);
        params.shading = Some(Shading {
            ambient: s.ambient,
            diffuse: s.diffuse,
            specular: s.specular,
            shininess: s.shininess,
            spacing: ws.map(|v| v as f32),
            ..Shading::default()
        });
    }
    params
}

/// Cache grid for `blocks` blocks within the encoding's limits and `max` (device limits).
pub fn cache_grid(blocks: u64, max: [u32; 3]) -> Result<[u32; 3], SessionError> {
    let fits = u32::try_from(blocks)
        .ok()
        .and_then(|n| BlockPool::grid_for(n, max));
    fits.ok_or_else(|| {
        let m = [0, 1, 2].map(|a| max[a].min(volt_format::page_table::MAX_BLOCKS[a]));
        let most = m.iter().map(|&v| v as u64).product::<u64>();
        SessionError::Budget(format!(
            "a cache of {blocks} bricks is more than a cache grid can hold: at most {most} \
             ({} × {} × {}: the page table's block coordinates within the backend's limits); \
             lower the budget (--cache)",
            m[0], m[1], m[2]
        ))
    })
}

impl<B: Backend> Session<B> {
    /// Opens a session; `make_backend(volume, grid)` creates the backend for the cache grid.
    pub fn new(
        vol: Volume,
        scene: ResolvedScene,
        params: RenderParams,
        opts: &SessionOptions,
        make_backend: impl FnOnce(&Volume, [u32; 3]) -> Result<B, SessionError>,
        max_grid: [u32; 3],
    ) -> Result<Session<B>, SessionError> {
        let g = &vol.index.geometry;
        let meta = &vol.index.meta;
        let scale = scene.volume.world_scale(meta.spacing);
        let offset = scene
            .volume
            .world_point([0.0; 3], meta.spacing, meta.origin);
        let block_bytes = vol.block_bytes();
        let (pool, reference) = if opts.reference {
            // every non-empty level-0 brick gets a block: no budget applies to the ground truth
            let need =
                g.levels[0].first_node..g.levels[0].first_node + g.levels[0].brick_count() as u32;
            let count = need
                .filter(|&n| vol.index.bricks[n as usize].kind != BrickKind::Empty)
                .count() as u64;
            let grid = cache_grid(count.max(1), max_grid)?;
            (BlockPool::new(grid)?, Some(Vec::new()))
        } else {
            let blocks = opts.cache_bytes / block_bytes;
            if blocks == 0 {
                return Err(SessionError::Budget(format!(
                    "a cache of {} bytes holds no brick: one {}³ brick needs {} bytes (raise --cache)",
                    opts.cache_bytes, g.brick, block_bytes
                )));
            }
            (BlockPool::new(cache_grid(blocks, max_grid)?)?, None)
        };
        let backend = make_backend(&vol, pool.grid())?;
        let inputs = NodeInputs::from_entries(g, &vol.index.bricks);
        let lut_range = params.lut_range;
        let lut = params.lut.clone();
        // Brick statistics are in stored units; a quantised file's transfer function is in
        // source units (value = code·scale + offset).
        let qz = meta.quantization.as_ref().map(|q| (q.scale, q.offset));
        let tree = Arc::new(CutTree::new(g, &inputs, |lo, hi| {
            let (lo, hi) = match qz {
                Some((s, o)) => {
                    let (a, b) = (lo * s + o, hi * s + o);
                    (a.min(b), a.max(b))
                }
                None => (lo, hi),
            };
            crate::transfer::max_opacity_in_lut(&lut, lut_range, lo, hi)
        }));
        let n = pool.capacity() as usize;
        let mode = match scene.quality.mode {
            RefinementMode::Converged => Mode::Converged,
            RefinementMode::Capped => Mode::Capped {
                ops: opts.capped_ops,
            },
        };
        // Converged frames start from the root, so they may upload what they need; the
        // per-frame upload budget M applies to capped (interactive-style) refinement.
        let uploads = match mode {
            Mode::Converged => usize::MAX,
            Mode::Capped { .. } => opts.uploads.unwrap_or(crate::cut::DEFAULT_UPLOADS),
        };
        let frame_params = FrameParams {
            uploads,
            pixel_error: scene.quality.pixel_error,
            mode,
        };
        Ok(Session {
            vol,
            scene,
            params,
            backend,
            cut: Cut::new(tree, n),
            pool,
            blocks_of: HashMap::new(),
            frame_params,
            offset,
            scale,
            reference,
            prefetch: None,
            ahead: None,
        })
    }

    /// Prefetch (see `Prefetcher`) the bricks of the next `depth` frames of `order`, the
    /// order in which [`Session::frame`] will be called; `depth` 0 turns it off. Only converged
    /// refinement (batch) knows its next cuts in advance: otherwise this does nothing.
    pub fn set_prefetch(&mut self, depth: usize, order: Vec<usize>) -> Result<(), SessionError> {
        self.prefetch = None;
        if depth > 0 && self.reference.is_none() && self.frame_params.mode == Mode::Converged {
            self.prefetch = Some(Prefetcher::new(
                &self.vol.path,
                &self.vol.index,
                depth,
                order,
            )?);
        }
        Ok(())
    }

    /// The nodes that a converged frame with camera `cam` keeps resident.
    fn wanted(&self, cam: &Camera) -> Vec<u32> {
        let mut c = Cut::new(self.cut.tree().clone(), self.pool.capacity() as usize);
        c.update(&self.view(cam), &self.frame_params);
        let mut v: Vec<u32> = c.nodes().filter(|&n| c.is_resident(n)).collect();
        v.sort_unstable();
        v
    }

    /// The backend.
    pub fn backend(&self) -> &B {
        &self.backend
    }

    /// The backend, mutably (settings such as a CUDA renderer's kernel variant).
    pub fn backend_mut(&mut self) -> &mut B {
        &mut self.backend
    }

    /// Rays of `cam` for this session's image.
    pub fn rays(&self, cam: &Camera) -> RayGen {
        RayGen::new(
            cam,
            self.params.width,
            self.params.height,
            self.offset,
            self.scale,
        )
    }

    /// The cut's view of `cam`: world space without the origin offset (as view.rs expects).
    pub fn view(&self, cam: &Camera) -> View {
        let sub = |p: [f64; 3]| [0, 1, 2].map(|a| p[a] - self.offset[a]);
        let (w, h) = (self.params.width, self.params.height);
        let v = match cam.orthographic {
            Some(oh) => View::orthographic(sub(cam.position), sub(cam.look_at), cam.up, oh, w, h),
            None => View::perspective(
                sub(cam.position),
                sub(cam.look_at),
                cam.up,
                cam.fov_y_deg,
                w,
                h,
            ),
        };
        v.with_spacing(self.scale)
    }

    /// Renders frame `frame` of the scene's camera path.
    pub fn frame(&mut self, frame: usize) -> Result<(Image, FrameStats), SessionError> {
        self.frame_then(frame, None)
    }

    /// Renders frame `frame` and, while the backend renders it, pages frame `next` (the frame
    /// the caller renders next): the backend must render asynchronously (the CUDA backend:
    /// the CPU updates the next cut and fills the staging buffers while the GPU ray-casts,
    /// and the uploads run beside the render or after it, see its `page`) and frames must be
    /// converged (a
    /// frame's cut depends only on its camera), otherwise `next` is ignored. Frames are
    /// byte-identical either way; the next frame's stats report the paging it had done ahead
    /// (`paged_ahead`), which its `wall_ms` no longer contains.
    pub fn frame_then(
        &mut self,
        frame: usize,
        next: Option<usize>,
    ) -> Result<(Image, FrameStats), SessionError> {
        let cam = self.scene.camera.camera_at(frame);
        let next = next.map(|f| (f, self.scene.camera.camera_at(f)));
        self.render_camera_then(&cam, frame, next)
    }

    /// Renders one camera (any camera: what was paged ahead for a frame of the path is
    /// dropped).
    pub fn render_camera(
        &mut self,
        cam: &Camera,
        frame: usize,
    ) -> Result<(Image, FrameStats), SessionError> {
        self.ahead = None;
        self.render_camera_then(cam, frame, None)
    }

    /// Whether frames of this session may be paged while the previous one renders.
    fn can_page_ahead(&self) -> bool {
        self.reference.is_none() && self.frame_params.mode == Mode::Converged
    }

    /// The cut update and paging of a frame with camera `cam` (and the prefetch requests of
    /// the frames after it).
    fn prepare(&mut self, cam: &Camera, frame: usize) -> Result<Prepared, SessionError> {
        let t0 = Instant::now();
        let (cut_stats, frees, loads) = if let Some(pt) = self.reference.take() {
            let r = self.reference_table(pt)?;
            (r.0, Vec::new(), r.1)
        } else {
            let view = self.view(cam);
            let (stats, free_nodes, upload_nodes) = if self.frame_params.mode == Mode::Converged {
                // Batch frames are converged from the root, so that a frame does not depend
                // on the frames this process happened to render before it (shards and resumed
                // runs give byte-identical frames); bricks already resident stay where they are.
                let mut fresh = Cut::new(self.cut.tree().clone(), self.pool.capacity() as usize);
                let up = fresh.update(&view, &self.frame_params);
                let want: std::collections::HashSet<u32> =
                    fresh.nodes().filter(|&n| fresh.is_resident(n)).collect();
                let mut frees: Vec<u32> = self
                    .blocks_of
                    .keys()
                    .copied()
                    .filter(|n| !want.contains(n))
                    .collect();
                frees.sort_unstable();
                let mut uploads: Vec<u32> = want
                    .iter()
                    .copied()
                    .filter(|n| !self.blocks_of.contains_key(n))
                    .collect();
                uploads.sort_unstable();
                self.cut = fresh;
                (up.stats, frees, uploads)
            } else {
                let up = self.cut.update(&view, &self.frame_params);
                (up.stats, up.frees, up.uploads)
            };
            let mut frees = Vec::with_capacity(free_nodes.len());
            for n in &free_nodes {
                if let Some(b) = self.blocks_of.remove(n) {
                    frees.push(b);
                }
            }
            // Loads take blocks that were free before this update while there are any, and
            // the blocks freed now only after: with a render in flight (frame_then), the
            // blocks it samples are then not written, and the backend may upload beside it.
            let mut released = false;
            let mut loads = Vec::with_capacity(upload_nodes.len());
            for &n in &upload_nodes {
                let mut b = self.pool.alloc();
                if b.is_none() && !released {
                    frees.iter().for_each(|&f| self.pool.free(f));
                    released = true;
                    b = self.pool.alloc();
                }
                let b = b.ok_or_else(|| {
                    SessionError::Budget(format!(
                        "cache full: the cut asked for more than {} blocks",
                        self.pool.capacity()
                    ))
                })?;
                self.blocks_of.insert(n, b);
                loads.push((b, n));
            }
            if !released {
                frees.iter().for_each(|&f| self.pool.free(f));
            }
            (stats, frees, loads)
        };
        let t1 = Instant::now();
        let paged = match self.prefetch.as_mut() {
            Some(p) => {
                let tw = Instant::now();
                p.collect(&loads);
                let wait_ms = tw.elapsed().as_secs_f64() * 1e3;
                self.backend
                    .page_ready(&self.vol, &frees, &loads, &mut p.ready)
                    .map(|(page, taken)| (page, taken, wait_ms))
            }
            None => self
                .backend
                .page(&self.vol, &frees, &loads)
                .map(|page| (page, 0, 0.0)),
        };
        let (page, prefetched, wait_ms) = match paged {
            Ok(p) => p,
            Err(e) => {
                // None of this update's loads counts as resident (some may have landed): a
                // later frame loads them again instead of sampling blocks that hold no brick.
                for &(b, n) in &loads {
                    self.blocks_of.remove(&n);
                    self.pool.free(b);
                }
                return Err(e);
            }
        };
        let t2 = Instant::now();
        // The next frames' cuts, after this frame's paging (what it made resident need not be
        // fetched) and before its rendering (which the thread's decoding overlaps). Their
        // time counts as cut time.
        let mut ahead_ms = 0.0;
        if let Some(ahead) = self.prefetch.as_ref().map(|p| p.ahead(frame)) {
            let mut wanted = Vec::new();
            for f in ahead {
                let cam = self.scene.camera.camera_at(f);
                wanted.extend(self.wanted(&cam));
            }
            wanted.retain(|&n| self.backend.decodes(&self.vol, n));
            let resident = &self.blocks_of;
            if let Some(p) = self.prefetch.as_mut() {
                p.request(wanted, resident);
            }
            ahead_ms = t2.elapsed().as_secs_f64() * 1e3;
        }
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok(Prepared {
            cut_stats,
            page,
            prefetched,
            wait_ms,
            cut_ms: ms(t0, t1) + ahead_ms,
            page_ms: ms(t1, t2),
        })
    }

    fn render_camera_then(
        &mut self,
        cam: &Camera,
        frame: usize,
        next: Option<(usize, Camera)>,
    ) -> Result<(Image, FrameStats), SessionError> {
        let t_start = Instant::now();
        let (prep, paged_ahead) = match self.ahead.take() {
            Some((f, p)) if f == frame => (p?, true),
            // Another frame than announced: converged cuts depend only on their camera, so
            // this one is paged now as if nothing had been done ahead.
            _ => (self.prepare(cam, frame)?, false),
        };
        let t2 = Instant::now();
        let pt = match &self.reference {
            Some(pt) => pt.clone(),
            None => {
                let (cut, blocks, pool) = (&self.cut, &self.blocks_of, &self.pool);
                pagetable::build(&self.vol.index.geometry, |n| match cut.state(n) {
                    NodeState::AboveCut => pagetable::NodeState::Above,
                    NodeState::InCut => pagetable::NodeState::Leaf {
                        block: blocks.get(&n).map(|&b| pool.coords(b)),
                    },
                    NodeState::BelowCut => pagetable::NodeState::Below,
                })?
            }
        };
        let t3 = Instant::now();
        let rays = self.rays(cam);
        let (image, rs) = match self
            .backend
            .render_start(&self.vol, &self.params, &pt, &rays)?
        {
            Some(done) => done,
            None => {
                // The backend renders; meanwhile the next frame's cut and uploads. An error
                // there is the next frame's.
                if let Some((f, next_cam)) = next.filter(|_| self.can_page_ahead()) {
                    self.ahead = Some((f, self.prepare(&next_cam, f)));
                }
                self.backend.render_finish()?
            }
        };
        let t4 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let Prepared {
            cut_stats,
            page,
            prefetched,
            wait_ms,
            cut_ms,
            page_ms,
            ..
        } = prep;
        let stats = FrameStats {
            frame,
            backend: self.backend.name(),
            device: None,
            cut_ms,
            page_ms,
            table_ms: ms(t2, t3),
            render_ms: ms(t3, t4),
            device_times: self.backend.device_times(),
            warnings: self.backend.take_warnings(),
            wall_ms: ms(t_start, t4),
            paged_ahead,
            cut_per_level: cut_stats.cut_per_level.clone(),
            resident: cut_stats.resident,
            blocks: self.pool.capacity() as usize,
            uploads: page.bricks,
            bytes_uploaded: page.bytes,
            bytes_read: page.stored_bytes,
            estimated_error: cut_stats.total_error,
            pixel_error_met: cut_stats.tolerance_met,
            complete: cut_stats.complete,
            missing_bricks: cut_stats.holes,
            page_table_entries: pt.len(),
            prefetched,
            uploads_direct: page.direct,
            prefetch_wait_ms: wait_ms,
            render: rs.into(),
        };
        Ok((image, stats))
    }

    /// The level-0 page table of a reference render (built, and its bricks loaded, once).
    fn reference_table(
        &mut self,
        done: Vec<u32>,
    ) -> Result<(CutStats, Vec<(u32, u32)>), SessionError> {
        if !done.is_empty() {
            self.reference = Some(done);
            return Ok((
                CutStats {
                    complete: true,
                    tolerance_met: true,
                    ..Default::default()
                },
                Vec::new(),
            ));
        }
        let g = &self.vol.index.geometry;
        let mut loads = Vec::new();
        let bricks = &self.vol.index.bricks;
        let pool = &mut self.pool;
        let mut full = false;
        let pt = pagetable::build(g, |n| {
            pagetable::uniform_state(g, 0, n, |node| {
                if bricks[node as usize].kind == BrickKind::Empty {
                    return None;
                }
                let b = pool.alloc();
                full |= b.is_none();
                b.map(|b| {
                    loads.push((b, node));
                    pool.coords(b)
                })
            })
        })?;
        if full {
            return Err(SessionError::Budget(
                "reference render: level 0 does not fit the cache grid".into(),
            ));
        }
        let mut per_level = vec![0u32; g.levels.len()];
        per_level[0] = g.levels[0].brick_count() as u32;
        self.reference = Some(pt);
        let stats = CutStats {
            cut_per_level: per_level,
            cut_nodes: g.levels[0].brick_count() as usize,
            resident: loads.len(),
            complete: true,
            tolerance_met: true,
            ..Default::default()
        };
        Ok((stats, loads))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A budget of more bricks than any grid holds is refused naming the most one holds
    /// (before: "no cache grid of N blocks fits the limits [..]"); the most itself fits, and a
    /// count beyond u32 does not wrap into one that fits.
    #[test]
    fn cache_grid_names_the_most_a_grid_holds() {
        let max = [16384 / 64; 3]; // a 16384³ texture limit in 64³ bricks; z capped at 128
        let most = 256u64 * 256 * 128;
        let g = cache_grid(most, max).unwrap();
        assert!(
            g.iter().map(|&v| v as u64).product::<u64>() >= most,
            "{g:?}"
        );
        for blocks in [most + 1, (1u64 << 32) + 5, u64::MAX] {
            let e = cache_grid(blocks, max).unwrap_err().to_string();
            assert!(
                e.contains(&format!("a cache of {blocks} bricks"))
                    && e.contains("at most 8388608 (256 × 256 × 128")
                    && e.contains("--cache"),
                "{e}"
            );
        }
        assert_eq!(cache_grid(1, max).unwrap(), [1, 1, 1]);
    }
}
