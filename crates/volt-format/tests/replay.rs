//! Replays the files under `tests/fuzz_regressions/<class>/` (classes as image-tiff keeps
//! them: `panic/`, `oom/`, `timeout/`): each must parse to `Ok` or `Err`, and when `Ok`,
//! every brick must decode and verify to `Ok` or `Err`, without panicking.
//!
//! Besides fuzzer crashers, the directory holds inputs crafted for bugs found by review
//! (`review-*`). `VOLT_UPDATE_REGRESSIONS=1` rewrites those from [`crafted`].

use std::path::{Path, PathBuf};

use crate::util::{self, Parts, Spec};
use volt_format::DType;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_regressions")
}

/// Sealed files (checksums right) that panicked before the fixes, with their class.
pub fn crafted() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    let base = util::bytes_of(&util::sample(Spec {
        dims: [1, 1, 1],
        brick: 8,
        ghost: 2,
        dtype: DType::F32,
    }));
    let parts = Parts::split(&base);
    let with = |key: &str, value: serde_json::Value| {
        let mut q = parts.clone();
        let mut m = q.meta_json();
        m[key] = value;
        q.set_meta_json(&m);
        q.assemble()
    };
    let big = 1u64 << 25;
    vec![
        // 2^23 leaf bricks per axis fit in 24 levels but make 2^69 bricks: the level's brick
        // count overflowed u64 in Geometry::with_max_nodes.
        (
            "panic",
            "review-brick-count-overflow.volt",
            with("dims", serde_json::json!([big, big, big])),
        ),
        // 2 * ghost overflowed u32 in the ghost check.
        (
            "panic",
            "review-ghost-overflow.volt",
            with("ghost", serde_json::json!(1u64 << 31)),
        ),
    ]
}

#[test]
fn replay_fuzz_regressions() {
    let update = std::env::var_os("VOLT_UPDATE_REGRESSIONS").is_some();
    for (class, name, bytes) in crafted() {
        if update {
            std::fs::create_dir_all(root().join(class)).unwrap();
            std::fs::write(root().join(class).join(name), &bytes).unwrap();
        }
        assert!(util::exercise(&bytes).is_err(), "{class}/{name}");
    }
    let mut n = 0;
    for class in std::fs::read_dir(root()).expect("tests/fuzz_regressions") {
        let class = class.unwrap().path();
        if !class.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&class).unwrap() {
            let path = f.unwrap().path();
            let bytes = std::fs::read(&path).unwrap();
            // Returning at all is the test.
            let r = util::exercise(&bytes);
            eprintln!(
                "{}: {}",
                path.display(),
                r.map(|_| "ok".to_string())
                    .unwrap_or_else(|e| e.to_string())
            );
            n += 1;
        }
    }
    assert!(
        n >= crafted().len(),
        "regression files missing: run with VOLT_UPDATE_REGRESSIONS=1"
    );
}
