//! The `.volt` format: geometry (levels and the branch-on-need octree), the on-disk layout,
//! a validating reader over `&[u8]`, a streaming writer, and the device page-table encoding.
//! `docs/FORMAT.md` is the byte-level specification of record. This crate does no printing,
//! no threading and no GPU work: it describes data.

pub mod dtype;
pub mod error;
pub mod geometry;
pub mod meta;
pub mod mmap;
pub mod page_table;
pub mod reader;
pub mod table;
pub mod writer;

pub use dtype::DType;
pub use error::{FormatError, Result};
pub use geometry::{Geometry, Level, Node};
pub use meta::{Metadata, MissingPolicy, Provenance, Quantization};
pub use mmap::MappedFile;
pub use reader::{Limits, VoltFile, VoltIndex};
pub use table::{BrickEntry, BrickKind, BrickStats, Codec};
pub use writer::{FinishReport, VoltWriter};
