//! Host emulation of the kernels (tests only): `kernels/host_harness.cpp` compiles
//! `render.cu`, `incore.cu` and `pager.cu` as plain C++ with `kernels/host_emu.h` standing in
//! for CUDA (textures filtered as the CUDA guide specifies, one thread at a time), and these
//! tests compare what it computes with the CPU backend on the self-test's own scenes.
//!
//! This checks the kernels' logic (structure layouts, traversal, sample grid, compositing,
//! shading, pager indexing) on a machine without a GPU, and with the texture unit's 8-bit
//! filter weights emulated it predicts the GPU parity margins. It does not replace the GPU
//! self-test: NVRTC's code, the real texture unit and CUDA's math library only run there.
//! The tests print "skipped: no C++ compiler" where `c++` (or `$CXX`) is missing.

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};
    use std::process::Command;
    use std::sync::OnceLock;

    use volt_format::page_table::Entry;
    use volt_format::DType;

    use super::super::render::FrameConst;
    use super::super::selftest::{
        flat_scenes, psnr, smooth_field, smooth_scenes, Table, Volume, FLAT_DIMS, SMOOTH_DIMS,
    };
    use crate::backend::{clip_ray, cpu, RenderParams, RenderStats};
    use crate::camera::Camera;
    use crate::image::Image;
    use crate::session::RayGen;
    use volt_format::page_table::MAX_BLOCKS;

    const KERNELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../kernels");

    /// Compiles the harness once per test process; `None` without a C++ compiler.
    fn harness() -> Option<&'static Path> {
        static H: OnceLock<Option<PathBuf>> = OnceLock::new();
        H.get_or_init(|| {
            let cxx = std::env::var("CXX").unwrap_or_else(|_| "c++".into());
            let dir = std::env::temp_dir().join(format!("volt-emu-{}", std::process::id()));
            std::fs::create_dir_all(&dir).ok()?;
            let exe = dir.join("host_harness");
            let out = Command::new(&cxx)
                .args(["-std=c++17", "-O2", "-ffp-contract=off", "-fno-fast-math"])
                .arg("-I")
                .arg(KERNELS)
                .arg(Path::new(KERNELS).join("host_harness.cpp"))
                .arg("-o")
                .arg(&exe)
                .output()
                .ok()?;
            assert!(
                out.status.success(),
                "{cxx} failed on kernels/host_harness.cpp:\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
            Some(exe)
        })
        .as_deref()
    }

    macro_rules! need_harness {
        () => {
            match harness() {
                Some(h) => h,
                None => {
                    eprintln!("skipped: no C++ compiler");
                    return;
                }
            }
        };
    }

    fn f32s(b: &[u8]) -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }

    fn write(dir: &Path, name: &str, bytes: &[u8]) {
        std::fs::write(dir.join(name), bytes).unwrap();
    }

    thread_local! {
        /// Rays `render_segments3` left to its fallback kernel in this test's emulations (the
        /// harness's fallback.bin), so that a test can check both paths ran.
        static FALLBACK_RAYS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
    }

    fn fallback_rays() -> u64 {
        FALLBACK_RAYS.with(|c| c.get())
    }

    fn run(exe: &Path, dir: &Path) {
        let out = Command::new(exe).arg(dir).output().unwrap();
        assert!(
            out.status.success(),
            "host_harness failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// The brick cache's 3D array as the GPU holds it: block (bx, by, bz) of the store's grid
    /// at `(b·B, …)`, x fastest.
    fn cache_array(vol: &Volume) -> (Vec<f32>, [u32; 3]) {
        let b = vol.dg.brick as usize;
        let g = vol.pool_grid;
        let ext = g.map(|v| v * b as u32);
        let (ax, ay) = (ext[0] as usize, ext[1] as usize);
        let mut a = vec![f32::NAN; ax * ay * ext[2] as usize];
        for blk in 0..vol.store.capacity() {
            let Some(v) = vol.store.block(blk) else {
                continue;
            };
            let c = crate::pagetable::block_coords(g, blk).map(|x| x as usize * b);
            for z in 0..b {
                for y in 0..b {
                    let d = ((c[2] + z) * ay + c[1] + y) * ax + c[0];
                    a[d..d + b].copy_from_slice(&v[(z * b + y) * b..(z * b + y) * b + b]);
                }
            }
        }
        (a, ext)
    }

    /// Runs `kind` (`render` or `incore`) in the harness.
    #[allow(clippy::too_many_arguments)]
    fn emulate(
        exe: &Path,
        kind: &str,
        params: &RenderParams,
        vol: &Volume,
        volume: &[f32],
        ext: [u32; 3],
        pt: Option<&[u32]>,
        rays: &RayGen,
        eight_bit: bool,
    ) -> (Image, RenderStats) {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let mut fc = FrameConst::new(params, &vol.dg, rays, true, true, true);
        if let Some(pt) = pt {
            // After the padding, the cache's check bits as Renderer::set_page_table puts
            // them, set as Pager::upload_store sets them (a block is checked exactly when its
            // voxels hold a NaN), so the kernels' per-block skip of the check is exercised too.
            let grid = vol.pool_grid;
            let mut bits = vec![0u32; vol.store.capacity().div_ceil(32) as usize];
            for b in 0..vol.store.capacity() {
                if super::super::cache::store_block_checks(&vol.store, b) {
                    bits[b as usize / 32] |= 1 << (b % 32);
                }
            }
            let mut padded = pt.to_vec();
            padded.resize(pt.len() + 8, Entry::Empty.encode().unwrap());
            fc.check_at = padded.len() as u32;
            fc.cache_grid = grid;
            padded.extend_from_slice(&bits);
            write(d, "pt.bin", bytemuck::cast_slice(&padded));
        }
        write(d, "frame.bin", bytemuck::bytes_of(&fc));
        write(d, "volume.bin", bytemuck::cast_slice(volume));
        write(d, "lut.bin", bytemuck::cast_slice(&params.lut));
        std::fs::write(
            d.join("params.txt"),
            format!(
                "{kind} {} {} {} {} {}\n",
                ext[0],
                ext[1],
                ext[2],
                params.lut.len(),
                eight_bit as u32
            ),
        )
        .unwrap();
        run(exe, d);
        if kind == "render_segments3" {
            let b = std::fs::read(d.join("fallback.bin")).unwrap();
            let n = u32::from_le_bytes(b[..4].try_into().unwrap());
            FALLBACK_RAYS.with(|c| c.set(c.get() + u64::from(n)));
        }
        let px = f32s(&std::fs::read(d.join("image.bin")).unwrap());
        let st: Vec<u64> = std::fs::read(d.join("stats.bin"))
            .unwrap()
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let stats = RenderStats {
            rays: st[0],
            rays_hit: st[1],
            samples: st[2],
            missing_samples: st[3],
            data_leaves: st[4],
            empty_leaves: st[5],
            early_terminated: st[6],
            opaque: st[7],
            lookup_retries: st[8],
            capped_rays: st[9],
            invalid_rays: st[10],
            nan_pixels: st[11],
        };
        (
            Image {
                width: params.width,
                height: params.height,
                rgba: px,
            },
            stats,
        )
    }

    /// Emulated `volt_probe_texture`: (texture unit alone, renderer's `volt_sample`) per
    /// texel coordinate of an `ext` array.
    fn probe(exe: &Path, array: &[f32], ext: [u32; 3], coords: &[[f32; 3]]) -> Vec<[f32; 2]> {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        write(d, "volume.bin", bytemuck::cast_slice(array));
        write(d, "coords.bin", bytemuck::cast_slice(coords));
        std::fs::write(
            d.join("params.txt"),
            format!(
                "probe {} {} {} {} 1\n",
                ext[0],
                ext[1],
                ext[2],
                coords.len()
            ),
        )
        .unwrap();
        run(exe, d);
        f32s(&std::fs::read(d.join("probe.bin")).unwrap())
            .chunks_exact(2)
            .map(|p| [p[0], p[1]])
            .collect()
    }

    /// Expected: with the texture unit's 8-bit weights (a corner of weight 0 dropped, as
    /// measured on H100), the texture alone misses a NaN corner at zero and tiny weights, and
    /// `volt_sample` restores the CPU's rule — any NaN corner of the sample's cell makes it
    /// missing — without marking samples of cells that hold no NaN.
    #[test]
    fn emulated_sample_sees_nan_corners_of_zero_weight() {
        let exe = need_harness!();
        let ext = [6u32, 4, 4];
        let mut a = vec![0.25f32; 6 * 4 * 4];
        let nan_at = 3 + 6 * (1 + 4); // voxel (3, 1, 1)
        a[nan_at] = f32::NAN;
        // Stored-voxel coordinate u (voxel j's centre at j); the texture's is u + 0.5.
        let at = |u: [f64; 3]| u.map(|v| (v + 0.5) as f32);
        // (u, CPU rule: the cell [floor u, floor u + 1]³ holds voxel (3, 1, 1))
        let cases: Vec<([f64; 3], bool)> = vec![
            ([2.0, 1.0, 1.0], true),   // centre of (2,1,1): NaN corner of weight 0
            ([2.001, 1.0, 1.0], true), // 8-bit weight rounds to 0
            ([2.0 + 1.0 / 300.0, 1.0, 1.0], true),
            ([2.5, 1.0, 1.0], true), // weight 1/2: the texture unit sees it too
            ([2.999, 1.0, 1.0], true), // the other corner's weight rounds to 0
            ([1.999, 1.0, 1.0], false), // cell [1, 2]: no NaN corner
            ([4.0, 1.0, 1.0], false), // cell [4, 5]
            ([2.0, 2.0, 2.0], false), // cell [2,3]×[2,3]×[2,3]
            ([2.0, 2.001, 1.0], false), // y cell [2, 3]: near its plane, no NaN corner
        ];
        let coords: Vec<[f32; 3]> = cases.iter().map(|c| at(c.0)).collect();
        let got = probe(exe, &a, ext, &coords);
        for ((u, cpu), g) in cases.iter().zip(&got) {
            assert_eq!(g[1].is_nan(), *cpu, "volt_sample at u = {u:?}: {g:?}");
            if !cpu {
                assert_eq!(g[0], g[1], "no change where the cell has no NaN: {u:?}");
            }
        }
        // the texture unit alone drops the zero-weight corner at the voxel centre
        assert!(!got[0][0].is_nan() && !got[1][0].is_nan() && got[3][0].is_nan());
    }

    const MAX_GRID: [u32; 3] = [256, 256, MAX_BLOCKS[2]];

    /// The harness's render variants besides `render` (the nested loops): each must give its
    /// pixels and counts exactly. One thread at a time has no warp: a `-run` variant's run is
    /// the lane's whole leaf in two columns of every four and nothing in the others (on the
    /// GPU, the warp's minimum), so that both the runs and the per-iteration samples, with
    /// refills ahead of need in the odd columns, are exercised; the GPU's own warps are checked
    /// there, where the benchmark and `scale.sh` compare every variant's frames with the
    /// default's.
    /// `render_segments` is the walk and the march in two kernels (every ray here within its
    /// cap), `render_segments3` the same with 3 segments a ray, so that many rays take its
    /// fallback kernel (the tests that run it fail if none does); `render_segments_flat` the
    /// default march (`VOLT_V_FLAT`), `render_segments_flat_pf` with `VOLT_V_PREFETCH` too,
    /// `render_segments_late` with `VOLT_V_LATE`, `render_segments_last` (the default) with
    /// `VOLT_V_LAST` too (the ray ends at the walk's last mark), `render_segments_last_pf` with
    /// `VOLT_V_PREFETCH` as well.
    const VARIANTS: [&str; 10] = [
        "render_ahead_run",
        "render_ahead4_run",
        "render_split",
        "render_segments",
        "render_segments3",
        "render_segments_flat",
        "render_segments_flat_pf",
        "render_segments_late",
        "render_segments_last",
        "render_segments_last_pf",
    ];

    /// Every parity scene of the self-test: exact filter weights must match the CPU to float
    /// rounding; 8-bit weights (what the texture unit does) must stay inside the self-test's
    /// parity thresholds.
    #[test]
    fn emulated_render_matches_cpu_on_selftest_scenes() {
        let exe = need_harness!();
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (128, 96);
        let smooth = Volume::create(
            dir.path(),
            "smooth",
            SMOOTH_DIMS,
            16,
            smooth_field(SMOOTH_DIMS),
            MAX_GRID,
        )
        .unwrap();
        let flat = Volume::create(
            dir.path(),
            "flat",
            FLAT_DIMS,
            16,
            smooth_field(FLAT_DIMS),
            MAX_GRID,
        )
        .unwrap();
        let mut failures = Vec::new();
        for (vol, scenes) in [
            (&smooth, smooth_scenes(SMOOTH_DIMS, w, h)),
            (&flat, flat_scenes(FLAT_DIMS, w, h)),
        ] {
            let (array, ext) = cache_array(vol);
            for sc in scenes {
                let pt = vol.table(sc.table).unwrap();
                let rays = sc.rays;
                let (cpu_img, _) = cpu::render(&sc.params, &pt, &vol.dg, &vol.store, |x, y| {
                    rays.voxel_ray(x, y)
                })
                .unwrap();
                // The kernels do not skip transparent macro cells (the CPU's cell skipping
                // changes no pixel, only the work), so counts compare against a CPU render
                // without it.
                let no_skip = RenderParams {
                    cell_skipping: false,
                    ..sc.params.clone()
                };
                let (no_skip_img, cpu_st) =
                    cpu::render(&no_skip, &pt, &vol.dg, &vol.store, |x, y| {
                        rays.voxel_ray(x, y)
                    })
                    .unwrap();
                assert_eq!(
                    cpu_img, no_skip_img,
                    "{}: cell skipping changed pixels",
                    sc.name
                );
                for eight in [false, true] {
                    let (img, st) = emulate(
                        exe,
                        "render",
                        &sc.params,
                        vol,
                        &array,
                        ext,
                        Some(&pt),
                        &rays,
                        eight,
                    );
                    // The queued loops (volt_cast_ahead) reorder only which lane waits for
                    // which and when a lookup is done: every ray's operations, so every pixel
                    // and count, are the same.
                    for variant in VARIANTS {
                        let (v_img, v_st) = emulate(
                            exe,
                            variant,
                            &sc.params,
                            vol,
                            &array,
                            ext,
                            Some(&pt),
                            &rays,
                            eight,
                        );
                        assert_eq!(v_img, img, "{}: {variant} changed pixels", sc.name);
                        assert_eq!(v_st, st, "{}: {variant} changed counts", sc.name);
                    }
                    let p = psnr(&cpu_img, &img);
                    let m = cpu_img.max_abs_diff(&img);
                    eprintln!(
                        "{} ({} weights): PSNR {} dB, max |Δ| {:.2e} ({:.3}/255); samples {} vs {}, missing {} vs {}, retries {} vs {}",
                        sc.name,
                        if eight { "8-bit" } else { "exact" },
                        p.map_or("∞".into(), |p| format!("{p:.1}")),
                        m,
                        m * 255.0,
                        cpu_st.samples,
                        st.samples,
                        cpu_st.missing_samples,
                        st.missing_samples,
                        cpu_st.lookup_retries,
                        st.lookup_retries
                    );
                    assert_eq!(st.rays, cpu_st.rays, "{}", sc.name);
                    assert_eq!(st.rays_hit, cpu_st.rays_hit, "{}", sc.name);
                    assert_eq!(st.nan_pixels, 0, "{}", sc.name);
                    // The traversal and sample grid are exact copies: same samples taken.
                    // With early termination on, a transmittance within rounding of the
                    // threshold may stop a ray one sample apart.
                    let slack = if sc.params.early_termination.is_some() {
                        cpu_st.rays_hit / 100
                    } else {
                        0
                    };
                    assert!(
                        st.samples.abs_diff(cpu_st.samples) <= slack,
                        "{}: {} vs {} samples",
                        sc.name,
                        st.samples,
                        cpu_st.samples
                    );
                    if !eight && slack == 0 {
                        assert_eq!(st.data_leaves, cpu_st.data_leaves, "{}", sc.name);
                        assert_eq!(st.empty_leaves, cpu_st.empty_leaves, "{}", sc.name);
                    }
                    let (min_psnr, max_abs) = if eight {
                        (
                            super::super::selftest::PARITY_PSNR_DB,
                            super::super::selftest::PARITY_MAX_ABS,
                        )
                    } else {
                        (100.0, 1e-3)
                    };
                    if p.is_some_and(|p| p < min_psnr) || m > max_abs {
                        failures.push(format!("{} eight_bit={eight}: PSNR {p:?} max {m}", sc.name));
                    }
                }
            }
        }
        assert!(failures.is_empty(), "{failures:#?}");
        assert!(
            fallback_rays() > 0,
            "no ray took render_segments3's fallback"
        );
    }

    /// The variants over a volume with holes of whole bricks (empty leaves at every level,
    /// between data leaves and at a ray's ends): what the queued loops carry past leaves
    /// without samples (their counts, `acc.covered`) must come out as the nested loops have
    /// it. The self-test's volumes have no empty leaves. Exact filter weights only: the
    /// variants, not the texture unit, are under test.
    #[test]
    fn emulated_variants_agree_across_empty_leaves() {
        let exe = need_harness!();
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (128, 96);
        let dims = SMOOTH_DIMS;
        let smooth = smooth_field(dims);
        let cut = 64.0;
        let field = move |p: [f64; 3]| {
            // Bricks are 16 voxels: a third of the level-0 bricks, and past x = 64 every
            // level's, are all missing.
            let cell = [0, 1, 2].map(|a| (p[a] / 16.0).floor() as i64);
            if (cell[0] + cell[1] + cell[2]).rem_euclid(3) == 0 || p[0] > cut {
                f64::NAN
            } else {
                smooth(p)
            }
        };
        let vol = Volume::create(dir.path(), "holes", dims, 16, field, MAX_GRID).unwrap();
        let (array, ext) = cache_array(&vol);
        let mut empty = 0;
        for mut sc in smooth_scenes(dims, w, h) {
            // Samples next to a hole are missing: visible, their weights (which depend on
            // where the hole before them ended) show in the pixels.
            sc.params.missing_color = [1.0, 0.1, 0.1, 0.3];
            let pt = vol.table(sc.table).unwrap();
            let rays = sc.rays;
            let no_skip = RenderParams {
                cell_skipping: false,
                ..sc.params.clone()
            };
            let (cpu_img, cpu_st) = cpu::render(&no_skip, &pt, &vol.dg, &vol.store, |x, y| {
                rays.voxel_ray(x, y)
            })
            .unwrap();
            let run = |variant| {
                emulate(
                    exe,
                    variant,
                    &sc.params,
                    &vol,
                    &array,
                    ext,
                    Some(&pt),
                    &rays,
                    false,
                )
            };
            let (img, st) = run("render");
            for variant in VARIANTS {
                let (v_img, v_st) = run(variant);
                assert_eq!(v_img, img, "{}: {variant} changed pixels", sc.name);
                assert_eq!(v_st, st, "{}: {variant} changed counts", sc.name);
            }
            // With early termination a ray may stop a sample apart from the CPU's (see
            // emulated_render_matches_cpu_on_selftest_scenes), and so a leaf apart.
            if sc.params.early_termination.is_none() {
                assert_eq!(st.samples, cpu_st.samples, "{}", sc.name);
                assert_eq!(st.data_leaves, cpu_st.data_leaves, "{}", sc.name);
                assert_eq!(st.empty_leaves, cpu_st.empty_leaves, "{}", sc.name);
            }
            // Against the CPU, the self-test's margin: a ray stopped a sample apart by early
            // termination shows in its pixel.
            let p = psnr(&cpu_img, &img);
            assert!(
                p.is_none_or(|p| p >= super::super::selftest::PARITY_PSNR_DB),
                "{}: PSNR {p:?} against the CPU",
                sc.name
            );
            eprintln!(
                "{}: PSNR {p:?}, {} data and {} empty leaves, {} retries",
                sc.name, st.data_leaves, st.empty_leaves, st.lookup_retries
            );
            empty += st.empty_leaves;
        }
        assert!(empty > 0, "no empty leaves met");
        assert!(
            fallback_rays() > 0,
            "no ray took render_segments3's fallback"
        );
    }

    /// The homogeneous slab through the emulated kernel: `1 − e^(−σL)` within 1e-4.
    #[test]
    fn emulated_slab_is_exact() {
        let exe = need_harness!();
        let dir = tempfile::tempdir().unwrap();
        let sdims = [24u64, 20, 50];
        let vol = Volume::create(dir.path(), "slab", sdims, 16, |_| 0.5, MAX_GRID).unwrap();
        let (array, ext) = cache_array(&vol);
        let alpha0 = 0.05f32;
        let (sw, sh) = (24u32, 20u32);
        let d = sdims.map(|v| v as f64);
        let sigma = -(1.0 - f64::from(alpha0)).ln();
        for level in 0..3 {
            for step in [0.5, 0.37, 2.3] {
                let mut p =
                    RenderParams::new(sw, sh, vec![[0.8, 0.6, 0.2, alpha0]; 16], (0.0, 1.0));
                p.step = step;
                p.early_termination = None;
                p.background = [0.0; 4];
                let cam = Camera {
                    fov_y_deg: 20.0,
                    ..Camera::looking_at(
                        [0.5 * d[0] + 7.0, 0.5 * d[1] - 5.0, -60.0],
                        [0.5 * d[0], 0.5 * d[1], 0.5 * d[2]],
                    )
                };
                let rays = RayGen::new(&cam, sw, sh, [0.0; 3], [1.0; 3]);
                let pt = vol.table(Table::Uniform(level)).unwrap();
                for eight in [false, true] {
                    let (img, _) = emulate(
                        exe,
                        "render",
                        &p,
                        &vol,
                        &array,
                        ext,
                        Some(&pt),
                        &rays,
                        eight,
                    );
                    let mut worst = 0.0f64;
                    for y in 0..sh {
                        for x in 0..sw {
                            let (o, dir) = rays.voxel_ray(x, y);
                            let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
                            let want = clip_ray(o, dir.map(|v| v / n), d)
                                .map_or(0.0, |(t0, t1)| 1.0 - (-sigma * (t1 - t0)).exp());
                            worst = worst.max((f64::from(img.pixel(x, y)[3]) - want).abs());
                        }
                    }
                    assert!(
                        worst <= 1e-4,
                        "level {level} step {step} 8-bit {eight}: {worst:e}"
                    );
                }
            }
        }
    }

    /// The in-core kernel over the assembled level 0 agrees with the paged kernel's level-0
    /// cut (they differ only in how texel coordinates round).
    #[test]
    fn emulated_incore_matches_paged() {
        let exe = need_harness!();
        let dir = tempfile::tempdir().unwrap();
        let vol = Volume::create(
            dir.path(),
            "smooth",
            SMOOTH_DIMS,
            16,
            smooth_field(SMOOTH_DIMS),
            MAX_GRID,
        )
        .unwrap();
        let (array, ext) = cache_array(&vol);
        let map = volt_format::MappedFile::open(&dir.path().join("smooth.volt")).unwrap();
        let level0 = super::super::cache::assemble_level0(&vol.index, map.bytes()).unwrap();
        let dims = SMOOTH_DIMS.map(|d| d as u32);
        for sc in smooth_scenes(SMOOTH_DIMS, 96, 64)
            .into_iter()
            .filter(|s| s.table == Table::Uniform(0))
        {
            let pt = vol.table(sc.table).unwrap();
            let (paged, ps) = emulate(
                exe,
                "render",
                &sc.params,
                &vol,
                &array,
                ext,
                Some(&pt),
                &sc.rays,
                false,
            );
            let (incore, is) = emulate(
                exe, "incore", &sc.params, &vol, &level0, dims, None, &sc.rays, false,
            );
            let p = psnr(&paged, &incore);
            let m = paged.max_abs_diff(&incore);
            eprintln!(
                "{}: in-core vs paged PSNR {} dB, max {m:.2e}; samples {} vs {}",
                sc.name,
                p.map_or("∞".into(), |p| format!("{p:.1}")),
                is.samples,
                ps.samples
            );
            assert!(p.is_none_or(|p| p > 60.0) && m < 2e-3, "{}", sc.name);
        }
    }

    /// Runs the emulated paging kernel `kernel` (`pager`, or `typedK` for `volt_pager_typed`
    /// with kind K) on `staging` with the upload queue `jobs` ((slot, block)) into an array of
    /// `ext` texels; returns the array.
    fn run_pager(
        exe: &Path,
        kernel: &str,
        ext: [u32; 3],
        brick: u32,
        jobs: &[(u32, [u32; 3])],
        staging: &[u8],
    ) -> Vec<f32> {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let queue: Vec<u32> = jobs
            .iter()
            .flat_map(|(s, c)| [*s, c[0], c[1], c[2]])
            .collect();
        write(d, "staging.bin", staging);
        write(d, "queue.bin", bytemuck::cast_slice(&queue));
        std::fs::write(
            d.join("params.txt"),
            format!(
                "{kernel} {} {} {} {brick} {}\n",
                ext[0],
                ext[1],
                ext[2],
                jobs.len()
            ),
        )
        .unwrap();
        run(exe, d);
        f32s(&std::fs::read(d.join("array.bin")).unwrap())
    }

    /// Index in an array of `ext` texels of voxel `v` of the brick of edge `b` in block `c`.
    fn texel(ext: [u32; 3], b: usize, c: [u32; 3], v: [usize; 3]) -> usize {
        let (ax, ay) = (ext[0] as usize, ext[1] as usize);
        ((c[2] as usize * b + v[2]) * ay + c[1] as usize * b + v[1]) * ax + c[0] as usize * b + v[0]
    }

    /// The paging kernel puts every voxel of every queued brick where the texture reads it.
    #[test]
    fn emulated_pager_places_bricks() {
        let exe = need_harness!();
        for brick in [16u32, 33, 64] {
            let b = brick as usize;
            let grid = [3u32, 2, 2];
            let ext = grid.map(|g| g * brick);
            let jobs: Vec<(u32, [u32; 3])> = vec![(0, [2, 1, 0]), (1, [0, 0, 1]), (2, [1, 1, 1])];
            let staging: Vec<f32> = (0..jobs.len() * b * b * b)
                .map(|i| i as f32 + 0.25)
                .collect();
            let a = run_pager(
                exe,
                "pager",
                ext,
                brick,
                &jobs,
                bytemuck::cast_slice(&staging),
            );
            let mut written = 0;
            for (slot, c) in &jobs {
                for z in 0..b {
                    for y in 0..b {
                        for x in 0..b {
                            let want = staging[*slot as usize * b * b * b + (z * b + y) * b + x];
                            let at = texel(ext, b, *c, [x, y, z]);
                            assert_eq!(a[at], want, "brick {brick} slot {slot} voxel {x},{y},{z}");
                            written += 1;
                        }
                    }
                }
            }
            assert_eq!(a.iter().filter(|&&v| v != 0.0).count(), written);
        }
    }

    /// Emulated `volt_pager_typed` puts each raw integer brick of its packed staging into its
    /// block as the CPU's decoder converts it (`v as f32`; u32 past 2^24 rounds to nearest),
    /// for every kind cache.rs's `DirectKind` gives it.
    #[test]
    fn emulated_typed_pager_converts_like_the_decoder() {
        use super::super::cache::DirectKind;
        let exe = need_harness!();
        let brick = 17u32;
        let b = brick as usize;
        let n = b * b * b;
        let grid = [2u32, 2, 1];
        let ext = grid.map(|g| g * brick);
        let jobs: Vec<(u32, [u32; 3])> = vec![(1, [1, 0, 0]), (0, [0, 1, 0])];
        for dt in [DType::U8, DType::U16, DType::I16, DType::U32] {
            let Some(DirectKind::Int { code, width }) = DirectKind::of(dt) else {
                panic!("{dt} is converted on the device");
            };
            // values over each type's range (u32 ones past 2^24, not all representable)
            let vals: Vec<f64> = (0..jobs.len() * n)
                .map(|i| {
                    let h = ((i * 7919) % 65521) as f64;
                    match dt {
                        DType::U8 => h % 256.0,
                        DType::U16 => h,
                        DType::I16 => h - 32768.0,
                        _ => h * 65537.0 + (i % 3) as f64,
                    }
                })
                .collect();
            let mut staging = Vec::with_capacity(vals.len() * width);
            for &v in &vals {
                match dt {
                    DType::U8 => staging.push(v as u8),
                    DType::U16 => staging.extend((v as u16).to_le_bytes()),
                    DType::I16 => staging.extend((v as i16).to_le_bytes()),
                    _ => staging.extend((v as u32).to_le_bytes()),
                }
            }
            let a = run_pager(exe, &format!("typed{code}"), ext, brick, &jobs, &staging);
            let mut rounded = 0;
            for (slot, c) in &jobs {
                for z in 0..b {
                    for y in 0..b {
                        for x in 0..b {
                            let v = vals[*slot as usize * n + (z * b + y) * b + x];
                            let want = match dt {
                                DType::U32 => v as u32 as f32,
                                _ => v as f32,
                            };
                            rounded += (want as f64 != v) as usize;
                            let at = texel(ext, b, *c, [x, y, z]);
                            assert_eq!(
                                a[at].to_bits(),
                                want.to_bits(),
                                "{dt} slot {slot} voxel {x},{y},{z}"
                            );
                        }
                    }
                }
            }
            assert_eq!(rounded > 0, dt == DType::U32, "{dt}: rounding exercised");
        }
    }

    /// Emulated `volt_find_leaves` (the kernels' root descent, `volt_find_leaf`) finds the
    /// leaf `pagetable::find_leaf` finds, for random points and points on and just below
    /// brick faces of a random mixed-level cut.
    #[test]
    fn emulated_find_leaf_matches_the_cpu() {
        let exe = need_harness!();
        let dir = tempfile::tempdir().unwrap();
        let vol = Volume::create(
            dir.path(),
            "smooth",
            SMOOTH_DIMS,
            16,
            smooth_field(SMOOTH_DIMS),
            MAX_GRID,
        )
        .unwrap();
        let pt = vol.table(Table::Random(0x5eed, 0.7)).unwrap();
        let dims = SMOOTH_DIMS;
        let mut seed = 42u64;
        let mut unit = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let core = vol.dg.core as f64;
        let mut pts = Vec::new();
        for i in 0..3000 {
            let mut p = [0, 1, 2].map(|a| (unit() * dims[a] as f64) as f32);
            if i % 2 == 1 {
                let a = i % 3;
                let k = (unit() * 8.0).floor() * core * (1u64 << (i % 3)) as f64;
                p[a] = (k as f32).min(dims[a] as f32);
                if i % 4 == 3 {
                    p[a] = f32::from_bits(p[a].to_bits().saturating_sub(1));
                }
            }
            pts.push(p);
        }
        let d = dir.path().join("leaves");
        std::fs::create_dir_all(&d).unwrap();
        let params = RenderParams::new(8, 8, vec![[0.0; 4]; 2], (0.0, 1.0));
        let cam = Camera::looking_at([-10.0; 3], [0.0; 3]);
        let rays = RayGen::new(&cam, 8, 8, [0.0; 3], [1.0; 3]);
        let fc = FrameConst::new(&params, &vol.dg, &rays, false, true, true);
        write(&d, "frame.bin", bytemuck::bytes_of(&fc));
        let mut padded = pt.clone();
        padded.resize(pt.len() + 8, Entry::Empty.encode().unwrap());
        write(&d, "pt.bin", bytemuck::cast_slice(&padded));
        write(&d, "points.bin", bytemuck::cast_slice(&pts));
        std::fs::write(
            d.join("params.txt"),
            format!("leaves 0 0 0 {} 0\n", pts.len()),
        )
        .unwrap();
        run(exe, &d);
        let out: Vec<u32> = std::fs::read(d.join("leaves.bin"))
            .unwrap()
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let mut levels = std::collections::BTreeSet::new();
        for (i, p) in pts.iter().enumerate() {
            let l = crate::pagetable::find_leaf(&pt, &vol.dg, *p);
            let o = &out[8 * i..8 * i + 8];
            assert_eq!(
                [o[0], o[1], o[2], o[3], o[4], o[5]],
                [l.entry, l.index, l.level, l.coord[0], l.coord[1], l.coord[2]],
                "point {p:?}"
            );
            levels.insert(l.level);
        }
        assert!(levels.len() > 1, "a mixed-level cut: {levels:?}");
    }
}
