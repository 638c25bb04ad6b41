//! Run-time compilation of the kernels in `kernels/` with NVRTC, for the device's own
//! architecture, cached on disk by (source hash, architecture, NVRTC version, options).
//!
//! The kernel sources are embedded in the binary (`include_str!`), so a release binary needs
//! no source tree; the one shared header is registered with NVRTC under its file name, so the
//! `.cu` files `#include "volt_shared.h"` as they would under nvcc. Nothing here needs a GPU:
//! the kernel-compile test compiles everything for sm_90 on a machine without one.

use std::ffi::{c_char, c_int, CString};
use std::path::{Path, PathBuf};

use cudarc::nvrtc::{result as nvrtc_result, sys as nvrtc_sys};

use super::CudaError;

/// One kernel source file of `kernels/`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelSource {
    /// File name under `kernels/` (what compile errors name).
    pub file: &'static str,
    /// Its text.
    pub source: &'static str,
    /// The `extern "C"` kernels it defines, loaded by name after compilation.
    pub kernels: &'static [&'static str],
}

/// The headers of `kernels/`, (file name, text), registered with NVRTC under their names.
pub const HEADERS: [(&str, &str); 2] = [
    (
        "volt_shared.h",
        include_str!("../../../../../kernels/volt_shared.h"),
    ),
    (
        "volt_march.h",
        include_str!("../../../../../kernels/volt_march.h"),
    ),
];

/// The paged ray caster (and the traversal probe used by the self-test).
pub const RENDER: KernelSource = KernelSource {
    file: "render.cu",
    source: include_str!("../../../../../kernels/render.cu"),
    kernels: &[
        "volt_render",
        "volt_render_ahead_run",
        "volt_render_ahead4_run",
        "volt_render_split",
        "volt_render_split_r96",
        "volt_render_split_r80",
        "volt_seg_walk",
        "volt_seg_walk_r72",
        "volt_seg_walk_r64",
        "volt_seg_march",
        "volt_seg_march_r80",
        "volt_seg_march_r80_pf",
        "volt_seg_march_r80_flat",
        "volt_seg_march_r80_flat_pf",
        "volt_seg_march_r80_late",
        "volt_seg_march_r80_last",
        "volt_seg_march_r80_last_pf",
        "volt_seg_fallback",
        "volt_find_leaves",
        "volt_probe_texture",
    ],
};

/// The paging kernels: staging buffer (f32, or raw integer bricks) → cache blocks through a
/// surface.
pub const PAGER: KernelSource = KernelSource {
    file: "pager.cu",
    source: include_str!("../../../../../kernels/pager.cu"),
    kernels: &["volt_pager", "volt_pager_typed"],
};

/// The in-core ray marcher (one texture over the whole level-0 volume), for benchmarks.
pub const INCORE: KernelSource = KernelSource {
    file: "incore.cu",
    source: include_str!("../../../../../kernels/incore.cu"),
    kernels: &["volt_incore"],
};

/// Every kernel source, in the order the backend loads them.
pub const ALL: [KernelSource; 3] = [RENDER, PAGER, INCORE];

/// Options every compilation gets besides the architecture.
///
/// `--fmad=false`: Rust never contracts `a * b + c` into a fused multiply-add, so the kernels
/// must not either, or the GPU's ray parameters, sample positions and compositing would round
/// differently from the CPU reference. Precise division and square root are NVRTC's defaults
/// and are spelled out for the same reason.
pub const OPTIONS: &[&str] = &[
    "--std=c++17",
    "--fmad=false",
    "--prec-div=true",
    "--prec-sqrt=true",
    "--ftz=false",
    "-default-device",
];

/// Whether the NVRTC library can be loaded (`libnvrtc.so.13` or one of cudarc's other names on
/// the loader path). Calling any NVRTC function without this check panics when it is missing.
pub fn nvrtc_present() -> bool {
    // SAFETY: only tries to dlopen the library under its candidate names; no symbol is called.
    unsafe { nvrtc_sys::is_culib_present() }
}

/// NVRTC's version (major, minor).
pub fn nvrtc_version() -> Result<(i32, i32), CudaError> {
    if !nvrtc_present() {
        return Err(CudaError::NoNvrtc);
    }
    let (mut major, mut minor): (c_int, c_int) = (0, 0);
    // SAFETY: the library is present (checked above); both pointers are to live locals.
    unsafe { nvrtc_sys::nvrtcVersion(&mut major, &mut minor) }
        .result()
        .map_err(|e| CudaError::Nvrtc {
            what: "nvrtcVersion".into(),
            message: format!("{e:?}"),
        })?;
    Ok((major, minor))
}

