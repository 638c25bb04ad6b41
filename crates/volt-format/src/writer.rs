//! The streaming writer. Bricks arrive in any order from parallel workers; each is written at
//! an offset handed out under a lock, the write itself outside it. The tables and the header
//! are written by [`VoltWriter::finish`], which then renames the temporary file into place.
//!
//! Payloads are laid out in the order they arrive, each at the next offset aligned for its
//! codec (4096 for raw bricks, 64 for zstd bricks). The gaps between them are never written:
//! they are holes of the temporary file and read as zero. Everything else (the header page,
//! the padding after the last payload, between and after the tables) is written explicitly
//! as zeros. Every entry and the metadata are checked with the reader's own rules before they
//! are written, so a file that `finish` produces is one the reader accepts.
//!
//! # Direct I/O
//! An uncompressed file is several times larger than its input (ghost borders, coarser
//! levels), and written through the page cache every one of its pages is allocated, zeroed
//! and copied into by the kernel, then written back, and [`VoltWriter::finish`] waits for that
//! writeback anyway (it syncs before the rename). On Linux, payloads that start and end on a
//! kernel page ([`direct_io_granule`]: raw bricks whose byte size is a multiple of 4096, as it
//! is for the usual brick sizes, on a kernel of 4 KiB pages) therefore go to the disk directly
//! (`O_DIRECT`, [`WriteIo::Auto`]), from an aligned buffer; everything else (zstd frames,
//! odd-sized raw bricks, the header and tables) goes through the page cache, on pages the
//! direct writes never touch. Where the file system
//! refuses direct I/O (tmpfs, some network file systems) the writer falls back to buffered
//! writes for the rest of the file, silently: the bytes are the same either way.

use std::fs::{File, OpenOptions};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;

use xxhash_rust::xxh3::{xxh3_64, Xxh3};

use crate::dtype::DType;
use crate::error::{FormatError, Result};
use crate::geometry::Geometry;
use crate::meta::Metadata;
use crate::output::Output;
use crate::table::{self, BrickEntry, BrickKind, BrickStats, Codec, Header};

struct State {
    next: u64,
    entries: Vec<Option<BrickEntry>>,
    bytes_written: u64,
}

/// How [`VoltWriter`] writes payloads (see the module's "Direct I/O").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WriteIo {
    /// Whole-page payloads by direct I/O where the OS and the file system allow it, the rest
    /// through the page cache.
    #[default]
    Auto,
    /// Everything through the page cache (the file stays cached for a reader that follows).
    Buffered,
}

/// The granule of direct writes on this system (their offsets, lengths and memory): the
/// kernel's page size, at least 4096 (every block device's logical block size divides it);
/// `None` where there is no direct I/O (not Linux, or the page size cannot be read).
///
/// The page, not just the device's block: the page cache works in whole pages, and a page
/// that both a direct write and a buffered one touch can be written back stale over the
/// direct data. So on a kernel with 16 or 64 KiB pages only payloads on such pages go direct.
pub fn direct_io_granule() -> Option<usize> {
    // read once: every writer asks
    static GRANULE: std::sync::OnceLock<Option<usize>> = std::sync::OnceLock::new();
    *GRANULE.get_or_init(read_granule)
}

fn read_granule() -> Option<usize> {
    #[cfg(target_os = "linux")]
    {
        // AT_PAGESZ of the auxiliary vector: pairs of native words, (type, value).
        const AT_PAGESZ: usize = 6;
        const W: usize = std::mem::size_of::<usize>();
        let auxv = std::fs::read("/proc/self/auxv").ok()?;
        let page = auxv.chunks_exact(2 * W).find_map(|e| {
            let key = usize::from_ne_bytes(e[..W].try_into().ok()?);
            let value = usize::from_ne_bytes(e[W..].try_into().ok()?);
            (key == AT_PAGESZ).then_some(value)
        })?;
        page.is_power_of_two()
            .then_some(page.max(table::PAGE as usize))
    }
    #[cfg(not(target_os = "linux"))]
    {
        None
    }
}

