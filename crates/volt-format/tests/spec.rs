//! `docs/FORMAT.md` against the code: the offset tables of the header, node and brick records
//! are parsed from the document and checked against what the serialisers write.

use volt_format::table::{self, BrickEntry, BrickKind, BrickStats, Codec, Header};
use volt_format::Node;

/// Rows `(offset, size, field)` of the first table in the section whose heading starts with
/// `heading`.
fn table_rows(heading: &str) -> Vec<(usize, usize, String)> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/FORMAT.md");
    let doc = std::fs::read_to_string(path).expect("docs/FORMAT.md");
    let start = doc
        .find(heading)
        .unwrap_or_else(|| panic!("no section {heading}"));
    let section = &doc[start..];
    let section = &section[..section[3..].find("\n## ").map_or(section.len(), |e| e + 3)];
    let mut rows = Vec::new();
    for line in section
        .lines()
        .skip_while(|l| !l.starts_with("| Offset"))
        .skip(2)
    {
        if !line.starts_with('|') {
            break;
        }
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let field = cells[3]
            .trim_matches('`')
            .split([' ', '`'])
            .next()
            .unwrap()
            .to_string();
        rows.push((cells[1].parse().unwrap(), cells[2].parse().unwrap(), field));
    }
    assert!(!rows.is_empty(), "{heading}");
    rows
}

fn le(b: &[u8], off: usize, size: usize) -> u64 {
    let mut v = [0u8; 8];
    v[..size].copy_from_slice(&b[off..off + size]);
    u64::from_le_bytes(v)
}

/// The rows tile the record exactly, and each named field holds the expected value.
fn check(rows: &[(usize, usize, String)], bytes: &[u8], want: &[(&str, u64)]) {
    let mut at = 0;
    for (off, size, _) in rows {
        assert_eq!(*off, at, "rows are contiguous");
        at += size;
    }
    assert_eq!(at, bytes.len(), "rows cover the record");
    for (name, value) in want {
        let (off, size, _) = rows
            .iter()
            .find(|r| r.2 == *name)
            .unwrap_or_else(|| panic!("FORMAT.md has no field {name}"));
        assert_eq!(le(bytes, *off, *size), *value, "{name} at {off}");
    }
    for (off, size, name) in rows {
        if name == "reserved" {
            assert_eq!(le(bytes, *off, (*size).min(8)), 0, "reserved at {off}");
        }
    }
}

#[test]
fn header_table_matches() {
    let h = Header {
        major: 1,
        minor: 0x0203,
        flags: 1,
        meta_offset: 0x1111,
        meta_len: 0x2222,
        nodes_offset: 0x3333,
        node_count: 0x4444,
        bricks_offset: 0x5555,
        brick_count: 0x6666,
        payload_offset: 0x7777,
        payload_len: 0x8888,
        file_len: 0x9999,
        tables_checksum: 0xaaaa_bbbb_cccc_dddd,
    };
    let b = h.to_bytes();
    let sum = xxhash_rust::xxh3::xxh3_64(&b[..120]);
    let magic = u64::from_le_bytes(table::MAGIC);
    check(
        &table_rows("## 3. Header"),
        &b,
        &[
            ("magic", magic),
            ("major", 1),
            ("minor", 0x0203),
            ("flags", 1),
            ("header_len", 128),
            ("meta_offset", 0x1111),
            ("meta_len", 0x2222),
            ("nodes_offset", 0x3333),
            ("node_count", 0x4444),
            ("bricks_offset", 0x5555),
            ("brick_count", 0x6666),
            ("payload_offset", 0x7777),
            ("payload_len", 0x8888),
            ("file_len", 0x9999),
            ("tables_checksum", 0xaaaa_bbbb_cccc_dddd),
            ("header_checksum", sum),
        ],
    );
    assert_eq!(Header::parse(&b).unwrap(), h);
}

#[test]
fn node_table_matches() {
    let n = Node {
        coord: [0x11, 0x2222, 0x3333_3333],
        first_child: 0x44,
        level: 5,
        child_mask: 0x55,
    };
    let b = table::node_to_bytes(&n);
    check(
        &table_rows("## 5. Node table"),
        &b,
        &[
            ("coord.x", 0x11),
            ("coord.y", 0x2222),
            ("coord.z", 0x3333_3333),
            ("first_child", 0x44),
            ("level", 5),
            ("child_mask", 0x55),
        ],
    );
    assert_eq!(table::node_from_bytes(&b).unwrap(), n);
}

#[test]
fn brick_table_matches() {
    let e = BrickEntry {
        offset: 0x1234_5678_9abc,
        stored_len: 0xdead,
        codec: Codec::Zstd,
        kind: BrickKind::Constant,
        checksum: 0x0102_0304_0506_0708,
        stats: BrickStats {
            min: 1.5,
            max: 2.5,
            mean: 3.5,
            err_max: 4.5,
            err_rms: 5.5,
            valid_fraction: 0.75,
        },
    };
    let b = table::brick_to_bytes(&e);
    check(
        &table_rows("## 6. Brick table"),
        &b,
        &[
            ("offset", 0x1234_5678_9abc),
            ("stored_len", 0xdead),
            ("codec", 1),
            ("kind", 2),
            ("checksum", 0x0102_0304_0506_0708),
            ("min", 1.5f64.to_bits()),
            ("max", 2.5f64.to_bits()),
            ("mean", 3.5f64.to_bits()),
            ("err_max", 4.5f64.to_bits()),
            ("err_rms", 5.5f64.to_bits()),
            ("valid_fraction", 0.75f32.to_bits() as u64),
        ],
    );
    assert_eq!(table::brick_from_bytes(&b).unwrap(), e);
}

#[test]
fn constants_match() {
    assert_eq!(table::HEADER_LEN, 128);
    assert_eq!(table::NODE_LEN, 20);
    assert_eq!(table::BRICK_LEN, 72);
    assert_eq!(table::PAGE, 4096);
    assert_eq!(table::COMPRESSED_ALIGN, 64);
    assert_eq!(table::TABLE_ALIGN, 8);
    assert_eq!(&table::MAGIC, b"VOLT\r\n\x1a\n");
    // ZSTD_compressBound as FORMAT.md states it, against the library's.
    for n in [0u64, 1, 512, 4096, 131071, 131072, 1 << 20, 128 << 20] {
        assert_eq!(
            table::zstd_bound(n),
            zstd::zstd_safe::compress_bound(n as usize) as u64,
            "{n}"
        );
    }
    assert_eq!(
        std::mem::size_of::<volt_format::page_table::DeviceGeometry>(),
        800
    );
}