/// Architectures NVRTC can compile for, as `sm_XY` numbers (e.g. 90).
pub fn supported_archs() -> Result<Vec<i32>, CudaError> {
    if !nvrtc_present() {
        return Err(CudaError::NoNvrtc);
    }
    let mut n: c_int = 0;
    let err = |e: nvrtc_result::NvrtcError| CudaError::Nvrtc {
        what: "nvrtcGetSupportedArchs".into(),
        message: format!("{e:?}"),
    };
    // SAFETY: library present; `n` is a live local.
    unsafe { nvrtc_sys::nvrtcGetNumSupportedArchs(&mut n) }
        .result()
        .map_err(err)?;
    let mut archs = vec![0 as c_int; n.max(0) as usize];
    // SAFETY: `archs` has room for the `n` entries NVRTC said it would write.
    unsafe { nvrtc_sys::nvrtcGetSupportedArchs(archs.as_mut_ptr()) }
        .result()
        .map_err(err)?;
    Ok(archs)
}

/// A compiled kernel file: a CUBIN for one architecture, plus the compiler's log (warnings).
#[derive(Clone, Debug)]
pub struct Compiled {
    /// The CUBIN image.
    pub cubin: Vec<u8>,
    /// NVRTC's log (usually empty; warnings otherwise).
    pub log: String,
    /// Whether it came from the on-disk cache.
    pub from_cache: bool,
}

/// Owns an `nvrtcProgram` so that every exit path destroys it.
struct Program(nvrtc_sys::nvrtcProgram);

impl Drop for Program {
    fn drop(&mut self) {
        if !self.0.is_null() {
            // SAFETY: created by nvrtcCreateProgram and destroyed only here.
            let _ = unsafe { nvrtc_result::destroy_program(self.0) };
        }
    }
}

impl Program {
    fn log(&self) -> String {
        // SAFETY: `self.0` is a live program; get_program_log sizes its buffer from NVRTC.
        match unsafe { nvrtc_result::get_program_log(self.0) } {
            Ok(raw) => {
                let bytes: Vec<u8> = raw
                    .iter()
                    .take_while(|&&c| c != 0)
                    .map(|&c| c as u8)
                    .collect();
                String::from_utf8_lossy(&bytes).trim_end().to_string()
            }
            Err(e) => format!("(no log: {e:?})"),
        }
    }
}

/// Compiles `src` to a CUBIN for `sm_{arch}` (e.g. 90), without the disk cache.
///
/// A compile error names the kernel file and carries NVRTC's full log.
pub fn compile(src: &KernelSource, arch: u32) -> Result<Compiled, CudaError> {
    compile_with(src, arch, profiling_options())
}

/// `-lineinfo` when `VOLT_NVRTC_LINEINFO=1`: source lines for Nsight Compute's per-line
/// counters (scripts/gpu/ncu_source.sh). It adds debug sections only, not other code, and such
/// builds bypass the disk cache so that a cached CUBIN without them is not used.
fn profiling_options() -> &'static [&'static str] {
    if std::env::var("VOLT_NVRTC_LINEINFO").is_ok_and(|v| v == "1") {
        &["-lineinfo"]
    } else {
        &[]
    }
}