/// A second handle to the temporary file, opened for direct I/O.
struct Direct {
    file: File,
    /// [`direct_io_granule`].
    granule: usize,
    /// Set when the file system refused a direct write: the rest goes through the page cache.
    refused: AtomicBool,
    /// Payload bytes written directly.
    written: AtomicU64,
    /// Payloads not in page-aligned memory are copied here first.
    bounce: Mutex<Vec<u8>>,
}

impl Direct {
    #[cfg(target_os = "linux")]
    fn open(path: &Path) -> Option<Direct> {
        use std::os::unix::fs::OpenOptionsExt;
        let granule = direct_io_granule()?;
        let file = OpenOptions::new()
            .write(true)
            .custom_flags(libc::O_DIRECT)
            .open(path)
            .ok()?;
        Some(Direct {
            file,
            granule,
            refused: AtomicBool::new(false),
            written: AtomicU64::new(0),
            bounce: Mutex::new(Vec::new()),
        })
    }

    #[cfg(not(target_os = "linux"))]
    fn open(_path: &Path) -> Option<Direct> {
        None
    }

    /// Writes `payload` at `offset` directly if both are whole pages; `Ok(false)` when it was
    /// not written (not whole pages, or direct I/O refused), for the caller to write buffered.
    fn write(&self, payload: &[u8], offset: u64) -> std::io::Result<bool> {
        let whole = offset % self.granule as u64 == 0 && payload.len() % self.granule == 0;
        if !whole || payload.is_empty() || self.refused.load(Ordering::Relaxed) {
            return Ok(false);
        }
        self.attempt(payload, offset)
    }

    /// The direct write itself, from page-aligned memory (`payload` or a copy of it).
    fn attempt(&self, payload: &[u8], offset: u64) -> std::io::Result<bool> {
        let result = if (payload.as_ptr() as usize) % self.granule == 0 {
            self.file.write_all_at(payload, offset)
        } else {
            let mut bounce = self.bounce.lock().expect("bounce buffer");
            if bounce.len() < payload.len() + self.granule {
                bounce.resize(payload.len() + self.granule, 0);
            }
            let skip = bounce.as_ptr().align_offset(self.granule);
            let aligned = &mut bounce[skip..skip + payload.len()];
            aligned.copy_from_slice(payload);
            self.file.write_all_at(aligned, offset)
        };
        match result {
            Ok(()) => {
                self.written
                    .fetch_add(payload.len() as u64, Ordering::Relaxed);
                Ok(true)
            }
            // EINVAL: the file system's alignment rules are stricter than a page, or it takes
            // no direct writes at all; whatever part was written is written again buffered.
            Err(e) if e.kind() == std::io::ErrorKind::InvalidInput => {
                self.refused.store(true, Ordering::Relaxed);
                Ok(false)
            }
            Err(e) => Err(e),
        }
    }
}

/// Writes one `.volt` file under a temporary name; removed on drop unless finished.
pub struct VoltWriter {
    file: File,
    /// Direct I/O to the same file, where available (see the module's "Direct I/O").
    direct: Option<Direct>,
    /// The path as given, for messages.
    path: PathBuf,
    out: Output,
    overwrite: bool,
    geometry: Geometry,
    stored: DType,
    missing_code: Option<i64>,
    state: Mutex<State>,
    done: bool,
}

/// Summary returned by [`VoltWriter::finish`].
#[derive(Clone, Copy, Debug)]
pub struct FinishReport {
    /// Final file length.
    pub file_len: u64,
    /// Payload bytes stored (sum of stored lengths).
    pub payload_bytes: u64,
}

fn align(x: u64, a: u64) -> u64 {
    x.div_ceil(a) * a
}

impl VoltWriter {
    /// Creates `<path>.tmp-<pid>` beside `path` (beside the file it names, if a symlink).
    /// Refuses an existing `path` unless `overwrite`, and a `path` that is not a regular file
    /// ([`Output::prepare`]).
    pub fn create(path: &Path, geometry: Geometry, stored: DType, overwrite: bool) -> Result<Self> {
        let out = Output::prepare(path, overwrite, &[])?;
        let tmp = out.temp();
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(tmp)
            .map_err(|e| FormatError::io(tmp, e))?;
        let n = geometry.nodes.len();
        Ok(VoltWriter {
            direct: Direct::open(tmp),
            file,
            path: path.to_path_buf(),
            out,
            overwrite,
            geometry,
            stored,
            missing_code: None,
            state: Mutex::new(State {
                next: table::PAGE,
                entries: vec![None; n],
                bytes_written: 0,
            }),
            done: false,
        })
    }

