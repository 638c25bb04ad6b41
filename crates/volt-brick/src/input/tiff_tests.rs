//! TIFF reader tests on files written by tifffile and Pillow (testdata/tiff/make.py).

use std::path::{Path, PathBuf};

use super::*;
use crate::input::{open as open_any, Overrides};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("testdata/tiff")
        .join(name)
}

const DIMS: [usize; 3] = [7, 5, 4];

/// make.py's arrays as native-order bytes, for the volume of `nz` layers.
fn values(name: &str, nz: usize) -> Vec<u8> {
    let [nx, ny, _] = DIMS;
    let n = nx * ny * nz;
    let count = |i: usize| (7 * i % 65536) as u16;
    let temp = |i: usize| {
        let (x, y, z) = (i % nx, (i / nx) % ny, i / (nx * ny));
        if (x, y, z) == (3, 2, 1) && nz > 1 {
            f32::NAN
        } else {
            (x + 10 * y + 100 * z) as f32 / 4.0
        }
    };
    let mut out = Vec::new();
    for i in 0..n {
        match name {
            "count" => out.extend(count(i).to_ne_bytes()),
            "count+1000" => out.extend((count(i) + 1000).to_ne_bytes()),
            "temp" => out.extend(temp(i).to_ne_bytes()),
            "byte" => out.push((count(i) % 251) as u8),
            "u32" => out.extend((u32::from(count(i)) * 65537).to_ne_bytes()),
            "f64" => out.extend(f64::from(temp(i)).to_ne_bytes()),
            "i16" => out.extend(((i32::from(count(i)) - 20000) as i16).to_ne_bytes()),
            _ => panic!("{name}"),
        }
    }
    out
}

fn open(path: &Path, ov: &Overrides) -> Result<Box<dyn VolumeSource>, InputError> {
    open_any(path, ov)
}

fn read_all(src: &mut dyn VolumeSource) -> Vec<u8> {
    let d = src.desc().clone();
    let [nx, ny, nz] = d.dims;
    let mut out = vec![0u8; (nx * ny * nz) as usize * d.dtype.size()];
    src.read_box(0..nz, 0..ny, 0..nx, &mut out).unwrap();
    out
}

/// The box of a whole-volume byte array, x fastest.
fn sub(
    all: &[u8],
    dims: [u64; 3],
    size: usize,
    z: Range<u64>,
    y: Range<u64>,
    x: Range<u64>,
) -> Vec<u8> {
    let mut out = Vec::new();
    for k in z {
        for j in y.clone() {
            let at = ((k * dims[1] + j) * dims[0] + x.start) as usize * size;
            out.extend_from_slice(&all[at..at + (x.end - x.start) as usize * size]);
        }
    }
    out
}

const FIXTURES: [(&str, &str, DType, bool, bool); 14] = [
    // name, values, type, random access (uncompressed), read in place (one native block)
    ("plain-u16.tif", "count", DType::U16, true, true),
    ("lzw-u16-be.tif", "count", DType::U16, false, false),
    ("deflate-f32.tif", "temp", DType::F32, false, false),
    ("packbits-u8.tif", "byte", DType::U8, false, false),
    ("tiled-zstd-f32-big.tif", "temp", DType::F32, false, false),
    ("tiled-u16.tif", "count", DType::U16, true, false),
    ("tiled-lzw-pred-u16.tif", "count", DType::U16, false, false),
    ("imagej-f32.tif", "temp", DType::F32, true, true),
    ("imagej-big.tif", "count", DType::U16, true, true),
    ("pillow-lzw-u16.tif", "count", DType::U16, false, false),
    ("lzw-u32-pred.tif", "u32", DType::U32, false, false),
    ("deflate-f64-be.tif", "f64", DType::F64, false, false),
    ("packbits-i16-be.tif", "i16", DType::I16, false, false),
    ("ome-u16.ome.tif", "count", DType::U16, true, true),
];

