//! What the session tests share: a small refinable volume and a CPU-parameter session over a
//! scene given as JSON.

use std::path::{Path, PathBuf};

use volt_format::DType;
use volt_render::backend::RenderParams;
use volt_render::scene::Scene;
use volt_render::session::{Backend, Session, SessionError, SessionOptions, Volume};
use volt_render::store::write_analytic_volume_refinable;

/// Writes `dir/waves.volt`: 96×64×64 u8 waves in 16³ bricks, every level refinable.
pub fn waves_volume(dir: &Path) -> PathBuf {
    let path = dir.join("waves.volt");
    write_analytic_volume_refinable(&path, [96, 64, 64], 16, DType::U8, |_, i| {
        let [x, y, z] = i.map(|v| v as f64);
        (127.5 + 127.0 * (0.21 * x).sin() * (0.17 * y + 0.3).cos() * (0.13 * z).sin()).round()
    })
    .unwrap();
    path
}

/// A session over `path` with the scene `scene` (value range [0, 1], a 256-entry LUT, early
/// termination at 99 % opacity), a cache of `cache_bytes`, and the backend `make` builds.
pub fn session_of<B: Backend>(
    scene: &str,
    path: &Path,
    make: impl FnOnce(&Volume, [u32; 3]) -> Result<B, SessionError>,
    cache_bytes: u64,
) -> Session<B> {
    let vol = Volume::open(path).unwrap();
    let meta = &vol.index.meta;
    let scene = Scene::from_json_str(scene, ".").unwrap();
    let bbox = scene
        .volume
        .world_bbox(meta.dims, meta.spacing, meta.origin);
    let resolved = scene.resolve((0.0, 1.0), bbox).unwrap();
    let mut params = RenderParams::new(
        resolved.width,
        resolved.height,
        resolved.transfer.lut(256),
        resolved.transfer.range(),
    );
    params.early_termination = Some(0.01);
    let opts = SessionOptions {
        cache_bytes,
        uploads: None,
        capped_ops: 64,
        reference: false,
    };
    let max = volt_format::page_table::MAX_BLOCKS;
    Session::new(vol, resolved, params, &opts, make, max).unwrap()
}