    /// Declares that the file's metadata may hold `quantization.missing_code = code`
    /// (format 1.1): from now on bricks of an integer type may be empty, and statistics are
    /// checked not to be that code. [`VoltWriter::finish`] checks every brick again against
    /// the metadata it is given, so a file whose metadata has no missing code after all must
    /// have no empty brick of an integer type. Fails (naming the field) unless the stored type
    /// is an integer type whose range holds `code`.
    pub fn with_missing_code(mut self, code: i64) -> Result<Self> {
        crate::meta::check_missing_code(self.stored, code)?;
        self.missing_code = Some(code);
        Ok(self)
    }

    /// Chooses how payloads are written ([`WriteIo::Auto`] unless told otherwise). Call
    /// before the first [`VoltWriter::write_brick`].
    pub fn with_io(mut self, io: WriteIo) -> Self {
        if io == WriteIo::Buffered {
            self.direct = None;
        }
        self
    }

    /// Payload bytes written so far by direct I/O (0 if it was not asked for, is not
    /// available, or no payload was a whole number of pages).
    pub fn direct_bytes(&self) -> u64 {
        self.direct
            .as_ref()
            .map_or(0, |d| d.written.load(Ordering::Relaxed))
    }

    /// The geometry being written.
    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// The temporary path being written.
    pub fn temp_path(&self) -> &Path {
        self.out.temp()
    }

    /// Records brick `node`. `payload` holds the stored bytes for [`BrickKind::Data`]
    /// (`B³` raw voxels for [`Codec::None`], one zstd frame for [`Codec::Zstd`]) and must be
    /// empty otherwise; `codec` is ignored (recorded as [`Codec::None`]) for bricks that store
    /// nothing. `stats` must satisfy [`BrickEntry::validate`]. Safe to call from many threads.
    /// If writing the payload fails, the brick counts as never written (it may be retried).
    pub fn write_brick(
        &self,
        node: u32,
        kind: BrickKind,
        codec: Codec,
        stats: BrickStats,
        payload: &[u8],
    ) -> Result<()> {
        let full = (self.geometry.brick_voxels() * self.stored.size()) as u64;
        if node as usize >= self.geometry.nodes.len() {
            return Err(FormatError::Misuse(format!(
                "brick {node} is not a node of the tree"
            )));
        }
        match kind {
            BrickKind::Data if payload.is_empty() => {
                return Err(FormatError::Misuse(format!(
                    "brick {node}: data brick with no payload"
                )))
            }
            BrickKind::Data if codec == Codec::None && payload.len() as u64 != full => {
                return Err(FormatError::Misuse(format!(
                    "brick {node}: raw payload of {} bytes, expected {full}",
                    payload.len()
                )))
            }
            BrickKind::Empty | BrickKind::Constant if !payload.is_empty() => {
                return Err(FormatError::Misuse(format!(
                    "brick {node}: {kind:?} with a payload"
                )))
            }
            _ => {}
        }
        let len = u32::try_from(payload.len()).map_err(|_| {
            FormatError::limit("brick payload bytes", u32::MAX as u64, payload.len() as u64)
        })?;
        let codec = if kind == BrickKind::Data {
            codec
        } else {
            Codec::None
        };
        let mut entry = BrickEntry {
            offset: 0,
            stored_len: len,
            codec,
            kind,
            checksum: if payload.is_empty() {
                0
            } else {
                xxh3_64(payload)
            },
            stats,
        };
        let misuse = |e: FormatError| FormatError::Misuse(format!("brick {node}: {e}"));
        entry
            .validate(full, self.stored, self.missing_code)
            .map_err(misuse)?;
        if kind == BrickKind::Data && codec == Codec::Zstd {
            table::check_zstd_frame(payload, full)
                .map_err(|m| FormatError::Misuse(format!("brick {node}: {m}")))?;
        }
        let offset = {
            let mut st = self.state.lock().expect("writer lock");
            if st.entries[node as usize].is_some() {
                return Err(FormatError::Misuse(format!("brick {node} written twice")));
            }
            let off = if payload.is_empty() {
                0
            } else {
                let a = if codec == Codec::None {
                    table::PAGE
                } else {
                    table::COMPRESSED_ALIGN
                };
                let off = align(st.next, a);
                st.next = off + len as u64;
                st.bytes_written += len as u64;
                off
            };
            entry.offset = off;
            st.entries[node as usize] = Some(entry);
            off
        };
        if !payload.is_empty() {
            let direct = match &self.direct {
                Some(d) => d.write(payload, offset),
                None => Ok(false),
            };
            let written = direct.and_then(|done| {
                if !done {
                    self.file.write_all_at(payload, offset)?;
                }
                Ok(())
            });
            if let Err(e) = written {
                // Forget the entry, so that `finish` cannot seal a file with a hole where
                // this payload should be.
                let mut st = self.state.lock().expect("writer lock");
                st.entries[node as usize] = None;
                st.bytes_written -= len as u64;
                return Err(FormatError::io(self.out.temp(), e));
            }
        }
        Ok(())
    }