#[test]
fn tiff_every_writer_and_storage_reads_its_voxels() {
    for (name, vals, dtype, random, in_place) in FIXTURES {
        let ov = Overrides {
            record: name.starts_with("ome").then_some(0),
            ..Overrides::default()
        };
        let mut src = open(&fixture(name), &ov).unwrap_or_else(|e| panic!("{name}: {e}"));
        let d = src.desc().clone();
        assert_eq!(d.dims, [7, 5, 4], "{name}");
        assert_eq!(d.dtype, dtype, "{name}");
        let want = values(vals, 4);
        let all = read_all(&mut *src);
        assert!(all == want, "{name}: whole volume differs");
        // boxes that cut strips, tiles and rows, in both orders of z
        for (z, y, x) in [
            (1..3, 1..4, 2..5),
            (3..4, 0..5, 6..7),
            (0..2, 4..5, 0..7),
            (2..4, 2..3, 3..4),
        ] {
            let size = dtype.size();
            let mut out = vec![
                0u8;
                ((z.end - z.start) * (y.end - y.start) * (x.end - x.start)) as usize
                    * size
            ];
            src.read_box(z.clone(), y.clone(), x.clone(), &mut out)
                .unwrap();
            let w = sub(&want, d.dims, size, z.clone(), y.clone(), x.clone());
            assert!(out == w, "{name}: box {z:?} {y:?} {x:?}");
        }
        // an empty box is nothing to read
        src.read_box(2..2, 0..5, 0..7, &mut []).unwrap();
        src.read_box(0..4, 3..3, 0..7, &mut []).unwrap();
        // uncompressed stacks are random access, and mapped where they lie in one block
        assert_eq!(src.random_access(), random, "{name}");
        let total = want.len() as u64;
        match src.in_place(0, total) {
            Some((p, off)) => {
                assert!(in_place, "{name} mapped");
                let bytes = std::fs::read(p).unwrap();
                assert_eq!(
                    &bytes[off as usize..(off + total) as usize],
                    &want[..],
                    "{name}"
                );
                assert!(src.in_place(1, total).is_none(), "{name}: past the end");
            }
            None => assert!(!in_place, "{name}: not mapped"),
        }
    }
}

#[test]
fn tiff_time_steps_of_imagej_and_ome_files() {
    for name in ["imagej-frames-u16.tif", "ome-u16.ome.tif"] {
        for (t, vals) in [(0, "count"), (1, "count+1000")] {
            let ov = Overrides {
                record: Some(t),
                ..Overrides::default()
            };
            let mut src = open(&fixture(name), &ov).unwrap();
            assert_eq!(src.desc().dims, [7, 5, 4], "{name}");
            assert_eq!(read_all(&mut *src), values(vals, 4), "{name} --time {t}");
        }
        let e = open(&fixture(name), &Overrides::default())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("2 time steps") && e.contains("--time"), "{e}");
        let ov = Overrides {
            record: Some(2),
            ..Overrides::default()
        };
        let e = open(&fixture(name), &ov).err().unwrap().to_string();
        assert!(e.contains("--time 2") && e.contains("0..1"), "{e}");
    }
}

#[test]
fn tiff_channels_of_ome_and_imagej_files() {
    // OME CZYX (make.py: both channels "count"; the ImageJ one made here: channel 1 = count
    // + 1000, pages in ImageJ's order, channel fastest)
    for c in 0..2 {
        let ov = Overrides {
            channel: Some(c),
            ..Overrides::default()
        };
        let mut src = open(&fixture("ome-channels.ome.tif"), &ov).unwrap();
        assert_eq!(read_all(&mut *src), values("count", 4), "OME channel {c}");
    }
    // an ImageJ hyperstack of 2 channels from the frames fixture: the same 8 pages, the
    // description saying channels=2 slices=4 instead of slices=4 frames=2 (pages 0..4 are
    // count, 4..8 count + 1000: with channel fastest, channel 0 is pages 0, 2, 4, 6)
    let mut b = std::fs::read(fixture("imagej-frames-u16.tif")).unwrap();
    let from = b"images=8\nslices=4\nframes=2\n";
    let to = b"images=8\nchannels=2\nslices=4\n";
    let at = b.windows(from.len()).position(|w| w == from).unwrap();
    b[at..at + to.len()].copy_from_slice(to);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("hyper.tif");
    std::fs::write(&p, &b).unwrap();
    let all = [values("count", 4), values("count+1000", 4)].concat();
    let layer = 7 * 5 * 2;
    for c in 0..2usize {
        let ov = Overrides {
            channel: Some(c as u64),
            ..Overrides::default()
        };
        let mut src = open(&p, &ov).unwrap();
        let want: Vec<u8> = (0..4)
            .flat_map(|z| all[(2 * z + c) * layer..(2 * z + c + 1) * layer].to_vec())
            .collect();
        assert_eq!(read_all(&mut *src), want, "ImageJ channel {c}");
    }
    // other formats refuse the flag
    let ov = Overrides {
        channel: Some(0),
        dims: Some([2, 2, 2]),
        dtype: Some(DType::U8),
        ..Overrides::default()
    };
    let raw = dir.path().join("v.raw");
    std::fs::write(&raw, [0u8; 8]).unwrap();
    let e = open(&raw, &ov).err().unwrap().to_string();
    assert!(e.contains("--channel applies to multi-channel TIFF"), "{e}");
}

