//! Entry points for the GPU machine inside the library's test binary, so that one binary
//! built here (`scripts/gpu/build.sh`) runs the self-test and the benchmarks there without
//! depending on the command line. Both are `#[ignore]`d: a plain `cargo test` never needs a
//! GPU. `scripts/gpu/run_all.sh` runs them with `--ignored --exact`.
//!
//! Environment:
//! - `VOLT_GPU_OUT`: folder for reports (`selftest.json`, `bench-$VOLT_BENCH_TAG.json`,
//!   images of failed parity checks); default `target/gpu-out`.
//! - `VOLT_GPU_WORK`: scratch folder for generated volumes; default the system temp dir.
//! - `VOLT_BENCH_VOLT`: a `.volt` file to benchmark instead of the generated one.
//! - `VOLT_BENCH_DIMS` (`512,512,512`), `VOLT_BENCH_BRICK` (64), `VOLT_BENCH_CACHE_MIB`
//!   (256, the out-of-core frame loop's cache), `VOLT_BENCH_FRAMES` (48),
//!   `VOLT_BENCH_SIZE` (`1280,720`), `VOLT_BENCH_REPEATS` (15).

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::super::bench::{self, BenchOptions};
    use super::super::selftest::{selftest, SelftestOptions};
    use super::super::{available, Gpu};
    use crate::store::write_analytic_volume_refinable;
    use volt_format::DType;

    fn env_path(k: &str) -> Option<PathBuf> {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    }

    fn env_num<T: std::str::FromStr>(k: &str, default: T) -> T {
        std::env::var(k)
            .ok()
            .and_then(|v| v.trim().parse().ok())
            .unwrap_or(default)
    }

    fn env_list(k: &str, default: &[u64]) -> Vec<u64> {
        std::env::var(k)
            .ok()
            .map(|v| v.split(',').filter_map(|x| x.trim().parse().ok()).collect())
            .filter(|v: &Vec<u64>| v.len() == default.len())
            .unwrap_or_else(|| default.to_vec())
    }

    fn out_dir() -> PathBuf {
        let d = env_path("VOLT_GPU_OUT").unwrap_or_else(|| PathBuf::from("target/gpu-out"));
        std::fs::create_dir_all(&d).expect("creating the output folder");
        d
    }

    /// The full self-test; fails if any check fails (or there is no GPU).
    #[test]
    #[ignore = "needs a CUDA GPU: run by scripts/gpu/run_all.sh"]
    fn gpu_selftest() {
        let out = out_dir();
        let opts = SelftestOptions {
            out_dir: Some(out.join("selftest-images")),
            write_all: std::env::var("VOLT_SELFTEST_WRITE_ALL").is_ok_and(|v| v == "1"),
            work_dir: env_path("VOLT_GPU_WORK").map(|d| d.join("selftest")),
            ..SelftestOptions::default()
        };
        let report = selftest(&opts).unwrap_or_else(|e| panic!("self-test could not run: {e}"));
        println!("{}", report.to_text());
        std::fs::write(
            out.join("selftest.json"),
            serde_json::to_string_pretty(&report).expect("serialisable"),
        )
        .expect("writing selftest.json");
        assert!(report.passed(), "self-test failed (see above)");
    }

    /// Paging, in-core vs paged, and the frame loop; writes `bench-$VOLT_BENCH_TAG.json`.
    #[test]
    #[ignore = "needs a CUDA GPU: run by scripts/gpu/run_all.sh"]
    fn gpu_bench() {
        let info = available().unwrap_or_else(|e| panic!("no GPU: {e}"));
        println!("device: {}", info.summary());
        let out = out_dir();
        let gpu = Gpu::open(0).unwrap_or_else(|e| panic!("{e}"));
        let opts = BenchOptions {
            warmup: 3,
            repeats: env_num("VOLT_BENCH_REPEATS", 15usize),
        };
        let brick: u32 = env_num("VOLT_BENCH_BRICK", 64u32);
        let volt = match env_path("VOLT_BENCH_VOLT") {
            Some(p) => p,
            None => {
                let d = env_list("VOLT_BENCH_DIMS", &[512, 512, 512]);
                let work = env_path("VOLT_GPU_WORK").unwrap_or_else(std::env::temp_dir);
                std::fs::create_dir_all(&work).expect("work folder");
                let p = work.join(format!("bench-{}x{}x{}-b{brick}-r.volt", d[0], d[1], d[2]));
                if !p.exists() {
                    let t = std::time::Instant::now();
                    let (dx, dy, dz) = (d[0] as f64, d[1] as f64, d[2] as f64);
                    // Smooth structure with a NaN island, evaluated at voxel centres of each
                    // level (level voxel indices scaled back to level 0).
                    let geo = volt_format::Geometry::new([d[0], d[1], d[2]], brick, 2).unwrap();
                    let scales: Vec<[u32; 3]> = geo.levels.iter().map(|l| l.scale_log2).collect();
                    // Refinable: coarse bricks declare an error, so that the frame benchmark's
                    // cut follows the camera (with zero errors it would stay at the root).
                    write_analytic_volume_refinable(
                        &p,
                        [d[0], d[1], d[2]],
                        brick,
                        DType::F32,
                        |l, i| {
                            let s = scales[l];
                            let q = [0, 1, 2].map(|a| (i[a] as f64 + 0.5) * (1u64 << s[a]) as f64);
                            let r2 = (q[0] - 0.5 * dx).powi(2) + (q[1] - 0.45 * dy).powi(2);
                            if r2 < (0.15 * dx).powi(2) && q[2] < 0.3 * dz {
                                return f64::NAN;
                            }
                            0.5 + 0.3 * (q[0] / 23.0).sin() * (q[1] / 17.0).cos()
                                + 0.2 * (q[2] / dz - 0.5)
                        },
                    )
                    .expect("writing the benchmark volume");
                    println!(
                        "generated {} in {:.1} s",
                        p.display(),
                        t.elapsed().as_secs_f64()
                    );
                }
                p
            }
        };
        let size = env_list("VOLT_BENCH_SIZE", &[1280, 720]);
        let (w, h) = (size[0] as u32, size[1] as u32);

        let paging = bench::bench_paging(&gpu, brick, 1024, Some(&volt), &opts)
            .unwrap_or_else(|e| panic!("paging benchmark: {e}"));
        println!(
            "paging ({} bricks of {}³, {} MiB/pass, ring {}×{}): pager kernel {:.2} GB/s | CPU fill + page {:.2} GB/s | pinned cuMemcpy H2D {:.2} GB/s | D2D {:.1} GB/s (r+w)",
            paging.bricks,
            paging.brick,
            paging.bytes >> 20,
            paging.ring.0,
            paging.ring.1,
            paging.pager_gbps.median,
            paging.end_to_end_gbps.median,
            paging.memcpy_gbps.median,
            paging.d2d_gbps.median
        );
        if let Some(d) = &paging.decode {
            println!(
                "paging from {} ({} bricks): {:.2} GB/s stored, {:.2} GB/s voxels",
                volt.display(),
                d.bricks,
                d.stored_gbps.median,
                d.voxel_gbps.median
            );
            match (&d.direct, &d.direct_error) {
                (Some(x), _) => println!(
                    "paging from the registered mapping of {} ({} of {} bricks by DMA from it, in {} copies): {:.2} GB/s voxels = {:.1} % of pinned cuMemcpy; registering {} MiB took {:.3} s",
                    volt.display(),
                    x.direct_bricks,
                    d.bricks,
                    x.direct_copies,
                    x.voxel_gbps.median,
                    100.0 * x.voxel_gbps.median / paging.memcpy_gbps.median,
                    x.registered_bytes >> 20,
                    x.register_s
                ),
                (None, Some(e)) => println!("paging from a registered mapping: not possible here: {e}"),
                (None, None) => {}
            }
        }

        let step = 0.5;
        let incore = bench::bench_incore_vs_paged(&gpu, &volt, w, h, step, &opts)
            .unwrap_or_else(|e| panic!("in-core benchmark: {e}"));
        for r in &incore {
            println!(
                "{}×{} step {} ET {}: paged {:.3} ms ({:.2} Gsamples/s) vs in-core {:.3} ms ({:.2} Gsamples/s): ×{:.2}; images differ by PSNR {} dB, max {:.4}",
                r.image.0,
                r.image.1,
                r.step,
                if r.early_termination { "on" } else { "off" },
                r.paged_ms.median,
                r.paged_gsamples_per_s,
                r.incore_ms.median,
                r.incore_gsamples_per_s,
                r.slowdown,
                r.psnr_db.map_or("∞".into(), |p| format!("{p:.1}")),
                r.max_abs
            );
            let ks: Vec<String> = r
                .kernels
                .iter()
                .map(|(n, t)| format!("{n} {:.3} ms", t.median))
                .collect();
            println!(
                "  render kernel per variant: {}; segments: {} rays left to the fallback; missing-voxel check {} in {} of {} bricks (without it {:.3} ms)",
                ks.join(", "),
                r.segment_fallback_rays,
                if r.missing_check { "on" } else { "off" },
                r.checked_bricks.0,
                r.checked_bricks.1,
                r.paged_no_check_ms.median
            );
            println!(
                "  lookups from the root every time (no resume): default {:.3} ms, split-r96 {:.3} ms",
                r.paged_no_resume_ms.median, r.split_no_resume_ms.median
            );
            let bs: Vec<String> = r
                .blocks
                .iter()
                .map(|b| {
                    format!(
                        "{} default {:.3} / nested {:.3} / split-r96 {:.3} / in-core {:.3} ms",
                        b.block,
                        b.default_ms.median,
                        b.nested_ms.median,
                        b.split_ms.median,
                        b.incore_ms.median
                    )
                })
                .collect();
            println!("  per block shape: {}", bs.join("; "));
            assert!(
                r.kernels_differing.is_empty(),
                "render kernel variants {:?} give another image than the default",
                r.kernels_differing
            );
        }

        let cache_mib: usize = env_num("VOLT_BENCH_CACHE_MIB", 256usize);
        let frames: usize = env_num("VOLT_BENCH_FRAMES", 48usize);
        let fb = bench::bench_frames(&gpu, &volt, cache_mib, 512, frames, w, h)
            .unwrap_or_else(|e| panic!("frame benchmark: {e}"));
        println!(
            "frames ({} frames, cache {} blocks, ≤{} uploads/frame): median cut {:.2} ms | table {:.2} ms | paging {:.2} ms | render {:.2} ms | frame {:.2} ms; {:.2} Gsamples/s",
            fb.frames.len(),
            fb.cache_blocks,
            fb.uploads_per_frame,
            fb.cut_ms.median,
            fb.table_ms.median,
            fb.paging_ms.median,
            fb.render_ms.median,
            fb.total_ms.median,
            fb.gsamples_per_s
        );
        let all = serde_json::json!({
            "device": info.summary(),
            "volume": volt.display().to_string(),
            "options": opts,
            "paging": paging,
            "incore_vs_paged": incore,
            "frames": fb,
        });
        let tag = std::env::var("VOLT_BENCH_TAG").unwrap_or_else(|_| "run".into());
        std::fs::write(
            out.join(format!("bench-{tag}.json")),
            serde_json::to_string_pretty(&all).expect("serialisable"),
        )
        .expect("writing the benchmark report");
    }

    /// The session on the CUDA backend, frames paged ahead (`frame_then`, the pager's uploads
    /// beside the render) against frames one after the other: byte-identical, with a roomy
    /// and a tight cache (where loads must reuse blocks the render in flight samples, so the
    /// uploads wait for it), and with the prefetcher (`Pager::upload_ready`). And with the
    /// device memory taken but for a little, so that the segments kernel's leaf buffer is
    /// halved until it fits: the same frames, and the first frame's stats say so once.
    #[test]
    #[ignore = "needs a CUDA GPU: run by scripts/gpu/run_all.sh"]
    fn gpu_overlap_frames_identical() {
        use super::super::CudaBackend;
        use crate::backend::RenderParams;
        use crate::scene::Scene;
        use crate::session::{Session, SessionOptions, Volume};
        use cudarc::driver::sys;
        let work = env_path("VOLT_GPU_WORK")
            .unwrap_or_else(std::env::temp_dir)
            .join("overlap");
        std::fs::create_dir_all(&work).unwrap();
        let path = work.join("waves.volt");
        write_analytic_volume_refinable(&path, [192, 128, 128], 32, DType::U8, |_, i| {
            let [x, y, z] = i.map(|v| v as f64);
            (127.5 + 127.0 * (0.11 * x).sin() * (0.09 * y + 0.3).cos() * (0.07 * z).sin()).round()
        })
        .unwrap();
        let scene = r#"{
          "image": { "width": 320, "height": 240, "background": [0, 0, 0, 1] },
          "camera": { "interpolation": "linear", "keyframes": [
            { "position": [96, 64, -180], "look_at": [0, 64, 64], "up": [0, 1, 0], "fov_y_deg": 14, "frames": 12 },
            { "position": [96, 64, -180], "look_at": [192, 64, 64], "up": [0, 1, 0], "fov_y_deg": 14, "frames": 1 } ] },
          "transfer_function": { "colormap": "viridis", "range": [0, 255], "opacity": [[0, 0], [80, 0], [255, 0.2]] },
          "quality": { "step": 0.5, "early_termination": 0.99, "pixel_error": 0.5 },
          "shading": { "enabled": true }
        }"#;
        // `squeeze`: after the cache is allocated, take all the free device memory but 24 MiB
        // (the leaf buffer wants 320·240 rays × 17 leaves × 32 bytes = 40 MiB; the rest of the
        // first frame's buffers are a few MiB).
        let run_with = |cache_mib: u64,
                        ahead: bool,
                        prefetch: usize,
                        squeeze: bool|
         -> Vec<Vec<u32>> {
            let vol = Volume::open(&path).unwrap();
            let meta = &vol.index.meta;
            let sc = Scene::from_json_str(scene, ".").unwrap();
            let bbox = sc.volume.world_bbox(meta.dims, meta.spacing, meta.origin);
            let resolved = sc.resolve((0.0, 255.0), bbox).unwrap();
            let params = crate::session::render_params(&resolved, meta.spacing, false);
            let _: &RenderParams = &params;
            let opts = SessionOptions {
                cache_bytes: cache_mib << 20,
                uploads: None,
                capped_ops: 64,
                reference: false,
            };
            let gpu = Gpu::open(0).unwrap_or_else(|e| panic!("{e}"));
            let ctx = gpu.ctx.clone();
            let max = gpu.info().max_block_grid(vol.index.geometry.brick);
            let mut s = Session::new(
                vol,
                resolved,
                params,
                &opts,
                |v, g| CudaBackend::new(gpu, v, g),
                max,
            )
            .unwrap_or_else(|e| panic!("{e}"));
            let n = s.scene.camera.frames();
            s.set_prefetch(prefetch, (0..n).collect()).unwrap();
            // Leave about 24 MiB that can really be allocated. The free figure the driver
            // reports is no guide: allocations come from the device's stream-ordered pool,
            // which keeps what was freed until a synchronisation returns it, and near the end
            // the driver refuses requests far below the figure (run 59 on an H200: 33 MiB
            // refused with 57 MiB free; run 61: 0.6 MiB refused with 33 MiB free). So take
            // everything the driver grants, in halving pieces down to 1 MiB, then give back
            // the last pieces until 24 MiB are free again; they return to the pool the
            // renderer allocates from.
            let mut hog = Vec::new();
            let mut left = 0;
            if squeeze {
                ctx.synchronize().unwrap();
                let (free, _) = ctx.mem_get_info().unwrap();
                // (the largest power of two not above the free figure)
                let mut want = (free / 2 + 1).next_power_of_two();
                while want >= 1 << 20 {
                    match ctx.default_stream().alloc_zeros::<u8>(want) {
                        Ok(b) => hog.push((want, b)),
                        Err(e) if e.0 == sys::CUresult::CUDA_ERROR_OUT_OF_MEMORY => want /= 2,
                        Err(e) => panic!("taking {want} of {free} free bytes: {e}"),
                    }
                }
                while left < 24 << 20 {
                    let Some((n, b)) = hog.pop() else {
                        break;
                    };
                    drop(b);
                    left += n;
                }
                assert!(
                    left >= 24 << 20,
                    "the driver granted only {left} bytes in all: no room for the squeeze"
                );
                ctx.synchronize().unwrap();
                // (given back in powers of two: take the excess over 24 MiB again)
                let mut want = 16 << 20;
                while want >= 1 << 20 {
                    if left >= (24 << 20) + want {
                        if let Ok(b) = ctx.default_stream().alloc_zeros::<u8>(want) {
                            hog.push((want, b));
                            left -= want;
                            continue;
                        }
                    }
                    want /= 2;
                }
            }
            let mut out = Vec::new();
            let mut paged_ahead = 0;
            let mut warned = Vec::new();
            for f in 0..n {
                let next = (ahead && f + 1 < n).then_some(f + 1);
                let (img, st) = s
                    .frame_then(f, next)
                    .unwrap_or_else(|e| panic!("frame {f}: {e}"));
                paged_ahead += st.paged_ahead as usize;
                if !st.warnings.is_empty() {
                    warned.push((f, st.warnings.clone()));
                }
                // every CUDA frame reports its kernel's device time, within the host's
                let t = st
                    .device_times
                    .unwrap_or_else(|| panic!("frame {f}: no device times"));
                assert!(
                    t.kernel_ms > 0.0 && t.wait_ms >= 0.0 && t.kernel_ms <= st.render_ms + 0.5,
                    "frame {f}: {t:?} against render_ms {}",
                    st.render_ms
                );
                out.push(img.rgba.iter().map(|v| v.to_bits()).collect());
            }
            assert_eq!(paged_ahead, if ahead { n - 1 } else { 0 });
            if squeeze {
                assert!(
                        warned.len() == 1 && warned[0].0 == 0 && warned[0].1.len() == 1,
                        "one warning, on frame 0, for the shrunk leaf buffer ({} MiB left free): {warned:?}",
                        left >> 20
                    );
                println!("overlap: squeezed: {}", warned[0].1[0]);
            } else {
                assert!(warned.is_empty(), "warnings with room to spare: {warned:?}");
            }
            drop(hog);
            out
        };
        let run = |cache_mib, ahead, prefetch| run_with(cache_mib, ahead, prefetch, false);
        for cache_mib in [64, 3] {
            let plain = run(cache_mib, false, 0);
            for prefetch in [0, 2] {
                let over = run(cache_mib, true, prefetch);
                for (f, (a, b)) in plain.iter().zip(&over).enumerate() {
                    assert!(a == b, "cache {cache_mib} MiB, prefetch {prefetch}: frame {f} differs with overlap");
                }
            }
            println!("overlap: cache {cache_mib} MiB: {} frames identical with and without paging ahead (prefetch 0 and 2)", plain.len());
            if cache_mib == 64 {
                let squeezed = run_with(cache_mib, true, 0, true);
                for (f, (a, b)) in plain.iter().zip(&squeezed).enumerate() {
                    assert!(a == b, "frame {f} differs with the leaf buffer shrunk");
                }
                println!(
                    "overlap: {} frames identical with the leaf buffer shrunk",
                    plain.len()
                );
            }
        }
    }

    /// The pager's DMA straight from a registered file mapping (raw bricks of f32, u8, u16,
    /// i16 and u32 files; integers converted by `volt_pager_typed`) leaves the same bits in the
    /// cache as decoding into staging, and both the CPU decoder's: for bricks adjacent in the
    /// file and not, in chunks that mix them with bricks that go through staging (constant
    /// ones). And the session's backend registers such a file by default.
    #[test]
    #[ignore = "needs a CUDA GPU: run by scripts/gpu/run_all.sh"]
    fn gpu_direct_paging_equals_staging() {
        use super::super::{decode_brick_f32, raw_payload, BrickCache, CudaBackend, Pager};
        use volt_format::{MappedFile, VoltIndex};
        let work = env_path("VOLT_GPU_WORK")
            .unwrap_or_else(std::env::temp_dir)
            .join("direct");
        std::fs::create_dir_all(&work).unwrap();
        for dt in [DType::F32, DType::U8, DType::U16, DType::I16, DType::U32] {
            let path = work.join(format!("direct-{dt}.volt"));
            write_analytic_volume_refinable(&path, [150, 100, 90], 32, dt, |l, i| {
                let [x, y, z] = i.map(|v| v as f64);
                // integer patterns over each type's range; u32 past 2^24, where the conversion
                // to f32 rounds
                let h = ((i[0] * 7 + i[1] * 3 + i[2] * 5 + l as u64 * 11) % 251) as f64;
                if x >= 96.0 {
                    2.0 // constant bricks: no payload, filled on the CPU
                } else {
                    match dt {
                        DType::U8 => h,
                        DType::U16 => h * 261.0,
                        DType::I16 => h * 250.0 - 31000.0,
                        DType::U32 => h * 17_000_017.0 + 3.0,
                        _ if (i[0] * 7 + i[1] * 3 + i[2]) % 97 == 0 => f64::NAN,
                        _ => (0.1 * x).sin() + 0.01 * y + 1e-3 * z + l as f64,
                    }
                }
            })
            .unwrap();
            let map = MappedFile::open(&path).unwrap();
            let bytes = map.bytes();
            let index = VoltIndex::parse(bytes).unwrap();
            let gpu = Gpu::open(0).unwrap_or_else(|e| panic!("{e}"));
            let nodes = index.bricks.len() as u32;
            // Every node; every other run of 4 reversed, so that some bricks adjacent in the file
            // follow each other and some do not.
            let mut order: Vec<u32> = (0..nodes).collect();
            for (k, c) in order.chunks_mut(4).enumerate() {
                if k % 2 == 1 {
                    c.reverse();
                }
            }
            let loads: Vec<(u32, u32)> = order
                .iter()
                .enumerate()
                .map(|(b, &n)| (b as u32, n))
                .collect();
            let raw = loads
                .iter()
                .filter(|l| raw_payload(&index, bytes, l.1).is_some())
                .count() as u64;
            assert!(
                raw > 0 && raw < nodes as u64,
                "the volume must mix raw and other bricks: {raw} of {nodes}"
            );
            // one block per node (grid_within rounds down to what a budget holds)
            let grid = crate::pagetable::BlockPool::grid_for(nodes, gpu.info().max_block_grid(32))
                .expect("a grid of one block per node");
            let upload = |direct: bool| -> Vec<Vec<u32>> {
                let mut cache = BrickCache::new(&gpu, 32, grid).unwrap();
                // 8 bricks a buffer: several chunks, each mixing both kinds; buffers for both
                // uploads below, so that no chunk waits for one and the second upload is
                // queued while the first still runs
                let mut pager =
                    Pager::new(&gpu, 32, 8, 2 * nodes.div_ceil(8) as usize + 1).unwrap();
                if direct {
                    // SAFETY: `map` outlives `pager` (dropped at the end of this closure).
                    unsafe { pager.register_source(&gpu, bytes) }.unwrap_or_else(|e| panic!("{e}"));
                }
                // Garbage into every block first, deferred and concurrent (nothing orders it
                // against the device's stream), in the reverse of the order in which the
                // upload below writes them (the pager's file order): its last chunks, on both
                // pager streams, hit the blocks of that upload's first chunks, on both too,
                // which must still land after them.
                let mut by_file = loads.clone();
                by_file.sort_by_key(|&(_, n)| index.bricks[n as usize].offset);
                let all: Vec<u32> = by_file.iter().rev().map(|l| l.0).collect();
                pager.overlap(super::super::Overlap {
                    concurrent: true,
                    deferred: true,
                });
                pager
                    .upload_with(&gpu, &mut cache, &all, |i, out| {
                        out.fill(-1.0 - i as f32);
                        Ok(())
                    })
                    .unwrap();
                pager.overlap(super::super::Overlap::default());
                let st = pager
                    .upload(&gpu, &mut cache, &index, bytes, &loads)
                    .unwrap();
                assert_eq!(st.direct_bricks, if direct { raw } else { 0 });
                // The pager puts bricks in file order, so payloads adjacent in the file (a
                // single-threaded writer stores them in node order) share copies.
                if direct {
                    assert!(
                        st.direct_copies > 0 && st.direct_copies < st.direct_bricks,
                        "{} copies for {} direct bricks",
                        st.direct_copies,
                        st.direct_bricks
                    );
                    println!(
                        "direct, {dt}: {} bricks in {} copies",
                        st.direct_bricks, st.direct_copies
                    );
                }
                assert_eq!(st.bricks, nodes as u64);
                (0..nodes)
                    .map(|b| {
                        let v = cache.read_block(&gpu, b).unwrap();
                        v.iter().map(|x| x.to_bits()).collect()
                    })
                    .collect()
            };
            let staged = upload(false);
            let direct = upload(true);
            let mut scratch = Vec::new();
            let mut want = vec![0f32; 32 * 32 * 32];
            for (b, &(_, node)) in loads.iter().enumerate() {
                decode_brick_f32(&index, bytes, node, &mut scratch, &mut want).unwrap();
                let want: Vec<u32> = want.iter().map(|x| x.to_bits()).collect();
                assert!(
                    staged[b] == want,
                    "{dt}: block {b} (node {node}): staging differs from the decoder"
                );
                assert!(
                    direct[b] == want,
                    "{dt}: block {b} (node {node}): direct DMA differs from the decoder"
                );
            }
            let vol = crate::session::Volume::open(&path).unwrap();
            let mut backend = CudaBackend::new(gpu, &vol, grid).unwrap_or_else(|e| panic!("{e}"));
            let policy = std::env::var("VOLT_PAGER_DIRECT").unwrap_or_default();
            assert_eq!(
                backend.pages_direct(),
                policy != "off",
                "{dt}, VOLT_PAGER_DIRECT={policy:?}: a small raw file is registered unless off"
            );
            // ... and says so in its paging report (the frame stats' `uploads_direct`).
            use crate::session::Backend;
            let report = backend.page(&vol, &[], &loads).unwrap();
            assert_eq!(report.bricks, nodes as u64);
            assert_eq!(report.direct, if backend.pages_direct() { raw } else { 0 });
            println!(
            "direct paging, {dt}: {raw} of {nodes} bricks by DMA from the registered mapping, the rest through staging; every block equals the decoder's, bit for bit; the session's backend registers the file ({})",
            if policy.is_empty() { "auto" } else { &policy }
        );
        }
    }
}