    /// Writes metadata, tables and header, then renames into place. Fails, leaving no output
    /// (the temporary file is removed), if a brick is missing, if `meta` does not describe the
    /// geometry and stored type being written or fails [`Metadata::validate`], or on I/O errors.
    pub fn finish(mut self, meta: &Metadata) -> Result<FinishReport> {
        let misuse =
            |e: FormatError| FormatError::Misuse(format!("metadata does not fit the file: {e}"));
        meta.validate().map_err(misuse)?;
        meta.check_geometry(&self.geometry).map_err(misuse)?;
        if meta.stored_dtype != self.stored {
            return Err(misuse(FormatError::malformed(
                "metadata.stored_dtype",
                self.stored,
                meta.stored_dtype,
            )));
        }
        let st = self.state.lock().expect("writer lock");
        if let Some(i) = st.entries.iter().position(|e| e.is_none()) {
            return Err(FormatError::Misuse(format!(
                "finish with brick {i} (of {}) never written",
                st.entries.len()
            )));
        }
        // The bricks were checked against the missing code declared when they were written;
        // the reader checks them against the metadata's, so that is the one that counts.
        let code = meta.missing_code();
        if code != self.missing_code {
            let full = (self.geometry.brick_voxels() * self.stored.size()) as u64;
            for (i, e) in st.entries.iter().flatten().enumerate() {
                e.validate(full, self.stored, code).map_err(|e| {
                    FormatError::Misuse(format!(
                        "brick {i} does not fit the metadata's missing code {code:?}: {e}"
                    ))
                })?;
            }
        }
        let compressed = st
            .entries
            .iter()
            .flatten()
            .any(|e| e.kind == BrickKind::Data && e.codec == Codec::Zstd);
        let payload_end = align(st.next, table::PAGE);
        let meta_bytes = serde_json::to_vec_pretty(meta)
            .map_err(|e| FormatError::Misuse(format!("metadata does not serialise: {e}")))?;
        let mut nodes = Vec::with_capacity(self.geometry.nodes.len() * table::NODE_LEN);
        for n in &self.geometry.nodes {
            nodes.extend_from_slice(&table::node_to_bytes(n));
        }
        let mut bricks = Vec::with_capacity(st.entries.len() * table::BRICK_LEN);
        for e in st.entries.iter().flatten() {
            bricks.extend_from_slice(&table::brick_to_bytes(e));
        }
        let meta_offset = payload_end;
        let nodes_offset = align(meta_offset + meta_bytes.len() as u64, table::TABLE_ALIGN);
        let bricks_offset = align(nodes_offset + nodes.len() as u64, table::TABLE_ALIGN);
        let file_len = bricks_offset + bricks.len() as u64;
        let mut h = Xxh3::new();
        h.update(&meta_bytes);
        h.update(&nodes);
        h.update(&bricks);
        let flags = if compressed {
            table::FLAG_COMPRESSED
        } else {
            0
        } | if code.is_some() {
            table::FLAG_MISSING_CODE
        } else {
            0
        };
        let header = Header {
            major: table::MAJOR,
            minor: table::minor_for(flags),
            flags,
            meta_offset,
            meta_len: meta_bytes.len() as u64,
            nodes_offset,
            node_count: self.geometry.nodes.len() as u64,
            bricks_offset,
            brick_count: st.entries.len() as u64,
            payload_offset: table::PAGE,
            payload_len: payload_end - table::PAGE,
            file_len,
            tables_checksum: h.digest(),
        };
        let payload_bytes = st.bytes_written;
        drop(st);
        let io = |e| FormatError::io(self.out.temp(), e);
        // Padding between sections is written explicitly so that every byte is defined.
        let mut tail = vec![0u8; (file_len - payload_end) as usize];
        let put = |buf: &mut Vec<u8>, at: u64, b: &[u8]| {
            let o = (at - payload_end) as usize;
            buf[o..o + b.len()].copy_from_slice(b);
        };
        put(&mut tail, meta_offset, &meta_bytes);
        put(&mut tail, nodes_offset, &nodes);
        put(&mut tail, bricks_offset, &bricks);
        self.file.set_len(payload_end).map_err(io)?;
        self.file.write_all_at(&tail, payload_end).map_err(io)?;
        let mut head = vec![0u8; table::PAGE as usize];
        head[..table::HEADER_LEN].copy_from_slice(&header.to_bytes());
        self.file.write_all_at(&head, 0).map_err(io)?;
        self.file.sync_data().map_err(io)?;
        if !self.overwrite && self.out.target().exists() {
            return Err(FormatError::io(
                &self.path,
                std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    "output appeared while writing",
                ),
            ));
        }
        self.out
            .commit()
            .map_err(|e| FormatError::io(&self.path, e))?;
        self.done = true;
        Ok(FinishReport {
            file_len,
            payload_bytes,
        })
    }
}