#[test]
fn tiff_spacing_from_imagej_and_ome_metadata_only() {
    let sp = |name: &str, ov: &Overrides| open(&fixture(name), ov).unwrap().desc().spacing;
    let t0 = Overrides {
        record: Some(0),
        ..Overrides::default()
    };
    assert_eq!(sp("imagej-f32.tif", &t0), Some([0.5, 1.0, 2.5]));
    assert_eq!(sp("ome-u16.ome.tif", &t0), Some([0.5, 1.0, 2.5]));
    // a plain TIFF's resolution tags are print resolution; uncalibrated ImageJ has none
    assert_eq!(sp("plain-u16.tif", &Overrides::default()), None);
    assert_eq!(sp("imagej-big.tif", &Overrides::default()), None);
    let ov = Overrides {
        spacing: Some([2.0, 3.0, 4.0]),
        record: Some(0),
        ..Overrides::default()
    };
    assert_eq!(sp("imagej-f32.tif", &ov), Some([2.0, 3.0, 4.0]));
    let src = open(&fixture("imagej-big.tif"), &Overrides::default()).unwrap();
    assert!(
        src.desc()
            .notes
            .iter()
            .any(|n| n.contains("one IFD, 4 images")),
        "{:?}",
        src.desc().notes
    );
}

#[test]
fn tiff_folder_is_a_series_in_natural_order() {
    let mut src = open(&fixture("series"), &Overrides::default()).unwrap();
    let d = src.desc().clone();
    assert_eq!(d.dims, [7, 5, 11]);
    assert_eq!(d.dtype, DType::U16);
    assert_eq!(read_all(&mut *src), values("count", 11));
    assert!(
        d.notes.iter().any(|n| n.contains("1 entry")),
        "{:?}",
        d.notes
    );
    // layer 10 of a box read alone: slice_10.tif, not slice_2 (a string sort's 3rd)
    let mut out = vec![0u8; 7 * 5 * 2];
    src.read_box(10..11, 0..5, 0..7, &mut out).unwrap();
    assert_eq!(
        out,
        sub(&values("count", 11), d.dims, 2, 10..11, 0..5, 0..7)
    );
    let ov = Overrides {
        record: Some(0),
        ..Overrides::default()
    };
    let e = open(&fixture("series"), &ov).err().unwrap().to_string();
    assert!(e.contains("--time") && e.contains("folder"), "{e}");
    // an empty folder, and one with a slice of another size (named with its file)
    let dir = tempfile::tempdir().unwrap();
    let e = open(dir.path(), &Overrides::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("is a directory") && e.contains(".tif"), "{e}");
    for k in [0, 1, 10] {
        std::fs::copy(
            fixture(&format!("series/slice_{k}.tif")),
            dir.path().join(format!("s{k}.TIF")),
        )
        .unwrap();
    }
    std::fs::copy(fixture("packbits-u8.tif"), dir.path().join("s5.tiff")).unwrap();
    let e = open(dir.path(), &Overrides::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("s5.tiff page 0 is 7×5 u8") && e.contains("s0.TIF page 0 is 7×5 u16"),
        "{e}"
    );
}

#[test]
fn tiff_what_volt_cannot_read_is_named() {
    for (name, ov, says) in [
        ("rgb.tif", Overrides::default(), "3 samples per pixel"),
        ("int8.tif", Overrides::default(), "int8"),
        ("jpeg.tif", Overrides::default(), "compression 7 (JPEG)"),
        (
            "shapes.tif",
            Overrides::default(),
            "page 1 is 7×3 u16, but page 0 is 7×5 u16",
        ),
        (
            "ome-channels.ome.tif",
            Overrides::default(),
            "2 channels: pick one with --channel",
        ),
        (
            "ome-channels.ome.tif",
            Overrides {
                channel: Some(2),
                ..Overrides::default()
            },
            "--channel 2: the OME-TIFF file has 2 channels (0..1)",
        ),
        (
            "plain-u16.tif",
            Overrides {
                channel: Some(0),
                ..Overrides::default()
            },
            "no channel axis",
        ),
        (
            "plain-u16.tif",
            Overrides {
                record: Some(0),
                ..Overrides::default()
            },
            "no time axis",
        ),
        (
            "plain-u16.tif",
            Overrides {
                dims: Some([7, 5, 4]),
                endian: Some(Endian::Big),
                ..Overrides::default()
            },
            "--dims, --endian do not apply",
        ),
    ] {
        let e = open(&fixture(name), &ov)
            .err()
            .unwrap_or_else(|| panic!("{name} opened"));
        let e = e.to_string();
        assert!(e.contains(name) && e.contains(says), "{name}: {e}");
    }
}

/// Writes `bytes` as a `.tif` in `dir` and opens and reads it whole.
fn open_bytes(dir: &Path, bytes: &[u8]) -> Result<Vec<u8>, InputError> {
    let p = dir.join("x.tif");
    std::fs::write(&p, bytes).unwrap();
    let mut src = open(&p, &Overrides::default())?;
    let d = src.desc().clone();
    let [nx, ny, nz] = d.dims;
    let n = nx * ny * nz * d.dtype.size() as u64;
    if n > 1 << 24 {
        return Ok(Vec::new());
    }
    let mut out = vec![0u8; n as usize];
    src.read_box(0..nz, 0..ny, 0..nx, &mut out)?;
    Ok(out)
}

