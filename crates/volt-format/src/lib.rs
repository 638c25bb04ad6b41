//! The `.volt` format: geometry (levels and the branch-on-need octree), the on-disk layout,
//! a validating reader over `&[u8]`, a streaming writer, and the device page-table encoding.
//! `docs/FORMAT.md` is the byte-level specification of record. This crate does no printing,
//! no threading and no GPU work: it describes data.
//!
//! # Hostile files
//! [`VoltIndex::parse`] accepts any byte content: it returns an error, never panics, and
//! allocates at most in proportion to the input (within [`Limits`]). So do
//! [`VoltIndex::decode_brick`] and [`VoltIndex::verify_brick`] for every brick index, and
//! decoding never allocates more than one brick (`B³ · dtype size`, at most 128 MiB).
//!
//! # 64-bit only
//! File offsets and voxel indices are 64-bit (DESIGN.md §5), and the reader converts
//! validated `u64` offsets to `usize` with `as`. That is lossless only where `usize` is
//! 64 bits, so the crate refuses to build anywhere else.

#[cfg(not(target_pointer_width = "64"))]
compile_error!("volt-format supports 64-bit targets only (file offsets are used as usize)");

pub mod dtype;
pub mod error;
pub mod geometry;
pub mod meta;
pub mod mmap;
pub mod output;
pub mod page_table;
pub mod reader;
pub mod table;
pub mod writer;

pub use dtype::DType;
pub use error::{FormatError, Result};
pub use geometry::{Geometry, Level, Node};
pub use meta::{Metadata, MissingPolicy, Provenance, Quantization};
pub use mmap::MappedFile;
pub use output::{Output, OutputError};
pub use reader::{Limits, VoltFile, VoltIndex};
pub use table::{BrickEntry, BrickKind, BrickStats, Codec};
pub use writer::{direct_io_granule, FinishReport, VoltWriter, WriteIo};