impl Drop for VoltWriter {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_file(self.out.temp());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The auxiliary vector's page size is the one x86-64 Linux always has.
    #[test]
    #[cfg(all(target_os = "linux", target_arch = "x86_64"))]
    fn the_granule_is_the_kernel_page() {
        assert_eq!(direct_io_granule(), Some(4096));
    }

    /// A direct write the file system refuses (here: an offset off the page) is reported as
    /// not written and turns direct I/O off for the rest of the file, so that the caller
    /// writes it, and every later payload, through the page cache.
    #[test]
    fn a_refused_direct_write_falls_back_to_buffered() {
        // Beside the test binary, on the build's disk: a tmpfs takes any direct write.
        let exe = std::env::current_exe().unwrap();
        let dir = tempfile::tempdir_in(exe.parent().unwrap()).unwrap();
        let path = dir.path().join("f");
        std::fs::write(&path, b"").unwrap();
        let Some(d) = Direct::open(&path) else {
            eprintln!("no direct I/O on {}: nothing to test", dir.path().display());
            return;
        };
        let g = d.granule;
        let page = vec![7u8; 2 * g];
        // Whole pages from unaligned memory go through the bounce buffer.
        let at = page.as_ptr().align_offset(g) + 1;
        assert!(
            !d.write(&page[at..at + g - 1], 0).unwrap(),
            "not a whole page"
        );
        let shifted = &page[1..1 + g];
        assert!(
            d.write(shifted, 0).unwrap(),
            "whole page from unaligned memory"
        );
        assert!(!d.refused.load(Ordering::Relaxed));
        assert_eq!(std::fs::read(&path).unwrap(), vec![7u8; g]);
        // An offset the device cannot take: refused, and direct I/O is off from then on.
        if d.attempt(shifted, 100).unwrap() {
            eprintln!(
                "{} takes unaligned direct writes: no refusal to test",
                dir.path().display()
            );
            return;
        }
        assert!(d.refused.load(Ordering::Relaxed));
        assert!(!d.write(shifted, g as u64).unwrap());
        assert_eq!(std::fs::metadata(&path).unwrap().len(), g as u64);
    }
}