#[test]
fn tiff_damaged_files_give_errors_that_name_the_damage() {
    let dir = tempfile::tempdir().unwrap();
    let plain = std::fs::read(fixture("plain-u16.tif")).unwrap();
    // cut inside the last page's data: the strip past the end is named
    let e = open_bytes(dir.path(), &plain[..plain.len() - 40])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("x.tif") && e.contains("past the end") && e.contains("truncated"),
        "{e}"
    );
    // a compressed strip that stops short, and one that is garbage
    let lzw = std::fs::read(fixture("deflate-f32.tif")).unwrap();
    let mut bad = lzw.clone();
    // the first strip's zlib stream (tifffile puts the data right after the first IFD's
    // values; found as the zlib header 0x78)
    let at = bad
        .windows(2)
        .position(|w| w[0] == 0x78 && (u16::from(w[0]) << 8 | u16::from(w[1])) % 31 == 0)
        .unwrap();
    for b in &mut bad[at + 2..at + 12] {
        *b ^= 0x5a;
    }
    let e = open_bytes(dir.path(), &bad).unwrap_err().to_string();
    assert!(e.contains("Deflate") && e.contains("strip 0"), "{e}");
    // an IFD chain that loops: the first IFD's next pointer back to itself
    let mut looped = plain.clone();
    let first = u32::from_le_bytes(looped[4..8].try_into().unwrap()) as usize;
    let n = u16::from_le_bytes(looped[first..first + 2].try_into().unwrap()) as usize;
    let next = first + 2 + 12 * n;
    looped[next..next + 4].copy_from_slice(&(first as u32).to_le_bytes());
    let e = open_bytes(dir.path(), &looped).unwrap_err().to_string();
    assert!(e.contains("loops back"), "{e}");
    // a description whose bytes lie past the end: the volume without its metadata, noted
    let mut meta = std::fs::read(fixture("imagej-f32.tif")).unwrap();
    let first = u32::from_le_bytes(meta[4..8].try_into().unwrap()) as usize;
    let n = u16::from_le_bytes(meta[first..first + 2].try_into().unwrap()) as usize;
    let e = (0..n)
        .map(|k| first + 2 + 12 * k)
        .find(|&e| u16::from_le_bytes([meta[e], meta[e + 1]]) == 270)
        .unwrap();
    meta[e + 8..e + 12].copy_from_slice(&u32::MAX.to_le_bytes());
    let p = dir.path().join("meta.tif");
    std::fs::write(&p, &meta).unwrap();
    let src = open(&p, &Overrides::default()).unwrap();
    assert_eq!((src.desc().dims, src.desc().spacing), ([7, 5, 4], None));
    assert!(
        src.desc()
            .notes
            .iter()
            .any(|n| n.contains("description cannot be read")),
        "{:?}",
        src.desc().notes
    );
    // not a TIFF at all, and a header cut short
    let e = open_bytes(dir.path(), b"II*\0\x08")
        .unwrap_err()
        .to_string();
    assert!(e.contains("cut short"), "{e}");
    let e = open_bytes(dir.path(), b"IIxx\x08\0\0\0")
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a TIFF"), "{e}");
}

#[test]
fn tiff_any_changed_byte_is_an_error_or_a_volume_never_a_panic() {
    // Every byte of small files of each storage set to 0xff, then to 0x00, and one bit
    // flipped: opening and reading must fail cleanly or succeed, never panic or hang.
    let dir = tempfile::tempdir().unwrap();
    for name in [
        "lzw-u16-be.tif",
        "tiled-zstd-f32-big.tif",
        "packbits-i16-be.tif",
        "deflate-f64-be.tif",
        "imagej-big.tif",
        "ome-u16.ome.tif",
    ] {
        let orig = std::fs::read(fixture(name)).unwrap();
        let (mut ok, mut failed) = (0, 0);
        for i in 0..orig.len() {
            for v in [0xff, 0x00, orig[i] ^ 0x10] {
                let mut b = orig.clone();
                b[i] = v;
                match open_bytes(dir.path(), &b) {
                    Ok(_) => ok += 1,
                    Err(_) => failed += 1,
                }
            }
        }
        // both outcomes happen: the sweep reaches the parser's checks and the data
        assert!(ok > 0 && failed > 0, "{name}: {ok} read, {failed} refused");
    }
}

