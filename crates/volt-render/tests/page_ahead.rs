//! `Session::frame_then`: paging the next frame while the backend renders the current one
//! (what the CUDA backend does with `--overlap on`) must not change a byte of any frame, must
//! report which frames were paged ahead, and must cope with a caller that renders another
//! frame than the one it announced.
//!
//! The CPU backend renders synchronously, so the session never pages ahead with it; `Deferred`
//! below is the CPU backend with its render handed back through `render_finish`, as an
//! asynchronous backend does, which exercises the session's side of the pipeline (the real
//! overlap with a GPU render is measured on the GPU machine, scripts/gpu/scale.sh).

mod common;

use std::collections::HashMap;

use common::session_of;

use volt_render::backend::{RenderParams, RenderStats};
use volt_render::image::Image;
use volt_render::session::{
    Backend, CpuBackend, PageReport, RayGen, Session, SessionError, Volume,
};
use volt_render::store::Decoded;

/// The CPU backend, returning each image from `render_finish` rather than `render_start`.
struct Deferred {
    cpu: CpuBackend,
    done: Option<(Image, RenderStats)>,
    /// Pages while a render was "in flight".
    pages_in_flight: usize,
    /// Blocks holding a brick (what a render started now may sample).
    resident: std::collections::HashSet<u32>,
    /// Of those, the ones the render in flight may sample.
    sampled: std::collections::HashSet<u32>,
    /// Loads, while a render was in flight, into a block it may sample.
    loads_into_sampled: usize,
    /// Of those, loads into a block the same update did not free (a block the next frame
    /// still needs: the session would have lost a brick).
    loads_into_kept: usize,
    /// Fail the next page while a render is in flight (once).
    fail_ahead: bool,
}

impl Deferred {
    fn track(&mut self, frees: &[u32], loads: &[(u32, u32)]) -> Result<(), SessionError> {
        if self.done.is_some() && std::mem::take(&mut self.fail_ahead) {
            return Err(SessionError::Backend {
                backend: "deferred-cpu",
                message: "injected paging failure".into(),
            });
        }
        self.pages_in_flight += self.done.is_some() as usize;
        for b in frees {
            self.resident.remove(b);
        }
        for (b, _) in loads {
            if self.done.is_some() && self.sampled.contains(b) {
                self.loads_into_sampled += 1;
                if !frees.contains(b) {
                    self.loads_into_kept += 1;
                }
            }
            self.resident.insert(*b);
        }
        Ok(())
    }
}

impl Backend for Deferred {
    fn name(&self) -> &'static str {
        "deferred-cpu"
    }
    fn grid(&self) -> [u32; 3] {
        self.cpu.grid()
    }
    fn page(
        &mut self,
        vol: &Volume,
        frees: &[u32],
        loads: &[(u32, u32)],
    ) -> Result<PageReport, SessionError> {
        self.track(frees, loads)?;
        self.cpu.page(vol, frees, loads)
    }
    fn page_ready(
        &mut self,
        vol: &Volume,
        frees: &[u32],
        loads: &[(u32, u32)],
        ready: &mut HashMap<u32, Decoded>,
    ) -> Result<(PageReport, u64), SessionError> {
        self.track(frees, loads)?;
        self.cpu.page_ready(vol, frees, loads, ready)
    }
    fn render(
        &mut self,
        vol: &Volume,
        params: &RenderParams,
        pt: &[u32],
        rays: &RayGen,
    ) -> Result<(Image, RenderStats), SessionError> {
        self.cpu.render(vol, params, pt, rays)
    }
    fn render_start(
        &mut self,
        vol: &Volume,
        params: &RenderParams,
        pt: &[u32],
        rays: &RayGen,
    ) -> Result<Option<(Image, RenderStats)>, SessionError> {
        assert!(self.done.is_none(), "render_start twice");
        self.sampled = self.resident.clone();
        self.done = Some(self.cpu.render(vol, params, pt, rays)?);
        Ok(None)
    }
    fn render_finish(&mut self) -> Result<(Image, RenderStats), SessionError> {
        Ok(self.done.take().expect("render_finish after render_start"))
    }
}

