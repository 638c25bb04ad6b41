//! Parses arbitrary bytes as a `.volt` file and, when that succeeds, decodes and verifies
//! every brick. Nothing may panic, abort, overflow, or allocate past the RSS limit.
//!
//! Each input runs twice: as given, and "resealed" (both checksums recomputed over the
//! sections the header claims, when it claims sections inside the input). A checksum
//! stops a random mutation cold, but it is no defence against a hostile file, whose author
//! can compute xxh3 as well as we can; resealing lets the fuzzer reach the metadata, the
//! octree check and the brick table.

#![no_main]

use libfuzzer_sys::fuzz_target;
use volt_format::VoltIndex;

/// Decoded bytes per input at most, so that a file of many 128 MiB constant bricks is not a
/// timeout (decoding is bounded per brick by construction; that is not what we look for).
const DECODE_BUDGET: usize = 256 << 20;

fn exercise(bytes: &[u8]) {
    let Ok(idx) = VoltIndex::parse(bytes) else {
        return;
    };
    let n = idx.bricks.len() as u32;
    let mut out = Vec::new();
    let mut budget = DECODE_BUDGET;
    for i in 0..n {
        let _ = idx.verify_brick(bytes, i);
        if budget >= idx.brick_bytes() {
            budget -= idx.brick_bytes();
            if idx.decode_brick(bytes, i, &mut out).is_ok() {
                assert_eq!(out.len(), idx.brick_bytes());
            }
            assert!(out.capacity() <= 2 * idx.brick_bytes().max(64));
        }
    }
    assert!(idx.decode_brick(bytes, n, &mut out).is_err());
    assert!(idx.verify_brick(bytes, n).is_err());
}

fn u64_at(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}

/// The input with its tables checksum (if the claimed sections lie inside it) and header
/// checksum recomputed; `None` if it is too short to have a header.
fn reseal(data: &[u8]) -> Option<Vec<u8>> {
    if data.len() < 128 {
        return None;
    }
    let mut b = data.to_vec();
    let section = |off: usize, len: u64| -> Option<std::ops::Range<usize>> {
        let start = u64_at(&b, off);
        let end = start.checked_add(len)?;
        (end <= b.len() as u64).then_some(start as usize..end as usize)
    };
    let meta = section(24, u64_at(&b, 32));
    let nodes = u64_at(&b, 48).checked_mul(20).and_then(|l| section(40, l));
    let bricks = u64_at(&b, 64).checked_mul(72).and_then(|l| section(56, l));
    if let (Some(m), Some(n), Some(k)) = (meta, nodes, bricks) {
        let mut h = xxhash_rust::xxh3::Xxh3::new();
        h.update(&b[m]);
        h.update(&b[n]);
        h.update(&b[k]);
        let sum = h.digest();
        b[96..104].copy_from_slice(&sum.to_le_bytes());
    }
    let sum = xxhash_rust::xxh3::xxh3_64(&b[..120]);
    b[120..128].copy_from_slice(&sum.to_le_bytes());
    Some(b)
}

fuzz_target!(|data: &[u8]| {
    exercise(data);
    if let Some(sealed) = reseal(data) {
        if sealed != data {
            exercise(&sealed);
        }
    }
});