#[test]
fn tiff_folders_of_more_files_than_one_read_opens() {
    // more slices than OPEN_FILES: a box across all of them is read in groups of files
    let dir = tempfile::tempdir().unwrap();
    let n = OPEN_FILES + 7;
    let slice = std::fs::read(fixture("series/slice_0.tif")).unwrap();
    for k in 0..n {
        std::fs::write(dir.path().join(format!("z{k}.tif")), &slice).unwrap();
    }
    let mut src = open(dir.path(), &Overrides::default()).unwrap();
    assert_eq!(src.desc().dims, [7, 5, n as u64]);
    let all = read_all(&mut *src);
    let one = values("count", 1);
    assert!(all.chunks_exact(one.len()).all(|l| l == one));
    let mut out = vec![0u8; 3 * 2 * n * 2];
    src.read_box(0..n as u64, 1..3, 2..5, &mut out).unwrap();
    let want = sub(&one, [7, 5, 1], 2, 0..1, 1..3, 2..5);
    assert!(out.chunks_exact(want.len()).all(|l| l == want));
}

#[test]
fn natural_order_compares_numbers_by_value() {
    let mut v = vec![
        "s10.tif", "s2.tif", "s1.tif", "s02.tif", "a.tif", "s1b.tif", "s100.tif",
    ];
    v.sort_by(|a, b| natural_cmp(a, b));
    assert_eq!(
        v,
        ["a.tif", "s1.tif", "s1b.tif", "s2.tif", "s02.tif", "s10.tif", "s100.tif"]
    );
}

#[test]
fn predictors_undo_what_writers_do() {
    // horizontal differencing of u16 in both byte orders, wrapping
    for little in [true, false] {
        let vals: [u16; 4] = [65530, 3, 3, 100];
        let mut diffs = Vec::new();
        let mut prev = 0u16;
        for v in vals {
            let d = v.wrapping_sub(prev);
            diffs.extend(if little {
                d.to_le_bytes()
            } else {
                d.to_be_bytes()
            });
            prev = v;
        }
        unpredict(
            &mut diffs,
            &mut Vec::new(),
            Predictor::Horizontal,
            2,
            little,
        );
        let got: Vec<u16> = diffs
            .chunks_exact(2)
            .map(|c| {
                if little {
                    u16::from_le_bytes([c[0], c[1]])
                } else {
                    u16::from_be_bytes([c[0], c[1]])
                }
            })
            .collect();
        assert_eq!(got, vals);
    }
    // floating point: byte planes, most significant first, each differenced
    let vals = [1.5f32, -2.25, 1e-30, f32::MAX];
    let n = vals.len();
    let mut planes = vec![0u8; 4 * n];
    for (i, v) in vals.iter().enumerate() {
        for (b, byte) in v.to_be_bytes().iter().enumerate() {
            planes[b * n + i] = *byte;
        }
    }
    for i in (1..planes.len()).rev() {
        planes[i] = planes[i].wrapping_sub(planes[i - 1]);
    }
    unpredict(&mut planes, &mut Vec::new(), Predictor::Float, 4, true);
    let got: Vec<f32> = planes
        .chunks_exact(4)
        .map(|c| f32::from_be_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(got, vals);
}

fn with(record: Option<u64>, channel: Option<u64>) -> Overrides {
    Overrides {
        record,
        channel,
        ..Overrides::default()
    }
}

#[test]
fn tiff_multi_file_ome_reads_the_planes_where_tiff_data_says() {
    // one file per time step, each with the whole XML: either file gives either step
    for file in ["t0.ome.tif", "t1.ome.tif"] {
        let p = fixture("ome-multi").join(file);
        for (t, vals) in [(0, "count"), (1, "count+1000")] {
            let mut src = open(&p, &with(Some(t), None)).unwrap();
            let d = src.desc().clone();
            assert_eq!((d.dims, d.format), ([7, 5, 4], "tiff (OME)"), "{file}");
            assert_eq!(d.spacing, Some([0.5, 1.0, 2.0]), "{file}");
            // the file of the step read, and the file given (the other step's is not opened)
            let opened = if file == format!("t{t}.ome.tif") {
                1
            } else {
                2
            };
            assert_eq!(d.source_size, opened * 1706, "{file} --time {t}");
            assert_eq!(read_all(&mut *src), values(vals, 4), "{file} --time {t}");
            // a box across rows and layers, as the pipeline reads them
            let mut part = vec![0u8; 2 * 3 * 4 * 2];
            src.read_box(1..3, 1..4, 2..6, &mut part).unwrap();
            assert_eq!(
                part,
                sub(&values(vals, 4), d.dims, 2, 1..3, 1..4, 2..6),
                "{file}"
            );
        }
        let e = open(&p, &Overrides::default()).err().unwrap().to_string();
        assert!(e.contains("2 time steps") && e.contains("--time"), "{e}");
    }
    // one file per channel, the XML in a companion file: by the companion, or by either TIFF
    let dir = fixture("ome-companion");
    for file in ["set.companion.ome", "c0.ome.tif", "c1.ome.tif"] {
        for (c, vals) in [(0, "count"), (1, "count+1000")] {
            let mut src = open(&dir.join(file), &with(None, Some(c))).unwrap();
            assert_eq!(src.desc().dims, [7, 5, 4], "{file}");
            assert_eq!(read_all(&mut *src), values(vals, 4), "{file} --channel {c}");
        }
    }
    // two images (positions) in one file, as tifffile writes them: --series picks one
    let p = fixture("ome-series.ome.tif");
    let mut src = open(&p, &Overrides::default()).unwrap();
    assert!(
        src.desc()
            .notes
            .iter()
            .any(|n| n.contains("2 images: image 0 read")),
        "{:?}",
        src.desc().notes
    );
    assert_eq!(read_all(&mut *src), values("count", 4));
    let ov = Overrides {
        series: Some(1),
        ..Overrides::default()
    };
    assert_eq!(
        read_all(&mut *open(&p, &ov).unwrap()),
        values("count+1000", 4)
    );
    for (file, k, says) in [
        (
            "ome-series.ome.tif",
            2,
            "--series 2: the OME-XML holds 2 images (0..1)",
        ),
        ("plain-u16.tif", 0, "--series: not an OME-TIFF file"),
        (
            "series",
            0,
            "--time, --channel and --series do not apply to a folder",
        ),
    ] {
        let ov = Overrides {
            series: Some(k),
            ..Overrides::default()
        };
        let e = open(&fixture(file), &ov).err().unwrap().to_string();
        assert!(e.contains(says), "{file}: {e}");
    }
    // and through a companion file
    let ov = Overrides {
        series: Some(1),
        channel: Some(0),
        ..Overrides::default()
    };
    let e = open(&fixture("ome-companion/set.companion.ome"), &ov)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("holds 1 image (0..0)"), "{e}");
    // pages stored in reverse: TiffData put z k at IFD 3 − k
    let mut src = open(&fixture("ome-ifd-order.ome.tif"), &Overrides::default()).unwrap();
    assert_eq!(read_all(&mut *src), values("count", 4));
    // a folder of such files is not a z series
    let e = open(&fixture("ome-multi"), &Overrides::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("channels or time steps"), "{e}");
}