/// A fly-through with a cache too small for the whole volume: frames keep uploading.
const SCENE: &str = r#"{
  "image": { "width": 96, "height": 96, "background": [0, 0, 0, 1] },
  "camera": {
    "interpolation": "linear",
    "keyframes": [
      { "position": [-60, 30, 40], "look_at": [40, 34, 30], "up": [0, 0, 1], "fov_y_deg": 40, "frames": 8 },
      { "position": [70, 40, 30], "look_at": [200, 40, 30], "up": [0, 0, 1], "fov_y_deg": 40, "frames": 1 }
    ]
  },
  "transfer_function": { "colormap": "viridis", "range": [0, 1], "opacity": [[0, 0], [0.3, 0], [1, 0.2]] },
  "quality": { "step": 0.5, "early_termination": 0.99, "pixel_error": 0.25 }
}"#;

fn session<B: Backend>(
    path: &std::path::Path,
    make: impl FnOnce(&Volume, [u32; 3]) -> Result<B, SessionError>,
) -> Session<B> {
    session_with_cache(path, make, 40 << 14)
}

/// A narrow view panning across the volume from outside: each frame sees a part of it, so
/// frames load bricks that came into view and free those that left it, with room to spare in
/// a large cache.
const PAN: &str = r#"{
  "image": { "width": 96, "height": 96, "background": [0, 0, 0, 1] },
  "camera": {
    "interpolation": "linear",
    "keyframes": [
      { "position": [48, 32, -90], "look_at": [0, 32, 32], "up": [0, 1, 0], "fov_y_deg": 12, "frames": 8 },
      { "position": [48, 32, -90], "look_at": [96, 32, 32], "up": [0, 1, 0], "fov_y_deg": 12, "frames": 1 }
    ]
  },
  "transfer_function": { "colormap": "viridis", "range": [0, 1], "opacity": [[0, 0], [0.3, 0], [1, 0.2]] },
  "quality": { "step": 0.5, "early_termination": 0.99, "pixel_error": 0.25 }
}"#;

fn session_with_cache<B: Backend>(
    path: &std::path::Path,
    make: impl FnOnce(&Volume, [u32; 3]) -> Result<B, SessionError>,
    cache_bytes: u64,
) -> Session<B> {
    session_of(SCENE, path, make, cache_bytes)
}

fn deferred(v: &Volume, g: [u32; 3]) -> Result<Deferred, SessionError> {
    Ok(Deferred {
        cpu: CpuBackend::new(v, g)?,
        done: None,
        pages_in_flight: 0,
        resident: Default::default(),
        sampled: Default::default(),
        loads_into_sampled: 0,
        loads_into_kept: 0,
        fail_ahead: false,
    })
}

fn bits(img: &Image) -> Vec<u32> {
    img.rgba.iter().map(|v| v.to_bits()).collect()
}

fn volume(dir: &std::path::Path) -> std::path::PathBuf {
    common::waves_volume(dir)
}

#[test]
fn frames_paged_ahead_are_byte_identical() {
    let dir = tempfile::tempdir().unwrap();
    let path = volume(dir.path());
    let mut plain = session(&path, CpuBackend::new);
    let n = plain.scene.camera.frames();
    // Not 0, 1, 2, …: the announced next frame is what the caller renders next.
    let order: Vec<usize> = (0..n).rev().collect();
    let mut reference = Vec::new();
    let mut uploads = 0;
    for &f in &order {
        let (img, st) = plain.frame_then(f, None).unwrap();
        assert!(!st.paged_ahead);
        uploads += st.uploads;
        reference.push(bits(&img));
    }
    assert!(uploads > 0);
    for prefetch in [0, 2] {
        let mut s = session(&path, deferred);
        s.set_prefetch(prefetch, order.clone()).unwrap();
        let mut up = 0;
        for (i, &f) in order.iter().enumerate() {
            let next = order.get(i + 1).copied();
            let (img, st) = s.frame_then(f, next).unwrap();
            assert_eq!(
                bits(&img),
                reference[i],
                "prefetch {prefetch}: frame {f} differs"
            );
            // Every frame but the first was paged while the one before it rendered.
            assert_eq!(st.paged_ahead, i > 0, "frame {f}");
            assert!(st.wall_ms >= st.render_ms && st.render_ms >= 0.0);
            up += st.uploads;
        }
        assert_eq!(up, uploads, "prefetch {prefetch}: other cuts");
        assert_eq!(s.backend().pages_in_flight, order.len() - 1);
    }
}

