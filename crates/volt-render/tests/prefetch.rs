//! `--prefetch`: the bricks of the next frames decoded ahead on a background thread must not
//! change a single byte of any frame, and must actually be used.

mod common;

use volt_render::session::CpuBackend;

/// A camera flying through the volume with a cache too small for all of it, so that frames
/// keep uploading bricks that the previous frames did not need.
const SCENE: &str = r#"{
  "image": { "width": 128, "height": 128, "background": [0, 0, 0, 1] },
  "camera": {
    "interpolation": "linear",
    "keyframes": [
      { "position": [-60, 30, 40], "look_at": [40, 34, 30], "up": [0, 0, 1], "fov_y_deg": 40, "frames": 10 },
      { "position": [70, 40, 30], "look_at": [200, 40, 30], "up": [0, 0, 1], "fov_y_deg": 40, "frames": 1 }
    ]
  },
  "transfer_function": { "colormap": "viridis", "range": [0, 1], "opacity": [[0, 0], [0.3, 0], [1, 0.2]] },
  "quality": { "step": 0.5, "early_termination": 0.99, "pixel_error": 0.25 }
}"#;

fn frames(path: &std::path::Path, prefetch: usize) -> (Vec<Vec<f32>>, u64, u64) {
    let mut s = common::session_of(SCENE, path, CpuBackend::new, 40 << 14);
    let n = s.scene.camera.frames();
    // An order other than 0, 1, 2, …: the prefetcher must follow the run's order.
    let order: Vec<usize> = (0..n).rev().collect();
    s.set_prefetch(prefetch, order.clone()).unwrap();
    let (mut images, mut uploads, mut prefetched) = (Vec::new(), 0, 0);
    for f in order {
        let (img, st) = s.frame(f).unwrap();
        images.push(img.rgba);
        uploads += st.uploads;
        prefetched += st.prefetched;
    }
    (images, uploads, prefetched)
}

#[test]
fn prefetched_frames_are_byte_identical() {
    let dir = tempfile::tempdir().unwrap();
    let path = common::waves_volume(dir.path());
    let (plain, uploads, none) = frames(&path, 0);
    assert_eq!(none, 0, "prefetch off took prefetched bricks");
    eprintln!("{uploads} uploads over {} frames", plain.len());
    for depth in [1, 3] {
        let (pre, up, prefetched) = frames(&path, depth);
        assert_eq!(up, uploads, "depth {depth}: the cuts changed");
        // Frames after the first upload bricks: some must have come from the prefetcher.
        assert!(
            prefetched > 0 && prefetched <= uploads,
            "depth {depth}: {prefetched} of {uploads} uploads prefetched"
        );
        for (i, (a, b)) in plain.iter().zip(&pre).enumerate() {
            let same =
                a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "depth {depth}: frame {i} differs with prefetch");
        }
    }
}