#[test]
fn tiff_bad_ome_plane_maps_are_named() {
    let dir = tempfile::tempdir().unwrap();
    for f in ["c0.ome.tif", "c1.ome.tif"] {
        std::fs::copy(fixture("ome-companion").join(f), dir.path().join(f)).unwrap();
    }
    let xml = |sizes: &str, td: &str| {
        format!(
            "<?xml version=\"1.0\"?><OME UUID=\"urn:uuid:s\"><Image><Pixels \
             DimensionOrder=\"XYZCT\" SizeX=\"7\" SizeY=\"5\" {sizes}>{td}</Pixels></Image></OME>"
        )
    };
    let c = |k: u32, first: &str, more: &str| {
        format!(
            "<TiffData {first} {more}><UUID FileName=\"c{k}.ome.tif\">urn:uuid:c{k}</UUID></TiffData>"
        )
    };
    let both = format!("{}{}", c(0, "FirstC=\"0\"", ""), c(1, "FirstC=\"1\"", ""));
    for (sizes, td, ov, says) in [
        // the good map, as a control
        (
            "SizeZ=\"4\" SizeC=\"2\"",
            both.clone(),
            with(None, Some(1)),
            "",
        ),
        // a file missing
        (
            "SizeZ=\"4\" SizeC=\"2\"",
            format!("{}{}", c(0, "FirstC=\"0\"", ""), c(7, "FirstC=\"1\"", "")),
            with(None, Some(1)),
            "c7.ome.tif: cannot open (a file its OME-XML names)",
        ),
        // ... unless its planes are not read and its TiffData counts them (so that one step of
        // a long series opens one file); without a count its IFDs are needed, so it is opened
        (
            "SizeZ=\"4\" SizeC=\"2\"",
            format!(
                "{}{}",
                c(0, "FirstC=\"0\"", ""),
                c(7, "FirstC=\"1\"", "IFD=\"0\" PlaneCount=\"4\"")
            ),
            with(None, Some(0)),
            "",
        ),
        (
            "SizeZ=\"4\" SizeC=\"2\"",
            format!("{}{}", c(0, "FirstC=\"0\"", ""), c(7, "FirstC=\"1\"", "")),
            with(None, Some(0)),
            "c7.ome.tif: cannot open",
        ),
        // more planes than the sizes hold
        (
            "SizeZ=\"3\" SizeC=\"2\"",
            both.clone(),
            with(None, Some(0)),
            "TiffData at line 1: 4 planes from plane 3 on, past the image's 6 planes",
        ),
        // more IFDs than the file has
        (
            "SizeZ=\"5\" SizeC=\"2\"",
            format!(
                "{}{}",
                c(0, "FirstC=\"0\"", "IFD=\"0\" PlaneCount=\"5\""),
                c(1, "FirstC=\"1\"", "")
            ),
            with(None, Some(0)),
            "IFDs 0..5 of",
        ),
        (
            "SizeZ=\"4\" SizeC=\"2\"",
            format!("{}{}", c(0, "FirstC=\"0\"", ""), c(1, "FirstC=\"0\"", "")),
            with(None, Some(0)),
            "plane 0 (z 0, channel 0, time step 0) is given by an earlier TiffData too",
        ),
        (
            "SizeZ=\"4\" SizeC=\"2\"",
            c(0, "FirstC=\"2\"", ""),
            with(None, Some(0)),
            "FirstC = 2 but the image has 2 channels",
        ),
        // a channel no TiffData gives: named when it is read, the other one reads
        (
            "SizeZ=\"4\" SizeC=\"2\"",
            c(0, "FirstC=\"0\"", ""),
            with(None, Some(1)),
            "no TiffData of its OME-XML says where plane z 0, channel 1, time step 0 is",
        ),
        (
            "SizeZ=\"4\" SizeC=\"2\"",
            c(0, "FirstC=\"0\"", ""),
            with(None, Some(0)),
            "",
        ),
        (
            "SizeZ=\"4\"",
            "<TiffData><UUID FileName=\"/tmp/c0.ome.tif\">u</UUID></TiffData>".into(),
            Overrides::default(),
            "is absolute",
        ),
        (
            "SizeZ=\"4\"",
            "<TiffData><UUID>urn:uuid:c0</UUID></TiffData>".into(),
            Overrides::default(),
            "names its file by UUID urn:uuid:c0 alone",
        ),
        (
            "SizeZ=\"4\"",
            "<TiffData/>".into(),
            Overrides::default(),
            "names no file",
        ),
        // planes of another type than the XML's (another series, or the wrong files)
        (
            "SizeZ=\"4\" SizeC=\"2\" Type=\"float\"",
            both.clone(),
            with(None, Some(1)),
            "its OME-XML describes 7×5 float planes, but they are 7×5 uint16 pages",
        ),
        (
            "SizeZ=\"4\"",
            String::new(),
            Overrides::default(),
            "no TiffData elements",
        ),
        (
            "SizeZ=\"4\"",
            "<TiffData".into(),
            Overrides::default(),
            "cannot be parsed",
        ),
    ] {
        let p = dir.path().join("set.companion.ome");
        std::fs::write(&p, xml(sizes, &td)).unwrap();
        let r = open(&p, &ov).map(|mut s| {
            read_all(&mut *s);
        });
        match (r, says) {
            (Ok(()), "") => {}
            (Ok(()), _) => panic!("{sizes} {td}: opened"),
            (Err(e), _) => {
                let e = e.to_string();
                assert!(!says.is_empty() && e.contains(says), "{sizes} {td}: {e}");
            }
        }
    }
    // planes of another size than the XML's
    let p = dir.path().join("set.companion.ome");
    std::fs::write(
        &p,
        xml("SizeZ=\"4\" SizeC=\"2\"", &both).replace("SizeX=\"7\"", "SizeX=\"8\""),
    )
    .unwrap();
    let e = open(&p, &with(None, Some(0))).err().unwrap().to_string();
    assert!(
        e.contains("describes 8×5 uint16 planes, but they are 7×5 uint16"),
        "{e}"
    );
    // a TIFF whose BinaryOnly names a companion that is not there
    std::fs::remove_file(dir.path().join("set.companion.ome")).unwrap();
    let e = open(&dir.path().join("c0.ome.tif"), &Overrides::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("set.companion.ome") && e.contains("cannot open"),
        "{e}"
    );
}

