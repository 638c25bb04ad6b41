//! Seed files for the fuzzer (`fuzz/seeds/`, copied into `fuzz/corpus/read/`).
//!
//! `VOLT_WRITE_SEEDS=<dir> cargo test -p volt-format --test integration seeds` writes them;
//! without the variable the test only checks that the committed seeds still parse.

use std::path::{Path, PathBuf};

use volt_format::{BrickKind, BrickStats, Codec, DType, VoltIndex};

use crate::util::{self, Spec};

/// The seeds: name and bytes. Each is under 64 KiB.
pub fn seeds() -> Vec<(&'static str, Vec<u8>)> {
    let mixed = util::bytes_of(&util::sample(util::small_f32()));
    let u16s = util::bytes_of(&util::sample(Spec {
        dims: [9, 7, 5],
        brick: 8,
        ghost: 2,
        dtype: DType::U16,
    }));
    // One constant brick and no payload section at all.
    let mut tiny = util::sample(Spec {
        dims: [1, 1, 1],
        brick: 8,
        ghost: 2,
        dtype: DType::U8,
    });
    tiny.bricks[0] = util::Brick {
        kind: BrickKind::Constant,
        codec: Codec::None,
        stats: BrickStats {
            min: 42.0,
            max: 42.0,
            mean: 42.0,
            valid_fraction: 1.0,
            err_max: 0.0,
            err_rms: 0.0,
        },
        payload: vec![],
        decoded: vec![42; 512],
    };
    let tiny = util::bytes_of(&tiny);
    vec![
        ("f32-mixed.volt", mixed),
        ("u16-mixed.volt", u16s),
        ("u8-constant.volt", tiny),
    ]
}

fn committed_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/seeds")
}

#[test]
fn seeds_are_small_and_valid() {
    if let Some(dir) = std::env::var_os("VOLT_WRITE_SEEDS") {
        let dir = PathBuf::from(dir);
        std::fs::create_dir_all(&dir).unwrap();
        for (name, bytes) in seeds() {
            std::fs::write(dir.join(name), &bytes).unwrap();
        }
    }
    for (name, bytes) in seeds() {
        assert!(bytes.len() < 64 << 10, "{name}: {} bytes", bytes.len());
        assert!(
            util::exercise(&bytes).unwrap().iter().all(|&ok| ok),
            "{name}"
        );
    }
    // The committed copies, when present, are still readable by this version.
    if let Ok(entries) = std::fs::read_dir(committed_dir()) {
        for e in entries {
            let path = e.unwrap().path();
            let bytes = std::fs::read(&path).unwrap();
            VoltIndex::parse(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        }
    }
}