#[test]
fn another_frame_than_announced_is_rendered_right() {
    let dir = tempfile::tempdir().unwrap();
    let path = volume(dir.path());
    let mut plain = session(&path, CpuBackend::new);
    let want: Vec<Vec<u32>> = [0, 5, 8]
        .iter()
        .map(|&f| bits(&plain.frame(f).unwrap().0))
        .collect();
    let mut s = session(&path, deferred);
    // announces 3, renders 5: the frame paged ahead is dropped and 5 is paged then
    assert_eq!(bits(&s.frame_then(0, Some(3)).unwrap().0), want[0]);
    let (img, st) = s.frame_then(5, Some(8)).unwrap();
    assert_eq!(bits(&img), want[1]);
    assert!(!st.paged_ahead);
    let (img, st) = s.frame(8).unwrap();
    assert_eq!(bits(&img), want[2]);
    assert!(st.paged_ahead);
}

#[test]
fn the_cpu_backend_never_pages_ahead() {
    let dir = tempfile::tempdir().unwrap();
    let path = volume(dir.path());
    let mut s = session(&path, CpuBackend::new);
    s.frame_then(0, Some(1)).unwrap();
    let (_, st) = s.frame_then(1, Some(2)).unwrap();
    assert!(!st.paged_ahead, "a synchronous backend cannot overlap");
}

#[test]
fn loads_ahead_avoid_the_blocks_the_render_samples() {
    // With room in the cache, a frame paged ahead loads only into blocks the frame in flight
    // does not sample, so the CUDA pager may write them while it renders.
    let dir = tempfile::tempdir().unwrap();
    let path = volume(dir.path());
    let mut s = session_of(PAN, &path, deferred, 16 << 20);
    let n = s.scene.camera.frames();
    let mut uploads_ahead = 0;
    for f in 0..n {
        let (_, st) = s.frame_then(f, (f + 1 < n).then_some(f + 1)).unwrap();
        if st.paged_ahead {
            uploads_ahead += st.uploads;
        }
    }
    assert!(
        uploads_ahead > 0,
        "the pan uploads bricks in frames paged ahead"
    );
    assert_eq!(s.backend().loads_into_sampled, 0);
    // A cache with no room to spare must reuse blocks freed by the same update: the session
    // still renders right (frames_paged_ahead_are_byte_identical), and the backend is told
    // by the frees it gets (the CUDA backend then waits for the render).
    let mut tight = session(&path, deferred);
    for f in 0..n {
        tight.frame_then(f, (f + 1 < n).then_some(f + 1)).unwrap();
    }
    let b = tight.backend();
    eprintln!(
        "tight cache: {} loads ahead into blocks the render in flight samples",
        b.loads_into_sampled
    );
    assert!(
        b.loads_into_sampled > 0,
        "the tight cache should force reuse"
    );
    assert_eq!(
        b.loads_into_kept, 0,
        "a load overwrote a block the next frame keeps"
    );
}

#[test]
fn a_failed_page_ahead_fails_its_frame_only() {
    let dir = tempfile::tempdir().unwrap();
    let path = volume(dir.path());
    // The pan loads bricks in every frame, so a lost upload would show.
    let mut plain = session_of(PAN, &path, CpuBackend::new, 16 << 20);
    let want: Vec<Vec<u32>> = (0..3).map(|f| bits(&plain.frame(f).unwrap().0)).collect();
    let mut s = session_of(PAN, &path, deferred, 16 << 20);
    s.frame_then(0, Some(1)).unwrap(); // nothing in flight yet: frame 0 pages normally
    s.backend_mut().fail_ahead = true;
    // frame 1 renders; paging frame 2 ahead fails
    let (img, _) = s.frame_then(1, Some(2)).unwrap();
    assert_eq!(bits(&img), want[1]);
    let e = s.frame_then(2, None).unwrap_err();
    assert!(e.to_string().contains("injected paging failure"), "{e}");
    // the run goes on: frame 2 again, paged now, is right
    let (img, st) = s.frame_then(2, None).unwrap();
    assert_eq!(bits(&img), want[2]);
    assert!(!st.paged_ahead);
    assert!(
        st.uploads > 0,
        "frame 2 loads the bricks whose upload failed"
    );
    // an error paged ahead for frame 2 is not reported for another frame
    s.backend_mut().fail_ahead = true;
    s.frame_then(0, Some(2)).unwrap();
    let (img, _) = s.frame_then(1, None).unwrap();
    assert_eq!(bits(&img), want[1]);
}