#[test]
fn wanted_planes_are_those_of_the_selection() {
    // every dimension order and selection: `any_in` against a walk over the planes
    for order in ["XYZCT", "XYZTC", "XYCZT", "XYCTZ", "XYTZC", "XYTCZ"] {
        let d = format!(
            "<OME><Image><Pixels DimensionOrder='{order}' SizeZ='3' SizeC='2' SizeT='4'/></Image></OME>"
        );
        let o = ome::parse(&d, None).unwrap();
        let [_, sc, st] = o.strides;
        let [_, nc, nt] = o.sizes;
        for (record, channel) in [
            (Some(2), Some(1)),
            (Some(0), Some(0)),
            (None, Some(1)),
            (Some(9), Some(0)),
        ] {
            let w = Wanted::new(&o, record, channel);
            let takes = |p: u64| match (record, channel) {
                (Some(t), Some(c)) if t < nt && c < nc => p / sc % nc == c && p / st % nt == t,
                _ => true,
            };
            for a in 0..=24 {
                for b in a..=24 {
                    assert_eq!(
                        w.any_in(a, b),
                        (a..b).any(takes),
                        "{order} {record:?} {channel:?} {a}..{b}"
                    );
                }
            }
        }
        // one channel: no --channel needed, channel 0 is read
        let d = format!(
            "<OME><Image><Pixels DimensionOrder='{order}' SizeZ='3' SizeC='1' SizeT='4'/></Image></OME>"
        );
        let o = ome::parse(&d, None).unwrap();
        let w = Wanted::new(&o, Some(2), None);
        let st = o.strides[2];
        for a in 0..=12 {
            for b in a..=12 {
                assert_eq!(
                    w.any_in(a, b),
                    (a..b).any(|p| p / st % 4 == 2),
                    "{order} {a}..{b}"
                );
            }
        }
    }
}