/// As [`compile`], with extra NVRTC options (e.g. `--ptxas-options=--verbose`, whose register
/// and spill report lands in [`Compiled::log`]).
pub fn compile_with(src: &KernelSource, arch: u32, extra: &[&str]) -> Result<Compiled, CudaError> {
    if !nvrtc_present() {
        return Err(CudaError::NoNvrtc);
    }
    let to_c = |s: &str, what: &str| {
        CString::new(s).map_err(|_| CudaError::Nvrtc {
            what: what.into(),
            message: "contains a NUL byte".into(),
        })
    };
    let source = to_c(src.source, src.file)?;
    let name = to_c(src.file, "file name")?;
    let header_src = HEADERS
        .iter()
        .map(|(n, t)| to_c(t, n))
        .collect::<Result<Vec<_>, _>>()?;
    let header_name = HEADERS
        .iter()
        .map(|(n, _)| to_c(n, "header name"))
        .collect::<Result<Vec<_>, _>>()?;
    let headers: Vec<*const c_char> = header_src.iter().map(|c| c.as_ptr()).collect();
    let include_names: Vec<*const c_char> = header_name.iter().map(|c| c.as_ptr()).collect();
    let mut prog: nvrtc_sys::nvrtcProgram = std::ptr::null_mut();
    // SAFETY: every pointer is to a NUL-terminated CString that outlives the program (NVRTC
    // copies the sources at creation); both arrays hold exactly `numHeaders` entries.
    unsafe {
        nvrtc_sys::nvrtcCreateProgram(
            &mut prog,
            source.as_ptr(),
            name.as_ptr(),
            headers.len() as c_int,
            headers.as_ptr(),
            include_names.as_ptr(),
        )
    }
    .result()
    .map_err(|e| CudaError::Nvrtc {
        what: format!("nvrtcCreateProgram({})", src.file),
        message: format!("{e:?}"),
    })?;
    let prog = Program(prog);
    let mut opts: Vec<String> = OPTIONS.iter().map(|s| s.to_string()).collect();
    opts.push(format!("--gpu-architecture=sm_{arch}"));
    opts.extend(extra.iter().map(|s| s.to_string()));
    // SAFETY: `prog.0` is the live program created above.
    let compiled = unsafe { nvrtc_result::compile_program(prog.0, &opts) };
    let log = prog.log();
    if let Err(e) = compiled {
        return Err(CudaError::Compile {
            file: src.file.to_string(),
            arch: format!("sm_{arch}"),
            log: if log.is_empty() {
                format!("{e:?} (empty log)")
            } else {
                log
            },
        });
    }
    let mut size = 0usize;
    // SAFETY: the program compiled; `size` is a live local.
    unsafe { nvrtc_sys::nvrtcGetCUBINSize(prog.0, &mut size) }
        .result()
        .map_err(|e| CudaError::Nvrtc {
            what: format!("nvrtcGetCUBINSize({})", src.file),
            message: format!("{e:?}"),
        })?;
    let mut cubin = vec![0u8; size];
    // SAFETY: `cubin` has exactly the size NVRTC reported.
    unsafe { nvrtc_sys::nvrtcGetCUBIN(prog.0, cubin.as_mut_ptr() as *mut c_char) }
        .result()
        .map_err(|e| CudaError::Nvrtc {
            what: format!("nvrtcGetCUBIN({})", src.file),
            message: format!("{e:?}"),
        })?;
    if cubin.is_empty() {
        return Err(CudaError::Nvrtc {
            what: format!("nvrtcGetCUBIN({})", src.file),
            message: "empty CUBIN (was a virtual compute_XY architecture given?)".into(),
        });
    }
    Ok(Compiled {
        cubin,
        log,
        from_cache: false,
    })
}