#[test]
fn tiff_ome_sets_renamed_with_a_master_file_or_broken() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let multi = fixture("ome-multi");
    let step = |p: &Path, t: u64| read_all(&mut *open(p, &with(Some(t), None)).unwrap());
    // a renamed copy of t0 still finds its own planes (by its own UUID) and t1's (by name)
    std::fs::copy(multi.join("t0.ome.tif"), d.join("renamed.ome.tif")).unwrap();
    std::fs::copy(multi.join("t1.ome.tif"), d.join("t1.ome.tif")).unwrap();
    assert_eq!(step(&d.join("renamed.ome.tif"), 0), values("count", 4));
    assert_eq!(step(&d.join("renamed.ome.tif"), 1), values("count+1000", 4));
    // BinaryOnly naming a master TIFF of the set (its XML the whole set's): c0's metadata file
    // made a copy of t0, which names t0 and t1
    let m = tempfile::tempdir().unwrap();
    std::fs::copy(
        fixture("ome-companion").join("c0.ome.tif"),
        m.path().join("c0.ome.tif"),
    )
    .unwrap();
    std::fs::copy(multi.join("t0.ome.tif"), m.path().join("set.companion.ome")).unwrap();
    for f in ["t0.ome.tif", "t1.ome.tif"] {
        std::fs::copy(multi.join(f), m.path().join(f)).unwrap();
    }
    assert_eq!(
        step(&m.path().join("c0.ome.tif"), 1),
        values("count+1000", 4)
    );
    // ... and a master whose TiffData carry no UUID: the master itself holds the planes
    let n = tempfile::tempdir().unwrap();
    std::fs::copy(
        fixture("ome-companion").join("c0.ome.tif"),
        n.path().join("c0.ome.tif"),
    )
    .unwrap();
    std::fs::copy(
        fixture("ome-ifd-order.ome.tif"),
        n.path().join("set.companion.ome"),
    )
    .unwrap();
    let mut src = open(&n.path().join("c0.ome.tif"), &Overrides::default()).unwrap();
    assert_eq!(read_all(&mut *src), values("count", 4));
    // a name that is there wins over this file's own UUID (some tools give a whole set one
    // UUID): c0's own UUID with c1's name reads c1
    let u = tempfile::tempdir().unwrap();
    for f in ["c0.ome.tif", "c1.ome.tif"] {
        std::fs::copy(fixture("ome-companion").join(f), u.path().join(f)).unwrap();
    }
    std::fs::write(
        u.path().join("set.companion.ome"),
        "<OME><Image><Pixels DimensionOrder='XYZCT' SizeX='7' SizeY='5' SizeZ='4'>\
         <TiffData IFD='0' PlaneCount='4'><UUID FileName='c1.ome.tif'>\
         urn:uuid:00000000-0000-4000-8000-0000000000c0</UUID></TiffData></Pixels></Image></OME>",
    )
    .unwrap();
    let mut src = open(&u.path().join("c0.ome.tif"), &Overrides::default()).unwrap();
    assert_eq!(read_all(&mut *src), values("count+1000", 4));
    // a thumbnail before the planes: a TiffData of no IFD or count takes the full pages
    let mut src = open(&fixture("ome-thumbnail.ome.tif"), &Overrides::default()).unwrap();
    assert_eq!(src.desc().dims, [7, 5, 4]);
    assert_eq!(read_all(&mut *src), values("count", 4));
    // a folder of a set's BinaryOnly files says where the metadata is
    let e = open(&fixture("ome-companion"), &Overrides::default())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("whose metadata is in \"set.companion.ome\""),
        "{e}"
    );
    // OME-XML that is not well-formed: an error, not a plain stack of all pages
    let mut bytes = std::fs::read(fixture("ome-series.ome.tif")).unwrap();
    let at = bytes.windows(6).position(|w| w == b"</OME>").unwrap();
    bytes[at..at + 6].copy_from_slice(b"</OMX>");
    let e = open_bytes(d, &bytes).unwrap_err().to_string();
    assert!(
        e.contains("its OME-XML cannot be parsed") && e.contains("order of its planes is unknown"),
        "{e}"
    );
}