/// FNV-1a, 64 bits: stable across Rust releases (unlike `DefaultHasher`), which a key written
/// to disk needs. Collisions only cost a wrong cache hit between two source versions, which
/// the length-prefixed fields and the 64 bits make negligible for a handful of files.
fn fnv1a(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for p in parts {
        for &b in (p.len() as u64).to_le_bytes().iter().chain(p.iter()) {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

/// Cache key of one compilation: the sources, the options, the architecture and NVRTC's version.
pub fn cache_key(src: &KernelSource, arch: u32, nvrtc: (i32, i32)) -> String {
    let opts = OPTIONS.join(" ");
    let ver = format!("{}.{}", nvrtc.0, nvrtc.1);
    let h = fnv1a(&[
        src.source.as_bytes(),
        HEADERS[0].1.as_bytes(),
        HEADERS[1].1.as_bytes(),
        opts.as_bytes(),
        ver.as_bytes(),
        &arch.to_le_bytes(),
    ]);
    let stem = src.file.trim_end_matches(".cu");
    format!(
        "{stem}-sm_{arch}-nvrtc{}.{}-{h:016x}.cubin",
        nvrtc.0, nvrtc.1
    )
}

/// Where compiled kernels are cached: `$VOLT_KERNEL_CACHE`, else `$XDG_CACHE_HOME/volt`, else
/// `~/.cache/volt`; `None` when none of these can be determined.
pub fn cache_dir() -> Option<PathBuf> {
    let env = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    if let Some(d) = env("VOLT_KERNEL_CACHE") {
        return Some(d);
    }
    if let Some(d) = env("XDG_CACHE_HOME") {
        return Some(d.join("volt"));
    }
    env("HOME").map(|h| h.join(".cache").join("volt"))
}

/// Compiles `src` for `sm_{arch}`, or reads the CUBIN cached under `dir` by [`cache_key`].
///
/// A cache that cannot be read or written is not an error: the kernel is then compiled (and
/// the failure to store it is ignored), because a read-only home must not stop rendering.
/// Writes are atomic (temporary file, then rename), so concurrent array-job tasks sharing a
/// home directory never see half a file.
pub fn compile_cached(
    src: &KernelSource,
    arch: u32,
    dir: Option<&Path>,
) -> Result<Compiled, CudaError> {
    let ver = nvrtc_version()?;
    let dir = dir.filter(|_| profiling_options().is_empty());
    let path = dir.map(|d| d.join(cache_key(src, arch, ver)));
    if let Some(p) = &path {
        if let Ok(cubin) = std::fs::read(p) {
            // A CUBIN is an ELF file; anything else is a truncated or foreign file.
            if cubin.starts_with(b"\x7fELF") {
                return Ok(Compiled {
                    cubin,
                    log: String::new(),
                    from_cache: true,
                });
            }
        }
    }
    let compiled = compile(src, arch)?;
    if let (Some(p), Some(d)) = (&path, dir) {
        let _ = store_atomically(d, p, &compiled.cubin);
    }
    Ok(compiled)
}

fn store_atomically(dir: &Path, path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What the device machines run (H100, H200): compute capability 9.0.
    const SM_90: u32 = 90;

    fn require() -> bool {
        let required = std::env::var("VOLT_REQUIRE_NVRTC").is_ok_and(|v| v == "1");
        if nvrtc_present() {
            return true;
        }
        assert!(
            !required,
            "VOLT_REQUIRE_NVRTC=1 but NVRTC (libnvrtc.so.13) cannot be loaded: source \
             scripts/ci/nvrtc.sh first (LD_LIBRARY_PATH={:?})",
            std::env::var("LD_LIBRARY_PATH").unwrap_or_default()
        );
        eprintln!("skipped: no NVRTC (source scripts/ci/nvrtc.sh to run this test)");
        false
    }

    /// Compiles every kernel for sm_90 and checks that each expected entry point is in the
    /// CUBIN. Fails (never skips) under `VOLT_REQUIRE_NVRTC=1`.
    #[test]
    fn every_kernel_compiles_for_sm_90() {
        if !require() {
            return;
        }
        let ver = nvrtc_version().unwrap();
        let archs = supported_archs().unwrap();
        assert!(
            archs.contains(&(SM_90 as i32)),
            "NVRTC {ver:?} cannot target sm_90: {archs:?}"
        );
        for src in ALL {
            // The verbose assembler report (registers, spills) is printed with --nocapture.
            let c = compile_with(&src, SM_90, &["--ptxas-options=--verbose"])
                .unwrap_or_else(|e| panic!("{e}"));
            assert!(c.cubin.starts_with(b"\x7fELF"), "{}: not a CUBIN", src.file);
            // For reading the SASS without a GPU: scripts/gpu/sass.sh runs cuobjdump on the
            // CUBINs written here.
            if let Some(dir) = std::env::var_os("VOLT_CUBIN_DIR") {
                let path = std::path::Path::new(&dir).join(format!("{}.cubin", src.file));
                std::fs::write(&path, &c.cubin)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            }
            for k in src.kernels {
                let found = c.cubin.windows(k.len()).any(|w| w == k.as_bytes());
                assert!(found, "{}: kernel {k} missing from the CUBIN", src.file);
            }
            eprintln!(
                "{}: {} bytes of sm_90 CUBIN (NVRTC {}.{}){}",
                src.file,
                c.cubin.len(),
                ver.0,
                ver.1,
                if c.log.is_empty() {
                    String::new()
                } else {
                    format!("\n{}", c.log)
                }
            );
        }
    }

    /// A broken kernel reports its file name and NVRTC's log, not just an error code.
    #[test]
    fn compile_error_names_file_and_log() {
        if !require() {
            return;
        }
        let bad = KernelSource {
            file: "broken.cu",
            source: "#include \"volt_shared.h\"\nextern \"C\" __global__ void k() { undefined_thing(); }\n",
            kernels: &["k"],
        };
        let e = compile(&bad, SM_90).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("broken.cu"), "{msg}");
        assert!(msg.contains("undefined_thing"), "{msg}");
        assert!(msg.contains("sm_90"), "{msg}");
    }

    #[test]
    fn disk_cache_round_trip() {
        if !require() {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let a = compile_cached(&PAGER, SM_90, Some(dir.path())).unwrap();
        assert!(!a.from_cache);
        let b = compile_cached(&PAGER, SM_90, Some(dir.path())).unwrap();
        assert!(b.from_cache);
        assert_eq!(a.cubin, b.cubin);
        // a truncated file is recompiled, not loaded
        let ver = nvrtc_version().unwrap();
        let p = dir.path().join(cache_key(&PAGER, SM_90, ver));
        std::fs::write(&p, b"junk").unwrap();
        let c = compile_cached(&PAGER, SM_90, Some(dir.path())).unwrap();
        assert!(!c.from_cache);
    }

    #[test]
    fn cache_key_depends_on_arch_and_source() {
        let k90 = cache_key(&RENDER, 90, (13, 0));
        assert_ne!(k90, cache_key(&RENDER, 80, (13, 0)));
        assert_ne!(k90, cache_key(&PAGER, 90, (13, 0)));
        assert_ne!(k90, cache_key(&RENDER, 90, (13, 1)));
        assert!(k90.starts_with("render-sm_90-nvrtc13.0-"), "{k90}");
    }

    #[test]
    fn without_nvrtc_errors_not_panics() {
        if nvrtc_present() {
            return;
        }
        assert!(matches!(compile(&PAGER, 90), Err(CudaError::NoNvrtc)));
        assert!(matches!(nvrtc_version(), Err(CudaError::NoNvrtc)));
    }
}
